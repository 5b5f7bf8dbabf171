"""Oracles of the SPH rates (fesph_fenicsx.sph.rates.compute_rates) against plain NumPy.

The NumPy statement of the rates (ALGORITHM.md §3.2, the package's former NumPy backend,
simplified) is independent of the package's neighbour list: it builds the extended point
set itself (real particles, their mirrors across the symmetry planes (r = 0 in axisymmetric
mode, and any others: every point on a plane's side is mirrored, and across each pair of
perpendicular planes, since a mirror farther than κh from every real particle pairs with
none), ghosts, mirrored ghosts), finds the active pairs |xᵢⱼ| < κ h_ij by brute force, sums the
pair terms with ``np.bincount`` and finishes with the corrected derivative of eq. (1), the
hoop terms and the axis blend.

Tolerance: the compiled pair loop adds the same terms in another order (per particle, in
its (i, j) order, against NumPy's pairwise bincount), so each sum of the k ≈ 25–40 pair
terms differs by at most ~k·eps of the sum of their magnitudes, which for these random
fields is within a factor ~10 of the largest entry of the result; the corrected gradient
multiplies by A⁻¹, near I in the block and within a factor ~2 at its free surface. Hence
RTOL = 2e-13 of the field's largest entry (≈ 900 eps ≈ 40 × 10 × 2 eps; the measured
differences are 1–3 eps); booleans and pair counts are exact.

Pure rank-local NumPy work except :func:`test_rates_split_over_ranks_match_numpy`, whose
neighbour list splits the pairs over the ranks (collective); every test runs on every rank.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx.materials import STEEL, PointParameters
from fesph_fenicsx.sph import GhostSet, NeighbourSearch, ParticleSet, SPHOptions, compute_rates
from fesph_fenicsx.sph.mirrors import plane_table

from . import oracle_numpy as ref

DX = 1.0e-3  # m, particle spacing of the test blocks
RHO0 = 7800.0  # kg/m³
SIGMA_2D = 10.0 / (7.0 * math.pi)  # normalisation of the 2D cubic B-spline, σ h² (1)
RTOL = 2e-13  # of each field's largest entry (module docstring)
FIELDS = ("D", "W", "L", "drho_dt", "dv_dt", "de_dt", "de_visc_dt")


# -- the NumPy reference ------------------------------------------------------------------
def w_shape(q):
    """Cubic B-spline without its normalisation, of q = r/h."""
    return np.where(q < 1.0, 1.0 - 1.5 * q * q + 0.75 * q**3,
                    np.where(q < 2.0, 0.25 * (2.0 - q) ** 3, 0.0))


def dw_shape(q):
    return np.where(q < 1.0, -3.0 * q + 2.25 * q * q,
                    np.where(q < 2.0, -0.75 * (2.0 - q) ** 2, 0.0))


def grad_w(dx, h):
    """∇ᵢWᵢⱼ at xᵢⱼ = dx (k, 2) for smoothing lengths h (k,), 1/m³ (0 at r = 0)."""
    r = np.hypot(dx[:, 0], dx[:, 1])
    f = np.where(r > 0.0, SIGMA_2D / h**3 * dw_shape(r / h) / np.where(r > 0.0, r, 1.0), 0.0)
    return dx * f[:, None]


def artificial_stress(s3, rho, eps):
    """Monaghan's R = −ε σ₊/ρ² of in-plane stresses (rr, zz, rz): the tensile principal
    stresses only, rotated back."""
    c, hd = 0.5 * (s3[:, 0] + s3[:, 1]), 0.5 * (s3[:, 0] - s3[:, 1])
    d = np.sqrt(hd * hd + s3[:, 2] ** 2)
    safe = np.where(d > 0.0, d, 1.0)
    cos2, sin2 = np.where(d > 0.0, hd / safe, 1.0), np.where(d > 0.0, s3[:, 2] / safe, 0.0)
    r1 = -eps * np.maximum(c + d, 0.0) / rho**2
    r2 = -eps * np.maximum(c - d, 0.0) / rho**2
    mean, half = 0.5 * (r1 + r2), 0.5 * (r1 - r2)
    return np.stack([mean + half * cos2, mean - half * cos2, half * sin2], axis=1)


def point_fields(x, v, h, m, rho, p, q, sdev, c, mode, r_min_factor) -> dict:
    """Per point: x, v, h, planar volume V (ring m/(2π max(r, f h) ρ)), ρ, c, the
    in-plane Cauchy stress (rr, zz, rz) with q, the (ring) mass m and volume w = m/ρ."""
    r = np.maximum(x[:, 0], r_min_factor * h)
    V = m / (2.0 * np.pi * r * rho) if mode == "axisymmetric" else m / rho
    ptot = p + q
    s3 = np.stack([sdev[:, 0, 0] - ptot, sdev[:, 1, 1] - ptot, sdev[:, 0, 1]], axis=1)
    return {"x": x, "v": v, "h": h, "V": V, "rho": rho, "c": c, "s3": s3, "m": m,
            "w": m / rho}


def images(f: dict, planes: np.ndarray) -> list:
    """The mirror images of the points of ``f`` across each plane (k, c, s) and each pair of
    perpendicular planes, of the points on the planes' side: [(fields, sources, flips)]
    where the coordinate and velocity component normal to a plane change sign, and σ_rz
    with each reflection."""
    sets = [(p,) for p in range(len(planes))]
    sets += [(p, q) for p in range(len(planes)) for q in range(p + 1, len(planes))
             if planes[p][0] != planes[q][0]]
    out = []
    for combo in sets:
        keep = np.ones(f["x"].shape[0], dtype=bool)
        img = {key: val.copy() for key, val in f.items()}
        flips = [False, False]
        for p in combo:
            k, c, side = int(planes[p][0]), planes[p][1], planes[p][2]
            keep &= side * (f["x"][:, k] - c) >= 0.0
            img["x"][:, k] = 2.0 * c - img["x"][:, k]
            img["v"][:, k] *= -1.0
            img["s3"][:, 2] *= -1.0
            flips[k] = not flips[k]
        out.append(({key: val[keep] for key, val in img.items()}, np.flatnonzero(keep),
                    flips))
    return out


def reflected(T, flips):
    """Tensors (k, 2, 2) reflected across the coordinates ``flips``: T_ab → s_a s_b T_ab."""
    s = np.array([-1.0 if f else 1.0 for f in flips])
    return T * s[None, :, None] * s[None, None, :]


def extended_set(ps: ParticleSet, g: GhostSet | None, mode: str, opt: SPHOptions,
                 planes=()):
    """(fields of [real, mirrored real, ghost, mirrored ghost], n real, index of the first
    ghost, number of ghosts, the images [(sources, flips)] of the real points, of the
    ghosts)."""
    table = plane_table(mode, planes)
    real = point_fields(ps.x, ps.v, ps.h, ps.m, ps.rho, ps.p, ps.q, ps.sdev, ps.c, mode,
                        opt.r_min_factor)
    real_images = images(real, table)
    parts = [real] + [f for f, _, _ in real_images]
    first_ghost = sum(f["x"].shape[0] for f in parts)
    ng, ghost_images = 0, []
    if g is not None:
        gf = point_fields(g.x, g.v, g.h, g.m, g.rho, g.p, g.q, g.sdev, g.c, mode,
                          opt.r_min_factor)
        parts.append(gf)
        ng = g.x.shape[0]
        for f, src, flips in images(gf, table):
            parts.append(f)
            ghost_images.append((src, flips))
    ext = {k: np.concatenate([f[k] for f in parts]) for k in real}
    return ext, ps.n, first_ghost, ng, ([(s, f) for _, s, f in real_images], ghost_images)


def brute_force_pairs(x, h, n, support):
    """All (i, j), i < j, i < n, with |xᵢ − xⱼ| < κ(hᵢ + hⱼ)/2: O(N²)."""
    d = x[:n, None, :] - x[None, :, :]
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2
    hij = 0.5 * (h[:n, None] + h[None, :])
    near = r2 < (support * hij) ** 2
    near &= np.arange(x.shape[0])[None, :] > np.arange(n)[:, None]
    return np.nonzero(near)


def pair_sums(e, n, first_ghost, with_ghosts, mass, opt):
    """The per-particle pair sums (np.bincount scatter) and the reactions on the points."""
    i, j = brute_force_pairs(e["x"], e["h"], n, opt.support)
    ne = e["x"].shape[0]
    dx = e["x"][i] - e["x"][j]
    hij = 0.5 * (e["h"][i] + e["h"][j])
    hk = 0.5 * opt.support * hij  # the kernel's h for support κ h_ij
    g = grad_w(dx, hk)
    idx = np.concatenate([i, j])

    def scatter(wi, wj):  # i gains wi, a real j gains wj
        return np.bincount(idx, weights=np.concatenate([wi, wj]), minlength=ne)[:n]

    V, mp = e["V"], e["rho"] * e["V"]  # planar volume and planar mass m′ = ρV
    rho_v = e["rho"]  # the density of the viscosity
    if opt.momentum_form == "adjoint":  # ring masses and η = m/V
        mp, rho_v = e["m"], e["m"] / e["V"]
    Vi, Vj, mi, mj = V[i], V[j], mp[i], mp[j]
    dv = e["v"][j] - e["v"][i]
    S = {"A": np.empty((n, 2, 2)), "Gv": np.empty((n, 2, 2)), "Gs": np.empty((n, 3, 2))}
    for a in range(2):
        for b in range(2):
            w = dx[:, a] * g[:, b]
            S["A"][:, a, b] = -scatter(Vj * w, Vi * w)
            w = dv[:, a] * g[:, b]
            S["Gv"][:, a, b] = scatter(Vj * w, Vi * w)
    ds = e["s3"][j] - e["s3"][i]
    for a in range(3):
        for b in range(2):
            w = ds[:, a] * g[:, b]
            S["Gs"][:, a, b] = scatter(Vj * w, Vi * w)
    # Monaghan's viscosity
    vij = -dv
    vx = (vij * dx).sum(axis=1)
    r2 = (dx * dx).sum(axis=1)
    mu = np.where(vx < 0.0, hij * vx / (r2 + opt.eps_visc * hij * hij), 0.0)
    Pi = ((-opt.alpha * 0.5 * (e["c"][i] + e["c"][j]) * mu + opt.beta * mu * mu)
          / (0.5 * (rho_v[i] + rho_v[j])))
    # T = σᵢ/ρᵢ² + σⱼ/ρⱼ² (+ Monaghan's artificial stress), in-plane
    rho2 = e["rho"] ** 2
    T = e["s3"][i] / rho2[i, None] + e["s3"][j] / rho2[j, None]
    if opt.artificial_stress > 0.0:
        art = artificial_stress(e["s3"], e["rho"], opt.artificial_stress)
        fn = (w_shape(np.sqrt(r2) / hk) / w_shape(opt.art_q0)) ** 4
        T = T + (art[i] + art[j]) * fn[:, None]
    Tg = np.stack([T[:, 0] * g[:, 0] + T[:, 2] * g[:, 1], T[:, 2] * g[:, 0] + T[:, 1] * g[:, 1]],
                  axis=1)
    if opt.momentum_form == "adjoint":  # the stress forces come from adjoint_forces
        Tg = np.zeros_like(Tg)
    S["Fs"] = np.stack([scatter(mj * Tg[:, a], -mi * Tg[:, a]) for a in range(2)], axis=1)
    S["Fv"] = np.stack([scatter(-mj * Pi * g[:, a], mi * Pi * g[:, a]) for a in range(2)],
                       axis=1)
    w_es = -0.5 * (vij * Tg).sum(axis=1)
    w_ev = 0.5 * Pi * (vij * g).sum(axis=1)
    S["es"], S["ev"] = scatter(mj * w_es, mi * w_es), scatter(mj * w_ev, mi * w_ev)
    Fr = np.zeros((ne, 2))
    if with_ghosts:  # a ghost's reaction; the particle takes the whole pair work
        far = j >= first_ghost
        f = mj[far, None] * (Tg[far] - Pi[far, None] * g[far]) * mass[i[far], None]
        for a in range(2):
            Fr[:, a] = -np.bincount(j[far], weights=f[:, a], minlength=ne)
        S["es"] = S["es"] + np.bincount(i[far], weights=(mj * w_es)[far], minlength=ne)[:n]
        S["ev"] = S["ev"] + np.bincount(i[far], weights=(mj * w_ev)[far], minlength=ne)[:n]
    return S, Fr, i.size


def adjoint_forces(e, n, first_ghost, ng, image_sets, A_inv, support):
    """The adjoint form's forces (module adjoint): T = w σ A⁻ᵀ per extended point (a
    mirror's its source's reflected, a ghost's with A = I), Fᵢ = Σⱼ (Vⱼ Tᵢ + Vᵢ Tⱼ) ∇ᵢWᵢⱼ
    over the brute-force pairs, the reactions on the ghosts, and the work of the ghosts'
    terms Vᵢ Tⱼ ∇W on the particles: (F (n, 2), reactions (ne, 2), work (n))."""
    s3, w = e["s3"], e["w"]
    sig = np.stack([np.stack([s3[:, 0], s3[:, 2]], 1), np.stack([s3[:, 2], s3[:, 1]], 1)], 1)
    inv = np.repeat(np.eye(2)[None], s3.shape[0], axis=0)
    inv[:n] = A_inv
    T = w[:, None, None] * np.einsum("kac,kbc->kab", sig, inv)
    real_images, ghost_images = image_sets
    at = n
    for group, base in ((real_images, 0), (ghost_images, first_ghost)):
        if base:
            at = first_ghost + ng
        for src, flips in group:
            T[at:at + src.size] = reflected(T[base + src], flips)
            at += src.size
    i, j = brute_force_pairs(e["x"], e["h"], n, support)
    dx = e["x"][i] - e["x"][j]
    g = grad_w(dx, 0.25 * support * (e["h"][i] + e["h"][j]))
    V = e["V"]
    partner = V[i, None] * np.einsum("kab,kb->ka", T[j], g)
    f = V[j, None] * np.einsum("kab,kb->ka", T[i], g) + partner
    ne = e["x"].shape[0]
    F = np.stack([np.bincount(i, weights=f[:, a], minlength=ne)
                  - np.bincount(j, weights=f[:, a], minlength=ne) for a in range(2)], axis=1)
    ghost = j >= first_ghost
    dvij = e["v"][i] - e["v"][j]
    work = -np.bincount(i[ghost], weights=(dvij * partner).sum(axis=1)[ghost], minlength=ne)
    Fr = np.zeros((ne, 2))
    Fr[first_ghost:] = F[first_ghost:]
    return F[:n], Fr, work[:n]


def correction_inverse(A, cond_tol):
    """A⁻¹ (n, 2, 2) of eq. (1), the identity where ‖A‖_F² ≤ 1e-16 or
    |det A| < cond_tol ½‖A‖_F²; and the mask of those fallbacks."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    fro2 = np.einsum("nij,nij->n", A, A)
    bad = ~((fro2 > 1.0e-16) & (np.abs(det) >= cond_tol * 0.5 * fro2))
    safe = np.where(bad, 1.0, det)
    inv = np.stack([np.stack([A[:, 1, 1], -A[:, 0, 1]], axis=1),
                    np.stack([-A[:, 1, 0], A[:, 0, 0]], axis=1)], axis=1) / safe[:, None, None]
    inv[bad] = np.eye(2)
    return inv, bad


