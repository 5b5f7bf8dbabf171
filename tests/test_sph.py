"""Tests of fesph_fenicsx.sph: kernel, neighbours, corrected derivative, rates, storage."""

from __future__ import annotations

import numpy as np
import pytest

from fesph_fenicsx import sph

MODES = ("axisymmetric", "plane_strain")
BACKENDS = ("numpy", "numba")
DX = 1.0e-3  # m, particle spacing of the test blocks
RHO0 = 7800.0  # kg/m^3


@pytest.fixture(params=MODES)
def mode(request) -> str:
    return request.param


def make_block(mode: str, nx: int = 12, ny: int = 10, jitter: float = 0.25, seed: int = 0,
               h_factor: float = 1.4, random_state: bool = False) -> sph.ParticleSet:
    """A jittered nx × ny block, spacing DX, starting at r = DX/2 (axisymmetric: mirrors
    are needed), with variable h (±10 %) and density (±2 %)."""
    rng = np.random.default_rng(seed)
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * DX, (np.arange(ny) + 0.5) * DX, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel()], axis=1)
    x += rng.uniform(-jitter, jitter, x.shape) * DX
    x[:, 0] = np.abs(x[:, 0])
    k = x.shape[0]
    rho = RHO0 * (1.0 + 0.02 * rng.uniform(-1.0, 1.0, k))
    m = rho * DX**2 * (2.0 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
    h = h_factor * DX * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, k))
    ps = sph.ParticleSet()
    if random_state:
        s = rng.standard_normal((k, 3, 3)) * 1.0e8
        s = 0.5 * (s + s.transpose(0, 2, 1))
        s -= np.trace(s, axis1=1, axis2=2)[:, None, None] / 3.0 * np.eye(3)
        kw = dict(v=rng.standard_normal((k, 2)) * 50.0, sdev=s,
                  p=rng.standard_normal(k) * 1.0e9, q=np.abs(rng.standard_normal(k)) * 1e7)
    else:
        kw = dict(v=np.zeros((k, 2)))
    ps.append(m=m, rho=rho, rho0=RHO0, x=x, h=h, h0=h, c=4500.0, **kw)
    return ps


def append_from(ps: sph.ParticleSet, pool: sph.ParticleSet, src, dx=None) -> None:
    """Append copies of ``pool``'s particles ``src`` to ``ps`` (positions moved by ``dx``)."""
    x = pool.x[src] if dx is None else pool.x[src] + dx
    ps.append(m=pool.m[src], rho=pool.rho[src], rho0=pool.rho0[src], x=x, v=pool.v[src],
              h=pool.h[src], h0=pool.h0[src], sdev=pool.sdev[src], p=pool.p[src],
              q=pool.q[src], c=pool.c[src])


def split_block(ps: sph.ParticleSet, cut: float = 5 * DX):
    """The block's particles below y = cut as real particles, the others as ghosts:
    (indices of the real ones, the real ParticleSet, the GhostSet)."""
    real = ps.x[:, 1] < cut
    sl, gi = np.flatnonzero(real), np.flatnonzero(~real)
    sub = sph.ParticleSet()
    append_from(sub, ps, sl)
    ghosts = sph.GhostSet(x=ps.x[gi], v=ps.v[gi], m=ps.m[gi], rho=ps.rho[gi], h=ps.h[gi],
                          c=ps.c[gi], sdev=ps.sdev[gi], p=ps.p[gi], q=ps.q[gi], ids=gi)
    return sl, sub, ghosts


# ------------------------------------------------------------------------------ kernel


def test_kernel_normalised_nonnegative_compact():
    h = 2.0e-3
    dA = (h / 50.0) ** 2
    s = np.arange(-2.2 * h, 2.2 * h, h / 50.0) + h / 100.0  # cell centres, symmetric
    X, Y = np.meshgrid(s, s, indexing="ij")
    r = np.hypot(X, Y).ravel()
    W = sph.kernel_W(r, np.full_like(r, h))
    # Midpoint rule on a lattice 100 cells per support diameter; W is C², the quadrature
    # error is far below 1e-3.
    assert abs(W.sum() * dA - 1.0) < 1.0e-3
    assert np.all(W >= 0.0)
    assert np.all(W[r >= 2.0 * h] == 0.0)
    assert np.all(W[r < 1.99 * h] > 0.0)


def test_kernel_gradient_antisymmetric_and_consistent():
    rng = np.random.default_rng(1)
    h = np.full(200, 1.0e-3)
    dx = rng.uniform(-2.5e-3, 2.5e-3, (200, 2))
    g_ij = sph.kernel_gradW(dx, h)
    g_ji = sph.kernel_gradW(-dx, h)
    np.testing.assert_array_equal(g_ij, -g_ji)  # exact: only the sign of dx changes
    r = np.hypot(dx[:, 0], dx[:, 1])
    assert np.all(g_ij[r >= 2.0e-3] == 0.0)
    # central finite difference of W along x; error O(δ²) ≈ 1e-8 relative to max |∇W|
    d = 1.0e-8
    fd = (sph.kernel_W(np.hypot(dx[:, 0] + d, dx[:, 1]), h)
          - sph.kernel_W(np.hypot(dx[:, 0] - d, dx[:, 1]), h)) / (2 * d)
    inside = r < 1.9e-3
    scale = np.max(np.abs(g_ij))
    np.testing.assert_allclose(g_ij[inside, 0], fd[inside], atol=1.0e-5 * scale)


# ------------------------------------------------------------------------------ neighbours


def _labels(search: sph.NeighbourSearch, n: int, ng: int, i, j) -> set:
    """Extended indices → (kind, source) labels, so pair sets compare across indexings."""
    nmr = search.mirror_real.shape[0]
    lab = ([("r", k) for k in range(n)] + [("mr", int(k)) for k in search.mirror_real]
           + [("g", k) for k in range(ng)] + [("mg", int(k)) for k in search.mirror_ghost])
    assert len(lab) == n + nmr + ng + search.mirror_ghost.shape[0]
    return {frozenset((lab[a], lab[b])) for a, b in zip(i, j)}


def _brute_labels(mode, x, h, xg, hg, support) -> set:
    """O(N²) reference over real + all mirrors + ghosts, pairs with a real side."""
    n, ng = x.shape[0], xg.shape[0]
    pts, hs, lab = [x, xg], [h, hg], [("r", k) for k in range(n)] + [("g", k) for k in
                                                                     range(ng)]
    if mode == "axisymmetric":
        pts += [x * [-1.0, 1.0], xg * [-1.0, 1.0]]
        hs += [h, hg]
        lab += [("mr", k) for k in range(n)] + [("mg", k) for k in range(ng)]
    P = sph.brute_force_pairs(np.concatenate(pts), np.concatenate(hs), support)
    return {frozenset((lab[a], lab[b])) for a, b in P
            if lab[a][0] == "r" or lab[b][0] == "r"}


