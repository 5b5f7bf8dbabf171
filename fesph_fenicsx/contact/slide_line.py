"""The slide-line correction of the paper's eq. (3) (§3.2, ALGORITHM.md §5.2).

ALGORITHM.md §5.2. A *slave* point (an SPH particle or an FE boundary node of another body)
that has penetrated a *master* segment (a boundary edge of the active FE region, end nodes
1 → 2) gets a normal impulse exchange with the two end nodes so that, afterwards, its normal
velocity equals the linearly interpolated normal velocity of the segment, and it is then put
back on the segment. Tangential velocities are untouched unless the pair has a Coulomb
friction coefficient μ: then a tangential impulse of at most μ times the normal one, shared
with the same weights, opposes the slip (and stops it when that suffices).

Conventions (used by every function here):

- Segments are oriented node 1 → node 2 with the master body on the *left*, i.e. the
  counter-clockwise orientation of the boundary of the master region, which is what
  :func:`boundary_segments` returns. With the unit tangent τ = (x₂ − x₁)/L the outward unit
  normal is τ rotated by −90°: n = (τ_y, −τ_x). The slave belongs on the +n side.
- Signed distance d = (x_s − x₁)·n: d < 0 means the slave is inside the master body
  (penetration depth −d). Parametric position ξ = (x_s − x₁)·τ / L, 0 at node 1, 1 at node 2.
- Positions in m, velocities in m/s, masses in kg (in axisymmetric mode the nodal/particle
  masses already carry the 2πr factor, x[:, 0] = r; the correction is done in the meridian
  plane unchanged; an axis node's v_r = 0 condition must be re-applied by the caller).
- A mass of ``np.inf`` is an immovable master (or slave) point; a mass ≤ 0 or NaN on a
  point whose weight is needed is reported (:class:`ContactMassError`), never divided by.

Closed form of eq. (3). Write the normal velocity components as v₁, v₂, v_i and put
r₁ = 0, r₂ = L, r_i = ξL on the segment. With Δv_k = v_k′ − v_k, the linear- and
angular-momentum equations give m₁Δv₁ = −(1 − ξ) J, m₂Δv₂ = −ξ J, m_iΔv_i = J for one scalar
impulse J (N·s) along n acting at the contact point and shared by the end nodes with the
linear-interpolation weights. The constraint v_i′ = (1 − ξ)v₁′ + ξv₂′ then gives

    J = g / w,   g = (1 − ξ)v₁ + ξv₂ − v_i   (approach rate, m/s),
    w = 1/m_i + (1 − ξ)²/m₁ + ξ²/m₂           (effective inverse mass, 1/kg),

and the kinetic energy removed is ΔE = g²/(2w) ≥ 0 (a perfectly plastic impact of the
reduced mass 1/w). It is applied only if g > 0 (approaching): a contact pushes, never pulls.
The positional correction uses the same weights with the "gap" −d in place of g:
P = −d/w (kg·m), s_i = P/m_i, s₁ = −(1 − ξ)P/m₁, s₂ = −ξP/m₂ (shifts along n, m), so that
Σ m s = 0 (centre of mass fixed), Σ m s r = 0 (first moment along the segment fixed) and the
slave lands exactly on the moved segment at the same ξ. It is applied whenever d < 0.
Infinite masses enter as 1/m = 0; a term whose weight (1 − ξ) or ξ is exactly 0 is dropped
(so ξ = 0 and ξ = 1 are a plain two-body impact with the end node). Zero masses are
reported, not handled: a zero-mass slave or a segment with zero total mass has no solution,
and the limit m₁ → 0 < m₂ (node 1 alone absorbs the correction, Δv₁ = −g/(1 − ξ)) is
ill-conditioned near ξ = 1; in the FE–SPH code a boundary segment of the active region has
nodes of active cells, so a zero nodal mass there is a bug upstream.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from ..jit import kernel

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_OK = -1  # status of a pass that applied every pair


class ContactMassError(ValueError):
    """A contact pair has a zero/negative/NaN mass where a weight is needed.

    Attributes:
        index: index of the first offending pair (into the pair arrays).
    """

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


class SlideLineResult(NamedTuple):
    """Result of :func:`slide_line_correct` (new arrays; inputs are not modified)."""

    xs: Array  # (K, 2) corrected slave positions, m
    vs: Array  # (K, 2) corrected slave velocities, m/s
    x1: Array  # (K, 2) corrected node-1 positions, m
    v1: Array  # (K, 2) corrected node-1 velocities, m/s
    x2: Array  # (K, 2) corrected node-2 positions, m
    v2: Array  # (K, 2) corrected node-2 velocities, m/s
    energy: Array  # (K,) kinetic energy removed (contact/sliding energy), J, ≥ 0
    approaching: BoolArray  # (K,) the velocity correction was applied


# --------------------------------------------------------------------------------------------
# Slide-line correction (eq. 3)
# --------------------------------------------------------------------------------------------


@kernel
def _inv_mass(m):  # pragma: no cover
    """1/m with 1/inf = 0 (m > 0 is checked by the caller)."""
    return 0.0 if np.isinf(m) else 1.0 / m


@kernel
def _push(arr, i, amount, nx, ny):  # pragma: no cover
    """Row i of a vector array moved by ``amount`` along (nx, ny)."""
    arr[i, 0] += amount * nx
    arr[i, 1] += amount * ny


@kernel
def _pair_frame(xm, a, b, px, py):  # pragma: no cover
    """Segment a → b against the point (px, py): its length L, outward normal (τ rotated by
    −90°), ξ = (p − x_a)·τ/L clipped to [0, 1] and the signed distance d = (p − x_a)·n."""
    tx, ty = xm[b, 0] - xm[a, 0], xm[b, 1] - xm[a, 1]
    L = np.sqrt(tx * tx + ty * ty)
    if not L > 0.0:
        return L, 0.0, 0.0, 0.0, 0.0
    tx, ty = tx / L, ty / L
    rx, ry = px - xm[a, 0], py - xm[a, 1]
    xi = min(max((rx * tx + ry * ty) / L, 0.0), 1.0)
    return L, ty, -tx, xi, rx * ty - ry * tx


@kernel
def slide_line_kernel(slaves, masters, pairs, energy, approaching, dt):  # pragma: no cover
    """Sequential Gauss–Seidel pass over the pairs, in place (see :func:`slide_line_apply`):
    ``slaves`` = (xs, vs, ms), ``masters`` = (xm, vm, mm), ``pairs`` = (slave, seg_nodes,
    segment, friction coefficient μ); ``energy`` and ``approaching`` of each pair are
    written.

    Each pair: J = g/w with the approach rate g = (1 − ξ)v₁ + ξv₂ − v_i (normal components)
    and w = 1/m_i + (1 − ξ)²/m₁ + ξ²/m₂ (a zero weight drops its term, 1/∞ = 0), applied if
    g > 0; then, without ``dt``, the gap −d split the same way when penetrated (d < 0). With
    ``dt`` > 0 (the predictor form, for points at xⁿ + dt v^{n+½}) a penetrating,
    approaching pair gets the velocity solution and the points move by dt times their
    velocity change, so that the overlap stops growing (an overlap already there at xⁿ, a
    surface newly exposed by erosion, is left, not pushed out in one step).

    With μ > 0 a pair that got the normal impulse J also gets a tangential one,
    J_t = min(μJ, |s|/w) against the slip s = v_i·t − ((1 − ξ)v₁ + ξv₂)·t (t = (−n_y, n_x)),
    shared as J is (momentum conserved); its energy, J_t|s| − ½wJ_t² ≥ 0, is added to the
    pair's.

    Returns:
        −1 if all pairs were processed, else the index of the first pair with a degenerate
        geometry or mass (that pair and the following ones are left untouched).
    """
    xs, vs, ms = slaves
    xm, vm, mm = masters
    slave, seg_nodes, segment, friction = pairs
    for k in range(slave.shape[0]):
        i, a, b = slave[k], seg_nodes[segment[k], 0], seg_nodes[segment[k], 1]
        L, nx, ny, xi, d = _pair_frame(xm, a, b, xs[i, 0], xs[i, 1])
        if not L > 0.0:
            return k
        c1, c2 = 1.0 - xi, xi
        fi = _inv_mass(ms[i])
        f1 = c1 * _inv_mass(mm[a]) if c1 != 0.0 else 0.0
        f2 = c2 * _inv_mass(mm[b]) if c2 != 0.0 else 0.0
        w = fi + c1 * f1 + c2 * f2
        if not w > 0.0:  # immovable slave against an immovable (weighted) master
            return k
        g = (c1 * (vm[a, 0] * nx + vm[a, 1] * ny) + c2 * (vm[b, 0] * nx + vm[b, 1] * ny)
             - (vs[i, 0] * nx + vs[i, 1] * ny))
        if g > 0.0 and (dt == 0.0 or d < 0.0):
            q = g / w
            _push(vs, i, fi * q, nx, ny)
            _push(vm, a, -f1 * q, nx, ny)
            _push(vm, b, -f2 * q, nx, ny)
            if dt > 0.0:
                _push(xs, i, fi * q * dt, nx, ny)
                _push(xm, a, -f1 * q * dt, nx, ny)
                _push(xm, b, -f2 * q * dt, nx, ny)
            energy[k] = 0.5 * g * q
            approaching[k] = True
            if friction[k] > 0.0:
                energy[k] += _rub(slaves, masters, (i, a, b), (c1, c2, fi, f1, f2, w),
                                  friction[k] * q, (-ny, nx, dt))
        if dt == 0.0 and d < 0.0:
            gap = -d / w
            _push(xs, i, fi * gap, nx, ny)
            _push(xm, a, -f1 * gap, nx, ny)
            _push(xm, b, -f2 * gap, nx, ny)
    return _OK


@kernel
def _rub(slaves, masters, nodes, weights, limit, frame):  # pragma: no cover
    """The Coulomb impulse of one pair (see :func:`slide_line_kernel`): at most ``limit``
    (μJ) against the slip along ``frame`` = (t_x, t_y, dt), in place; returns its energy."""
    xs, vs = slaves[0], slaves[1]
    xm, vm = masters[0], masters[1]
    i, a, b = nodes
    c1, c2, fi, f1, f2, w = weights
    tx, ty, dt = frame
    slip = (vs[i, 0] * tx + vs[i, 1] * ty
            - c1 * (vm[a, 0] * tx + vm[a, 1] * ty) - c2 * (vm[b, 0] * tx + vm[b, 1] * ty))
    qt = min(limit, abs(slip) / w) * (1.0 if slip > 0.0 else -1.0)
    _push(vs, i, -fi * qt, tx, ty)
    _push(vm, a, f1 * qt, tx, ty)
    _push(vm, b, f2 * qt, tx, ty)
    if dt > 0.0:
        _push(xs, i, -fi * qt * dt, tx, ty)
        _push(xm, a, f1 * qt * dt, tx, ty)
        _push(xm, b, f2 * qt * dt, tx, ty)
    return qt * slip - 0.5 * w * qt * qt


def check_masses(ms: Array, mm: Array, slave: IntArray, n1: IntArray, n2: IntArray,
                  xs: Array, xm: Array) -> None:
    """Zero-mass guard (before anything is modified): raise :class:`ContactMassError`."""
    msl, m1, m2 = ms[slave], mm[n1], mm[n2]
    bad = ~(msl > 0.0) | ~(m1 > 0.0) | ~(m2 > 0.0)
    bad |= np.isinf(msl) & np.isinf(m1) & np.isinf(m2)
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise ContactMassError(
            f"slide line: pair {k} (slave {slave[k]} at {xs[slave[k]].tolist()} m, mass "
            f"{msl[k]} kg; segment nodes {n1[k]}, {n2[k]} at {xm[n1[k]].tolist()}, "
            f"{xm[n2[k]].tolist()} m, masses {m1[k]}, {m2[k]} kg): every point of a contact "
            f"pair needs a mass > 0 (and not all three infinite); {int(bad.sum())} such "
            f"pair(s)", k)


def slide_line_apply(xs: Array, vs: Array, ms: Array, xm: Array, vm: Array, mm: Array,
                     slave: npt.ArrayLike, seg_nodes: npt.ArrayLike,
                     segment: npt.ArrayLike, dt: float | None = None,
                     friction: float = 0.0) -> tuple[Array, BoolArray]:
    """Apply the slide-line correction (eq. 3) to indexed pairs, IN PLACE.

    Pairs may share slave points and master nodes: they are processed sequentially in the
    given order (a Numba loop, one Gauss–Seidel sweep), each pair seeing the positions and
    velocities left by the previous ones and recomputing its own n, ξ (clipped to [0, 1]) and
    d from them. The result is deterministic for a given pair order (:func:`find_contacts`
    sorts by slave index). For independent pairs it equals :func:`slide_line_correct`.
    The slave arrays and the master arrays may be the same arrays (FE nodes of one body
    against segments of another body in one node array).

    See the module docstring for the equations: J = g/w, w = 1/m_i + (1 − ξ)²/m₁ + ξ²/m₂,
    ΔE = g²/(2w), positional split P = −d/w.

    Args:
        xs: (Ns, 2) slave positions, m (modified).
        vs: (Ns, 2) slave velocities, m/s (modified).
        ms: (Ns,) slave masses, kg (``np.inf`` allowed).
        xm: (Nm, 2) master node positions, m (modified).
        vm: (Nm, 2) master node velocities, m/s (modified).
        mm: (Nm,) master node masses, kg (``np.inf`` = immovable node).
        slave: (K,) slave index of each pair.
        seg_nodes: (S, 2) master segments, node 1 → node 2, master body on the left.
        segment: (K,) segment index of each pair.
        dt: if given (s), the predictor form for points at x^{n+1} = xⁿ + dt v^{n+½}: a
            penetrating, approaching pair gets eq. (3)'s velocity solution and the points are
            moved by dt times their velocity change, so positions and velocities stay
            consistent (a position jump alone compresses cells without work and creates
            energy); the overlap is then what it was at xⁿ. Energy: as without ``dt``.
        friction: the pairs' Coulomb coefficient μ (:func:`slide_line_kernel`).

    Returns:
        ``(energy, approaching)``: (K,) kinetic energy removed by each pair, J (≥ 0, book it
        as contact/sliding energy), and (K,) whether the velocity correction was applied.

    Raises:
        ContactMassError: a slave or a segment node with mass ≤ 0 or NaN (this covers the
            zero-mass slave and the massless segment), or slave and both nodes infinite.
            Checked before anything is modified.
        ValueError: a zero-length segment or an immovable slave against an immovable master
            at its weighted end; pairs before the reported one have been applied.
    """
    slave = np.ascontiguousarray(slave, dtype=np.int64)
    segment = np.ascontiguousarray(segment, dtype=np.int64)
    seg_nodes = np.ascontiguousarray(seg_nodes, dtype=np.int64).reshape(-1, 2)
    energy = np.zeros(slave.shape[0])
    approaching = np.zeros(slave.shape[0], dtype=np.bool_)
    if slave.shape[0] == 0:
        return energy, approaching
    n1, n2 = seg_nodes[segment, 0], seg_nodes[segment, 1]
    check_masses(ms, mm, slave, n1, n2, xs, xm)
    mu = np.full(slave.shape[0], float(friction))
    status = slide_line_kernel((xs, vs, ms), (xm, vm, mm), (slave, seg_nodes, segment, mu),
                               energy, approaching, 0.0 if dt is None else float(dt))
    if status != _OK:
        k = status
        raise ValueError(
            f"slide line: pair {k} is degenerate (slave {slave[k]} at {xs[slave[k]].tolist()} "
            f"m, mass {ms[slave[k]]} kg; segment nodes at {xm[n1[k]].tolist()}, "
            f"{xm[n2[k]].tolist()} m, masses {mm[n1[k]]}, {mm[n2[k]]} kg): zero-length "
            f"segment or no movable point; pairs 0..{k - 1} were applied")
    return energy, approaching


def slide_line_correct(xs: npt.ArrayLike, vs: npt.ArrayLike, ms: npt.ArrayLike,
                       x1: npt.ArrayLike, v1: npt.ArrayLike, m1: npt.ArrayLike,
                       x2: npt.ArrayLike, v2: npt.ArrayLike, m2: npt.ArrayLike
                       ) -> SlideLineResult:
    """Slide-line correction (paper eq. 3) of K independent slave/segment pairs.

    For each pair, with outward normal n = rot₋₉₀(x₂ − x₁)/|x₂ − x₁| (the slave belongs on the
    +n side), ξ = clip((x_s − x₁)·τ/L, 0, 1) and d = (x_s − x₁)·n:

        J = g/w,  g = (1 − ξ)v₁·n + ξ v₂·n − v_s·n,  w = 1/m_s + (1 − ξ)²/m₁ + ξ²/m₂,
        v_s′ = v_s + (J/m_s) n,  v₁′ = v₁ − (1 − ξ)(J/m₁) n,  v₂′ = v₂ − ξ(J/m₂) n,

    applied only if g > 0 (approaching), which conserves Σ m v, Σ m x × v (at the contact
    configuration) and gives v_s′·n = (1 − ξ)v₁′·n + ξ v₂′·n; then, if d < 0, the shifts
    s_s = P/m_s, s₁ = −(1 − ξ)P/m₁, s₂ = −ξP/m₂ along n with P = −d/w put the slave exactly
    on the moved segment (centre of mass and first moment along the segment unchanged).
    Removed kinetic energy: ΔE = g²/(2w) ≥ 0.

    Args:
        xs, vs, ms: slave positions (K, 2) m, velocities (K, 2) m/s, masses (K,) kg.
        x1, v1, m1: node-1 positions, velocities, masses (``np.inf`` = immovable).
        x2, v2, m2: node-2 positions, velocities, masses (``np.inf`` = immovable).

    Returns:
        :class:`SlideLineResult` with new arrays and the (K,) removed kinetic energy, J.

    Raises:
        ContactMassError: zero-mass guard (see :func:`slide_line_apply`); nothing returned.
    """
    xs_, vs_ = (np.array(a, dtype=np.float64).reshape(-1, 2) for a in (xs, vs))
    K = xs_.shape[0]
    ms_ = np.broadcast_to(np.asarray(ms, dtype=np.float64), (K,)).copy()
    xm = np.concatenate([np.asarray(x1, dtype=np.float64).reshape(-1, 2),
                         np.asarray(x2, dtype=np.float64).reshape(-1, 2)])
    vm = np.concatenate([np.asarray(v1, dtype=np.float64).reshape(-1, 2),
                         np.asarray(v2, dtype=np.float64).reshape(-1, 2)])
    mm = np.concatenate([np.broadcast_to(np.asarray(m1, dtype=np.float64), (K,)),
                         np.broadcast_to(np.asarray(m2, dtype=np.float64), (K,))])
    idx = np.arange(K, dtype=np.int64)
    seg_nodes = np.stack([idx, idx + K], axis=1)
    energy, approaching = slide_line_apply(xs_, vs_, ms_, xm, vm, mm, idx, seg_nodes, idx)
    return SlideLineResult(xs_, vs_, xm[:K].copy(), vm[:K].copy(), xm[K:].copy(),
                           vm[K:].copy(), energy, approaching)
