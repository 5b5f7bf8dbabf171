"""Compiled kernels of the FE solid: P1 triangles, one quadrature point (the centroid).

ALGORITHM.md §2–3.1, §6. Argument groups (:mod:`fesph_fenicsx.jit`): ``mesh = (x, cells,
orientation)`` (node positions (N, 2) m, vertices (n, 3), the sign of each cell's initial
area), ``cells_data = (active, failed, cell_mass, area0)``, the constitutive ``state`` and
``history`` and the parameter table ``mat`` of :mod:`fesph_fenicsx.constitutive`.
"""

from __future__ import annotations

import math

import numpy as np

from ..constitutive import bulk_viscosity, point_sound_speed, update_point
from ..contact.walls import wall_constraint
from ..jit import kernel
from ..materials import FAILURE_STRAIN, RHO0, G, S

_TWO_PI = 2.0 * math.pi
_NO_REACH = np.zeros(0)  # nodes reach the walls with their centres


@kernel
def area2(x, cells, k):  # pragma: no cover
    """Twice the signed area of cell k, (x₁ − x₀)(y₂ − y₀) − (x₂ − x₀)(y₁ − y₀), m²."""
    i, j, m = cells[k, 0], cells[k, 1], cells[k, 2]
    return ((x[j, 0] - x[i, 0]) * (x[m, 1] - x[i, 1])
            - (x[m, 0] - x[i, 0]) * (x[j, 1] - x[i, 1]))


@kernel
def cell_volume(x, cells, axisymmetric, k):  # pragma: no cover
    """Volume of cell k: 2π r_c |A| (a ring) in axisymmetric mode, |A| otherwise (m³, m²)."""
    a = 0.5 * abs(area2(x, cells, k))
    if axisymmetric:
        a *= _TWO_PI * (x[cells[k, 0], 0] + x[cells[k, 1], 0] + x[cells[k, 2], 0]) / 3.0
    return a


@kernel
def altitude(x, cells, k):  # pragma: no cover
    """Smallest altitude 2|A|/(longest edge) of cell k, m, and |A|, m²."""
    longest2 = 0.0
    for a in range(3):
        i, j = cells[k, a], cells[k, (a + 1) % 3]
        dx, dy = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1]
        longest2 = max(longest2, dx * dx + dy * dy)
    area = 0.5 * abs(area2(x, cells, k))
    return 2.0 * area / math.sqrt(longest2), area


@kernel
def cell_values(x, cells, orientation, axisymmetric, which):  # pragma: no cover
    """Per cell (n, 4): signed area in the reference orientation (negative if inverted, m²),
    volume (m³ ring, or m² per unit thickness), smallest altitude (m), √|A| (m). ``which``
    (one of 0..3) selects a column, −1 all (the other columns are then 0)."""
    n = cells.shape[0]
    out = np.zeros((n, 4))
    for k in range(n):
        if which in (-1, 0):
            out[k, 0] = 0.5 * orientation[k] * area2(x, cells, k)
        if which in (-1, 1):
            out[k, 1] = cell_volume(x, cells, axisymmetric, k)
        if which in (-1, 2, 3):
            alt, area = altitude(x, cells, k)
            out[k, 2], out[k, 3] = alt, math.sqrt(area)
    return out


@kernel
def node_means(field, cells, which):  # pragma: no cover
    """(f₀ + f₁ + f₂)/3 over the nodes of cells ``which`` of a nodal field (N, 2)."""
    out = np.empty((which.shape[0], 2))
    for i in range(which.shape[0]):
        a, b, c = cells[which[i], 0], cells[which[i], 1], cells[which[i], 2]
        for j in range(2):
            out[i, j] = (field[a, j] + field[b, j] + field[c, j]) / 3.0
    return out


