"""The boundary of the active FE region across ranks, and the exchange of its nodes.

The slide lines (ALGORITHM.md §5.2) work on replicated copies of the surface: its oriented
segments as global node ids (:class:`BoundaryTracker`) and its nodes' positions, velocities
and masses gathered from their owners and written back after a correction
(:class:`NodeExchange`). The same code runs on any number of ranks (one rank gathers from
itself).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..jit import kernel

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def allgather(comm, obj) -> list:
    """Collective. ``comm.allgather(obj)``, without pickling on a single rank."""
    return [obj] if comm.size == 1 else comm.allgather(obj)


def joined(parts: list) -> np.ndarray:
    """The arrays of :func:`allgather` joined (the one array itself on a single rank)."""
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def boundary_segments(cells: npt.ArrayLike, active: npt.ArrayLike | None = None,
                      x: npt.ArrayLike | None = None) -> IntArray:
    """Oriented boundary edges of the active region of a triangle mesh (one rank's cells).

    An edge is on the boundary when exactly one active cell uses it; it comes in that cell's
    orientation, so for counter-clockwise cells the region lies on its left and the outward
    normal is (x_b − x_a) rotated by −90° (the convention of
    :mod:`~fesph_fenicsx.contact.segments`). With ``x`` (node positions, m), clockwise cells
    are flipped first, so any mesh gives outward normals. Returns (S, 2) int64 segments
    a → b, sorted by (min, max) vertex index.
    """
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    if active is not None:
        c = c[np.asarray(active, dtype=bool)]
    if x is not None:
        xv = np.asarray(x, dtype=np.float64)
        e1, e2 = xv[c[:, 1]] - xv[c[:, 0]], xv[c[:, 2]] - xv[c[:, 0]]
        cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0.0
        c = c.copy()
        c[cw] = c[cw][:, ::-1]
    if c.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    edges = c[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    _, first, counts = np.unique(lo * (int(hi.max()) + 1) + hi, return_index=True,
                                 return_counts=True)
    return edges[first[counts == 1]]


@kernel
def edges_used_once(edges, edge_id, n_edges, sel):  # pragma: no cover
    """The rows of ``edges`` (three per cell, numbered ``edge_id``) of the cells in ``sel``
    that no other selected cell uses, in the order of their edge numbers."""
    count = np.zeros(n_edges, dtype=np.int64)
    row = np.full(n_edges, -1, dtype=np.int64)
    for c in range(sel.shape[0]):
        if sel[c]:
            for j in range(3 * c, 3 * c + 3):
                count[edge_id[j]] += 1
                row[edge_id[j]] = j
    m = 0
    for e in range(n_edges):
        m += count[e] == 1
    out = np.empty((m, 2), dtype=edges.dtype)
    k = 0
    for e in range(n_edges):
        if count[e] == 1:
            out[k, 0], out[k, 1] = edges[row[e], 0], edges[row[e], 1]
            k += 1
    return out


class BoundaryTracker:
    """Collective to build. The oriented boundary segments (global node ids, outward normal
    on the right of a → b) of the region of any mask of cells, over all ranks, without
    re-gathering the mesh: the cells' oriented edges are gathered and numbered once; a call
    gathers only the mask. The orientation is the cells' own (``fe.orientation``, the sign of
    the initial area: an inverted cell stops the run). Segments come sorted by (min, max)
    global node id."""

    def __init__(self, fe):
        self.comm = fe.comm
        parts = allgather(fe.comm, (fe.global_node[fe.cells], fe.orientation))
        gid = np.concatenate([p[0] for p in parts]).astype(np.int64)
        cw = np.concatenate([p[1] for p in parts]) < 0.0
        gid[cw] = gid[cw][:, ::-1]
        self._edges = np.ascontiguousarray(gid[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2))
        lo, hi = self._edges.min(axis=1), self._edges.max(axis=1)
        _, edge_id = np.unique(lo * (int(hi.max(initial=0)) + 1) + hi, return_inverse=True)
        self._edge_id = edge_id.astype(np.int64)
        self._n_edges = int(self._edge_id.max(initial=-1)) + 1
        self._n_local = fe.n_cells

    def segments(self, mask: BoolArray) -> IntArray:
        """Collective. The boundary segments of the cells in the rank-local ``mask``."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self._n_local,):
            raise ValueError(f"BoundaryTracker: the mask has shape {mask.shape}, the rank "
                             f"has {self._n_local} cells")
        sel = joined(allgather(self.comm, mask))
        return edges_used_once(self._edges, self._edge_id, self._n_edges, sel)