def apply_correction(G, A_inv):
    """∂f/∂x^β = Σ_α G^α A⁻¹_αβ (eq. 1) for G (n, k, 2)."""
    return np.einsum("nka,nab->nkb", G, A_inv)


def reference_rates(ps: ParticleSet, g: GhostSet | None, mode: str, opt: SPHOptions,
                    planes=()) -> dict:
    """The rates of the real particles and the ghosts' forces, in NumPy, with the symmetry
    planes ``planes`` (rows (k, c, s)) besides the axis."""
    e, n, first_ghost, ng, image_sets = extended_set(ps, g, mode, opt, planes)
    ghost_images = image_sets[1]
    S, Fr, n_pairs = pair_sums(e, n, first_ghost, g is not None, ps.m, opt)
    axi, corrected = mode == "axisymmetric", opt.momentum_form == "corrected"
    adjoint = opt.momentum_form == "adjoint"
    x, v, h, rho = ps.x, ps.v, ps.h, ps.rho
    sig = ps.sdev.copy()
    for a in range(3):
        sig[:, a, a] -= ps.p + ps.q
    A_inv, bad = correction_inverse(S["A"], opt.cond_tol)
    L = apply_correction(S["Gv"], A_inv)
    D, W = np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
    D[:, :2, :2] = 0.5 * (L + L.transpose(0, 2, 1))
    W[:, :2, :2] = 0.5 * (L - L.transpose(0, 2, 1))
    r_eff = np.maximum(x[:, 0], opt.r_min_factor * h)
    if axi:
        D[:, 2, 2] = v[:, 0] / r_eff
        if opt.axis_blend > 0.0 and not adjoint:  # within axis_blend·h of the axis D_θθ → D_rr
            wgt = np.minimum(x[:, 0] / (opt.axis_blend * h), 1.0)
            D[:, 2, 2] = wgt * D[:, 2, 2] + (1.0 - wgt) * D[:, 0, 0]
    drho = -rho * np.trace(D, axis1=1, axis2=2)
    if corrected:
        gs = apply_correction(S["Gs"], A_inv)  # ∂(σ_rr, σ_zz, σ_rz)/∂(r, z)
        div = np.stack([gs[:, 0, 0] + gs[:, 2, 1], gs[:, 2, 0] + gs[:, 1, 1]], axis=1)
        dv = div / rho[:, None] + S["Fv"]
        de = np.einsum("nij,nij->n", sig, D) / rho + S["ev"]
    elif adjoint:
        F, Fr2, work = adjoint_forces(e, n, first_ghost, ng, image_sets, A_inv, opt.support)
        dv = S["Fv"] + F / ps.m[:, None]
        dv[:, 0] -= (sig[:, 2, 2] / (rho * r_eff) if axi else 0.0)
        S["ev"] = S["ev"] + work / ps.m
        de = np.einsum("nij,nij->n", sig, D) / rho + S["ev"]
        Fr = Fr + Fr2
    else:
        dv = S["Fs"] + S["Fv"]
        de = S["es"] + S["ev"]
    if axi and not adjoint:
        dv[:, 0] += (sig[:, 0, 0] - sig[:, 2, 2]) / (rho * r_eff)
        dv[:, 1] += sig[:, 0, 1] / (rho * r_eff)
        if not corrected:
            de = de + sig[:, 2, 2] * D[:, 2, 2] / rho
    ghost_force = Fr[first_ghost:first_ghost + ng].copy()
    at = first_ghost + ng
    for src, flips in ghost_images:  # a mirror's reaction folds back onto its ghost, reflected
        for a in range(2):
            np.add.at(ghost_force[:, a], src, (-1.0 if flips[a] else 1.0)
                      * Fr[at:at + src.size, a])
        at += src.size
    return {"D": D, "W": W, "L": L, "drho_dt": drho, "dv_dt": dv, "de_dt": de,
            "de_visc_dt": S["ev"], "fallback": bad, "ghost_force": ghost_force,
            "n_pairs": n_pairs}


