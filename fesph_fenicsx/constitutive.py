"""The constitutive update shared by FE quadrature points and SPH particles.

Arrays in, arrays out: nothing here knows whether a point is a cell centroid or a particle
(ALGORITHM.md §2, STYLE.md "one constitutive update for every material point").

Speed: a step of a paper-size mesh has only ~10³ points, where NumPy's per-call overhead
on (n, 3, 3) temporaries costs more than the arithmetic. So :func:`update`,
:func:`bulk_sound_speed` and :func:`artificial_viscosity` are compiled loops over the points
(Numba, cached), each with a NumPy twin (``*_numpy``; :func:`cold_pressure` and
:func:`radial_return` are the NumPy statement of the EOS and the return map) that states the
same arithmetic readably; tests/test_kernels.py holds each loop to its twin at round-off.

Tensors are (n, 3, 3) with index 0 = x (or r), 1 = y (or z), 2 = out of plane (θ in
axisymmetric mode, z in plane strain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from .materials import PointParameters

Array = npt.NDArray[np.float64]

# LS-DYNA-like bulk-viscosity defaults (ALGORITHM.md §2.3 [choice]).
CQ_DEFAULT = 1.5  # quadratic coefficient, 1
CL_DEFAULT = 0.06  # linear coefficient, 1


class EOSLimitError(RuntimeError):
    """A material point was compressed past the Mie–Grüneisen limit 1 − sη > 0."""

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


@dataclass
class PointState:
    """State of n material points (struct of arrays)."""

    rho: Array  # (n,) kg/m^3
    e: Array  # (n,) specific internal energy, J/kg
    p: Array  # (n,) pressure, Pa (without artificial viscosity)
    sdev: Array  # (n, 3, 3) deviatoric Cauchy stress, Pa
    eps_p: Array  # (n,) equivalent plastic strain, 1
    q: Array  # (n,) artificial (bulk) viscosity pressure, Pa

    @classmethod
    def at_rest(cls, rho0: Array) -> PointState:
        n = rho0.shape[0]
        return cls(rho=rho0.copy(), e=np.zeros(n), p=np.zeros(n), sdev=np.zeros((n, 3, 3)),
                   eps_p=np.zeros(n), q=np.zeros(n))

    FIELDS = ("rho", "e", "p", "sdev", "eps_p", "q")

    def take(self, idx) -> PointState:
        return PointState(**{f: getattr(self, f)[idx].copy() for f in self.FIELDS})

    def append(self, other: PointState) -> PointState:
        return PointState(**{f: np.concatenate([getattr(self, f), getattr(other, f)])
                             for f in self.FIELDS})

    def __len__(self) -> int:
        return self.rho.shape[0]

    def cauchy(self, with_q: bool = True) -> Array:
        """σ = −(p + q) I + s, shape (n, 3, 3)."""
        return cauchy_stress(self.sdev, self.p, self.q if with_q else None)


def cauchy_stress(sdev: Array, p: Array, q: Array | None = None) -> Array:
    """σ = −(p + q) I + s, (n, 3, 3), Pa (q = None: without artificial viscosity)."""
    sig = np.array(sdev, dtype=np.float64, copy=True)
    ptot = np.asarray(p) if q is None else np.asarray(p) + np.asarray(q)
    for a in range(3):
        sig[:, a, a] -= ptot
    return sig


def cold_pressure(eta: Array, rho0: Array, c0: Array, s: Array, gamma0: Array
                  ) -> tuple[Array, Array]:
    """Mie–Grüneisen reference pressure and its η-derivative (ALGORITHM.md §2.1).

    p_ref(η) = ρ₀c₀²η(1 − Γ₀η/2)/(1 − sη)² for η > 0, ρ₀c₀²η for η ≤ 0, with η = 1 − ρ₀/ρ.
    The full pressure is p = p_ref(η) + Γ₀ρ₀e.

    Returns:
        (p_ref, dp_ref/dη), both in Pa.
    """
    K0 = rho0 * c0 * c0
    comp = eta > 0.0
    den = 1.0 - s * np.where(comp, eta, 0.0)
    p_ref = np.where(comp, K0 * eta * (1.0 - 0.5 * gamma0 * eta) / den**2, K0 * eta)
    dp = np.where(comp,
                  K0 * ((1.0 - gamma0 * eta) * den + 2.0 * s * eta * (1.0 - 0.5 * gamma0 * eta))
                  / den**3,
                  K0)
    return p_ref, dp


def check_compression(rho: Array, par: PointParameters) -> None:
    """Raise EOSLimitError naming the first point with 1 − sη ≤ 0 or a bad density."""
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = 1.0 - par.rho0 / rho
    bad = ~(1.0 - par.s * eta > 0.0) | ~(rho > 0.0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise EOSLimitError(
            f"point {i}: density {rho[i]:.6g} kg/m^3 is past the Mie-Grueneisen limit "
            f"(eta = {eta[i]:.4g}, 1/s = {1.0 / par.s[i]:.4g})", i)


def pressure(rho: Array, e: Array, par: PointParameters) -> Array:
    """Mie–Grüneisen pressure p(ρ, e) in Pa (ALGORITHM.md §2.1).

    Compiled (:func:`_pressure_kernel`); :func:`pressure_numpy` is the NumPy reference.

    Raises:
        EOSLimitError: a density past the Mie–Grüneisen limit (or ≤ 0), naming the point.
    """
    shape, args = _points(rho, e, par.rho0, par.c0, par.s, par.gamma0)
    out, bad = _pressure_kernel(*args)
    if bad >= 0:
        check_compression(_f64(rho), par)  # raises the EOSLimitError for point `bad`
        raise AssertionError("unreachable: the kernel and check_compression disagree")
    return out.reshape(shape)


def pressure_numpy(rho: Array, e: Array, par: PointParameters) -> Array:
    """:func:`pressure` in NumPy, the readable reference."""
    check_compression(rho, par)
    eta = 1.0 - par.rho0 / rho
    p_ref, _ = cold_pressure(eta, par.rho0, par.c0, par.s, par.gamma0)
    return p_ref + par.gamma0 * par.rho0 * e


def bulk_sound_speed(rho: Array, p: Array, par: PointParameters) -> Array:
    """c_b = √(∂p/∂ρ|ₑ + p/ρ² ∂p/∂e|ρ), m/s; a negative square is clipped to 0.

    Compiled (:func:`bulk_sound_speed_point` per point); :func:`bulk_sound_speed_numpy` is
    the NumPy reference.
    """
    shape, args = _points(rho, p, par.rho0, par.c0, par.s, par.gamma0)
    return _bulk_sound_speed_kernel(*args).reshape(shape)


def bulk_sound_speed_numpy(rho: Array, p: Array, par: PointParameters) -> Array:
    """:func:`bulk_sound_speed` in NumPy, the readable reference."""
    eta = 1.0 - par.rho0 / rho
    _, dp_deta = cold_pressure(eta, par.rho0, par.c0, par.s, par.gamma0)
    c2 = dp_deta * par.rho0 / rho**2 + p * par.gamma0 * par.rho0 / rho**2
    return np.sqrt(np.maximum(c2, 0.0))


def longitudinal_sound_speed(rho: Array, p: Array, par: PointParameters) -> Array:
    """c_L = √(c_b² + 4G/(3ρ)), m/s."""
    cb = bulk_sound_speed(rho, p, par)
    return np.sqrt(cb * cb + 4.0 * par.G / (3.0 * rho))


def min_stable_step(rho: Array, p: Array, par: PointParameters, h: Array, v: Array,
                    h_factor: float = 1.0) -> float:
    """min over points of l / (c_L + |v|) with l = h / h_factor, s (inf for no point): the
    particles' CFL limit before the Courant number. Compiled; the NumPy form is
    ``np.min(h / h_factor / (longitudinal_sound_speed(rho, p, par) + |v|))``."""
    if np.shape(rho)[0] == 0:
        return math.inf
    return float(_min_stable_step_kernel(_f64(rho), _f64(p), par.rho0, par.c0, par.s,
                                         par.gamma0, par.G, _f64(h), float(h_factor),
                                         _f64(v)))


@numba.njit(cache=True, error_model="numpy")
def _min_stable_step_kernel(rho, p, rho0, c0, s, gamma0, G, h, h_factor, v
                            ):  # pragma: no cover
    out = np.inf
    for i in range(rho.shape[0]):
        cb = bulk_sound_speed_point(rho[i], p[i], rho0[i], c0[i], s[i], gamma0[i])
        cl = math.sqrt(cb * cb + 4.0 * G[i] / (3.0 * rho[i]))
        speed = math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2)
        dt = (h[i] / h_factor) / (cl + speed)
        if math.isnan(dt):  # a NaN wins, as with np.min
            return dt
        out = min(out, dt)
    return out


@numba.njit(cache=True)
def all_finite(a) -> bool:  # pragma: no cover
    """``np.isfinite(a).all()`` of a C-contiguous float array, without the temporary."""
    for val in a.ravel():
        if not np.isfinite(val):
            return False
    return True


@numba.njit(cache=True)
def first_bad_point(x, v, rho, h, e):  # pragma: no cover
    """Index of the first point with a non-finite position, velocity, density, h or e, or
    a density or h that is not positive; −1 if none."""
    for i in range(rho.shape[0]):
        ok = (np.isfinite(x[i, 0]) and np.isfinite(x[i, 1]) and np.isfinite(v[i, 0])
              and np.isfinite(v[i, 1]) and rho[i] > 0.0 and np.isfinite(rho[i])
              and h[i] > 0.0 and np.isfinite(h[i]) and np.isfinite(e[i]))
        if not ok:
            return i
    return -1


def von_mises(sdev: Array) -> Array:
    """σ_eq = √(3/2 s:s), Pa."""
    return np.sqrt(1.5 * np.einsum("nij,nij->n", sdev, sdev))


def deviator(D: Array) -> Array:
    out = D.copy()
    tr = np.trace(D, axis1=1, axis2=2) / 3.0
    for a in range(3):
        out[:, a, a] -= tr
    return out


def radial_return(sdev: Array, D: Array, W: Array, dt: float, par: PointParameters
                  ) -> tuple[Array, Array]:
    """Hypoelastic Jaumann trial stress and von Mises radial return (ALGORITHM.md §2.2).

    s* = sⁿ + Δt(2G D′ + W·sⁿ − sⁿ·W); if √(3/2 s*:s*) > Y₀, s = s* Y₀/σ_eq* and
    Δε̄ᵖ = (σ_eq* − Y₀)/(3G).

    Returns:
        (s_new, Δε̄ᵖ).
    """
    Ws = W @ sdev
    trial = sdev + dt * (2.0 * par.G[:, None, None] * deviator(D) + Ws + Ws.transpose(0, 2, 1))
    # W·s − s·W = W·s + (W·s)ᵀ because W is skew and s symmetric.
    seq = von_mises(trial)
    yielding = seq > par.Y0
    scale = np.where(yielding, par.Y0 / np.where(yielding, seq, 1.0), 1.0)
    deps = np.where(yielding, (seq - par.Y0) / (3.0 * par.G), 0.0)
    return trial * scale[:, None, None], deps


def artificial_viscosity(rho: Array, length: Array, trD: Array, cb: Array,
                         Cq: float = CQ_DEFAULT, Cl: float = CL_DEFAULT) -> Array:
    """Bulk viscosity q = ρ l (C_q² l (tr D)² − C_l c_b tr D) for tr D < 0, else 0 (§2.3).

    Compiled; :func:`artificial_viscosity_numpy` is the NumPy reference.
    """
    shape, args = _points(rho, length, trD, cb)
    return _artificial_viscosity_kernel(*args, float(Cq), float(Cl)).reshape(shape)


def artificial_viscosity_numpy(rho: Array, length: Array, trD: Array, cb: Array,
                               Cq: float = CQ_DEFAULT, Cl: float = CL_DEFAULT) -> Array:
    """:func:`artificial_viscosity` in NumPy, the readable reference."""
    comp = trD < 0.0
    return np.where(comp, rho * length * (Cq * Cq * length * trD * trD - Cl * cb * trD), 0.0)


# -- compiled loops ------------------------------------------------------------------------------
def _f64(a) -> Array:
    return np.ascontiguousarray(a, dtype=np.float64)


def _points(*arrays) -> tuple[tuple[int, ...], list[Array]]:
    """The arrays broadcast together as contiguous 1-D float64 arrays, and their shape."""
    out = [_f64(a) for a in arrays]
    shape = out[0].shape
    if len(shape) != 1 or any(a.shape != shape for a in out):
        out = [_f64(a).ravel() for a in np.broadcast_arrays(*out)]
        shape = np.broadcast_shapes(*(np.shape(a) for a in arrays))
    return shape, out


@numba.njit(cache=True, error_model="numpy")
def cold_pressure_point(eta: float, rho0: float, c0: float, s: float, gamma0: float
                        ) -> tuple[float, float]:
    """One point of :func:`cold_pressure` (same formula and operation order), Pa."""
    K0 = rho0 * c0 * c0
    if eta > 0.0:
        den = 1.0 - s * eta
        p_ref = K0 * eta * (1.0 - 0.5 * gamma0 * eta) / (den * den)
        dp = (K0 * ((1.0 - gamma0 * eta) * den + 2.0 * s * eta * (1.0 - 0.5 * gamma0 * eta))
              / (den * den * den))
        return p_ref, dp
    return K0 * eta, K0


@numba.njit(cache=True, error_model="numpy")
def _pressure_kernel(rho, e, rho0, c0, s, gamma0):  # pragma: no cover
    """p per point as :func:`pressure_numpy` computes it, and the first point past the EOS
    limit (1 − sη ≤ 0 or ρ ≤ 0), −1 if none."""
    n = rho.shape[0]
    out = np.empty(n)
    for i in range(n):
        eta = 1.0 - rho0[i] / rho[i]
        if not (1.0 - s[i] * eta > 0.0) or not (rho[i] > 0.0):
            return out, i
        out[i] = cold_pressure_point(eta, rho0[i], c0[i], s[i], gamma0[i])[0] + (
            gamma0[i] * rho0[i] * e[i])
    return out, -1


@numba.njit(cache=True)
def eq2_root(ratio: float, nu: float) -> float:  # pragma: no cover
    """(ρ₀/ρ)^(1/ν) of eq. (2), the one root every path takes (``sph.smoothing_length``
    too): a square root for ν = 2, the C library's pow otherwise. These are NumPy's bits
    here (it takes an exponent of 0.5 as a square root, others through pow); on CPUs with
    AVX-512 NumPy's power may take a SIMD pow instead."""
    if nu == 2.0:
        return math.sqrt(ratio)
    return ratio ** (1.0 / nu)


