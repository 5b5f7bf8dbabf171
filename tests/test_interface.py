"""Tests of fesph_fenicsx.interface: slide-line correction (eq. 3), rigid wall, contact search."""

from __future__ import annotations

import numpy as np
import pytest

from fesph_fenicsx.interface import (
    ContactMassError,
    boundary_segments,
    find_contacts,
    rigid_wall_correct,
    segment_geometry,
    segment_lengths,
    slide_line_apply,
    slide_line_correct,
)

EPS = np.finfo(np.float64).eps
# Round-off identities: every corrected quantity is a sum of O(10) products of O(1)-scaled
# numbers, so a conserved sum changes by a few ulps of the largest term. 64 eps of the scale
# (the sum of |terms|) is a safe bound that still catches any O(1e-10) modelling error.
RTOL = 64 * EPS

K = 200  # pairs per random configuration


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def make_pairs(seed: int, xi_mode: str, master_mass: str = "finite", approach: str = "random"):
    """K independent penetrating pairs with random geometry, velocities and masses."""
    rng = np.random.default_rng(seed)
    x1 = rng.uniform(-2.0, 2.0, (K, 2))
    ang = rng.uniform(0.0, 2 * np.pi, K)
    L = rng.uniform(0.1, 1.0, K)
    x2 = x1 + L[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    _, tau, n = segment_geometry(np.arange(2 * K).reshape(2, K).T, np.concatenate([x1, x2]))
    xi = {"random": rng.uniform(0.0, 1.0, K), "0": np.zeros(K), "1e-12": np.full(K, 1e-12),
          "1": np.ones(K)}[xi_mode]
    d = -rng.uniform(0.0, 0.05, K) * L  # penetration up to 5 % of L
    xs = (1 - xi)[:, None] * x1 + xi[:, None] * x2 + d[:, None] * n
    v1, v2, vs = (rng.normal(0.0, 100.0, (K, 2)) for _ in range(3))
    if approach == "approaching":  # slave normal velocity 10–300 m/s into the segment
        vn = lambda v: np.einsum("ki,ki->k", v, n)  # noqa: E731
        excess = vn(vs) - (1 - xi) * vn(v1) - xi * vn(v2) + rng.uniform(10.0, 300.0, K)
        vs -= excess[:, None] * n
    ms = rng.uniform(0.5, 2.0, K) * 1e-3
    m1, m2 = (rng.uniform(0.5, 2.0, K) * 1e-3 for _ in range(2))
    if master_mass == "inf":
        m1[:] = np.inf
        m2[:] = np.inf
    return dict(xs=xs, vs=vs, ms=ms, x1=x1, v1=v1, m1=m1, x2=x2, v2=v2, m2=m2), xi, n, tau


XI_MODES = ["random", "0", "1e-12", "1"]


@pytest.fixture(params=[0, 1, 2])
def seed(request):
    return request.param


@pytest.mark.parametrize("xi_mode", XI_MODES)
def test_conservation(seed, xi_mode):
    """Linear momentum, angular momentum about the origin, centre of mass, first moment."""
    p, _xi, n, tau = make_pairs(seed, xi_mode)
    r = slide_line_correct(**p)
    m = np.stack([p["ms"], p["m1"], p["m2"]])[..., None]  # (3, K, 1)
    x0 = np.stack([p["xs"], p["x1"], p["x2"]])
    v0 = np.stack([p["vs"], p["v1"], p["v2"]])
    xa = np.stack([r.xs, r.x1, r.x2])
    va = np.stack([r.vs, r.v1, r.v2])
    assert r.approaching.any() and (~r.approaching).any()
    # Linear momentum, both components, per pair.
    scale = (m * np.abs(v0)).sum(axis=0)
    np.testing.assert_array_less(np.abs((m * va).sum(0) - (m * v0).sum(0)), RTOL * scale + 1e-300)
    # Angular momentum Σ m x × v about the origin at the contact configuration (the impulse
    # acts there; the later positional projection is a kinematic fix, see below).
    L0 = (m[..., 0] * _cross(x0, v0)).sum(0)
    L1 = (m[..., 0] * _cross(x0, va)).sum(0)
    scale_L = (m[..., 0] * np.linalg.norm(x0, axis=-1) * np.linalg.norm(va, axis=-1)).sum(0)
    np.testing.assert_array_less(np.abs(L1 - L0), RTOL * scale_L)
    # Centre of mass unchanged by the positional correction.
    scale_x = (m * np.abs(x0)).sum(0)
    np.testing.assert_array_less(np.abs((m * xa).sum(0) - (m * x0).sum(0)), RTOL * scale_x)
    # First moment along the segment of the normal shifts: Σ m s r = 0, r = (x − x1)·τ.
    s = np.einsum("pki,ki->pk", xa - x0, n)
    rr = np.einsum("pki,ki->pk", x0 - p["x1"], tau)
    # s = (x′ − x)·n carries the round-off of x′ (≈ eps |x|), hence |x| in the scale.
    scale_r = (m[..., 0] * (np.abs(s) + np.abs(x0).sum(-1)) * np.abs(rr)).sum(0)
    np.testing.assert_array_less(np.abs((m[..., 0] * s * rr).sum(0)), RTOL * scale_r + 1e-300)
    # Tangential velocities untouched (frictionless), to the round-off of adding (v·n) n.
    dvt = np.einsum("pki,ki->pk", va - v0, tau)
    np.testing.assert_array_less(np.abs(dvt), RTOL * np.abs(v0).sum(-1))


@pytest.mark.parametrize("master_mass", ["finite", "inf"])
@pytest.mark.parametrize("xi_mode", XI_MODES)
def test_no_relative_normal_velocity_and_no_penetration(seed, xi_mode, master_mass):
    """v_s′·n = (1 − ξ)v₁′·n + ξv₂′·n where approaching; slave exactly on the moved segment."""
    p, xi, n, _ = make_pairs(seed, xi_mode, master_mass, approach="approaching")
    r = slide_line_correct(**p)
    assert r.approaching.all()
    vn = lambda v: np.einsum("ki,ki->k", v, n)  # noqa: E731
    vscale = np.abs(vn(p["vs"])) + np.abs(vn(p["v1"])) + np.abs(vn(p["v2"]))
    gap_rate = vn(r.vs) - (1 - xi) * vn(r.v1) - xi * vn(r.v2)
    np.testing.assert_array_less(np.abs(gap_rate), RTOL * vscale)
    # Signed distance of the new slave to the new segment line and its parameter ξ.
    L, tau_a, n_a = segment_geometry(np.arange(2 * K).reshape(2, K).T,
                                     np.concatenate([r.x1, r.x2]))
    d_after = np.einsum("ki,ki->k", r.xs - r.x1, n_a)
    xi_after = np.einsum("ki,ki->k", r.xs - r.x1, tau_a) / L
    xscale = np.abs(p["xs"]).sum(-1) + np.abs(p["x1"]).sum(-1) + np.abs(p["x2"]).sum(-1)
    np.testing.assert_array_less(np.abs(d_after), RTOL * xscale)
    np.testing.assert_allclose(xi_after, xi, rtol=0, atol=RTOL * (xscale / L).max())
    if master_mass == "inf":  # rigid master: unchanged, slave takes the master's velocity
        for key, new in (("x1", r.x1), ("x2", r.x2), ("v1", r.v1), ("v2", r.v2)):
            np.testing.assert_array_equal(new, p[key])
        np.testing.assert_array_less(
            np.abs(vn(r.vs) - (1 - xi) * vn(p["v1"]) - xi * vn(p["v2"])), RTOL * vscale)


@pytest.mark.parametrize("master_mass", ["finite", "inf"])
@pytest.mark.parametrize("xi_mode", XI_MODES)
def test_energy_removed(seed, xi_mode, master_mass):
    """ΔE = g²/(2w) ≥ 0 and equals the kinetic-energy drop (finite masses)."""
    p, *_ = make_pairs(seed, xi_mode, master_mass)
    r = slide_line_correct(**p)
    assert np.all(r.energy >= 0.0)
    assert np.all(r.energy[~r.approaching] == 0.0)
    if master_mass == "finite":
        ke = lambda v, m: 0.5 * m * np.einsum("ki,ki->k", v, v)  # noqa: E731
        e0 = ke(p["vs"], p["ms"]) + ke(p["v1"], p["m1"]) + ke(p["v2"], p["m2"])
        e1 = ke(r.vs, p["ms"]) + ke(r.v1, p["m1"]) + ke(r.v2, p["m2"])
        # The difference of two O(e0) sums is exact to a few ulps of e0.
        np.testing.assert_allclose(e0 - e1, r.energy, rtol=0, atol=RTOL * e0.max())


@pytest.mark.parametrize("xi_mode, unused", [("0", "2"), ("1", "1")])
def test_segment_end_is_two_body_impact(xi_mode, unused):
    """At ξ = 0 (ξ = 1) the other end node takes no part: unchanged to round-off (the ξ
    recomputed from positions is ~1e-17, not exactly 0), and no 0·∞ or 0/0 anywhere."""
    p, _xi, _n, _ = make_pairs(3, xi_mode, approach="approaching")
    with np.errstate(all="raise"):
        r = slide_line_correct(**p)
    vscale = np.abs(p["vs"]).sum() + np.abs(p["v1"]).sum() + np.abs(p["v2"]).sum()
    np.testing.assert_allclose(getattr(r, "v" + unused), p["v" + unused], rtol=0,
                               atol=RTOL * vscale)
    np.testing.assert_allclose(getattr(r, "x" + unused), p["x" + unused], rtol=0,
                               atol=RTOL * np.abs(p["x" + unused]).max())
    assert np.all(np.isfinite(r.vs)) and np.all(r.energy > 0.0)


def test_separating_pair_untouched():
    """A separating pair is left alone; if it is penetrated it is only pushed out."""
    x1, x2 = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])  # n = (0, −1): slave below
    kw = dict(vs=[[3.0, -2.0]], ms=[1.0], x1=x1, v1=[[0.0, 1.0]], m1=[2.0], x2=x2,
              v2=[[0.5, 0.0]], m2=[3.0])
    r = slide_line_correct(xs=[[0.3, 0.0]], **kw)  # touching, moving away
    for new, old in ((r.xs, [[0.3, 0.0]]), (r.vs, kw["vs"]), (r.x1, x1), (r.v1, kw["v1"]),
                     (r.x2, x2), (r.v2, kw["v2"])):
        np.testing.assert_array_equal(new, old)
    assert r.energy[0] == 0.0 and not r.approaching[0]
    r = slide_line_correct(xs=[[0.3, 0.01]], **kw)  # penetrated, moving away
    np.testing.assert_array_equal(r.vs, kw["vs"])
    np.testing.assert_array_equal(r.v1, kw["v1"])
    assert r.energy[0] == 0.0
    assert r.xs[0, 1] < 0.01 and r.x1[0, 1] > 0.0  # pushed apart, not pulled