# -- scenes -------------------------------------------------------------------------------
def make_block(mode: str, seed: int, nx: int = 12, ny: int = 10) -> ParticleSet:
    """A jittered nx × ny block of spacing DX from r = DX/2 (mirrors are needed), with h
    ±10 %, ρ ±2 %, random velocities (~50 m/s), deviators (~1e8 Pa), pressures of both
    signs (~1e9 Pa), q ≥ 0 and sound speeds; one particle close to the axis (r < f h: the
    planar volume and the hoop terms take r = f h) and one far from all (A = 0: the
    uncorrected sum)."""
    rng = np.random.default_rng(seed)
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * DX, (np.arange(ny) + 0.5) * DX, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel()], axis=1)
    x += rng.uniform(-0.25, 0.25, x.shape) * DX
    x[:, 0] = np.abs(x[:, 0])
    x[0, 0] = 0.02 * DX
    x[-1] = (40 * DX, 40 * DX)
    k = x.shape[0]
    rho = RHO0 * (1.0 + 0.02 * rng.uniform(-1.0, 1.0, k))
    m = rho * DX**2 * (2.0 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
    h = 1.4 * DX * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, k))
    s = rng.standard_normal((k, 3, 3)) * 1.0e8
    s = 0.5 * (s + s.transpose(0, 2, 1))
    s -= np.trace(s, axis1=1, axis2=2)[:, None, None] / 3.0 * np.eye(3)
    ps = ParticleSet()
    ps.append(m=m, rho=rho, rho0=RHO0, x=x, h=h, h0=h, v=rng.standard_normal((k, 2)) * 50.0,
              sdev=s, p=rng.standard_normal(k) * 1.0e9, q=np.abs(rng.standard_normal(k)) * 1e7,
              c=rng.uniform(3e3, 6e3, k))
    return ps


