"""Tests of the search caches of the coupled step: VerletPairs, candidate-based contact search,
the compiled cell helpers and the ghost-cell Verlet list (GhostSearch) in a coupled run."""

from __future__ import annotations

import types

import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial import Delaunay

from fesph_fenicsx import Settings, Simulation, constitutive
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.conversion import points_in_triangles
from fesph_fenicsx.interface import (
    VerletPairs,
    _any_point_within_sweep,
    _cell_h,
    _ghost_append_kernel,
    _ghost_append_numpy,
    _ghost_fields,
    _ghost_list_test,
    _ghost_reach,
    _max_cell_h,
    any_point_within,
    contact_search_radius,
    fe_ghosts,
    find_contacts,
    ghost_ids,
    ghost_owner,
    owned_nodes_among,
    pairs_within,
    points_in_active_cells,
    points_in_cells,
    segment_geometry,
    sliding_surface_candidates,
)
from fesph_fenicsx.sph import NU, SPHOptions

SEED = 20240611


def pair_set(a, b) -> set[tuple[int, int]]:
    return set(zip(np.asarray(a).tolist(), np.asarray(b).tolist()))


def close_pairs(xa, xb, radius) -> set[tuple[int, int]]:
    """Brute force, O(N·M): every (i, j) with |xa_i − xb_j| < radius."""
    d = np.linalg.norm(xa[:, None, :] - xb[None, :, :], axis=2)
    return pair_set(*np.nonzero(d < radius))


def jiggle(rng, x, step):
    """Every point moved by a random vector of length ≤ ``step``."""
    ang = rng.uniform(0.0, 2.0 * np.pi, x.shape[0])
    r = step * rng.uniform(0.0, 1.0, x.shape[0])
    return x + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)