@pytest.mark.parametrize("which", ["slave", "segment", "node", "negative", "nan", "all_inf"])
def test_zero_mass_guard(which):
    """Zero/negative/NaN mass in a pair: reported with the pair index, nothing modified."""
    p, *_ = make_pairs(4, "random", approach="approaching")
    if which == "slave":
        p["ms"][7] = 0.0
    elif which == "segment":
        p["m1"][7] = 0.0
        p["m2"][7] = 0.0
    elif which == "node":
        p["m2"][7] = 0.0
    elif which == "negative":
        p["m1"][7] = -1.0
    elif which == "nan":
        p["ms"][7] = np.nan
    else:
        p["ms"][7] = p["m1"][7] = p["m2"][7] = np.inf
    before = {k: np.copy(v) for k, v in p.items()}
    with pytest.raises(ContactMassError, match="pair 7") as err:
        slide_line_correct(**p)
    assert err.value.index == 7
    xm = np.concatenate([p["x1"], p["x2"]])
    vm = np.concatenate([p["v1"], p["v2"]])
    mm = np.concatenate([p["m1"], p["m2"]])
    seg = np.stack([np.arange(K), np.arange(K) + K], axis=1)
    with pytest.raises(ContactMassError, match="pair 7"):
        slide_line_apply(p["xs"], p["vs"], p["ms"], xm, vm, mm, np.arange(K), seg, np.arange(K))
    for k, v in before.items():  # the in-place variant did not touch anything either
        np.testing.assert_array_equal(p[k], v)
    np.testing.assert_array_equal(xm, np.concatenate([before["x1"], before["x2"]]))
    np.testing.assert_array_equal(vm, np.concatenate([before["v1"], before["v2"]]))