def split_block(ps: ParticleSet, cut: float = 5 * DX):
    """The particles below y = cut (and the far one) as real particles, the others as
    ghosts with ids their indices in the block."""
    real = (ps.x[:, 1] < cut) | (np.arange(ps.n) == ps.n - 1)
    r, gi = np.flatnonzero(real), np.flatnonzero(~real)
    sub = ParticleSet()
    sub.append(m=ps.m[r], rho=ps.rho[r], rho0=ps.rho0[r], x=ps.x[r], v=ps.v[r], h=ps.h[r],
               h0=ps.h0[r], sdev=ps.sdev[r], p=ps.p[r], q=ps.q[r], c=ps.c[r])
    ghosts = GhostSet.checked(x=ps.x[gi], v=ps.v[gi], m=ps.m[gi], rho=ps.rho[gi], h=ps.h[gi],
                              c=ps.c[gi], sdev=ps.sdev[gi], p=ps.p[gi], q=ps.q[gi], ids=gi)
    return sub, ghosts


def assert_rates_close(got, want: dict, ghost_rows=slice(None)) -> None:
    """Every field at RTOL of its largest entry; fallbacks and pair counts exact."""
    for name in (*FIELDS, "ghost_force"):
        a = getattr(got, name)
        b = want[name] if name != "ghost_force" else want[name][ghost_rows]
        assert a.shape == b.shape, name
        scale = float(np.abs(b).max(initial=0.0))
        np.testing.assert_allclose(a, b, rtol=0.0, atol=RTOL * scale, err_msg=name)
    np.testing.assert_array_equal(got.fallback, want["fallback"])
    assert got.n_pairs == want["n_pairs"]


