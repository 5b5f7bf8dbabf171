"""Rigid planar walls on point velocities (ALGORITHM.md §5.2: a master of infinite mass). A
wall pushes and never pulls; a moving wall (a piston) pushes at its own normal speed; a wall
with a friction coefficient μ resists sliding with at most μ times its push (Coulomb)."""

from __future__ import annotations

import numpy as np

from ..jit import kernel


def wall_arrays(walls) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(points at t = 0 (k, 2) m, unit normals (k, 2), velocities (k, 2) m/s, friction
    coefficients (k,)) of :class:`~fesph_fenicsx.scene.RigidWall`\\ s: the ``walls``
    argument of the kernels (:func:`move_walls` puts the points where the walls are at a
    time)."""
    points = np.array([w.point for w in walls], dtype=np.float64).reshape(-1, 2)
    normals = np.array([w.normal for w in walls], dtype=np.float64).reshape(-1, 2)
    velocities = np.array([w.velocity for w in walls], dtype=np.float64).reshape(-1, 2)
    friction = np.array([w.friction for w in walls], dtype=np.float64).reshape(-1)
    return points, normals, velocities, friction


def move_walls(walls, points0: np.ndarray, t: float) -> None:
    """In place on ``walls``' points: where the walls are at time t (s)."""
    walls[0][:] = points0 + t * walls[2]


@kernel
def wall_constraint(x, v_old, v, mass, reach, n_owned, dt, walls):  # pragma: no cover
    """Walls on point velocities, in place on ``v`` (v^{n+½}).

    For each wall (point p at tⁿ, unit normal n into the allowed side, velocity u, friction
    coefficient μ) a point (a node, or a particle centre ``reach[i]`` from its surface;
    ``reach`` of length 0 for 0) that would cross it in this step gets the normal velocity
    that puts it on the wall at tⁿ⁺¹: gap = max((x − p)·n − reach, 0), v·n ≥ u·n − gap/dt.
    That normal change Δvₙ > 0 is the wall's push; with μ > 0 the velocity along the wall
    relative to it, v_t, then changes by −min(μ Δvₙ, |v_t|) sign(v_t) (Coulomb: sliding
    resisted by μ times the push, sticking when that suffices).

    Returns the work the walls take out of the first ``n_owned`` points, J, as (normal
    push, friction): −Σ m Δv·(v^{n−½} + v^{n+½})/2 for each part of Δv (the parts are
    orthogonal, so they add up to the whole; the normal part is zero for a point resting on
    a wall at rest, ½mv² for a point stopped dead, negative for a moving wall's work; the
    friction part is the heat of sliding on a wall at rest, ≥ 0).
    """
    wall_p, wall_n, wall_u, wall_mu = walls
    pushed = rubbed = 0.0
    for w in range(wall_p.shape[0]):
        nx, ny = wall_n[w, 0], wall_n[w, 1]
        un = wall_u[w, 0] * nx + wall_u[w, 1] * ny
        ut = -wall_u[w, 0] * ny + wall_u[w, 1] * nx  # along t = (−n_y, n_x)
        mu = wall_mu[w]
        for i in range(x.shape[0]):
            r = reach[i] if reach.shape[0] else 0.0
            gap = max((x[i, 0] - wall_p[w, 0]) * nx + (x[i, 1] - wall_p[w, 1]) * ny - r, 0.0)
            vn = v[i, 0] * nx + v[i, 1] * ny
            limit = un - gap / dt
            if vn >= limit:
                continue
            dn = limit - vn
            v[i, 0] += dn * nx
            v[i, 1] += dn * ny
            dt_ = 0.0  # the tangential change
            if mu > 0.0:
                slip = -v[i, 0] * ny + v[i, 1] * nx - ut
                dt_ = -min(mu * dn, abs(slip)) * (1.0 if slip > 0.0 else -1.0)
                v[i, 0] -= dt_ * ny
                v[i, 1] += dt_ * nx
            if i < n_owned:
                mx = 0.5 * mass[i] * (v_old[i, 0] + v[i, 0])
                my = 0.5 * mass[i] * (v_old[i, 1] + v[i, 1])
                pushed -= dn * (nx * mx + ny * my)
                rubbed -= dt_ * (-ny * mx + nx * my)
    return pushed, rubbed


@kernel
def wall_gap(px, py, walls):  # pragma: no cover
    """The smallest signed distance (m) of the point (px, py) to the walls, positive on
    their allowed side; inf without walls."""
    wall_p, wall_n = walls[0], walls[1]
    gap = np.inf
    for w in range(wall_p.shape[0]):
        gap = min(gap, (px - wall_p[w, 0]) * wall_n[w, 0] + (py - wall_p[w, 1]) * wall_n[w, 1])
    return gap