@kernel(inline=True)
def velocity_gradient(x, v, cells, axisymmetric, k, D, W):  # pragma: no cover
    """Strain rate and spin of cell k into D[k], W[k] (3 × 3, 1/s): L = Σ_a v_a ⊗ ∇φ_a with
    ∇φ_a = (y_b − y_c, x_c − x_b)/(2A), D = sym L, W = skew L, and in axisymmetric mode
    D_θθ = v_r(centroid)/r_centroid."""
    i0, i1, i2 = cells[k, 0], cells[k, 1], cells[k, 2]
    xa, ya, xb, yb, xc, yc = x[i0, 0], x[i0, 1], x[i1, 0], x[i1, 1], x[i2, 0], x[i2, 1]
    a2 = (xb - xa) * (yc - ya) - (xc - xa) * (yb - ya)
    g00, g01 = (yb - yc) / a2, (xc - xb) / a2
    g10, g11 = (yc - ya) / a2, (xa - xc) / a2
    g20, g21 = (ya - yb) / a2, (xb - xa) / a2
    L00 = v[i0, 0] * g00 + v[i1, 0] * g10 + v[i2, 0] * g20
    L01 = v[i0, 0] * g01 + v[i1, 0] * g11 + v[i2, 0] * g21
    L10 = v[i0, 1] * g00 + v[i1, 1] * g10 + v[i2, 1] * g20
    L11 = v[i0, 1] * g01 + v[i1, 1] * g11 + v[i2, 1] * g21
    for a in range(3):
        for b in range(3):
            D[k, a, b] = W[k, a, b] = 0.0
    D[k, 0, 0], D[k, 1, 1] = L00, L11
    D[k, 0, 1] = D[k, 1, 0] = 0.5 * (L01 + L10)
    W[k, 0, 1], W[k, 1, 0] = 0.5 * (L01 - L10), 0.5 * (L10 - L01)
    if axisymmetric:
        D[k, 2, 2] = ((v[i0, 0] + v[i1, 0] + v[i2, 0]) / 3.0) / ((xa + xb + xc) / 3.0)


@kernel
def _kinematics(x_old, x, v, mesh_cells, axisymmetric, active, D, W, trD, area):  # pragma: no cover
    """D, W at the mid-step geometry ½(x_old + x), tr D, and the signed areas at x, of the
    active cells (the others get tr D = 0)."""
    cells, orientation = mesh_cells
    x_mid = np.empty_like(x)
    for i in range(x.shape[0]):
        x_mid[i, 0], x_mid[i, 1] = 0.5 * (x_old[i, 0] + x[i, 0]), 0.5 * (x_old[i, 1] + x[i, 1])
    for k in range(cells.shape[0]):
        if not active[k]:
            trD[k] = 0.0
            continue
        velocity_gradient(x_mid, v, cells, axisymmetric, k, D, W)
        trD[k] = D[k, 0, 0] + D[k, 1, 1] + D[k, 2, 2]
        area[k] = 0.5 * orientation[k] * area2(x, cells, k)


@kernel
def _density_viscosity(x, mesh_cells, axisymmetric, cells_data, rho, p, mat, trD, visc,
                       rho_new, q):  # pragma: no cover
    """ρⁿ⁺¹ = m/V(x) of the active cells and the bulk viscosity q of §2.3 with l = √|A| at x
    and the bulk sound speed of the state (``visc`` = (C_q, C_l)); inactive cells keep ρ."""
    cells = mesh_cells[0]
    active, cell_mass = cells_data[0], cells_data[2]
    for k in range(cells.shape[0]):
        q[k] = 0.0
        if not active[k]:
            rho_new[k] = rho[k]
            continue
        vol = cell_volume(x, cells, axisymmetric, k)
        rho_new[k] = cell_mass[k] / (vol if not vol < 1e-300 else 1e-300)
        if trD[k] < 0.0:
            length = math.sqrt(0.5 * abs(area2(x, cells, k)))
            cb = point_sound_speed(rho[k], p[k], mat, k)
            q[k] = bulk_viscosity(rho_new[k], length, trD[k], cb, visc[0], visc[1])