def test_indexed_equals_independent_and_shared_nodes_conserve():
    """slide_line_apply on disjoint pairs == slide_line_correct (bitwise); shared nodes keep
    the global momentum balance (each sequential pair conserves)."""
    p, *_ = make_pairs(6, "random", approach="approaching")
    r = slide_line_correct(**p)
    xs, vs, ms = p["xs"].copy(), p["vs"].copy(), p["ms"].copy()
    xm = np.concatenate([p["x1"], p["x2"]])
    vm = np.concatenate([p["v1"], p["v2"]])
    mm = np.concatenate([p["m1"], p["m2"]])
    seg = np.stack([np.arange(K), np.arange(K) + K], axis=1)
    # Pairs in reverse order: independent pairs do not depend on the order.
    order = np.arange(K)[::-1]
    e, _ = slide_line_apply(xs, vs, ms, xm, vm, mm, order, seg, order)
    np.testing.assert_array_equal(vs, r.vs)
    np.testing.assert_array_equal(xm[:K], r.x1)
    np.testing.assert_array_equal(e[::-1], r.energy)
    # A polyline master of 5 segments and 12 slaves under it, many sharing nodes.
    rng = np.random.default_rng(7)
    xm = np.stack([np.linspace(0.0, 5.0, 6), rng.uniform(-0.05, 0.05, 6)], axis=1)
    seg = np.stack([np.arange(5, 0, -1), np.arange(4, -1, -1)], axis=1)  # right→left: n = +y
    vm = rng.normal(0.0, 10.0, (6, 2))
    mm = rng.uniform(1.0, 2.0, 6)
    xs = np.stack([rng.uniform(0.0, 5.0, 12), np.full(12, -0.1)], axis=1)
    vs = rng.normal(0.0, 10.0, (12, 2)) - [0.0, 50.0]  # into the master (−n)
    msl = rng.uniform(0.1, 0.5, 12)
    c = find_contacts(xs, seg, xm, max_depth=1.0)
    assert c.slave.size == 12 and np.unique(c.segment).size < 12
    P0 = (msl[:, None] * vs).sum(0) + (mm[:, None] * vm).sum(0)
    X0 = (msl[:, None] * xs).sum(0) + (mm[:, None] * xm).sum(0)
    e, app = slide_line_apply(xs, vs, msl, xm, vm, mm, c.slave, seg, c.segment)
    P1 = (msl[:, None] * vs).sum(0) + (mm[:, None] * vm).sum(0)
    X1 = (msl[:, None] * xs).sum(0) + (mm[:, None] * xm).sum(0)
    np.testing.assert_allclose(P1, P0, rtol=0, atol=RTOL * 100 * (mm.sum() + msl.sum()))
    np.testing.assert_allclose(X1, X0, rtol=0, atol=RTOL * 10 * (mm.sum() + msl.sum()))
    assert np.all(e >= 0.0) and app.any()


