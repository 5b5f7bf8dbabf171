"""The Lagrangian FE solid on DOLFINx: P1 triangles, one-point quadrature, lumped mass.

DOLFINx holds the mesh and its partition, assembles the internal-force vector from a
compiled UFL form on the current geometry every step and exchanges ghost values. Per-cell
state lives in NumPy arrays (struct of arrays) that a particle set can take over cell by
cell (ALGORITHM.md §3.1, §4); the cells' step is one compiled kernel
(:func:`fesph_fenicsx.fe.kernels.cell_update`).
"""

from __future__ import annotations

import math

import dolfinx.fem
import numpy as np
import numpy.typing as npt
import ufl
from mpi4py import MPI

from .. import _dolfinx
from ..constitutive import PointState
from ..materials import Material, PointParameters
from ..scene import BC_KINDS, Scene
from . import kernels

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class FESolid:
    """The FE part of a scene.

    Node arrays are indexed by the (block) dof of the P1 vector space, owned nodes first;
    cell arrays by the rank's owned cells. Every method that communicates says "Collective".

    Attributes:
        x, v: node positions (m) and velocities (m/s), (n_nodes, 2); written in place.
        mass, inv_mass: lumped nodal mass (kg; axisymmetric: ring mass) and its inverse (0
            for a node outside the FE system), (n_nodes,). node_active: mass > 0.
        fixed: (n_nodes, 2) the velocity components held at zero (BCs, the axis).
        state: :class:`~fesph_fenicsx.constitutive.PointState` of the cells (one quadrature
            point each). par: their :class:`~fesph_fenicsx.materials.PointParameters`.
        active: cell still in the FE system. failed: cell eroded (method ``fe``).
        cells: (n_cells, 3) node indices; orientation: sign of each cell's initial area.
        area0, volume0, cell_mass: initial area (m²), volume (m³ ring, or m² per unit
            thickness) and the fixed cell mass (kg); node_share: (n_cells, 3) each node's
            lumped share of its cell's mass, kg.
        body, material_index: body and material index of each cell; body_tags: the scene's
            body tags in body-index order; node_body: the body of each local node (−1 for
            a node of no local cell; bodies that meet share no nodes).
        global_node, input_node, input_cell: DOLFINx's global node numbers and the node's and
            cell's index in the input mesh (the same on any number of ranks).
    """

    def __init__(self, scene: Scene, materials: list[Material]):
        self.scene = scene
        msh = scene.msh
        self.msh = msh
        self.comm = msh.comm
        self.axisymmetric = scene.mode == "axisymmetric"
        self.n_cells = msh.topology.index_map(msh.topology.dim).size_local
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
        self.global_node = np.asarray(
            imap.local_to_global(np.arange(self.n_nodes, dtype=np.int32)), dtype=np.int64)
        self.input_node = _dolfinx.input_node_index(msh)[self.geo_of_node]
        self.input_cell = _dolfinx.input_cell_index(msh, self.n_cells)
        self.sdof = np.ascontiguousarray(_dolfinx.cell_dofs(self.S)[: self.n_cells, 0],
                                         dtype=np.int64)

        body_tag = scene.cell_body_tags()
        self.body_tags = sorted(scene.bodies)
        self.body = np.searchsorted(self.body_tags, body_tag).astype(np.int64)
        self.node_body = np.full(self.n_nodes, -1, dtype=np.int64)
        self.node_body[self.cells] = self.body[:, None]
        mat_of_tag = {t: materials.index(scene.bodies[t].material) for t in self.body_tags}
        self.material_index = np.array([mat_of_tag[t] for t in body_tag], dtype=np.int64)
        self.par = PointParameters.gather(materials, self.material_index)

        # Geometry and mass (Lagrangian: the cell mass is fixed at t = 0). The mesh's own
        # coordinate array, kept: DOLFINx makes a new wrapper at every msh.geometry.
        self._geometry_x = msh.geometry.x
        self._geometry_x[:] = scene.x0  # the scene as made (an earlier run moved the mesh)
        self.x = np.ascontiguousarray(self._geometry_x[self.geo_of_node, :2])
        p = self.x[self.cells]
        area2 = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                 - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
        self.orientation = np.sign(area2)
        self.area0 = 0.5 * np.abs(area2)
        self.volume0 = self.cell_volume(self.x)
        self.cell_mass = self.par.rho0 * self.volume0
        self.node_share = self._node_mass_shares(self.x)
        self.state = PointState.at_rest(self.par.rho0)
        self.active = np.ones(self.n_cells, dtype=bool)
        self.failed = np.zeros(self.n_cells, dtype=bool)

        self.v = np.zeros_like(self.x)
        for k, tag in enumerate(self.body_tags):
            nodes = np.unique(self.cells[self.body == k])
            self.v[nodes] = scene.bodies[tag].velocity_at(self.x[nodes])
        self._nodal_fn = dolfinx.fem.Function(self.V)  # scratch for nodal sums
        self._ones = np.ones((self.n_cells, 3))  # (the shares that count cells)
        self.mass = np.zeros(self.n_nodes)
        self.update_mass()
        self.fixed = self._constraint_mask(scene)
        self.fixed_flat = np.flatnonzero(self.fixed.ravel())  # into v.ravel()
        self.v[self.fixed] = 0.0
        self._make_force_form()

    def _make_force_form(self) -> None:
        """The internal force ∫σ:∇w dV as a compiled form of a DG0 stress (rr, zz, θθ, rz)
        with one-point (centroid) quadrature (ALGORITHM.md §3.1)."""
        self._sig = dolfinx.fem.Function(self.S)
        self._fint = dolfinx.fem.Function(self.V)
        w, sig = ufl.TestFunction(self.V), self._sig
        dxq = ufl.dx(metadata={"quadrature_degree": 1})
        if self.axisymmetric:
            r = ufl.SpatialCoordinate(self.msh)[0]
            integrand = (sig[0] * w[0].dx(0) * r + sig[1] * w[1].dx(1) * r + sig[2] * w[0]
                         + sig[3] * (w[0].dx(1) + w[1].dx(0)) * r)
            self._L = _dolfinx.form(2.0 * math.pi * integrand * dxq)
        else:
            integrand = (sig[0] * w[0].dx(0) + sig[1] * w[1].dx(1)
                         + sig[3] * (w[0].dx(1) + w[1].dx(0)))
            self._L = _dolfinx.form(integrand * dxq)
        self._force = _dolfinx.CellValuesForm(self._L, self._sig, self.sdof)
        self._cell_rows = np.arange(self.n_cells, dtype=np.int64)

    # -- geometry -------------------------------------------------------------------------
    @property
    def mesh(self) -> tuple:
        """(x, cells, orientation): the ``mesh`` argument of :mod:`~fesph_fenicsx.fe.kernels`."""
        return self.x, self.cells, self.orientation

    @property
    def masses(self) -> tuple:
        """(mass, inv_mass, node_active)."""
        return self.mass, self.inv_mass, self.node_active

    def _values(self, x: Array | None, which: int) -> Array:
        x = self.x if x is None else np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (self.n_nodes, 2):
            raise ValueError(f"FESolid: node positions must have shape ({self.n_nodes}, 2), "
                             f"got {x.shape}")
        return kernels.cell_values(x, self.cells, self.orientation, self.axisymmetric, which)

    def area(self, x: Array | None = None) -> Array:
        """Cell area in the reference orientation (negative if inverted), m²."""
        return self._values(x, 0)[:, 0]

    def cell_volume(self, x: Array | None = None) -> Array:
        """Cell volume: 2π r_c A in axisymmetric mode (a ring, m³), A otherwise (m²)."""
        return self._values(x, 1)[:, 1]

    def characteristic_lengths(self, x: Array | None = None) -> tuple[Array, Array]:
        """(smallest altitude 2A/longest edge, √A) per cell, m."""
        out = self._values(x, 2)
        return out[:, 2], out[:, 3]

    def centroid(self, x: Array | None = None) -> Array:
        """Cell centroids (the mean of the nodes), m."""
        return self.node_mean(self.x if x is None else x)

    def node_mean(self, field: Array, cells: npt.ArrayLike | None = None) -> Array:
        """Mean over each cell's three nodes of a nodal field (n_nodes, 2): of all cells, or
        of the cells ``cells`` (indices or a boolean mask)."""
        which = np.arange(self.n_cells) if cells is None else np.asarray(cells)
        if which.dtype == bool:
            which = np.flatnonzero(which)
        field = np.ascontiguousarray(field, dtype=np.float64)
        if field.shape != (self.n_nodes, 2):
            raise ValueError(f"FESolid.node_mean: the field must have shape "
                             f"({self.n_nodes}, 2), got {field.shape}")
        which = np.asarray(which, dtype=np.int64)
        if which.size and (which.min() < 0 or which.max() >= self.n_cells):
            raise IndexError(f"FESolid.node_mean: cell index out of 0..{self.n_cells - 1}")
        return kernels.node_means(field, self.cells, which)

    def velocity_gradient(self, x: Array, v: Array) -> tuple[Array, Array]:
        """Strain rate D and spin W at the centroids, (n_cells, 3, 3), 1/s
        (:func:`~fesph_fenicsx.fe.kernels.velocity_gradient`)."""
        D, W = np.empty((self.n_cells, 3, 3)), np.empty((self.n_cells, 3, 3))
        x, v = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, v))
        for k in range(self.n_cells):  # (tests and users only: the step has cell_update)
            kernels.velocity_gradient(x, v, self.cells, self.axisymmetric, k, D, W)
        return D, W

    def _node_mass_shares(self, x: Array) -> Array:
        """Row-sum lumped mass per cell and node, ρ₀∫φ_a dV (kg), shape (n_cells, 3).
        Axisymmetric: ρ₀ 2π A (2r_a + r_b + r_c)/12 (the row sum of the consistent ring mass);
        plane strain: ρ₀A/3."""
        if self.axisymmetric:
            r = x[self.cells][:, :, 0]
            w = (r + r.sum(axis=1, keepdims=True)) / 12.0
            return (self.par.rho0 * 2.0 * math.pi * self.area0)[:, None] * w
        return np.repeat((self.cell_mass / 3.0)[:, None], 3, axis=1)

    # -- the cells' step ------------------------------------------------------------------
    def update_cells(self, x_old: Array, dt: float, visc: tuple[float, float], erode: bool,
                     buffers: tuple) -> tuple[int, int, npt.NDArray[np.int64]]:
        """The cells' step from x_old to the current :attr:`x` with the current :attr:`v`
        (:func:`~fesph_fenicsx.fe.kernels.cell_update`, which names the results)."""
        st = self.state
        return kernels.cell_update(
            (x_old, self.x, self.v), (self.cells, self.orientation), self.axisymmetric,
            (self.active, self.failed, self.cell_mass, self.area0), st.arrays, st.history,
            self.par.table, float(dt), visc, bool(erode), buffers)

    def set_geometry(self) -> None:
        """Write the node positions into the DOLFINx mesh geometry (in place)."""
        kernels.set_geometry(self._geometry_x, self.geo_of_node, self.x)

    # -- mass, constraints, forces --------------------------------------------------------
    def _complete(self, local: Array) -> Array:
        """Collective. Per-node sums of this rank's cells (n_nodes,) completed with the other
        ranks' (ghost contributions added into their owners, the totals copied back to the
        ghosts); one rank has nothing to exchange."""
        if self.comm.size == 1:
            return local
        arr = self._nodal_fn.x.array.reshape(-1, 2)
        arr[:, 0], arr[:, 1] = local, 0.0
        _dolfinx.scatter_reverse_add(self._nodal_fn.x)  # ghost contributions -> owners
        _dolfinx.scatter_forward(self._nodal_fn.x)  # owners' totals -> ghosts
        return arr[:, 0].copy()

    def nodal_sum(self, per_cell_node: Array) -> Array:
        """Collective. Σ over the cells (of every rank) at each local node (owned and ghost)
        of a per-cell, per-node value (n_cells, 3)."""
        return self._complete(np.bincount(self.cells.ravel(), weights=per_cell_node.ravel(),
                                          minlength=self.n_nodes))

    def nodes_of(self, cells_mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """Collective. Nodes (owned and ghost) touched by a cell in the mask on any rank."""
        if np.asarray(cells_mask).dtype != np.bool_:
            raise ValueError(f"FESolid.nodes_of: 'cells_mask' must be a boolean mask of the "
                             f"cells, got dtype {np.asarray(cells_mask).dtype}")
        local = kernels.lumped_mass(self.cells, self._ones, np.ascontiguousarray(cells_mask),
                                    self.n_nodes)[0]
        return self._complete(local) > 0.5

    def update_mass(self) -> None:
        """Collective. Lumped nodal mass from the active cells' shares, summed over the ranks;
        a node with no active cell here whose sum is round-off (< 1e-12 of the largest) is
        massless, and a massless node is outside the FE system (1/m = 0)."""
        local, count = kernels.lumped_mass(self.cells, self.node_share, self.active,
                                           self.n_nodes)
        self.mass, self.node_active, self.inv_mass = kernels.mass_state(self._complete(local),
                                                                        count)

    def _group_facets(self, scene: Scene) -> dict[int, IntArray]:
        """Facet tag -> this rank's facets of that boundary group, as rows of their two
        nodes."""
        fv = _dolfinx.facet_vertices(self.msh)
        cv = _dolfinx.cell_vertices(self.msh)
        vert_to_node = np.full(cv.max() + 1 if cv.size else 0, -1, dtype=np.int64)
        vert_to_node[cv.ravel()] = _dolfinx.cell_dofs(self.V).ravel()
        return {tag: vert_to_node[fv[scene.facet_tags.indices[
            scene.facet_tags.values == tag]]].reshape(-1, 2) for tag in scene.boundaries}

    def _constraint_mask(self, scene: Scene) -> npt.NDArray[np.bool_]:
        """(n_nodes, 2) mask of velocity components held at zero."""
        fixed = np.zeros((self.n_nodes, 2), dtype=bool)
        group_facets = self._group_facets(scene)
        for tag, kind in scene.boundaries.items():
            nodes = group_facets[tag].ravel()
            for comp, held in enumerate(BC_KINDS[kind]):
                if held:
                    fixed[nodes, comp] = True
        if self.axisymmetric:
            scale = max(float(np.abs(self.x).max(initial=0.0)), 1e-300)
            fixed[np.abs(self.x[:, 0]) <= 1e-10 * scale, 0] = True
        return fixed

    def symmetry_planes(self) -> Array:
        """Collective. The particles' symmetry planes of the scene's ``roller_x``,
        ``roller_y`` and ``axis`` facet groups, rows (k, c, s) of
        :mod:`~fesph_fenicsx.sph.mirrors`: each line x_k = c that facets of the group lie on
        (k the component held; a group may hold several, such as both sides of a strip),
        on the side s where the cells that hold those facets lie. The axis of an
        axisymmetric scene is always a plane, so an ``axis`` group there adds none.
        ``fixed`` groups hold FE nodes only.

        Raises:
            ValueError: a group with a facet that is not normal to x_k, named.
        """
        scene, comm = self.scene, self.comm
        tol = 1e-9 * comm.allreduce(float(np.abs(self.x).max(initial=0.0)), op=MPI.MAX)
        rows = []
        for tag, facets in sorted(self._group_facets(scene).items()):
            kind = scene.boundaries[tag]
            if kind not in ("roller_x", "roller_y", "axis") or (
                    kind == "axis" and self.axisymmetric):
                continue
            k = 1 if kind == "roller_y" else 0
            ends = self.x[facets, k]  # (facets, 2)
            bad = np.flatnonzero(np.abs(ends[:, 0] - ends[:, 1]) > tol)
            bad_at = comm.allgather(self.x[facets[bad[0]]].tolist() if bad.size else None)
            first = next((b for b in bad_at if b is not None), None)
            if first is not None:
                raise ValueError(
                    f"boundary group {tag} ({kind}) acts on the particles as symmetry planes "
                    f"x[{k}] = const, but its facet from {first[0]} to {first[1]} m is not "
                    f"normal to x[{k}] (a {kind} group for particles must lie on lines "
                    f"x[{k}] = const)")
            lines = np.unique(np.concatenate(comm.allgather(np.round(ends[:, 0] / tol))))
            for c in lines * tol:
                mine = np.isin(self.cells, facets[np.abs(ends[:, 0] - c) <= tol]).sum(axis=1) >= 2
                side = comm.allreduce(float((self.x[self.cells[mine]].mean(axis=1)[:, k]
                                             - c).sum()), op=MPI.SUM)
                rows.append((float(k), float(c), 1.0 if side >= 0.0 else -1.0))
        return np.array(rows, dtype=np.float64).reshape(-1, 3)

    def stress_for_forces(self) -> Array:
        """Cauchy stress with artificial viscosity of the active cells, columns (rr, zz, θθ,
        rz), Pa (zero for inactive cells)."""
        out = np.empty((self.n_cells, 4))
        st = self.state
        kernels.stress_columns(st.sdev, st.p, st.q, self.active,
                               np.arange(self.n_cells, dtype=np.int64), out)
        return out

    def internal_force(self, external: Array | None = None) -> Array:
        """Collective. f_int − f_ext with f_int = ∫σ:∇w dV on the current geometry (N),
        (n_nodes, 2). ``external``: local nodal forces (N) to subtract, e.g. the reaction of
        particles on ghost cells; each rank passes only its own cells' share. The mesh
        geometry must be current (:meth:`set_geometry`)."""
        st = self.state
        kernels.stress_columns(st.sdev, st.p, st.q, self.active, self._cell_rows,
                               self._force.cell_values)
        arr = self._fint.x.array
        arr[:] = 0.0
        self._force.assemble(arr)
        if external is not None:
            arr -= external.ravel()
        if self.comm.size > 1:  # (one rank has no ghost nodes to exchange)
            _dolfinx.scatter_reverse_add(self._fint.x)  # ghost contributions -> owners
            _dolfinx.scatter_forward(self._fint.x)  # complete force on ghosts for updates
        return arr.reshape(-1, 2).copy()

    # -- deactivation ---------------------------------------------------------------------
    def removed(self, cells: npt.ArrayLike) -> dict[str, float]:
        """What cells ``cells`` take out of the FE system: mass (kg), momentum (kg m/s, 2
        components) and kinetic energy (J) of their node shares at the nodes' velocities,
        and their internal energy (J)."""
        cells = np.asarray(cells, dtype=np.int64)
        share = self.node_share[cells]
        vn = self.v[self.cells[cells]]
        return {"mass": float(share.sum()),
                "momentum": (share[:, :, None] * vn).sum(axis=(0, 1)),
                "kinetic": float(0.5 * (share * (vn**2).sum(axis=2)).sum()),
                "internal": float((self.cell_mass[cells] * self.state.e[cells]).sum())}

    def deactivate(self, cells: npt.ArrayLike) -> dict[str, float]:
        """Take active cells out of the FE system (call :meth:`update_mass` after); each
        node loses that cell's share with its own velocity. Returns :meth:`removed`."""
        cells = np.asarray(cells, dtype=np.int64)
        cells = cells[self.active[cells]]
        out = self.removed(cells)
        self.active[cells] = False
        return out

    # -- reductions (rank-local) ----------------------------------------------------------
    def owned_nodes(self) -> slice:
        return slice(0, self.n_owned_nodes)

    def kinetic_energy(self, v: Array | None = None) -> float:
        """Kinetic energy of the owned nodes, J."""
        v = self.v if v is None else v
        o = self.owned_nodes()
        return float(0.5 * (self.mass[o] * (v[o] ** 2).sum(axis=1)).sum())

    def momentum(self) -> Array:
        """Linear momentum of the owned nodes, kg m/s."""
        o = self.owned_nodes()
        return (self.mass[o, None] * self.v[o]).sum(axis=0)

    def internal_energy(self) -> float:
        """Internal energy of the active cells, J."""
        return float((self.cell_mass * self.state.e * self.active).sum())

