"""The compiled (Numba) loops of constitutive.py and fe.py against their NumPy statements.

Each kernel must give its NumPy twin's result to round-off: the two differ only in the order
of a few sums (einsum/matmul against an explicit loop), so every comparison is at a few × eps
of the magnitude of the terms that enter that result (not of the result, which can cancel).
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from fesph_fenicsx import constitutive
from fesph_fenicsx.constitutive import EOSLimitError, PointState
from fesph_fenicsx.fe import FESolid
from fesph_fenicsx.materials import PRESETS, TAYLOR_STEEL, PointParameters

EPS = np.finfo(np.float64).eps
TOL = 16 * EPS  # a few roundings per term, each amplified at most by a sum of three terms
N = 400  # points per random state


@pytest.fixture(params=list(PRESETS.values()), ids=list(PRESETS))
def material(request):
    return request.param


def params(material, n: int) -> PointParameters:
    return PointParameters.gather([material], np.zeros(n, dtype=np.int64))


def random_state(rng, m, n: int, eta_range: tuple[float, float], stress: float
                 ) -> tuple[PointState, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """A random state at tⁿ and step data: (state, ρⁿ⁺¹, D, W, Δt, q).

    Deviators up to ``stress``·Y₀ in von Mises norm (so, above 1, partly yielding), η of the
    old and new densities in ``eta_range`` (compression η > 0, tension η < 0), energies of
    both signs and q ≥ 0 where tr D < 0 (as the artificial viscosity makes it).
    """
    par = params(m, n)
    a = rng.normal(size=(n, 3, 3))
    s0 = constitutive.deviator(0.5 * (a + a.transpose(0, 2, 1)))
    s0 *= (stress * m.Y0 * rng.uniform(0.0, 1.0, n) / constitutive.von_mises(s0))[:, None, None]
    rho0 = m.rho0 / (1.0 - rng.uniform(*eta_range, n))
    rho1 = m.rho0 / (1.0 - rng.uniform(*eta_range, n))
    e0 = rng.uniform(-1e4, 1e5, n)  # J/kg
    p0 = constitutive.pressure(rho0, e0, par)
    st = PointState(rho=rho0, e=e0, p=p0, sdev=s0, eps_p=rng.uniform(0.0, 0.5, n),
                    q=np.zeros(n))
    dt = 1e-8  # s
    a = rng.normal(size=(n, 3, 3))
    D = 1e4 * 0.5 * (a + a.transpose(0, 2, 1))  # 1/s: Δt|2G D| ~ Y₀/10 per step
    a = rng.normal(size=(n, 3, 3))
    W = 1e5 * 0.5 * (a - a.transpose(0, 2, 1))  # 1/s: large spin rotates s noticeably
    trD = np.trace(D, axis1=1, axis2=2)
    q = np.where(trD < 0.0, rng.uniform(0.0, 1e8, n), 0.0)  # Pa
    return st, rho1, D, W, dt, q


CASES = {
    "compression-elastic": ((0.0, 0.2), 0.5),
    "compression-yielding": ((0.0, 0.2), 1.5),
    "tension-elastic": ((-0.1, 0.0), 0.5),
    "tension-yielding": ((-0.1, 0.0), 1.5),
    "mixed-yielding": ((-0.1, 0.3), 1.5),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("with_failed", [False, True], ids=["intact", "failed"])
@pytest.mark.parametrize("with_q", [False, True], ids=["q0", "q"])
def test_update_kernel_matches_numpy(material, case, with_failed, with_q):
    m = material
    rng = np.random.default_rng(zlib.crc32(f"{m.name}-{case}-{with_failed}-{with_q}".encode()))
    eta_range, stress = CASES[case]
    st, rho1, D, W, dt, q = random_state(rng, m, N, eta_range, stress)
    par = params(m, N)
    failed = rng.uniform(size=N) < 0.3 if with_failed else None
    q = q if with_q else None
    a, b = st.take(slice(None)), st.take(slice(None))
    constitutive.update(a, rho1, D, W, dt, par, q, failed)
    constitutive.update_numpy(b, rho1, D, W, dt, par, q, failed)

    # The case exercises what it says it does.
    yielded = b.eps_p > st.eps_p
    if stress > 1.0:
        assert yielded.any()
    if with_failed:
        assert np.all(b.sdev[failed] == 0.0)

    # Exact: the density and q are copied, failed points have exactly s = 0.
    np.testing.assert_array_equal(a.rho, b.rho)
    np.testing.assert_array_equal(a.q, b.q)
    if with_failed:
        np.testing.assert_array_equal(a.sdev[failed], 0.0)

    # Deviator: the trial stress sums sⁿ and Δt(2G D' + W·s + (W·s)ᵀ) componentwise.
    G = par.G[:, None, None]
    s_scale = (np.abs(st.sdev).max(axis=(1, 2)) + dt * (2 * G * np.abs(D)).max(axis=(1, 2))
               + 6 * dt * np.abs(W).max(axis=(1, 2)) * np.abs(st.sdev).max(axis=(1, 2)))
    assert np.all(np.abs(a.sdev - b.sdev).max(axis=(1, 2)) <= TOL * s_scale)
    # Plastic strain: Δε̄ᵖ = (σ_eq* − Y₀)/(3G) cancels; its error is eps·σ_eq*/(3G).
    seq_trial = constitutive.von_mises(b.sdev) + 3 * par.G * (b.eps_p - st.eps_p)
    assert np.all(np.abs(a.eps_p - b.eps_p) <= TOL * (st.eps_p + seq_trial / (3 * par.G)))
    # Energy: e⁰, the pressure work and the deviatoric work are summed, then divided by
    # 1 + ½BΔv ≈ 1; the scale is the sum of their magnitudes.
    dv = 1.0 / rho1 - 1.0 / st.rho
    qq = np.zeros(N) if q is None else q
    p_ref, _ = constitutive.cold_pressure(1.0 - par.rho0 / rho1, par.rho0, par.c0, par.s,
                                          par.gamma0)
    w_scale = (0.5 * dt * np.einsum("nij,nij->n", np.abs(st.sdev) + np.abs(b.sdev), np.abs(D))
               / (0.5 * (st.rho + rho1)))
    e_scale = np.abs(st.e) + 0.5 * (np.abs(st.p) + np.abs(p_ref) + 2 * qq) * np.abs(dv) + w_scale
    assert np.all(np.abs(a.e - b.e) <= TOL * e_scale)
    # Pressure p = p_ref(ρ¹) + Γ₀ρ₀e¹.
    p_scale = np.abs(p_ref) + par.gamma0 * par.rho0 * e_scale
    assert np.all(np.abs(a.p - b.p) <= TOL * p_scale)
    if with_failed:  # the no-tension cut is taken at the same points
        np.testing.assert_array_equal(a.p[failed] == 0.0, b.p[failed] == 0.0)


@pytest.mark.parametrize("bad_rho", ["past_limit", "zero", "nan"])
def test_update_kernel_raises_like_check_compression(material, bad_rho):
    """The first bad point is named with check_compression's message; nothing is written."""
    m = material
    rng = np.random.default_rng(7)
    st, rho1, D, W, dt, q = random_state(rng, m, 20, (0.0, 0.2), 1.5)
    par = params(m, 20)
    rho1[5] = {"past_limit": m.rho0 / (1.0 - 1.01 / m.s), "zero": 0.0, "nan": math.nan}[bad_rho]
    rho1[11] = 0.0  # a second bad point: the first one is reported
    with pytest.raises(EOSLimitError) as ref:
        constitutive.check_compression(rho1, par)
    before = st.take(slice(None))
    with pytest.raises(EOSLimitError) as err:
        constitutive.update(st, rho1, D, W, dt, par, q)
    assert err.value.index == ref.value.index == 5
    assert str(err.value) == str(ref.value)
    for f in PointState.FIELDS:
        np.testing.assert_array_equal(getattr(st, f), getattr(before, f))


