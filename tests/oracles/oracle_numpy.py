"""Plain NumPy statements of the package's constitutive formulas: the oracles that the
compiled kernels are held to (ALGORITHM.md §2).

Copied from the package's former NumPy twins (``constitutive.py`` before the rewrite) and
simplified: vectorised over the points, readable, no speed concern. They take the parameter
rows of a :class:`~fesph_fenicsx.materials.PointParameters` (``par.rho0`` ...), one column
per point. Units: SI (kg/m³, J/kg, Pa, 1/s, s).

Several oracle files import this module (pytest puts this directory on ``sys.path``).
"""

from __future__ import annotations

import numpy as np

EPS = np.finfo(np.float64).eps
TOL = 16 * EPS  # a few roundings per term, each amplified by at most a sum of three terms


def cold_pressure(eta, rho0, c0, s, gamma0):
    """Mie–Grüneisen reference pressure p_ref(η) and dp_ref/dη (Pa): ρ₀c₀²η(1 − Γ₀η/2)/(1 − sη)²
    for η > 0, ρ₀c₀²η for η ≤ 0 (a NaN η takes the second branch, as ``eta > 0`` is False)."""
    K0 = rho0 * c0 * c0
    comp = eta > 0.0
    etac = np.where(comp, eta, 0.0)
    den = 1.0 - s * etac
    p_ref = np.where(comp, K0 * etac * (1.0 - 0.5 * gamma0 * etac) / (den * den), K0 * eta)
    dp = np.where(comp, K0 * ((1.0 - gamma0 * etac) * den
                              + 2.0 * s * etac * (1.0 - 0.5 * gamma0 * etac)) / (den * den * den),
                  K0)
    return p_ref, dp