# --------------------------------------------------------------------------------------------
# VerletPairs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_pairs_within_equals_the_tree_search(seed):
    """pairs_within gives the pair set of cKDTree.sparse_distance_matrix (distance <= r),
    including points at the same first coordinate, duplicates and many pairs per point."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    xa = rng.uniform(0.0, 1.0, (300, 2))
    xa[:40, 0] = 0.5  # a column of equal sort keys
    xa[40:50] = xa[50:60]  # duplicates
    xb = rng.uniform(0.0, 1.0, (20, 2))
    xb[0] = xa[0]
    for r in (0.0, 0.05, 0.4):
        a, b = pairs_within(xa, xb, r)
        m = cKDTree(xa).sparse_distance_matrix(cKDTree(xb), r, output_type="ndarray")
        want = set(zip(m["i"].tolist(), m["j"].tolist()))
        assert set(zip(a.tolist(), b.tolist())) == want and a.size == len(want)


def test_owned_nodes_among_matches_isin():
    rng = np.random.default_rng(3)
    g = rng.permutation(200)
    fe = types.SimpleNamespace(global_node=g, n_owned_nodes=150)
    for gids in (np.zeros(0, dtype=np.int64), np.array([5]), np.unique(rng.integers(0, 260, 90))):
        want = np.flatnonzero(np.isin(g[:150], gids))
        assert np.array_equal(owned_nodes_among(fe, gids), want)


def test_verlet_pairs_cover_close_pairs_over_random_moves():
    """Pairs always cover the brute-force close pairs; a build gives those within (1+skin)·R."""
    rng = np.random.default_rng(SEED)
    radius, skin = 0.1, 0.25
    xa, xb = rng.uniform(0.0, 1.0, (300, 2)), rng.uniform(0.0, 1.0, (200, 2))
    vp = VerletPairs(skin=skin)
    builds_before = 0
    for it in range(60):
        xa = jiggle(rng, xa, 0.004)
        xb = jiggle(rng, xb, 0.004)
        if it % 17 == 16:  # now and then one point jumps far
            xa[rng.integers(xa.shape[0])] = rng.uniform(0.0, 1.0, 2)
        a, b = vp.pairs(xa, xb, radius)
        assert a.dtype == np.int64 and b.dtype == np.int64
        assert close_pairs(xa, xb, radius) <= pair_set(a, b)
        if vp.n_builds > builds_before:  # a build: the pairs within (1 + skin)·R
            build_r = (1.0 + skin) * radius
            assert (close_pairs(xa, xb, build_r * (1 - 1e-9)) <= pair_set(a, b)
                    <= close_pairs(xa, xb, build_r * (1 + 1e-9)))
        builds_before = vp.n_builds
    assert 1 < vp.n_builds < 30  # reused on most calls, rebuilt on some


def test_verlet_pairs_reuse_and_rebuild_triggers():
    """Reused for small moves; rebuilt on a far move, new key, new set size or large moved_b."""
    rng = np.random.default_rng(SEED + 1)
    radius, skin = 0.1, 0.25
    xa, xb = rng.uniform(0.0, 1.0, (150, 2)), rng.uniform(0.0, 1.0, (120, 2))
    vp = VerletPairs(skin=skin)
    vp.pairs(xa, xb, radius, key=0)
    assert vp.n_builds == 1
    # Small moves: cumulative displacement of each set ≤ 10 · 0.001 = 0.01 < skin·R/2.
    for _ in range(10):
        xa, xb = jiggle(rng, xa, 0.001), jiggle(rng, xb, 0.001)
        a, b = vp.pairs(xa, xb, radius, key=0)
        assert close_pairs(xa, xb, radius) <= pair_set(a, b)
    assert vp.n_builds == 1

    far = xa.copy()
    far[7] += 2.0 * skin * radius  # one point moves further than the skin
    vp.pairs(far, xb, radius, key=0)
    assert vp.n_builds == 2
    vp.pairs(far, xb, radius, key=0)
    assert vp.n_builds == 2

    vp.pairs(far, xb, radius, key=1)  # same points, new key
    assert vp.n_builds == 3

    a, b = vp.pairs(far[:-1], xb, radius, key=1)  # set a shrinks
    assert vp.n_builds == 4 and a.max() < far.shape[0] - 1
    xb1 = np.concatenate([xb, xb[:1]])
    a, b = vp.pairs(far[:-1], xb1, radius, key=1)  # set b grows
    assert vp.n_builds == 5
    assert close_pairs(far[:-1], xb1, radius) <= pair_set(a, b)

    vp.pairs(far[:-1], xb1, radius, key=1, moved_b=0.1 * skin * radius)  # within the skin
    assert vp.n_builds == 5
    vp.pairs(far[:-1], xb1, radius, key=1, moved_b=1.5 * skin * radius)  # past the skin
    assert vp.n_builds == 6

    vp.pairs(far[:-1], xb1, 1.5 * radius, key=1)  # a larger radius than the build covers
    assert vp.n_builds == 7


def test_compiled_verlet_candidates_follow_verlet_pairs():
    """_verlet_candidates (the list inside the one-rank slide step) makes the decisions of
    VerletPairs.pairs on the state VerletPairs.state gives and VerletPairs.adopt takes back:
    the same pairs, reference positions, build radius and build count over random moves, a
    far jump, key changes, set sizes that change and empty sets."""
    from fesph_fenicsx.interface import _verlet_candidates

    rng = np.random.default_rng(SEED + 15)
    radius, skin = 0.1, 0.25
    xa, xb = rng.uniform(0.0, 1.0, (150, 2)), rng.uniform(0.0, 1.0, (40, 2))
    ref, vp = VerletPairs(skin=skin), VerletPairs(skin=skin)
    reused = 0
    for it in range(40):
        xa, xb = jiggle(rng, xa, 0.003), jiggle(rng, xb, 0.003)
        key = it // 15
        if it == 7:
            xa[3] += 0.2  # far jump
        if it == 20:
            xa = xa[:-2]  # set a shrinks
        if it == 25:
            xb = np.concatenate([xb, xb[:1] + 0.01])  # set b grows
        r = radius * (1.0 + 0.01 * np.sin(it))
        if it in (30, 31):
            xa_, xb_ = (np.zeros((0, 2)), xb) if it == 30 else (xa, np.zeros((0, 2)))
        else:
            xa_, xb_ = xa, xb
        a, b = ref.pairs(xa_, xb_, r, key=key)
        rebuilt, *state = _verlet_candidates(xa_, xb_, r, *vp.state(key))
        if rebuilt:
            vp.adopt(key, *state)
        else:
            reused += 1
            assert state[0] is vp.a and state[1] is vp.b
        assert vp.n_builds == ref.n_builds, it
        assert np.array_equal(vp.a, a) and np.array_equal(vp.b, b)
        assert vp._radius == ref._radius
        assert np.array_equal(vp._xa0, ref._xa0) and np.array_equal(vp._xb0, ref._xb0)
    assert reused > 10 and ref.n_builds > 5


def test_verlet_pairs_empty_sets_and_bad_skin():
    """An empty point set gives no pairs, and a negative skin raises ValueError."""
    rng = np.random.default_rng(SEED + 2)
    x = rng.uniform(0.0, 1.0, (20, 2))
    empty = np.zeros((0, 2))
    vp = VerletPairs()
    for xa, xb in ((empty, x), (x, x), (x, empty), (empty, empty)):
        a, b = vp.pairs(xa, xb, 0.3)
        if xa.shape[0] and xb.shape[0]:
            assert a.size > 0
        else:
            assert a.size == 0 and b.size == 0
    with pytest.raises(ValueError, match="skin"):
        VerletPairs(skin=-0.1)


# --------------------------------------------------------------------------------------------
# find_contacts with candidates
# --------------------------------------------------------------------------------------------


def star_polygon(rng, ns=60):
    """A random wavy closed polygon, segments counter-clockwise (body on the left)."""
    th = np.sort(rng.uniform(0, 2 * np.pi, ns))
    rad = 1.0 + 0.2 * rng.uniform(-1, 1, ns)
    xn = np.stack([rad * np.cos(th), rad * np.sin(th)], axis=1)
    seg = np.stack([np.arange(ns), np.roll(np.arange(ns), -1)], axis=1)
    return xn, seg


@pytest.mark.parametrize("depth", [{"depth_fraction": 0.5}, {"max_depth": 0.08}])
def test_find_contacts_with_verlet_candidates_matches_tree_search(depth):
    """Verlet candidates over segment midpoints give exactly the k-d tree search's Contacts."""
    rng = np.random.default_rng(SEED + 3)
    xn, seg = star_polygon(rng)
    xs = rng.uniform(-1.4, 1.4, (2000, 2))
    xi_tol = 1e-6
    vp = VerletPairs()
    total = 0
    for _ in range(12):
        xs = jiggle(rng, xs, 0.003)
        xn = jiggle(rng, xn, 0.002)
        length, _, _ = segment_geometry(seg, xn)
        dmax = (np.full(seg.shape[0], depth["max_depth"]) if "max_depth" in depth
                else depth["depth_fraction"] * length)
        radius = contact_search_radius(length, dmax, xi_tol)
        mid = 0.5 * (xn[seg[:, 0]] + xn[seg[:, 1]])
        pairs = vp.pairs(xs, mid, radius)
        ref = find_contacts(xs, seg, xn, xi_tol=xi_tol, **depth)
        got = find_contacts(xs, seg, xn, xi_tol=xi_tol, candidates=pairs, **depth)
        for name in ref._fields:
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
        total += ref.slave.size
    assert total > 12 * 30  # the comparison is not between empty results
    assert vp.n_builds < 12  # and the candidate list was reused on some steps