# --------------------------------------------------------------------------------------------
# Rigid wall
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("normal", [(0.0, 1.0), (1.0, 0.0), (1.0, -2.0)])
def test_rigid_wall(normal):
    """Pushes (normal velocity → 0, back on the plane) but never pulls."""
    nhat = np.asarray(normal) / np.hypot(*normal)
    t = np.array([-nhat[1], nhat[0]])
    point = np.array([0.2, -0.1])
    # behind+approaching, behind+leaving, on wall+leaving, on wall+approaching, in front
    d = np.array([-1e-3, -1e-3, 0.0, 0.0, 2e-3])
    vn = np.array([-5.0, 4.0, 3.0, -2.0, -7.0])
    vt = np.array([1.0, -2.0, 0.5, 0.0, 3.0])
    x = point + d[:, None] * nhat + np.array([0.0, 1.0, 2.0, 3.0, 4.0])[:, None] * t
    v = vn[:, None] * nhat + vt[:, None] * t
    m = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    r = rigid_wall_correct(x, v, m, point, normal)
    dn = (r.x - point) @ nhat
    # On the plane to round-off of |x| (the projection is x − d n̂).
    np.testing.assert_allclose(dn[:2], 0.0, atol=8 * EPS * np.abs(x).max())
    np.testing.assert_allclose(r.v[0] @ nhat, 0.0, atol=8 * EPS * np.abs(v[0]).sum())
    np.testing.assert_allclose(r.v[0] @ t, vt[0], rtol=8 * EPS)
    np.testing.assert_array_equal(r.v[1:], v[1:])  # leaving, touching or in front: no pull
    np.testing.assert_array_equal(r.x[2:], x[2:])
    np.testing.assert_array_equal(r.contact, [True, True, False, False, False])
    np.testing.assert_allclose(r.energy, [0.5 * 1.0 * 25.0, 0, 0, 0, 0], rtol=8 * EPS)


def test_rigid_wall_is_infinite_mass_slide_line():
    """The wall equals slide_line_correct with an infinite-mass, resting master segment."""
    p, *_ = make_pairs(8, "random", approach="approaching")
    x1 = np.tile([1.0, 0.0], (K, 1))
    x2 = np.tile([-1.0, 0.0], (K, 1))  # right → left: outward normal +y
    xs = np.stack([np.linspace(-0.9, 0.9, K), np.full(K, -1e-3)], axis=1)
    zero = np.zeros((K, 2))
    r = slide_line_correct(xs, p["vs"], p["ms"], x1, zero, np.inf, x2, zero, np.inf)
    w = rigid_wall_correct(xs, p["vs"], p["ms"], [0.0, 0.0], [0.0, 1.0])
    np.testing.assert_allclose(r.vs, w.v, rtol=0, atol=8 * EPS * np.abs(p["vs"]).max())
    np.testing.assert_allclose(r.xs, w.x, rtol=0, atol=8 * EPS)
    np.testing.assert_allclose(r.energy, w.energy, rtol=8 * EPS)


# --------------------------------------------------------------------------------------------
# Contact search
# --------------------------------------------------------------------------------------------


