"""Compiled kernels of the particles' time integration: the stable step with its health
check, the predictor (velocities, walls, positions) and the update after the rates
(continuity, the shared constitutive update, the energy, eq. (2)). ALGORITHM.md §3.1–3.2."""

from __future__ import annotations

import math

import numpy as np

from ..constitutive import cold_pressure, point_sound_speed, update_point
from ..contact.walls import wall_constraint
from ..jit import kernel
from ..materials import C0, GAMMA0, RHO0, G, S
from .kernel import eq2
from .mirrors import reflect_crossings


@kernel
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


@kernel
def stable_step(kin, rho, p, e, mat, h_factor):  # pragma: no cover
    """The particles' CFL limit before the Courant number, s: min over particles of
    l/(c_L + |v|) with l = h/h_factor (the particle spacing), c_L² = c_b² + 4G/(3ρ); inf for
    none, NaN if a particle gives NaN. Checks the particles first: returns (dt, the first
    bad particle (:func:`first_bad_point`), −1 if none); with a bad one dt is inf."""
    x, v, h = kin[0], kin[1], kin[2]
    bad = first_bad_point(x, v, rho, h, e)
    if bad >= 0:
        return math.inf, bad
    out = math.inf
    for i in range(rho.shape[0]):
        cb = point_sound_speed(rho[i], p[i], mat, i)
        cl = math.sqrt(cb * cb + 4.0 * mat[G, i] / (3.0 * rho[i]))
        dt = (h[i] / h_factor) / (cl + math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2))
        if math.isnan(dt):
            return dt, -1
        out = min(out, dt)
    return out, -1


@kernel
def predict(kin, a, reach, steps, walls, gravity, planes):  # pragma: no cover
    """In place on the particles' x and v: v^{n+½} = v^{n−½} + Δt̄ (a + g), the walls
    (:func:`~fesph_fenicsx.contact.walls.wall_constraint`, a particle's surface ``reach``
    from its centre), x^{n+1} = xⁿ + Δt v^{n+½}, and a particle that crossed a symmetry
    plane (the axis, a roller group: ``planes``, :mod:`~fesph_fenicsx.sph.mirrors`)
    reflected with its normal velocity. ``steps`` = (Δt, Δt̄). Returns (v^{n−½}, the walls'
    work as (push, friction), the work against gravity −Σ m g·Δx), J."""
    x, v, m = kin[0], kin[1], kin[3]
    dt, dt_avg = steps
    v_old = v.copy()
    for i in range(x.shape[0]):
        for c in range(2):
            v[i, c] = v_old[i, c] + dt_avg * (a[i, c] + gravity[c])
    work = wall_constraint(x, v_old, v, m, reach, x.shape[0], dt, walls)
    lifted = 0.0
    x_old = x.copy()
    for i in range(x.shape[0]):
        lifted -= m[i] * dt * (gravity[0] * v[i, 0] + gravity[1] * v[i, 1])
        for c in range(2):
            x[i, c] = x[i, c] + dt * v[i, c]
    reflect_crossings(x_old, x, v, planes)
    return v_old, work, lifted


@kernel
def update(state, history, mat, rates, dt, energy, smoothing):  # pragma: no cover
    """The particles' update after the rates (ALGORITHM.md §3.2), in place.

    ``rates`` = (D, W) at tⁿ⁺½; continuity ρⁿ⁺¹ = ρⁿ(1 − ½Δt tr D)/(1 + ½Δt tr D); the shared
    update (:func:`~fesph_fenicsx.constitutive.update_point`, q = 0); then the energy,
    ``energy`` = (pairwise, ė, ė_prev): pairwise, eⁿ⁺¹ = eⁿ + Δt ½(ė + ė_prev) (ė alone for
    the rows ``ė_prev`` does not have: particles born this step) and p(ρⁿ⁺¹, eⁿ⁺¹); else
    eⁿ⁺¹ += Δt ė (then ė is the viscous heating, the constitutive update did σ:D); and h of
    eq. (2), ``smoothing`` = (h, h₀, ρ₀, ν).

    Returns −1; or the first particle past the EOS limit (then nothing is written).
    """
    rho, e, p = state[0], state[1], state[2]
    D = rates[0]
    pairwise, de, de_prev = energy
    h, h0, rho_ref, nu = smoothing
    n = rho.shape[0]
    hdt = 0.5 * dt
    rho_new = np.empty(n)
    for i in range(n):
        trD = D[i, 0, 0] + D[i, 1, 1] + D[i, 2, 2]
        rho_new[i] = rho[i] * (1.0 - hdt * trD) / (1.0 + hdt * trD)
        if not rho_new[i] > 0.0 or not 1.0 - mat[S, i] * (1.0 - mat[RHO0, i] / rho_new[i]) > 0.0:
            return i
    e_old = e.copy()
    trial = np.empty((2, 3, 3))
    for i in range(n):
        update_point(state, history, mat, i, rho_new[i], rates, dt, 0.0, False, trial)
    k = min(de_prev.shape[0], n)
    for i in range(n):
        if pairwise:
            rate = 0.5 * (de[i] + de_prev[i]) if i < k else de[i]
            e[i] = e_old[i] + dt * rate
            rho0 = mat[RHO0, i]
            p[i] = (cold_pressure(1.0 - rho0 / rho[i], rho0, mat[C0, i], mat[S, i],
                                  mat[GAMMA0, i])[0] + mat[GAMMA0, i] * rho0 * e[i])
        else:
            e[i] = e[i] + dt * de[i]
        h[i] = eq2(h0[i], rho_ref[i], rho[i], nu)
    return -1
