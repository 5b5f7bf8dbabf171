"""The Lagrangian FE solid on DOLFINx: P1 triangles, one-point quadrature, lumped mass.

DOLFINx holds the mesh and its partition, assembles the internal-force vector from a
compiled UFL form on the current geometry every step and exchanges ghost values. Per-cell
state lives in NumPy arrays (struct of arrays) that a particle set can take over cell by
cell (ALGORITHM.md §3.1, §4).
"""

from __future__ import annotations

import math

import dolfinx.fem
import numba
import numpy as np
import numpy.typing as npt
import ufl

from . import _dolfinx
from .constitutive import PointState, _update_kernel, bulk_sound_speed_point
from .materials import Material, PointParameters
from .scene import BC_KINDS, Scene

Array = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi


@numba.njit(cache=True, error_model="numpy")
def _area2(x, cells, k) -> float:
    """Twice the signed area of cell k, (x₁ − x₀)(y₂ − y₀) − (x₂ − x₀)(y₁ − y₀), m²."""
    i, j, m = cells[k, 0], cells[k, 1], cells[k, 2]
    return ((x[j, 0] - x[i, 0]) * (x[m, 1] - x[i, 1])
            - (x[m, 0] - x[i, 0]) * (x[j, 1] - x[i, 1]))


@numba.njit(cache=True, error_model="numpy")
def _node_mean_kernel(field, cells, which):
    """(f₀ + f₁ + f₂)/3 over the nodes of cells ``which`` of a (n, 2) nodal field, in NumPy's
    order of operations (so the same bits as the array expression)."""
    out = np.empty((which.shape[0], 2))
    for i in range(which.shape[0]):
        a, b, c = cells[which[i], 0], cells[which[i], 1], cells[which[i], 2]
        for j in range(2):
            out[i, j] = (field[a, j] + field[b, j] + field[c, j]) / 3.0
    return out


@numba.njit(cache=True, error_model="numpy")
def _area_kernel(x, cells, orientation):
    out = np.empty(cells.shape[0])
    for k in range(cells.shape[0]):
        out[k] = 0.5 * orientation[k] * _area2(x, cells, k)
    return out


@numba.njit(cache=True, error_model="numpy")
def _cell_volume(x, cells, axisymmetric, k) -> float:
    """Volume of cell k: 2π r_c |A| (a ring) in axisymmetric mode, |A| otherwise."""
    a = 0.5 * abs(_area2(x, cells, k))
    if axisymmetric:
        rc = (x[cells[k, 0], 0] + x[cells[k, 1], 0] + x[cells[k, 2], 0]) / 3.0
        a = _TWO_PI * rc * a
    return a


@numba.njit(cache=True, error_model="numpy")
def _volume_kernel(x, cells, axisymmetric):
    out = np.empty(cells.shape[0])
    for k in range(cells.shape[0]):
        out[k] = _cell_volume(x, cells, axisymmetric, k)
    return out


@numba.njit(cache=True, error_model="numpy")
def _abs_area(x, cells, orientation, k) -> float:
    """|A| of cell k in its reference orientation, m²."""
    return abs(0.5 * orientation[k] * _area2(x, cells, k))


@numba.njit(cache=True, error_model="numpy")
def _altitude(x, cells, orientation, k) -> tuple[float, float]:
    """Smallest altitude 2|A|/(longest edge) of cell k, m (and |A|, m²)."""
    longest2 = 0.0
    for a in range(3):
        i, j = cells[k, a], cells[k, (a + 1) % 3]
        dx = x[j, 0] - x[i, 0]
        dy = x[j, 1] - x[i, 1]
        longest2 = max(longest2, dx * dx + dy * dy)
    area = _abs_area(x, cells, orientation, k)
    return 2.0 * area / math.sqrt(longest2), area


@numba.njit(cache=True, error_model="numpy")
def _lengths_kernel(x, cells, orientation):
    n = cells.shape[0]
    l_alt = np.empty(n)
    l_sq = np.empty(n)
    for k in range(n):
        l_alt[k], area = _altitude(x, cells, orientation, k)
        l_sq[k] = math.sqrt(area)
    return l_alt, l_sq