@pytest.mark.parametrize(("form", "art"), [("symmetric", 0.0), ("symmetric", 0.3),
                                          ("corrected", 0.0), ("corrected", 0.3),
                                          ("adjoint", 0.0)])
@pytest.mark.parametrize("with_ghosts", [False, True], ids=["no-ghosts", "ghosts"])
def test_rates_match_numpy(mode, form, with_ghosts, art):
    """compute_rates (par=None: the particles' sound speeds as they are) against the NumPy
    rates for both geometry modes, the three momentum forms, with and without ghosts
    (mirrored ones too) and artificial stress (not in the adjoint form): D, W, L,
    continuity, momentum, energy, viscous heating and the ghosts' forces at RTOL of each
    field's largest entry; the fallbacks and the number of active pairs exactly."""
    ps = make_block(mode, seed=6)
    sub, ghosts = split_block(ps)
    if not with_ghosts:
        sub, ghosts = ps, None
    opt = SPHOptions(momentum_form=form, artificial_stress=art)
    c0 = sub.c.copy()
    got = compute_rates(sub, mode, opt, ghosts)
    np.testing.assert_array_equal(sub.c, c0)  # without par the sound speeds stay
    want = reference_rates(sub, ghosts, mode, opt)
    assert_rates_close(got, want)
    # The case exercises what it says.
    assert want["fallback"][-1] and want["fallback"].sum() == 1  # only the far particle
    assert got.n_ghosts == (0 if ghosts is None else len(ghosts))
    if mode == "axisymmetric":
        assert got.n_mirrors > 0
    if with_ghosts:
        assert np.abs(want["ghost_force"]).max() > 0.0
        if mode == "axisymmetric":  # some mirrored ghost pairs with a real particle
            e, n, first, ng, _ = extended_set(sub, ghosts, mode, opt)
            _, j = brute_force_pairs(e["x"], e["h"], n, opt.support)
            assert (j >= first + ng).any()


