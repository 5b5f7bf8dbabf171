"""The SPH neighbour list (fesph_fenicsx.sph.NeighbourSearch): it holds every pair within the
kernel support (brute force over real particles, mirrors and ghosts), is reused while no
pair can have closed in unseen and rebuilt otherwise, follows appended particles and
changing ghosts, and is never reused for particles that replaced others."""

from __future__ import annotations

import numpy as np
import pytest

from fesph_fenicsx import sph
from fesph_fenicsx.sph import NeighbourSearch, SPHOptions
from fesph_fenicsx.sph.neighbours import extended_points, extended_values

from .helpers import COMM, DX, append_from, ghosts_of, make_block

SUPPORT = 2.0
NO_IDS = np.zeros(0, dtype=np.int64)


def listed_pairs(search: NeighbourSearch, x, h, xg, hg):
    """The list's candidate pairs that are active now (|xᵢⱼ| < κ (hᵢ + hⱼ)/2), in the
    list's extended indexing, and the extended positions."""
    mr, mg = search.mirror_real, search.mirror_ghost
    x, xg = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, xg))
    xe = extended_points(x, xg, mr, mg, search.planes)
    he = extended_values(np.ascontiguousarray(h, float), np.ascontiguousarray(hg, float), mr,
                         mg)
    i, j = search.pairs_i, search.pairs_j
    d = np.linalg.norm(xe[i] - xe[j], axis=1)
    keep = d < search.support * 0.5 * (he[i] + he[j])
    return i[keep], j[keep], xe


def labels(search: NeighbourSearch, n: int, ng: int, i, j) -> set:
    """Extended indices → (kind, source) labels, so pair sets compare across indexings."""
    lab = ([("r", k) for k in range(n)] + [("mr", int(k)) for k in search.mirror_real[:, 0]]
           + [("g", k) for k in range(ng)]
           + [("mg", int(k)) for k in search.mirror_ghost[:, 0]])
    return {frozenset((lab[a], lab[b])) for a, b in zip(i, j)}


def brute_labels(mode, x, h, xg, hg) -> set:
    """O(N²) reference over real points, all mirrors and ghosts: the pairs with a real side
    within κ (hᵢ + hⱼ)/2."""
    n, ng = x.shape[0], xg.shape[0]
    pts, hs = [x, xg], [h, hg]
    lab = [("r", k) for k in range(n)] + [("g", k) for k in range(ng)]
    if mode == "axisymmetric":
        pts += [x * [-1.0, 1.0], xg * [-1.0, 1.0]]
        hs += [h, hg]
        lab += [("mr", k) for k in range(n)] + [("mg", k) for k in range(ng)]
    p, q = np.concatenate(pts), np.concatenate(hs)
    d = np.linalg.norm(p[:, None] - p[None, :], axis=2)
    a, b = np.nonzero(np.triu(d < SUPPORT * 0.5 * (q[:, None] + q[None, :]), k=1))
    return {frozenset((lab[u], lab[w])) for u, w in zip(a, b)
            if lab[u][0] == "r" or lab[w][0] == "r"}


def assert_complete(search, mode, x, h, xg, hg, what=""):
    i, j, xe = listed_pairs(search, x, h, xg, hg)
    assert np.all(i < x.shape[0]) and np.all(i < j)
    assert np.all(np.diff(search.pairs_i * (xe.shape[0] + 1) + search.pairs_j) > 0)  # sorted
    assert labels(search, x.shape[0], xg.shape[0], i, j) == brute_labels(mode, x, h, xg, hg), \
        what