@pytest.mark.parametrize("eta_range", [(0.0, 0.5), (-0.3, 0.0)], ids=["compression", "tension"])
def test_bulk_sound_speed_kernel_matches_numpy(material, eta_range):
    m = material
    rng = np.random.default_rng(3)
    eta = rng.uniform(eta_range[0], eta_range[1] / m.s if eta_range[1] > 0 else 0.0, N)
    rho = m.rho0 / (1.0 - eta)
    p = constitutive.pressure(rho, rng.uniform(-1e5, 1e6, N), params(m, N))
    par = params(m, N)
    ref = constitutive.bulk_sound_speed_numpy(rho, p, par)
    cb = constitutive.bulk_sound_speed(rho, p, par)
    # c_b² sums two terms of either sign; the square root halves the relative error.
    c2_scale = (np.abs(constitutive.cold_pressure(eta, par.rho0, par.c0, par.s, par.gamma0)[1])
                + np.abs(p) * par.gamma0) * par.rho0 / rho**2
    np.testing.assert_array_less(np.abs(cb**2 - ref**2), TOL * c2_scale + 1e-300)
    # Broadcasting as in NumPy: a scalar pressure against n points.
    np.testing.assert_allclose(constitutive.bulk_sound_speed(rho, 0.0, par),
                               constitutive.bulk_sound_speed_numpy(rho, 0.0, par), rtol=TOL)