def brute_force_contacts(xs, seg, xn, dmax_frac, xi_tol, slave_node=None):
    best = {}
    L, tau, n = segment_geometry(seg, xn)
    for p in range(xs.shape[0]):
        for k in range(seg.shape[0]):
            if slave_node is not None and slave_node[p] in seg[k]:
                continue
            r = xs[p] - xn[seg[k, 0]]
            xi, d = r @ tau[k] / L[k], r @ n[k]
            if -xi_tol <= xi <= 1 + xi_tol and d < 0 and -d <= dmax_frac * L[k]:
                if p not in best or (-d, k) < (best[p][2], best[p][0]):
                    best[p] = (k, min(max(xi, 0.0), 1.0), -d)
    sl = np.array(sorted(best), dtype=np.int64)
    return sl, np.array([best[p][0] for p in sl]), np.array([best[p][1] for p in sl]), \
        np.array([best[p][2] for p in sl])


@pytest.mark.parametrize("with_nodes", [False, True])
def test_find_contacts_matches_brute_force(seed, with_nodes):
    """Random wavy closed polygon (a 'star' body) and random slaves, some behind two segments."""
    rng = np.random.default_rng(seed + 10)
    ns = 60
    th = np.sort(rng.uniform(0, 2 * np.pi, ns))
    rad = 1.0 + 0.2 * rng.uniform(-1, 1, ns)
    xn = np.stack([rad * np.cos(th), rad * np.sin(th)], axis=1)
    seg = np.stack([np.arange(ns), np.roll(np.arange(ns), -1)], axis=1)  # CCW: body on left
    xs = rng.uniform(-1.4, 1.4, (3000, 2))
    slave_node = None
    if with_nodes:  # the polygon's own nodes as slaves too: never paired with their segments
        xs = np.concatenate([xs, xn])
        slave_node = np.concatenate([np.full(3000, -1), np.arange(ns)])
    c = find_contacts(xs, seg, xn, depth_fraction=0.5, xi_tol=1e-6, slave_node=slave_node)
    sl, sg, xi, dp = brute_force_contacts(xs, seg, xn, 0.5, 1e-6, slave_node)
    assert sl.size > 50
    np.testing.assert_array_equal(c.slave, sl)
    np.testing.assert_array_equal(c.segment, sg)
    np.testing.assert_allclose(c.xi, xi, rtol=0, atol=4 * EPS)
    np.testing.assert_allclose(c.depth, dp, rtol=0, atol=4 * EPS)
    # The segments' lengths given by the caller (the body contacts have them): the same.
    length = segment_lengths(seg, xn)
    np.testing.assert_array_equal(length, segment_geometry(seg, xn)[0])
    c2 = find_contacts(xs, seg, xn, depth_fraction=0.5, xi_tol=1e-6, slave_node=slave_node,
                       seg_length=length)
    for name in ("slave", "segment", "xi", "depth"):
        np.testing.assert_array_equal(getattr(c2, name), getattr(c, name))
    with pytest.raises(ValueError, match="seg_length has shape"):
        find_contacts(xs, seg, xn, seg_length=length[:-1])


# --------------------------------------------------------------------------------------------
# Boundary segments
# --------------------------------------------------------------------------------------------


@pytest.fixture
def square_mesh():
    """2 × 2 unit squares on [0, 2]², each split into two counter-clockwise triangles."""
    xv = np.array([[i, j] for j in range(3) for i in range(3)], dtype=np.float64)
    cells = []
    for j in range(2):
        for i in range(2):
            a, b, c, d = 3 * j + i, 3 * j + i + 1, 3 * (j + 1) + i + 1, 3 * (j + 1) + i
            cells += [[a, b, c], [a, c, d]]
    return xv, np.array(cells)


def _check_outward(segs, cells, active, xv):
    """Each boundary edge's normal points away from the centroid of its (only) active cell."""
    _, _, n = segment_geometry(segs, xv)
    mid = 0.5 * (xv[segs[:, 0]] + xv[segs[:, 1]])
    act = cells[active]
    for k, (a, b) in enumerate(segs):
        owner = [c for c in act if a in c and b in c]
        assert len(owner) == 1
        assert (mid[k] - xv[owner[0]].mean(0)) @ n[k] > 0.0


@pytest.mark.parametrize("flip", [False, True])
def test_boundary_segments(square_mesh, flip):
    xv, cells = square_mesh
    if flip:  # clockwise cells, oriented back by the positions
        cells = cells[:, ::-1]
    x = xv if flip else None
    segs = boundary_segments(cells, np.ones(len(cells), bool), x)
    assert segs.shape == (8, 2)
    _check_outward(segs, cells[:, ::-1] if flip else cells, np.ones(len(cells), bool), xv)
    centroid = xv.mean(0)
    _, _, n = segment_geometry(segs, xv)
    mid = 0.5 * (xv[segs[:, 0]] + xv[segs[:, 1]])
    assert np.all(np.einsum("ki,ki->k", mid - centroid, n) > 0.0)


