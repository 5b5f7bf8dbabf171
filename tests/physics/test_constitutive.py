"""The constitutive update (ALGORITHM.md §2.1–2.3): the Mie–Grüneisen EOS against its
Hugoniot and its thermodynamic derivative, the radial return with the Jaumann rate, the
Hugoniot elastic limit, the artificial viscosity and the energy update over closed cycles.

The radial return is exercised through :func:`~fesph_fenicsx.constitutive.update` (the one
update of every material point) at an unchanged density; the trial deviator it is compared
with is computed here from its formula.
"""

from __future__ import annotations

import numpy as np
import pytest

from fesph_fenicsx import constitutive
from fesph_fenicsx.constitutive import EOSLimitError, PointState
from fesph_fenicsx.materials import PRESETS, PointParameters

EPS = np.finfo(np.float64).eps

MATERIALS = list(PRESETS.values())
MATERIAL_IDS = list(PRESETS)


@pytest.fixture(params=MATERIALS, ids=MATERIAL_IDS)
def material(request):
    return request.param


def params(material, n: int) -> PointParameters:
    return PointParameters.gather([material], np.zeros(n, dtype=np.int64))


def deviator(a: np.ndarray) -> np.ndarray:
    """a − (tr a / 3) I of (n, 3, 3) tensors."""
    return a - np.trace(a, axis1=1, axis2=2)[:, None, None] / 3.0 * np.eye(3)


def random_symmetric(rng, n: int, traceless: bool = False) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3))
    a = 0.5 * (a + a.transpose(0, 2, 1))
    return deviator(a) if traceless else a


def random_skew(rng, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3))
    return 0.5 * (a - a.transpose(0, 2, 1))


def return_map(s0, D, W, dt, par) -> tuple[np.ndarray, np.ndarray]:
    """(s, Δε̄ᵖ) of one :func:`constitutive.update` of stress-free-pressure points with the
    deviator ``s0``, at an unchanged density (the deviator and the plastic strain do not
    depend on the density)."""
    n = s0.shape[0]
    st = PointState(rho=par.rho0.copy(), e=np.zeros(n), p=np.zeros(n), sdev=s0.copy(),
                    eps_p=np.zeros(n), q=np.zeros(n))
    constitutive.update(st, par.rho0.copy(), D, W, dt, par)
    return st.sdev, st.eps_p


# -- EOS ----------------------------------------------------------------------------------------
def test_pressure_on_hugoniot(material):
    """On the linear Us–up Hugoniot the Mie–Grüneisen pressure is ρ₀Us u_p.

    With Us = c₀ + s u_p, ρ = ρ₀Us/(Us − u_p) (so η = u_p/Us) and e = u_p²/2 the reference
    curve's (1 − Γ₀η/2) factor and the Γ₀ρ₀e term cancel exactly.
    """
    m = material
    up = np.linspace(0.0, 2000.0, 201)  # m/s
    Us = m.c0 + m.s * up
    rho = m.rho0 * Us / (Us - up)
    e = 0.5 * up**2
    p = constitutive.pressure(rho, e, params(m, up.size))
    pH = m.rho0 * Us * up
    # Round-off: ρ carries one rounding, so η = 1 − ρ₀/ρ carries an absolute error of a few
    # eps, which the slope dp/dη ≤ 2K/(1 − sη)³ = 2K(Us/c₀)³ amplifies (an absolute error,
    # which dominates near u_p = 0 where p → 0); the rest of p carries a few eps relative.
    tol = 16 * EPS * (m.K * (Us / m.c0) ** 3 + pH)
    np.testing.assert_array_less(np.abs(p - pH), tol)
    assert p[0] == 0.0  # the reference state is exactly stress free


