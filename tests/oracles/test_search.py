"""Oracles of the spatial searches (fesph_fenicsx.grid, fesph_fenicsx.sph.neighbours)
against brute force: every O(N·M) pair of points tested with the same comparison.

The searches bin points on a clamped cell grid and test only nearby candidates; a brute
force tests every pair. Both evaluate the same expression for a pair (d0·d0 + d1·d1 against
the squared limit, or the same barycentric coordinates), so the answers must be *equal*,
ties at the limit and points far outside the grid included: any difference is a missed or
spurious candidate, not round-off.

Pure rank-local work, except the neighbour list split over the ranks (collective); every
test runs on every rank.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import tie_point
from scipy.spatial import Delaunay

from fesph_fenicsx.grid import any_within, pairs_between, pairs_within_reach, points_in_cells
from fesph_fenicsx.sph import NeighbourSearch

NO_MASK = np.zeros(0, dtype=np.bool_)


def squared_distances(xa, xb):
    """(|xa_i − xb_j|²) as d0·d0 + d1·d1, the kernels' arithmetic."""
    d0 = xa[:, None, 0] - xb[None, :, 0]
    d1 = xa[:, None, 1] - xb[None, :, 1]
    return d0 * d0 + d1 * d1


def reach_pairs(x, reach, n, extra=0.0, new=None, split=(0, 1, None)):
    """Brute force of pairs_within_reach: (i, j), i < j, i < n, |xᵢ − xⱼ| < (ρᵢ + ρⱼ)/2 +
    extra, with a new point among them if ``new``; of the pairs with j < first ghost only
    those with i % size == rank; sorted by (i, j)."""
    N = x.shape[0]
    rank, size, first_ghost = split
    first_ghost = N if first_ghost is None else first_ghost
    lim = 0.5 * (reach[:n, None] + reach[None, :]) + extra
    near = squared_distances(x[:n], x) < lim * lim
    near &= np.arange(N)[None, :] > np.arange(n)[:, None]
    if new is not None:
        near &= new[:n, None] | new[None, :]
    i, j = np.nonzero(near)
    keep = (i % size == rank) | (j >= first_ghost)
    return i[keep], j[keep]


def layout(name: str, rng, R: float) -> np.ndarray:
    """Point clouds for the neighbour list: random, a lattice of spacing R/3 (pairs exactly
    at cell sides), clusters, a cloud with one far point (the grid clamps it into a border
    cell), one absurdly far (1e17: the frame shrinks to the central points), one point."""
    if name == "uniform":
        return rng.uniform(0.0, 5.0, (900, 2))
    if name == "lattice":
        g = np.arange(20) * (R / 3.0)
        return np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    if name == "clustered":
        return np.concatenate([rng.normal(c, 0.2, (150, 2)) for c in ((0, 0), (3, 1), (1, 4))])
    if name == "far_flung":
        return np.concatenate([rng.uniform(0.0, 2.0, (300, 2)), [[500.0, -300.0]]])
    if name == "very_far":
        return np.concatenate([rng.uniform(0.0, 2.0, (300, 2)), [[1e17, 0.0], [0.1, 1e17]]])
    return np.array([[1.0, 2.0]])


@pytest.mark.parametrize("name", ["uniform", "lattice", "clustered", "far_flung", "very_far",
                                  "one_point"])
def test_pairs_within_reach_equals_brute_force(name):
    """grid.pairs_within_reach (the neighbour-list builder) gives exactly the brute-force
    pairs within the mean reach, in (i, j) order, for each layout; and split over 2 or 3
    ranks (i % size == rank, ghost pairs kept by every rank) the same pairs' shares."""
    rng = np.random.default_rng(21)
    R = 0.33
    x = np.ascontiguousarray(layout(name, rng, R))
    N = x.shape[0]
    n = max(1, (2 * N) // 3)
    reach = rng.uniform(0.5 * R, R, N)
    want = reach_pairs(x, reach, n)
    got = pairs_within_reach(x, reach, n, NO_MASK, 0.0, (0, 1, N))
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert name == "one_point" or want[0].size > N // 2
    first_ghost = (n + N) // 2  # the points after it count as ghosts for the split
    for size in (2, 3):
        for rank in range(size):
            split = (rank, size, first_ghost)
            got = pairs_within_reach(x, reach, n, NO_MASK, 0.0, split)
            want = reach_pairs(x, reach, n, split=split)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])