@pytest.mark.parametrize("with_ghosts", [False, True])
def test_neighbours_match_brute_force_and_verlet_reuse(mode, with_ghosts):
    """The list holds exactly the brute-force pairs; it is reused for moves the skin
    covers and rebuilt when a point moves further or h grows past the points' reaches."""
    rng = np.random.default_rng(2)
    n, ng = 300, 60 if with_ghosts else 0
    L = 2.0e-2  # m
    x = rng.uniform(0.0, L, (n, 2))
    h = rng.uniform(0.5e-3, 1.5e-3, n)  # variable h
    xg = rng.uniform(0.0, L, (ng, 2))
    hg = rng.uniform(0.5e-3, 1.5e-3, ng)
    search = NeighbourSearch(support=SUPPORT, skin=0.2)
    assert search.update(x, h, mode, xg, hg)
    assert_complete(search, mode, x, h, xg, hg)
    assert search.radius == pytest.approx(SUPPORT * max(h.max(), hg.max(initial=0.0))
                                          * (1 + 0.2 + 0.25))
    # Move everything by less than what the skin covers: 2 d_max <= skin κ h_max.
    d_ok = 0.45 * search.skin * SUPPORT * max(h.max(), hg.max(initial=0.0))
    step = rng.standard_normal(x.shape)
    step *= d_ok / np.linalg.norm(step, axis=1, keepdims=True).max()
    x = np.abs(x + step)  # r >= 0 (reflection never increases a displacement)
    assert not search.stale(x, h, xg, hg, NO_IDS)
    assert not search.update(x, h, mode, xg, hg)  # list reused
    assert_complete(search, mode, x, h, xg, hg)
    x = x.copy()
    x[0] += [0.0, 0.6 * search.radius]  # one point beyond the skin: rebuilt
    assert search.stale(x, h, xg, hg, NO_IDS)
    assert search.update(x, h, mode, xg, hg)
    assert_complete(search, mode, x, h, xg, hg)
    h = h * 1.3  # κ h now exceeds the reach κ h₀ + skin κ max h₀ for most points
    assert search.update(x, h, mode, xg, hg)
    assert_complete(search, mode, x, h, xg, hg)
    assert search.n_builds == 3 and search.n_extends == 0
    if mode == "axisymmetric":
        assert search.mirror_real.size > 0


def test_neighbour_list_complete_while_individual_h_grow(mode):
    """Points of small h whose h grows (an expanding particle) need pairs beyond the reach
    they had at the build even when the largest h is unchanged: over a random walk of
    moves and h changes the reused list holds every pair within κ h_ij, and it is reused
    on some steps and rebuilt on others."""
    rng = np.random.default_rng(11)
    n, ng = 250, 40
    L = 2.0e-2
    x = rng.uniform(0.0, L, (n, 2))
    h = np.where(rng.uniform(size=n) < 0.1, 1.5e-3, 0.5e-3)  # a few large, many small
    xg, hg = rng.uniform(0.0, L, (ng, 2)), np.full(ng, 0.5e-3)
    search = NeighbourSearch(support=SUPPORT, skin=0.2)
    reused = 0
    for step in range(30):
        reused += not search.update(x, h, mode, xg, hg)
        assert_complete(search, mode, x, h, xg, hg, step)
        x = np.abs(x + rng.normal(0.0, 0.01e-3, x.shape))
        grow = rng.uniform(size=n) < 0.2
        h = np.where(grow & (h < 1e-3), h * rng.uniform(1.0, 1.25, n), h)
    assert 0 < reused < 30 and search.n_builds > 1


def same_rates(a, b, names=("D", "dv_dt", "de_dt")) -> None:
    for name in names:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_neighbour_list_follows_appends_without_ghosts(mode):
    """Particles appended with no ghosts at all are followed (an extension, not a
    rebuild), and the rates equal those of a fresh list bit for bit."""
    ps = make_block(mode, nx=10, ny=8, seed=3, random_state=True)
    pool = make_block(mode, nx=10, ny=2, seed=6, random_state=True)
    pool.x = pool.x + np.array([0.0, 8 * DX])
    kept = NeighbourSearch(support=SUPPORT, skin=0.2)
    opt = SPHOptions(skin=0.2)
    sph.compute_rates(ps, mode, opt, None, kept)
    for k in range(3):
        append_from(ps, pool, np.array([2 * k, 2 * k + 1]))
        a = sph.compute_rates(ps, mode, opt, None, kept)
        b = sph.compute_rates(ps, mode, opt, None, NeighbourSearch(support=SUPPORT, skin=0.2))
        assert a.rebuilt and b.rebuilt  # extended, and built
        same_rates(a, b)
    assert (kept.n_builds, kept.n_extends) == (1, 3)
    assert kept.n_calls == 4


