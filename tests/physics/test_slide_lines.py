"""The slide-line correction of eq. (3) (ALGORITHM.md §5.2), the solver's rigid wall as its
infinite-mass limit, the contact search and the boundary segments of the active region.

Random pair configurations exercise the closed form (J = g/w, ΔE = g²/(2w), the positional
split P = −d/w); every check is a conservation law or a kinematic condition at round-off.
"""

from __future__ import annotations

import numpy as np
import pytest

from fesph_fenicsx.contact.segments import find_contacts, segment_geometry, segment_lengths
from fesph_fenicsx.contact.slide_line import (
    ContactMassError,
    slide_line_apply,
    slide_line_correct,
)
from fesph_fenicsx.contact.surface import boundary_segments
from fesph_fenicsx.contact.walls import wall_constraint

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
# The rigid wall (contact.walls.wall_constraint: the predictor's constraint on v^{n+½})
# --------------------------------------------------------------------------------------------
def wall(point, normal, friction: float = 0.0):
    """The ``walls`` argument of wall_constraint for one wall at rest (unit normal)."""
    n = np.asarray(normal, dtype=float)
    return (np.array([point], dtype=float), np.array([n / np.hypot(*n)]), np.zeros((1, 2)),
            np.array([friction]))


def test_wall_is_infinite_mass_slide_line():
    """For points on or behind a wall (gap 0) the wall's velocity constraint v·n ≥ 0 is the
    slide line against an infinite-mass, resting master segment: the same velocities (the
    normal component removed where approaching, the tangential one kept) and the same
    removed energy ½ m (v·n)² (the wall's work −Σ m Δv·(v_old + v)/2 with v_old = v^{n+½}
    before the constraint), to a few ulps. The wall does not move points: the predictor
    puts x^{n+1} = xⁿ + Δt v^{n+½} after it, which then does not cross the wall."""
    p, *_ = make_pairs(8, "random", approach="approaching")
    x1 = np.tile([1.0, 0.0], (K, 1))
    x2 = np.tile([-1.0, 0.0], (K, 1))  # right → left: outward normal +y
    depth = np.where(np.arange(K) % 2 == 0, 0.0, -1e-3)  # on the wall, or behind it
    xs = np.stack([np.linspace(-0.9, 0.9, K), depth], axis=1)
    zero = np.zeros((K, 2))
    r = slide_line_correct(xs, p["vs"], p["ms"], x1, zero, np.inf, x2, zero, np.inf)
    v = p["vs"].copy()
    work, rubbed = wall_constraint(xs.copy(), p["vs"].copy(), v, p["ms"], np.zeros(0), K,
                                   1e-8, wall((0.0, 0.0), (0.0, 1.0)))
    assert rubbed == 0.0
    approaching = p["vs"][:, 1] < 0.0
    assert approaching.any() and (~approaching).any()
    np.testing.assert_array_equal(r.approaching, approaching)
    np.testing.assert_allclose(r.vs, v, rtol=0, atol=8 * EPS * np.abs(p["vs"]).max())
    np.testing.assert_allclose(r.energy.sum(), work, rtol=8 * EPS)