@pytest.mark.parametrize("extra", [0.0, 0.05])
def test_pairs_within_reach_of_new_points_equals_brute_force(extra):
    """Reaches that vary fourfold across the cloud (a graded mesh's ghosts beside fine
    particles), and the pairs of a few new points only (within the mean reach + ``extra``,
    new ghosts included): equal to brute force pair for pair and in order, also split."""
    rng = np.random.default_rng(5)
    N, n = 700, 450
    x = rng.uniform(0.0, 3.0, (N, 2))
    reach = 0.1 + 0.3 * x[:, 0] / 3.0 + rng.uniform(0.0, 0.02, N)  # 0.1 .. 0.42
    new = np.zeros(N, dtype=bool)
    new[rng.choice(N, 25, replace=False)] = True
    assert new[n:].any()
    for split in ((0, 1, N), (0, 3, 600), (1, 3, 600), (2, 3, 600)):
        got = pairs_within_reach(x, reach, n, NO_MASK, 0.0, split)
        want = reach_pairs(x, reach, n, split=split)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        got = pairs_within_reach(x, reach, n, new, extra, split)
        want = reach_pairs(x, reach, n, extra, new, split)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert 0 < want[0].size


#: Symmetry planes (k, c, s) of the walk tests besides the axis: z = 0 below the points, and
#: r = 2.1 cm beside them (the points on its low side; the far point lies past it).
PLANES = np.array([[1.0, 0.0, 1.0], [0.0, 2.1e-2, -1.0]])


def table(mode, planes):
    """The planes of a list: the axis first in axisymmetric mode, then ``planes``."""
    axis = [[0.0, 0.0, 1.0]] if mode == "axisymmetric" else []
    return np.array(axis + [list(p) for p in planes], dtype=float).reshape(-1, 3)


def image(x, row, planes):
    """The positions of the points x reflected across the planes of an image row
    (source, plane, second plane or −1)."""
    y = np.array(x, dtype=float, copy=True)
    for p in row[1:]:
        if p >= 0:
            k, c = int(planes[p][0]), planes[p][1]
            y[..., k] = 2.0 * c - y[..., k]
    return y


def extended(x, xg, mr, mg, planes):
    """Real, mirrored real, ghost, mirrored ghost positions (mr, mg: image rows)."""
    return np.concatenate([x] + [image(x[r[0]], r, planes)[None] for r in mr]
                          + [xg] + [image(xg[r[0]], r, planes)[None] for r in mg]
                          ).reshape(-1, 2)


def labels(x, xg, mr, mg):
    """A label (kind, image row) per extended point, so that pair sets compare across
    indexings."""
    return ([("r", k) for k in range(x.shape[0])] + [("mr", tuple(int(v) for v in r))
                                                     for r in mr]
            + [("g", k) for k in range(xg.shape[0])] + [("mg", tuple(int(v) for v in r))
                                                        for r in mg])


def active_labels(x, h, xg, hg, search, support):
    """The label pairs of the listed pairs with |xᵢⱼ| < κ h_ij."""
    mr, mg, planes = search.mirror_real, search.mirror_ghost, search.planes
    i, j = search.pairs_i, search.pairs_j
    xe = extended(x, xg, mr, mg, planes)
    he = np.concatenate([h, h[mr[:, 0]], hg, hg[mg[:, 0]]])
    lab = labels(x, xg, mr, mg)
    d = xe[i] - xe[j]
    keep = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] < (support * 0.5 * (he[i] + he[j])) ** 2
    return {frozenset((lab[a], lab[b])) for a, b in zip(i[keep], j[keep])}


def every_image(x, planes):
    """The image rows of every point on each plane's side, across one plane and across each
    pair of perpendicular planes."""
    rows = []
    for k in range(x.shape[0]):
        on = [p for p in range(len(planes))
              if planes[p][2] * (x[k, int(planes[p][0])] - planes[p][1]) >= 0.0]
        for a in on:
            rows.append((k, a, -1))
            rows += [(k, a, b) for b in on if b > a and planes[a][0] != planes[b][0]]
    return np.array(rows, dtype=np.int64).reshape(-1, 3)