#: Symmetry planes for the block of :func:`make_block`: z = 0 below it (a roller_y group) and
#: r = 12 DX beside it, the block on its low side (a roller_x group); the far particle lies
#: past the second, so it has no image there.
BLOCK_PLANES = np.array([[1.0, 0.0, 1.0], [0.0, 12 * DX, -1.0]])


@pytest.mark.parametrize("form", ["symmetric", "corrected", "adjoint"])
def test_rates_with_symmetry_planes_match_numpy(mode, form):
    """With two symmetry planes besides the axis (BLOCK_PLANES: the block's particles near
    z = 0, near r = 12 DX, and at the corners have single and double images, the ghosts
    too), compute_rates equals the NumPy rates and ghost forces at RTOL."""
    ps = make_block(mode, seed=4)
    sub, ghosts = split_block(ps, cut=7 * DX)
    opt = SPHOptions(momentum_form=form)
    search = NeighbourSearch(support=opt.support, skin=opt.skin, planes=BLOCK_PLANES)
    got = compute_rates(sub, mode, opt, ghosts, search)
    assert_rates_close(got, reference_rates(sub, ghosts, mode, opt, BLOCK_PLANES))
    rows = np.concatenate([search.mirror_real, search.mirror_ghost])
    assert (rows[:, 2] >= 0).any()  # corner images (double reflections) are in the sums
    used = set(rows[:, 1].tolist()) | set(rows[:, 2].tolist())
    assert used >= set(range(len(search.planes)))  # every plane has images