@numba.njit(cache=True, error_model="numpy")
def _cell_gradient(xa, ya, xb, yb, xc, yc, v, i0, i1, i2, axisymmetric, D, W, k):
    """D and W of cell k (nodes i0, i1, i2 at (xa, ya), (xb, yb), (xc, yc)) into D[k], W[k]:
    L = Σ_a v_a ⊗ ∇φ_a, ∇φ_a = (y_b − y_c, x_c − x_b)/(2A), in scalars (all nine entries
    written)."""
    area2 = (xb - xa) * (yc - ya) - (xc - xa) * (yb - ya)
    g00 = (yb - yc) / area2
    g01 = (xc - xb) / area2
    g10 = (yc - ya) / area2
    g11 = (xa - xc) / area2
    g20 = (ya - yb) / area2
    g21 = (xb - xa) / area2
    L00 = v[i0, 0] * g00 + v[i1, 0] * g10 + v[i2, 0] * g20
    L01 = v[i0, 0] * g01 + v[i1, 0] * g11 + v[i2, 0] * g21
    L10 = v[i0, 1] * g00 + v[i1, 1] * g10 + v[i2, 1] * g20
    L11 = v[i0, 1] * g01 + v[i1, 1] * g11 + v[i2, 1] * g21
    D[k, 0, 0] = 0.5 * (L00 + L00)
    D[k, 0, 1] = 0.5 * (L01 + L10)
    D[k, 1, 0] = 0.5 * (L10 + L01)
    D[k, 1, 1] = 0.5 * (L11 + L11)
    W[k, 0, 0] = 0.5 * (L00 - L00)
    W[k, 0, 1] = 0.5 * (L01 - L10)
    W[k, 1, 0] = 0.5 * (L10 - L01)
    W[k, 1, 1] = 0.5 * (L11 - L11)
    for j in range(2):
        D[k, j, 2] = D[k, 2, j] = W[k, j, 2] = W[k, 2, j] = 0.0
    W[k, 2, 2] = 0.0
    D[k, 2, 2] = 0.0
    if axisymmetric:
        D[k, 2, 2] = ((v[i0, 0] + v[i1, 0] + v[i2, 0]) / 3.0) / ((xa + xb + xc) / 3.0)


@numba.njit(cache=True, error_model="numpy")
def _velocity_gradient_into(x, v, cells, axisymmetric, D, W):
    """D and W of every cell into (n, 3, 3) buffers (all nine entries written)."""
    for k in range(cells.shape[0]):
        i0, i1, i2 = cells[k, 0], cells[k, 1], cells[k, 2]
        _cell_gradient(x[i0, 0], x[i0, 1], x[i1, 0], x[i1, 1], x[i2, 0], x[i2, 1], v,
                       i0, i1, i2, axisymmetric, D, W, k)


@numba.njit(cache=True, error_model="numpy")
def _velocity_gradient_kernel(x, v, cells, axisymmetric):
    n = cells.shape[0]
    D = np.empty((n, 3, 3))
    W = np.empty((n, 3, 3))
    _velocity_gradient_into(x, v, cells, axisymmetric, D, W)
    return D, W


@numba.njit(cache=True, error_model="numpy")
def _stable_time_step_kernel(x, cells, orientation, active, rho, p, rho0, c0, s, gamma0, G,
                             trD, Cq, Cl) -> float:
    best = math.inf
    for k in range(cells.shape[0]):
        if not active[k]:
            continue
        l_alt = _altitude(x, cells, orientation, k)[0]
        cb = bulk_sound_speed_point(rho[k], p[k], rho0[k], c0[k], s[k], gamma0[k])
        cL2 = cb * cb + 4.0 * G[k] / (3.0 * rho[k])
        comp = -trD[k]
        if comp < 0.0:  # NaN passes through, as with np.maximum
            comp = 0.0
        Q = Cl * cb + Cq * Cq * l_alt * comp
        dt = l_alt / (Q + math.sqrt(Q * Q + cL2))
        if math.isnan(dt):
            return dt
        best = min(best, dt)
    return best


@numba.njit(cache=True, error_model="numpy")
def _mid_nodes(x_old, x_new):
    """½(x_old + x_new) per node (NumPy's operations)."""
    out = np.empty_like(x_new)
    for i in range(x_new.shape[0]):
        for c in range(2):
            out[i, c] = 0.5 * (x_old[i, c] + x_new[i, c])
    return out


@numba.njit(cache=True, error_model="numpy")
def _kinematics_into(x_old, x_new, v, cells, orientation, axisymmetric, D, W, trD, area, only):
    """D, W at the mid-step geometry, tr D, and the areas at x_new, into buffers; of the cells
    in the mask ``only`` (the others get tr D = 0 and keep D, W, area), or of all for a
    length-0 mask. (The cell loop is written out: a per-cell helper was not inlined and
    cost twice the pass.)"""
    x_mid = _mid_nodes(x_old, x_new)
    some = only.shape[0] > 0
    for k in range(cells.shape[0]):
        if some and not only[k]:
            trD[k] = 0.0
            continue
        i0, i1, i2 = cells[k, 0], cells[k, 1], cells[k, 2]
        _cell_gradient(x_mid[i0, 0], x_mid[i0, 1], x_mid[i1, 0], x_mid[i1, 1], x_mid[i2, 0],
                       x_mid[i2, 1], v, i0, i1, i2, axisymmetric, D, W, k)
        trD[k] = D[k, 0, 0] + D[k, 1, 1] + D[k, 2, 2]
        area[k] = 0.5 * orientation[k] * _area2(x_new, cells, k)