@pytest.mark.parametrize("n_points, n_real, n_draws", [(0, 0, 0), (12, 5, 40), (3000, 2000, 60000)])
def test_sorted_real_pairs_compiled_equals_numpy(n_points, n_real, n_draws):
    """The compiled filter and counting sort of the neighbour list keep the pairs with a
    real side within the mean reach of the two points and order them by (i, j), exactly as
    the NumPy version does, from any input order."""
    rng = np.random.default_rng(n_points)
    a, b = rng.integers(0, max(n_points, 1), (2, n_draws))
    pairs = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)[a != b], axis=0)
    pairs = pairs[rng.permutation(pairs.shape[0])].reshape(-1, 2).astype(np.int64)
    x = rng.uniform(0.0, 1.0, (n_points, 2))
    reach = rng.uniform(0.2, 0.8, n_points)
    i, j = sph._sorted_real_pairs(pairs, n_real, x, reach)
    i_ref, j_ref = sph._sorted_real_pairs_numpy(pairs, n_real, x, reach)
    np.testing.assert_array_equal(i, i_ref)
    np.testing.assert_array_equal(j, j_ref)
    assert np.all(i < n_real) and np.all(np.diff(i * (n_points + 1) + j) > 0)
    real = pairs[pairs[:, 0] < n_real]
    near = (np.linalg.norm(x[real[:, 0]] - x[real[:, 1]], axis=1)
            < 0.5 * (reach[real[:, 0]] + reach[real[:, 1]]))
    assert i.size == int(near.sum()) and (n_points < 100 or 0 < i.size < real.shape[0])