def test_artificial_stress_acts_in_tension_only():
    """The artificial stress the oracle checks is not trivially zero: with it, the NumPy
    rates of a block in uniform tension differ from those without, and in uniform
    compression they are the same (R = 0); the compiled ones agree with them at RTOL."""
    mode = "plane_strain"
    ps = make_block(mode, seed=3)
    for p, acts in ((-1.0e9, True), (1.0e9, False)):
        ps.p = np.full(ps.n, p)
        ps.sdev = np.zeros((ps.n, 3, 3))
        off = reference_rates(ps, None, mode, SPHOptions())
        opt = SPHOptions(artificial_stress=0.3)
        on = reference_rates(ps, None, mode, opt)
        scale = np.abs(off["dv_dt"]).max()
        changed = np.abs(on["dv_dt"] - off["dv_dt"]).max() > 1e-3 * scale
        assert changed == acts, p
        np.testing.assert_allclose(compute_rates(ps, mode, opt).dv_dt, on["dv_dt"], rtol=0.0,
                                   atol=RTOL * np.abs(on["dv_dt"]).max())


def test_rates_with_parameters_compute_the_sound_speed(mode):
    """compute_rates with the particles' parameters (a column per particle) writes their
    bulk sound speed into ``c`` (against NumPy: c² at TOL of its two terms, or 0 where a
    tension clips it) and takes the rates with it (the NumPy rates of those c, at RTOL)."""
    ps = make_block(mode, seed=12)
    par = PointParameters.gather([STEEL], np.zeros(ps.n, dtype=np.int64))
    ps.c = np.full(ps.n, 1.0)  # stale values the call must replace
    ps.p[:4] = -1e12  # Pa: a tension that makes c_b² < 0
    got = compute_rates(ps, mode, SPHOptions(), par=par)
    cb = ref.bulk_sound_speed(ps.rho, ps.p, par)
    _, dp = ref.cold_pressure(1.0 - par.rho0 / ps.rho, par.rho0, par.c0, par.s, par.gamma0)
    c2_scale = (np.abs(dp) + np.abs(ps.p) * par.gamma0) * par.rho0 / ps.rho**2
    assert np.all(np.abs(ps.c**2 - cb**2) <= ref.TOL * c2_scale)
    assert (cb == 0.0).any() and (cb > 1e3).any()  # clipped in strong tension, and not
    assert_rates_close(got, reference_rates(ps, None, mode, SPHOptions()))


