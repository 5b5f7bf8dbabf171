"""The constitutive update shared by FE quadrature points and SPH particles (ALGORITHM.md §2).

Arrays in, arrays out: nothing here knows whether a point is a cell centroid or a particle
(STYLE.md, "one constitutive update for every material point").

The physics is written once, per point, as compiled functions (:func:`cold_pressure`,
:func:`sound_speed`, :func:`update_point`, :func:`bulk_viscosity`); the array kernels loop
over points and the Python functions (:func:`pressure`, :func:`bulk_sound_speed`,
:func:`update`, :func:`artificial_viscosity`) wrap them for the state and parameter objects.
Compiled kernels take the state as two tuples, ``state = (rho, e, p, sdev)``
(:attr:`PointState.arrays`) and ``history = (eps_p, q)`` (:attr:`PointState.history`), and
the parameters as the (8, n) table ``mat`` of
:class:`~fesph_fenicsx.materials.PointParameters` (rows :data:`~fesph_fenicsx.materials.RHO0`,
...). See :mod:`fesph_fenicsx.jit` for the conventions of compiled kernels.

Tensors are (n, 3, 3) with index 0 = x (or r), 1 = y (or z), 2 = out of plane (θ in
axisymmetric mode, z in plane strain). Units: SI (kg/m³, J/kg, Pa, 1/s, s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .jit import kernel
from .materials import C0, GAMMA0, RHO0, Y0, G, PointParameters, S

Array = npt.NDArray[np.float64]

# LS-DYNA-like bulk-viscosity defaults (ALGORITHM.md §2.3 [choice]).
CQ_DEFAULT = 1.5  # quadratic coefficient, 1
CL_DEFAULT = 0.06  # linear coefficient, 1

NO_POINTS = np.zeros(0, dtype=np.bool_)  # a mask of length 0: "no point" / "every point"


class EOSLimitError(RuntimeError):
    """A material point was compressed past the Mie–Grüneisen limit 1 − sη > 0.

    Attributes:
        index: the first such point.
    """

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


@dataclass
class PointState:
    """State of n material points (struct of arrays).

    Attributes:
        rho: (n,) density, kg/m³.
        e: (n,) specific internal energy, J/kg.
        p: (n,) pressure without artificial viscosity, Pa.
        sdev: (n, 3, 3) deviatoric Cauchy stress, Pa.
        eps_p: (n,) equivalent plastic strain, 1.
        q: (n,) artificial (bulk) viscosity pressure of the last step, Pa.
    """

    rho: Array
    e: Array
    p: Array
    sdev: Array
    eps_p: Array
    q: Array

    @classmethod
    def at_rest(cls, rho0: Array) -> PointState:
        n = rho0.shape[0]
        return cls(rho=rho0.copy(), e=np.zeros(n), p=np.zeros(n), sdev=np.zeros((n, 3, 3)),
                   eps_p=np.zeros(n), q=np.zeros(n))

    @property
    def arrays(self) -> tuple:
        """(rho, e, p, sdev): the ``state`` argument of the compiled kernels."""
        return self.rho, self.e, self.p, self.sdev

    @property
    def history(self) -> tuple:
        """(eps_p, q): the ``history`` argument of the compiled kernels."""
        return self.eps_p, self.q

    def __len__(self) -> int:
        return self.rho.shape[0]

    def cauchy(self, with_q: bool = True) -> Array:
        """σ = −(p + q) I + s, shape (n, 3, 3), Pa."""
        return cauchy_stress(self.sdev, self.p, self.q if with_q else None)


def cauchy_stress(sdev: Array, p: Array, q: Array | None = None) -> Array:
    """σ = −(p + q) I + s, (n, 3, 3), Pa (q = None: without artificial viscosity)."""
    sig = np.array(sdev, dtype=np.float64, copy=True)
    ptot = np.asarray(p) if q is None else np.asarray(p) + np.asarray(q)
    for a in range(3):
        sig[:, a, a] -= ptot
    return sig


def von_mises(sdev: Array) -> Array:
    """σ_eq = √(3/2 s:s), Pa."""
    return np.sqrt(1.5 * np.einsum("nij,nij->n", sdev, sdev))


# -- the physics of one point (compiled) ----------------------------------------------------


@kernel
def cold_pressure(eta, rho0, c0, s, gamma0):  # pragma: no cover
    """Mie–Grüneisen reference pressure p_ref(η) and dp_ref/dη, Pa (ALGORITHM.md §2.1):
    ρ₀c₀²η(1 − Γ₀η/2)/(1 − sη)² for η = 1 − ρ₀/ρ > 0, ρ₀c₀²η in tension [choice]. The full
    pressure is p = p_ref + Γ₀ρ₀e."""
    K0 = rho0 * c0 * c0
    if eta > 0.0:
        den = 1.0 - s * eta
        p_ref = K0 * eta * (1.0 - 0.5 * gamma0 * eta) / (den * den)
        dp = (K0 * ((1.0 - gamma0 * eta) * den + 2.0 * s * eta * (1.0 - 0.5 * gamma0 * eta))
              / (den * den * den))
        return p_ref, dp
    return K0 * eta, K0


@kernel
def past_limit(rho, rho0, s):  # pragma: no cover
    """Whether a density is not > 0 or past the Mie–Grüneisen limit 1 − sη > 0."""
    return not rho > 0.0 or not 1.0 - s * (1.0 - rho0 / rho) > 0.0


@kernel
def sound_speed(rho, p, rho0, c0, s, gamma0):  # pragma: no cover
    """Bulk sound speed c_b = √(∂p/∂ρ|ₑ + p/ρ² ∂p/∂e|ρ), m/s (a negative square is 0)."""
    dp_deta = cold_pressure(1.0 - rho0 / rho, rho0, c0, s, gamma0)[1]
    rho2 = rho * rho
    c2 = dp_deta * rho0 / rho2 + p * gamma0 * rho0 / rho2
    if c2 < 0.0:  # (a NaN passes through)
        c2 = 0.0
    return math.sqrt(c2)


@kernel
def bulk_viscosity(rho, length, trD, cb, Cq, Cl):  # pragma: no cover
    """Bulk viscosity q = ρ l (C_q² l (tr D)² − C_l c_b tr D) in compression (tr D < 0), 0
    otherwise, Pa (ALGORITHM.md §2.3)."""
    if trD < 0.0:
        return rho * length * (Cq * Cq * length * trD * trD - Cl * cb * trD)
    return 0.0


@kernel(inline=True)
def update_point(state, history, mat, i, rho_new, rates, dt, q, failed, trial
                 ):  # pragma: no cover
    """Advance point i by one step, in place (see :func:`update`): ``rates`` = (D, W) of
    all points, ``trial`` a (2, 3, 3) scratch array (W·s and the trial deviator)."""
    rho, e, p, sdev = state
    D, W = rates
    eps_p, q_state = history
    shear = mat[G, i]
    # Trial deviator with the Jaumann rate: s* = s + Δt(2G D′ + W·s + (W·s)ᵀ).
    tr3 = (D[i, 0, 0] + D[i, 1, 1] + D[i, 2, 2]) / 3.0
    ws = trial[0]
    for a in range(3):
        for b in range(3):
            ws[a, b] = (W[i, a, 0] * sdev[i, 0, b] + W[i, a, 1] * sdev[i, 1, b]
                        + W[i, a, 2] * sdev[i, 2, b])
    s_new = trial[1]
    ss = 0.0
    for a in range(3):
        for b in range(3):
            dev = D[i, a, b] - (tr3 if a == b else 0.0)
            t = sdev[i, a, b] + dt * (2.0 * shear * dev + ws[a, b] + ws[b, a])
            s_new[a, b] = t
            ss += t * t
    # Radial return onto the von Mises cylinder (failed points: no deviator).
    seq, Y = math.sqrt(1.5 * ss), mat[Y0, i]
    scale, deps = 1.0, 0.0
    if failed:
        scale = 0.0
    elif seq > Y:
        scale = Y / seq
        deps = (seq - Y) / (3.0 * shear)
    # Energy: trapezoidal deviatoric power and pressure; exact in the volume change because
    # the Mie–Grüneisen p is linear in e.
    sD = 0.0
    for a in range(3):
        for b in range(3):
            s_new[a, b] *= scale
            sD += (sdev[i, a, b] + s_new[a, b]) * D[i, a, b]
    dv = 1.0 / rho_new - 1.0 / rho[i]
    w_dev = 0.5 * dt * sD / (0.5 * (rho[i] + rho_new))
    rho0 = mat[RHO0, i]
    p_ref = cold_pressure(1.0 - rho0 / rho_new, rho0, mat[C0, i], mat[S, i], mat[GAMMA0, i])[0]
    B = mat[GAMMA0, i] * rho0
    e_new = (e[i] - 0.5 * (p[i] + p_ref + 2.0 * q) * dv + w_dev) / (1.0 + 0.5 * B * dv)
    p_new = p_ref + B * e_new
    if failed and p_new < 0.0:  # no tension, and no work the forces do not do
        p_new = 0.0
        e_new = e[i] - 0.5 * (p[i] + 2.0 * q) * dv + w_dev
    rho[i], e[i], p[i], eps_p[i], q_state[i] = rho_new, e_new, p_new, eps_p[i] + deps, q
    for a in range(3):
        for b in range(3):
            sdev[i, a, b] = s_new[a, b]


@kernel
def update_points(state, history, mat, rho_new, D, W, dt, q, failed, only):  # pragma: no cover
    """:func:`update_point` for every point (or the points of the mask ``only``; length 0:
    all), ``failed`` a mask of eroded points (length 0: none). Returns −1, or the first
    point whose new density is past the EOS limit (then nothing is written)."""
    some, has_failed = only.shape[0] > 0, failed.shape[0] > 0
    n = rho_new.shape[0]
    for i in range(n):
        if (not some or only[i]) and past_limit(rho_new[i], mat[RHO0, i], mat[S, i]):
            return i
    trial = np.empty((2, 3, 3))
    for i in range(n):
        if not some or only[i]:
            update_point(state, history, mat, i, rho_new[i], (D, W), dt, q[i],
                         has_failed and failed[i], trial)
    return -1


@kernel
def point_sound_speed(rho, p, mat, i):  # pragma: no cover
    """:func:`sound_speed` of point i (density ρ and pressure p of that point)."""
    return sound_speed(rho, p, mat[RHO0, i], mat[C0, i], mat[S, i], mat[GAMMA0, i])


@kernel
def pressures(rho, e, mat):  # pragma: no cover
    """p(ρ, e) per point, Pa, and the first point past the EOS limit (−1 if none)."""
    out = np.empty(rho.shape[0])
    for i in range(rho.shape[0]):
        rho0 = mat[RHO0, i]
        if past_limit(rho[i], rho0, mat[S, i]):
            return out, i
        out[i] = (cold_pressure(1.0 - rho0 / rho[i], rho0, mat[C0, i], mat[S, i],
                                mat[GAMMA0, i])[0] + mat[GAMMA0, i] * rho0 * e[i])
    return out, -1


@kernel
def sound_speeds(rho, p, mat, out):  # pragma: no cover
    """The bulk sound speed of every point into ``out``, m/s."""
    for i in range(rho.shape[0]):
        out[i] = point_sound_speed(rho[i], p[i], mat, i)


# -- Python entry points ------------------------------------------------------------------------


def _f64(a) -> Array:
    return np.ascontiguousarray(a, dtype=np.float64)


def _broadcast(*arrays) -> tuple[tuple[int, ...], list[Array]]:
    """The arrays broadcast together as contiguous 1-D float64 arrays, and their shape."""
    arrs = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    return arrs[0].shape, [np.ascontiguousarray(a).ravel() for a in arrs]


def _table(par: PointParameters, points: Array) -> Array:
    """The parameter table for these points (one set of parameters broadcast to all)."""
    if par.table.shape[1] == points.shape[0]:
        return par.table
    return np.ascontiguousarray(np.broadcast_to(par.table, (par.table.shape[0],
                                                            points.shape[0])))


def check_compression(rho: Array, par: PointParameters) -> None:
    """Raise :class:`EOSLimitError` naming the first point with 1 − sη ≤ 0 or ρ ≤ 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = 1.0 - par.rho0 / rho
    bad = ~(1.0 - par.s * eta > 0.0) | ~(rho > 0.0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise EOSLimitError(
            f"point {i}: density {rho[i]:.6g} kg/m^3 is past the Mie-Grueneisen limit "
            f"(eta = {eta[i]:.4g}, 1/s = {1.0 / par.s[i]:.4g})", i)


def pressure(rho: Array, e: Array, par: PointParameters) -> Array:
    """Mie–Grüneisen pressure p(ρ, e), Pa (ALGORITHM.md §2.1).

    Raises:
        EOSLimitError: a density past the Mie–Grüneisen limit (or ≤ 0), naming the point.
    """
    shape, (rho_, e_) = _broadcast(rho, e)
    out, bad = pressures(rho_, e_, _table(par, rho_))
    if bad >= 0:
        check_compression(rho_, par)
        raise AssertionError(f"point {bad}: the EOS kernel and check_compression disagree")
    return out.reshape(shape)


def bulk_sound_speed(rho: Array, p: Array, par: PointParameters) -> Array:
    """Bulk sound speed c_b of every point, m/s (:func:`sound_speed`)."""
    shape, (rho_, p_) = _broadcast(rho, p)
    out = np.empty(rho_.shape[0])
    sound_speeds(rho_, p_, _table(par, rho_), out)
    return out.reshape(shape)


def longitudinal_sound_speed(rho: Array, p: Array, par: PointParameters) -> Array:
    """c_L = √(c_b² + 4G/(3ρ)), m/s."""
    cb = bulk_sound_speed(rho, p, par)
    return np.sqrt(cb * cb + 4.0 * par.G / (3.0 * np.asarray(rho)))


@kernel
def _viscosities(rho, length, trD, cb, Cq, Cl):  # pragma: no cover
    out = np.empty(rho.shape[0])
    for i in range(rho.shape[0]):
        out[i] = bulk_viscosity(rho[i], length[i], trD[i], cb[i], Cq, Cl)
    return out


def artificial_viscosity(rho: Array, length: Array, trD: Array, cb: Array,
                         Cq: float = CQ_DEFAULT, Cl: float = CL_DEFAULT) -> Array:
    """Bulk viscosity q of every point, Pa (:func:`bulk_viscosity`, ALGORITHM.md §2.3):
    density ρ (kg/m³), length l (m), tr D (1/s), bulk sound speed c_b (m/s)."""
    shape, args = _broadcast(rho, length, trD, cb)
    return _viscosities(*args, float(Cq), float(Cl)).reshape(shape)


def update(state: PointState, rho_new: Array, D: Array, W: Array, dt: float,
           par: PointParameters, q_new: Array | None = None,
           failed: npt.NDArray[np.bool_] | None = None) -> None:
    """Advance the state of every point by one step, in place (ALGORITHM.md §2.2).

    Density comes from the caller (FE: cell volume; SPH: continuity). Trial deviator with the
    Jaumann rate, s* = sⁿ + Δt(2G D′ + W·sⁿ − sⁿ·W), and the von Mises radial return: if
    σ_eq* = √(3/2 s*:s*) > Y₀, s = s* Y₀/σ_eq* and Δε̄ᵖ = (σ_eq* − Y₀)/(3G). The energy
    equation ρ de/dt = s:D − (p + q) tr D is integrated with the trapezoidal rule in the
    deviatoric power and in the pressure, exact for the volume change because p is linear in
    e: e¹(1 + ½Γ₀ρ₀Δv) = e⁰ − ½(p⁰ + p_ref(ρ¹) + 2q)Δv + ½Δt (s⁰ + s¹):D/ρ̄,
    Δv = 1/ρ¹ − 1/ρ⁰. Failed points (ALGORITHM.md §6) get s = 0, no plastic strain and no
    tension: where p would be negative it is 0, and the energy equation uses that pressure.

    Args:
        state: the points' state at tⁿ, overwritten with tⁿ⁺¹.
        rho_new: density at tⁿ⁺¹, kg/m³.
        D, W: strain rate and spin at tⁿ⁺½, (n, 3, 3), 1/s.
        dt: time step, s.
        par: the points' material parameters.
        q_new: artificial viscosity for this step (Pa), or None for q = 0.
        failed: boolean mask of eroded points, or None.

    Raises:
        EOSLimitError: a point of rho_new is past the Mie–Grüneisen limit (state unchanged).
    """
    rho_new = _f64(rho_new)
    q = np.zeros(rho_new.shape[0]) if q_new is None else _f64(q_new)
    fl = NO_POINTS if failed is None else np.ascontiguousarray(failed, dtype=np.bool_)
    bad = update_points(state.arrays, state.history, _table(par, rho_new), rho_new, _f64(D),
                        _f64(W), float(dt), q, fl, NO_POINTS)
    if bad >= 0:
        check_compression(rho_new, par)
        raise AssertionError(f"point {bad}: the EOS kernel and check_compression disagree")