@pytest.mark.parametrize("branch", ["compression", "tension"])
def test_bulk_sound_speed_is_thermodynamic_derivative(material, branch):
    """c_b² = ∂p/∂ρ|ₑ + p/ρ² ∂p/∂e|ρ against centred finite differences of pressure()."""
    m = material
    if branch == "compression":
        eta = np.array([1e-3, 0.02, 0.1, 0.2, 0.6 / m.s])
    else:
        eta = np.array([-1e-3, -0.01, -0.05, -0.1, -0.2])
    e = np.array([0.0, 1e4, -5e3, 2e5, 1e6])  # J/kg, both signs of the thermal pressure
    rho = m.rho0 / (1.0 - eta)
    par = params(m, eta.size)
    p = constitutive.pressure(rho, e, par)
    # Relative step 1e-5, never across η = 0 (the branch switch): the truncation error is
    # (1e-5)² times O(10) relative third derivatives ~ 1e-9; the round-off eps/1e-5 ~ 2e-11.
    hr = 1e-5
    h, he = hr * rho, hr * np.maximum(np.abs(e), 1e4)
    dp_drho = (constitutive.pressure(rho + h, e, par)
               - constitutive.pressure(rho - h, e, par)) / (2 * h)
    dp_de = (constitutive.pressure(rho, e + he, par)
             - constitutive.pressure(rho, e - he, par)) / (2 * he)
    c2_fd = dp_drho + p / rho**2 * dp_de
    assert np.all(c2_fd > 0)
    cb = constitutive.bulk_sound_speed(rho, p, par)
    np.testing.assert_allclose(cb**2, c2_fd, rtol=1e-8)
    # At the reference state c_b = c₀ (the Hugoniot intercept) to round-off.
    cb0 = constitutive.bulk_sound_speed(np.array([m.rho0]), np.zeros(1), params(m, 1))
    np.testing.assert_allclose(cb0, m.c0, rtol=4 * EPS)


def test_longitudinal_sound_speed_at_rest(material):
    """c_L = √((K + 4G/3)/ρ₀) at the reference state, to round-off."""
    m = material
    cl = constitutive.longitudinal_sound_speed(np.array([m.rho0]), np.zeros(1), params(m, 1))
    np.testing.assert_allclose(cl, m.c_longitudinal, rtol=4 * EPS)


@pytest.mark.parametrize("call", ["pressure", "update"])
def test_eos_limit_error_names_the_point(material, call):
    """A compression past η = 1/s is an EOSLimitError carrying the first bad point's index."""
    m = material
    eta = np.array([0.0, 0.1, 1.01 / m.s, 0.2, 1.5 / m.s])
    rho = m.rho0 / (1.0 - eta)
    par = params(m, eta.size)
    with pytest.raises(EOSLimitError, match=r"point 2\b") as info:
        if call == "pressure":
            constitutive.pressure(rho, np.zeros(eta.size), par)
        else:
            st = PointState.at_rest(par.rho0)
            z = np.zeros((eta.size, 3, 3))
            constitutive.update(st, rho, z, z, 1e-9, par)
    assert info.value.index == 2
    # A non-positive density is caught the same way (not a NaN). check_compression forms
    # ρ₀/ρ before testing ρ > 0, so ρ = 0 may also emit a divide-by-zero RuntimeWarning.
    rho_bad = np.full(3, m.rho0)
    rho_bad[1] = 0.0
    with pytest.raises(EOSLimitError) as info, np.errstate(divide="ignore"):
        constitutive.pressure(rho_bad, np.zeros(3), params(m, 3))
    assert info.value.index == 1