@pytest.mark.parametrize("cell, expected", [(0, 9), (2, 7), (5, 7), (6, 9)])
def test_boundary_segments_after_deactivation(square_mesh, cell, expected):
    """Removing a cell exposes its inner edges (reversed), drops its outer edges."""
    xv, cells = square_mesh
    active = np.ones(len(cells), bool)
    before = {tuple(e) for e in boundary_segments(cells, active)}
    active[cell] = False
    segs = boundary_segments(cells, active)
    assert segs.shape == (expected, 2)
    _check_outward(segs, cells, active, xv)
    c = cells[cell]
    own = [(c[0], c[1]), (c[1], c[2]), (c[2], c[0])]
    after = {tuple(e) for e in segs}
    for a, b in own:
        if (a, b) in before:
            assert (a, b) not in after and (b, a) not in after
        else:
            assert (b, a) in after


@pytest.mark.parametrize("move_positions", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_particle_slide_pass_equals_search_then_correction(seed, move_positions):
    """The compiled particle pass of the coupled slide lines (pushed-out segments, the
    contact filter, wall-pinned particles, the sequential correction) gives the same
    velocities and positions as find_contacts over the pushed-out surface followed by
    slide_line_apply on the kept pairs, its readable composition."""
    from fesph_fenicsx.interface import (
        XI_TOL_DEFAULT,
        _best_contacts,
        _particle_contacts,
        _particle_slide_kernel,
        shifted_segments,
    )

    rng = np.random.default_rng(seed)
    # A wavy FE surface along y = 0 (body below), segments left to right: outward normal +y.
    nn = 12
    xn = np.stack([np.linspace(0.0, 11.0, nn), 0.2 * rng.standard_normal(nn)], axis=1)
    seg = np.stack([np.arange(nn - 1), np.arange(1, nn)], axis=1)
    vn = rng.standard_normal((nn, 2))
    mn = rng.uniform(0.5, 2.0, nn)
    n = 40
    reach = rng.uniform(0.2, 0.4, n)
    px = np.stack([rng.uniform(0.5, 10.5, n), rng.uniform(-0.5, 0.9, n)], axis=1)
    pv = rng.standard_normal((n, 2)) - [0.0, 1.0]
    pm = rng.uniform(0.5, 2.0, n)
    inside = rng.uniform(size=n) < 0.2
    wall_p, wall_n = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])
    px[:3, 0] = reach[:3] + 1e-12  # three particles touching the wall x = 0: infinite mass
    R = float(reach.max())
    ns = seg.shape[0]
    length, nrm, shifted, _ = shifted_segments(xn, seg, R)
    ref_len, _, ref_nrm = segment_geometry(seg, xn)
    np.testing.assert_allclose(length, ref_len, rtol=1e-15)
    np.testing.assert_allclose(nrm, ref_nrm, rtol=1e-15)
    s2 = np.stack([np.arange(ns), ns + np.arange(ns)], axis=1)
    # reference: search over the pushed-out surface, filter, correct
    hits = find_contacts(px, s2, shifted, max_depth=2.0 * R)
    keep = (((hits.depth - R) <= 0.0) & (hits.depth >= R - reach[hits.slave])
            | inside[hits.slave])
    sl, sg = hits.slave[keep], hits.segment[keep]
    assert sl.size > 3
    off = reach[sl, None] * nrm[sg]
    xs, vs = px[sl] - off, pv[sl].copy()
    on_wall = (px[sl, 0] - reach[sl]) <= 1e-9 * reach[sl]
    ms = np.where(on_wall, np.inf, pm[sl])
    xm, vm = xn.copy(), vn.copy()
    e_ref, _ = slide_line_apply(xs, vs, ms, xm, vm, mn, np.arange(sl.size), seg, sg)
    v_ref, x_ref = pv.copy(), px.copy()
    v_ref[sl] = vs
    if move_positions:
        x_ref[sl] = xs + off
    # compiled pass, with the candidates of all pairs
    ps_, ks_ = np.repeat(np.arange(n), ns), np.tile(np.arange(ns), n)
    best_k, best_d, any_hit, ask = _particle_contacts(ps_, ks_, px, s2, shifted, reach, R,
                                                      XI_TOL_DEFAULT)
    ref_k, _, ref_d = _best_contacts(ps_, ks_, px, s2, shifted, np.full(ns, 2.0 * R),
                                     XI_TOL_DEFAULT, np.full(n, -1, np.int64))
    assert np.array_equal(best_k, ref_k) and np.array_equal(best_d, ref_d)
    hit = ref_k >= 0
    assert any_hit == hit.any()
    assert np.array_equal(ask, np.flatnonzero(hit & ~((ref_d - R <= 0.0) & (ref_d >= R - reach))))
    px2, pv2, xn2, vn2 = px.copy(), pv.copy(), xn.copy(), vn.copy()
    status, sl2, sg2, e2 = _particle_slide_kernel(px2, pv2, pm, reach, R, best_k, best_d,
                                                  inside, wall_p, wall_n, xn2, vn2, mn, seg,
                                                  nrm, move_positions)
    assert status == -1
    assert np.array_equal(sl2, sl) and np.array_equal(sg2, sg)
    assert np.array_equal(pv2, v_ref) and np.array_equal(vn2, vm)
    assert np.array_equal(px2, x_ref)
    assert np.array_equal(xn2, xm if move_positions else xn)
    assert np.array_equal(e2, e_ref)
    # a massless node on a contacted segment: reported before anything moves
    mn0 = mn.copy()
    mn0[seg[sg[0], 0]] = 0.0
    px3, pv3, vn3 = px.copy(), pv.copy(), vn.copy()
    status, *_ = _particle_slide_kernel(px3, pv3, pm, reach, R, best_k, best_d, inside,
                                        wall_p, wall_n, xn.copy(), vn3, mn0, seg, nrm, True)
    assert status == 0
    assert np.array_equal(pv3, pv) and np.array_equal(vn3, vn) and np.array_equal(px3, px)