@numba.njit(cache=True, error_model="numpy")
def bulk_sound_speed_point(rho: float, p: float, rho0: float, c0: float, s: float,
                           gamma0: float) -> float:
    """One point of :func:`bulk_sound_speed`, m/s (a negative square is clipped to 0)."""
    eta = 1.0 - rho0 / rho
    dp_deta = cold_pressure_point(eta, rho0, c0, s, gamma0)[1]
    rho2 = rho * rho
    c2 = dp_deta * rho0 / rho2 + p * gamma0 * rho0 / rho2
    if c2 < 0.0:  # NaN passes through, as with np.maximum
        c2 = 0.0
    return math.sqrt(c2)


@numba.njit(cache=True, error_model="numpy")
def _bulk_sound_speed_kernel(rho, p, rho0, c0, s, gamma0):
    out = np.empty(rho.shape[0])
    for i in range(rho.shape[0]):
        out[i] = bulk_sound_speed_point(rho[i], p[i], rho0[i], c0[i], s[i], gamma0[i])
    return out


@numba.njit(cache=True, error_model="numpy")
def _artificial_viscosity_kernel(rho, length, trD, cb, Cq, Cl):
    out = np.zeros(rho.shape[0])
    for i in range(rho.shape[0]):
        if trD[i] < 0.0:
            out[i] = rho[i] * length[i] * (Cq * Cq * length[i] * trD[i] * trD[i]
                                           - Cl * cb[i] * trD[i])
    return out