@pytest.mark.parametrize("eta_range", [(0.0, 0.5), (-0.3, 0.0)], ids=["compression", "tension"])
def test_pressure_kernel_matches_numpy(material, eta_range):
    """The compiled p(ρ, e) equals the NumPy reference (same operations), and a density
    past the EOS limit raises the reference's error."""
    m = material
    rng = np.random.default_rng(4)
    eta = rng.uniform(eta_range[0], eta_range[1] / m.s if eta_range[1] > 0 else 0.0, N)
    rho = m.rho0 / (1.0 - eta)
    e = rng.uniform(-1e5, 1e6, N)
    par = params(m, N)
    np.testing.assert_array_equal(constitutive.pressure(rho, e, par),
                                  constitutive.pressure_numpy(rho, e, par))
    rho_bad = rho.copy()
    rho_bad[7] = m.rho0 / (1.0 - 1.01 / m.s)
    with pytest.raises(constitutive.EOSLimitError) as err:
        constitutive.pressure(rho_bad, e, par)
    with pytest.raises(constitutive.EOSLimitError) as ref:
        constitutive.pressure_numpy(rho_bad, e, par)
    assert str(err.value) == str(ref.value) and err.value.index == 7


def test_bulk_sound_speed_kernel_clips_and_propagates_nan():
    par = params(TAYLOR_STEEL, 3)
    rho = np.array([TAYLOR_STEEL.rho0, 0.5 * TAYLOR_STEEL.rho0, math.nan])
    p = np.array([0.0, -1e12, 0.0])  # a huge tension makes c_b² < 0
    np.testing.assert_array_equal(constitutive.bulk_sound_speed(rho, p, par),
                                  constitutive.bulk_sound_speed_numpy(rho, p, par))


def test_artificial_viscosity_kernel_matches_numpy():
    rng = np.random.default_rng(5)
    rho = rng.uniform(7e3, 9e3, N)
    length = rng.uniform(1e-4, 1e-3, N)
    trD = rng.normal(scale=1e5, size=N)
    trD[:3] = (0.0, -0.0, math.nan)
    cb = rng.uniform(3e3, 5e3, N)
    for Cq, Cl in ((1.5, 0.06), (0.0, 0.0), (2.0, 0.1)):
        q = constitutive.artificial_viscosity(rho, length, trD, cb, Cq, Cl)
        ref = constitutive.artificial_viscosity_numpy(rho, length, trD, cb, Cq, Cl)
        # Two terms of the same sign (tr D < 0): a few roundings relative.
        np.testing.assert_allclose(q, ref, rtol=TOL, atol=0.0)
        assert np.all(q[trD >= 0] == 0.0) and q[2] == 0.0


# -- fe.py -------------------------------------------------------------------------------------
EXTENT = (4e-3, 6e-3)  # m


@pytest.fixture
def fe(make_scene, mode) -> FESolid:
    return FESolid(make_scene(mode, n=(5, 7), extent=EXTENT, distorted=True), [TAYLOR_STEEL])


