"""The SPH neighbour list: Verlet-skin candidate pairs over real particles, mirrors and ghosts.

Extended indexing (the rates use it too): [0, n) real particles, then the mirrors of real
particles across the symmetry planes (:mod:`~fesph_fenicsx.sph.mirrors`: the axis r = 0 in
axisymmetric mode, and the facet groups' planes), then the ghosts (FE cells, ALGORITHM.md
§5.1), then the mirrors of ghosts. A pair is kept only with a real side (i < n): ghosts and
mirrors take part in the sums of real particles but receive nothing.

At a build, with R = κ·max(h)·(1 + skin + headroom), mirrors are made for the points
within R of a plane (:func:`~fesph_fenicsx.sph.mirrors.mirror_rows`), and the candidates
are the pairs within (ρᵢ + ρⱼ)/2 of each point's reach ρ = κh + skin·κ·max h
(:func:`~fesph_fenicsx.grid.pairs_within_reach`), sorted by (i, j).
The list is reused while 2 d_max + κ max h_now ≤ R and 2 d_max ≤ min(ρ − κ h_now), d_max the
largest displacement of a real or ghost point since the build: then every pair with
|xᵢⱼ| < κ h_ij now was kept, and every point that now needs a mirror had one (an image is
at least twice its point's distance to the plane away from its source's partners)
(:func:`list_stale`). The headroom (0.25) lets points that come later with a larger h (ghosts
of coarser cells) extend the list instead of rebuilding it.

Particles appended after the listed ones and ghosts that come and go (a conversion in the
coupled method) are followed without a rebuild (:func:`extend_list`).
"""

from __future__ import annotations

import time

import numpy as np
import numpy.typing as npt

from ..grid import max_displacement, pairs_within_reach
from ..jit import kernel
from .kernel import check_mode
from .mirrors import NO_PLANES, image_points, mirror_rows, plane_table

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_NO_MASK = np.zeros(0, dtype=np.bool_)
_NO_IDS = np.zeros(0, dtype=np.int64)
_NO_ROWS = np.zeros((0, 3), dtype=np.int64)


@kernel
def extended_points(x_real, x_ghost, mr, mg, planes):  # pragma: no cover
    """Positions in the extended indexing: real, mirrored real, ghost, mirrored ghost
    (``mr``, ``mg``: the image rows of :func:`~fesph_fenicsx.sph.mirrors.mirror_rows`)."""
    n, nmr, ng, nmg = x_real.shape[0], mr.shape[0], x_ghost.shape[0], mg.shape[0]
    xe = np.empty((n + nmr + ng + nmg, 2))
    xe[:n] = x_real
    image_points(x_real, mr, planes, xe, n)
    xe[n + nmr:n + nmr + ng] = x_ghost
    image_points(x_ghost, mg, planes, xe, n + nmr + ng)
    return xe


@kernel
def extended_values(a_real, a_ghost, mr, mg):  # pragma: no cover
    """A scalar field in the extended indexing (mirrors keep their source's value)."""
    n, nmr, ng = a_real.shape[0], mr.shape[0], a_ghost.shape[0]
    out = np.empty(n + nmr + ng + mg.shape[0])
    out[:n] = a_real
    for a in range(nmr):
        out[n + a] = a_real[mr[a, 0]]
    out[n + nmr:n + nmr + ng] = a_ghost
    for a in range(mg.shape[0]):
        out[n + nmr + ng + a] = a_ghost[mg[a, 0]]
    return out


@kernel
def _motion(x, x0, h, reach, support):  # pragma: no cover
    """(max |x − x0|², max h, min (reach − κh)) over the points."""
    d2, hmax, slack = 0.0, 0.0, np.inf
    for i in range(x.shape[0]):
        dx, dy = x[i, 0] - x0[i, 0], x[i, 1] - x0[i, 1]
        d2 = max(d2, dx * dx + dy * dy)
        hmax = max(hmax, h[i])
        slack = min(slack, reach[i] - support * h[i])
    return d2, hmax, slack