# -- strength --------------------------------------------------------------------------------
def test_radial_return_lands_on_yield_surface(material):
    """A trial far past yield is scaled back onto the von Mises cylinder, s = s* Y₀/σ*, with
    Δε̄ᵖ = (σ* − Y₀)/(3G); the volumetric part of D does not enter the deviator."""
    m = material
    rng = np.random.default_rng(1)
    n = 50
    par = params(m, n)
    s0 = random_symmetric(rng, n, traceless=True) * 0.3 * m.Y0
    D = random_symmetric(rng, n)  # 1/s, with a volumetric part that must not matter
    W = np.zeros((n, 3, 3))
    dt = 5.0 * m.Y0 / m.G  # s, so that 2G dt |D′| ≫ Y0: every trial is far past yield
    trial = s0 + 2.0 * m.G * dt * deviator(D)
    seq_trial = constitutive.von_mises(trial)
    assert np.all(seq_trial > 1.5 * m.Y0)
    s_new, deps = return_map(s0, D, W, dt, par)
    # Round-off: s_new = s* · Y0/σ*, and √(3/2 s:s) of it is Y0 to a few eps.
    np.testing.assert_allclose(constitutive.von_mises(s_new), m.Y0, rtol=8 * EPS)
    np.testing.assert_allclose(s_new, trial * (m.Y0 / seq_trial)[:, None, None],
                               rtol=0, atol=8 * EPS * m.Y0)
    np.testing.assert_allclose(np.trace(s_new, axis1=1, axis2=2), 0.0, atol=16 * EPS * m.Y0)
    # Δε̄ᵖ = (σ* − Y0)/(3G): the same formula on the same rounded σ*, a few eps.
    np.testing.assert_allclose(deps, (seq_trial - m.Y0) / (3.0 * m.G), rtol=8 * EPS)


def test_radial_return_elastic_trial_unchanged(material):
    """A trial inside the yield surface is the new deviator, s* = s + Δt(2G D′ + W·s − s·W),
    with no plastic strain."""
    m = material
    rng = np.random.default_rng(2)
    n = 50
    par = params(m, n)
    s0 = random_symmetric(rng, n, traceless=True)
    s0 *= (0.5 * m.Y0 / constitutive.von_mises(s0))[:, None, None]
    D = random_symmetric(rng, n)
    dt = 1e-4 * m.Y0 / m.G  # trial stays well inside the surface
    W = random_skew(rng, n) * 1e-3 / dt
    Ws = W @ s0
    trial = s0 + dt * (2.0 * m.G * deviator(D) + Ws - s0 @ W)
    assert np.all(constitutive.von_mises(trial) < m.Y0)
    s_new, deps = return_map(s0, D, W, dt, par)
    # The trial itself, up to the order of the floating-point operations.
    np.testing.assert_allclose(s_new, trial, rtol=0, atol=8 * EPS * m.Y0)
    np.testing.assert_array_equal(deps, 0.0)


@pytest.mark.parametrize("plane", [False, True], ids=["3d_spin", "in_plane_spin"])
def test_jaumann_spin_keeps_norm_to_first_order(material, plane):
    """With D = 0, s* = s + Δt(W·s − s·W): |s*|² − |s|² = O(Δt²) because s:(Ws − sW) = 0,
    and s* agrees with the exact rotation exp(ΔtW) s exp(−ΔtW) to O(Δt²)."""
    from scipy.linalg import expm

    m = material
    rng = np.random.default_rng(3)
    n = 20
    par = params(m, n)
    s0 = random_symmetric(rng, n, traceless=True)
    s0 *= (0.5 * m.Y0 / constitutive.von_mises(s0))[:, None, None]
    W = random_skew(rng, n)
    if plane:  # plane-strain / axisymmetric layout: spin only in the (0, 1) plane
        W[:, 2, :] = 0.0
        W[:, :, 2] = 0.0
    D = np.zeros((n, 3, 3))
    norm0 = np.linalg.norm(s0, axis=(1, 2))
    errs, rot_errs = [], []
    for dt in (1e-2, 5e-3, 2.5e-3):  # s, with |W| ~ 1/s
        s1, deps = return_map(s0, D, W, dt, par)
        assert np.all(deps == 0.0)
        errs.append(np.abs(np.linalg.norm(s1, axis=(1, 2)) / norm0 - 1.0).max())
        R = np.stack([expm(dt * w) for w in W])
        exact = R @ s0 @ R.transpose(0, 2, 1)
        rot_errs.append((np.linalg.norm(s1 - exact, axis=(1, 2)) / norm0).max())
    errs, rot_errs = np.array(errs), np.array(rot_errs)
    # Second order: halving Δt divides both errors by 4 (3.5–4.5 allows the O(Δt³) terms).
    assert np.all(errs[:-1] / errs[1:] > 3.5) and np.all(errs[:-1] / errs[1:] < 4.5)
    assert np.all(rot_errs[:-1] / rot_errs[1:] > 3.5)
    assert np.all(rot_errs[:-1] / rot_errs[1:] < 4.5)
    assert errs[0] < 1e-3  # |W|²Δt² with |W|Δt ~ 2e-2


