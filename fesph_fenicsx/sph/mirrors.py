"""Symmetry planes of the particles: the axis r = 0 and the facet groups ``roller_x``,
``roller_y`` and ``axis`` (ALGORITHM.md §3.2), as mirror particles.

A plane is a row (direction k, position c, side s) of a table (P, 3): the line x_k = c,
the particles on the side s (x_k − c) ≥ 0. A point within the list's radius R of a plane
on its side has an image there: its position reflected (x_k → 2c − x_k), its velocity
component v_k and its shear stress σ_rz reversed; near two perpendicular planes (a corner)
it also has the image across both. An image is a row (source, plane, second plane or −1)
of the neighbour list's mirror table.

Planes are infinite lines, as LS-DYNA's SPH symmetry planes: a point anywhere on the side of
a plane, within R of it, is mirrored (the foot of a bar spreading along its symmetry plane
keeps its images); a point that crosses a plane in a step is reflected back with its normal
velocity (:func:`reflect_crossings`). Two parallel planes (a strip between two rollers) give
each point the single images only, so the strip must be wider than R.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..jit import kernel

Array = npt.NDArray[np.float64]

#: The table of no plane.
NO_PLANES = np.zeros((0, 3))
#: The symmetry axis of an axisymmetric run: r = 0, rings at r ≥ 0.
AXIS = (0.0, 0.0, 1.0)


def plane_table(mode: str, planes=()) -> Array:
    """The planes of a run: the axis first in axisymmetric mode, then ``planes`` (rows
    (k, c, s)) that are not the axis again.

    Raises:
        ValueError: a row that is not (0 or 1, a finite position, ±1).
    """
    rows = [AXIS] if mode == "axisymmetric" else []
    for row in np.asarray(planes, dtype=np.float64).reshape(-1, 3):
        k, c, s = (float(v) for v in row)
        if k not in (0.0, 1.0) or not np.isfinite(c) or s not in (-1.0, 1.0):
            raise ValueError(f"symmetry plane {row.tolist()}: must be (direction 0 or 1, a "
                             f"finite position in m, side +1 or -1)")
        if not any(r[0] == k and r[1] == c and r[2] == s for r in rows):
            rows.append((k, c, s))
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


@kernel
def mirror_rows(x, first, planes, radius):  # pragma: no cover
    """The images of the points x[first:]: a row (source, plane, second plane or −1) per
    plane within ``radius`` (0 ≤ distance < R, on the plane's side) and per pair of
    perpendicular such planes, by source and then plane."""
    n, npl = x.shape[0], planes.shape[0]
    near = np.empty(npl, dtype=np.int64)
    out = np.empty((max(n - first, 0) * (npl * (npl + 1)) // 2, 3), dtype=np.int64)
    k = 0
    for i in range(first, n):
        m = 0
        for p in range(npl):
            d = planes[p, 2] * (x[i, int(planes[p, 0])] - planes[p, 1])
            if 0.0 <= d < radius:
                near[m] = p
                m += 1
        for a in range(m):
            out[k, 0], out[k, 1], out[k, 2] = i, near[a], -1
            k += 1
            for b in range(a + 1, m):
                if planes[near[a], 0] != planes[near[b], 0]:
                    out[k, 0], out[k, 1], out[k, 2] = i, near[a], near[b]
                    k += 1
    return out[:k].copy()


@kernel
def image_flips(row, planes):  # pragma: no cover
    """Which coordinates (r, z) the image ``row`` reflects: (flip r, flip z)."""
    f0 = f1 = False
    for c in range(1, 3):
        p = row[c]
        if p >= 0:
            if planes[p, 0] == 0.0:
                f0 = not f0
            else:
                f1 = not f1
    return f0, f1


@kernel
def image_position(x0, x1, row, planes):  # pragma: no cover
    """The position of the image ``row`` of the point (x0, x1)."""
    for c in range(1, 3):
        p = row[c]
        if p >= 0:
            if planes[p, 0] == 0.0:
                x0 = 2.0 * planes[p, 1] - x0
            else:
                x1 = 2.0 * planes[p, 1] - x1
    return x0, x1


@kernel
def image_points(x, rows, planes, out, first):  # pragma: no cover
    """The positions of the images ``rows`` of the points x into out[first:]."""
    for a in range(rows.shape[0]):
        s = rows[a, 0]
        out[first + a, 0], out[first + a, 1] = image_position(x[s, 0], x[s, 1], rows[a],
                                                              planes)


@kernel
def reflect_crossings(x_old, x, v, planes):  # pragma: no cover
    """In place: a point that crossed a plane in this step (on its side at ``x_old``, past
    it at ``x``) is reflected back, with its velocity component normal to the plane."""
    for i in range(x.shape[0]):
        for p in range(planes.shape[0]):
            k, c, s = int(planes[p, 0]), planes[p, 1], planes[p, 2]
            if s * (x[i, k] - c) < 0.0 <= s * (x_old[i, k] - c):
                x[i, k] = 2.0 * c - x[i, k]
                v[i, k] = -v[i, k]