def test_neighbour_list_not_reused_when_particles_are_replaced(mode):
    """Particles removed and as many appended keep n the same; a list whose indices now
    hold other particles is rebuilt: the rates equal a fresh list's."""
    ps = make_block(mode, nx=8, ny=8, seed=2, random_state=True)
    kept = NeighbourSearch(support=SUPPORT, skin=0.2)
    opt = SPHOptions(skin=0.2)
    sph.compute_rates(ps, mode, opt, None, kept)
    far = np.flatnonzero(ps.x[:, 1] > np.quantile(ps.x[:, 1], 0.9))
    data = {k: getattr(ps, k)[far].copy() for k in ("m", "rho", "rho0", "v", "h", "h0",
                                                     "sdev", "p", "q", "c")}
    x_new = ps.x[far] - np.array([0.0, 6 * DX])  # the same count, elsewhere
    n = ps.n
    ps.remove(far)
    ps.append(x=x_new, **data)
    assert ps.n == n
    a = sph.compute_rates(ps, mode, opt, None, kept)
    b = sph.compute_rates(ps, mode, opt, None, NeighbourSearch(support=SUPPORT, skin=0.2))
    same_rates(a, b)
    assert kept.n_builds == 2


def test_neighbour_list_follows_appended_particles_and_changing_ghosts(mode):
    """Conversions append particles and change the ghost set; the list follows them
    instead of rebuilding. Over a random walk with appends, ghosts leaving and coming,
    moves and growing h, the rates with the kept list equal bit for bit those with a list
    built afresh at every step, the kept list holds every pair within κ h_ij, and most
    layout changes were followed, not rebuilt."""
    rng = np.random.default_rng(13)
    ps = make_block(mode, nx=10, ny=8, seed=9, random_state=True)
    pool = make_block(mode, nx=10, ny=4, seed=10, random_state=True)  # ghost candidates
    pool.x = pool.x + np.array([0.0, 8 * DX])
    pool_ids = np.arange(pool.n) * 7 + 3  # increasing, not contiguous
    on = rng.uniform(size=pool.n) < 0.7
    kept = NeighbourSearch(support=SUPPORT, skin=0.2)
    opt = SPHOptions(skin=0.2)
    changes = 0
    for step in range(40):
        if step and step % 3 == 0:  # a "conversion": new particles and a new ghost set
            k = int(rng.integers(1, 4))
            src = rng.choice(pool.n, k, replace=False)
            append_from(ps, pool, src, rng.normal(0.0, 0.05 * DX, (k, 2)))
            on[src] = False
            on ^= rng.uniform(size=pool.n) < 0.08
            changes += 1
        ghosts = ghosts_of(pool, np.flatnonzero(on), pool_ids)
        a = sph.compute_rates(ps, mode, opt, ghosts, kept)
        b = sph.compute_rates(ps, mode, opt, ghosts, NeighbourSearch(support=SUPPORT,
                                                                     skin=0.2))
        same_rates(a, b, ("D", "dv_dt", "de_dt", "ghost_force"))
        assert_complete(kept, mode, ps.x, ps.h, ghosts.x, ghosts.h, step)
        np.testing.assert_array_equal(kept.ghost_ids, ghosts.ids)
        ps.x = np.abs(ps.x + rng.normal(0.0, 0.01 * DX, ps.x.shape))
        pool.x = np.abs(pool.x + rng.normal(0.0, 0.01 * DX, pool.x.shape))
        ps.h = np.where(rng.uniform(size=ps.n) < 0.1, ps.h * 1.02, ps.h)
    assert kept.n_extends >= changes // 2 and kept.n_builds < changes


def test_extended_list_keeps_a_pair_that_closes_in_after_the_extension():
    """The reuse test after an extension must bound how far an old point moved since the
    extension: point a moves out and back past its build position while an appended point
    b, just outside the list at the extension, closes in and h grows 1 %. The pair must be
    in the list then."""
    ns = NeighbourSearch(support=SUPPORT, skin=0.1)
    eg, eh = np.zeros((0, 2)), np.zeros(0)

    def listed(x, h):
        x, h = np.asarray(x, float), np.asarray(h, float)
        ns.update(x, h, "plane_strain", eg, eh, NO_IDS, np.arange(len(x)))
        i, j, _ = listed_pairs(ns, x, h, eg, eh)
        return list(zip(i.tolist(), j.tolist()))

    assert listed([[10.0, 0.0]], [1.0]) == []  # build: R = 2.2 + headroom, margin 0.2
    xa = 10.066
    xb = xa - 2.2 - 1e-6  # appended just outside (ρ_a + ρ_b)/2 = 2.2
    assert listed([[xa, 0.0], [xb, 0.0]], [1.0, 1.0]) == [] and ns.n_extends == 1
    x = [[10.0 - 0.059, 0.0], [xb + 0.059, 0.0]]  # |x_ab| = 2.016 < κ h_ab = 2.02
    assert listed(x, [1.01, 1.01]) == [(0, 1)]