@kernel
def cell_update(nodes, mesh_cells, axisymmetric, cells_data, state, history, mat, dt, visc,
                erode, buffers):  # pragma: no cover
    """The FE cells' step (ALGORITHM.md §2, §6), in place on the cells' state.

    ``nodes`` = (x_old, x, v): positions at tⁿ and tⁿ⁺¹ and v^{n+½}. In order: strain rate
    and spin at the mid-step geometry; with ``erode``, failed cells about to invert (area
    ratio < 0.05) leave the FE system (``active`` cleared; the caller books them); density
    m/V and bulk viscosity; the constitutive update of the active cells (failed ones carry
    only hydrostatic compression); with ``erode``, cells past their failure strain fail.
    ``buffers`` = (D, W, tr D, area): scratch for the cells, tr D kept for the time step.

    Returns (first active inverted cell, first cell past the EOS limit, cells eroded now),
    −1 where there is none; past the EOS limit nothing of the state is written.
    """
    x_old, x, v = nodes
    active, failed, _, area0 = cells_data
    D, W, trD, area = buffers
    n = area0.shape[0]
    _kinematics(x_old, x, v, mesh_cells, axisymmetric, active, D, W, trD, area)
    gone = np.zeros(n, dtype=np.bool_)
    inverted = -1
    for k in range(n):
        if not active[k]:
            continue
        ratio = area[k] / area0[k]
        if erode and failed[k] and ratio < 0.05:
            gone[k], active[k], trD[k] = True, False, 0.0
        elif ratio <= 0.0 and inverted < 0:
            inverted = k
    rho, p = state[0], state[2]
    rho_new, q = np.empty(n), np.empty(n)
    _density_viscosity(x, mesh_cells, axisymmetric, cells_data, rho, p, mat, trD, visc,
                       rho_new, q)
    for k in range(n):
        if active[k] and (not rho_new[k] > 0.0
                          or not 1.0 - mat[S, k] * (1.0 - mat[RHO0, k] / rho_new[k]) > 0.0):
            return inverted, k, np.flatnonzero(gone)
    trial = np.empty((2, 3, 3))
    for k in range(n):
        if active[k]:
            update_point(state, history, mat, k, rho_new[k], (D, W), dt, q[k],
                         erode and failed[k], trial)
            if erode and history[0][k] >= mat[FAILURE_STRAIN, k]:
                failed[k] = True
    return inverted, -1, np.flatnonzero(gone)


@kernel
def stable_step(mesh, active, rho, p, mat, trD, visc, f):  # pragma: no cover
    """The cells' CFL limit before the Courant number, s (ALGORITHM.md §2.3, §3.1): min over
    the active cells of l/(Q + √(Q² + c_L²)), Q = C_l c_b + C_q² l max(−tr D, 0),
    c_L² = c_b² + 4G/(3ρ), l the smallest altitude; inf without an active cell, NaN if a
    cell gives NaN. Also whether the nodal forces ``f`` are all finite."""
    x, cells = mesh[0], mesh[1]
    Cq, Cl = visc
    best = math.inf
    for k in range(cells.shape[0]):
        if not active[k]:
            continue
        length = altitude(x, cells, k)[0]
        cb = point_sound_speed(rho[k], p[k], mat, k)
        cL2 = cb * cb + 4.0 * mat[G, k] / (3.0 * rho[k])
        comp = max(-trD[k], 0.0) if not math.isnan(trD[k]) else trD[k]
        Q = Cl * cb + Cq * Cq * length * comp
        dt = length / (Q + math.sqrt(Q * Q + cL2))
        if math.isnan(dt):
            best = dt
            break
        best = min(best, dt)
    for val in f.ravel():
        if not np.isfinite(val):
            return best, False
    return best, True


@kernel
def predict(nodes, f, masses, steps, fixed_flat, walls, gravity, n_owned):  # pragma: no cover
    """The FE nodes' predictor, in place: ``nodes`` = (x, v, x_old, v_old); xⁿ and v^{n−½}
    are kept in x_old, v_old; then v^{n+½} (:func:`predict_velocity`, with the body
    acceleration ``gravity``), the walls (:func:`~fesph_fenicsx.contact.walls.
    wall_constraint`) and x^{n+1} = xⁿ + Δt v^{n+½}. ``steps`` = (Δt, Δt̄). Returns what the
    owned nodes book, J: the walls' work as (push, friction) and the work against gravity,
    −Σ m g·(x^{n+1} − xⁿ)."""
    x, v, x_old, v_old = nodes
    dt, dt_avg = steps
    for i in range(x.shape[0]):  # (loops: a slice copy costs a microsecond more per call)
        x_old[i, 0], x_old[i, 1], v_old[i, 0], v_old[i, 1] = x[i, 0], x[i, 1], v[i, 0], v[i, 1]
    predict_velocity(v_old, f, masses, dt_avg, fixed_flat, v, gravity)
    pushed, rubbed = wall_constraint(x, v_old, v, masses[0], _NO_REACH, n_owned, dt, walls)
    lifted = 0.0
    for i in range(x.shape[0]):
        x[i, 0] += dt * v[i, 0]
        x[i, 1] += dt * v[i, 1]
        if i < n_owned:
            lifted -= masses[0][i] * dt * (gravity[0] * v[i, 0] + gravity[1] * v[i, 1])
    return pushed, rubbed, lifted


