"""A deterministic mesh partitioner: the same split of a mesh every time it is made.

DOLFINx's default graph partitioner (SCOTCH in Debian's build) does not always split a mesh
the same way twice, even in one process, so two ``mpirun`` runs of one scene could differ in
the last bits. This one orders the cells of the dual graph breadth first, component by
component (components by their smallest cell index), each from a pseudo-peripheral cell
(the last cell reached by a first breadth-first pass from the component's smallest index),
visiting neighbours in increasing index order; then it cuts that order into ``nparts``
contiguous runs of as equal size as possible. Breadth-first levels are bands across the
body, so a bar is cut into slabs (a cut no longer than its width). The graph is gathered
onto every rank (the scenes this project reads come from one rank's gmsh model), and every
rank computes the same parts.
"""

from __future__ import annotations

import numba
import numpy as np

from . import _dolfinx


@numba.njit(cache=True)
def _bfs(offsets, adj, start, seen, order, k):  # pragma: no cover
    """Breadth-first from ``start`` over the unseen nodes, appending to ``order`` from
    position k (neighbours in increasing index order); returns the new end position."""
    head = k
    seen[start] = True
    order[k] = start
    k += 1
    while head < k:
        a = order[head]
        head += 1
        for e in range(offsets[a], offsets[a + 1]):
            b = adj[e]
            if not seen[b]:
                seen[b] = True
                order[k] = b
                k += 1
    return k


@numba.njit(cache=True)
def band_order(offsets, adj):  # pragma: no cover
    """The nodes of a graph (CSR, neighbour lists sorted) in breadth-first order, component
    by component, each from a pseudo-peripheral node."""
    n = offsets.shape[0] - 1
    order = np.empty(n, dtype=np.int64)
    scratch = np.empty(n, dtype=np.int64)
    seen = np.zeros(n, dtype=np.bool_)
    trial = np.zeros(n, dtype=np.bool_)  # the first passes' marks: equal to ``seen``
    k = 0                                 # between components (both passes mark the same set)
    for root in range(n):
        if seen[root]:
            continue
        # first pass to find the far end of this component, then the order from there
        end = _bfs(offsets, adj, root, trial, scratch, 0)
        k = _bfs(offsets, adj, scratch[end - 1], seen, order, k)
    return order


def band_parts(offsets: np.ndarray, adj: np.ndarray, nparts: int) -> np.ndarray:
    """The part (0..nparts-1) of every node of a graph (CSR, neighbour lists in any order):
    :func:`band_order` (of the lists sorted) cut into ``nparts`` runs whose sizes differ by
    at most one (the first ones take the extra nodes)."""
    n = offsets.shape[0] - 1
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    order = band_order(offsets, _sorted_rows(offsets, np.asarray(adj, dtype=np.int64)))
    size, extra = divmod(n, nparts)
    runs = np.repeat(np.arange(nparts), [size + (p < extra) for p in range(nparts)])
    parts = np.empty(n, dtype=np.int32)
    parts[order] = runs
    return parts


def _sorted_rows(offsets: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """Each node's neighbour list in increasing order (CSR, same offsets)."""
    row = np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))
    return adj[np.lexsort((adj, row))]


def destinations(offsets: np.ndarray, adj: np.ndarray, own: np.ndarray, parts: np.ndarray,
                 ghosting: bool) -> tuple[np.ndarray, np.ndarray]:
    """The destination ranks of some nodes (CSR data, offsets): their rows ``offsets``,
    ``adj`` (global neighbour indices), their parts ``own`` and everybody's ``parts``. Own
    part first, then, with ``ghosting``, the other parts of the neighbours in increasing
    order (the ranks that keep the cell as a ghost: it shares a facet with theirs)."""
    n = offsets.shape[0] - 1
    if not ghosting:
        return own.astype(np.int32), np.arange(n + 1, dtype=np.int32)
    row = np.repeat(np.arange(n), np.diff(offsets))
    other = parts[adj].astype(np.int64)
    keep = other != own[row]
    base = np.int64(parts.max(initial=0) + 1)
    key = np.unique(row[keep] * base + other[keep])
    g_row, g_part = np.divmod(key, base)
    count = 1 + np.bincount(g_row, minlength=n)
    out_offsets = np.concatenate([[0], np.cumsum(count)]).astype(np.int32)
    data = np.empty(out_offsets[-1], dtype=np.int32)
    data[out_offsets[:-1]] = own
    slot = np.arange(g_row.shape[0]) - np.searchsorted(g_row, g_row) + 1  # 1.. within a row
    data[out_offsets[g_row] + slot] = g_part
    return data, out_offsets


def band_partitioner(comm, nparts: int, graph, ghosting: bool):
    """Collective. A DOLFINx graph partitioner: (comm, nparts, this rank's rows of the dual
    graph with global indices, ghosting) -> the destination ranks of each local cell, owner
    first (:func:`band_parts` over the whole graph, gathered onto every rank;
    :func:`destinations`)."""
    offsets = np.asarray(graph.offsets, dtype=np.int64)
    adj = np.asarray(graph.array, dtype=np.int64)
    counts = comm.allgather(offsets.shape[0] - 1)
    first = int(np.sum(counts[:comm.rank]))
    rows = comm.allgather(np.diff(offsets))
    all_offsets = np.concatenate([[0], np.cumsum(np.concatenate(rows))]).astype(np.int64)
    all_adj = np.concatenate(comm.allgather(adj)).astype(np.int64)
    parts = band_parts(all_offsets, all_adj, int(nparts))
    lo, hi = all_offsets[first], all_offsets[first + counts[comm.rank]]
    n = counts[comm.rank]
    data, dest_offsets = destinations(all_offsets[first:first + n + 1] - lo, all_adj[lo:hi],
                                      parts[first:first + n], parts, bool(ghosting))
    return _dolfinx.adjacency_int32(data, dest_offsets)