@numba.njit(cache=True, error_model="numpy")
def _first_past_limit(rho, rho0, s) -> int:
    """Index of the first point that :func:`check_compression` rejects, else −1."""
    for i in range(rho.shape[0]):
        if not rho[i] > 0.0:
            return i
        if not 1.0 - s[i] * (1.0 - rho0[i] / rho[i]) > 0.0:
            return i
    return -1


@numba.njit(cache=True, error_model="numpy")
def _update_kernel(rho, e, p, sdev, eps_p, q_state, rho_new, D, W, dt, q, failed, only,
                   rho0, c0, s, gamma0, G, Y0) -> int:
    """The loop of :func:`update` over the points, in place; see there for the equations.

    ``failed`` is a boolean array of length n, or of length 0 for "no point failed";
    ``only`` likewise for "update only these points" (the others keep their state), or of
    length 0 for all.

    Returns:
        −1, or the index of the first point past the EOS limit (then nothing is written).
    """
    n = rho.shape[0]
    bad = _first_past_limit(rho_new, rho0, s)
    if bad >= 0:
        return bad
    has_failed = failed.shape[0] > 0
    some = only.shape[0] > 0
    Dd = np.empty((3, 3))
    Ws = np.empty((3, 3))
    snew = np.empty((3, 3))
    for i in range(n):
        if some and not only[i]:
            continue
        # Trial deviator with the Jaumann rate: s* = s + Δt(2G D' + W·s + (W·s)ᵀ).
        tr3 = (D[i, 0, 0] + D[i, 1, 1] + D[i, 2, 2]) / 3.0
        for a in range(3):
            for b in range(3):
                Dd[a, b] = D[i, a, b]
                Ws[a, b] = (W[i, a, 0] * sdev[i, 0, b] + W[i, a, 1] * sdev[i, 1, b]
                            + W[i, a, 2] * sdev[i, 2, b])
            Dd[a, a] -= tr3
        ss = 0.0
        for a in range(3):
            for b in range(3):
                t = sdev[i, a, b] + dt * (2.0 * G[i] * Dd[a, b] + Ws[a, b] + Ws[b, a])
                snew[a, b] = t
                ss += t * t
        # Radial return onto the von Mises cylinder.
        seq = math.sqrt(1.5 * ss)
        deps = 0.0
        if seq > Y0[i]:
            scale = Y0[i] / seq
            deps = (seq - Y0[i]) / (3.0 * G[i])
            for a in range(3):
                for b in range(3):
                    snew[a, b] *= scale
        fail = has_failed and failed[i]
        if fail:
            deps = 0.0
            for a in range(3):
                for b in range(3):
                    snew[a, b] = 0.0
        # Energy (trapezoidal deviatoric power and pressure) and pressure.
        sD = 0.0
        for a in range(3):
            for b in range(3):
                sD += (sdev[i, a, b] + snew[a, b]) * D[i, a, b]
        rho_mid = 0.5 * (rho[i] + rho_new[i])
        dv = 1.0 / rho_new[i] - 1.0 / rho[i]
        w_dev = 0.5 * dt * sD / rho_mid
        eta = 1.0 - rho0[i] / rho_new[i]
        p_ref = cold_pressure_point(eta, rho0[i], c0[i], s[i], gamma0[i])[0]
        B = gamma0[i] * rho0[i]
        e_new = (e[i] - 0.5 * (p[i] + p_ref + 2.0 * q[i]) * dv + w_dev) / (1.0 + 0.5 * B * dv)
        p_new = p_ref + B * e_new
        if fail and p_new < 0.0:
            p_new = 0.0
            e_new = e[i] - 0.5 * (p[i] + 2.0 * q[i]) * dv + w_dev
        rho[i] = rho_new[i]
        e[i] = e_new
        p[i] = p_new
        for a in range(3):
            for b in range(3):
                sdev[i, a, b] = snew[a, b]
        eps_p[i] += deps
        q_state[i] = q[i]
    return -1


