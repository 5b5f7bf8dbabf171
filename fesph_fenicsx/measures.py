"""What a case reports: Taylor L/D/W from the body outline, crater and rod measures.

The outline is the set of boundary edges of the active (not eroded) FE region, gathered
from all ranks; particles (when present) add their own outline points.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def gather_boundary_edges(fe, cells_mask=None) -> Array:
    """Collective. Boundary edges of the selected active cells, (n_edges, 2, 2) in m.

    An edge is on the boundary when exactly one selected cell uses it. Nodes are matched by
    their global index, so partition boundaries do not show up as edges.
    """
    sel = fe.active & ~fe.failed
    if cells_mask is not None:
        sel &= cells_mask
    cells = fe.cells[sel]
    gid = fe.global_node[cells]
    xy = fe.x[cells]
    parts = fe.comm.allgather((gid, xy))
    gid = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3), np.int64)
    xy = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3, 2))
    if gid.shape[0] == 0:
        return np.zeros((0, 2, 2))
    a = np.concatenate([gid[:, [0, 1]], gid[:, [1, 2]], gid[:, [2, 0]]])
    pa = np.concatenate([xy[:, [0, 1]], xy[:, [1, 2]], xy[:, [2, 0]]])
    key = np.sort(a, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return pa[counts[inv.ravel()] == 1]


def outline_radius(edges: Array, z: npt.ArrayLike, points: Array | None = None,
                   point_radius: float = 0.0) -> Array:
    """The outer radius r(z) of an axisymmetric outline at heights z (m).

    The largest r at which a boundary edge crosses the height z; particles (points, with
    the half-spacing ``point_radius`` added) within ``point_radius`` of z count too.
    """
    z = np.atleast_1d(np.asarray(z, dtype=float))
    out = np.zeros_like(z)
    if edges.shape[0]:
        z0, z1 = edges[:, 0, 1], edges[:, 1, 1]
        r0, r1 = edges[:, 0, 0], edges[:, 1, 0]
        lo, hi = np.minimum(z0, z1), np.maximum(z0, z1)
        dz = np.where(z1 != z0, z1 - z0, 1.0)
        for k, zk in enumerate(z):
            hit = (lo <= zk) & (zk <= hi) & (hi > lo)
            if hit.any():
                t = (zk - z0[hit]) / dz[hit]
                out[k] = np.max(r0[hit] + t * (r1[hit] - r0[hit]))
    if points is not None and points.shape[0]:
        for k, zk in enumerate(z):
            near = np.abs(points[:, 1] - zk) <= point_radius
            if near.any():
                out[k] = max(out[k], float(points[near, 0].max()) + point_radius)
    return out


def taylor_measures(edges: Array, wall_z: float, L0: float, foot_band: float | None = None,
                    points: Array | None = None, point_radius: float = 0.0,
                    n_samples: int = 8) -> dict[str, float]:
    """Table 1's measures of a Taylor bar (m): final length L, impact-face diameter D,
    diameter W at 0.2 L₀ from the wall.

    D is measured from the outline, not from one node: it is twice the mean outer radius
    over the foot band [wall, wall + foot_band] (default 0.02 L₀ ≈ one of the paper's
    cells), sampled at ``n_samples`` mid-points. A single corner node that slides out along
    the wall makes a lip thinner than the band and weighs only by its height.
    """
    band = 0.02 * L0 if foot_band is None else foot_band
    zs = [edges[:, :, 1].ravel()] if edges.shape[0] else []
    if points is not None and points.shape[0]:
        zs.append(points[:, 1] + point_radius)
    top = max(float(np.concatenate(zs).max()), wall_z) if zs else wall_z
    samples = wall_z + (np.arange(n_samples) + 0.5) * band / n_samples
    D = 2.0 * float(outline_radius(edges, samples, points, point_radius).mean())
    W = 2.0 * float(outline_radius(edges, [wall_z + 0.2 * L0], points, point_radius)[0])
    return {"L": top - wall_z, "D": D, "W": W}


def rod_target_measures(sim, rod_body: int = 0, target_top: float = 0.0) -> dict[str, float]:
    """Collective. The rod's tip and rear and the penetration of a rod-on-target run.

    The rod is its material points: nodes of its active, not failed cells and its particles.
    Tip = lowest point, rear = highest (z = x[1]); penetration depth = target_top − tip z
    (m, > 0 below the target's original surface); the tip and rear velocities are those of
    the points found (m/s, z component).

    Returns:
        ``{"tip_z", "rear_z", "rod_length", "penetration", "tip_velocity", "rear_velocity"}``;
        NaN where the rod has no point left.
    """
    from mpi4py import MPI

    fe, P = sim.fe, sim.particles
    cells = fe.cells[fe.active & ~fe.failed & (fe.body == rod_body)]
    nodes = np.unique(cells)
    x = fe.x[nodes]
    v = fe.v[nodes]
    if P.n and rod_body in set(np.unique(P.body).tolist()):
        mine = P.body == rod_body
        if fe.comm.rank == 0:  # particles are replicated: count them once
            x = np.concatenate([x, P.x[mine]])
            v = np.concatenate([v, P.v[mine]])
    lo = (float(x[:, 1].min()), float(v[x[:, 1].argmin(), 1])) if x.shape[0] else (np.inf, 0.0)
    hi = (float(x[:, 1].max()), float(v[x[:, 1].argmax(), 1])) if x.shape[0] else (-np.inf, 0.0)
    comm = fe.comm
    tip = comm.allreduce(lo[0], op=MPI.MIN)
    rear = comm.allreduce(hi[0], op=MPI.MAX)
    if not np.isfinite(tip):
        nan = float("nan")
        return {"tip_z": nan, "rear_z": nan, "rod_length": nan, "penetration": nan,
                "tip_velocity": nan, "rear_velocity": nan}
    # The velocity of the rank holding the extreme point (lowest rank on a tie).
    v_tip = comm.bcast(lo[1], root=comm.allreduce(comm.rank if lo[0] == tip else comm.size,
                                                  op=MPI.MIN))
    v_rear = comm.bcast(hi[1], root=comm.allreduce(comm.rank if hi[0] == rear else comm.size,
                                                   op=MPI.MIN))
    return {"tip_z": tip, "rear_z": rear, "rod_length": rear - tip,
            "penetration": target_top - tip, "tip_velocity": v_tip, "rear_velocity": v_rear}


def taylor_history(sim) -> dict[str, float]:
    """Collective. The Taylor bar's length (its highest node, m) and the axial velocity of
    that node (m/s; the rear face's), for a run's history."""
    from mpi4py import MPI

    fe = sim.fe
    z = fe.x[fe.node_active, 1]
    zmax_local = float(z.max()) if z.size else -math.inf
    zmax = sim.comm.allreduce(zmax_local, op=MPI.MAX)
    mine = bool(z.size) and zmax_local == zmax
    vz = float(fe.v[fe.node_active][z.argmax(), 1]) if mine else 0.0
    have = sim.comm.allreduce(int(mine))
    return {"bar_length": zmax, "tip_velocity": sim.comm.allreduce(vz) / max(have, 1)}