@numba.njit(cache=True, error_model="numpy")
def _kinematics_kernel(x_old, x_new, v, cells, orientation, axisymmetric):
    """D, W at the mid-step geometry, tr D, and the areas at x_new (see FESolid.kinematics)."""
    n = cells.shape[0]
    D = np.empty((n, 3, 3))
    W = np.empty((n, 3, 3))
    trD = np.empty(n)
    area = np.empty(n)
    _kinematics_into(x_old, x_new, v, cells, orientation, axisymmetric, D, W, trD, area,
                     _NO_MASK)
    return D, W, trD, area


@numba.njit(cache=True, error_model="numpy")
def _density_viscosity_into(x_new, cells, orientation, axisymmetric, active, cell_mass, rho,
                            p, rho0, c0, s, gamma0, trD, Cq, Cl, rho_new, q):
    """ρⁿ⁺¹ of the active cells (the others keep ρ) and the bulk viscosity q of §2.3 with
    l = √A at x_new and c_b of the state, into buffers."""
    for k in range(cells.shape[0]):
        if active[k]:
            _density_viscosity_cell(x_new, cells, orientation, axisymmetric, cell_mass, rho,
                                    p, rho0, c0, s, gamma0, trD, Cq, Cl, rho_new, q, k)
        else:
            rho_new[k] = rho[k]
            q[k] = 0.0
            if trD[k] < 0.0:
                _viscosity_cell(x_new, cells, orientation, rho, p, rho0, c0, s, gamma0, trD,
                                Cq, Cl, rho_new, q, k)


@numba.njit(cache=True, error_model="numpy")
def _viscosity_cell(x_new, cells, orientation, rho, p, rho0, c0, s, gamma0, trD, Cq, Cl,
                    rho_new, q, k):
    """q[k] of §2.3 in compression (tr D < 0), l = √A at x_new, c_b of the state."""
    lq = math.sqrt(_abs_area(x_new, cells, orientation, k))
    cb = bulk_sound_speed_point(rho[k], p[k], rho0[k], c0[k], s[k], gamma0[k])
    q[k] = rho_new[k] * lq * (Cq * Cq * lq * trD[k] * trD[k] - Cl * cb * trD[k])


@numba.njit(cache=True, error_model="numpy")
def _density_viscosity_cell(x_new, cells, orientation, axisymmetric, cell_mass, rho, p, rho0,
                            c0, s, gamma0, trD, Cq, Cl, rho_new, q, k):
    """ρⁿ⁺¹ = m/V(x_new) and q of the active cell k."""
    vol = _cell_volume(x_new, cells, axisymmetric, k)
    vk = vol if not vol < 1e-300 else 1e-300  # NaN passes, as with np.maximum
    rho_new[k] = cell_mass[k] / vk
    q[k] = 0.0
    if trD[k] < 0.0:
        _viscosity_cell(x_new, cells, orientation, rho, p, rho0, c0, s, gamma0, trD, Cq, Cl,
                        rho_new, q, k)


@numba.njit(cache=True, error_model="numpy")
def _density_viscosity_kernel(x_new, cells, orientation, axisymmetric, active, cell_mass, rho,
                              p, rho0, c0, s, gamma0, trD, Cq, Cl):
    """ρⁿ⁺¹ and q (see FESolid.density_and_viscosity)."""
    n = cells.shape[0]
    rho_new = np.empty(n)
    q = np.empty(n)
    _density_viscosity_into(x_new, cells, orientation, axisymmetric, active, cell_mass, rho,
                            p, rho0, c0, s, gamma0, trD, Cq, Cl, rho_new, q)
    return rho_new, q


@numba.njit(cache=True, error_model="numpy")
def _cell_update_kernel(x_old, x_new, v, cells, orientation, axisymmetric, active, cell_mass,
                        area0, rho, e, p, sdev, eps_p, q_state, rho0, c0, s, gamma0, G, Y0, dt,
                        Cq, Cl, no_failed, D, W, trD, area, rho_new, q) -> int:
    """The FE cells' step in one pass over the active cells: :func:`_kinematics_into`, the
    inverted-cell test, :func:`_density_viscosity_into` and the constitutive update
    (``_update_kernel``). Cells outside the FE system keep the state they left with (the
    separate stages update them too, which touches nothing but that dead state; tr D is 0
    there). Returns 0; 1 if an active cell has inverted (area ratio ≤ 0), 2 if a density is
    past the EOS limit: then the state is unchanged."""
    _kinematics_into(x_old, x_new, v, cells, orientation, axisymmetric, D, W, trD, area,
                     active)
    for k in range(cells.shape[0]):
        if active[k] and area[k] / area0[k] <= 0.0:
            return 1
    # (tr D = 0 outside the FE system, so those cells get ρ kept and q = 0)
    _density_viscosity_into(x_new, cells, orientation, axisymmetric, active, cell_mass, rho,
                            p, rho0, c0, s, gamma0, trD, Cq, Cl, rho_new, q)
    if _update_kernel(rho, e, p, sdev, eps_p, q_state, rho_new, D, W, dt, q, no_failed, active,
                      rho0, c0, s, gamma0, G, Y0) >= 0:
        return 2
    return 0