_NO_FAILED = np.zeros(0, dtype=np.bool_)


def update(state: PointState, rho_new: Array, D: Array, W: Array, dt: float,
           par: PointParameters, q_new: Array | None = None,
           failed: Array | None = None) -> None:
    """Advance the state of every point by one step, in place.

    Density comes from the caller (FE: cell volume; SPH: continuity). The deviator follows
    :func:`radial_return`; the energy equation ρ de/dt = s:D − (p + q) tr D is integrated
    with the trapezoidal rule in the deviatoric power and in the pressure, which is exact for
    the volume change because the Mie–Grüneisen p is linear in e:
    e¹ (1 + ½Γ₀ρ₀Δv) = e⁰ − ½(p⁰ + p_ref(ρ¹) + 2q)Δv + ½Δt (s⁰ + s¹):D/ρ̄, Δv = 1/ρ¹ − 1/ρ⁰.
    Failed points (ALGORITHM.md §6) get s = 0, no plastic strain and no tension: where p
    would be negative it is 0, and the energy equation uses that same pressure, so no work
    is done that forces do not do.

    The loop is compiled (:func:`_update_kernel`); :func:`update_numpy` is the same update
    in NumPy, kept as its readable reference.

    Args:
        state: the points' state at tⁿ, overwritten with tⁿ⁺¹.
        rho_new: density at tⁿ⁺¹, kg/m³.
        D, W: strain rate and spin at tⁿ⁺½, (n, 3, 3), 1/s.
        dt: time step, s.
        par: the points' material parameters.
        q_new: artificial viscosity for this step (Pa), or None for q = 0.
        failed: boolean mask of eroded points: no deviator and no tension (ALGORITHM.md §6).

    Raises:
        EOSLimitError: a point of rho_new is past the Mie–Grüneisen limit (state unchanged).
    """
    rho_new = _f64(rho_new)
    n = rho_new.shape[0]
    q = np.zeros(n) if q_new is None else _f64(q_new)
    fl = _NO_FAILED if failed is None else np.ascontiguousarray(failed, dtype=np.bool_)
    bad = _update_kernel(state.rho, state.e, state.p, state.sdev, state.eps_p, state.q,
                         rho_new, _f64(D), _f64(W), float(dt), q, fl, _NO_FAILED,
                         par.rho0, par.c0, par.s, par.gamma0,
                         par.G, par.Y0)
    if bad >= 0:
        check_compression(rho_new, par)  # raises the EOSLimitError for point `bad`
        raise AssertionError("unreachable: the kernel and check_compression disagree")


