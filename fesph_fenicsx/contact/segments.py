"""Boundary segments and the search of points that penetrate them (ALGORITHM.md §5.2).

Conventions: segments are oriented node 1 → node 2 with the master body on the *left*
(counter-clockwise boundaries, :func:`~fesph_fenicsx.contact.surface.boundary_segments`);
the outward unit normal is the tangent τ rotated by −90°, n = (τ_y, −τ_x). A slave point at
signed distance d = (x_s − x₁)·n < 0 is inside the master (penetration depth −d); its
parametric position is ξ = (x_s − x₁)·τ/L. Candidate pairs come from the cell grid
(:class:`~fesph_fenicsx.grid.VerletPairs` over the segments' midpoints, radius
:func:`contact_search_radius`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from ..grid import pairs_between
from ..jit import kernel

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

XI_TOL_DEFAULT = 1e-6  # tolerance on ξ ∈ [0, 1] in the contact search, 1 (fraction of L)
DEPTH_FRACTION_DEFAULT = 0.5  # deepest penetration grabbed, fraction of segment length, 1


class Contacts(NamedTuple):
    """Penetrating slave/segment pairs from :func:`find_contacts`, sorted by slave index."""

    slave: IntArray  # (K,) slave point index
    segment: IntArray  # (K,) master segment index (row of seg_nodes)
    xi: Array  # (K,) parametric position of the slave's projection, 1
    depth: Array  # (K,) penetration depth −d > 0, m


@kernel
def shifted_segments(xn, seg, R):  # pragma: no cover
    """Segments pushed out along their outward normal by R (m): the surface a particle
    centre of radius ≤ R touches. Returns (length (S,), normal (S, 2), end points (2S, 2):
    node-1 ends then node-2 ends, midpoints (S, 2))."""
    ns = seg.shape[0]
    length = np.empty(ns)
    nrm = np.empty((ns, 2))
    ends = np.empty((2 * ns, 2))
    mid = np.empty((ns, 2))
    for k in range(ns):
        a, b = seg[k, 0], seg[k, 1]
        tx, ty = xn[b, 0] - xn[a, 0], xn[b, 1] - xn[a, 1]
        L = np.hypot(tx, ty)
        length[k] = L
        nx, ny = ty / L, -tx / L
        nrm[k, 0], nrm[k, 1] = nx, ny
        ends[k, 0], ends[k, 1] = xn[a, 0] + R * nx, xn[a, 1] + R * ny
        ends[ns + k, 0], ends[ns + k, 1] = xn[b, 0] + R * nx, xn[b, 1] + R * ny
        mid[k, 0] = 0.5 * (ends[k, 0] + ends[ns + k, 0])
        mid[k, 1] = 0.5 * (ends[k, 1] + ends[ns + k, 1])
    return length, nrm, ends, mid


def _segment_vectors(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike) -> Array:
    """(S, 2) node 2 − node 1 of each segment, m."""
    seg = np.asarray(seg_nodes, dtype=np.int64).reshape(-1, 2)
    xn = np.asarray(node_x, dtype=np.float64)
    return xn[seg[:, 1]] - xn[seg[:, 0]]


def segment_lengths(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike) -> Array:
    """(S,) lengths of segments (node 1 → node 2), m: the length of :func:`segment_geometry`
    without its tangents and normals."""
    t = _segment_vectors(seg_nodes, node_x)
    return np.hypot(t[:, 0], t[:, 1])


def segment_geometry(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike
                     ) -> tuple[Array, Array, Array]:
    """Length, unit tangent and outward unit normal of oriented segments.

    Args:
        seg_nodes: (S, 2) node indices, node 1 → node 2, master body on the left.
        node_x: (Nn, 2) node positions, m.

    Returns:
        ``(length, tangent, normal)``: (S,) m, (S, 2), (S, 2) with n = (τ_y, −τ_x).
    """
    t = _segment_vectors(seg_nodes, node_x)
    length = np.hypot(t[:, 0], t[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = t / length[:, None]
    return length, tau, np.stack([tau[:, 1], -tau[:, 0]], axis=1)


def find_contacts(slave_x: npt.ArrayLike, seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike,
                  *, depth_fraction: float = DEPTH_FRACTION_DEFAULT,
                  max_depth: float | None = None, xi_tol: float = XI_TOL_DEFAULT,
                  slave_node: npt.ArrayLike | None = None,
                  candidates: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
                  seg_length: npt.ArrayLike | None = None) -> Contacts:
    """Penetrating slave points vs master segments (spatial search, not all pairs).

    A slave p penetrates segment k (x₁ → x₂, length L, outward normal n) when
    −xi_tol ≤ ξ = (p − x₁)·τ/L ≤ 1 + xi_tol and −D_k ≤ d = (p − x₁)·n < 0, with the depth limit
    D_k = ``max_depth`` if given, else ``depth_fraction`` · L_k (so points near the far side of
    a thin body are not grabbed). Candidates are the slaves within the distance that bounds
    such a point's distance to the midpoint, √(((½ + xi_tol) L_max)² + D_max²). A slave
    behind several segments keeps the one with the smallest depth (ties: lowest segment
    index). ξ is returned clipped to [0, 1].

    Args:
        slave_x: (Ns, 2) slave positions, m.
        seg_nodes: (S, 2) segments, node 1 → node 2, master body on the left.
        node_x: (Nn, 2) master node positions, m.
        depth_fraction: depth limit as a fraction of each segment's length, 1.
        max_depth: absolute depth limit, m (overrides ``depth_fraction``).
        xi_tol: tolerance on ξ ∈ [0, 1], 1.
        slave_node: (Ns,) optional node index of each slave in ``node_x`` (−1 for none); a
            slave is never paired with a segment it is an end node of.
        candidates: (slave indices, segment indices) of candidate pairs that include every
            penetrating pair (e.g. from :class:`~fesph_fenicsx.grid.VerletPairs` with
            :func:`contact_search_radius`), instead of a search here.
        seg_length: (S,) the segments' lengths at ``node_x`` if the caller has them (m).

    Returns:
        :class:`Contacts`, one row per penetrating slave, sorted by slave index.
    """
    xsl = np.asarray(slave_x, dtype=np.float64).reshape(-1, 2)
    seg = np.asarray(seg_nodes, dtype=np.int64).reshape(-1, 2)
    xn = np.asarray(node_x, dtype=np.float64).reshape(-1, 2)
    if xsl.shape[0] == 0 or seg.shape[0] == 0:
        return Contacts(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    length = (segment_lengths(seg, xn) if seg_length is None
              else np.asarray(seg_length, dtype=np.float64))
    if length.shape != (seg.shape[0],):
        raise ValueError(f"find_contacts: seg_length has shape {length.shape}, "
                         f"expected ({seg.shape[0]},)")
    if not np.all(length > 0.0):
        k = int(np.flatnonzero(~(length > 0.0))[0])
        raise ValueError(f"find_contacts: segment {k} (nodes {seg[k].tolist()}) has zero length")
    dmax = np.full(seg.shape[0], max_depth) if max_depth is not None else depth_fraction * length
    if candidates is None:
        radius = contact_search_radius(length, dmax, xi_tol)
        mid = np.ascontiguousarray(0.5 * (xn[seg[:, 0]] + xn[seg[:, 1]]))
        ps, ks = pairs_between(np.ascontiguousarray(xsl), mid, radius)
    else:
        ps, ks = (np.asarray(a, dtype=np.int64) for a in candidates)
    sn = (np.full(xsl.shape[0], -1, dtype=np.int64) if slave_node is None
          else np.asarray(slave_node, dtype=np.int64))
    best_k, best_xi, best_d = best_contacts(ps, ks, xsl, seg, xn, dmax, float(xi_tol), sn)
    hit = np.flatnonzero(best_k >= 0)
    # ξ clipped to [0, 1] (np.clip's scalar checks cost more than the clip here)
    xi = np.minimum(np.maximum(best_xi[hit], 0.0), 1.0)
    return Contacts(hit, best_k[hit], xi, best_d[hit])


def contact_search_radius(length: Array, dmax: Array, xi_tol: float = XI_TOL_DEFAULT) -> float:
    """Distance from a segment's midpoint within which every slave that penetrates it lies
    (:func:`find_contacts`): √(((½ + xi_tol) L_max)² + D_max²), m."""
    if length.size == 0:
        return 0.0
    return float(np.hypot((0.5 + xi_tol) * length.max(), dmax.max())) * (1.0 + 1e-12)


@kernel
def best_contacts(ps, ks, xsl, seg, xn, dmax, xi_tol, slave_node):  # pragma: no cover
    """Over candidate pairs (ps[c], ks[c]): per slave the penetrated segment of least depth
    (ties: lowest segment index); best_k = −1 where none."""
    ns = xsl.shape[0]
    best_k = np.full(ns, -1, dtype=np.int64)
    best_xi = np.zeros(ns)
    best_d = np.full(ns, np.inf)
    for c in range(ps.shape[0]):
        p, k = ps[c], ks[c]
        a, b = seg[k, 0], seg[k, 1]
        if slave_node[p] == a or slave_node[p] == b:
            continue
        tx, ty = xn[b, 0] - xn[a, 0], xn[b, 1] - xn[a, 1]
        length = np.hypot(tx, ty)
        tx, ty = tx / length, ty / length
        rx, ry = xsl[p, 0] - xn[a, 0], xsl[p, 1] - xn[a, 1]
        xi = (rx * tx + ry * ty) / length
        d = rx * ty - ry * tx  # n = (τ_y, −τ_x)
        if xi < -xi_tol or xi > 1.0 + xi_tol or not d < 0.0 or -d > dmax[k]:
            continue
        depth = -d
        if depth < best_d[p] or (depth == best_d[p] and k < best_k[p]):
            best_k[p], best_xi[p], best_d[p] = k, xi, depth
    return best_k, best_xi, best_d