def brute_labels(mode, x, h, xg, hg, support, planes=()):
    """Brute force over real + every mirror + ghosts: the label pairs with a real side and
    |xᵢⱼ| < κ h_ij."""
    n = x.shape[0]
    tab = table(mode, planes)
    every, every_g = every_image(x, tab), every_image(xg, tab)
    xe = extended(x, xg, every, every_g, tab)
    he = np.concatenate([h, h[every[:, 0]], hg, hg[every_g[:, 0]]])
    lab = labels(x, xg, every, every_g)
    lim = support * 0.5 * (he[:n, None] + he[None, :])
    near = squared_distances(xe[:n], xe) < lim * lim
    near &= np.arange(xe.shape[0])[None, :] > np.arange(n)[:, None]
    i, j = np.nonzero(near)
    return {frozenset((lab[a], lab[b])) for a, b in zip(i, j)}


def test_neighbour_list_build_equals_brute_force(mode, comm):
    """Collective. A NeighbourSearch build: its mirrors are the points with r < R, and its
    candidate pairs exactly the brute-force pairs of the extended set within
    (ρᵢ + ρⱼ)/2, ρ = κh + skin κ max h (ghosts, mirrors and a far particle included); with
    ``comm`` the ranks' lists are disjoint and together that list."""
    rng = np.random.default_rng(2)
    n, ng, L, skin, support = 300, 60, 2.0e-2, 0.2, 2.0
    x = rng.uniform(0.0, L, (n, 2))
    x[-1] = (40 * L, 3 * L)
    h = rng.uniform(0.5e-3, 1.5e-3, n)
    xg, hg = rng.uniform(0.0, L, (ng, 2)), rng.uniform(0.5e-3, 1.5e-3, ng)
    gid = np.arange(ng) * 3 + 1
    search = NeighbourSearch(support=support, skin=skin)
    built = search.update(x, h, mode, xg, hg, gid)
    split = NeighbourSearch(support=support, skin=skin, comm=comm)
    split.update(x, h, mode, xg, hg, gid)
    parts = comm.allgather((split.pairs_i, split.pairs_j))  # (collective first)
    assert built
    mr, mg = search.mirror_real, search.mirror_ghost
    if mode == "axisymmetric":
        np.testing.assert_array_equal(mr[:, 0], np.flatnonzero(x[:, 0] < search.radius))
        np.testing.assert_array_equal(mg[:, 0], np.flatnonzero(xg[:, 0] < search.radius))
        assert mr.size and mg.size and (mr[:, 1:] == [0, -1]).all()
    else:
        assert mr.size == mg.size == 0
    hmax = max(h.max(), hg.max())
    margin = skin * support * hmax
    reach = np.concatenate([support * h + margin, (support * h + margin)[mr[:, 0]],
                            support * hg + margin, (support * hg + margin)[mg[:, 0]]])
    xe = extended(x, xg, mr, mg, search.planes)
    want = reach_pairs(xe, reach, n)
    np.testing.assert_array_equal(search.pairs_i, want[0])
    np.testing.assert_array_equal(search.pairs_j, want[1])
    first_ghost = n + mr.shape[0]
    got = reach_pairs(xe, reach, n, split=(comm.rank, comm.size, first_ghost))
    np.testing.assert_array_equal(split.pairs_i, got[0])
    np.testing.assert_array_equal(split.pairs_j, got[1])
    # the real-real pairs are shared out, each ghost pair kept by every rank
    union = {(a, b) for pi, pj in parts for a, b in zip(pi.tolist(), pj.tolist())}
    assert union == set(zip(want[0].tolist(), want[1].tolist()))