def test_pair_work_split_over_ranks_gives_the_rates_of_one_rank(mode):
    """Under mpirun the particles' pairs are split over the ranks, each rank brings its own
    ghosts (its FE cells), and the sums are added: the rates equal those of one list of
    all particles and all ghosts to round-off (the sums are grouped differently), are the
    same bits on every rank, and each rank gets its own ghosts' reactions, through appends
    and ghost changes. Serially the split list is the whole list."""
    rng = np.random.default_rng(17)  # the same particles on every rank
    ps = make_block(mode, nx=10, ny=8, seed=9, random_state=True)
    pool = make_block(mode, nx=10, ny=4, seed=10, random_state=True)
    pool.x = pool.x + np.array([0.0, 8 * DX])
    on = rng.uniform(size=pool.n) < 0.7
    split = NeighbourSearch(support=SUPPORT, skin=0.2, comm=COMM)
    opt = SPHOptions(skin=0.2)
    for step in range(8):
        if step % 3 == 2:
            src = rng.choice(np.flatnonzero(on), 2, replace=False)
            append_from(ps, pool, src)
            on[src] = False
        g = np.flatnonzero(on)
        mine = g % COMM.size == COMM.rank  # ghost g is rank g % size's cell
        a = sph.compute_rates(ps, mode, opt, ghosts_of(pool, g[mine]), split)
        b = sph.compute_rates(ps, mode, opt, ghosts_of(pool, g),
                              NeighbourSearch(support=SUPPORT, skin=0.2))
        assert a.n_pairs == b.n_pairs
        for name in ("D", "dv_dt", "de_dt"):
            got, ref = getattr(a, name), getattr(b, name)
            # the same O(30) terms per particle added in two groups: a few ulps of the
            # largest value; 1e-12 of it is loose
            np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-12 * np.abs(ref).max(),
                                       err_msg=f"{name} at step {step}")
            assert all(np.array_equal(got, other) for other in COMM.allgather(got))
        ref = b.ghost_force[mine]
        np.testing.assert_allclose(a.ghost_force, ref, rtol=0.0,
                                   atol=1e-12 * np.abs(b.ghost_force).max())
        if COMM.size > 1:
            assert 0 < split.n_candidates < b.n_candidates
        ps.x = np.abs(ps.x + rng.normal(0.0, 0.01 * DX, ps.x.shape))


def test_search_validation_and_errors():
    """Bad support, skin and headroom are refused by name, and a symmetry plane that is
    not (direction 0 or 1, a finite position, side ±1) with its row; an unknown mode and a
    non-finite position (a run gone unstable) stop the update with a clear error."""
    for kw in ({"support": 0.0}, {"skin": -0.1}, {"headroom": np.nan}):
        with pytest.raises(ValueError, match=f"'{next(iter(kw))}'"):
            NeighbourSearch(**kw)
    for row in ((2.0, 0.0, 1.0), (0.0, np.inf, 1.0), (1.0, 0.0, 0.5)):
        with pytest.raises(ValueError, match=r"symmetry plane \["):
            NeighbourSearch(planes=[row])
    ns = NeighbourSearch()
    x, h = np.array([[0.0, 0.0], [1e-3, 0.0]]), np.full(2, 1e-3)
    with pytest.raises(ValueError, match="geometry mode"):
        ns.update(x, h, "3d")
    assert ns.radius < 0 and ns.n_candidates == 0  # nothing built yet
    assert ns.stale(x, h, np.zeros((0, 2)), np.zeros(0), NO_IDS)
    x[1, 0] = np.nan
    with pytest.raises(FloatingPointError, match=r"point 1 .*non-finite position"):
        ns.update(x, h, "plane_strain")


def test_rates_refuse_a_search_of_another_support():
    """A neighbour list made for another kernel support is refused."""
    ps = make_block("plane_strain", nx=3, ny=3)
    with pytest.raises(ValueError, match="support"):
        sph.compute_rates(ps, "plane_strain", SPHOptions(support=2.0),
                          search=NeighbourSearch(support=3.0))