@kernel
def list_stale(ref, ids0, limits, x_real, h_real, x_ghost, h_ghost, ghost_ids
               ):  # pragma: no cover
    """Whether the list with reference state ``ref``, ghost ids ``ids0`` and ``limits``
    (:class:`NeighbourSearch`) must be extended or rebuilt for these points: other numbers
    of points, other ghost ids, or moved too far (see the module docstring)."""
    xr0, reach_r, xg0, reach_g = ref
    radius, support = limits
    if radius < 0.0 or x_real.shape[0] != xr0.shape[0] or x_ghost.shape[0] != xg0.shape[0]:
        return True
    if ghost_ids.shape[0] != ids0.shape[0]:
        return True
    for k in range(ghost_ids.shape[0]):
        if ghost_ids[k] != ids0[k]:
            return True
    d2r, hr, slack_r = _motion(x_real, xr0, h_real, reach_r, support)
    d2g, hg, slack_g = _motion(x_ghost, xg0, h_ghost, reach_g, support)
    d2 = 2.0 * np.sqrt(max(d2r, d2g))
    return d2 + support * max(hr, hg) > radius or d2 > min(slack_r, slack_g)


@kernel
def _ghost_map(old_g, new_g):  # pragma: no cover
    """For sorted ghost ids before and after: the new position of each old ghost (−1: it
    left) and which new ghosts came."""
    gmap = np.full(old_g.shape[0], -1, dtype=np.int64)
    came = np.ones(new_g.shape[0], dtype=np.bool_)
    q = 0
    for o in range(old_g.shape[0]):
        while q < new_g.shape[0] and new_g[q] < old_g[o]:
            q += 1
        if q < new_g.shape[0] and new_g[q] == old_g[o]:
            gmap[o] = q
            came[q] = False
    return gmap, came


@kernel
def _new_mirrors(mr0, mg0, points, n0, gmap, came, radius, planes):  # pragma: no cover
    """The mirrors after an extension, ``points`` = (x_real, x_ghost): the old real ones,
    then those of the new particles; the ghosts' mirrors of the old ghosts that stayed and
    of the new ones, by ghost and plane (the order of a build); and for each old ghost
    mirror its new row (−1: its ghost left)."""
    x_real, x_ghost = points
    mr = np.concatenate((mr0, mirror_rows(x_real, n0, planes, radius)))
    came_at = np.flatnonzero(came)
    fresh = mirror_rows(x_ghost[came_at], 0, planes, radius)
    rows = np.empty((mg0.shape[0] + fresh.shape[0], 3), dtype=np.int64)
    old = np.full(rows.shape[0], -1, dtype=np.int64)
    k = 0
    for a in range(mg0.shape[0]):
        if gmap[mg0[a, 0]] >= 0:
            rows[k, 0], rows[k, 1], rows[k, 2] = gmap[mg0[a, 0]], mg0[a, 1], mg0[a, 2]
            old[k] = a
            k += 1
    for a in range(fresh.shape[0]):
        rows[k, 0], rows[k, 1], rows[k, 2] = came_at[fresh[a, 0]], fresh[a, 1], fresh[a, 2]
        k += 1
    npl = planes.shape[0] + 1
    key = np.empty(k, dtype=np.int64)
    for a in range(k):
        key[a] = (rows[a, 0] * npl + rows[a, 1] + 1) * npl + rows[a, 2] + 1
    order = np.argsort(key, kind="mergesort")
    row_map = np.full(mg0.shape[0], -1, dtype=np.int64)
    for a in range(k):
        if old[order[a]] >= 0:
            row_map[old[order[a]]] = a
    return mr, rows[:k][order].copy(), row_map


@kernel
def _translate_pairs(pi, pj, sizes_old, sizes_new, gmap, row_map):  # pragma: no cover
    """The old candidate pairs in the new extended indexing (sizes (n, nmr, ng) before and
    after, ``gmap`` the new place of each old ghost, ``row_map`` that of each old ghost
    mirror); pairs with a ghost that left
    are dropped. Order preserving: the list stays sorted by (i, j)."""
    n0, nmr0, ng0 = sizes_old
    n1, nmr1, ng1 = sizes_new
    oi = np.empty(pi.shape[0], dtype=np.int64)
    oj = np.empty(pi.shape[0], dtype=np.int64)
    k = 0
    for c in range(pi.shape[0]):
        j = pj[c]
        if j < n0:
            jn = j
        elif j < n0 + nmr0:
            jn = n1 + (j - n0)  # old mirrors stay in front of the new ones
        elif j < n0 + nmr0 + ng0:
            g = gmap[j - n0 - nmr0]
            jn = -1 if g < 0 else n1 + nmr1 + g
        else:
            g = row_map[j - n0 - nmr0 - ng0]
            jn = -1 if g < 0 else n1 + nmr1 + ng1 + g
        if jn >= 0:
            oi[k], oj[k] = pi[c], jn
            k += 1
    return oi[:k].copy(), oj[:k].copy()