# --------------------------------------------------------------------------------------------
# points_in_cells, points_in_active_cells
# --------------------------------------------------------------------------------------------


@pytest.fixture
def random_triangles():
    """A small Delaunay mesh of random points: vertex positions (float64) and cells (int64)."""
    rng = np.random.default_rng(SEED + 4)
    x = np.ascontiguousarray(rng.uniform(0.0, 1.0, (40, 2)), dtype=np.float64)
    cells = np.ascontiguousarray(Delaunay(x).simplices, dtype=np.int64)
    return x, cells, rng


def test_points_in_cells_matches_points_in_triangles(random_triangles):
    """points_in_cells (all pairs, or centroid candidates) agrees with points_in_triangles."""
    x, cells, rng = random_triangles
    edge_mid = 0.5 * (x[cells[:, 0]] + x[cells[:, 1]])
    pts = np.ascontiguousarray(np.concatenate(
        [rng.uniform(-0.2, 1.2, (500, 2)), x, edge_mid]), dtype=np.float64)
    ref = points_in_triangles(pts, x[cells])
    assert 0 < ref.sum() < pts.shape[0]
    n_p, n_c = pts.shape[0], cells.shape[0]
    pt = np.repeat(np.arange(n_p, dtype=np.int64), n_c)
    cell = np.tile(np.arange(n_c, dtype=np.int64), n_p)
    np.testing.assert_array_equal(points_in_cells(pts, x, cells, pt, cell), ref)

    idx = np.arange(n_c, dtype=np.int64)
    cen = x[cells].mean(axis=1)
    size = np.linalg.norm(x[cells] - cen[:, None, :], axis=2).max()
    pt, k = VerletPairs().pairs(pts, cen, size * (1.0 + 1e-9))
    np.testing.assert_array_equal(points_in_cells(pts, x, cells, pt, idx[k]), ref)


def test_points_in_active_cells_matches_all_pairs(random_triangles):
    """points_in_active_cells (the bounding-box sweep over sorted points) gives the
    all-pairs points_in_cells answer over the active cells, vertices and edge midpoints
    (points on cell boundaries) included."""
    x, cells, rng = random_triangles
    edge_mid = 0.5 * (x[cells[:, 0]] + x[cells[:, 1]])
    pts = np.ascontiguousarray(np.concatenate(
        [rng.uniform(-0.2, 1.2, (500, 2)), x, edge_mid]), dtype=np.float64)
    n_p = pts.shape[0]
    for keep in (1.0, 0.6, 0.0):
        active = rng.uniform(size=cells.shape[0]) < keep
        act = np.flatnonzero(active).astype(np.int64)
        pt = np.repeat(np.arange(n_p, dtype=np.int64), act.size)
        cell = np.tile(act, n_p)
        ref = points_in_cells(pts, x, cells, pt, cell)
        got = points_in_active_cells(pts, x, cells, active)
        np.testing.assert_array_equal(got, ref)
        assert keep == 0.0 or 0 < ref.sum() < n_p
    assert points_in_active_cells(np.zeros((0, 2)), x, cells, active).shape == (0,)


def test_any_point_within_matches_brute_force():
    rng = np.random.default_rng(SEED + 5)
    pts = rng.uniform(0.0, 1.0, (300, 2))
    q = rng.uniform(-0.1, 1.1, (400, 2))
    for dist in (0.0, 0.01, 0.05, 2.0):
        d = np.linalg.norm(q[:, None, :] - pts[None, :, :], axis=2)
        np.testing.assert_array_equal(any_point_within(q, pts, dist), (d < dist).any(axis=1))
    assert not any_point_within(q, np.zeros((0, 2)), 1.0).any()