# -- uniaxial strain: the Hugoniot elastic limit ---------------------------------------------------
LAYOUTS = {"plane_strain_x": 0, "axisymmetric_z": 1}


def load_uniaxial_to_first_yield(m, axis: int, n_steps: int):
    """Compress one point in uniaxial strain, D = ε̇ e_axis ⊗ e_axis with ρ = ρ₀ exp(−ε̇t),
    reaching the yield strain Y0/(2G) in ``n_steps`` steps. Returns (state, step) at the
    first step with plastic flow."""
    par = params(m, 1)
    st = PointState.at_rest(par.rho0)
    eps_y = m.Y0 / (2.0 * m.G)
    dt = 1e-9  # s
    rate = -eps_y / (n_steps * dt)  # 1/s, compression
    D = np.zeros((1, 3, 3))
    D[0, axis, axis] = rate
    W = np.zeros((1, 3, 3))
    for k in range(1, 2 * n_steps):
        rho = m.rho0 * np.exp(-rate * k * dt)
        constitutive.update(st, np.array([rho]), D, W, dt, par)
        if st.eps_p[0] > 0.0:
            return st, k
    raise AssertionError("no yield in twice the elastic strain")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("m", [*MATERIALS, PRESETS["steel"].replace(
    name="linearised", s=1e-9, gamma0=0.0, Y0=1.0e6)], ids=[*MATERIAL_IDS, "linearised"])
def test_hugoniot_elastic_limit(m, layout):
    """σ_axis at first yield is the HEL (K + 4G/3) Y0/(2G), K = ρ₀c₀²."""
    axis = LAYOUTS[layout]
    n_steps = 1000
    st, k = load_uniaxial_to_first_yield(m, axis, n_steps)
    eps_y = m.Y0 / (2.0 * m.G)
    sig = st.cauchy()[0]
    hel = (m.K + 4.0 * m.G / 3.0) * eps_y
    # Yield is reached within one step of the strain: k is n_steps or n_steps + 1 (round-off
    # decides whether the trial at exactly ε_y counts as yielding).
    assert k in (n_steps, n_steps + 1)
    # On the surface, with the deviator of uniaxial strain: s_axis = −2Y0/3, the two lateral
    # components +Y0/3, all to round-off (the trial is exactly proportional to D′).
    np.testing.assert_allclose(constitutive.von_mises(st.sdev), m.Y0, rtol=8 * EPS)
    lateral = [a for a in range(3) if a != axis]
    np.testing.assert_allclose(st.sdev[0, axis, axis], -2.0 * m.Y0 / 3.0, rtol=1e-12)
    np.testing.assert_allclose(st.sdev[0, lateral, lateral], m.Y0 / 3.0, rtol=1e-12)
    # The HEL is the linear-EOS limit. Tolerance: one strain step past ε_y (1/n_steps) plus
    # the EOS nonlinearity at ε_y: p = Kη(1 + (2s − Γ₀/2)η + …) + Γ₀ρ₀e with η = 1 − e^(−ε)
    # and ρ₀e = O(Kε²), bounded by (2s + Γ₀ + 1)ε_y (≈ 2 % for the presets, 1e-5 linearised).
    rtol = (2.0 * m.s + m.gamma0 + 1.0) * eps_y + 1.0 / n_steps
    np.testing.assert_allclose(-sig[axis, axis], hel, rtol=rtol)
    # Lateral stresses −p + Y0/3 are equal (transverse isotropy of uniaxial strain).
    assert sig[lateral[0], lateral[0]] == pytest.approx(sig[lateral[1], lateral[1]], rel=1e-12)
    # Off-diagonal stress stays zero.
    off = sig - np.diag(np.diag(sig))
    assert np.all(off == 0.0)


