"""Cells into particles (paper §3.1, ALGORITHM.md §4), the sliding-surface test, and the
particles of a pure-SPH scene.

A converted cell hands its mass, volume (through ρ), stress, internal energy and plastic
strain to one particle at the mean of its nodes, moving with the mass-weighted mean of its
node velocities (the node shares it leaves behind, so linear momentum is conserved exactly);
the kinetic energy lost by that averaging goes into the particle's internal energy.
A cell converts when its ε̄ᵖ reaches its material's conversion strain and it lies on a
sliding surface (:class:`SlidingSurface`), the boundary of the remaining FE region that
touches another body, a wall or particles; as cells convert the surface moves inward.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from mpi4py import MPI

from ..checks import check_memory, warn_rank0
from ..contact.surface import sorted_unique
from ..contact.walls import wall_gap
from ..grid import any_within, points_in_cells
from ..jit import kernel
from ..sph.kernel import NU, eq2

#: A lattice whose spacings differ by more than this factor gets a warning.
LATTICE_ASPECT = 3.0

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: h₀ = H_FACTOR × (planar cell size) (ALGORITHM.md §3.2 [choice]: 1.2–1.5 × √(cell area)):
#: the top of that range, the one the 630-particle SPH Taylor run reaches rest with
#: (benchmarks/MEASUREMENTS.md).
H_FACTOR = 1.5


@kernel
def _cell_particles(cells, fe_nodes, shares, h_params, state, history):  # pragma: no cover
    """The gathers and sums of :func:`cell_particle_data`: ``fe_nodes`` = (vertices, x, v),
    ``shares`` = (node shares, A₀, ρ₀), ``h_params`` = (h_factor, ν of eq. 2), ``state`` =
    (ρ, e, p, s), ``history`` = (ε̄ᵖ, q)."""
    nodes, x, v = fe_nodes
    share, area0, rho0 = shares
    h_factor, nu = h_params
    rho, e, p, sdev = state
    eps_p = history[0]
    k = cells.shape[0]
    m_o, x_o, v_o, h0_o, h_o, e_o = np.empty(k), np.empty((k, 2)), np.empty((k, 2)), \
        np.empty(k), np.empty(k), np.empty(k)
    for i in range(k):
        c = cells[i]
        a, b, d = nodes[c, 0], nodes[c, 1], nodes[c, 2]
        sa, sb, sd = share[c, 0], share[c, 1], share[c, 2]
        mass = (sa + sb) + sd
        mx = (sa * v[a, 0] + sb * v[b, 0]) + sd * v[d, 0]
        my = (sa * v[a, 1] + sb * v[b, 1]) + sd * v[d, 1]
        ke2 = ((sa * (v[a, 0] * v[a, 0] + v[a, 1] * v[a, 1])
                + sb * (v[b, 0] * v[b, 0] + v[b, 1] * v[b, 1]))
               + sd * (v[d, 0] * v[d, 0] + v[d, 1] * v[d, 1]))
        m_o[i] = mass
        v_o[i, 0], v_o[i, 1] = mx / mass, my / mass
        for j in range(2):
            x_o[i, j] = ((x[a, j] + x[b, j]) + x[d, j]) / 3.0
        h0_o[i] = h_factor * np.sqrt(area0[c])
        h_o[i] = eq2(h0_o[i], rho0[c], rho[c], nu)
        e_o[i] = e[c] + (0.5 * ke2 - 0.5 * (mx * mx + my * my) / mass) / mass
    return m_o, x_o, v_o, (h0_o, h_o), e_o, rho[cells], p[cells], sdev[cells], eps_p[cells]


def cell_particle_data(fe, cells: npt.ArrayLike, h_factor: float = H_FACTOR) -> dict:
    """The particle data of local FE cells (arrays for ``ParticleSet.append``).

    Position: mean of the cell's node positions. Velocity: mean of the node velocities
    weighted by the cell's node mass shares (the momentum the cell takes from its nodes).
    The kinetic energy lost by that averaging, Σ_a ½ m_a |v_a|² − ½ m |v̄|² ≥ 0, is booked
    into the particle's specific internal energy (§4). h₀ = h_factor √A₀ at the reference
    density, h from eq. (2).
    """
    cells = np.asarray(cells, dtype=np.int64)
    if cells.size and (cells.min() < 0 or cells.max() >= fe.n_cells):
        raise IndexError(f"cell_particle_data: cells must be in 0..{fe.n_cells - 1}")
    st = fe.state
    m, x, v, (h0, h), e, rho, p, sdev, eps_p = _cell_particles(
        cells, (fe.cells, fe.x, fe.v), (fe.node_share, fe.area0, fe.par.rho0),
        (float(h_factor), NU[fe.scene.mode]), st.arrays, st.history)
    return {"m": m, "rho": rho, "rho0": fe.par.rho0[cells], "x": x, "v": v, "h": h, "h0": h0,
            "mat": fe.material_index[cells], "body": fe.body[cells], "sdev": sdev, "p": p,
            "q": np.zeros(cells.size), "e": e, "eps_p": eps_p, "source": fe.input_cell[cells]}


def allgather_particle_data(comm, data: dict) -> dict:
    """Collective. The particle data of all ranks (particles are replicated), ordered by
    ``source`` (the input-mesh cell) if given, so that the particles' order, and with it the
    order in which the slide lines correct them, does not depend on the partition."""
    parts = [data] if comm.size == 1 else comm.allgather(data)
    if len(parts) == 1:
        out = data
    else:
        out = {key: np.concatenate([np.atleast_1d(np.asarray(p[key])) if np.ndim(p[key])
                                    else np.full(np.shape(p["m"])[0], p[key]) for p in parts])
               for key in data}
    if "source" in out:
        order = np.argsort(out["source"], kind="stable")
        if not (order[1:] > order[:-1]).all():
            out = {key: val[order] if np.ndim(val) else val for key, val in out.items()}
    return out


@kernel
def conversion_candidates(active, eps_p, conversion_strain):  # pragma: no cover
    """The active cells at or past their conversion strain, ascending (a NaN strain is not)."""
    out = np.empty(active.shape[0], dtype=np.int64)
    k = 0
    for c in range(active.shape[0]):
        if active[c] and eps_p[c] >= conversion_strain[c]:
            out[k] = c
            k += 1
    return out[:k].copy()


@kernel
def on_sliding_surface(cand, mesh, flagged, walls, wall_tol, px, dist):  # pragma: no cover
    """Which of the cells ``cand`` have an edge (two nodes) on a sliding surface (paper
    §3.1): a node is on it when ``flagged`` (shared with a converted cell, or in contact with
    another body), within ``wall_tol`` (m) of a wall, or closer than ``dist`` (m) to a
    particle ``px``. ``mesh`` = (x, cells) of the FE nodes."""
    x, cells = mesh
    nodes = sorted_unique(cells[cand].ravel())
    on = np.zeros(x.shape[0], dtype=np.bool_)
    xq = np.empty((nodes.shape[0], 2))
    for i in range(nodes.shape[0]):
        nd = nodes[i]
        xq[i, 0], xq[i, 1] = x[nd, 0], x[nd, 1]
        on[nd] = flagged[nd] or wall_gap(x[nd, 0], x[nd, 1], walls) <= wall_tol
    near = any_within(xq, px, dist)
    for i in range(nodes.shape[0]):
        on[nodes[i]] |= near[i]
    out = np.zeros(cand.shape[0], dtype=np.bool_)
    for k in range(cand.shape[0]):
        out[k] = on[cells[cand[k], 0]] + on[cells[cand[k], 1]] + on[cells[cand[k], 2]] >= 2
    return out


class SlidingSurface:
    """The nodes that make a cell's edge part of a sliding surface (paper §3.1, Fig. 1).

    Attributes:
        converted: the cells converted so far (rank-local mask).
        converted_nodes: the nodes (owned and ghost) of a converted cell on any rank.
        contact_gids: global ids of the nodes in contact with another body this step (set
            by the slide lines between bodies).
        wall_tol: a node this close to a wall is on it, m (the same on every rank).
    """

    def __init__(self, fe, walls: tuple, wall_tol: float):
        self.fe = fe
        self.walls = walls
        self.converted = np.zeros(fe.n_cells, dtype=bool)
        self.converted_nodes = np.zeros(fe.n_nodes, dtype=bool)
        self.contact_gids = np.zeros(0, dtype=np.int64)
        self.wall_tol = float(wall_tol)

    def flagged(self) -> npt.NDArray[np.bool_]:
        """Nodes shared with a converted cell or in contact with another body."""
        if not self.contact_gids.size:
            return self.converted_nodes
        return self.converted_nodes | np.isin(self.fe.global_node, self.contact_gids)

    def cells_on_surface(self, cand: IntArray, px: Array, dist: float
                         ) -> npt.NDArray[np.bool_]:
        """Which of the active cells ``cand`` lie on the sliding surface, with the particles
        at ``px`` (m) counting within ``dist`` (m)."""
        fe = self.fe
        return on_sliding_surface(cand, (fe.x, fe.cells), self.flagged(), self.walls,
                                  self.wall_tol, np.ascontiguousarray(px), float(dist))

    def mark_converted(self, cells: IntArray) -> None:
        """Collective. Cells ``cells`` (local) have converted."""
        self.converted[cells] = True
        self.converted_nodes = self.fe.nodes_of(self.converted)


def lattice_particle_data(fe, body: int, counts: tuple[int, int],
                          h_factor: float = H_FACTOR) -> dict:
    """Collective. Particles of one body on a regular lattice of counts = (n_x, n_y) points
    over the body's bounding box, kept where they fall inside the body's cells; each gets the
    mass of its lattice cell (axisymmetric: the ring 2πr ΔxΔy ρ₀), the body's initial
    velocity and material, and h₀ = h_factor √(ΔxΔy).

    Raises:
        ValueError: if the lattice does not fit the body (the lattice points inside the body
            cover its area to worse than 25 %, or no point falls inside).
    """
    nx, ny = (int(c) for c in counts)
    if nx < 2 or ny < 2:
        raise ValueError(f"lattice: particle counts must be >= 2 in each direction (a kernel "
                         f"needs neighbours), got {counts!r} for body {body}")
    comm = fe.comm
    check_memory(comm, nx * ny, f"Settings.lattice {counts!r} of body {body}")
    sel = fe.body == body
    tri = np.concatenate(comm.allgather(fe.x[fe.cells[sel]]))
    if tri.shape[0] == 0:
        raise ValueError(f"lattice: body {body} has no cells")
    lo, hi = tri.reshape(-1, 2).min(axis=0), tri.reshape(-1, 2).max(axis=0)
    dx, dy = (hi[0] - lo[0]) / nx, (hi[1] - lo[1]) / ny
    if max(dx / dy, dy / dx) > LATTICE_ASPECT:
        warn_rank0(comm, f"Settings.lattice {counts!r} of body {body}: the spacings "
                         f"{dx:.3g} x {dy:.3g} m are {max(dx / dy, dy / dx):.3g} times apart "
                         f"(the body is {hi[0] - lo[0]:.3g} x {hi[1] - lo[1]:.3g} m); a "
                         "kernel of h = h_factor sqrt(dx dy) then has too few neighbours one "
                         "way: choose counts in the body's proportions")
    gx = lo[0] + (np.arange(nx) + 0.5) * dx
    gy = lo[1] + (np.arange(ny) + 0.5) * dy
    pts = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    flat_cells = np.arange(3 * tri.shape[0], dtype=np.int64).reshape(-1, 3)
    pts = pts[points_in_cells(pts, np.ascontiguousarray(tri.reshape(-1, 2)), flat_cells,
                              np.zeros(0, dtype=np.bool_))]
    area_body = 0.5 * np.abs((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
                             - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    area_lat = pts.shape[0] * dx * dy
    if pts.shape[0] == 0 or abs(area_lat / area_body.sum() - 1) > 0.25:
        raise ValueError(
            f"lattice: {nx} x {ny} particles do not fit body {body}: {pts.shape[0]} points "
            f"fall inside, covering {area_lat:.4g} m^2 of the body's {area_body.sum():.4g} m^2")
    k = pts.shape[0]
    mat = comm.allreduce(int(fe.material_index[sel][0]) if sel.any() else -1, op=MPI.MAX)
    rho0 = comm.allreduce(float(fe.par.rho0[sel][0]) if sel.any() else 0.0, op=MPI.MAX)
    v0 = fe.scene.bodies[fe.body_tags[body]].velocity_at(pts)
    vol = dx * dy * (2.0 * math.pi * pts[:, 0] if fe.scene.mode == "axisymmetric" else 1.0)
    h0 = np.full(k, h_factor * math.sqrt(dx * dy))
    return {"m": rho0 * vol, "rho": np.full(k, rho0), "rho0": np.full(k, rho0), "x": pts,
            "v": v0, "h": h0.copy(), "h0": h0, "mat": mat,
            "body": body}


class Conversion:
    """The coupled method's conversion stage (module docstring): cells past the conversion
    strain on the sliding surface (anywhere with ``settings.convert_anywhere``) become
    particles, in input-mesh order (the particles' order, which the slide lines follow)."""

    def __init__(self, model, particle_stage_factory):
        self.model = model
        self.anywhere = bool(model.settings.convert_anywhere)
        self.h_factor = float(model.settings.h_factor)
        self._on_first = particle_stage_factory

    def __call__(self) -> None:
        """Collective. Convert this step's cells (most steps: none)."""
        model = self.model
        fe, P = model.fe, model.particles
        cells = conversion_candidates(fe.active, fe.state.eps_p, fe.par.conversion_strain)
        if not model.any_rank(cells.size):
            return
        if not self.anywhere:
            dist = 2.0 * model.particle_radius_max() if P.n else 0.0
            cells = cells[model.surface.cells_on_surface(cells, P.x, dist)]
            if not model.any_rank(cells.size):
                return
        cells = cells[np.argsort(fe.input_cell[cells], kind="stable")]
        data = cell_particle_data(fe, cells, self.h_factor)  # books the averaging loss
        fe.active[cells] = False
        model.surface.mark_converted(cells)
        first = P.n == 0
        P.append(**allgather_particle_data(model.comm, data))
        fe.update_mass()
        if (fe.mass < 0).any():
            node = int(np.flatnonzero(fe.mass < 0)[0])
            model.report(f"conversion left node {int(fe.global_node[node])} with negative "
                         f"mass {fe.mass[node]:.3g} kg")
        model.fe_on = model.any_rank(fe.active.any())
        model.boundary.changed()  # the FE surface moved inward
        model.conversions += 1
        if first:
            self._on_first()