@pytest.mark.parametrize("planes", [(), PLANES], ids=["axis-only", "planes"])
def test_neighbour_list_keeps_every_active_pair_over_a_random_walk(mode, planes):
    """Over a random walk of moves and growing smoothing lengths (a few particles of large
    h, many small ones growing), the list (reused or rebuilt) always holds every pair with
    |xᵢⱼ| < κ h_ij of the brute force over real particles, every mirror (across the axis,
    and with ``planes`` across each plane and at the corners) and the ghosts; it is reused
    on some steps and rebuilt on others."""
    rng = np.random.default_rng(11)
    n, ng, L, support = 250, 40, 2.0e-2, 2.0
    x = rng.uniform(0.0, L, (n, 2))
    h = np.where(rng.uniform(size=n) < 0.1, 1.5e-3, 0.5e-3)
    xg, hg = rng.uniform(0.0, L, (ng, 2)), np.full(ng, 0.5e-3)
    gid = np.arange(ng)
    search = NeighbourSearch(support=support, skin=0.2, planes=planes)
    reused = 0
    for _ in range(20):
        reused += not search.update(x, h, mode, xg, hg, gid)
        got = active_labels(x, h, xg, hg, search, support)
        assert got == brute_labels(mode, x, h, xg, hg, support, planes)
        x = np.abs(x + rng.normal(0.0, 0.02e-3, x.shape))
        xg = np.abs(xg + rng.normal(0.0, 0.02e-3, xg.shape))
        grow = (rng.uniform(size=n) < 0.2) & (h < 1e-3)
        h = np.where(grow, h * rng.uniform(1.0, 1.25, n), h)
    assert 0 < reused < 20 and search.n_builds > 1