def test_booked_sum_is_numpy_1x_sum_bit_for_bit():
    """The compiled sum both slide-line paths book their energy with is NumPy's pairwise
    ``a.sum()`` to the bit: every length through the pairwise blocks (< 8, ≤ 128, halves),
    mixed signs and magnitudes, signed zeros, empty; above NumPy 1.x's buffer of 8192 terms,
    that sum chunk by chunk (NumPy ≥ 2.3 sums a long array in one pass)."""
    from fesph_fenicsx.interface import booked_sum

    def numpy_1x_sum(a):
        out = 0.0
        for lo in range(0, a.size, 8192):
            out += a[lo:lo + 8192].sum()
        return out if a.size else a.sum()

    rng = np.random.default_rng(11)
    sizes = [*range(0, 300), 1000, 8191, 8192, 8193, 9000, 20000, 50000]
    for n in sizes:
        for t in range(3):
            a = rng.standard_normal(n) * np.exp(rng.uniform(-20.0, 20.0, n))
            if t == 0:
                a = np.abs(a)  # energies are ≥ 0
            want, got = numpy_1x_sum(a), booked_sum(a)
            assert got == want and np.signbit(got) == np.signbit(want), (n, t)
            if n <= 8192:
                assert got == a.sum(), (n, t)
    for a in (np.array([-0.0]), np.full(9, -0.0), np.full(200, -0.0), np.zeros(0)):
        assert booked_sum(a) == a.sum() and np.signbit(booked_sum(a)) == np.signbit(a.sum())


def _slide_scene(rng, nn=12, n=40):
    """FE nodes (a wavy surface along y = 0, the body below, within more nodes that are not
    on it), particles above and in it, the nodes' rows and the surface segments."""
    n_fe = nn + 7
    fx = rng.uniform(0.0, 11.0, (n_fe, 2))
    fx[:, 1] -= 12.0
    rows = rng.permutation(n_fe)[:nn]  # the surface nodes' rows in the FE arrays
    fx[rows] = np.stack([np.linspace(0.0, 11.0, nn), 0.2 * rng.standard_normal(nn)], axis=1)
    fv = rng.standard_normal((n_fe, 2))
    fm = rng.uniform(0.5, 2.0, n_fe)
    seg = np.stack([np.arange(nn - 1), np.arange(1, nn)], axis=1)
    reach = rng.uniform(0.2, 0.4, n)
    px = np.stack([rng.uniform(0.5, 10.5, n), rng.uniform(-0.5, 0.9, n)], axis=1)
    pv = rng.standard_normal((n, 2)) - [0.0, 1.0]
    pm = rng.uniform(0.5, 2.0, n)
    px[:3, 0] = reach[:3] + 1e-12  # three particles touching the wall x = 0
    # FE cells: each surface segment with a node below (some particles inside them)
    below = np.setdiff1d(np.arange(n_fe), rows)
    cells = np.stack([rows[seg[:, 0]], below[np.arange(nn - 1) % below.size],
                      rows[seg[:, 1]]], axis=1)
    fx[below] = np.stack([np.linspace(0.5, 10.5, below.size), np.full(below.size, -1.5)], 1)
    active = rng.uniform(size=cells.shape[0]) < 0.8
    fixed = np.zeros((n_fe, 2), dtype=bool)
    fixed[rows[0], 0] = True
    return fx, fv, fm, rows, seg, px, pv, pm, reach, cells, active, fixed