def moved(fe: FESolid, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Node positions moved by a random ~2 % of the cell size (cells stay valid), and a random
    velocity (m/s); the same on every rank (drawn per global node)."""
    n_global = fe.V.dofmap.index_map.size_global
    table = np.random.default_rng(seed).normal(size=(n_global, 4))[fe.global_node]
    x = fe.x + 0.02 * 1e-3 * table[:, :2]
    x[:, 0] = np.where(fe.x[:, 0] == 0.0, 0.0, x[:, 0])  # keep r = 0 on the axis
    return x, 100.0 * table[:, 2:]


def numpy_geometry(fe: FESolid, x: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    """The cell geometry in NumPy, the formulas of FESolid's docstrings."""
    p, u = x[fe.cells], v[fe.cells]
    area2 = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
             - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    a = 0.5 * np.abs(area2)
    edges = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    longest = np.sqrt((edges**2).sum(axis=2).max(axis=1))
    grad = np.empty((fe.n_cells, 3, 2))
    for k in range(3):
        b, c = (k + 1) % 3, (k + 2) % 3
        grad[:, k, 0] = p[:, b, 1] - p[:, c, 1]
        grad[:, k, 1] = p[:, c, 0] - p[:, b, 0]
    grad /= area2[:, None, None]
    L = np.einsum("nai,naj->nij", u, grad)
    D, W = np.zeros((fe.n_cells, 3, 3)), np.zeros((fe.n_cells, 3, 3))
    D[:, :2, :2] = 0.5 * (L + L.transpose(0, 2, 1))
    W[:, :2, :2] = 0.5 * (L - L.transpose(0, 2, 1))
    vol = a
    if fe.axisymmetric:
        D[:, 2, 2] = u[:, :, 0].mean(axis=1) / p[:, :, 0].mean(axis=1)
        vol = 2.0 * math.pi * p[:, :, 0].mean(axis=1) * a
    return {"area": 0.5 * fe.orientation * area2, "volume": vol, "l_alt": 2.0 * a / longest,
            "l_sqrt": np.sqrt(a), "D": D, "W": W, "L_scale": np.abs(u).max(axis=1).max(axis=1)
            * np.abs(grad).sum(axis=1).max(axis=1)}


def test_cell_geometry_kernels_match_numpy(fe):
    x, v = moved(fe, 11)
    ref = numpy_geometry(fe, x, v)
    # The same operations in the same order: equal to the last bit.
    np.testing.assert_array_equal(fe.area(x), ref["area"])
    np.testing.assert_array_equal(fe.cell_volume(x), ref["volume"])
    l_alt, l_sqrt = fe.characteristic_lengths(x)
    np.testing.assert_array_equal(l_alt, ref["l_alt"])
    np.testing.assert_array_equal(l_sqrt, ref["l_sqrt"])
    D, W = fe.velocity_gradient(x, v)
    # L = Σ_a v_a ⊗ ∇φ_a is a sum of three terms in an order einsum chooses.
    tol = TOL * ref["L_scale"][:, None, None]
    assert np.all(np.abs(D[:, :2, :2] - ref["D"][:, :2, :2]) <= tol)
    assert np.all(np.abs(W - ref["W"]) <= tol)
    np.testing.assert_array_equal(D[:, 2, 2], ref["D"][:, 2, 2])
    np.testing.assert_array_equal(D[:, :2, 2], 0.0)
    np.testing.assert_array_equal(D[:, 2, :2], 0.0)
    # Default positions are the solid's own.
    np.testing.assert_array_equal(fe.area(), fe.area0)


def stable_time_step_numpy(fe: FESolid, trD, Cq, Cl) -> float:
    """The CFL limit as the solver stated it in NumPy."""
    st = fe.state
    l_alt, _ = fe.characteristic_lengths()
    cb = constitutive.bulk_sound_speed_numpy(st.rho, st.p, fe.par)
    cL = np.sqrt(cb * cb + 4.0 * fe.par.G / (3.0 * st.rho))
    Q = Cl * cb + Cq**2 * l_alt * np.maximum(-trD, 0.0)
    return float(np.min((l_alt / (Q + np.sqrt(Q * Q + cL * cL)))[fe.active], initial=np.inf))


def test_stable_time_step_matches_numpy(fe):
    rng = np.random.default_rng(13)
    n = fe.n_cells
    fe.state.rho[:] = TAYLOR_STEEL.rho0 * rng.uniform(0.9, 1.2, n)
    fe.state.p[:] = constitutive.pressure(fe.state.rho, rng.uniform(0, 1e5, n), fe.par)
    trD = rng.normal(scale=1e5, size=n)
    for Cq, Cl in ((1.5, 0.06), (0.0, 0.0)):
        # One min over a few terms per cell: a few roundings relative.
        assert fe.stable_time_step(trD, Cq, Cl) == pytest.approx(
            stable_time_step_numpy(fe, trD, Cq, Cl), rel=TOL)
    # Inactive cells do not count (make the smallest one inactive).
    fe.active[:] = True
    fe.active[np.argmin(fe.characteristic_lengths()[0])] = False
    assert fe.stable_time_step(trD, 1.5, 0.06) == pytest.approx(
        stable_time_step_numpy(fe, trD, 1.5, 0.06), rel=TOL)
    # A NaN in an active cell shows (the solver stops on it); no active cell gives inf.
    fe.state.rho[np.flatnonzero(fe.active)[-1]] = math.nan
    assert math.isnan(fe.stable_time_step(trD, 1.5, 0.06))
    fe.active[:] = False
    assert fe.stable_time_step(trD, 1.5, 0.06) == math.inf


def test_numba_cache_is_dropped_when_any_source_changes(tmp_path):
    """The package drops its cached kernels when any of its sources changed since the cache
    was stamped (Numba itself only notices a change in the kernel's own file), and keeps
    them otherwise."""
    from fesph_fenicsx._numba_cache import drop_stale

    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 2\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()

    def fill():
        for name in ("b.f-1.py311.nbi", "b.f-1.py311.1.nbc"):
            (cache / name).write_bytes(b"kernel")

    fill()
    assert drop_stale(tmp_path) is True  # no stamp yet: unknown sources
    assert not list(cache.glob("*.nb?"))
    fill()
    assert drop_stale(tmp_path) is False  # unchanged sources keep the cache
    assert len(list(cache.glob("*.nb?"))) == 2
    (tmp_path / "a.py").write_text("x = 3\n")  # a change in another module than b's
    assert drop_stale(tmp_path) is True
    assert not list(cache.glob("*.nb?"))