@numba.njit(cache=True, error_model="numpy")
def _stress_columns_kernel(sdev, p, q, active, sdof, out):
    """out[sdof[k]] = (σ_rr, σ_zz, σ_θθ, σ_rz) of cell k incl. q, zero for inactive cells
    (as :meth:`FESolid.stress_for_forces`)."""
    for k in range(sdev.shape[0]):
        a = 1.0 if active[k] else 0.0
        ptot = (p[k] + q[k]) * a
        r = sdof[k]
        out[r, 0] = sdev[k, 0, 0] * a - ptot
        out[r, 1] = sdev[k, 1, 1] * a - ptot
        out[r, 2] = sdev[k, 2, 2] * a - ptot
        out[r, 3] = sdev[k, 0, 1] * a


@numba.njit(cache=True)
def _set_geometry_kernel(gx, geo_of_node, x):
    """gx[geo_of_node[k], :2] = x[k] (the mesh geometry array, written in place)."""
    for k in range(x.shape[0]):
        gx[geo_of_node[k], 0] = x[k, 0]
        gx[geo_of_node[k], 1] = x[k, 1]


@numba.njit(cache=True)
def _predict_velocity_kernel(v_old, f, inv_mass, dt_avg, fixed_flat, node_active):
    """v^{n+½} = v^{n−½} − Δt̄ M⁻¹ f (the NumPy expression's operation order), held
    components and nodes outside the FE system set to 0 (see FESolid.predict_velocity)."""
    n = v_old.shape[0]
    v = np.empty((n, 2))
    for i in range(n):
        w = dt_avg * inv_mass[i]
        if node_active[i]:
            v[i, 0] = v_old[i, 0] - w * f[i, 0]
            v[i, 1] = v_old[i, 1] - w * f[i, 1]
        else:
            v[i, 0] = 0.0
            v[i, 1] = 0.0
    flat = v.reshape(-1)
    for k in range(fixed_flat.shape[0]):
        flat[fixed_flat[k]] = 0.0
    return v


_NO_FAILED = np.zeros(0, dtype=np.bool_)
_NO_MASK = _NO_FAILED  # a length-0 mask: all cells


def _f64(a) -> Array:
    return np.ascontiguousarray(a, dtype=np.float64)