@kernel
def predict_velocity(v_old, f, masses, dt_avg, fixed_flat, v, gravity):  # pragma: no cover
    """v^{n+½} = v^{n−½} + Δt̄ (g − M⁻¹ f) into ``v``, ``masses`` = (mass, 1/mass, node
    active): zero for the held components and the nodes outside the FE system (they stay
    where they are, so the cells they leave never collapse)."""
    inv_mass, node_active = masses[1], masses[2]
    gx, gy = dt_avg * gravity[0], dt_avg * gravity[1]
    for i in range(v.shape[0]):
        w = dt_avg * inv_mass[i]
        if node_active[i]:
            v[i, 0] = v_old[i, 0] - w * f[i, 0] + gx
            v[i, 1] = v_old[i, 1] - w * f[i, 1] + gy
        else:
            v[i, 0] = v[i, 1] = 0.0
    flat = v.reshape(-1)
    for k in range(fixed_flat.shape[0]):
        flat[fixed_flat[k]] = 0.0


@kernel
def lumped_mass(cells, share, active, n_nodes):  # pragma: no cover
    """Per local node: the sum of the node shares of its active cells (kg) and the number
    of its active cells (this rank's cells only)."""
    mass = np.zeros(n_nodes)
    count = np.zeros(n_nodes, dtype=np.int64)
    for c in range(cells.shape[0]):
        if active[c]:
            for a in range(3):
                mass[cells[c, a]] += share[c, a]
                count[cells[c, a]] += 1
    return mass, count


@kernel
def mass_state(mass, count):  # pragma: no cover
    """(mass, node active, 1/m) from the summed nodal masses (kg), in place of ``mass``: a
    node with no active cell here (``count``) whose sum is round-off (< 1e-12 of the
    largest) is massless; a massless node has 1/m = 0 (outside the FE system)."""
    tol = 1e-300
    for a in range(mass.shape[0]):
        tol = max(tol, mass[a])
    tol *= 1e-12
    active = np.empty(mass.shape[0], dtype=np.bool_)
    inv = np.zeros(mass.shape[0])
    for a in range(mass.shape[0]):
        if count[a] == 0 and mass[a] < tol:
            mass[a] = 0.0
        active[a] = mass[a] > 0.0
        if active[a]:
            inv[a] = 1.0 / mass[a]
    return mass, active, inv


@kernel
def stress_columns(sdev, p, q, active, rows, out):  # pragma: no cover
    """out[rows[k]] = (σ_rr, σ_zz, σ_θθ, σ_rz) of cell k with q (Pa), zero for inactive cells:
    the stress the internal force is assembled from."""
    for k in range(sdev.shape[0]):
        a = 1.0 if active[k] else 0.0
        ptot = (p[k] + q[k]) * a
        r = rows[k]
        out[r, 0] = sdev[k, 0, 0] * a - ptot
        out[r, 1] = sdev[k, 1, 1] * a - ptot
        out[r, 2] = sdev[k, 2, 2] * a - ptot
        out[r, 3] = sdev[k, 0, 1] * a


@kernel
def set_geometry(gx, geo_of_node, x):  # pragma: no cover
    """gx[geo_of_node[k], :2] = x[k]: the node positions into the mesh geometry array."""
    for k in range(x.shape[0]):
        gx[geo_of_node[k], 0] = x[k, 0]
        gx[geo_of_node[k], 1] = x[k, 1]