@pytest.mark.parametrize("n_pts", [3, 16, 17, 2000])
def test_any_point_within_binned_matches_sweep_and_brute_force(n_pts):
    """The binned search (and its direct test for a few points) against the sorted sweep and
    brute force: uniform, strip-like (a crater's particles along the axis) and clustered
    clouds, queries inside and far outside, distances from tiny to larger than the cloud."""
    rng = np.random.default_rng(SEED + 6)
    clouds = [rng.uniform(0.0, 1.0, (n_pts, 2)),
              np.column_stack([rng.uniform(0.0, 1e-3, n_pts), rng.uniform(0.0, 1.0, n_pts)]),
              np.repeat(rng.uniform(0.0, 1.0, (max(n_pts // 50, 1), 2)), 50, axis=0)[:n_pts]
              + rng.normal(0.0, 1e-3, (n_pts, 2))]
    q = np.concatenate([rng.uniform(-0.2, 1.2, (500, 2)), [[1e9, 0.5], [-1e9, -1e9]]])
    for pts in clouds:
        for dist in (1e-6, 3e-4, 0.02, 0.3, 5.0):
            d = np.linalg.norm(q[:, None, :] - pts[None, :, :], axis=2)
            got = any_point_within(q, pts, dist)
            np.testing.assert_array_equal(got, (d < dist).any(axis=1))
            np.testing.assert_array_equal(got, _any_point_within_sweep(q, pts, dist))
    bad = clouds[0].copy()
    bad[0] = np.nan  # a broken cloud falls back to the sweep (no crash, the finite points count)
    np.testing.assert_array_equal(any_point_within(q, bad, 0.02),
                                  _any_point_within_sweep(q, bad, 0.02))


def test_any_point_within_distance_ties_and_outliers():
    """Pairs closer than ``dist`` by an ulp or so, whose coordinates round into cells two
    apart on a grid of side exactly ``dist``, are still found; and a far outlier (which
    would stretch the grid) changes nothing: the binned search agrees with the sweep."""
    rng = np.random.default_rng(SEED + 7)
    ties = 0
    for trial in range(20000):
        dist = rng.uniform(0.01, 1.0)
        x0 = rng.uniform(-1.0, 1.0) if trial % 2 else 0.0
        k = int(rng.integers(1, 6))
        p = x0 + (k + 1) * dist
        for _ in range(int(rng.integers(0, 4))):
            p = np.nextafter(p, -np.inf)
        q = p + dist
        for _ in range(6):
            if (q - p) ** 2 < dist * dist and np.floor((q - x0) / dist) - k >= 2:
                break
            q = np.nextafter(q, -np.inf)
        if not ((q - p) ** 2 < dist * dist and int((p - x0) / dist) == k
                and np.floor((q - x0) / dist) - k >= 2):
            continue
        ties += 1
        pts = np.column_stack([np.full(20, x0), np.linspace(10.0, 20.0, 20) * dist])
        pts[1] = [p, 0.0]
        qq = np.array([[q, 0.0]])
        assert any_point_within(qq, pts, dist)[0], (dist, x0, p, q)
    assert ties > 10  # the construction does reach the rounding case
    pts = rng.uniform(0.0, 0.01, (3000, 2))
    q = rng.uniform(-0.001, 0.011, (2000, 2))
    for far in ([10.0, 0.0], [1.0, 1.0]):
        cloud = np.vstack([pts, [far]])
        np.testing.assert_array_equal(any_point_within(q, cloud, 1e-4),
                                      _any_point_within_sweep(q, cloud, 1e-4))


# --------------------------------------------------------------------------------------------
# GhostSearch in a coupled run
# --------------------------------------------------------------------------------------------


def cells_in_support(fe, particles, h_factor, support, pairwise=True):
    """Rank-local active cells whose centroid lies within κ(h_p + h_c)/2 of some particle
    (``pairwise``), or within κ(max h_p + max h_c)/2, the reach GhostSearch bounds."""
    act = np.flatnonzero(fe.active)
    if act.size == 0 or particles.n == 0:
        return np.zeros(0, dtype=np.int64)
    xc = fe.centroid()[act]
    hc = _cell_h(fe, act, h_factor)
    d = np.linalg.norm(xc[:, None, :] - particles.x[None, :, :], axis=2)
    if pairwise:
        near = d < support * 0.5 * (hc[:, None] + particles.h[None, :])
    else:
        near = d < support * 0.5 * (hc.max() + particles.h.max())
    return act[near.any(axis=1)]


@pytest.mark.parametrize("skin", [None, 0.005])
def test_ghost_search_covers_every_cell_in_a_particle_support(skin):
    """In a coupled Taylor run each rank's ghost list holds its cells in any particle support."""
    sph = SPHOptions() if skin is None else SPHOptions(skin=skin, ghost_skin=skin)
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                     Settings(method="coupled", end_time=12e-6, rest_fraction=None, sph=sph))
    while sim.particles.n == 0:
        sim.step()
        assert sim.n < 400, "no conversion in the first 400 steps"
    support, h_factor = sim.settings.sph.support, sim.settings.h_factor
    gs = sim.ghost_search
    # The skin-0.005 run has almost no margin: the reuse test must follow the displacement.
    builds0, steps, needed_total = gs.n_builds, 80, 0
    for _ in range(steps):
        sim.step()
        need = cells_in_support(sim.fe, sim.particles, h_factor, support)
        reach = cells_in_support(sim.fe, sim.particles, h_factor, support, pairwise=False)
        assert np.setdiff1d(need, gs.cells).size == 0, (sim.n, np.setdiff1d(need, gs.cells))
        assert np.setdiff1d(reach, gs.cells).size == 0, (sim.n, np.setdiff1d(reach, gs.cells))
        assert sim.fe.active[gs.cells].all()
        needed_total += need.size
    assert sim.comm.allreduce(needed_total) > 0  # some rank had cells to check
    assert sim.particles.n > 1  # more conversions came during the checked steps
    if skin is None:
        assert gs.n_builds - builds0 < steps // 2  # the list was reused on most steps
        assert sim.comm.allreduce(gs.n_appends) > 0  # and followed conversions in between


def test_ghost_list_test_equals_its_numpy_composition():
    """GhostSearch.update's compiled reuse test gives the reach κ(max h_p + max h_cell)/2,
    whether all listed cells are active and 2 d_max + d_ext + reach ≤ R exactly as the
    NumPy composition it replaces, on both sides of the bound and with a deactivated cell."""
    rng = np.random.default_rng(8)
    n_cells, n_p, n_n = 40, 25, 30
    area0 = rng.uniform(1e-8, 4e-8, n_cells)
    rho0 = np.full(n_cells, 7850.0)
    rho = rho0 * rng.uniform(0.9, 1.3, n_cells)
    active = rng.uniform(size=n_cells) > 0.2
    hp = rng.uniform(1e-4, 3e-4, n_p)
    xp0, xn0 = rng.uniform(0, 1e-2, (n_p, 2)), rng.uniform(0, 1e-2, (n_n, 2))
    cells = np.flatnonzero(active)[::2]
    for nu in (2.0, 3.0):
        h_cell = _max_cell_h(area0, rho0, rho, active, 1.5, nu) * (1.0 + 1e-12)
        reach_ref = 2.0 * 0.5 * (float(hp.max()) + h_cell)
        assert _ghost_reach(area0, rho0, rho, active, 1.5, nu, hp, 2.0) == reach_ref
        for step in (1e-6, 1e-5, 1e-4):
            xp = xp0 + rng.normal(scale=step, size=xp0.shape)
            xn = xn0 + rng.normal(scale=step, size=xn0.shape)
            d = max(np.sqrt((((xp - xp0) ** 2).sum(axis=1)).max()),
                    np.sqrt((((xn - xn0) ** 2).sum(axis=1)).max()))
            seen = set()
            for radius in (reach_ref + 2.0 * d + 2e-7, np.nextafter(reach_ref + 2.0 * d, 0.0)):
                for listed in (cells, np.append(cells, np.flatnonzero(~active)[:1])):
                    reach, all_active, fits = _ghost_list_test(
                        listed, active, area0, rho0, rho, 1.5, nu, hp, 2.0, xp, xp0, xn, xn0,
                        1e-7, radius)
                    assert reach == reach_ref
                    assert all_active == bool(active[listed].all())
                    assert fits == (2.0 * d + 1e-7 + reach_ref <= radius)
                    seen.add(bool(fits))
            assert seen == {True, False}


def test_ghost_fields_match_the_numpy_reference():
    """The compiled ghost data (the active candidates, node means, bulk sound speed, stress,
    h) equal their NumPy references (h: _cell_h) on a deformed coupled Taylor mesh,
    fe_ghosts' h and ids those of _cell_h and ghost_ids, and the largest ghost h (for the
    list's reach) the NumPy h to a few ulps (it takes the power once, of the largest h^ν)."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                     Settings(method="coupled", end_time=12e-6, rest_fraction=None))
    for _ in range(120):
        sim.step()
    fe, hf = sim.fe, sim.settings.h_factor
    st, par = fe.state, fe.par
    # every third cell and the first converted one (the partition decides which rank has it)
    cand = np.union1d(np.arange(fe.n_cells)[::3], np.flatnonzero(~fe.active)[:1])
    c, xg, vg, sg, f = _ghost_fields(
        fe.x, fe.v, fe.cells, cand, fe.active, fe.cell_mass, st.rho, st.p, st.q, st.sdev,
        par.rho0, par.c0, par.s, par.gamma0, fe.area0, hf, NU[fe.scene.mode])
    mg, rg, cg, pg, qg = f[:5]
    assert all(row.flags.c_contiguous for row in f)  # GhostSet fields are the rows
    assert np.array_equal(f[5], _cell_h(fe, c, hf))  # NumPy's eq. (2), to the bit
    assert np.array_equal(c, cand[fe.active[cand]])
    assert c.size > 0  # and on some rank some candidates were left out:
    assert sim.comm.allreduce(int((~fe.active[cand]).any())) > 0
    assert np.array_equal(xg, fe.node_mean(fe.x, c))
    assert np.array_equal(vg, fe.node_mean(fe.v, c))
    assert np.array_equal(mg, fe.cell_mass[c]) and np.array_equal(rg, st.rho[c])
    assert np.array_equal(cg, constitutive.bulk_sound_speed(st.rho[c], st.p[c], par.take(c)))
    assert np.array_equal(sg, st.sdev[c]) and np.array_equal(pg, st.p[c])
    assert np.array_equal(qg, st.q[c])
    gs = fe_ghosts(fe, cand, hf)
    mine = ghost_owner(gs.ids)[0] == fe.comm.rank
    assert np.array_equal(gs.ids[mine], ghost_ids(fe.comm.rank, c))
    assert np.array_equal(gs.h[mine], _cell_h(fe, c, hf))
    assert np.array_equal(gs.x[mine], xg) and np.array_equal(gs.sdev[mine], sg)
    act = np.flatnonzero(fe.active)
    np.testing.assert_allclose(
        _max_cell_h(fe.area0, par.rho0, st.rho, fe.active, hf, NU[fe.scene.mode]),
        _cell_h(fe, act, hf).max(), rtol=1e-14)  # a few ulps; GhostSearch adds 1e-12


# --------------------------------------------------------------------------------------------
# BoundaryTracker
# --------------------------------------------------------------------------------------------


def test_boundary_tracker_matches_a_fresh_boundary_for_random_regions():
    """The tracker's segments for a mask equal global_boundary_segments of that mask (same
    segments, orientation and order) on the Taylor mesh, serial and distributed; masks with
    holes, islands and no cell at all included."""
    from fesph_fenicsx.interface import BoundaryTracker, global_boundary_segments

    fe = Simulation(taylor_scene(MPI.COMM_WORLD, 1), Settings(method="fe")).fe
    tracker = BoundaryTracker(fe)
    rng = np.random.default_rng(SEED + MPI.COMM_WORLD.rank)
    for keep in (1.0, 0.97, 0.7, 0.3, 0.0):
        mask = rng.uniform(size=fe.n_cells) < keep
        got = tracker.segments(mask)
        want = global_boundary_segments(fe, mask)
        assert got.shape == want.shape and np.array_equal(got, want), keep
    n_all = MPI.COMM_WORLD.allreduce(fe.n_cells)
    # The whole bar: 2·(7 + 47) boundary edges of the 7 × 47 quads.
    assert tracker.segments(np.ones(fe.n_cells, bool)).shape == (2 * (7 + 47), 2)
    assert n_all == 658


def test_node_exchange_equals_gather_and_scatter_nodes():
    """NodeExchange's stored maps move the same values as gather_nodes / scatter_nodes
    (serial and distributed), for a random set of global nodes."""
    from fesph_fenicsx.interface import NodeExchange, gather_nodes, scatter_nodes

    comm = MPI.COMM_WORLD
    fe = Simulation(taylor_scene(comm, 1), Settings(method="fe")).fe
    rng = np.random.default_rng(SEED + 6)  # the same draw on every rank
    n_global = comm.allreduce(fe.n_owned_nodes)
    gids = np.unique(rng.choice(n_global, 60, replace=False)).astype(np.int64)
    fe.v[:] = 0.0
    fe.v[:, 0] = fe.global_node  # a node's value is its id: the same on every copy
    ex = NodeExchange(fe, gids)
    a, b = ex.gather(fe), gather_nodes(fe, gids)
    for name in ("gid", "x", "v", "m"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    x_new, v_new = a.x + 1.0, a.v * 2.0
    x0, v0 = fe.x.copy(), fe.v.copy()
    ex.scatter(fe, x_new, v_new)
    x1, v1 = fe.x.copy(), fe.v.copy()
    fe.x[:], fe.v[:] = x0, v0
    scatter_nodes(fe, b, x_new, v_new)
    assert np.array_equal(fe.x, x1) and np.array_equal(fe.v, v1)
    assert comm.allreduce(int((x1 != x0).any(axis=1).sum())) >= gids.size


class _AloneOfTwo:
    """A communicator that says it has two ranks but is alone (allgather gives this rank's
    part only): the general, distributed code paths run on one rank's data."""

    size, rank = 2, 0

    def allgather(self, obj):
        return [obj]


def _general(fe):
    """The FE fields of ``fe`` under a :class:`_AloneOfTwo` communicator."""
    return types.SimpleNamespace(comm=_AloneOfTwo(), global_node=fe.global_node,
                                 n_owned_nodes=fe.n_owned_nodes, cells=fe.cells,
                                 orientation=fe.orientation, x=fe.x, v=fe.v, mass=fe.mass)


def test_one_rank_boundary_tracker_equals_the_general_path():
    """On one rank BoundaryTracker.segments counts the edges in one compiled pass: the same
    segments (values, orientation, order, dtype) as its general allgather path, for random
    masks, the whole mesh and none; a mask of the wrong size is refused."""
    from fesph_fenicsx.interface import BoundaryTracker

    fe = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="fe")).fe
    fast, general = BoundaryTracker(fe), BoundaryTracker(_general(fe))
    rng = np.random.default_rng(SEED + 11)
    for keep in (1.0, 0.97, 0.7, 0.3, 0.02, 0.0):
        mask = rng.uniform(size=fe.n_cells) < keep
        got, want = fast.segments(mask), general.segments(mask)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got, want), keep
    with pytest.raises(ValueError, match="mask"):
        fast.segments(np.ones(fe.n_cells - 1, dtype=bool))


