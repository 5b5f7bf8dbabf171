"""Cells into particles (paper §3.1, ALGORITHM.md §4) and the SPH discretisation of a scene.

A converted cell hands its mass, volume (through ρ), stress, internal energy and plastic
strain to one particle at the mean of its nodes, moving with the mass-weighted mean of its
node velocities (the node shares it leaves behind, so linear momentum is conserved exactly).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from .interface import sliding_surface_candidates
from .sph import smoothing_length

Array = npt.NDArray[np.float64]

#: h₀ = H_FACTOR × (planar cell size) (ALGORITHM.md §3.2 [choice]: 1.2–1.5 × √(cell area)).
#: 1.5, the top of that range: the 630-particle SPH Taylor run blows up near 29 µs with 1.3
#: and near 40 µs with 1.4, and runs to rest with 1.5 (benchmarks/MEASUREMENTS.md).
H_FACTOR = 1.5


def cell_particle_data(fe, cells: npt.ArrayLike, h_factor: float = H_FACTOR) -> dict:
    """The particle data of local FE cells (arrays for ``ParticleSet.append``).

    Position: mean of the cell's node positions. Velocity: mean of the node velocities
    weighted by the cell's node mass shares (exactly the momentum the cell takes from its
    nodes). The kinetic energy lost by that averaging, Σ_a ½ m_a |v_a|² − ½ m |v̄|² ≥ 0, is
    booked into the particle's specific internal energy (§4). h₀ = h_factor·√(A₀) at the
    reference density, h from eq. (2).

    The gathers and sums are one compiled pass (:func:`_cell_particle_kernel`, the bits of
    :func:`_cell_particle_data_numpy`); cells outside 0..n_cells − 1 (or fields of other
    types) go the NumPy way, with its errors.
    """
    cells = np.asarray(cells, dtype=np.int64)
    st, par = fe.state, fe.par
    if not (cells.ndim == 1 and (cells.size == 0 or (cells.min() >= 0
                                                     and cells.max() < fe.n_cells))
            and all(isinstance(a, np.ndarray) and a.dtype == np.float64
                    for a in (fe.node_share, fe.v, fe.x, fe.area0, st.rho, par.rho0, st.sdev,
                              st.p, st.e, st.eps_p))):
        return _cell_particle_data_numpy(fe, cells, h_factor)
    m, rho, rho0, x, v, h0, sdev, p, e, eps_p, mat, body, source = _cell_particle_kernel(
        cells, fe.cells, fe.node_share, fe.v, fe.x, fe.area0, float(h_factor), st.rho,
        par.rho0, st.sdev, st.p, st.e, st.eps_p, fe.material_index, fe.body, fe.input_cell)
    h = smoothing_length(h0, rho0, rho, fe.scene.mode)
    return {"m": m, "rho": rho, "rho0": rho0, "x": x, "v": v, "h": h, "h0": h0, "mat": mat,
            "body": body, "sdev": sdev, "p": p, "q": np.zeros(cells.size), "e": e,
            "eps_p": eps_p, "source": source}


def _cell_particle_data_numpy(fe, cells: npt.NDArray[np.int64],
                              h_factor: float = H_FACTOR) -> dict:
    """:func:`cell_particle_data` in NumPy: the reference of the compiled pass (and the path
    for arguments it does not take)."""
    nodes = fe.cells[cells]
    share = fe.node_share[cells]
    vn = fe.v[nodes]
    mass = share.sum(axis=1)
    mom = (share[:, :, None] * vn).sum(axis=1)
    lost = 0.5 * (share * (vn**2).sum(axis=2)).sum(axis=1) - 0.5 * (mom**2).sum(axis=1) / mass
    st = fe.state
    h0 = h_factor * np.sqrt(fe.area0[cells])
    h = smoothing_length(h0, fe.par.rho0[cells], st.rho[cells], fe.scene.mode)
    return {"m": mass, "rho": st.rho[cells].copy(), "rho0": fe.par.rho0[cells].copy(),
            "x": fe.x[nodes].mean(axis=1), "v": mom / mass[:, None], "h": h, "h0": h0,
            "mat": fe.material_index[cells], "body": fe.body[cells],
            "sdev": st.sdev[cells].copy(), "p": st.p[cells].copy(), "q": np.zeros(cells.size),
            "e": st.e[cells] + lost / mass, "eps_p": st.eps_p[cells].copy(),
            "source": fe.input_cell[cells]}


@numba.njit(cache=True, error_model="numpy")
def _cell_particle_kernel(cells, nodes, share, v, x, area0, h_factor, rho, rho0, sdev, p, e,
                          eps_p, mat, body, source):  # pragma: no cover
    """The gathers and sums of :func:`cell_particle_data` for valid cells, in one pass and in
    NumPy's order of operations: a sum over a cell's three nodes is (a₀ + a₁) + a₂ (as
    ``sum(axis=1)`` adds them), the mean is that sum / 3 (all but h, see the caller)."""
    k = cells.shape[0]
    m_o, rho_o, rho0_o = np.empty(k), np.empty(k), np.empty(k)
    x_o, v_o = np.empty((k, 2)), np.empty((k, 2))
    h0_o, p_o, e_o, eps_o = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    sdev_o = np.empty((k, 3, 3))
    mat_o = np.empty(k, dtype=mat.dtype)
    body_o = np.empty(k, dtype=body.dtype)
    src_o = np.empty(k, dtype=source.dtype)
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
        lost = 0.5 * ke2 - 0.5 * (mx * mx + my * my) / mass
        m_o[i] = mass
        v_o[i, 0], v_o[i, 1] = mx / mass, my / mass
        for j in range(2):
            x_o[i, j] = ((x[a, j] + x[b, j]) + x[d, j]) / 3.0
        rho_o[i], rho0_o[i] = rho[c], rho0[c]
        h0_o[i] = h_factor * np.sqrt(area0[c])
        for r in range(3):
            for t in range(3):
                sdev_o[i, r, t] = sdev[c, r, t]
        p_o[i] = p[c]
        e_o[i] = e[c] + lost / mass
        eps_o[i] = eps_p[c]
        mat_o[i], body_o[i], src_o[i] = mat[c], body[c], source[c]
    return m_o, rho_o, rho0_o, x_o, v_o, h0_o, sdev_o, p_o, e_o, eps_o, mat_o, body_o, src_o


@numba.njit(cache=True)
def count_conversion_candidates(active, eps_p, conversion_strain):  # pragma: no cover
    """How many cells :func:`conversion_candidates` would give (no array to hand back: the
    test of the many steps without one)."""
    k = 0
    for c in range(active.shape[0]):
        if active[c] and eps_p[c] >= conversion_strain[c]:
            k += 1
    return k


@numba.njit(cache=True)
def sliding_surface_conversions(active, eps_p, conversion_strain, cells, x, flagged, wall_p,
                                wall_n, wall_tol, px, dist):  # pragma: no cover
    """The candidates on a sliding surface in one call: ``cand[sliding_surface_candidates(
    cand, cells, x, ...)]`` with ``cand = conversion_candidates(active, eps_p,
    conversion_strain)`` (the arguments after ``cells`` are the surface test's)."""
    cand = conversion_candidates(active, eps_p, conversion_strain)
    if cand.shape[0] == 0:
        return cand
    return cand[sliding_surface_candidates(cand, cells, x, flagged, wall_p, wall_n, wall_tol,
                                           px, dist)]


@numba.njit(cache=True)
def conversion_candidates(active, eps_p, conversion_strain):  # pragma: no cover
    """The active cells at or past their conversion strain, ascending: the compiled
    ``np.flatnonzero(active & (eps_p >= conversion_strain))`` (a NaN strain is not)."""
    out = np.empty(count_conversion_candidates(active, eps_p, conversion_strain),
                   dtype=np.int64)
    k = 0
    for c in range(active.shape[0]):
        if active[c] and eps_p[c] >= conversion_strain[c]:
            out[k] = c
            k += 1
    return out


def lattice_particle_data(fe, body: int, counts: tuple[int, int], h_factor: float = H_FACTOR
                          ) -> dict:
    """Collective. Particles of one body on a regular lattice of counts = (n_x, n_y) points
    over the body's bounding box, kept where they fall inside the body's cells.

    Every particle gets the mass of its lattice cell (axisymmetric: the ring 2πr ΔxΔy ρ₀),
    the body's initial velocity and material, and h₀ = h_factor·√(ΔxΔy).

    Raises:
        ValueError: if the lattice does not fit the body (a lattice point outside every
            cell of the body's bounding box leaves the body's volume unmatched by more than
            half a lattice cell area per boundary point, or no point falls inside).
    """
    nx, ny = (int(c) for c in counts)
    if nx < 2 or ny < 2:
        raise ValueError(f"lattice: particle counts must be >= 2 in each direction (a kernel "
                         f"needs neighbours), got {counts!r} for body {body}")
    comm = fe.comm
    sel = fe.body == body
    tri = fe.x[fe.cells[sel]]
    parts = comm.allgather(tri)
    tri = np.concatenate(parts) if parts else tri
    if tri.shape[0] == 0:
        raise ValueError(f"lattice: body {body} has no cells")
    lo, hi = tri.reshape(-1, 2).min(axis=0), tri.reshape(-1, 2).max(axis=0)
    dx, dy = (hi[0] - lo[0]) / nx, (hi[1] - lo[1]) / ny
    gx = lo[0] + (np.arange(nx) + 0.5) * dx
    gy = lo[1] + (np.arange(ny) + 0.5) * dy
    pts = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    inside = points_in_triangles(pts, tri)
    pts = pts[inside]
    axi = fe.scene.mode == "axisymmetric"
    area_body = 0.5 * np.abs((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
                             - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    area_lat = pts.shape[0] * dx * dy
    if pts.shape[0] == 0 or abs(area_lat / area_body.sum() - 1) > 0.25:
        raise ValueError(
            f"lattice: {nx} x {ny} particles do not fit body {body}: {pts.shape[0]} points "
            f"fall inside, covering {area_lat:.4g} m^2 of the body's {area_body.sum():.4g} m^2")
    k = pts.shape[0]
    mat = int(np.unique(fe.material_index[sel])[0]) if sel.any() else 0
    mat = comm.allreduce(mat if sel.any() else -1, op=_max_op())
    rho0 = float(fe.par.rho0[sel][0]) if sel.any() else 0.0
    rho0 = comm.allreduce(rho0, op=_max_op())
    tag = fe.body_tags[body]
    v0 = np.asarray(fe.scene.bodies[tag].velocity, dtype=float)
    vol = dx * dy * (2.0 * math.pi * pts[:, 0] if axi else 1.0)
    h0 = np.full(k, h_factor * math.sqrt(dx * dy))
    return {"m": rho0 * vol, "rho": np.full(k, rho0), "rho0": np.full(k, rho0), "x": pts,
            "v": np.repeat(v0[None], k, axis=0), "h": h0.copy(), "h0": h0, "mat": mat,
            "body": body}


def _max_op():
    from mpi4py import MPI

    return MPI.MAX


def points_in_triangles(pts: Array, tri: Array) -> npt.NDArray[np.bool_]:
    """Whether each point lies in (or on) any of the triangles tri (n, 3, 2).

    Candidate (point, triangle) pairs come from a k-d tree over the centroids; the
    barycentric test is vectorised over the pairs.
    """
    inside = np.zeros(pts.shape[0], dtype=bool)
    if pts.shape[0] == 0 or tri.shape[0] == 0:
        return inside
    cen = tri.mean(axis=1)
    size = float(np.sqrt(((tri - cen[:, None]) ** 2).sum(axis=2)).max())
    pairs = cKDTree(pts).sparse_distance_matrix(cKDTree(cen), size * (1 + 1e-9),
                                                output_type="ndarray")
    k, c = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    if k.size == 0:
        return inside
    a, b, cc = tri[c, 0], tri[c, 1], tri[c, 2]
    p = pts[k]
    d = (b[:, 1] - cc[:, 1]) * (a[:, 0] - cc[:, 0]) + (cc[:, 0] - b[:, 0]) * (a[:, 1] - cc[:, 1])
    l1 = ((b[:, 1] - cc[:, 1]) * (p[:, 0] - cc[:, 0])
          + (cc[:, 0] - b[:, 0]) * (p[:, 1] - cc[:, 1])) / d
    l2 = ((cc[:, 1] - a[:, 1]) * (p[:, 0] - cc[:, 0])
          + (a[:, 0] - cc[:, 0]) * (p[:, 1] - cc[:, 1])) / d
    tol = -1e-12
    hit = (l1 >= tol) & (l2 >= tol) & (1.0 - l1 - l2 >= tol)
    inside[np.unique(k[hit])] = True
    return inside


def allgather_particle_data(comm, data: dict) -> dict:
    """Collective. Concatenate the particle data of all ranks (particles are replicated),
    ordered by ``source`` (the input-mesh cell) if given: the particles' order, and with it
    the order in which the slide lines correct them one after the other, does not depend on
    the partition."""
    if comm.size == 1:
        if "source" not in data:
            return data
        src = np.asarray(data["source"])
        if src.ndim == 1 and bool((src[1:] > src[:-1]).all()):
            return data  # already in order (a conversion hands its cells sorted so)
        order = np.argsort(data["source"], kind="stable")
        if np.all(order[1:] > order[:-1]):
            return data
        return {key: val[order] if np.ndim(val) else val for key, val in data.items()}
    parts = comm.allgather(data)
    out = {}
    for key in data:
        vals = [np.atleast_1d(np.asarray(p[key])) if np.ndim(p[key]) else
                np.full(np.shape(p["m"])[0], p[key]) for p in parts]
        out[key] = np.concatenate(vals)
    if "source" in out:
        order = np.argsort(out["source"], kind="stable")
        out = {key: val[order] for key, val in out.items()}
    return out


def sliding_surface_cells(fe, surface_nodes: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Active cells on a sliding surface (paper §3.1, Fig. 1): cells with an edge (two nodes)
    on ``surface_nodes`` — nodes in contact with a wall, shared with a converted cell, or
    next to particles. As cells convert the surface moves inward with them."""
    return fe.active & (surface_nodes[fe.cells].sum(axis=1) >= 2)