@pytest.mark.parametrize("normal", [(0.0, 1.0), (1.0, 0.0), (1.0, -2.0)])
def test_wall_pushes_never_pulls(normal):
    """A point that would cross the wall in this step gets the normal velocity that puts it
    on the wall at the end of the step (behind it or touching: v·n = 0), tangential velocity
    kept; a point leaving, or approaching too slowly to reach it, is left alone: the wall
    pushes, never pulls. The booked work is ½ m (v·n)² for a point stopped dead, positive
    for one slowed, zero for the others; the first n_owned points only are booked."""
    nhat = np.asarray(normal) / np.hypot(*normal)
    t = np.array([-nhat[1], nhat[0]])
    point = np.array([0.2, -0.1])
    dt = 1e-6  # s
    # behind+approaching, behind+leaving, on wall+leaving, on wall+approaching,
    # in front+too slow to reach it, in front+fast (crosses), in front+fast (not owned)
    d = np.array([-1e-3, -1e-3, 0.0, 0.0, 2e-3, 2e-3, 2e-3])
    vn = np.array([-5.0, 4.0, 3.0, -2.0, -7.0, -4e3, -4e3])
    vt = np.array([1.0, -2.0, 0.5, 0.0, 3.0, 1.0, 1.0])
    x = point + d[:, None] * nhat + np.arange(7.0)[:, None] * t
    v = vn[:, None] * nhat + vt[:, None] * t
    m = np.arange(1.0, 8.0)
    v_new = v.copy()
    work, rubbed = wall_constraint(x, v.copy(), v_new, m, np.zeros(0), 6, dt,
                                   wall(point, normal))
    assert rubbed == 0.0
    vn_new, vt_new = v_new @ nhat, v_new @ t
    # Round-off: the velocities to a few ulps of |v|; the gap the wall reads from the
    # positions carries a few ulps of |x − p|, which −gap/Δt turns into a velocity.
    vtol = 8 * EPS * (np.abs(v).max() + np.abs(x - point).max() / dt)
    # Stopped at the wall: behind or touching and approaching.
    np.testing.assert_allclose(vn_new[[0, 3]], 0.0, atol=vtol)
    # Slowed to land on the wall at the end of the step: v·n = −gap/Δt.
    np.testing.assert_allclose(vn_new[5:], -d[5:] / dt, rtol=0, atol=vtol)
    np.testing.assert_allclose(vt_new, vt, atol=vtol)  # frictionless
    np.testing.assert_array_equal(v_new[[1, 2, 4]], v[[1, 2, 4]])  # no pull, no reach
    # The booked work is −Σ m Δv·(v_old + v_new)/2 over the owned points (a few ulps) ...
    dv = v_new - v
    booked = -(m[:6, None] * dv[:6] * 0.5 * (v[:6] + v_new[:6])).sum()
    np.testing.assert_allclose(work, booked, rtol=8 * EPS)
    # ... which is ½ m (v·n)² for the points stopped dead plus the positive work of slowing
    # point 5 (to the velocity round-off above, relative to |v·n|).
    slowed = -m[5] * (vn_new[5] - vn[5]) * 0.5 * (vn[5] + vn_new[5])
    assert slowed > 0.0
    removed = 0.5 * m[[0, 3]] * vn[[0, 3]] ** 2
    np.testing.assert_allclose(work, removed.sum() + slowed, rtol=vtol / 2.0)
    np.testing.assert_array_equal(x, point + d[:, None] * nhat
                                  + np.arange(7.0)[:, None] * t)  # positions untouched


@pytest.mark.parametrize("normal", [(0.0, 1.0), (1.0, -2.0)])
def test_wall_friction_is_coulomb(normal):
    """With μ a point the wall pushes by Δvₙ loses min(μ Δvₙ, |v_t|) of its tangential
    velocity (sliding: μ Δvₙ; sticking: all of it), a point it does not push keeps it; the
    normal part is as without friction, and the friction work booked is the tangential
    part of −Σ m Δv·(v_old + v_new)/2 (≥ 0 on a wall at rest)."""
    mu, dt = 0.3, 1e-6
    nhat = np.asarray(normal) / np.hypot(*normal)
    t = np.array([-nhat[1], nhat[0]])
    # on the wall: approaching and sliding fast, approaching and sliding slowly, leaving
    vn = np.array([-10.0, -10.0, 5.0])
    vt = np.array([8.0, -1.0, 4.0])
    x = np.arange(3.0)[:, None] * t
    v = vn[:, None] * nhat + vt[:, None] * t
    m = np.array([1.0, 2.0, 3.0])
    v_new = v.copy()
    pushed, rubbed = wall_constraint(x, v.copy(), v_new, m, np.zeros(0), 3, dt,
                                     wall((0.0, 0.0), normal, mu))
    tol = 16 * EPS * np.abs(v).max()
    np.testing.assert_allclose(v_new @ nhat, [0.0, 0.0, 5.0], atol=tol)
    np.testing.assert_allclose(v_new @ t, [8.0 - mu * 10.0, 0.0, 4.0], atol=tol)
    dv_t = (v_new - v) @ t
    heat = -(m * dv_t * 0.5 * ((v + v_new) @ t)).sum()
    assert rubbed == pytest.approx(heat, rel=1e-12) and rubbed > 0.0
    assert pushed == pytest.approx(0.5 * (m[:2] * vn[:2] ** 2).sum(), rel=1e-12)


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
    """The outline of the active region, every normal outward (clockwise cells flipped back
    by the positions)."""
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