@pytest.mark.parametrize("layout", ["uniform", "lattice", "clustered", "far_flung", "one_point"])
def test_grid_candidate_pairs_equal_the_tree_pairs(layout):
    """The compiled cell-grid candidate list equals the k-d tree list filtered and sorted
    (the NumPy path) pair for pair: random and lattice points (pairs at exactly the cell
    side apart), clusters, a cloud with one far point (the grid is skipped) and a single
    point; reals first, then other points."""
    rng = np.random.default_rng(21)
    R = 0.33
    if layout == "uniform":
        x = rng.uniform(0.0, 5.0, (900, 2))
    elif layout == "lattice":
        g = np.arange(20) * (R / 3.0)
        x = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    elif layout == "clustered":
        x = np.concatenate([rng.normal(c, 0.2, (150, 2)) for c in ((0, 0), (3, 1), (1, 4))])
    elif layout == "far_flung":
        x = np.concatenate([rng.uniform(0.0, 2.0, (300, 2)), [[500.0, -300.0]]])
    else:
        x = np.array([[1.0, 2.0]])
    N = x.shape[0]
    n = max(1, (2 * N) // 3)
    reach = rng.uniform(0.5 * R, R, N)
    got = sph._candidate_pairs(x, reach, n, R)
    tree = sph.cKDTree(x).query_pairs(R, output_type="ndarray").astype(np.int64)
    ref = sph._sorted_real_pairs_numpy(tree.reshape(-1, 2), n, x, reach)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    for rank in range(2):  # split over two ranks by i % 2 (grid or tree alike)
        part = sph._candidate_pairs(x, reach, n, R, rank, 2)
        for a, b in zip(part, ref):
            np.testing.assert_array_equal(a, b[ref[0] % 2 == rank])
    assert layout == "one_point" or got[0].size > N


def test_candidate_pairs_with_a_point_far_enough_to_overflow_a_grid():
    """A finite point 1e17 m away would overflow the grid's integer shape: the k-d tree
    takes the list, and the pairs are still right."""
    x = np.array([[0.0, 0.0], [0.5e-3, 0.0], [1e17, 0.0]])
    reach = np.full(3, 2e-3)
    i, j = sph._candidate_pairs(x, reach, 3, 2e-3)
    assert i.tolist() == [0] and j.tolist() == [1]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_rates_of_no_particles(mode, backend):
    """No particles: empty rates of the right shapes on both backends (NumPy's bincount
    of nothing is an integer array; the sums stay float)."""
    r = sph.compute_rates(sph.ParticleSet(), mode, sph.SPHOptions(backend=backend))
    assert r.dv_dt.shape == (0, 2) and r.D.shape == (0, 3, 3) and r.n_pairs == 0


@pytest.mark.skipif(not sph.HAVE_NUMBA, reason="the cell grid is compiled")
@pytest.mark.parametrize("extra", [0.0, 0.05])
def test_grid_pairs_with_graded_reach_and_a_mask_equal_brute_force(extra):
    """Reaches that vary fourfold across the cloud (a graded mesh's ghosts beside fine
    particles): the full list and the pairs of a few new points (within the mean reach +
    ``extra``) equal brute force, pair for pair and in (i, j) order, for any grid side."""
    rng = np.random.default_rng(5)
    N, n = 700, 450
    x = rng.uniform(0.0, 3.0, (N, 2))
    reach = 0.1 + 0.3 * x[:, 0] / 3.0 + rng.uniform(0.0, 0.02, N)  # 0.1 .. 0.42
    new = np.zeros(N, dtype=bool)
    new[rng.choice(N, 25, replace=False)] = True
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    lim = 0.5 * (reach[:, None] + reach[None, :])
    i_all, j_all = np.nonzero(np.triu(d < lim, k=1) & (np.arange(N) < n)[:, None])
    near = np.triu(d < lim + extra, k=1) & (np.arange(N) < n)[:, None]
    i_new, j_new = np.nonzero(near & (new[:, None] | new[None, :]))
    for side in (reach.max(), 0.5 * reach.max(), 0.1):
        if extra == 0.0:
            got = sph._grid_pairs_loop(x, reach, n, float(side), sph._NO_MASK, 0.0, 0, 1)
            np.testing.assert_array_equal(got[0], i_all)
            np.testing.assert_array_equal(got[1], j_all)
        got = sph._grid_pairs_loop(x, reach, n, float(side), new, extra, 0, 1)
        np.testing.assert_array_equal(got[0], i_new)
        np.testing.assert_array_equal(got[1], j_new)
    # Split over 3 ranks: rank r keeps the pairs with i % 3 == r, the same ones.
    for rank in range(3):
        mask = sph._NO_MASK if extra == 0.0 else new
        ref_i, ref_j = (i_all, j_all) if extra == 0.0 else (i_new, j_new)
        got = sph._grid_pairs_loop(x, reach, n, 0.5 * float(reach.max()), mask, extra, rank, 3)
        np.testing.assert_array_equal(got[0], ref_i[ref_i % 3 == rank])
        np.testing.assert_array_equal(got[1], ref_j[ref_i % 3 == rank])
    assert i_all.size > 5 * N and 0 < i_new.size < i_all.size


@pytest.mark.parametrize("with_ghosts", [False, True])
def test_neighbours_match_brute_force_and_verlet_reuse(mode, with_ghosts):
    rng = np.random.default_rng(2)
    n, ng = 300, 60 if with_ghosts else 0
    L = 2.0e-2  # m
    x = rng.uniform(0.0, L, (n, 2))
    h = rng.uniform(0.5e-3, 1.5e-3, n)  # variable h
    xg = rng.uniform(0.0, L, (ng, 2))
    hg = rng.uniform(0.5e-3, 1.5e-3, ng)
    search = sph.NeighbourSearch(support=2.0, skin=0.2)

    def check():
        xe = search.extended(x, xg)
        he = search.extended(h, hg, "scalar")
        i, j, _, _ = search.active_pairs(xe, he)
        assert np.all(i < j) and np.all(i < n)
        assert len(set(zip(i.tolist(), j.tolist()))) == i.shape[0]  # unique
        assert _labels(search, n, ng, i, j) == _brute_labels(mode, x, h, xg, hg, 2.0)

    assert search.update(x, h, mode, xg, hg)
    check()
    # Move everything by less than what the skin covers: 2 d_max <= skin κ h_max.
    d_ok = 0.45 * search.skin * 2.0 * max(h.max(), hg.max(initial=0.0))
    step = rng.standard_normal(x.shape)
    step *= d_ok / np.linalg.norm(step, axis=1, keepdims=True).max()
    x = x + step
    x[:, 0] = np.abs(x[:, 0])  # keep r >= 0 (reflection never increases a displacement)
    assert not search.update(x, h, mode, xg, hg)  # list reused
    check()
    # Move one point beyond the skin: rebuilt.
    x = x.copy()
    x[0] += [0.0, 0.6 * search.radius]
    assert search.update(x, h, mode, xg, hg)
    check()
    # Growing h past the points' reaches also forces a rebuild.
    h = h * 1.3  # κ h now exceeds ρ = κ h₀ + 0.2 κ max(h₀) for most points
    assert search.update(x, h, mode, xg, hg)
    check()
    assert search.n_builds == 3


def test_neighbour_list_complete_while_individual_h_grow(mode):
    """Points of small h whose h grows (an expanding particle) need pairs beyond the reach
    they had at the build even when the largest h is unchanged: over a random walk of
    moves and h changes the reused list holds every pair within κ h_ij (brute force),
    and it is reused on some steps and rebuilt on others."""
    rng = np.random.default_rng(11)
    n, ng = 250, 40
    L = 2.0e-2
    x = rng.uniform(0.0, L, (n, 2))
    h = np.where(rng.uniform(size=n) < 0.1, 1.5e-3, 0.5e-3)  # a few large, many small
    xg, hg = rng.uniform(0.0, L, (ng, 2)), np.full(ng, 0.5e-3)
    search = sph.NeighbourSearch(support=2.0, skin=0.2)
    reused = 0
    for _ in range(30):
        reused += not search.update(x, h, mode, xg, hg)
        xe, he = search.extended(x, xg), search.extended(h, hg, "scalar")
        i, j, _, _ = search.active_pairs(xe, he)
        assert _labels(search, n, ng, i, j) == _brute_labels(mode, x, h, xg, hg, 2.0)
        x = np.abs(x + rng.normal(0.0, 0.01e-3, x.shape))
        grow = rng.uniform(size=n) < 0.2
        h = np.where(grow & (h < 1e-3), h * rng.uniform(1.0, 1.25, n), h)
    assert 0 < reused < 30 and search.n_builds > 1


def test_reuse_decision_compiled_equals_numpy(mode, monkeypatch):
    """The compiled reuse test of the neighbour list takes the NumPy test's decisions
    step for step over a random walk of moves and growing h."""
    decisions = []
    for compiled in (True, False):
        monkeypatch.setattr(sph, "HAVE_NUMBA", compiled)
        rng = np.random.default_rng(12)
        n, ng = 200, 30
        x = rng.uniform(0.0, 2.0e-2, (n, 2))
        h = np.where(rng.uniform(size=n) < 0.1, 1.5e-3, 0.5e-3)
        xg, hg = rng.uniform(0.0, 2.0e-2, (ng, 2)), np.full(ng, 0.5e-3)
        search = sph.NeighbourSearch(support=2.0, skin=0.2)
        got = []
        for _ in range(40):
            got.append(search.update(x, h, mode, xg, hg))
            x = np.abs(x + rng.normal(0.0, 0.02e-3, x.shape))
            xg = xg + rng.normal(0.0, 0.02e-3, xg.shape)
            h = np.where((rng.uniform(size=n) < 0.2) & (h < 1e-3), h * 1.1, h)
        decisions.append(got)
    assert decisions[0] == decisions[1]
    assert 1 < sum(decisions[0]) < 40


def test_neighbour_list_follows_appends_without_ghosts(mode):
    """Particles appended with no ghosts at all are followed too (an extension, not a
    rebuild), and the rates equal those of a fresh list bit for bit."""
    ps = make_block(mode, nx=10, ny=8, seed=3, random_state=True)
    pool = make_block(mode, nx=10, ny=2, seed=6, random_state=True)
    pool.x = pool.x + np.array([0.0, 8 * DX])
    kept = sph.NeighbourSearch(support=2.0, skin=0.2)
    opt = sph.SPHOptions(skin=0.2)
    sph.compute_rates(ps, mode, opt, None, kept)
    for k in range(3):
        src = np.array([2 * k, 2 * k + 1])
        append_from(ps, pool, src)
        a = sph.compute_rates(ps, mode, opt, None, kept)
        b = sph.compute_rates(ps, mode, opt, None, sph.NeighbourSearch(support=2.0, skin=0.2))
        for name in ("D", "dv_dt", "de_dt"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (k, name)
    assert (kept.n_builds, kept.n_extends) == (1, 3)


def test_neighbour_list_not_reused_when_particles_are_replaced(mode):
    """Particles removed and as many appended in one step keep n the same; the reuse test
    is geometric (each index's displacement from its reference), so a list whose indices
    now hold other particles is rebuilt: the rates equal a fresh list's."""
    ps = make_block(mode, nx=8, ny=8, seed=2, random_state=True)
    kept = sph.NeighbourSearch(support=2.0, skin=0.2)
    opt = sph.SPHOptions(skin=0.2)
    sph.compute_rates(ps, mode, opt, None, kept)
    far = np.flatnonzero(ps.x[:, 1] > np.quantile(ps.x[:, 1], 0.9))
    keep = np.setdiff1d(np.arange(ps.n), far)
    data = {k: getattr(ps, k)[far].copy() for k in ("m", "rho", "rho0", "v", "h", "h0", "sdev",
                                                     "p", "q", "c")}
    x_new = ps.x[far] - np.array([0.0, 6 * DX])  # the same count, elsewhere
    ps.remove(far)
    ps.append(x=x_new, **data)
    assert ps.n == keep.size + far.size
    a = sph.compute_rates(ps, mode, opt, None, kept)
    b = sph.compute_rates(ps, mode, opt, None, sph.NeighbourSearch(support=2.0, skin=0.2))
    for name in ("D", "dv_dt", "de_dt"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_pair_work_split_over_ranks_gives_the_rates_of_one_rank(mode):
    """Under mpirun the neighbour pairs are split over the ranks (i % size) and the sums
    added in rank order: the rates equal those of the whole list on one rank to round-off
    (the sums are grouped differently), and are the same bits on every rank, through
    appends and ghost changes that the split list follows. Serially it is the one list."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    rng = np.random.default_rng(17)  # the same particles on every rank
    ps = make_block(mode, nx=10, ny=8, seed=9, random_state=True)
    pool = make_block(mode, nx=10, ny=4, seed=10, random_state=True)
    pool.x = pool.x + np.array([0.0, 8 * DX])
    on = rng.uniform(size=pool.n) < 0.7
    split = sph.NeighbourSearch(support=2.0, skin=0.2, comm=comm)
    opt = sph.SPHOptions(skin=0.2)
    for step in range(12):
        if step % 4 == 3:
            src = rng.choice(np.flatnonzero(on), 2, replace=False)
            append_from(ps, pool, src)
            on[src] = False
        g = np.flatnonzero(on)
        ghosts = sph.GhostSet(x=pool.x[g], v=pool.v[g], m=pool.m[g], rho=pool.rho[g],
                              h=pool.h[g], c=pool.c[g], sdev=pool.sdev[g], p=pool.p[g],
                              q=pool.q[g], ids=g.astype(np.int64))
        a = sph.compute_rates(ps, mode, opt, ghosts, split)
        b = sph.compute_rates(ps, mode, opt, ghosts, sph.NeighbourSearch(support=2.0,
                                                                         skin=0.2))
        assert a.n_pairs == b.n_pairs
        for name in ("D", "dv_dt", "de_dt", "ghost_force"):
            got, ref = getattr(a, name), getattr(b, name)
            scale = float(np.abs(ref).max())
            np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-12 * scale,
                                       err_msg=f"{name} at step {step}")
            assert all(np.array_equal(got, other) for other in comm.allgather(got))
        if comm.size > 1:
            assert 0 < split.n_candidates < b.n_candidates
        ps.x = np.abs(ps.x + rng.normal(0.0, 0.01 * DX, ps.x.shape))


def test_neighbour_list_follows_appended_particles_and_changing_ghosts(mode):
    """Conversions append particles and change the ghost set; the list follows them
    (NeighbourSearch._extend) instead of rebuilding. Over a random walk with appends, ghosts
    leaving and coming, moves and growing h, the rates with the kept list equal bit for bit
    those with a list built afresh at every step (same pairs in the same order), the kept
    list holds every pair within κ h_ij, and most layout changes were followed, not rebuilt."""
    rng = np.random.default_rng(13)
    ps = make_block(mode, nx=10, ny=8, seed=9, random_state=True)
    pool = make_block(mode, nx=10, ny=4, seed=10, random_state=True)  # ghost candidates
    pool.x = pool.x + np.array([0.0, 8 * DX])
    pool_ids = np.arange(pool.n) * 7 + 3  # increasing, not contiguous
    on = rng.uniform(size=pool.n) < 0.7
    kept = sph.NeighbourSearch(support=2.0, skin=0.2)
    opt = sph.SPHOptions(skin=0.2)
    changes = 0
    for step in range(40):
        if step and step % 3 == 0:  # a "conversion": new particles and a new ghost set
            k = int(rng.integers(1, 4))
            src = rng.choice(pool.n, k, replace=False)
            append_from(ps, pool, src, rng.normal(0.0, 0.05 * DX, (k, 2)))
            on[src] = False
            flip = rng.uniform(size=pool.n) < 0.08
            on ^= flip
            changes += 1
        g = np.flatnonzero(on)
        ghosts = sph.GhostSet(x=pool.x[g], v=pool.v[g], m=pool.m[g], rho=pool.rho[g],
                              h=pool.h[g], c=pool.c[g], sdev=pool.sdev[g], p=pool.p[g],
                              q=pool.q[g], ids=pool_ids[g])
        a = sph.compute_rates(ps, mode, opt, ghosts, kept)
        b = sph.compute_rates(ps, mode, opt, ghosts, sph.NeighbourSearch(support=2.0,
                                                                         skin=0.2))
        for name in ("D", "dv_dt", "de_dt", "ghost_force"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (step, name)
        xe = kept.extended(ps.x, ghosts.x)
        he = kept.extended(ps.h, ghosts.h, "scalar")
        i, j, _, _ = kept.active_pairs(xe, he)
        assert np.all(np.diff(i * (xe.shape[0] + 1) + j) > 0)  # sorted, unique
        assert (_labels(kept, ps.n, len(ghosts), i, j)
                == _brute_labels(mode, ps.x, ps.h, ghosts.x, ghosts.h, 2.0)), step
        ps.x = np.abs(ps.x + rng.normal(0.0, 0.01 * DX, ps.x.shape))
        pool.x = np.abs(pool.x + rng.normal(0.0, 0.01 * DX, pool.x.shape))
        ps.h = np.where(rng.uniform(size=ps.n) < 0.1, ps.h * 1.02, ps.h)
    assert kept.n_extends >= changes // 2 and kept.n_builds < changes


def _search_state(ns: sph.NeighbourSearch) -> dict:
    return {name: np.array(getattr(ns, name)) for name in (
        "pairs_i", "pairs_j", "mirror_real", "mirror_ghost", "_x_real0", "_x_ghost0",
        "_reach_real", "_reach_ghost")} | {"counts": np.array([ns.n_builds, ns.n_extends])}


def test_one_call_extension_equals_the_steps(mode, monkeypatch):
    """NeighbourSearch._extend in one compiled call leaves the same state (pairs, mirrors,
    reference positions and reaches, build and extension counts) as the NumPy steps it
    replaces, through appends, ghosts that leave and come, appends whose h reaches past
    the list (rebuild), unsorted ghost ids and a far outlier (no grid: rebuild)."""
    rng = np.random.default_rng(29)
    ps = make_block(mode, nx=9, ny=7, seed=4, random_state=True)
    pool = make_block(mode, nx=9, ny=4, seed=5, random_state=True)
    pool.x = pool.x + np.array([0.0, 7 * DX])
    pool_ids = np.arange(pool.n) * 5 + 1
    on = rng.uniform(size=pool.n) < 0.6
    searches = {True: sph.NeighbourSearch(support=2.0, skin=0.2),
                False: sph.NeighbourSearch(support=2.0, skin=0.2)}
    outcomes = set()
    for step in range(36):
        ids = pool_ids
        if step and step % 3 == 0:
            k = int(rng.integers(1, 4))
            src = rng.choice(pool.n, k, replace=False)
            append_from(ps, pool, src, rng.normal(0.0, 0.05 * DX, (k, 2)))
            on[src] = False
            on ^= rng.uniform(size=pool.n) < 0.1
            if step == 12:
                ps.h[-1] *= 2.0  # reaches past the list's radius
            if step == 18:
                ids = pool_ids[::-1].copy()  # ghost ids not increasing
            if step == 24:
                ps.x[-1] = ps.x[-1] + 1e3 * DX  # a far outlier: no grid
            if step == 27:
                ps.x[-1] = ps.x[-2]
        g = np.flatnonzero(on)
        xg, hg = np.ascontiguousarray(pool.x[g]), np.ascontiguousarray(pool.h[g])
        states = []
        for one_call, ns in searches.items():
            monkeypatch.setattr(sph, "_ONE_CALL_EXTEND", one_call)
            before = (ns.n_builds, ns.n_extends)
            ns.update(ps.x, ps.h, mode, xg, hg, ids[g], ps.id)
            outcomes.add((ns.n_builds - before[0], ns.n_extends - before[1]))
            states.append(_search_state(ns))
        for name, val in states[0].items():
            assert np.array_equal(val, states[1][name]), (step, name)
            assert val.dtype == states[1][name].dtype, (step, name)
        ps.x = np.abs(ps.x + rng.normal(0.0, 0.005 * DX, ps.x.shape))
        # the ghosts move more: their displacement sets how much wider new pairs are taken
        pool.x = np.abs(pool.x + rng.normal(0.0, 0.02 * DX, pool.x.shape))
    assert {(0, 1), (1, 0)} <= outcomes  # both extensions and rebuilds were compared
    assert searches[True].n_extends >= 5


def test_extended_list_keeps_a_pair_that_closes_in_after_the_extension():
    """The reuse test after an extension must bound how far an old point moved since the
    extension (≤ d_max now + d_max then), not just 3 d_max now: point a moves out and back
    past its build position while an appended point b, just outside the list at the
    extension, closes in and h grows 1 %. The pair must be in the list then (a review
    found it missing with a 3 d_max rule)."""
    ns = sph.NeighbourSearch(support=2.0, skin=0.1)
    eg, eh, eid = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)

    def listed(x, h):
        ns.update(np.asarray(x, float), np.asarray(h, float), "plane_strain", eg, eh, eid,
                  np.arange(len(x)))
        xe, he = ns.extended(np.asarray(x, float), eg), ns.extended(np.asarray(h), eh, "scalar")
        return list(zip(*(a.tolist() for a in ns.active_pairs(xe, he)[:2])))

    assert listed([[10.0, 0.0]], [1.0]) == []  # build: R = 2.2, margin 0.2
    xa = 10.066
    xb = xa - 2.2 - 1e-6  # appended just outside (ρ_a + ρ_b)/2 = 2.2
    assert listed([[xa, 0.0], [xb, 0.0]], [1.0, 1.0]) == [] and ns.n_extends == 1
    x = [[10.0 - 0.059, 0.0], [xb + 0.059, 0.0]]  # |x_ab| = 2.016 < κ h_ab = 2.02
    assert listed(x, [1.01, 1.01]) == [(0, 1)]


# ------------------------------------------------------------------------------ gradient


def _set_linear_velocity(ps, a, B):
    ps.v = a[None, :] + ps.x @ B.T  # v_a = a_a + B_ab x_b, so L = B


@pytest.mark.parametrize("backend", BACKENDS)
def test_corrected_gradient_exact_for_linear_field(mode, backend):
    ps = make_block(mode, jitter=0.3, seed=3)
    opt = sph.SPHOptions(backend=backend)
    if mode == "axisymmetric":
        # Near the axis the mirrors carry (−v_r, v_z): the sum sees the field the axis
        # symmetry implies, which is linear only if v_r = b r and v_z = a + c z.
        B_axis = np.array([[3.0e3, 0.0], [0.0, -1.5e3]])  # 1/s
        _set_linear_velocity(ps, np.array([0.0, 7.0]), B_axis)
        r = sph.compute_rates(ps, mode, opt)
        assert r.n_mirrors > 0 and not r.fallback.any()
        # round-off: O(30) terms of size |B|·|A| with A ≈ I; 1e-10 leaves a wide margin
        np.testing.assert_allclose(r.L, np.broadcast_to(B_axis, r.L.shape),
                                   atol=1.0e-10 * np.abs(B_axis).max())
        np.testing.assert_allclose(r.D[:, 2, 2], ps.v[:, 0] / ps.x[:, 0], rtol=1.0e-12)
    B = np.array([[2.0e3, -1.0e3], [4.0e3, 5.0e2]])  # 1/s, general linear field
    _set_linear_velocity(ps, np.array([3.0, -2.0]), B)
    r = sph.compute_rates(ps, mode, opt)
    assert not r.fallback.any()
    # every particle whose support does not reach a mirror: interior and free surface
    far = ps.x[:, 0] > opt.support * ps.h.max() if mode == "axisymmetric" else slice(None)
    L = r.L[far]
    assert L.shape[0] > 20
    np.testing.assert_allclose(L, np.broadcast_to(B, L.shape), atol=1.0e-10 * np.abs(B).max())
    np.testing.assert_allclose(r.W[far][:, 0, 1], 0.5 * (B[0, 1] - B[1, 0]),
                               atol=1.0e-10 * np.abs(B).max())
    # continuity: dρ/dt = −ρ tr D
    np.testing.assert_allclose(r.drho_dt, -ps.rho * np.trace(r.D, axis1=1, axis2=2),
                               rtol=1.0e-14)
    # the free surface is really included (particles on the block boundary)
    edge = (ps.x[:, 1] < DX) | (ps.x[:, 1] > 9 * DX)
    assert np.any(edge & (far if mode == "axisymmetric" else True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_corrected_divergence_exact_for_linear_stress(backend):
    """Corrected momentum form: ∇·σ of a linear stress field is exact (v = 0: no Π)."""
    ps = make_block("plane_strain", jitter=0.3, seed=4)
    x, y = ps.x[:, 0], ps.x[:, 1]
    a, b, c = 2.0e11, -1.0e11, 5.0e10  # Pa/m
    ps.p = -(a * x + b * y)  # σ_xx = σ_yy = a x + b y (pure pressure part)
    s = np.zeros((ps.n, 3, 3))
    s[:, 0, 1] = s[:, 1, 0] = c * (x + y)
    ps.sdev = s
    r = sph.compute_rates(ps, "plane_strain",
                          sph.SPHOptions(momentum_form="corrected", backend=backend))
    expect = np.stack([(a + c) / ps.rho, (c + b) / ps.rho], axis=1)
    np.testing.assert_allclose(r.dv_dt, expect, atol=1.0e-10 * np.abs(expect).max())


# ------------------------------------------------------------------------------ conservation


@pytest.mark.parametrize("backend", BACKENDS)
def test_symmetric_form_conserves_momentum_and_energy_plane_strain(backend):
    ps = make_block("plane_strain", seed=5, random_state=True)
    r = sph.compute_rates(ps, "plane_strain", sph.SPHOptions(backend=backend))
    f = ps.m[:, None] * r.dv_dt
    # Pairwise antisymmetric terms cancel up to round-off: a few ε times Σ|mᵢ aᵢ|.
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1.0e-13 * np.abs(f).sum())
    power = ps.m * (np.einsum("ni,ni->n", ps.v, r.dv_dt) + r.de_dt)
    scale = np.abs(ps.m * np.einsum("ni,ni->n", ps.v, r.dv_dt)).sum()
    assert abs(power.sum()) < 1.0e-12 * scale
    assert np.all(r.de_visc_dt >= 0.0)
    assert np.any(r.de_visc_dt > 0.0)


def test_backends_agree(mode):
    ps = make_block(mode, seed=6, random_state=True)
    for form in ("symmetric", "corrected"):
        a = sph.compute_rates(ps, mode, sph.SPHOptions(backend="numpy", momentum_form=form))
        b = sph.compute_rates(ps, mode, sph.SPHOptions(backend="numba", momentum_form=form))
        for name in ("D", "W", "drho_dt", "dv_dt", "de_dt", "de_visc_dt"):
            u, w = getattr(a, name), getattr(b, name)
            # same sums in a different order: round-off only
            np.testing.assert_allclose(u, w, atol=1.0e-11 * np.abs(u).max(), err_msg=name)


def test_extended_arrays_compiled_equal_numpy(mode):
    """The compiled builder of the extended arrays (real, mirrors, ghosts, mirrored ghosts)
    gives bit for bit the NumPy reference's arrays, with mirrors of both kinds present."""
    ps = make_block(mode, seed=8, random_state=True)
    _, sub, ghosts = split_block(ps)
    opt = sph.SPHOptions()
    for g in (None, ghosts):
        search = sph.NeighbourSearch(support=opt.support, skin=opt.skin)
        xg = np.zeros((0, 2)) if g is None else g.x
        hg = np.zeros(0) if g is None else g.h
        search.update(sub.x, sub.h, mode, xg, hg, None if g is None else g.ids)
        if mode == "axisymmetric":
            assert search.mirror_real.size and (g is None or search.mirror_ghost.size)
        ref = sph._extended_numpy(sub, g, search, mode, opt.r_min_factor)
        gf = sph._NO_GHOST_FIELDS if g is None else tuple(
            np.ascontiguousarray(a, dtype=np.float64)
            for a in (g.x, g.v, g.h, g.m, g.rho, g.c, g.sdev, g.p, g.q))
        got = sph._extend_loop(sub.x, sub.v, sub.h, sub.m, sub.rho, sub.c, sub.sdev, sub.p,
                               sub.q, *gf, search.mirror_real, search.mirror_ghost,
                               mode == "axisymmetric", opt.r_min_factor)
        names = ("x", "v", "h", "V", "rho", "c", "s3", "m'", "sigma")
        for name, a, b in zip(names, ref, got):
            assert a.shape == b.shape and np.array_equal(a, b), (name, g is None)


def test_fused_rates_equal_separate_kernels(mode, monkeypatch):
    """compute_rates' one-call path (extended arrays, pair sums, finish and the ghosts'
    reactions in one compiled call) gives bit for bit what the separate kernels give, with
    and without ghosts, for both momentum forms, with mirrors present."""
    ps = make_block(mode, seed=9, random_state=True)
    _, sub, ghosts = split_block(ps)
    names = ("D", "W", "L", "drho_dt", "dv_dt", "de_dt", "de_visc_dt", "fallback",
             "ghost_force")
    for g in (None, ghosts):
        for form in ("symmetric", "corrected"):
            opt = sph.SPHOptions(momentum_form=form)
            out = []
            for fused in (True, False):
                monkeypatch.setattr(sph, "_FUSED", fused)
                search = sph.NeighbourSearch(support=opt.support, skin=opt.skin)
                out.append(sph.compute_rates(sub, mode, opt, g, search))
            a, b = out
            assert a.timings["extend"] == 0.0 and b.timings["extend"] > 0.0
            assert a.n_pairs == b.n_pairs > 0 and a.n_mirrors == b.n_mirrors
            if mode == "axisymmetric":
                assert a.n_mirrors > 0
            for name in names:
                u, w = getattr(a, name), getattr(b, name)
                assert u.shape == w.shape and np.array_equal(u, w), (name, form, g is None)
            assert g is None or np.abs(a.ghost_force).max() > 0.0


def test_ghosts_give_but_do_not_receive(mode):
    """Splitting a block into real particles and ghosts leaves the real particles' rates."""
    ps = make_block(mode, seed=7, random_state=True)
    full = sph.compute_rates(ps, mode)
    sl, sub, ghosts = split_block(ps)
    part = sph.compute_rates(sub, mode, ghosts=ghosts)
    assert part.n_ghosts == len(ghosts) == ps.n - sl.size
    for name in ("D", "dv_dt"):
        u, w = getattr(full, name)[sl], getattr(part, name)
        np.testing.assert_allclose(w, u, atol=1.0e-11 * np.abs(u).max(), err_msg=name)


def test_ghost_reaction_conserves_momentum_and_energy():
    """Plane strain: with the ghosts' reaction (Rates.ghost_force) applied to the ghosts,
    the pair forces conserve momentum, and the particles take the whole work of the pairs
    they form with ghosts, so Σ m(v·a + de/dt) + Σ F_g·v_g = 0 — both to round-off
    (a few ulp of the sum of the absolute terms)."""
    mode = "plane_strain"
    ps = make_block(mode, seed=7, random_state=True)
    _, sub, ghosts = split_block(ps)
    for backend in ("numpy", "numba"):
        r = sph.compute_rates(sub, mode, sph.SPHOptions(backend=backend), ghosts=ghosts)
        f_p = sub.m[:, None] * r.dv_dt
        mom = f_p.sum(axis=0) + r.ghost_force.sum(axis=0)
        assert np.abs(mom).max() < 1e-12 * np.abs(f_p).sum(), (backend, mom)
        power = (np.einsum("ni,ni->n", f_p, sub.v) + sub.m * r.de_dt).sum() + np.einsum(
            "ni,ni->", r.ghost_force, np.asarray(ghosts.v))
        scale = np.abs(np.einsum("ni,ni->n", f_p, sub.v)).sum()
        assert abs(power) < 1e-11 * scale, (backend, power, scale)


# ------------------------------------------------------------------------------ singular A


@pytest.mark.parametrize("count", [1, 2])
def test_singular_correction_falls_back(mode, count):
    ps = sph.ParticleSet()
    x = np.array([[5.0e-3, 5.0e-3], [5.8e-3, 5.3e-3]])[:count]
    m = RHO0 * DX**2 * (2 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
    ps.append(m=m, rho=RHO0, rho0=RHO0, x=x, v=[[1.0, -2.0], [-3.0, 0.5]][:count], h=DX,
              h0=DX, p=1.0e8, c=4500.0)
    for form in ("symmetric", "corrected"):
        r = sph.compute_rates(ps, mode, sph.SPHOptions(momentum_form=form))
        assert r.fallback.all()
        for name in ("D", "W", "drho_dt", "dv_dt", "de_dt"):
            assert np.all(np.isfinite(getattr(r, name))), name
    # a particle on the axis region with only its own mirror (rank-1 A) also falls back
    if mode == "axisymmetric":
        ps.x = x * [0.0, 1.0] + [[0.3e-3, 0.0], [0.3e-3, 10e-3]][:count]
        r = sph.compute_rates(ps, mode)
        assert r.n_mirrors == count and r.fallback.all()
        assert np.all(np.isfinite(r.dv_dt)) and np.all(np.isfinite(r.D))


# ------------------------------------------------------------------------------ storage etc.


def test_append_keeps_data_and_grows_capacity():
    ps = sph.ParticleSet()
    rng = np.random.default_rng(8)
    x1 = rng.uniform(0, 1, (10, 2))
    idx = ps.append(m=1.0, rho=RHO0, rho0=RHO0, x=x1, v=np.zeros((10, 2)), h=0.1, h0=0.1,
                    e=np.arange(10.0), mat=1, body=2)
    np.testing.assert_array_equal(idx, np.arange(10))
    cap1 = ps.capacity
    x_copy = ps.x.copy()
    x2 = rng.uniform(0, 1, (100, 2))
    idx2 = ps.append(m=2.0, rho=RHO0, rho0=RHO0, x=x2, v=np.ones((100, 2)), h=0.1, h0=0.1,
                     sdev=np.ones((100, 3, 3)), source=np.arange(100))
    assert ps.n == 110 and ps.capacity >= 110 and ps.capacity > cap1
    np.testing.assert_array_equal(idx2, np.arange(10, 110))
    np.testing.assert_array_equal(ps.x[:10], x_copy)
    np.testing.assert_array_equal(ps.x[10:], x2)
    np.testing.assert_array_equal(ps.e[:10], np.arange(10.0))
    assert np.all(ps.mat[:10] == 1) and np.all(ps.body[:10] == 2)
    assert np.all(ps.source[:10] == -1) and np.all(ps.source[10:] == np.arange(100))
    assert np.all(ps.sdev[:10] == 0.0) and np.all(ps.sdev[10:] == 1.0)
    assert len(np.unique(ps.id)) == 110
    # geometric growth: many single appends reallocate only O(log n) times
    caps = set()
    for _ in range(300):
        ps.append(m=1.0, rho=RHO0, rho0=RHO0, x=[[0.5, 0.5]], v=[[0.0, 0.0]], h=0.1, h0=0.1)
        caps.add(ps.capacity)
    assert len(caps) <= 4
    # views and setters
    ps.rho = 2.0 * RHO0
    assert np.all(ps.rho == 2.0 * RHO0) and ps.rho.shape == (ps.n,)
    state = ps.point_state()
    state.e[:] = 7.0
    assert np.all(ps.e == 7.0)


def test_field_views_follow_the_buffers():
    """A field read is always a view of the current buffers: after growth by append or
    reserve (twice in a row, with no read between), a removal, a direct assignment, and in
    a deep copy or an unpickled copy, which have buffers of their own (and carry no views)."""
    import copy
    import pickle

    ps = sph.ParticleSet()
    ps.append(m=[1.0, 2.0, 3.0], rho=RHO0, rho0=RHO0, x=np.zeros((3, 2)), v=np.zeros((3, 2)),
              h=0.1, h0=0.1)

    def live(p):
        return all(np.shares_memory(getattr(p, f), p._buf[f]) for f in ("rho", "x", "sdev"))

    assert ps.rho.shape == (3,)  # a read: the views are made
    for cap in (1000, 5000):  # two reallocations between reads
        ps.reserve(cap)
    assert live(ps)
    ps.rho[:] = 7.0
    assert np.all(ps._buf["rho"][:3] == 7.0)
    ps.append(m=4.0, rho=RHO0, rho0=RHO0, x=[[1.0, 1.0]], v=[[0.0, 0.0]], h=0.1, h0=0.1)
    assert ps.x.shape == (4, 2) and live(ps)
    ps.remove([0])
    assert ps.n == 3 and ps.m.tolist() == [2.0, 3.0, 4.0] and live(ps)
    ps.e = 5.0
    assert np.all(ps._buf["e"][:3] == 5.0)
    for other in (copy.deepcopy(ps), pickle.loads(pickle.dumps(ps))):
        assert other._views == {}  # (copies of views would be arrays of their own)
        assert live(other) and not np.shares_memory(other.x, ps.x)
        other.x[:] = 3.0
        assert np.all(other._buf["x"][:3] == 3.0) and not np.any(ps.x == 3.0)


@pytest.mark.parametrize("field,value", [("h0", 0.0), ("h", -1.0), ("m", 0.0),
                                         ("rho", np.nan), ("rho0", -1.0)])
def test_append_rejects_bad_values(field, value):
    kw = dict(m=1.0, rho=RHO0, rho0=RHO0, x=[[0.1, 0.1]], v=[[0.0, 0.0]], h=0.1, h0=0.1)
    kw[field] = value
    with pytest.raises(ValueError, match=field):
        sph.ParticleSet().append(**kw)


@pytest.mark.parametrize("field,value", [("h0", 0.0), ("h", -1.0), ("m", np.inf),
                                         ("rho", np.nan), ("rho0", -1.0), ("x", np.nan),
                                         ("v", np.inf), ("sdev", np.nan), ("p", np.inf),
                                         ("q", np.nan), ("e", -np.inf), ("eps_p", np.nan),
                                         ("c", np.nan)])
def test_append_into_free_rows_rejects_bad_values_and_keeps_the_set(field, value):
    """An append that fits the capacity is copied first and checked in one compiled pass:
    a bad value (in any row) still raises the ValueError naming the field, and the set is
    as it was (n, next id, data)."""
    ps = sph.ParticleSet()
    ps.reserve(64)
    ps.append(m=1.0, rho=RHO0, rho0=RHO0, x=[[0.1, 0.1]], v=[[0.0, 0.0]], h=0.1, h0=0.1)
    before = {name: getattr(ps, name).copy() for name in sph._FIELDS}
    k = 3
    kw = dict(m=np.ones(k), rho=np.full(k, RHO0), rho0=RHO0, x=np.full((k, 2), 0.2),
              v=np.zeros((k, 2)), h=0.1, h0=np.full(k, 0.1), sdev=np.zeros((k, 3, 3)),
              p=np.zeros(k), q=0.0, e=np.zeros(k), eps_p=0.0, c=np.zeros(k))
    bad = np.array(np.broadcast_to(kw[field], np.shape(np.asarray(kw[field]))), dtype=float)
    bad.reshape(-1)[-1] = value  # the last row (or the one value for all)
    kw[field] = bad
    with pytest.raises(ValueError, match=repr(field)):
        ps.append(**kw)
    assert (ps.n, ps.next_id, ps.capacity) == (1, 1, 64)
    for name, val in before.items():
        assert np.array_equal(getattr(ps, name), val), name


def test_append_compiled_check_stores_what_the_numpy_checks_store(monkeypatch):
    """The copy-then-check append (compiled check, scalars broadcast by the copy) leaves
    the same buffers as the NumPy checks followed by the copy of broadcast arrays."""
    rng = np.random.default_rng(21)
    sets = []
    for compiled in (True, False):
        monkeypatch.setattr(sph, "HAVE_NUMBA", compiled)
        ps = sph.ParticleSet()
        ps.reserve(40)
        for k in (1, 3, 7, 2):
            ps.append(m=rng.uniform(1, 2, k), rho=RHO0, rho0=np.full(k, RHO0),
                      x=rng.uniform(0, 1, (k, 2)), v=rng.normal(size=(k, 2)), h=0.1,
                      h0=rng.uniform(0.1, 0.2, k), mat=1, body=np.arange(k),
                      sdev=rng.normal(size=(k, 3, 3)) if k % 2 else None, p=2.5,
                      e=rng.uniform(size=k), source=np.arange(k) + 5)
        sets.append(ps)
        rng = np.random.default_rng(21)
    a, b = sets
    assert a.n == b.n == 13 and a.capacity == b.capacity
    for name in sph._FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert getattr(a, name).dtype == getattr(b, name).dtype


@pytest.mark.parametrize("field,value", [("momentum_form", "bogus"), ("alpha", -1.0),
                                         ("beta", np.nan), ("skin", -0.1), ("support", 0.0),
                                         ("cond_tol", 1.5), ("backend", "cuda"),
                                         ("eps_visc", 0.0), ("r_min_factor", -1.0)])
def test_options_validation(field, value):
    with pytest.raises(ValueError, match=field):
        sph.SPHOptions(**{field: value})


def test_planar_volume_smoothing_length_and_time_step(mode):
    ps = make_block(mode, nx=3, ny=3)
    V = ps.planar_volume(mode)
    np.testing.assert_allclose(V, DX**2, rtol=1e-14)  # the blocks are built with V = DX²
    nu = 3.0 if mode == "axisymmetric" else 2.0
    h = sph.smoothing_length(np.array([1.0e-3]), np.array([RHO0]),
                             np.array([RHO0 * 2.0**nu]), mode)
    np.testing.assert_allclose(h, 0.5e-3, rtol=1e-14)
    ps.rho = RHO0
    ps.update_smoothing_length(mode)
    np.testing.assert_array_equal(ps.h, ps.h0)
    dt = sph.particle_time_steps(np.array([1.0e-3]), np.array([4000.0]),
                                 np.array([[600.0, 800.0]]))
    np.testing.assert_allclose(dt, 1.0e-3 / 5000.0, rtol=1e-14)
    with pytest.raises(ValueError, match="geometry mode"):
        sph.smoothing_length(h, h, h, "3d_bogus")


def test_artificial_stress_backends_agree_and_act_only_in_tension():
    """Monaghan's artificial stress (an option, off by default): both backends give the same
    rates in tension, where it changes them; under uniform compression (no tensile principal
    stress, R = 0) the rates equal those without it to round-off."""
    mode = "plane_strain"
    ps = make_block(mode, seed=3, random_state=False)
    for p, acts in ((-1.0e9, True), (1.0e9, False)):  # tension, compression
        ps.p = np.full(ps.n, p)
        off = sph.compute_rates(ps, mode, sph.SPHOptions())
        on = [sph.compute_rates(ps, mode, sph.SPHOptions(artificial_stress=0.3, backend=b))
              for b in ("numpy", "numba")]
        scale = np.abs(off.dv_dt).max()
        np.testing.assert_allclose(on[0].dv_dt, on[1].dv_dt, atol=1e-11 * scale)
        changed = np.abs(on[1].dv_dt - off.dv_dt).max() > 1e-3 * scale
        assert changed == acts, p
