"""The SPH kernel (2D cubic B-spline, support 2h) and the smoothing length of eq. (2).

ALGORITHM.md §3.2. The kernel is written once, as compiled functions of q = r/h
(:func:`w_shape`, :func:`dw_shape`); the pair loop of :mod:`fesph_fenicsx.sph.rates` and
the array functions here (:func:`kernel_W`, :func:`kernel_dWdr`, :func:`kernel_gradW`)
call them.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from ..jit import kernel

Array = npt.NDArray[np.float64]
GeometryMode = Literal["axisymmetric", "plane_strain"]
GEOMETRY_MODES = ("axisymmetric", "plane_strain")

#: Exponent ν of eq. (2), h = h₀(ρ₀/ρ)^(1/ν): rings in (r, z) fill 3D volume (ALGORITHM.md §3.2).
NU = {"axisymmetric": 3.0, "plane_strain": 2.0}

#: Normalisation of the 2D cubic B-spline, σ h² = 10/(7π) (Monaghan & Lattanzio 1985).
SIGMA_2D = 10.0 / (7.0 * math.pi)


def check_mode(mode: str) -> None:
    """Raise ValueError unless ``mode`` is a geometry mode of the particles."""
    if mode not in GEOMETRY_MODES:
        raise ValueError(f"geometry mode must be one of {GEOMETRY_MODES}, got {mode!r}")


@kernel
def w_shape(q):  # pragma: no cover
    """The cubic B-spline without its normalisation: 1 − 3/2 q² + 3/4 q³ for q < 1,
    (2 − q)³/4 for 1 ≤ q < 2, 0 beyond."""
    if q < 1.0:
        return 1.0 - 1.5 * q * q + 0.75 * q * q * q
    if q < 2.0:
        return 0.25 * (2.0 - q) * (2.0 - q) * (2.0 - q)
    return 0.0


@kernel
def dw_shape(q):  # pragma: no cover
    """d(:func:`w_shape`)/dq: −3q + 9/4 q² for q < 1, −3/4 (2 − q)² for 1 ≤ q < 2, 0 beyond."""
    if q < 1.0:
        return -3.0 * q + 2.25 * q * q
    if q < 2.0:
        return -0.75 * (2.0 - q) * (2.0 - q)
    return 0.0


@kernel
def grad_w(x0, x1, r2, hk, kappa):  # pragma: no cover
    """∇ᵢWᵢⱼ of the cubic B-spline with support κ h_ij (h = κ h_ij/2) at xᵢⱼ = (x0, x1),
    |xᵢⱼ|² = r2 > 0, 1/m³."""
    r = math.sqrt(r2)
    h = 0.5 * kappa * hk
    f = SIGMA_2D / (h * h * h) * dw_shape(r / h) / r
    return f * x0, f * x1


@kernel
def correction_inverse(a00, a01, a10, a11, cond_tol):  # pragma: no cover
    """A⁻¹ of a 2×2 correction matrix (paper eq. 1) as (i00, i01, i10, i11), or the identity
    (the uncorrected sum) where ‖A‖_F < 1e-8 or |det A| / (½‖A‖_F²) < cond_tol; and
    whether it fell back."""
    det = a00 * a11 - a01 * a10
    fro2 = a00 * a00 + a01 * a01 + a10 * a10 + a11 * a11
    if fro2 > 1.0e-16 and abs(det) >= cond_tol * 0.5 * fro2:
        return (a11 / det, -a01 / det, -a10 / det, a00 / det), False
    return (1.0, 0.0, 0.0, 1.0), True


@kernel
def eq2(h0, rho0, rho, nu):  # pragma: no cover
    """Paper eq. (2): h = h₀ (ρ₀/ρ)^(1/ν), m."""
    ratio = rho0 / rho
    return h0 * (math.sqrt(ratio) if nu == 2.0 else ratio ** (1.0 / nu))


@kernel
def _kernel_values(r, h, derivative):  # pragma: no cover
    out = np.empty(r.shape[0])
    for k in range(r.shape[0]):
        q = r[k] / h[k]
        if derivative:
            out[k] = SIGMA_2D / (h[k] * h[k] * h[k]) * dw_shape(q)
        else:
            out[k] = SIGMA_2D / (h[k] * h[k]) * w_shape(q)
    return out


@kernel
def _eq2_values(h0, rho0, rho, nu):  # pragma: no cover
    out = np.empty(h0.shape[0])
    for k in range(h0.shape[0]):
        out[k] = eq2(h0[k], rho0[k], rho[k], nu)
    return out


def _flat(*arrays):
    arrs = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    return arrs[0].shape, [np.ascontiguousarray(a).ravel() for a in arrs]


def kernel_W(r: Array, h: Array) -> Array:
    """2D cubic B-spline W(r, h), 1/m², support 2h: σ/h² :func:`w_shape` (r/h)."""
    shape, (r_, h_) = _flat(r, h)
    return _kernel_values(r_, h_, False).reshape(shape)[()]


def kernel_dWdr(r: Array, h: Array) -> Array:
    """dW/dr of :func:`kernel_W`, 1/m³."""
    shape, (r_, h_) = _flat(r, h)
    return _kernel_values(r_, h_, True).reshape(shape)[()]


def kernel_gradW(dx: Array, h: Array) -> Array:
    """∇ᵢWᵢⱼ = dW/dr · xᵢⱼ/|xᵢⱼ| for xᵢⱼ = xᵢ − xⱼ of shape (k, 2), 1/m³ (0 at r = 0)."""
    dx = np.asarray(dx, dtype=np.float64)
    r = np.hypot(dx[:, 0], dx[:, 1])
    f = np.where(r > 0.0, kernel_dWdr(r, np.broadcast_to(h, r.shape)) / np.where(r > 0.0, r, 1.0),
                 0.0)
    return dx * f[:, None]


def smoothing_length(h0: Array, rho0: Array, rho: Array, mode: GeometryMode) -> Array:
    """Paper eq. (2): h = h₀ (ρ₀/ρ)^(1/ν), ν = 3 axisymmetric, 2 plane strain, m."""
    check_mode(mode)
    shape, args = _flat(h0, rho0, rho)
    return _eq2_values(*args, NU[mode]).reshape(shape)[()]
