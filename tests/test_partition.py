"""The deterministic band partitioner (fesph_fenicsx.partition) that splits the project's
meshes over the ranks."""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from fesph_fenicsx._dolfinx import input_cell_index
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.partition import band_order, band_parts, destinations


def csr(n: int, edges) -> tuple[np.ndarray, np.ndarray]:
    """An undirected graph's CSR arrays (neighbour lists sorted)."""
    nbr = [[] for _ in range(n)]
    for a, b in edges:
        nbr[a].append(b)
        nbr[b].append(a)
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in nbr])]).astype(np.int64)
    return offsets, np.array([b for x in nbr for b in sorted(x)], dtype=np.int64)


def grid(nx: int, ny: int):
    """The 4-neighbour grid of nx × ny nodes, numbered row by row across the short side
    (node i + nx j), the dual graph of a bar of quads."""
    edges = [(i + nx * j, i + 1 + nx * j) for j in range(ny) for i in range(nx - 1)]
    edges += [(i + nx * j, i + nx * (j + 1)) for j in range(ny - 1) for i in range(nx)]
    return csr(nx * ny, edges)


def cut(offsets, adj, parts) -> int:
    row = np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))
    return int((parts[row] != parts[adj]).sum()) // 2


def test_band_parts_split_a_path_into_balanced_runs():
    """A path 0-1-...-9 in three parts: runs of 4, 3, 3 along the path (the breadth-first
    order from an end is the path itself), each part one piece, two edges cut."""
    offsets, adj = csr(10, [(i, i + 1) for i in range(9)])
    assert band_order(offsets, adj).tolist() in (list(range(10)), list(range(9, -1, -1)))
    parts = band_parts(offsets, adj, 3)
    assert sorted(np.bincount(parts).tolist()) == [3, 3, 4]
    assert cut(offsets, adj, parts) == 2


def test_band_parts_cut_a_bar_across():
    """A bar of 4 × 40 cells (the dual graph of a mesh 4 cells wide) in 2 and 4 parts: equal
    parts, and cuts across the bar: no longer than twice its width each (a straight cut is
    4 edges; the breadth-first bands from a corner run slightly diagonal)."""
    offsets, adj = grid(4, 40)
    for nparts in (2, 4):
        parts = band_parts(offsets, adj, nparts)
        assert np.bincount(parts).tolist() == [160 // nparts] * nparts
        assert cut(offsets, adj, parts) <= 2 * 4 * (nparts - 1)


def test_band_parts_take_components_in_turn():
    """Two bodies whose cells are numbered interleaved (the dual graph has two components):
    the order takes the component of node 0 whole, then the other, each node once, and the
    parts are balanced; neighbour lists in any order give the same parts."""
    o1, a1 = grid(3, 6)  # 18 nodes
    o2, a2 = grid(2, 5)  # 10 nodes
    label = np.concatenate([2 * np.arange(18)[:10], 20 + np.arange(8)])  # body 1
    label = np.concatenate([label, 2 * np.arange(10) + 1])  # body 2: the odd ones below 20
    edges = [(label[a], label[b]) for a in range(18) for b in a1[o1[a]:o1[a + 1]] if a < b]
    edges += [(label[18 + a], label[18 + b]) for a in range(10) for b in a2[o2[a]:o2[a + 1]]
              if a < b]
    offsets, adj = csr(28, edges)
    order = band_order(offsets, adj)
    assert sorted(order.tolist()) == list(range(28))
    assert set(order[:18].tolist()) == set(label[:18].tolist())  # node 0's body first
    parts = band_parts(offsets, adj, 2)
    assert np.bincount(parts).tolist() == [14, 14]
    shuffled = adj.copy()
    for k in range(28):
        shuffled[offsets[k]:offsets[k + 1]] = adj[offsets[k]:offsets[k + 1]][::-1]
    assert np.array_equal(band_parts(offsets, shuffled, 2), parts)


def test_destinations_list_the_owner_then_the_ghost_ranks():
    """Each cell's destinations: its own part, then (ghosting) the other parts of its
    neighbours in increasing order."""
    offsets, adj = csr(4, [(0, 1), (1, 2), (2, 3), (0, 3)])
    parts = np.array([0, 1, 2, 2], dtype=np.int32)
    data, dest = destinations(offsets, adj, parts, parts, True)
    rows = [data[dest[k]:dest[k + 1]].tolist() for k in range(4)]
    assert rows == [[0, 1, 2], [1, 0, 2], [2, 1], [2, 0]]
    data, dest = destinations(offsets, adj, parts, parts, False)
    assert data.tolist() == [0, 1, 2, 2] and dest.tolist() == [0, 1, 2, 3, 4]


def test_the_same_mesh_is_split_the_same_way_every_time():
    """Two Taylor scenes made one after the other give every rank the same cells (input
    numbering) and nodes: under mpirun, DOLFINx's SCOTCH split this mesh differently in two
    of three tries within one process."""
    comm = MPI.COMM_WORLD
    cells = []
    for _ in range(3):
        msh = taylor_scene(comm, 1).msh
        n = msh.topology.index_map(2).size_local
        cells.append((np.sort(input_cell_index(msh, n)), msh.geometry.x.shape[0]))
    for c, nodes in cells[1:]:
        assert np.array_equal(c, cells[0][0]) and nodes == cells[0][1]
    sizes = comm.allgather(cells[0][0].size)
    assert sum(sizes) == 658 and min(sizes) > 0