def test_one_rank_node_exchange_equals_the_general_path():
    """On one rank NodeExchange works out its maps in one compiled pass: the same mine,
    order, local and pos as its general path, its gather and positions move the same
    values, for random node sets (given mine or not, empty); nodes that do not cover gids
    raise the same ValueError."""
    from fesph_fenicsx.interface import NodeExchange, owned_nodes_among

    fe = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="fe")).fe
    fe.v[:] = np.arange(fe.v.size).reshape(-1, 2)
    rng = np.random.default_rng(SEED + 12)
    for size in (0, 1, 60, fe.n_nodes):
        gids = np.unique(rng.choice(fe.n_nodes, size, replace=False)).astype(np.int64)
        for mine in (None, owned_nodes_among(fe, gids)):
            a, b = NodeExchange(fe, gids, mine), NodeExchange(_general(fe), gids, mine)
            for name in ("gid", "mine", "order", "local", "pos"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name
            assert np.array_equal(a.rows, b.mine[b.order])
            ga, gb = a.gather(fe), b.gather(_general(fe))
            for name in ("gid", "x", "v", "m"):
                assert np.array_equal(getattr(ga, name), getattr(gb, name)), name
            assert np.array_equal(a.positions(fe), gb.x)
            assert np.array_equal(b.positions(_general(fe)), gb.x)
    gids = np.array([3, 5, 9], dtype=np.int64)
    local = owned_nodes_among(fe, gids)
    other = int(np.flatnonzero(~np.isin(fe.global_node, gids))[0])
    for bad in (local[:2], local[[0, 1, 1]], np.array([local[0], local[1], other])):
        for f in (fe, _general(fe)):
            with pytest.raises(ValueError, match="do not cover gids"):
                NodeExchange(f, gids, bad)


def test_one_rank_surface_equals_its_numpy_composition():
    """The one-pass slide-line surface of one rank equals Simulation._surface_segments' general
    composition (np.unique, NodeExchange, np.searchsorted, the symmetry-axis filter on the
    gathered positions) for the boundaries of random regions of the Taylor mesh, with nodes
    put on the axis and off it; with the mesh's global ids (numbered through a table) and
    with ids spread wide (sorted and looked up)."""
    from fesph_fenicsx.interface import BoundaryTracker, NodeExchange, _one_rank_surface

    fe = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="fe")).fe
    tracker = BoundaryTracker(fe)
    rng = np.random.default_rng(SEED + 13)
    tol = 1e-9
    dropped = 0
    for spread in (1, 1000):
        gn = fe.global_node * spread + 7  # (monotonic: the same order)
        general = types.SimpleNamespace(comm=_AloneOfTwo(), global_node=gn,
                                        n_owned_nodes=fe.n_owned_nodes)
        for keep in (1.0, 0.9, 0.5, 0.0):
            x = fe.x.copy()
            near = x[:, 0] < 0.3 * x[:, 0].max()
            x[near & (rng.uniform(size=fe.n_nodes) < 0.5), 0] = rng.choice([0.0, tol, -tol])
            seg_gid = tracker.segments(rng.uniform(size=fe.n_cells) < keep) * spread + 7
            for off_axis in (False, True):
                ok, gids, seg, *maps = _one_rank_surface(seg_gid, gn, fe.n_owned_nodes, x,
                                                         off_axis, tol)
                want_gids = np.unique(seg_gid)
                ex = NodeExchange(general, want_gids)
                want = np.searchsorted(want_gids, seg_gid).reshape(-1, 2)
                if off_axis and want.shape[0]:
                    on = np.abs(x[ex.mine][ex.order][:, 0]) <= tol
                    want = want[~(on[want[:, 0]] & on[want[:, 1]])]
                    dropped += int(seg_gid.shape[0] - want.shape[0])
                assert ok and np.array_equal(gids, want_gids)
                assert seg.dtype == want.dtype and np.array_equal(seg, want)
                for got, name in zip(maps, ("mine", "order", "local", "pos")):
                    assert np.array_equal(got, getattr(ex, name)), name
                assert np.array_equal(maps[4], ex.mine[ex.order])
    assert dropped > 0