def update_numpy(state: PointState, rho_new: Array, D: Array, W: Array, dt: float,
                 par: PointParameters, q_new: Array | None = None,
                 failed: Array | None = None) -> None:
    """:func:`update` in NumPy (same arguments and result to round-off): the reference."""
    check_compression(rho_new, par)
    s_new, deps = radial_return(state.sdev, D, W, dt, par)
    if failed is not None and failed.any():
        s_new[failed] = 0.0
        deps[failed] = 0.0
    q = np.zeros_like(rho_new) if q_new is None else q_new
    rho_mid = 0.5 * (state.rho + rho_new)
    dv = 1.0 / rho_new - 1.0 / state.rho
    w_dev = 0.5 * dt * np.einsum("nij,nij->n", state.sdev + s_new, D) / rho_mid
    eta = 1.0 - par.rho0 / rho_new
    p_ref, _ = cold_pressure(eta, par.rho0, par.c0, par.s, par.gamma0)
    B = par.gamma0 * par.rho0
    e_new = (state.e - 0.5 * (state.p + p_ref + 2.0 * q) * dv + w_dev) / (1.0 + 0.5 * B * dv)
    p_new = p_ref + B * e_new
    if failed is not None and failed.any():
        # An eroded point carries no tension: where p would be negative it is 0, and the
        # energy equation uses that same pressure, so no work is done that forces do not do.
        cut = failed & (p_new < 0.0)
        p_new[cut] = 0.0
        e_new[cut] = state.e[cut] - 0.5 * (state.p[cut] + 2.0 * q[cut]) * dv[cut] + w_dev[cut]
    state.rho[:] = rho_new
    state.e[:] = e_new
    state.p[:] = p_new
    state.sdev[:] = s_new
    state.eps_p[:] += deps
    state.q[:] = q