@pytest.mark.parametrize("move_positions", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_particle_slide_step_equals_its_separate_steps(seed, move_positions):
    """The one-rank slide-line step in one call (gather, pushed-out segments, zero-length
    check, search radius, Verlet candidates, pass) leaves particles, FE nodes, the
    list's state and the booked energy bit for bit where the separate steps leave them
    (NodeExchange-style gather, shifted_segments, contact_search_radius, VerletPairs.pairs,
    _particle_slide_pass), over a few steps with reuse, a key change and a rebuild; a
    zero-length segment is reported with nothing changed."""
    from fesph_fenicsx.interface import (
        XI_TOL_DEFAULT,
        VerletPairs,
        _particle_slide_pass,
        _particle_slide_step,
        contact_search_radius,
        shifted_segments,
    )

    rng = np.random.default_rng(seed)
    fx, fv, fm, rows, seg, px, pv, pm, reach, cells, active, fixed = _slide_scene(rng)
    R = float(reach.max())
    ns = seg.shape[0]
    wall_p, wall_n = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])
    local, pos = rows[np.argsort(rows)], np.argsort(rows)  # (as NodeExchange: sorted local)
    a = [fx.copy(), fv.copy(), px.copy(), pv.copy(), VerletPairs()]  # one call
    b = [fx.copy(), fv.copy(), px.copy(), pv.copy(), VerletPairs()]  # separate steps
    applied = 0
    for step, key in enumerate((0, 0, 0, 1, 1, 1)):
        for s in (a, b):  # the same motion for both
            s[2] += 0.002 * np.sin(np.arange(px.size) + step).reshape(-1, 2)
            s[0][rows, 1] += 0.001 * step
        if step == 5:  # far jump of a particle: a rebuild with the same key
            for s in (a, b):
                s[2][5] += [0.0, 2.0]
        # one call
        ax, av, apx, apv, vp = a
        bad, status, sl, sg, energy, rebuilt, *state = _particle_slide_step(
            rows, seg, ax, av, fm, apx, apv, pm, reach, R, XI_TOL_DEFAULT, cells, active,
            fixed, wall_p, wall_n, move_positions, local, pos, *vp.state(key))
        if rebuilt:
            vp.adopt(key, *state)
        # separate steps
        bx, bv, bpx, bpv, vq = b
        xn, vn, mn = bx[rows], bv[rows], fm[rows]
        length, nrm, shifted, mid = shifted_segments(xn, seg, R)
        assert (length > 0.0).all() and bad == -1
        radius = contact_search_radius(length, np.full(ns, 2.0 * R))
        ps, ks = vq.pairs(bpx, mid, radius, key=key)
        s2 = np.stack([np.arange(ns), ns + np.arange(ns)], axis=1)
        status2, sl2, sg2, e2 = _particle_slide_pass(
            ps, ks, bpx, bpv, pm, s2, shifted, reach, R, XI_TOL_DEFAULT, bx, bv, cells,
            active, fixed, wall_p, wall_n, xn, vn, mn, seg, nrm, move_positions, local, pos)
        assert status == status2 and np.array_equal(sl, sl2) and np.array_equal(sg, sg2)
        assert energy == e2.sum() and energy >= 0.0
        for u, w in zip(a[:4], b[:4]):
            assert np.array_equal(u, w)
        assert vp.n_builds == vq.n_builds and vp._radius == vq._radius
        assert np.array_equal(vp.a, vq.a) and np.array_equal(vp.b, vq.b)
        assert np.array_equal(vp._xa0, vq._xa0) and np.array_equal(vp._xb0, vq._xb0)
        applied += sl.size
    # built, rebuilt for key 1 and after the jump (and after corrections that moved
    # particles past the skin), reused otherwise
    assert applied > 0 and a[4].n_builds >= 3
    assert move_positions or a[4].n_builds == 3
    # a zero-length segment: its index, nothing moved, the list untouched
    ax, av, apx, apv, vp = a
    ax[rows[4]] = ax[rows[3]]
    before = [u.copy() for u in (ax, av, apx, apv)]
    bad, status, sl, *_, rebuilt, _, _, _, _, _ = _particle_slide_step(
        rows, seg, ax, av, fm, apx, apv, pm, reach, R, XI_TOL_DEFAULT, cells, active, fixed,
        wall_p, wall_n, move_positions, local, pos, *vp.state(2))
    assert bad == 3 and status == -3 and sl.size == 0 and not rebuilt
    for u, w in zip(before, (ax, av, apx, apv)):
        assert np.array_equal(u, w)