@kernel
def _merge_pairs(ai, aj, bi, bj):  # pragma: no cover
    """Merge two disjoint pair lists sorted by (i, j)."""
    na, nb = ai.shape[0], bi.shape[0]
    oi = np.empty(na + nb, dtype=np.int64)
    oj = np.empty(na + nb, dtype=np.int64)
    p = q = 0
    for k in range(na + nb):
        if q >= nb or (p < na and (ai[p] < bi[q] or (ai[p] == bi[q] and aj[p] < bj[q]))):
            oi[k], oj[k] = ai[p], aj[p]
            p += 1
        else:
            oi[k], oj[k] = bi[q], bj[q]
            q += 1
    return oi, oj


@kernel
def _extension_applies(n0, ids, limits, h_real, h_ghost, margin):  # pragma: no cover
    """Whether :func:`extend_list` can follow the change: the listed particles (ids
    ``real_ids0``) still lead the set, ghost ids sorted, and no new point reaching past the
    list's radius."""
    real_ids0, real_ids, ids0, new_g = ids
    radius, support = limits
    n = h_real.shape[0]
    if n < n0 or n0 == 0 or real_ids.shape[0] != n or real_ids0.shape[0] != n0:
        return False
    for i in range(n0):
        if real_ids[i] != real_ids0[i]:
            return False
    for ids in (ids0, new_g):
        for i in range(1, ids.shape[0]):
            if not ids[i] > ids[i - 1]:
                return False
    hmax = -np.inf
    for i in range(n0, n):
        hmax = max(hmax, h_real[i])
    for g in range(h_ghost.shape[0]):
        hmax = max(hmax, h_ghost[g])
    return not support * hmax + margin > radius


@kernel
def extend_list(pairs, ref, ids, limits, points, margin, planes, rank, size
                ):  # pragma: no cover
    """Follow particles appended after the listed ones and ghosts that came and went,
    without a rebuild: the list's ``pairs`` and reference state ``ref``
    (:class:`NeighbourSearch`), ``ids`` = (listed particle ids, particle ids, listed ghost
    ids, ghost ids), ``points`` = (x_real, h_real, x_ghost, h_ghost).

    Old pairs are re-indexed in order, mirrors are kept and made for the new points within R of
    a plane of ``planes``, the pairs with a new point (reach κh + the build's margin) come from
    the cell grid, and the two sorted lists are merged. New points' reference positions are
    their present ones. An old point has moved up to d_now from its reference, so a pair with a
    new point can later close in by 2 d_max + d_now: its pairs are taken within (ρᵢ + ρⱼ)/2 +
    d_now, and the reuse test then covers them as it covers those of the build.

    Returns (ok, the new pairs, the new reference state); ok False (rebuild instead) where
    the extension does not apply.
    """
    x_real, h_real, x_ghost, h_ghost = points
    pi, pj, mr0, mg0 = pairs
    x_real0, reach_r0, x_ghost0, reach_g0 = ref
    old_g, new_g = ids[2], ids[3]
    radius, support = limits
    if not _extension_applies(x_real0.shape[0], ids, limits, h_real, h_ghost, margin):
        return False, pairs, ref
    n0, n, ng = x_real0.shape[0], x_real.shape[0], x_ghost.shape[0]
    gmap, came = _ghost_map(old_g, new_g)
    mr, mg, row_map = _new_mirrors(mr0, mg0, (x_real, x_ghost), n0, gmap, came, radius,
                                   planes)
    # reference positions and reaches: the old points keep theirs
    x0g = x_ghost.copy()
    reach_g = support * h_ghost + margin
    d2 = 0.0
    for o in range(old_g.shape[0]):
        g = gmap[o]
        if g >= 0:
            x0g[g] = x_ghost0[o]
            reach_g[g] = reach_g0[o]
            dx, dy = x_ghost[g, 0] - x_ghost0[o, 0], x_ghost[g, 1] - x_ghost0[o, 1]
            d2 = max(d2, dx * dx + dy * dy)
    d_now = max(np.sqrt(d2), max_displacement(x_real[:n0], x_real0))
    reach_r = np.empty(n)
    reach_r[:n0] = reach_r0
    reach_r[n0:] = support * h_real[n0:] + margin
    xr0 = np.empty((n, 2))
    xr0[:n0], xr0[n0:] = x_real0, x_real[n0:]
    nmr, nmg = mr.shape[0], mg.shape[0]
    ti, tj = _translate_pairs(pi, pj, (n0, mr0.shape[0], x_ghost0.shape[0]), (n, nmr, ng),
                              gmap, row_map)
    new = np.zeros(n + nmr + ng + nmg, dtype=np.bool_)
    new[n0:n] = True
    for a in range(nmr):
        new[n + a] = mr[a, 0] >= n0
    new[n + nmr:n + nmr + ng] = came
    for a in range(nmg):
        new[n + nmr + ng + a] = came[mg[a, 0]]
    xe = extended_points(x_real, x_ghost, mr, mg, planes)
    ni, nj = pairs_within_reach(xe, extended_values(reach_r, reach_g, mr, mg), n, new, d_now,
                                (rank, size, n + nmr))
    oi, oj = _merge_pairs(ti, tj, ni, nj)
    return True, (oi, oj, mr, mg), (xr0, reach_r, x0g, reach_g)