def test_any_within_equals_brute_force():
    """grid.any_within equals brute force (strict d < dist): uniform, strip-like and
    clustered clouds of few points (the direct comparison) and many (the binned one),
    queries inside and far outside, distances from tiny to larger than the cloud, a far
    outlier in the cloud, no points and dist 0."""
    rng = np.random.default_rng(6)
    q = np.concatenate([rng.uniform(-0.2, 1.2, (500, 2)), [[1e9, 0.5], [-1e9, -1e9]]])
    for n_pts in (3, 8, 2000):
        clouds = [rng.uniform(0.0, 1.0, (n_pts, 2)),
                  np.column_stack([rng.uniform(0.0, 1e-3, n_pts), rng.uniform(0.0, 1.0, n_pts)]),
                  np.repeat(rng.uniform(0.0, 1.0, (max(n_pts // 50, 1), 2)), 50, axis=0)[:n_pts]
                  + rng.normal(0.0, 1e-3, (n_pts, 2))]
        clouds.append(np.vstack([clouds[0], [[10.0, -3.0]]]))
        for pts in clouds:
            pts = np.ascontiguousarray(pts)
            d2 = squared_distances(q, pts)
            for dist in (1e-6, 3e-4, 0.02, 0.3, 5.0):
                want = (d2 < dist * dist).any(axis=1)
                np.testing.assert_array_equal(any_within(q, pts, dist), want)
                few = np.ascontiguousarray(q[:3])  # 3 queries: direct for the small clouds
                np.testing.assert_array_equal(any_within(few, pts, dist), want[:3])
    assert not any_within(q, np.zeros((0, 2)), 1.0).any()
    assert not any_within(q, np.ascontiguousarray(q), 0.0).any()  # nothing is closer than 0


def test_any_within_distance_ties():
    """Points an ulp or so closer than ``dist`` (and exactly at ``dist``, not closer) from a
    query, along x and y, in binned clouds (queries × points > 4096), with grid cells of
    side ≈ dist whose edges fall between them: found exactly when brute force finds them."""
    rng = np.random.default_rng(7)
    found = ties = 0
    for trial in range(400):
        dist, x0, _, p = tie_point(rng, trial)
        qx = p + dist
        for _ in range(int(rng.integers(0, 6))):
            qx = np.nextafter(qx, -np.inf)
        axis = trial % 4 // 2  # along x or along y
        pts = np.column_stack([np.full(80, x0), np.linspace(10.0, 20.0, 80) * dist])
        pts[1] = (p, 0.0)
        queries = np.column_stack([np.full(60, x0 + 40 * dist), np.linspace(0, 5, 60) * dist])
        queries[0] = (qx, 0.0)
        if axis:
            pts, queries = pts[:, ::-1].copy(), queries[:, ::-1].copy()
        want = (squared_distances(queries, pts) < dist * dist).any(axis=1)
        np.testing.assert_array_equal(any_within(queries, pts, dist), want)
        close = (qx - p) ** 2
        ties += abs(close - dist * dist) < 8 * np.finfo(float).eps * dist * dist
        found += bool(want[0])
    assert ties > 100 and 0 < found < 400  # near the limit, on both sides of it


def test_pairs_between_equals_brute_force():
    """grid.pairs_between (|xa − xb| ≤ r) gives exactly the brute-force pair set, ordered by
    b: equal coordinates, duplicate points, a shared point, a pair r apart, many pairs per
    point, a far outlier on either side."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        xa = rng.uniform(0.0, 1.0, (300, 2))
        xa[:40, 0] = 0.5  # a column of equal coordinates
        xa[40:50] = xa[50:60]  # duplicates
        xa[-1] = (1e6, -1e6)
        xb = rng.uniform(0.0, 1.0, (25, 2))
        xb[0] = xa[0]
        xb[1] = xa[41] + (0.05, 0.0)  # exactly r away for r = 0.05 (up to rounding)
        xb[-1] = (-1e5, 3.0)
        xa, xb = np.ascontiguousarray(xa), np.ascontiguousarray(xb)
        d2 = squared_distances(xa, xb)
        for r in (1e-9, 0.05, 0.4, 3.0):
            a, b = pairs_between(xa, xb, r)
            jb, ja = np.nonzero((d2 <= r * r).T)  # by b, then a
            np.testing.assert_array_equal(b, jb)
            np.testing.assert_array_equal(np.sort(a), np.sort(ja))
            assert set(zip(a.tolist(), b.tolist())) == set(zip(ja.tolist(), jb.tolist()))
            assert np.all(np.diff(b) >= 0)


def test_pairs_between_at_zero_radius_keeps_coincident_points():
    """|xa − xb| ≤ 0 holds for coincident points: the docstring's pair set at r = 0."""
    xa = np.array([[0.0, 0.0], [1.0, 1.0]])
    xb = np.array([[1.0, 1.0]])
    a, b = pairs_between(xa, xb, 0.0)
    assert a.tolist() == [1] and b.tolist() == [0]


def in_triangles(pts, x, cells, tol=-1e-12):
    """Brute force of points_in_cells: every point against every given triangle, with the
    kernel's barycentric coordinates (same expressions, same order)."""
    a, b, c = (x[cells[:, k]] for k in range(3))
    ax, ay, bx, by, cx, cy = a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1]
    px, py = pts[:, None, 0], pts[:, None, 1]
    d = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / d
    l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / d
    return ((l1 >= tol) & (l2 >= tol) & (1.0 - l1 - l2 >= tol)).any(axis=1)


def test_points_in_cells_equals_brute_force():
    """grid.points_in_cells equals the test of every (point, triangle) pair of a random
    Delaunay mesh:
    random points inside and out, the vertices and edge midpoints (on cell boundaries, the
    barycentric ties), far outliers; all cells (active of length 0), random active subsets
    and none."""
    rng = np.random.default_rng(44)
    x = np.ascontiguousarray(rng.uniform(0.0, 1.0, (40, 2)))
    cells = np.ascontiguousarray(Delaunay(x).simplices, dtype=np.int64)
    edge_mid = 0.5 * (x[cells[:, 0]] + x[cells[:, 1]])
    pts = np.ascontiguousarray(np.concatenate(
        [rng.uniform(-0.2, 1.2, (500, 2)), x, edge_mid, [[1e6, 0.5], [0.5, -1e7]]]))
    want = in_triangles(pts, x, cells)
    assert 0 < want.sum() < pts.shape[0]
    np.testing.assert_array_equal(points_in_cells(pts, x, cells, NO_MASK), want)
    for keep in (1.0, 0.6, 0.1, 0.0):
        active = rng.uniform(size=cells.shape[0]) < keep
        want = in_triangles(pts, x, cells[active])
        np.testing.assert_array_equal(points_in_cells(pts, x, cells, active), want)
        assert keep == 0.0 or 0 < want.sum()
    assert points_in_cells(np.zeros((0, 2)), x, cells, NO_MASK).shape == (0,)