@kernel
def sorted_unique(a):  # pragma: no cover
    """``np.unique`` of an int array (Numba's builds a list element by element)."""
    b = np.sort(a)
    keep = np.ones(b.shape[0], dtype=np.bool_)
    for i in range(1, b.shape[0]):
        keep[i] = b[i] != b[i - 1]
    return b[keep]


@kernel
def segment_nodes(seg_gid):  # pragma: no cover
    """The sorted unique global ids of the segments' nodes, and the segments as rows of
    them."""
    gids = sorted_unique(seg_gid.ravel())
    seg = np.empty(seg_gid.shape, dtype=np.int64)
    for k in range(seg_gid.shape[0]):
        seg[k, 0] = np.searchsorted(gids, seg_gid[k, 0])
        seg[k, 1] = np.searchsorted(gids, seg_gid[k, 1])
    return gids, seg


@kernel
def _segment_maps(seg_gid, global_node, n_owned):  # pragma: no cover
    """:func:`segment_nodes` and :func:`_node_maps` of its ids in one call."""
    gids, seg = segment_nodes(seg_gid)
    mine, local, pos = _node_maps(gids, global_node, n_owned)
    return gids, seg, mine, local, pos


@kernel
def _node_maps(gids, global_node, n_owned):  # pragma: no cover
    """For sorted unique ``gids``: this rank's owned nodes among them in global-id order,
    and the local nodes (owned and ghost) among them with their rows in gids."""
    n = gids.shape[0]
    at = np.full(global_node.shape[0], -1, dtype=np.int64)
    count = 0
    for a in range(global_node.shape[0]):
        p = np.searchsorted(gids, global_node[a]) if n else 0
        if p < n and gids[p] == global_node[a]:
            at[a] = p
            count += 1
    local = np.flatnonzero(at >= 0)
    pos = at[local]
    owned = local[local < n_owned]
    mine = owned[np.argsort(at[owned], kind="mergesort")]
    return mine, local, pos


@kernel
def _gather_order(g, gids):  # pragma: no cover
    """The order that sorts the gathered ids ``g`` into ``gids``, whether ``g`` is in that
    order already, and whether the sorted ``g`` equals ``gids``."""
    in_order = g.shape[0] == gids.shape[0]
    for k in range(g.shape[0] if in_order else 0):
        if g[k] != gids[k]:
            in_order = False
            break
    order = np.arange(g.shape[0]) if in_order else np.argsort(g, kind="mergesort")
    covered = g.shape[0] == gids.shape[0]
    for k in range(g.shape[0] if covered else 0):
        if g[order[k]] != gids[k]:
            covered = False
            break
    return order, in_order, covered


def sorted_lookup(ids: IntArray, query: IntArray) -> tuple[IntArray, BoolArray]:
    """(position in the sorted ``ids``, found) of each query id (positions of ids not found
    are clipped into range, not meaningful)."""
    if ids.size == 0:
        return np.zeros(query.shape, dtype=np.int64), np.zeros(query.shape, dtype=bool)
    pos = np.minimum(np.searchsorted(ids, query), ids.size - 1)
    return pos, ids[pos] == query


@kernel
def take_rows(x, v, mass, rows):  # pragma: no cover
    """(x[rows], v[rows], mass[rows]) of node arrays."""
    k = rows.shape[0]
    xo, vo, mo = np.empty((k, 2)), np.empty((k, 2)), np.empty(k)
    for i in range(k):
        r = rows[i]
        xo[i, 0], xo[i, 1], vo[i, 0], vo[i, 1], mo[i] = x[r, 0], x[r, 1], v[r, 0], v[r, 1], \
            mass[r]
    return xo, vo, mo


@kernel
def put_rows(fe_nodes, x, v, local, pos):  # pragma: no cover
    """Rows ``pos`` of gathered positions and velocities back into rows ``local`` of the
    FE node arrays ``fe_nodes`` = (x, v, held components), the held velocity components
    zeroed."""
    fx, fv, fixed = fe_nodes
    for k in range(local.shape[0]):
        a, b = local[k], pos[k]
        fx[a, 0], fx[a, 1] = x[b, 0], x[b, 1]
        fv[a, 0] = 0.0 if fixed[a, 0] else v[b, 0]
        fv[a, 1] = 0.0 if fixed[a, 1] else v[b, 1]