class NeighbourSearch:
    """The Verlet-skin neighbour list of the module docstring.

    Args:
        support: kernel support factor κ (support radius κh), 1.
        skin: Verlet skin as a fraction of the largest support radius, 1.
        headroom: room for points that come later with a larger h, fraction of κ max h, 1.
        comm: with several ranks, the pairs of two particles are rank r's if the first is
            one of every size-th particle from the r-th (particles are replicated), the
            pairs with a ghost (ghosts are each rank's own cells) the rank's; the rates add
            the sums over the ranks.
        planes: the symmetry planes of the particles, rows (k, c, s)
            (:mod:`~fesph_fenicsx.sph.mirrors`); the axis is added in axisymmetric mode if
            they do not hold it.

    Attributes:
        pairs: (pairs_i, pairs_j, mirror_real, mirror_ghost): the candidate pairs in the
            extended indexing, sorted by (i, j), and the image rows (source, plane, second
            plane or −1) of the real and ghost points with mirrors.
        planes: the plane table the image rows refer to (the axis first in axisymmetric
            mode; :func:`~fesph_fenicsx.sph.mirrors.plane_table`), fixed at a build.
        reference: (x_real0, reach_real, x_ghost0, reach_ghost): positions (m) and reaches
            ρ (m) of the points at the build.
        ghost_ids: the ids of the ghosts the list was made for.
        limits: (R, κ): the list's radius (m) and the support factor.
        n_builds, n_extends: builds and extensions so far. n_calls: rate evaluations that
            used the list. t_build: time spent in builds and extensions, s.
    """

    def __init__(self, support: float = 2.0, skin: float = 0.1, headroom: float = 0.25,
                 comm=None, planes=NO_PLANES):
        if not support > 0.0:
            raise ValueError(f"NeighbourSearch: 'support' must be > 0, got {support!r}")
        for name, value in (("skin", skin), ("headroom", headroom)):
            if not value >= 0.0:
                raise ValueError(f"NeighbourSearch: {name!r} must be >= 0, got {value!r}")
        self.support, self.skin, self.headroom = float(support), float(skin), float(headroom)
        self.comm = comm if comm is not None and comm.size > 1 else None
        self._rank, self._size = (comm.rank, comm.size) if self.comm is not None else (0, 1)
        self.n_builds = self.n_extends = self.n_calls = 0
        self.t_build = 0.0
        self.mode = None
        self._margin = 0.0
        self._real_ids = _NO_IDS
        self._extra_planes = plane_table("plane_strain", planes)
        self.planes = NO_PLANES
        z2, z1 = np.zeros((0, 2)), np.zeros(0)
        self._set((_NO_IDS, _NO_IDS, _NO_ROWS, _NO_ROWS), (z2, z1, z2, z1), _NO_IDS, -1.0)

    def _set(self, pairs, reference, ghost_ids, radius) -> None:
        self.pairs, self.reference, self.ghost_ids = pairs, reference, ghost_ids
        self.limits = (float(radius), self.support)

    @property
    def radius(self) -> float:
        return self.limits[0]

    @property
    def pairs_i(self) -> IntArray:
        return self.pairs[0]

    @property
    def pairs_j(self) -> IntArray:
        return self.pairs[1]

    @property
    def mirror_real(self) -> IntArray:
        return self.pairs[2]

    @property
    def mirror_ghost(self) -> IntArray:
        return self.pairs[3]

    @property
    def n_candidates(self) -> int:
        return int(self.pairs[0].shape[0])

    def stale(self, x_real, h_real, x_ghost, h_ghost, ghost_ids) -> bool:
        """Whether the list must be extended or rebuilt for these points."""
        return bool(list_stale(self.reference, self.ghost_ids, self.limits, x_real, h_real,
                               x_ghost, h_ghost, ghost_ids))

    def update(self, x_real: Array, h_real: Array, mode: str, x_ghost: Array | None = None,
               h_ghost: Array | None = None, ghost_ids: IntArray | None = None,
               real_ids: IntArray | None = None) -> bool:
        """Bring the list up to date for these points; True if it changed (extended or
        rebuilt). ``real_ids`` (the particles' ids) and ``ghost_ids`` let the list follow
        appended particles and changing ghosts without a rebuild."""
        check_mode(mode)
        x_real = np.ascontiguousarray(x_real, dtype=np.float64)
        h_real = np.ascontiguousarray(h_real, dtype=np.float64)
        x_ghost = np.zeros((0, 2)) if x_ghost is None else np.ascontiguousarray(x_ghost, float)
        h_ghost = np.zeros(0) if h_ghost is None else np.ascontiguousarray(h_ghost, float)
        gid = _NO_IDS if ghost_ids is None else np.ascontiguousarray(ghost_ids, np.int64)
        rid = _NO_IDS if real_ids is None else np.ascontiguousarray(real_ids, np.int64)
        if mode == self.mode and not self.stale(x_real, h_real, x_ghost, h_ghost, gid):
            return False
        t0 = time.perf_counter()
        changed = (x_real.shape[0] != self.reference[0].shape[0]
                   or not np.array_equal(gid, self.ghost_ids))
        if mode == self.mode and changed and rid.size and self._extend(
                x_real, h_real, x_ghost, h_ghost, rid, gid):
            self.t_build += time.perf_counter() - t0
            if not self.stale(x_real, h_real, x_ghost, h_ghost, gid):
                return True
            t0 = time.perf_counter()
        self._build(mode, x_real, h_real, x_ghost, h_ghost, gid, rid)
        self.t_build += time.perf_counter() - t0
        return True

    def _extend(self, x_real, h_real, x_ghost, h_ghost, real_ids, ghost_ids) -> bool:
        ok, pairs, ref = extend_list(
            self.pairs, self.reference, (self._real_ids, real_ids, self.ghost_ids, ghost_ids),
            self.limits, (x_real, h_real, x_ghost, h_ghost), self._margin, self.planes,
            self._rank, self._size)
        if not ok:
            return False
        self._set(pairs, ref, ghost_ids.copy(), self.radius)
        self._real_ids = real_ids.copy()
        self.n_extends += 1
        return True

    def _build(self, mode, x_real, h_real, x_ghost, h_ghost, ghost_ids, real_ids) -> None:
        hmax = max(float(h_real.max(initial=0.0)), float(h_ghost.max(initial=0.0)))
        radius = self.support * hmax * (1.0 + self.skin + self.headroom)
        planes = plane_table(mode, self._extra_planes)
        mr = mirror_rows(x_real, 0, planes, radius)
        mg = mirror_rows(x_ghost, 0, planes, radius)
        xe = extended_points(x_real, x_ghost, mr, mg, planes)
        ok = np.isfinite(xe).all(axis=1)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise FloatingPointError(
                f"neighbour search: point {k} of the extended set (reals first, then mirrors "
                f"and ghosts) has the non-finite position {xe[k].tolist()} m (an unstable "
                f"run?)")
        self._margin = self.skin * self.support * hmax
        reach_r = self.support * h_real + self._margin
        reach_g = self.support * h_ghost + self._margin
        pi, pj = pairs_within_reach(xe, extended_values(reach_r, reach_g, mr, mg),
                                    x_real.shape[0], _NO_MASK, 0.0,
                                    (self._rank, self._size, x_real.shape[0] + mr.shape[0]))
        self._set((pi, pj, mr, mg), (x_real.copy(), reach_r, x_ghost.copy(), reach_g),
                  ghost_ids.copy(), radius)
        self.mode, self.planes = mode, planes
        self._real_ids = real_ids.copy()
        self.n_builds += 1