def past_limit(rho, par):
    """Points that ``check_compression`` rejects: ρ ≤ 0 (or NaN) or 1 − sη ≤ 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = 1.0 - par.rho0 / rho
    return ~(1.0 - par.s * eta > 0.0) | ~(rho > 0.0)


def pressure(rho, e, par):
    """p(ρ, e) = p_ref(η) + Γ₀ρ₀e, Pa (for densities within the EOS limit)."""
    p_ref, _ = cold_pressure(1.0 - par.rho0 / rho, par.rho0, par.c0, par.s, par.gamma0)
    return p_ref + par.gamma0 * par.rho0 * e


def bulk_sound_speed(rho, p, par):
    """c_b = √max(dp_ref/dη ρ₀/ρ² + p Γ₀ρ₀/ρ², 0), m/s (np.maximum lets a NaN through)."""
    _, dp = cold_pressure(1.0 - par.rho0 / rho, par.rho0, par.c0, par.s, par.gamma0)
    c2 = dp * par.rho0 / rho**2 + p * par.gamma0 * par.rho0 / rho**2
    return np.sqrt(np.maximum(c2, 0.0))


def artificial_viscosity(rho, length, trD, cb, Cq, Cl):
    """q = ρ l (C_q² l (tr D)² − C_l c_b tr D) where tr D < 0, else 0, Pa (§2.3)."""
    return np.where(trD < 0.0, rho * length * (Cq * Cq * length * trD * trD - Cl * cb * trD),
                    0.0)


def deviator(a):
    """a − tr(a)/3 I of (n, 3, 3) tensors."""
    out = a.copy()
    tr = np.trace(a, axis1=1, axis2=2) / 3.0
    for k in range(3):
        out[:, k, k] -= tr
    return out


def von_mises(s):
    return np.sqrt(1.5 * np.einsum("nij,nij->n", s, s))


def radial_return(sdev, D, W, dt, par):
    """Jaumann trial deviator s* = s + Δt(2G D′ + W·s − s·W) and the von Mises return:
    (s_new, Δε̄ᵖ). W·s − s·W = W·s + (W·s)ᵀ for a skew W and a symmetric s."""
    Ws = W @ sdev
    trial = sdev + dt * (2.0 * par.G[:, None, None] * deviator(D) + Ws + Ws.transpose(0, 2, 1))
    seq = von_mises(trial)
    yielding = seq > par.Y0
    scale = np.where(yielding, par.Y0 / np.where(yielding, seq, 1.0), 1.0)
    deps = np.where(yielding, (seq - par.Y0) / (3.0 * par.G), 0.0)
    return trial * scale[:, None, None], deps


def update(state, rho_new, D, W, dt, par, q=None, failed=None):
    """The constitutive step of every point in place (the package's ``update``): the radial
    return, then the energy equation with the trapezoidal rule in the deviatoric power and
    the pressure, solved for e¹ because p is linear in e:
    e¹(1 + ½Γ₀ρ₀Δv) = e⁰ − ½(p⁰ + p_ref(ρ¹) + 2q)Δv + ½Δt (s⁰ + s¹):D/ρ̄. Failed points: s = 0,
    no plastic strain, and no tension (p < 0 becomes 0 and the energy uses that p)."""
    n = rho_new.shape[0]
    q = np.zeros(n) if q is None else q
    failed = np.zeros(n, dtype=bool) if failed is None else failed
    s_new, deps = radial_return(state.sdev, D, W, dt, par)
    s_new[failed] = 0.0
    deps[failed] = 0.0
    dv = 1.0 / rho_new - 1.0 / state.rho
    w_dev = 0.5 * dt * np.einsum("nij,nij->n", state.sdev + s_new, D) / (0.5 * (state.rho
                                                                                + rho_new))
    p_ref, _ = cold_pressure(1.0 - par.rho0 / rho_new, par.rho0, par.c0, par.s, par.gamma0)
    B = par.gamma0 * par.rho0
    e_new = (state.e - 0.5 * (state.p + p_ref + 2.0 * q) * dv + w_dev) / (1.0 + 0.5 * B * dv)
    p_new = p_ref + B * e_new
    cut = failed & (p_new < 0.0)
    p_new[cut] = 0.0
    e_new[cut] = (state.e - 0.5 * (state.p + 2.0 * q) * dv + w_dev)[cut]
    state.rho[:], state.e[:], state.p[:] = rho_new, e_new, p_new
    state.sdev[:] = s_new
    state.eps_p[:] += deps
    state.q[:] = q


def assert_update_close(got, want, start, rho1, D, W, dt, par, q) -> None:
    """The compiled update (``got``) against the NumPy one (``want``) from ``start``, each
    field at TOL of the magnitude of the terms that make it (states are PointStates of the
    same points; D, W, q and ρ¹ the step's data)."""
    # Copied values: exact.
    np.testing.assert_array_equal(got.rho, want.rho)
    np.testing.assert_array_equal(got.q, want.q)
    # Deviator: sⁿ + Δt(2G D′ + W·s + (W·s)ᵀ), componentwise.
    amax = np.abs(start.sdev).max(axis=(1, 2))
    s_scale = (amax + dt * (2 * par.G * np.abs(D).max(axis=(1, 2)))
               + 6 * dt * np.abs(W).max(axis=(1, 2)) * amax)
    assert np.all(np.abs(got.sdev - want.sdev).max(axis=(1, 2)) <= TOL * s_scale)
    # Plastic strain: Δε̄ᵖ = (σ_eq* − Y₀)/(3G) cancels; its error is eps σ_eq*/(3G).
    seq_trial = von_mises(want.sdev) + 3 * par.G * (want.eps_p - start.eps_p)
    assert np.all(np.abs(got.eps_p - want.eps_p)
                  <= TOL * (start.eps_p + seq_trial / (3 * par.G)))
    # Energy: e⁰, the pressure work and the deviatoric work summed, then divided by
    # 1 + ½BΔv ≈ 1: the scale is the sum of their magnitudes.
    dv = 1.0 / rho1 - 1.0 / start.rho
    p_ref, _ = cold_pressure(1.0 - par.rho0 / rho1, par.rho0, par.c0, par.s, par.gamma0)
    w_scale = (0.5 * dt * np.einsum("nij,nij->n", np.abs(start.sdev) + np.abs(want.sdev),
                                    np.abs(D)) / (0.5 * (start.rho + rho1)))
    e_scale = (np.abs(start.e) + 0.5 * (np.abs(start.p) + np.abs(p_ref) + 2 * q) * np.abs(dv)
               + w_scale)
    assert np.all(np.abs(got.e - want.e) <= TOL * e_scale)
    # Pressure p = p_ref(ρ¹) + Γ₀ρ₀e¹.
    p_scale = np.abs(p_ref) + par.gamma0 * par.rho0 * e_scale
    assert np.all(np.abs(got.p - want.p) <= TOL * p_scale)