def test_active_counts_match_numpy():
    from fesph_fenicsx.interface import active_counts

    rng = np.random.default_rng(SEED + 14)
    for n in (0, 1, 500):
        active, failed = rng.uniform(size=n) < 0.7, rng.uniform(size=n) < 0.2
        assert active_counts(active, failed) == (int(active.sum()),
                                                 int((active & ~failed).sum()))


def test_sliding_surface_candidates_match_the_node_classification():
    """The compiled sliding-surface test of the conversion candidates equals
    sliding_surface_cells over Simulation._surface_nodes (the readable two-step form), step
    by step through the conversions of a coupled Taylor run, for every cell past ε_conv and
    for all active cells."""
    from fesph_fenicsx.conversion import (
        count_conversion_candidates,
        sliding_surface_cells,
        sliding_surface_conversions,
    )

    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                     Settings(method="coupled", end_time=12e-6, rest_fraction=None))
    fe, checked, hits = sim.fe, 0, 0
    for _ in range(220):
        sim.step()
        if sim.n % 10:
            continue
        cand = (fe.active, fe.state.eps_p, fe.par.conversion_strain)
        for sel in (fe.active & (fe.state.eps_p >= fe.par.conversion_strain), fe.active):
            cells = np.flatnonzero(sel)
            ref = sliding_surface_cells(fe, sim._surface_nodes(fe.cells[cells]))[cells]
            got = sim._on_sliding_surface(cells)
            np.testing.assert_array_equal(got, ref)
            checked += cells.size
            hits += int(got.sum())
        # the one-call form of the conversion step: candidates, then those on the surface
        both = sliding_surface_conversions(*cand, *sim._surface_test_args())
        first = np.flatnonzero(cand[0] & (cand[1] >= cand[2]))
        assert count_conversion_candidates(*cand) == first.size
        assert both.dtype == np.int64
        np.testing.assert_array_equal(both, first[sim._on_sliding_surface(first)])
    assert sim.comm.allreduce(hits) > 0 and sim.particles.n > 0
    assert sim.comm.allreduce(checked) > hits


