"""SPH rates with the corrected derivative of the paper's eq. (1) (ALGORITHM.md §2.3, §3.2).

:func:`compute_rates` is the one entry point. It is two compiled passes, with the sums added
over the ranks in between when the pairs are split over ranks (on one rank the two passes
are one call, :func:`both_passes`):

1. :func:`pair_sums`: the neighbour list's reuse test (a stale list is reported, and the
   caller updates it), the bulk sound speeds, the extended points (real, mirrored, ghost,
   mirrored ghost; :func:`extended_fields`) and one loop over the candidate pairs
   (:func:`pair_loop`) that sums per real particle: the correction matrix
   Aᵢ = Σⱼ Vⱼ (xⱼ − xᵢ) ⊗ ∇ᵢWᵢⱼ, the velocity-difference sums Σⱼ Vⱼ (vⱼ − vᵢ) ⊗ ∇ᵢWᵢⱼ
   (and of σⱼ − σᵢ for the corrected momentum form), the symmetric momentum terms
   Σⱼ m′ⱼ (σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ and their energy, and the ghosts' reactions.
2. :func:`finish`: per particle the corrected velocity gradient L = G A⁻¹ of eq. (1)
   (:func:`corrected_gradient`), D, W, the hoop terms (axisymmetric), continuity and the
   momentum and energy rates.
3. In the adjoint momentum form, :func:`adjoint_pass`: the stress forces, the exact adjoint
   of L, from every point's A⁻¹ (a second loop over the same pairs, and a second sum over
   the ranks; :mod:`~fesph_fenicsx.sph.adjoint`).

Kernel arguments (:mod:`fesph_fenicsx.jit`): the particles' ``kin = (x, v, h, m)`` and
``stress = (ρ, p, q, s)`` (:class:`~fesph_fenicsx.sph.particles.ParticleSet`), their sound
speeds ``c`` (written) and parameter table ``mat``; the same of the ghosts and their ids;
the neighbour list's ``pairs``, ``reference``, ghost ids and ``limits``
(:class:`NeighbourSearch`); the options ``opt`` (:meth:`SPHOptions.kernel_args`). Inside,
``pts`` is the tuple (x, v, h, m, ρ, p, q, s, c) of a point set.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from ..constitutive import point_sound_speed
from ..jit import kernel
from ..materials import PointParameters
from .adjoint import force_loop, stress_tensors
from .kernel import check_mode, correction_inverse, grad_w, w_shape
from .mirrors import image_flips, image_position
from .neighbours import NeighbourSearch, list_stale
from .particles import GhostSet, ParticleSet, no_ghosts

Array = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi
#: Columns of the per-particle sums: A (4), Σ V Δv ⊗ ∇W (4), symmetric stress force (2),
#: viscous force (2), stress work, viscous heating.
_A, _GV, _FS, _FV, _ES, _EV = 0, 4, 8, 10, 12, 13
N_SUMS = 14
#: The momentum forms (SPHOptions.momentum_form); the kernels take the index.
MOMENTUM_FORMS = ("symmetric", "corrected", "adjoint")
_CORRECTED, _ADJOINT = 1, 2


@dataclass(frozen=True)
class SPHOptions:
    """Settings of the SPH rate evaluation (ALGORITHM.md §2.3, §3.2).

    Attributes:
        momentum_form: ``"symmetric"``: dvᵢ/dt = Σⱼ m′ⱼ(σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ
            (+ hoop terms), momentum-conserving in plane strain; ``"corrected"``:
            dvᵢ/dt = (∇·σ)ᵢ/ρᵢ with the corrected derivative of eq. (1) applied to σⱼ − σᵢ
            (+ hoop + viscosity); ``"adjoint"``: the forces that are the adjoint of eq. (1)'s
            velocity gradient in ring variables (:mod:`~fesph_fenicsx.sph.adjoint`), with
            Monaghan's viscosity in ring masses, conserving momentum in both geometry modes
            and, with the energy σ:D/ρ, energy (no axis blend, no artificial stress).
            Default symmetric: ALGORITHM.md §3.2 reports the corrected form unstable in the
            Taylor case 1–2 µs after impact.
        alpha, beta: Monaghan viscosity coefficients α and β, 1 (§2.3 [choice] 1 and 2).
        eps_visc: regulariser of μᵢⱼ, the 0.01 in |xᵢⱼ|² + 0.01 h̄², 1.
        skin: Verlet skin of the neighbour list, fraction of the largest support radius, 1.
        ghost_skin: Verlet skin of the coupled method's ghost-cell list, fraction of its
            reach, 1 (how often the list is rebuilt depends on it, not which cells are
            ghosts; benchmarks/MEASUREMENTS.md).
        support: kernel support factor κ (support radius κh), 1. The cubic B-spline has
            support 2h; κ ≠ 2 rescales it, W(r; κh/2).
        cond_tol: A is replaced by the identity (the uncorrected sum) when
            |det A| / (½‖A‖_F²) < cond_tol (2σ₁σ₂/(σ₁² + σ₂²): 1 for A ∝ I, 0 for a
            rank-deficient A), or ‖A‖_F < 1e-8, 1.
        r_min_factor: axisymmetric: r is replaced by max(r, r_min_factor·h) in the planar
            volume m/(2πrρ), the hoop rate v_r/r and the hoop forces, 1.
        artificial_stress: ε of Monaghan's (2000) artificial stress against the tensile
            instability: each pair adds (Rᵢ + Rⱼ) fᵢⱼ⁴ to σᵢ/ρᵢ² + σⱼ/ρⱼ², with
            R = −ε σ₊/ρ² from the tensile in-plane principal stresses and
            fᵢⱼ = W(rᵢⱼ)/W(Δp); 0 switches it off.
        art_q0: Δp/h of that reference distance (the particle spacing over h), 1.
        axis_blend: axisymmetric: within axis_blend·h of the axis D_θθ blends linearly from
            v_r/r to D_rr, its value on the axis (0: off), 1. Default 2 (the kernel
            support): without it near-axis rings of the Taylor foot are driven off the axis
            (benchmarks/MEASUREMENTS.md).
    """

    momentum_form: Literal["symmetric", "corrected", "adjoint"] = "symmetric"
    alpha: float = 1.0  # 1
    beta: float = 2.0  # 1
    eps_visc: float = 0.01  # 1
    skin: float = 0.1  # 1, fraction of the support radius
    ghost_skin: float = 0.3  # 1, fraction of the ghost list's reach
    support: float = 2.0  # 1, support radius / h
    cond_tol: float = 1.0e-2  # 1
    r_min_factor: float = 0.05  # 1, fraction of h
    artificial_stress: float = 0.0  # 1, Monaghan's ε (0: off)
    axis_blend: float = 2.0  # 1, fraction of h
    art_q0: float = 1.0 / 1.5  # 1, reference spacing / h of the artificial stress

    def __post_init__(self) -> None:
        if self.momentum_form not in MOMENTUM_FORMS:
            raise ValueError(f"SPHOptions: field 'momentum_form' must be one of "
                             f"{MOMENTUM_FORMS}, got {self.momentum_form!r}")
        if self.momentum_form == "adjoint" and self.artificial_stress > 0.0:
            raise ValueError("SPHOptions: field 'artificial_stress' is for the symmetric "
                             "momentum form; the adjoint form has none (set it to 0)")
        for name in ("alpha", "beta", "skin", "ghost_skin", "artificial_stress", "axis_blend"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"SPHOptions: field {name!r} must be finite and >= 0, "
                                 f"got {value!r}")
        for name in ("eps_visc", "support", "r_min_factor"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"SPHOptions: field {name!r} must be finite and > 0, "
                                 f"got {value!r}")
        if not (0.0 < self.art_q0 < 2.0):
            raise ValueError(f"SPHOptions: field 'art_q0' must be in (0, 2), got {self.art_q0!r}")
        if not (0.0 <= self.cond_tol < 1.0):
            raise ValueError(f"SPHOptions: field 'cond_tol' must be in [0, 1), "
                             f"got {self.cond_tol!r}")

    def kernel_args(self, mode: str) -> tuple:
        """The ``opt`` tuple of the compiled rates: (axisymmetric, r_min_factor, κ, α, β, ε,
        momentum form (its index in :data:`MOMENTUM_FORMS`), axis_blend, cond_tol,
        artificial stress ε, W(Δp) shape)."""
        wq0 = float(w_shape(self.art_q0)) if self.artificial_stress > 0.0 else 0.0
        return (mode == "axisymmetric", float(self.r_min_factor), float(self.support),
                float(self.alpha), float(self.beta), float(self.eps_visc),
                MOMENTUM_FORMS.index(self.momentum_form), float(self.axis_blend),
                float(self.cond_tol), float(self.artificial_stress), wq0)


@dataclass
class Rates:
    """The rates of the n real particles from :func:`compute_rates`.

    Attributes:
        D: (n, 3, 3) strain rate sym(L), 1/s; axisymmetric D_θθ = v_r/r, plane strain D₂₂ = 0.
        W: (n, 3, 3) spin skew(L), 1/s (in-plane only).
        L: (n, 2, 2) corrected in-plane velocity gradient L_aβ = ∂v_a/∂x_β, 1/s.
        drho_dt: (n,) continuity −ρ tr D, kg/(m³ s).
        dv_dt: (n, 2) acceleration, m/s².
        de_dt: (n,) specific internal-energy rate, W/kg, including ``de_visc_dt``.
            Symmetric form: −½ Σⱼ m′ⱼ vᵢⱼ·(σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ (+ σ_θθ D_θθ/ρ in
            axisymmetric), which closes Σ mᵢ(dvᵢ/dt·vᵢ + deᵢ/dt) = 0 in plane strain; a pair
            with a ghost gives the particle the whole pair work. Corrected form:
            σ:D/ρ + de_visc_dt.
        de_visc_dt: (n,) viscous heating ½ Σⱼ m′ⱼ Πᵢⱼ vᵢⱼ·∇ᵢWᵢⱼ ≥ 0, W/kg.
        fallback: (n,) bool, particles whose A was singular (uncorrected sum used).
        ghost_force: (n_ghosts, 2) force on each ghost, N: minus the pair forces its pairs
            put on the particles (mirrored ghosts folded back), so that returning it to the
            FE cells conserves momentum.
        n_pairs: active pairs (|xᵢⱼ| < κh_ij), over all ranks. n_candidates: pairs in this
            rank's list. n_mirrors, n_ghosts: extended points. rebuilt: whether the list
            changed. seconds_neighbours: time spent updating the list, s.
    """

    D: Array
    W: Array
    L: Array
    drho_dt: Array
    dv_dt: Array
    de_dt: Array
    de_visc_dt: Array
    fallback: npt.NDArray[np.bool_]
    ghost_force: Array
    n_pairs: int = 0
    n_candidates: int = 0
    n_mirrors: int = 0
    n_ghosts: int = 0
    rebuilt: bool = False
    seconds_neighbours: float = 0.0


# -- compiled passes ------------------------------------------------------------------------


@kernel
def artificial_stress(s0, s1, s2, rho, eps):  # pragma: no cover
    """Monaghan's artificial stress R = −ε σ₊/ρ² of an in-plane stress (σ_rr, σ_zz, σ_rz):
    the tensile principal stresses only, rotated back; (R_rr, R_zz, R_rz), Pa m⁶/kg²."""
    c, hd = 0.5 * (s0 + s1), 0.5 * (s0 - s1)
    d = math.sqrt(hd * hd + s2 * s2)
    cos2, sin2 = (hd / d, s2 / d) if d > 0.0 else (1.0, 0.0)
    r1 = -eps * max(c + d, 0.0) / (rho * rho)
    r2 = -eps * max(c - d, 0.0) / (rho * rho)
    mean, half = 0.5 * (r1 + r2), 0.5 * (r1 - r2)
    return mean + half * cos2, mean - half * cos2, half * sin2


@kernel
def extended_fields(pts, gh, mirrors, planes, opt):  # pragma: no cover
    """The points of the sums in the extended indexing, one row each: (x0, x1, h, V, m′,
    ρ, c, v0, v1, σ_rr/ρ², σ_zz/ρ², σ_rz/ρ²) and the in-plane stress (σ_rr, σ_zz, σ_rz)
    with q, and the artificial stress (zeros when off), and w = m/ρ (column 12). V is the
    planar volume (ring: m/(2π max(r, f h) ρ)), m′ = ρV; in the adjoint form columns 4, 5
    and 9–11 hold m, η = m/V and zeros instead (the first pass then sums only A, L and the
    ring-mass viscosity). A mirror (``mirrors`` = (mr, mg), image rows of the
    ``planes``) is its source reflected: the coordinate and velocity component normal to
    each of its planes change sign, and σ_rz with one reflection."""
    mr, mg = mirrors
    axi, r_min_factor, art_eps, adjoint = opt[0], opt[1], opt[9], opt[6] == _ADJOINT
    n, nmr, ng, nmg = pts[0].shape[0], mr.shape[0], gh[0].shape[0], mg.shape[0]
    ne = n + nmr + ng + nmg
    pt = np.empty((ne, 13))
    se = np.empty((ne, 3))
    art = np.zeros((ne if art_eps > 0.0 else 1, 3))
    for part in range(2):
        x, v, h, m, rho, p, q, sdev, c = pts if part == 0 else gh
        k0, mir = (0, mr) if part == 0 else (n + nmr, mg)
        km = n if part == 0 else n + nmr + ng
        for i in range(x.shape[0]):
            k = k0 + i
            V = m[i] / (_TWO_PI * max(x[i, 0], r_min_factor * h[i]) * rho[i]) if axi \
                else m[i] / rho[i]
            ptot = p[i] + q[i]
            se[k, 0], se[k, 1], se[k, 2] = sdev[i, 0, 0] - ptot, sdev[i, 1, 1] - ptot, \
                sdev[i, 0, 1]
            pt[k, 0], pt[k, 1], pt[k, 2], pt[k, 3] = x[i, 0], x[i, 1], h[i], V
            pt[k, 4], pt[k, 5], pt[k, 6], pt[k, 7], pt[k, 8] = rho[i] * V, rho[i], c[i], \
                v[i, 0], v[i, 1]
            pt[k, 12] = m[i] / rho[i]
            if adjoint:
                pt[k, 4], pt[k, 5] = m[i], m[i] / V
        for j in range(mir.shape[0]):  # mirrors: reflected across their planes
            k, src = km + j, k0 + mir[j, 0]
            f0, f1 = image_flips(mir[j], planes)
            pt[k] = pt[src]
            pt[k, 0], pt[k, 1] = image_position(pt[src, 0], pt[src, 1], mir[j], planes)
            pt[k, 7] = -pt[src, 7] if f0 else pt[src, 7]
            pt[k, 8] = -pt[src, 8] if f1 else pt[src, 8]
            se[k, 0], se[k, 1] = se[src, 0], se[src, 1]
            se[k, 2] = -se[src, 2] if f0 != f1 else se[src, 2]
    for k in range(ne):
        r2 = pt[k, 5] * pt[k, 5]
        pt[k, 9], pt[k, 10], pt[k, 11] = se[k, 0] / r2, se[k, 1] / r2, se[k, 2] / r2
        if adjoint:
            pt[k, 9] = pt[k, 10] = pt[k, 11] = 0.0
        if art_eps > 0.0:
            art[k, 0], art[k, 1], art[k, 2] = artificial_stress(se[k, 0], se[k, 1], se[k, 2],
                                                                pt[k, 5], art_eps)
    return pt, se, art


@kernel
def monaghan_pi(dv0, dv1, x0, x1, r2, hk, c_mean, rho_mean, opt):  # pragma: no cover
    """Monaghan's viscosity Πᵢⱼ = (−α c̄ μ + β μ²)/ρ̄ for vᵢⱼ·xᵢⱼ < 0, else 0, with
    μ = h_ij vᵢⱼ·xᵢⱼ/(|xᵢⱼ|² + ε h_ij²) (vᵢⱼ = −(dv0, dv1)), m²/s²/(kg/m³)."""
    alpha, beta, eps = opt[3], opt[4], opt[5]
    vx = -(dv0 * x0 + dv1 * x1)
    if not vx < 0.0:
        return 0.0
    mu = hk * vx / (r2 + eps * hk * hk)
    return (-alpha * c_mean * mu + beta * mu * mu) / rho_mean


@kernel
def stress_term(t, art, a, b, r2, hk, g0, g1, opt):  # pragma: no cover
    """T g of a pair, T = σᵢ/ρᵢ² + σⱼ/ρⱼ² (in-plane, ``t`` its three components), with
    Monaghan's artificial stress (Rᵢ + Rⱼ) fᵢⱼ⁴, fᵢⱼ = W(rᵢⱼ)/W(Δp), when it is on."""
    T0, T1, T2 = t
    wq0 = opt[10]
    if wq0 > 0.0:
        fn = (w_shape(math.sqrt(r2) / (0.5 * opt[2] * hk)) / wq0) ** 4
        T0 += (art[a, 0] + art[b, 0]) * fn
        T1 += (art[a, 1] + art[b, 1]) * fn
        T2 += (art[a, 2] + art[b, 2]) * fn
    return T0 * g0 + T2 * g1, T2 * g0 + T1 * g1


@kernel
def _add_to_partner(acc, b, Va, ma, x0, x1, dv0, dv1, g0, g1, t0, t1, Pi, wE, wV
                    ):  # pragma: no cover
    """A real partner b's share of a pair: Vₐ (xₐ − x_b) ⊗ g_b and Vₐ (vₐ − v_b) ⊗ g_b
    (g_b = −g), the opposite momentum terms and the same energy terms."""
    acc[b, 0] -= Va * x0 * g0
    acc[b, 1] -= Va * x0 * g1
    acc[b, 2] -= Va * x1 * g0
    acc[b, 3] -= Va * x1 * g1
    acc[b, 4] += Va * dv0 * g0
    acc[b, 5] += Va * dv0 * g1
    acc[b, 6] += Va * dv1 * g0
    acc[b, 7] += Va * dv1 * g1
    acc[b, 8] -= ma * t0
    acc[b, 9] -= ma * t1
    acc[b, 10] += ma * Pi * g0
    acc[b, 11] += ma * Pi * g1
    acc[b, 12] += ma * wE
    acc[b, 13] += ma * wV


@kernel
def pair_loop(pi, pj, n, fields, opt, mring, first_ghost, acc, gs, fr):  # pragma: no cover
    """The pair sums over the candidate pairs (pi, pj), sorted by (i, j), into ``acc``
    (n, :data:`N_SUMS`), ``gs`` (n, 6: Σ Vⱼ(σⱼ − σᵢ) ⊗ ∇W of the corrected form) and ``fr``
    (the ghosts' reactions, N); ``fields`` = (pt, se, art) of :func:`extended_fields`.
    Returns the number of active pairs (|xᵢⱼ| < κ h_ij).

    For a pair, g = ∇ᵢWᵢⱼ (:func:`grad_w`) = −∇ⱼWⱼᵢ; i gains Vⱼ (xⱼ − xᵢ) ⊗ g in A,
    Vⱼ (vⱼ − vᵢ) ⊗ g, m′ⱼ (T g − Π g) (:func:`stress_term`, :func:`monaghan_pi`), the stress
    work −½ m′ⱼ vᵢⱼ·T g and the heating ½ m′ⱼ Π vᵢⱼ·g; a real j gains the mirror image
    (:func:`_add_to_partner`). With ``mring`` (the particles' masses) a ghost's reaction goes
    to ``fr`` and the particle takes the whole pair work (the ghost's cell keeps its own
    energy equation). One function of some 70 lines, not a loop over a per-pair function:
    the fields and sums of particle i stay in registers over its run of pairs (a per-pair
    function that reads them cost 25 % more; benchmarks/MEASUREMENTS.md)."""
    pt, se, art = fields
    kappa, corrected, reaction = opt[2], opt[6] == _CORRECTED, mring.shape[0] > 0
    if pi.shape[0] == 0:
        return 0
    n_active, a = 0, -1
    s00 = s01 = s10 = s11 = v00 = v01 = v10 = v11 = fs0 = fs1 = fv0 = fv1 = es = ev = 0.0
    xa0 = xa1 = ha = Va = ma = ra = ca = va0 = va1 = ta0 = ta1 = ta2 = 0.0
    for k in range(pi.shape[0] + 1):
        nxt = pi[k] if k < pi.shape[0] else -1
        if nxt != a:
            if a >= 0:  # the finished particle's sums back
                acc[a, 0], acc[a, 1], acc[a, 2], acc[a, 3] = s00, s01, s10, s11
                acc[a, 4], acc[a, 5], acc[a, 6], acc[a, 7] = v00, v01, v10, v11
                acc[a, 8], acc[a, 9], acc[a, 10], acc[a, 11] = fs0, fs1, fv0, fv1
                acc[a, 12], acc[a, 13] = es, ev
            if nxt < 0:
                break
            a = nxt
            s00, s01, s10, s11, v00, v01, v10, v11 = acc[a, 0], acc[a, 1], acc[a, 2], \
                acc[a, 3], acc[a, 4], acc[a, 5], acc[a, 6], acc[a, 7]
            fs0, fs1, fv0, fv1, es, ev = acc[a, 8], acc[a, 9], acc[a, 10], acc[a, 11], \
                acc[a, 12], acc[a, 13]
            xa0, xa1, ha, Va, ma, ra = pt[a, 0], pt[a, 1], pt[a, 2], pt[a, 3], pt[a, 4], \
                pt[a, 5]
            ca, va0, va1, ta0, ta1, ta2 = pt[a, 6], pt[a, 7], pt[a, 8], pt[a, 9], \
                pt[a, 10], pt[a, 11]
        b = pj[k]
        x0, x1 = xa0 - pt[b, 0], xa1 - pt[b, 1]
        hk = 0.5 * (ha + pt[b, 2])
        r2 = x0 * x0 + x1 * x1
        if not r2 < (kappa * hk) ** 2:
            continue
        n_active += 1
        if r2 == 0.0:
            continue
        g0, g1 = grad_w(x0, x1, r2, hk, kappa)
        Vb, mb = pt[b, 3], pt[b, 4]
        dv0, dv1 = pt[b, 7] - va0, pt[b, 8] - va1
        Pi = monaghan_pi(dv0, dv1, x0, x1, r2, hk, 0.5 * (ca + pt[b, 6]),
                         0.5 * (ra + pt[b, 5]), opt)
        t0, t1 = stress_term((ta0 + pt[b, 9], ta1 + pt[b, 10], ta2 + pt[b, 11]), art, a, b,
                             r2, hk, g0, g1, opt)
        wE = 0.5 * (dv0 * t0 + dv1 * t1)  # −½ vᵢⱼ·T g with vᵢⱼ = −(dv0, dv1)
        wV = -0.5 * Pi * (dv0 * g0 + dv1 * g1)
        s00, s01, s10, s11 = s00 - Vb * x0 * g0, s01 - Vb * x0 * g1, s10 - Vb * x1 * g0, \
            s11 - Vb * x1 * g1
        v00, v01, v10, v11 = v00 + Vb * dv0 * g0, v01 + Vb * dv0 * g1, v10 + Vb * dv1 * g0, \
            v11 + Vb * dv1 * g1
        fs0, fs1, fv0, fv1 = fs0 + mb * t0, fs1 + mb * t1, fv0 - mb * Pi * g0, \
            fv1 - mb * Pi * g1
        es, ev = es + mb * wE, ev + mb * wV
        if corrected:
            _stress_differences(se, a, b, Va, Vb, g0, g1, b < n, gs)
        if b < n:
            _add_to_partner(acc, b, Va, ma, x0, x1, dv0, dv1, g0, g1, t0, t1, Pi, wE, wV)
        elif reaction and b >= first_ghost:
            fr[b, 0] -= mring[a] * mb * (t0 - Pi * g0)
            fr[b, 1] -= mring[a] * mb * (t1 - Pi * g1)
            es, ev = es + mb * wE, ev + mb * wV
    return n_active


@kernel
def _stress_differences(se, a, b, Va, Vb, g0, g1, breal, gs):  # pragma: no cover
    """The corrected form's sums: a gains V_b (σ_b − σₐ) ⊗ g, b gains Vₐ (σ_b − σₐ) ⊗ g."""
    for c in range(3):
        ds = se[b, c] - se[a, c]
        gs[a, 2 * c] += Vb * ds * g0
        gs[a, 2 * c + 1] += Vb * ds * g1
        if breal:
            gs[b, 2 * c] += Va * ds * g0
            gs[b, 2 * c + 1] += Va * ds * g1


@kernel
def pair_sums(kin, stress, c, mat, gkin, gstress, gc, gids, pairs, ref, ids0, limits, planes,
              opt):  # pragma: no cover
    """Pass 1 (module docstring): (ok, sums (n, N_SUMS), corrected-form sums (n, 6), the
    ghosts' reactions (extended points, 2), active pairs); ok False, and nothing computed,
    when the list is stale for these points. ``mat`` of no column: the sound speeds ``c``
    as they are; ``planes`` the table of the list's image rows."""
    x, h, m = kin[0], kin[2], kin[3]
    rho, p = stress[0], stress[1]
    empty = np.zeros((0, N_SUMS)), np.zeros((0, 6)), np.zeros((0, 2))
    if list_stale(ref, ids0, limits, x, h, gkin[0], gkin[2], gids):
        return False, empty[0], empty[1], empty[2], 0
    if mat.shape[1] == x.shape[0]:
        for i in range(x.shape[0]):
            c[i] = point_sound_speed(rho[i], p[i], mat, i)
    pi, pj, mr, mg = pairs
    n = x.shape[0]
    pt, se, art = extended_fields(kin + stress + (c,), gkin + gstress + (gc,), (mr, mg),
                                  planes, opt)
    acc = np.zeros((n, N_SUMS))
    gs = np.zeros((n, 6))
    fr = np.zeros((pt.shape[0], 2))
    mring = m if gkin[0].shape[0] > 0 else m[:0]
    n_active = pair_loop(pi, pj, n, (pt, se, art), opt, mring, n + mr.shape[0], acc, gs, fr)
    return True, acc, gs, fr, n_active


@kernel
def corrected_gradient(g0, g1, inv):  # pragma: no cover
    """The corrected gradient of one field (paper eq. 1), ∂f/∂x^β = Σ_α G^α A⁻¹_αβ, from its
    sums G^β = Σⱼ Vⱼ (fⱼ − fᵢ) ∂Wᵢⱼ/∂x^β and ``inv`` = :func:`correction_inverse`: exact
    for a linear field (then G^β = b_α A^αβ)."""
    return g0 * inv[0] + g1 * inv[2], g0 * inv[1] + g1 * inv[3]


@kernel
def _hoop_rate(dtt, drr, r, h, opt):  # pragma: no cover
    """D_θθ = v_r/max(r, f h) of a ring (``dtt``), blended linearly to D_rr (``drr``)
    within axis_blend·h of the axis."""
    axis_blend = opt[7]
    if axis_blend > 0.0:
        wgt = min(r / (axis_blend * h), 1.0)
        return wgt * dtt + (1.0 - wgt) * drr
    return dtt


@kernel
def finish(acc, gs, kin, stress, opt, reactions):  # pragma: no cover
    """Pass 2 (module docstring): (D, W, L, dρ/dt, dv/dt, de/dt, viscous heating, fallback)
    of every real particle from the summed pair terms, and the ghosts' forces
    (:func:`ghost_forces` of ``reactions`` = (fr, first ghost, number of ghosts, mirrored
    ghosts, planes))."""
    x, v, h = kin[0], kin[1], kin[2]
    rho, p, q, sdev = stress
    axi, r_min_factor, form, cond_tol = opt[0], opt[1], opt[6], opt[8]
    n = x.shape[0]
    D, W = np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
    L, drho, dv, de = np.empty((n, 2, 2)), np.empty(n), np.empty((n, 2)), np.empty(n)
    bad = np.zeros(n, dtype=np.bool_)
    for a in range(n):
        inv, bad[a] = correction_inverse(acc[a, 0], acc[a, 1], acc[a, 2], acc[a, 3], cond_tol)
        L[a, 0, 0], L[a, 0, 1] = corrected_gradient(acc[a, 4], acc[a, 5], inv)
        L[a, 1, 0], L[a, 1, 1] = corrected_gradient(acc[a, 6], acc[a, 7], inv)
        for k in range(2):
            for b in range(2):
                D[a, k, b] = 0.5 * (L[a, k, b] + L[a, b, k])
                W[a, k, b] = 0.5 * (L[a, k, b] - L[a, b, k])
        r_eff = max(x[a, 0], r_min_factor * h[a])
        if axi and form == _ADJOINT:  # the rate whose adjoint is the hoop force below
            D[a, 2, 2] = v[a, 0] / r_eff
        elif axi:
            D[a, 2, 2] = _hoop_rate(v[a, 0] / r_eff, D[a, 0, 0], x[a, 0], h[a], opt)
        drho[a] = -rho[a] * (D[a, 0, 0] + D[a, 1, 1] + D[a, 2, 2])
        ptot = p[a] + q[a]
        s_rr, s_tt = sdev[a, 0, 0] - ptot, sdev[a, 2, 2] - ptot
        s_rz = sdev[a, 0, 1]
        sD = 0.0
        for k in range(3):
            for b in range(3):
                sD += (sdev[a, k, b] - (ptot if k == b else 0.0)) * D[a, k, b]
        if form == _CORRECTED:  # ∂(σ_rr, σ_zz, σ_rz)/∂(r, z) by eq. (1)
            drr_r = corrected_gradient(gs[a, 0], gs[a, 1], inv)[0]
            dzz_z = corrected_gradient(gs[a, 2], gs[a, 3], inv)[1]
            drz_r, drz_z = corrected_gradient(gs[a, 4], gs[a, 5], inv)
            dv[a, 0] = (drr_r + drz_z) / rho[a] + acc[a, _FV]
            dv[a, 1] = (drz_r + dzz_z) / rho[a] + acc[a, _FV + 1]
            de[a] = sD / rho[a] + acc[a, _EV]
        elif form == _ADJOINT:  # the stress forces come from the second pass (adjoint.py)
            dv[a, 0] = acc[a, _FV] - (s_tt / (rho[a] * r_eff) if axi else 0.0)
            dv[a, 1] = acc[a, _FV + 1]
            de[a] = sD / rho[a] + acc[a, _EV]
            continue
        else:
            dv[a, 0] = acc[a, _FS] + acc[a, _FV]
            dv[a, 1] = acc[a, _FS + 1] + acc[a, _FV + 1]
            de[a] = acc[a, _ES] + acc[a, _EV]
        if axi:
            dv[a, 0] += (s_rr - s_tt) / (rho[a] * r_eff)
            dv[a, 1] += s_rz / (rho[a] * r_eff)
            if form != _CORRECTED:
                de[a] += s_tt * D[a, 2, 2] / rho[a]  # the hoop rate the stress sees
    return D, W, L, drho, dv, de, acc[:, _EV].copy(), bad, ghost_forces(*reactions)


@kernel
def both_passes(kin, stress, c, mat, gkin, gstress, gc, gids, pairs, ref, ids0, limits,
                planes, opt, forces):  # pragma: no cover
    """:func:`pair_sums` then :func:`finish` (and in the adjoint form, with ``forces``, the
    second pass), for a list whose pairs are all this rank's (nothing to add over ranks in
    between): (ok, the results of :func:`finish`, active pairs); ok False, and nothing
    computed, when the list is stale."""
    ok, acc, gs, fr, n_active = pair_sums(kin, stress, c, mat, gkin, gstress, gc, gids,
                                          pairs, ref, ids0, limits, planes, opt)
    if not ok:
        t, v = np.zeros((0, 3, 3)), np.zeros((0, 2))
        return False, (t, t, np.zeros((0, 2, 2)), np.zeros(0), v, np.zeros(0), np.zeros(0),
                       np.zeros(0, dtype=np.bool_), v), 0
    reactions = (fr, kin[0].shape[0] + pairs[2].shape[0], gkin[0].shape[0], pairs[3], planes)
    results = finish(acc, gs, kin, stress, opt, reactions)
    if opt[6] == _ADJOINT and forces:
        second = adjoint_pass(kin + stress + (c,), gkin + gstress + (gc,), pairs, acc, planes,
                              opt)
        results = add_adjoint(results, second, kin[3], reactions)
    return True, results, n_active


@kernel
def adjoint_pass(pts, gpts, pairs, acc, planes, opt):  # pragma: no cover
    """The adjoint form's second pass (:mod:`~fesph_fenicsx.sph.adjoint`) over this rank's
    ``pairs``, with A from the first pass's sums ``acc`` (added over the ranks): (F (n, 2),
    N; the ghosts' work on the particles (n), W; the reactions on the extended points, N)."""
    n = pts[0].shape[0]
    mirrors = (pairs[2], pairs[3])
    pt, se, _ = extended_fields(pts, gpts, mirrors, planes, opt)
    T = stress_tensors(pt, se, acc, n, mirrors, planes, opt[8])
    return force_loop((pairs[0], pairs[1]), n, pt, T, n + pairs[2].shape[0], opt[2])


@kernel
def add_adjoint(results, second, m, reactions):  # pragma: no cover
    """The results of :func:`finish` with the second pass's forces, ghost work (into e and
    the extra heating) and ghost reactions (``reactions`` as for :func:`finish`) added."""
    D, W, L, drho, dv, de, ev, bad, gf = results
    F, work, fr = second
    for a in range(m.shape[0]):
        dv[a, 0] += F[a, 0] / m[a]
        dv[a, 1] += F[a, 1] / m[a]
        de[a] += work[a] / m[a]
        ev[a] += work[a] / m[a]
    gf2 = ghost_forces(fr, reactions[1], reactions[2], reactions[3], reactions[4])
    return D, W, L, drho, dv, de, ev, bad, gf + gf2


@kernel
def ghost_forces(fr, first, ng, mirror_ghost, planes):  # pragma: no cover
    """The ghosts' reactions (ng, 2), N: rows first..first + ng of ``fr``, each mirrored
    ghost's (the rows after them) added to its ghost, reflected back across its planes."""
    out = fr[first:first + ng].copy()
    for k in range(mirror_ghost.shape[0]):
        g = mirror_ghost[k, 0]
        f0, f1 = image_flips(mirror_ghost[k], planes)
        out[g, 0] += -fr[first + ng + k, 0] if f0 else fr[first + ng + k, 0]
        out[g, 1] += -fr[first + ng + k, 1] if f1 else fr[first + ng + k, 1]
    return out


# -- Python entry point -------------------------------------------------------------------------


class RateEvaluation:
    """The rates of one particle set with one neighbour list and options, evaluated again
    and again (:func:`compute_rates` makes one for a single call).

    Args:
        mode: "axisymmetric" or "plane_strain".
        options: :class:`SPHOptions`.
        search: the neighbour list (a new one if None), kept so that it is reused.
    """

    def __init__(self, mode: str, options: SPHOptions | None = None,
                 search: NeighbourSearch | None = None):
        check_mode(mode)
        self.mode = mode
        self.options = SPHOptions() if options is None else options
        if search is None:
            search = NeighbourSearch(support=self.options.support, skin=self.options.skin)
        elif search.support != self.options.support:
            raise ValueError("compute_rates: search.support differs from options.support")
        self.search = search
        self._args = self.options.kernel_args(mode)

    def __call__(self, particles: ParticleSet, ghosts: GhostSet | None = None,
                 par: PointParameters | None = None, forces: bool = True) -> Rates:
        """The rates (see :func:`compute_rates`). Collective when the list splits the pairs
        over ranks. Without ``forces`` the adjoint form skips its second pass: then
        ``dv_dt`` holds only the viscous and hoop terms, and the ghosts' forces and work
        only those of the viscosity (for an evaluation that needs D and W only)."""
        search, args = self.search, self._args
        g = no_ghosts() if ghosts is None else ghosts
        mat = par.table if par is not None else _NO_PARAMETERS
        if par is not None and mat.shape[1] != particles.n:
            raise ValueError(f"compute_rates: the parameter table has {mat.shape[1]} "
                             f"columns for {particles.n} particles")
        kin, stress, c = particles.kin, particles.stress, particles.c
        points = (kin, stress, c, mat, g.kin, g.stress, g.c, g.ids)
        # The pairs split over ranks: pass 1 here, its sums added over the ranks, then pass 2.
        passes = pair_sums if search.comm is not None else both_passes
        extra = () if search.comm is not None else (bool(forces),)
        out = passes(*points, search.pairs, search.reference, search.ghost_ids,
                     search.limits, search.planes, args, *extra)
        seconds, rebuilt = 0.0, False
        if not out[0]:  # the list is stale: extend or rebuild it, then sum
            t0 = time.perf_counter()
            rebuilt = search.update(particles.x, particles.h, self.mode, g.x, g.h, g.ids,
                                    particles.id)
            seconds = time.perf_counter() - t0
            out = passes(*points, search.pairs, search.reference, search.ghost_ids,
                         search.limits, search.planes, args, *extra)
        search.n_calls += 1
        pairs = search.pairs
        if search.comm is not None:
            _, acc, gs, fr, n_active = out
            acc, gs, n_active = _sum_over_ranks(search.comm, acc, gs, n_active)
            reactions = (fr, particles.n + pairs[2].shape[0], g.x.shape[0], pairs[3],
                         search.planes)
            results = finish(acc, gs, kin, stress, args, reactions)
            if args[6] == _ADJOINT and forces:
                F, work, fr2 = adjoint_pass(kin + stress + (c,), g.kin + g.stress + (g.c,),
                                            pairs, acc, search.planes, args)
                F, work = _sum_forces(search.comm, F, work)
                results = add_adjoint(results, (F, work, fr2), kin[3], reactions)
        else:
            _, results, n_active = out
        D, W, L, drho, dv, de, ev, bad, ghost_force = results
        nmr, ng = pairs[2].shape[0], g.x.shape[0]
        return Rates(D=D, W=W, L=L, drho_dt=drho, dv_dt=dv, de_dt=de, de_visc_dt=ev,
                     fallback=bad, ghost_force=ghost_force,
                     n_pairs=int(n_active), n_candidates=search.n_candidates,
                     n_mirrors=nmr + pairs[3].shape[0], n_ghosts=ng,
                     rebuilt=rebuilt, seconds_neighbours=seconds)


def compute_rates(particles: ParticleSet, mode: str, options: SPHOptions | None = None,
                  ghosts: GhostSet | None = None, search: NeighbourSearch | None = None,
                  par: PointParameters | None = None) -> Rates:
    """SPH rates of the real particles (ALGORITHM.md §3.2; the two passes of the module
    docstring). Collective when ``search`` splits the pairs over ranks.

    Momentum, ``options.momentum_form``: symmetric, dvᵢ/dt = Σⱼ m′ⱼ(σᵢ/ρᵢ² + σⱼ/ρⱼ² −
    Πᵢⱼ I)·∇ᵢWᵢⱼ; corrected, dvᵢ/dt = (∇·σ)ᵢ/ρᵢ − Σⱼ m′ⱼ Πᵢⱼ ∇ᵢWᵢⱼ with ∇σ from eq. (1) on
    σⱼ − σᵢ; axisymmetric both add a_r += (σ_rr − σ_θθ)/(ρr), a_z += σ_rz/(ρr), σ = −(p + q)I
    + s; adjoint, Fᵢ = Σⱼ (Vⱼ Tᵢ + Vᵢ Tⱼ)∇ᵢWᵢⱼ with T = wσA⁻ᵀ and the radial hoop force
    −wσ_θθ/r (:mod:`~fesph_fenicsx.sph.adjoint`: a second pass over the pairs).

    Args:
        particles: the real particles; their ``c`` gets the bulk sound speed.
        mode: "axisymmetric" or "plane_strain".
        options: :class:`SPHOptions` (defaults if None).
        ghosts: FE cells taking part in the sums (they receive nothing), or None; with
            several ranks each rank's own cells (their pairs are that rank's).
        search: the neighbour list, kept by the caller so that it is reused; a new one
            (a build) if None.
        par: the particles' material parameters (for the sound speed); without them the
            particles' ``c`` is used as it is.

    Raises:
        FloatingPointError: a point with a non-finite position (at a list build).
    """
    return RateEvaluation(mode, options, search)(particles, ghosts, par)


#: A parameter table of no point: the rates then take the particles' sound speeds as they are.
_NO_PARAMETERS = np.zeros((8, 0))


def _sum_forces(comm, F, work):
    """Collective. The adjoint pass's forces and ghost work of every rank added."""
    from mpi4py import MPI

    flat = np.concatenate([F.ravel(), work])
    comm.Allreduce(MPI.IN_PLACE, flat, op=MPI.SUM)
    return flat[:F.size].reshape(F.shape), flat[F.size:]


def _sum_over_ranks(comm, acc, gs, n_active):
    """Collective. The particles' pair sums of every rank added (one Allreduce); the
    ghosts' reactions stay with the rank of the ghosts."""
    from mpi4py import MPI

    flat = np.concatenate([acc.ravel(), gs.ravel(), [float(n_active)]])
    comm.Allreduce(MPI.IN_PLACE, flat, op=MPI.SUM)
    return (flat[:acc.size].reshape(acc.shape),
            flat[acc.size:acc.size + gs.size].reshape(gs.shape), round(flat[-1]))
