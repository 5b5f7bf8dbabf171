"""The adjoint momentum form of the particles (``SPHOptions.momentum_form = "adjoint"``):
forces that are the exact adjoint of the corrected velocity gradient of eq. (1), in ring
variables (benchmarks/MEASUREMENTS.md, "Toward a conservative axisymmetric SPH").

With the ring volume w = m/ρ (plane strain: the area), the planar volume V = m/(2π r ρ)
(plane strain: w) and Lᵢ = Σⱼ Vⱼ (vⱼ − vᵢ) ⊗ Aᵢ⁻ᵀ∇ᵢWᵢⱼ of eq. (1), the particles' stress
power is Σᵢ wᵢ σᵢ : Lᵢ, plus wᵢ σ_θθ v_r/r in axisymmetric mode (D_θθ = v_r/r, no axis
blend). The forces whose power is minus that for every velocity field are

    Fᵢ = Σⱼ (Vⱼ Tᵢ + Vᵢ Tⱼ) ∇ᵢWᵢⱼ,  T = w σ A⁻ᵀ,  and radially −wᵢ σ_θθ,ᵢ / rᵢ,

the form of Bonet & Lok (1999) in ring variables. A pair's forces are equal and opposite
(∇ᵢWᵢⱼ = −∇ⱼWⱼᵢ), so linear momentum is conserved to round-off whatever rᵢ and rⱼ, and
with the energy σ:D/ρ of the constitutive update the semi-discrete equations conserve the
total energy. A mirror enters with its source's T reflected; the pairs of two images
cancel, so the symmetry planes do no work. A ghost (an FE cell) enters with A = I and takes
the reaction of its pairs; the particle takes the work of the ghost's term Vᵢ Tⱼ ∇W into
its internal energy, since the cell's own energy equation does not see it.

The first pass of :mod:`~fesph_fenicsx.sph.rates` gives A (and, in this form, Monaghan's
viscosity with ring masses and the mean area density η̄ = ½(ηᵢ + ηⱼ), η = m/V); this
module is the second pass over the same pairs, once every point's A⁻¹ is known.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .kernel import correction_inverse, grad_w
from .mirrors import image_flips


@kernel
def stress_tensors(pt, se, acc, n, mirrors, planes, cond_tol):  # pragma: no cover
    """T = w σ A⁻ᵀ, rows (T_rr, T_rz, T_zr, T_zz), of every extended point (``pt`` column
    12 is w, ``se`` the in-plane stress): a real particle's with A from its pair sums
    ``acc`` (the identity where A is singular), a ghost's with A = I, a mirror's its
    source's reflected (T_rz and T_zr change sign with one reflection)."""
    mr, mg = mirrors
    ne, nmr = pt.shape[0], mr.shape[0]
    ng = ne - n - nmr - mg.shape[0]
    T = np.empty((ne, 4))
    for k in range(ne):
        if n <= k < n + nmr or k >= n + nmr + ng:
            continue  # mirrors below
        inv = (1.0, 0.0, 0.0, 1.0)
        if k < n:
            inv = correction_inverse(acc[k, 0], acc[k, 1], acc[k, 2], acc[k, 3], cond_tol)[0]
        w, s_rr, s_zz, s_rz = pt[k, 12], se[k, 0], se[k, 1], se[k, 2]
        T[k, 0] = w * (s_rr * inv[0] + s_rz * inv[1])
        T[k, 1] = w * (s_rr * inv[2] + s_rz * inv[3])
        T[k, 2] = w * (s_rz * inv[0] + s_zz * inv[1])
        T[k, 3] = w * (s_rz * inv[2] + s_zz * inv[3])
    for part in range(2):
        rows, first, src0 = (mr, n, 0) if part == 0 else (mg, n + nmr + ng, n + nmr)
        for j in range(rows.shape[0]):
            k, s = first + j, src0 + rows[j, 0]
            f0, f1 = image_flips(rows[j], planes)
            sign = -1.0 if f0 != f1 else 1.0
            T[k, 0], T[k, 1], T[k, 2], T[k, 3] = T[s, 0], sign * T[s, 1], sign * T[s, 2], \
                T[s, 3]
    return T


@kernel
def force_loop(pairs, n, pt, T, first_ghost, kappa):  # pragma: no cover
    """The pair forces Fᵢⱼ = (Vⱼ Tᵢ + Vᵢ Tⱼ) ∇ᵢWᵢⱼ over the candidate ``pairs`` (pi, pj):
    (F of the real particles (n, 2), N; the work of the ghosts' terms on them (n), W; the
    reactions on the extended points (ne, 2), N, of which the ghosts' are used)."""
    pi, pj = pairs
    F = np.zeros((n, 2))
    work = np.zeros(n)
    fr = np.zeros((pt.shape[0], 2))
    for k in range(pi.shape[0]):
        a, b = pi[k], pj[k]
        x0, x1 = pt[a, 0] - pt[b, 0], pt[a, 1] - pt[b, 1]
        hk = 0.5 * (pt[a, 2] + pt[b, 2])
        r2 = x0 * x0 + x1 * x1
        if not r2 < (kappa * hk) ** 2 or r2 == 0.0:
            continue
        g0, g1 = grad_w(x0, x1, r2, hk, kappa)
        Va, Vb = pt[a, 3], pt[b, 3]
        gb0 = Va * (T[b, 0] * g0 + T[b, 1] * g1)  # the partner's term Vₐ T_b ∇W
        gb1 = Va * (T[b, 2] * g0 + T[b, 3] * g1)
        f0 = Vb * (T[a, 0] * g0 + T[a, 1] * g1) + gb0
        f1 = Vb * (T[a, 2] * g0 + T[a, 3] * g1) + gb1
        F[a, 0] += f0
        F[a, 1] += f1
        if b < n:
            F[b, 0] -= f0
            F[b, 1] -= f1
        elif b >= first_ghost:
            fr[b, 0] -= f0
            fr[b, 1] -= f1
            work[a] -= (pt[a, 7] - pt[b, 7]) * gb0 + (pt[a, 8] - pt[b, 8]) * gb1
    return F, work, fr