def test_sliding_surface_scan_equals_the_sorted_sweep():
    """The scan the sliding-surface test takes for a few cells gives the sorted sweep's
    answers, on random meshes and particles, with particles exactly dist away from nodes
    (not near) and exactly at the sweep's x range ends, flags and a wall."""
    rng = np.random.default_rng(SEED + 11)
    pts = rng.uniform(0.0, 1.0, (120, 2))
    cells = Delaunay(pts).simplices.astype(np.int64)
    wall_p, wall_n = np.array([[0.0, 0.05]]), np.array([[0.0, 1.0]])
    hits = 0
    for trial in range(40):
        dist = 0.02 + 0.03 * rng.uniform()
        px = rng.uniform(0.0, 1.0, (int(rng.integers(0, 80)), 2))
        nodes = rng.choice(pts.shape[0], 6)
        ties = np.concatenate([pts[nodes[:2]] + [dist, 0.0], pts[nodes[2:4]] - [0.0, dist],
                               pts[nodes[4:]] + [0.6 * dist, 0.8 * dist]])
        px = np.concatenate([px, ties])
        flagged = rng.uniform(size=pts.shape[0]) < 0.1
        for k in (1, 2, 3, 4, 20):
            cand = rng.choice(cells.shape[0], k, replace=False).astype(np.int64)
            args = (cand, cells, pts, flagged, wall_p, wall_n, 1e-9, px, dist)
            ref = sliding_surface_candidates(*args, 0)  # always the sorted sweep
            assert np.array_equal(sliding_surface_candidates(*args, 10**9), ref)
            assert np.array_equal(sliding_surface_candidates(*args), ref)
            hits += int(ref.sum())
    assert 0 < hits