# -- artificial viscosity ----------------------------------------------------------------------
def test_artificial_viscosity_sign():
    """q = ρ l (C_q² l (tr D)² − C_l c_b tr D) in compression only, and the quadratic term
    dominates strong compression."""
    rho = np.full(5, 7800.0)  # kg/m^3
    length = np.full(5, 1e-3)  # m
    cb = np.full(5, 4500.0)  # m/s
    trD = np.array([1e4, 1.0, 0.0, -1.0, -1e4])  # 1/s
    q = constitutive.artificial_viscosity(rho, length, trD, cb)
    np.testing.assert_array_equal(q[:3], 0.0)  # expansion and no volume change: no q
    assert np.all(q[3:] > 0.0)
    Cq, Cl = constitutive.CQ_DEFAULT, constitutive.CL_DEFAULT
    expect = rho * length * (Cq**2 * length * trD**2 - Cl * cb * trD)
    np.testing.assert_allclose(q[3:], expect[3:], rtol=4 * EPS)
    # Quadratic term dominates strong compression: q grows faster than linearly.
    assert q[4] / q[3] > 1e4


# -- energy update ---------------------------------------------------------------------------
def run_cycle(m, axis: int, strain: float, n_steps: int, dt: float = 1e-9):
    """Uniaxial compression to ``strain`` and release along the exact reverse density path."""
    par = params(m, 1)
    st = PointState.at_rest(par.rho0)
    rate = -strain / (n_steps * dt)
    D = np.zeros((1, 3, 3))
    D[0, axis, axis] = rate
    W = np.zeros((1, 3, 3))
    rho = m.rho0 * np.exp(-rate * dt * np.arange(n_steps + 1))
    e_max = 0.0
    for k in range(1, n_steps + 1):
        constitutive.update(st, rho[k : k + 1], D, W, dt, par)
        e_max = max(e_max, st.e[0])
    for k in range(n_steps - 1, -1, -1):
        constitutive.update(st, rho[k : k + 1], -D, W, dt, par)
    return st, e_max


@pytest.mark.parametrize("layout", LAYOUTS)
def test_energy_closed_elastic_cycle(material, layout):
    """Compression and release of an elastic point returns e (and p, s) to ~0.

    The trapezoidal energy update is symmetric under reversing a step (swap ρ⁰ ↔ ρ¹, D → −D),
    so the cycle closes to round-off, not just to O(Δt²).
    """
    m = material
    eps_y = m.Y0 / (2.0 * m.G)
    st, e_max = run_cycle(m, LAYOUTS[layout], 0.8 * eps_y, 400)
    assert st.eps_p[0] == 0.0
    # Elastic work per unit mass at 0.8 ε_y: ½(K + 4G/3)ε²/ρ₀ (sanity of e_max, 2 % for the
    # EOS nonlinearity, ~sε ≈ 1 % at ε ≈ 5e-3).
    w = 0.5 * (m.K + 4.0 * m.G / 3.0) * (0.8 * eps_y) ** 2 / m.rho0
    assert e_max == pytest.approx(w, rel=0.02)
    # Round-off: 800 updates, each rounding e, p and s to a few eps of their peak, add up
    # like a random walk (√800 · 8 eps ≈ 230 eps; seen: < 10 eps). A scheme that were only
    # second-order accurate would leave O(Δt²) ~ (1/400)² ≈ 6e-6 of e_max instead.
    tol = 256 * EPS
    assert abs(st.e[0]) < tol * e_max
    assert abs(st.p[0]) < tol * m.K * eps_y
    assert np.abs(st.sdev).max() < tol * m.Y0


def test_energy_plastic_cycle_dissipates(material):
    """Past yield the same cycle leaves positive internal energy (plastic work)."""
    m = material
    eps_y = m.Y0 / (2.0 * m.G)
    st, _ = run_cycle(m, 0, 3.0 * eps_y, 600)
    assert st.eps_p[0] > 0.0
    assert st.e[0] > 0.0