@pytest.mark.parametrize("form", ["symmetric", "corrected", "adjoint"])
def test_rates_split_over_ranks_match_numpy(mode, form, comm):
    """Collective. A neighbour list that splits the pairs over the ranks (NeighbourSearch
    with comm; each rank has its own ghosts, here every size-th one) gives the NumPy rates
    of all particles and ghosts on every rank, and each rank the forces of its own ghosts,
    at RTOL (the sums are added over the ranks: a different grouping, the same bound).
    Serially it is the whole list on one rank."""
    ps = make_block(mode, seed=9)
    sub, ghosts = split_block(ps)
    mine = np.arange(len(ghosts)) % comm.size == comm.rank
    own = GhostSet.checked(x=ghosts.x[mine], v=ghosts.v[mine], m=ghosts.m[mine],
                           rho=ghosts.rho[mine], h=ghosts.h[mine], c=ghosts.c[mine],
                           sdev=ghosts.sdev[mine], p=ghosts.p[mine], q=ghosts.q[mine],
                           ids=ghosts.ids[mine])
    opt = SPHOptions(momentum_form=form, artificial_stress=0.0 if form == "adjoint" else 0.3)
    search = NeighbourSearch(support=opt.support, skin=opt.skin, comm=comm)
    got = compute_rates(sub, mode, opt, own, search)
    pushed = comm.allreduce(float(np.abs(got.ghost_force).max(initial=0.0)), op=MPI.MAX)
    want = reference_rates(sub, ghosts, mode, opt)
    assert_rates_close(got, want, ghost_rows=mine)
    if comm.size > 1:
        full = NeighbourSearch(support=opt.support, skin=opt.skin)
        full.update(sub.x, sub.h, mode, ghosts.x, ghosts.h, ghosts.ids)
        assert 0 < search.n_candidates < full.n_candidates
    assert pushed > 0.0