def test_ghost_list_keeps_a_cell_that_closes_in_after_an_append():
    """GhostSearch after an append: a cell's nodes move out and back past their build
    positions while an appended particle, just beyond R from the centroid at the append,
    closes in (and its h grows 2 %): the cell must be a candidate then."""
    from types import SimpleNamespace as NS

    from fesph_fenicsx.interface import GhostSearch

    tri = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]])
    a0 = 0.045
    fe = NS(active=np.array([True]), area0=np.array([a0]), par=NS(rho0=np.array([1.0])),
            state=NS(rho=np.array([1.0])), scene=NS(mode="plane_strain"),
            cells=np.array([[0, 1, 2]]), x=tri.copy())
    fe.node_mean = lambda x, c: x[fe.cells[c]].mean(axis=1)
    hf = 1.0 / np.sqrt(a0)  # h of the cell = 1

    def particles(x, h):
        x = np.asarray(x, float)
        return NS(n=x.shape[0], x=x, h=np.asarray(h, float), id=np.arange(x.shape[0]))

    gs = GhostSearch(skin=0.1)
    far = [50.0, 0.0]
    assert gs.update(fe, particles([far], [1.0]), hf, 2.0).size == 0
    fe.x = tri + np.array([0.066, 0.0])
    c = fe.node_mean(fe.x, np.array([0]))[0]
    xb = [c[0] - gs._radius - 1e-6, c[1]]
    assert gs.update(fe, particles([far, xb], [1.0, 1.0]), hf, 2.0).size == 0
    assert gs.n_appends == 1
    fe.x = tri - np.array([0.059, 0.0])
    cells = gs.update(fe, particles([far, [xb[0] + 0.059, xb[1]]], [1.0, 1.02]), hf, 2.0)
    c = fe.node_mean(fe.x, np.array([0]))[0]
    assert np.hypot(c[0] - xb[0] - 0.059, c[1] - xb[1]) < 2.0 * 0.5 * (1.02 + 1.0)
    assert cells.tolist() == [0]


@pytest.mark.parametrize("n_pts", [5, 60])
def test_ghost_append_kernel_matches_its_steps(n_pts):
    """GhostSearch._append's one compiled call gives what its NumPy steps give: the
    displacement bound, the sorted active cells of the old list and those near the new
    particles (few and many: the direct and the binned search), and the reference
    positions with the new particles appended."""
    from types import SimpleNamespace as NS

    rng = np.random.default_rng(SEED + 7)
    pts = rng.uniform(0.0, 1.0, (300, 2))
    cells = Delaunay(pts).simplices.astype(np.int64)
    for trial in range(6):
        x0 = pts + rng.normal(0.0, 0.01, pts.shape)
        x = x0 + rng.normal(0.0, 0.005, pts.shape)
        active = rng.uniform(size=cells.shape[0]) < 0.6
        fe = NS(x=x, active=active, cells=cells,
                node_mean=lambda f, c: (f[cells[c, 0]] + f[cells[c, 1]] + f[cells[c, 2]]) / 3.0)
        old = np.flatnonzero(rng.uniform(size=cells.shape[0]) < 0.2).astype(np.int64)
        n0 = int(rng.integers(1, 40))
        xp0 = rng.uniform(0.0, 1.0, (n0, 2))
        px = np.concatenate([xp0 + rng.normal(0.0, 0.01, xp0.shape),
                             rng.uniform(0.0, 1.0, (n_pts if trial else 0, 2))])
        radius = 0.05 * (1 + trial % 3)
        got = _ghost_append_kernel(px, n0, xp0, x, x0, active, cells, old, radius)
        ref = _ghost_append_numpy(px, n0, xp0, fe, x0, old, radius)
        assert got[0] == ref[0] and got[0] > 0.0
        assert got[1].dtype == ref[1].dtype and np.array_equal(got[1], ref[1])
        assert np.array_equal(got[2], ref[2])
        assert active[got[1]].all() and (trial == 0 or got[1].size > active[old].sum())