class FESolid:
    """The FE part of a scene.

    Node arrays are indexed by the (block) dof of the P1 vector space, owned dofs first;
    cell arrays by the local owned cell. Every method that communicates says "Collective".

    Attributes:
        x, v: node positions (m) and velocities (m/s), (n_nodes, 2).
        mass: lumped nodal mass (kg; in axisymmetric mode the ring mass), (n_nodes,).
        state: PointState of the cells (one quadrature point each).
        par: PointParameters of the cells.
        active: cell still in the FE system.
        failed: cell eroded (method ``fe``): hydrostatic compression only.
    """

    def __init__(self, scene: Scene, materials: list[Material]):
        self.scene = scene
        msh = scene.msh
        self.msh = msh
        self.comm = msh.comm
        self.axisymmetric = scene.mode == "axisymmetric"
        tdim = msh.topology.dim
        self.n_cells = msh.topology.index_map(tdim).size_local
        self.V = _dolfinx.vector_p1_space(msh)
        self.S = _dolfinx.dg0_vector_space(msh, 4)
        imap = self.V.dofmap.index_map
        self.n_owned_nodes = imap.size_local
        self.n_nodes = imap.size_local + imap.num_ghosts
        all_dofs = _dolfinx.cell_dofs(self.V)
        all_geo = _dolfinx.geometry_dofs(msh)
        self.cells = np.ascontiguousarray(all_dofs[: self.n_cells], dtype=np.int64)
        self.geo_of_node = np.empty(self.n_nodes, dtype=np.int64)
        self.geo_of_node[all_dofs.ravel()] = all_geo.ravel()
        self.global_node = imap.local_to_global(np.arange(self.n_nodes, dtype=np.int32))
        # A node's index in the input mesh: an order that does not depend on the partition.
        self.input_node = _dolfinx.input_node_index(msh)[self.geo_of_node]
        self.input_cell = _dolfinx.input_cell_index(msh, self.n_cells)  # likewise for cells
        self.sdof = _dolfinx.cell_dofs(self.S)[: self.n_cells, 0].astype(np.int64)

        # Bodies and materials per cell.
        body_tag = scene.cell_body_tags()
        self.body_tags = sorted(scene.bodies)
        self.body = np.searchsorted(self.body_tags, body_tag)
        mat_of_tag = {t: materials.index(scene.bodies[t].material) for t in self.body_tags}
        self.material_index = np.array([mat_of_tag[t] for t in body_tag], dtype=np.int64)
        self.par = PointParameters.gather(materials, self.material_index)

        # Geometry and mass (Lagrangian: cell mass fixed at t = 0).
        # The mesh's coordinate array (a view: DOLFINx builds a new Python wrapper of the
        # geometry at every msh.geometry, which cost more than writing the positions).
        self._geometry_x = msh.geometry.x
        self.x = self._geometry_x[self.geo_of_node, :2].copy()
        area2 = self._signed_area2(self.x)
        self.orientation = np.sign(area2)
        self.area0 = 0.5 * np.abs(area2)
        self.volume0 = self.cell_volume(self.x)
        self.cell_mass = self.par.rho0 * self.volume0
        self.node_share = self._node_mass_shares(self.x)  # (n_cells, 3) kg
        self.state = PointState.at_rest(self.par.rho0)
        self.active = np.ones(self.n_cells, dtype=bool)
        self.failed = np.zeros(self.n_cells, dtype=bool)

        # Initial velocity per body (node velocity from any of its cells).
        self.v = np.zeros_like(self.x)
        for k, tag in enumerate(self.body_tags):
            cells_k = self.cells[self.body == k]
            self.v[cells_k.ravel()] = scene.bodies[tag].velocity
        self._nodal_fn = dolfinx.fem.Function(self.V)  # scratch for nodal sums
        self.mass = np.zeros(self.n_nodes)
        self.update_mass()
        self.fixed = self._constraint_mask(scene)
        self.fixed_flat = np.flatnonzero(self.fixed.ravel())  # into v.ravel()
        self.v[self.fixed] = 0.0

        # Internal force from a compiled UFL form, one-point (centroid) quadrature.
        self._sig = dolfinx.fem.Function(self.S)
        self._fint = dolfinx.fem.Function(self.V)
        self._sig_view = self._sig.x.array.reshape(-1, 4)
        w = ufl.TestFunction(self.V)
        sig = self._sig
        dxq = ufl.dx(metadata={"quadrature_degree": 1})
        if self.axisymmetric:
            r = ufl.SpatialCoordinate(msh)[0]
            integrand = (sig[0] * w[0].dx(0) * r + sig[1] * w[1].dx(1) * r + sig[2] * w[0]
                         + sig[3] * (w[0].dx(1) + w[1].dx(0)) * r)
            self._L = _dolfinx.form(2.0 * math.pi * integrand * dxq)
        else:
            integrand = (sig[0] * w[0].dx(0) + sig[1] * w[1].dx(1)
                         + sig[3] * (w[0].dx(1) + w[1].dx(0)))
            self._L = _dolfinx.form(integrand * dxq)
        self._fint_array = self._fint.x.array
        self._cell_rows = np.arange(self.n_cells, dtype=np.int64)
        n = self.n_cells  # update_cells' D, W, tr D, area, ρⁿ⁺¹, q
        self._cell_buffers = (np.empty((n, 3, 3)), np.empty((n, 3, 3)),
                              *(np.empty(n) for _ in range(4)))
        self._packed = _dolfinx.packed_cell_coefficients(self._L, self._sig, self.sdof)

    # -- geometry ----------------------------------------------------------------------
    def _signed_area2(self, x: Array) -> Array:
        p = x[self.cells]
        return ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))

    def area(self, x: Array | None = None) -> Array:
        """Cell area in the current orientation (negative if inverted), m²."""
        return _area_kernel(_f64(self.x if x is None else x), self.cells, self.orientation)

    def centroid(self, x: Array | None = None) -> Array:
        return self.node_mean(self.x if x is None else x)

    def node_mean(self, field: Array, cells: npt.ArrayLike | None = None) -> Array:
        """Mean over each cell's three nodes of a nodal field (k, 2), e.g. the centroid of
        x; all cells, or the cells ``cells`` (indices or a mask). Compiled for (n_nodes, 2)
        float fields and valid cells; anything else goes the NumPy way (and its errors)."""
        which = np.arange(self.n_cells) if cells is None else np.asarray(cells)
        if which.dtype == bool and which.shape == (self.n_cells,):
            which = np.flatnonzero(which)
        if (field.shape == (self.n_nodes, 2) and field.dtype == np.float64
                and which.ndim == 1 and which.dtype.kind in "iu"
                and (which.size == 0 or (which.min() >= -self.n_cells
                                         and which.max() < self.n_cells))):
            return _node_mean_kernel(field, self.cells, which.astype(np.int64))
        c = self.cells if cells is None else self.cells[cells]
        return (field[c[:, 0]] + field[c[:, 1]] + field[c[:, 2]]) / 3.0

    def cell_volume(self, x: Array) -> Array:
        """Cell volume: 2π r_c A in axisymmetric mode (ring), A per unit thickness otherwise."""
        return _volume_kernel(_f64(x), self.cells, self.axisymmetric)

    def _node_mass_shares(self, x: Array) -> Array:
        """Row-sum lumped mass per cell and node, ρ₀∫φ_a dV (kg), shape (n_cells, 3).

        Axisymmetric: ρ₀ 2π A (2r_a + r_b + r_c)/12 (the row sum of the consistent ring mass);
        plane strain: ρ₀A/3.
        """
        if self.axisymmetric:
            r = x[self.cells][:, :, 0]
            w = (r + r.sum(axis=1, keepdims=True)) / 12.0
            return (self.par.rho0 * 2.0 * math.pi * self.area0)[:, None] * w
        return np.repeat((self.cell_mass / 3.0)[:, None], 3, axis=1)

    def characteristic_lengths(self, x: Array | None = None) -> tuple[Array, Array]:
        """(smallest altitude 2A/longest edge, √A) per cell, m."""
        return _lengths_kernel(_f64(self.x if x is None else x), self.cells, self.orientation)

    def velocity_gradient(self, x: Array, v: Array) -> tuple[Array, Array]:
        """Strain rate D and spin W at the centroids, (n_cells, 3, 3), 1/s.

        L = Σ_a v_a ⊗ ∇φ_a with ∇φ_a = (y_b − y_c, x_c − x_b)/(2A) (a, b, c cyclic),
        D = sym L, W = skew L. In axisymmetric mode D_θθ = v_r(centroid)/r_centroid.
        """
        return _velocity_gradient_kernel(_f64(x), _f64(v), self.cells, self.axisymmetric)

    def kinematics(self, x_old: Array, x_new: Array, v: Array
                   ) -> tuple[Array, Array, Array, Array]:
        """One compiled pass: D and W at the mid-step geometry ½(x_old + x_new) (as
        :meth:`velocity_gradient`), tr D, and the cell areas at x_new (as :meth:`area`)."""
        self._check_nodal("x_old", x_old)
        self._check_nodal("x_new", x_new)
        self._check_nodal("v", v)
        return _kinematics_kernel(_f64(x_old), _f64(x_new), _f64(v), self.cells,
                                  self.orientation, self.axisymmetric)

    def _check_nodal(self, name: str, a) -> None:
        """A nodal field handed to a compiled pass must have one row per node (the kernels
        index it by node without bounds checks)."""
        if np.shape(a) != (self.n_nodes, 2):
            raise ValueError(f"FESolid: {name!r} must have shape ({self.n_nodes}, 2) (one row "
                             f"per node), got {np.shape(a)}")

    def density_and_viscosity(self, x_new: Array, trD: Array, Cq: float, Cl: float
                              ) -> tuple[Array, Array]:
        """One compiled pass: ρⁿ⁺¹ = m / V(x_new) of the active cells (the others keep ρ),
        and the bulk viscosity q (``constitutive.artificial_viscosity`` with l = √A at
        x_new and the bulk sound speed of the current state)."""
        st, par = self.state, self.par
        return _density_viscosity_kernel(
            _f64(x_new), self.cells, self.orientation, self.axisymmetric,
            np.ascontiguousarray(self.active), self.cell_mass, _f64(st.rho), _f64(st.p),
            par.rho0, par.c0, par.s, par.gamma0, _f64(trD),
            float(Cq), float(Cl))

    def update_cells(self, x_old: Array, dt: float, Cq: float, Cl: float) -> tuple[int, Array]:
        """The cells' step in one compiled call, for a run without erosion: what
        :meth:`kinematics` (x_new = :attr:`x`), the inverted-cell test,
        :meth:`density_and_viscosity` and ``constitutive.update`` do one after the other,
        without their arrays crossing into Python.

        Cells outside the FE system keep the state they left with (the separate stages
        update them too, to no effect on anything else).

        Returns (status, tr D): status 0 if the state was advanced; 1 if an active cell has
        inverted, 2 if a density is past the EOS limit, and then the state is unchanged (the
        caller takes the separate stages, which report it). tr D is a buffer that the next
        call overwrites.
        """
        self._check_nodal("x_old", x_old)
        D, W, trD, area, rho_new, q = self._cell_buffers
        st, par = self.state, self.par
        status = _cell_update_kernel(
            _f64(x_old), _f64(self.x), _f64(self.v), self.cells, self.orientation,
            self.axisymmetric, self.active, self.cell_mass, self.area0, st.rho, st.e, st.p,
            st.sdev, st.eps_p, st.q, par.rho0, par.c0, par.s, par.gamma0, par.G, par.Y0,
            float(dt), float(Cq), float(Cl), _NO_FAILED, D, W, trD, area, rho_new, q)
        return int(status), trD

    def stable_time_step(self, trD: Array, Cq: float, Cl: float) -> float:
        """Local CFL limit (s, before the Courant number) over the active cells (§2.3, §3.1).

        min l_alt/(Q + √(Q² + c_L²)), Q = C_l c_b + C_q² l_alt max(−tr D, 0),
        c_L² = c_b² + 4G/(3ρ), with l_alt the smallest altitude and c_b the bulk sound speed
        of the current state. inf if no cell is active; NaN if any active cell gives NaN.
        """
        st, par = self.state, self.par
        return float(_stable_time_step_kernel(
            _f64(self.x), self.cells, self.orientation, np.ascontiguousarray(self.active),
            _f64(st.rho), _f64(st.p), par.rho0, par.c0, par.s,
            par.gamma0, par.G, _f64(trD), float(Cq), float(Cl)))

    def predict_velocity(self, f: Array, dt_avg: float) -> Array:
        """v^{n+½} = v^{n−½} − Δt̄ M⁻¹ f with the held components at zero, and zero at the
        nodes that left the FE system (no active cell: they stay where they are, so the
        deactivated cells around them never collapse; a zero-area cell would give the
        assembly a singular Jacobian even with zero stress). A new array."""
        return _predict_velocity_kernel(_f64(self.v), _f64(f), self.inv_mass, float(dt_avg),
                                        self.fixed_flat, self.node_active)

    def set_geometry(self) -> None:
        """Write the node positions into the DOLFINx mesh geometry (in place)."""
        _set_geometry_kernel(self._geometry_x, self.geo_of_node, _f64(self.x))

    # -- mass, constraints, forces -------------------------------------------------------
    def nodal_sum(self, per_cell_node: Array) -> Array:
        """Collective. Σ over the cells (of every rank) at each local node (owned and ghost)
        of a per-cell, per-node value (n_cells, 3)."""
        arr = self._nodal_fn.x.array.reshape(-1, 2)
        arr[:, 0] = np.bincount(self.cells.ravel(), weights=per_cell_node.ravel(),
                                minlength=self.n_nodes)
        arr[:, 1] = 0.0
        _dolfinx.scatter_reverse_add(self._nodal_fn.x)  # ghost contributions -> owners
        _dolfinx.scatter_forward(self._nodal_fn.x)  # owners' totals -> ghosts
        return arr[:, 0].copy()

    def nodes_of(self, cells_mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """Collective. Nodes (owned and ghost) touched by a cell in the mask on any rank
        (one rank: the nodes of the cells, without the nodal sum)."""
        if np.asarray(cells_mask).dtype != np.bool_:
            raise ValueError(f"FESolid.nodes_of: 'cells_mask' must be a boolean mask of the "
                             f"cells, got dtype {np.asarray(cells_mask).dtype}")
        if self.comm.size == 1:
            out = np.zeros(self.n_nodes, dtype=bool)
            out[self.cells[cells_mask]] = True
            return out
        return self.nodal_sum(np.repeat(cells_mask.astype(float)[:, None], 3, axis=1)) > 0.5

    def update_mass(self) -> None:
        """Collective. Lumped nodal mass from the active cells' shares (one rank: in one
        compiled pass, :func:`_lumped_mass_kernel`, the same bits)."""
        if self.comm.size == 1 and self.node_share.dtype == np.float64:
            self.mass, self.node_active, self.inv_mass = _lumped_mass_kernel(
                self.cells, self.node_share, np.ascontiguousarray(self.active), self.n_nodes)
            return
        self.mass = self.nodal_sum(self.node_share * self.active[:, None])
        # Round-off left by removing shares is not mass: a node with no active cell is free.
        has_cell = np.bincount(self.cells[self.active].ravel(), minlength=self.n_nodes) > 0
        self.mass[~has_cell & (self.mass < 1e-12 * max(1e-300, self.mass.max(initial=0)))] = 0.0
        self.node_active = self.mass > 0.0
        # 1/m, and 0 for nodes outside the FE system (they are frozen).
        self.inv_mass = np.where(self.node_active, 1.0 / np.where(self.node_active, self.mass,
                                                                  1.0), 0.0)

    def _constraint_mask(self, scene: Scene) -> npt.NDArray[np.bool_]:
        """(n_nodes, 2) mask of velocity components held at zero."""
        fixed = np.zeros((self.n_nodes, 2), dtype=bool)
        fv = _dolfinx.facet_vertices(self.msh)
        vert_to_node = self._vertex_to_node()
        for tag, kind in scene.boundaries.items():
            facets = scene.facet_tags.indices[scene.facet_tags.values == tag]
            nodes = vert_to_node[fv[facets].ravel()]
            for comp, held in enumerate(BC_KINDS[kind]):
                if held:
                    fixed[nodes, comp] = True
        if self.axisymmetric:
            scale = max(float(np.abs(self.x).max(initial=0.0)), 1e-300)
            fixed[np.abs(self.x[:, 0]) <= 1e-10 * scale, 0] = True
        return fixed

    def _vertex_to_node(self) -> npt.NDArray[np.int64]:
        cv = _dolfinx.cell_vertices(self.msh)
        all_dofs = _dolfinx.cell_dofs(self.V)
        out = np.full(cv.max() + 1 if cv.size else 0, -1, dtype=np.int64)
        out[cv.ravel()] = all_dofs.ravel()
        return out

    def stress_for_forces(self) -> Array:
        """Cauchy stress incl. artificial viscosity of active cells, columns rr, zz, θθ, rz."""
        st = self.state
        ptot = (st.p + st.q) * self.active
        out = np.empty((self.n_cells, 4))
        out[:, 0] = st.sdev[:, 0, 0] * self.active - ptot
        out[:, 1] = st.sdev[:, 1, 1] * self.active - ptot
        out[:, 2] = st.sdev[:, 2, 2] * self.active - ptot
        out[:, 3] = st.sdev[:, 0, 1] * self.active
        return out

    def internal_force(self, external: Array | None = None) -> Array:
        """Collective. f_int − f_ext with f_int = ∫σ:∇w dV on the current geometry (N),
        (n_nodes, 2). ``external``: local nodal forces (N) to subtract, e.g. the reaction of
        particles on ghost cells; each rank passes only its own cells' share.

        The mesh geometry must be current (:meth:`set_geometry`).
        """
        st = self.state
        arr = self._fint_array
        arr[:] = 0.0
        if self._packed is not None:  # the stress goes straight into the packed rows
            constants, coeffs, rows = self._packed
            _stress_columns_kernel(st.sdev, st.p, st.q, self.active, self._cell_rows, rows)
            _dolfinx.assemble_vector_packed(arr, self._L, constants, coeffs)
        else:
            _stress_columns_kernel(st.sdev, st.p, st.q, self.active, self.sdof, self._sig_view)
            _dolfinx.assemble_vector_into(arr, self._L)
        if self.comm.size == 1:  # no ghost nodes to exchange
            return arr.reshape(-1, 2) - external if external is not None else (
                arr.reshape(-1, 2).copy())
        if external is not None:
            arr -= external.ravel()
        _dolfinx.scatter_reverse_add(self._fint.x)  # ghost contributions -> owners
        _dolfinx.scatter_forward(self._fint.x)  # complete force on ghosts for local updates
        return arr.reshape(-1, 2).copy()

    # -- deactivation ---------------------------------------------------------------------
    def deactivate(self, cells: npt.ArrayLike, report: bool = True) -> dict[str, float] | None:
        """Take cells out of the FE system (local cells; call :meth:`update_mass` after).

        Each node of a cell loses that cell's mass share with its own velocity. Returns
        what left the FE system with the cells: mass (kg), momentum (kg m/s, 2 components),
        kinetic energy carried by the nodal shares (J) and internal energy (J); None with
        ``report=False`` (a caller that books the cells itself, as a conversion does).
        """
        cells = np.asarray(cells, dtype=np.int64)
        if not report:
            self.active[cells] = False
            return None
        cells = cells[self.active[cells]]
        share = self.node_share[cells]
        vn = self.v[self.cells[cells]]
        out = {
            "mass": float(share.sum()),
            "momentum": (share[:, :, None] * vn).sum(axis=(0, 1)),
            "kinetic": float(0.5 * (share * (vn**2).sum(axis=2)).sum()),
            "internal": float((self.cell_mass[cells] * self.state.e[cells]).sum()),
        }
        self.active[cells] = False
        return out

    # -- reductions -----------------------------------------------------------------------
    def owned_nodes(self) -> slice:
        return slice(0, self.n_owned_nodes)

    def kinetic_energy(self, v: Array | None = None) -> float:
        """Local (owned nodes) kinetic energy, J."""
        v = self.v if v is None else v
        o = self.owned_nodes()
        return float(0.5 * (self.mass[o] * (v[o] ** 2).sum(axis=1)).sum())

    def momentum(self) -> Array:
        o = self.owned_nodes()
        return (self.mass[o, None] * self.v[o]).sum(axis=0)

    def internal_energy(self) -> float:
        return float((self.cell_mass * self.state.e * self.active).sum())


@numba.njit(cache=True, error_model="numpy")
def _lumped_mass_kernel(cells, share, active, n_nodes):  # pragma: no cover
    """One rank's :meth:`FESolid.update_mass` in one pass and with its bits: each node's
    mass is the sum of its cells' shares (an inactive cell's as + 0.0) in the order of
    ``cells.ravel()``, as ``np.bincount`` adds them; a node without an active cell whose
    sum is round-off (< 1e-12 of the largest) is massless; returns mass, mass > 0 and 1/m
    (0 where massless)."""
    mass = np.zeros(n_nodes)
    count = np.zeros(n_nodes, dtype=np.int64)
    for c in range(cells.shape[0]):
        on = 1.0 if active[c] else 0.0
        for a in range(3):
            nd = cells[c, a]
            mass[nd] += share[c, a] * on
            if active[c]:
                count[nd] += 1
    big = 0.0  # NumPy's max(initial=0): NaN if any is NaN
    for i in range(n_nodes):
        if np.isnan(mass[i]):
            big = np.nan
            break
        big = max(big, mass[i])
    tol = 1e-12 * (big if big > 1e-300 else 1e-300)  # Python's max(1e-300, big)
    node_active = np.empty(n_nodes, dtype=np.bool_)
    inv = np.empty(n_nodes)
    for i in range(n_nodes):
        if count[i] == 0 and mass[i] < tol:
            mass[i] = 0.0
        node_active[i] = mass[i] > 0.0
        inv[i] = 1.0 / mass[i] if node_active[i] else 0.0
    return mass, node_active, inv