class NodeExchange:
    """Collective to build. Positions, velocities and masses of a fixed set of FE nodes
    ``gids`` (sorted, unique global ids) gathered from their owners onto every rank, and
    written back to every local copy (owned and ghost), with the index maps worked out once.

    Attributes:
        gid: the nodes' global ids. mine: this rank's owned nodes among them, in global-id
            order. local, pos: the local nodes (owned and ghost) among gids and their rows
            in gids.
    """

    def __init__(self, fe, gids: IntArray, maps: tuple | None = None):
        self.comm = fe.comm
        self.gid = np.ascontiguousarray(gids, dtype=np.int64)
        if maps is None:
            maps = _node_maps(self.gid, fe.global_node, fe.n_owned_nodes)
        self.mine, self.local, self.pos = maps
        g = joined(allgather(fe.comm, fe.global_node[self.mine]))
        self.order, self._in_order, covered = _gather_order(g, self.gid)
        if not covered:
            raise ValueError("NodeExchange: the owners of the nodes do not cover gids")

    @classmethod
    def of_segments(cls, fe, seg_gid: IntArray) -> tuple[NodeExchange, IntArray]:
        """Collective. The exchange of the nodes of segments ``seg_gid`` (global ids, (S, 2))
        and the segments as rows of its nodes."""
        gids, seg, *maps = _segment_maps(np.ascontiguousarray(seg_gid, dtype=np.int64),
                                         fe.global_node, fe.n_owned_nodes)
        return cls(fe, gids, tuple(maps)), seg

    def gather(self, fe) -> tuple[Array, Array, Array]:
        """Collective. The nodes' current (x, v, mass), in the order of :attr:`gid`."""
        parts = allgather(self.comm, take_rows(fe.x, fe.v, fe.mass, self.mine))
        if len(parts) == 1 and self._in_order:
            return parts[0]
        return tuple(np.concatenate([p[k] for p in parts])[self.order] for k in range(3))

    def positions(self, fe) -> Array:
        """Collective. The nodes' current positions (the x of :meth:`gather`)."""
        x = joined(allgather(self.comm, fe.x[self.mine]))
        return x if self._in_order else x[self.order]

    def scatter(self, fe, x: Array, v: Array) -> None:
        """Write gathered positions and velocities back into the rank's local nodes, with
        the held velocity components (``fe.fixed``) zeroed there."""
        put_rows((fe.x, fe.v, fe.fixed), x, v, self.local, self.pos)


@kernel
def active_counts(active, failed):  # pragma: no cover
    """(active cells, active and not failed cells) of one rank."""
    n_act = n_alive = 0
    for c in range(active.shape[0]):
        if active[c]:
            n_act += 1
            n_alive += not failed[c]
    return n_act, n_alive


class FEBoundary:
    """Collective to use. The boundary segments (global node ids) of the active FE region,
    or of its active and not failed cells (a failed cell leaves the sliding surfaces, §6),
    kept until the numbers of such cells change; and a version number that :meth:`changed`
    bumps when the region changes (a conversion, an erosion), for the stages that keep
    data of the surface."""

    def __init__(self, fe):
        self.fe = fe
        self.version = 0
        self._tracker: BoundaryTracker | None = None
        self._cache: dict[bool, tuple] = {}

    def changed(self) -> None:
        """The FE region changed (on every rank alike)."""
        self.version += 1

    def counts(self) -> tuple[int, int]:
        """Collective. The numbers of active cells and of active, not failed cells."""
        fe = self.fe
        counts = active_counts(fe.active, fe.failed)
        if fe.comm.size > 1:
            counts = tuple(fe.comm.allreduce(np.array(counts)).tolist())
        return int(counts[0]), int(counts[1])

    def segment_gids(self, alive_only: bool) -> IntArray:
        """Collective. The boundary segments of the active cells, or of the active and not
        failed ones (the same while no cell has failed)."""
        fe = self.fe
        n_act, n_alive = self.counts()
        use_alive = alive_only and n_alive != n_act
        key = (n_act, n_alive if use_alive else -1)
        cached = self._cache.get(use_alive)
        if cached is None or cached[0] != key:
            if self._tracker is None:
                self._tracker = BoundaryTracker(fe)
            mask = fe.active & ~fe.failed if use_alive else fe.active
            cached = self._cache[use_alive] = (key, self._tracker.segments(mask))
        return cached[1]
