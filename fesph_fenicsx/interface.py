"""The FE–SPH interface: slide-line correction (paper §3.2, eq. 3), rigid wall, contact search.

ALGORITHM.md §5.2. A *slave* point (an SPH particle or an FE boundary node of another body)
that has penetrated a *master* segment (a boundary edge of the active FE region, end nodes
1 → 2) gets a normal impulse exchange with the two end nodes so that, afterwards, its normal
velocity equals the linearly interpolated normal velocity of the segment, and it is then put
back on the segment. Tangential velocities are untouched (frictionless).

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

import numba
import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from .constitutive import bulk_sound_speed_point, eq2_root
from .sph import NU, _bin_points, _grid_shape, smoothing_length
from .sph import GhostSet as _GhostSet

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

def allgather(comm, obj) -> list:
    """Collective. ``comm.allgather(obj)``, without pickling on a single rank."""
    return [obj] if comm.size == 1 else comm.allgather(obj)


XI_TOL_DEFAULT = 1e-6  # tolerance on ξ ∈ [0, 1] in the contact search, 1 (fraction of L)
DEPTH_FRACTION_DEFAULT = 0.5  # deepest penetration grabbed, fraction of segment length, 1

# Status codes of the Numba kernel.
_OK = -1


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


class WallResult(NamedTuple):
    """Result of :func:`rigid_wall_correct` (new arrays; inputs are not modified)."""

    x: Array  # (N, 2) corrected positions, m
    v: Array  # (N, 2) corrected velocities, m/s
    energy: Array  # (N,) kinetic energy removed, J, ≥ 0
    contact: BoolArray  # (N,) point was behind the wall (and has been put back on it)


class Contacts(NamedTuple):
    """Penetrating slave/segment pairs from :func:`find_contacts`, sorted by slave index."""

    slave: IntArray  # (K,) slave point index
    segment: IntArray  # (K,) master segment index (row of seg_nodes)
    xi: Array  # (K,) parametric position of the slave's projection, 1
    depth: Array  # (K,) penetration depth −d > 0, m


# --------------------------------------------------------------------------------------------
# Slide-line correction (eq. 3)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _inv_mass(m: float) -> float:
    """1/m with 1/inf = 0 (m > 0 is checked by the caller)."""
    if np.isinf(m):
        return 0.0
    return 1.0 / m


@numba.njit(cache=True)
def _slide_line_kernel(xs, vs, ms, xm, vm, mm, slave, seg_nodes, segment, energy, approaching,
                       dt):
    """Sequential Gauss–Seidel pass over the pairs, in place (see :func:`slide_line_apply`).

    Returns:
        −1 if all pairs were processed, else the index of the first pair with a degenerate
        geometry or mass (that pair and the following ones are left untouched).
    """
    for k in range(slave.shape[0]):
        i = slave[k]
        a = seg_nodes[segment[k], 0]
        b = seg_nodes[segment[k], 1]
        tx = xm[b, 0] - xm[a, 0]
        ty = xm[b, 1] - xm[a, 1]
        L = np.sqrt(tx * tx + ty * ty)
        if not L > 0.0:
            return k
        tx /= L
        ty /= L
        nx = ty  # outward normal: tangent rotated by −90°
        ny = -tx
        rx = xs[i, 0] - xm[a, 0]
        ry = xs[i, 1] - xm[a, 1]
        xi = (rx * tx + ry * ty) / L
        xi = min(max(xi, 0.0), 1.0)
        d = rx * nx + ry * ny
        c1 = 1.0 - xi
        c2 = xi
        # Inverse masses and weights; a zero weight drops the term (no 0 · inf). All masses
        # are > 0 here (checked by _check_masses), m = inf gives 1/m = 0.
        fi = _inv_mass(ms[i])
        f1 = c1 * _inv_mass(mm[a]) if c1 != 0.0 else 0.0
        f2 = c2 * _inv_mass(mm[b]) if c2 != 0.0 else 0.0
        w = fi + c1 * f1 + c2 * f2  # 1/m_i + (1 − ξ)²/m₁ + ξ²/m₂
        if not w > 0.0:  # immovable slave against an immovable (weighted) master
            return k
        vni = vs[i, 0] * nx + vs[i, 1] * ny
        vn1 = vm[a, 0] * nx + vm[a, 1] * ny
        vn2 = vm[b, 0] * nx + vm[b, 1] * ny
        if dt > 0.0:
            # Predictor form: eq. (3)'s velocity solution for a penetrating, approaching pair,
            # and the points moved by dt times their velocity change, so x = xⁿ + dt v stays
            # true: the overlap stops growing (it is what it was at xⁿ, ~0 for a pair that
            # touched then). An overlap that was there at xⁿ (a surface newly exposed by
            # erosion) is left, not pushed out in one step.
            g = c1 * vn1 + c2 * vn2 - vni
            if d < 0.0 and g > 0.0:
                q = g / w
                du, d1, d2 = fi * q, -f1 * q, -f2 * q
                vs[i, 0] += du * nx
                vs[i, 1] += du * ny
                vm[a, 0] += d1 * nx
                vm[a, 1] += d1 * ny
                vm[b, 0] += d2 * nx
                vm[b, 1] += d2 * ny
                xs[i, 0] += du * dt * nx
                xs[i, 1] += du * dt * ny
                xm[a, 0] += d1 * dt * nx
                xm[a, 1] += d1 * dt * ny
                xm[b, 0] += d2 * dt * nx
                xm[b, 1] += d2 * dt * ny
                energy[k] = 0.5 * g * q
                approaching[k] = True
            continue
        # Velocity: impulse exchange, only when approaching.
        g = c1 * vn1 + c2 * vn2 - vni
        if g > 0.0:
            q = g / w
            vs[i, 0] += fi * q * nx
            vs[i, 1] += fi * q * ny
            vm[a, 0] -= f1 * q * nx
            vm[a, 1] -= f1 * q * ny
            vm[b, 0] -= f2 * q * nx
            vm[b, 1] -= f2 * q * ny
            energy[k] = 0.5 * g * q
            approaching[k] = True
        # Position: same split of the gap −d, whenever penetrated.
        if d < 0.0:
            p = -d / w
            xs[i, 0] += fi * p * nx
            xs[i, 1] += fi * p * ny
            xm[a, 0] -= f1 * p * nx
            xm[a, 1] -= f1 * p * ny
            xm[b, 0] -= f2 * p * nx
            xm[b, 1] -= f2 * p * ny
    return _OK


def _check_masses(ms: Array, mm: Array, slave: IntArray, n1: IntArray, n2: IntArray,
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
                     segment: npt.ArrayLike, dt: float | None = None
                     ) -> tuple[Array, BoolArray]:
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
    _check_masses(ms, mm, slave, n1, n2, xs, xm)
    status = _slide_line_kernel(xs, vs, ms, xm, vm, mm, slave, seg_nodes, segment, energy,
                                approaching, 0.0 if dt is None else float(dt))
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


# --------------------------------------------------------------------------------------------
# Particles against FE segments: the compiled pass of the coupled method's slide lines
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, error_model="numpy")
def shifted_segments(xn, seg, R):  # pragma: no cover
    """Segments pushed out along their outward normal by R (m): the surface a particle
    centre of radius ≤ R touches. Returns (length (S,), normal (S, 2), end points (2S, 2):
    node-1 ends then node-2 ends, midpoints (S, 2))."""
    ns = seg.shape[0]
    length = np.empty(ns)
    nrm = np.empty((ns, 2))
    ends = np.empty((2 * ns, 2))
    mid = np.empty((ns, 2))
    for k in range(ns):
        a, b = seg[k, 0], seg[k, 1]
        tx, ty = xn[b, 0] - xn[a, 0], xn[b, 1] - xn[a, 1]
        L = np.hypot(tx, ty)
        length[k] = L
        nx, ny = ty / L, -tx / L
        nrm[k, 0], nrm[k, 1] = nx, ny
        ends[k, 0], ends[k, 1] = xn[a, 0] + R * nx, xn[a, 1] + R * ny
        ends[ns + k, 0], ends[ns + k, 1] = xn[b, 0] + R * nx, xn[b, 1] + R * ny
        mid[k, 0] = 0.5 * (ends[k, 0] + ends[ns + k, 0])
        mid[k, 1] = 0.5 * (ends[k, 1] + ends[ns + k, 1])
    return length, nrm, ends, mid


@numba.njit(cache=True)
def _particle_contacts(ps, ks, px, s2, shifted, reach, R, xi_tol):  # pragma: no cover
    """The search part of ``Simulation._slide_lines`` after the candidate pairs: per
    particle the penetrated pushed-out segment of least depth (:func:`_best_contacts` with
    the depth limit 2R and no slave node), whether any particle has one, and the particles
    whose distance alone does not decide the contact (a hit deeper than R or than its own
    radius outside the segment: these need the in-cell test). Returns
    (best_k, best_d, any_hit, ask)."""
    ns = s2.shape[0]
    dmax = np.full(ns, 2.0 * R)
    best_k, _, best_d = _best_contacts(ps, ks, px, s2, shifted, dmax, xi_tol,
                                       np.full(px.shape[0], -1, dtype=np.int64))
    any_hit = False
    ask = np.empty(best_k.shape[0], dtype=np.int64)
    k = 0
    for i in range(best_k.shape[0]):
        if best_k[i] >= 0:
            any_hit = True
            if not ((best_d[i] - R <= 0.0) and (best_d[i] >= R - reach[i])):
                ask[k] = i
                k += 1
    return best_k, best_d, any_hit, ask[:k].copy()


@numba.njit(cache=True)
def _particle_slide_pass(ps, ks, px, pv, pm, s2, shifted, reach, R, xi_tol, fx, fv, cells,
                         active, fixed, wall_p, wall_n, xn, vn, mn, seg, nrm, move_positions,
                         local, pos):  # pragma: no cover
    """One rank's whole particle slide-line pass after the candidate pairs, in one call:
    :func:`_particle_contacts`, the in-cell test of the particles it asks about
    (:func:`points_in_active_cells`), :func:`_particle_slide_kernel`, and, when the pairs
    were applied, the gathered nodes written back into the FE arrays ``fx``, ``fv`` (rows
    ``local`` from ``pos``) with the held components zeroed (:func:`write_back_nodes`).
    Returns (status, slave particles, segments, energy per
    pair) as the slide kernel does, status −3 for no contact at all (nothing changed)."""
    best_k, best_d, any_hit, ask = _particle_contacts(ps, ks, px, s2, shifted, reach, R,
                                                      xi_tol)
    if not any_hit:
        return -3, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    inside = np.zeros(px.shape[0], dtype=np.bool_)
    if ask.shape[0] > 0:
        got = points_in_active_cells(np.ascontiguousarray(px[ask]), fx, cells, active)
        for k in range(ask.shape[0]):
            inside[ask[k]] = got[k]
    status, sl, sg, energy = _particle_slide_kernel(px, pv, pm, reach, R, best_k, best_d,
                                                    inside, wall_p, wall_n, xn, vn, mn, seg,
                                                    nrm, move_positions)
    if status == -1 and sl.shape[0] > 0:
        write_back_nodes(fx, fv, xn, vn, local, pos, fixed)
    return status, sl, sg, energy


@numba.njit(cache=True)
def _particle_slide_step(rows, seg, fx, fv, fm, px, pv, pm, reach, R, xi_tol, cells, active,
                         fixed, wall_p, wall_n, move_positions, local, pos, same, xa0, xb0,
                         r_build, skin, pa, pb):  # pragma: no cover
    """One rank's whole particle slide-line step (``Simulation._slide_lines`` after the
    surface is known) in one call: the surface nodes gathered from the FE arrays (rows
    ``rows`` of ``fx``, ``fv``, ``fm``, as :meth:`NodeExchange.gather` on one rank), the
    segments pushed out by R (:func:`shifted_segments`), the zero-length check, the search
    radius (:func:`contact_search_radius` with the depth limit 2R), the candidate pairs from
    the Verlet list whose state is (same, xa0, xb0, r_build, skin, pa, pb)
    (:func:`_verlet_candidates` over the particles and the pushed-out midpoints) and
    :func:`_particle_slide_pass`. Each step as the separate calls do it, so the same bits.

    Returns (bad, status, sl, sg, energy, rebuilt, pa, pb, xa0, xb0, r_build): ``bad`` the
    first segment of zero (or NaN) length, −1 if none (then nothing else was done: status
    −3, the list untouched); status, slave particles and segments as the pass returns them;
    ``energy`` the sum of the pairs' energies as NumPy's ``sum`` gives it
    (:func:`booked_sum`); and the list's state after the call (``rebuilt``: new pairs and
    reference positions).
    """
    nn = rows.shape[0]
    xn = np.empty((nn, 2))
    vn = np.empty((nn, 2))
    mn = np.empty(nn)
    for i in range(nn):
        r = rows[i]
        xn[i, 0], xn[i, 1] = fx[r, 0], fx[r, 1]
        vn[i, 0], vn[i, 1] = fv[r, 0], fv[r, 1]
        mn[i] = fm[r]
    length, nrm, shifted, mid = shifted_segments(xn, seg, R)
    ns = seg.shape[0]
    no = np.zeros(0, dtype=np.int64)
    lmax = -np.inf
    for k in range(ns):
        if not length[k] > 0.0:
            return k, -3, no, no, 0.0, False, pa, pb, xa0, xb0, r_build
        lmax = max(lmax, length[k])
    radius = np.hypot((0.5 + xi_tol) * lmax, 2.0 * R) * (1.0 + 1e-12)
    rebuilt, pa, pb, xa0, xb0, r_build = _verlet_candidates(px, mid, radius, same, xa0, xb0,
                                                            r_build, skin, pa, pb)
    s2 = np.empty((ns, 2), dtype=np.int64)
    for k in range(ns):
        s2[k, 0], s2[k, 1] = k, ns + k
    status, sl, sg, energy = _particle_slide_pass(
        pa, pb, px, pv, pm, s2, shifted, reach, R, xi_tol, fx, fv, cells, active, fixed,
        wall_p, wall_n, xn, vn, mn, seg, nrm, move_positions, local, pos)
    return (-1, status, sl, sg, booked_sum(energy), rebuilt, pa, pb, xa0, xb0, r_build)


@numba.njit(cache=True)
def _verlet_candidates(xa, xb, radius, same, xa0, xb0, r_build, skin, pa, pb
                       ):  # pragma: no cover
    """:meth:`VerletPairs.pairs` in compiled form, on the list's state passed in
    (:meth:`VerletPairs.state`: ``same`` whether the caller's key is the list's, the
    reference positions, the build radius, the pairs): the pairs are kept while both set
    sizes are the same and radius + the largest displacements of the two sets since the build
    ≤ ``r_build``; otherwise rebuilt within (1 + skin) radius. Returns (rebuilt, pa, pb,
    xa0, xb0, r_build), the state after the call (:meth:`VerletPairs.adopt` takes a
    rebuilt one)."""
    if same and xa.shape[0] == xa0.shape[0] and xb.shape[0] == xb0.shape[0]:
        da = _max_displacement(xa, xa0)
        db = _max_displacement(xb, xb0)
        if radius + da + db <= r_build:
            return False, pa, pb, xa0, xb0, r_build
    r_build = (1.0 + skin) * radius
    if xa.shape[0] > 0 and xb.shape[0] > 0 and radius > 0.0:
        pa, pb = pairs_within(xa, xb, r_build)
    else:
        pa, pb = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return True, pa, pb, xa.copy(), xb.copy(), r_build


@numba.njit(cache=True)
def booked_sum(a):  # pragma: no cover
    """Σ a of a contiguous 1-D float64 array as NumPy 1.x's ``a.sum()`` adds: from 0.0,
    chunk by chunk of its buffer size (8192), each with :func:`_pairwise_sum` (NumPy ≥ 2.3
    adds a long array in one pairwise pass, which differs in the last bits above 8192
    terms). Both slide-line paths book their energy with it, so they agree on any NumPy."""
    res = 0.0
    for lo in range(0, a.shape[0], 8192):
        res += _pairwise_sum(a, lo, min(8192, a.shape[0] - lo))
    return res


@numba.njit(cache=True)
def _pairwise_sum(a, lo, n):  # pragma: no cover
    """Σ a[lo:lo + n] with NumPy's pairwise summation: runs of < 8 in order, blocks of
    ≤ 128 in 8 interleaved partial sums, longer runs split in halves (multiples of 8)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        while i < n - n % 8:
            j = lo + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise_sum(a, lo, n2) + _pairwise_sum(a, lo + n2, n - n2)


@numba.njit(cache=True)
def write_back_nodes(fx, fv, xn, vn, local, pos, fixed):  # pragma: no cover
    """Gathered node positions and velocities back into the FE arrays (rows ``local`` from
    rows ``pos``, as :meth:`NodeExchange.scatter`), then the held components of ``fv``
    (mask ``fixed``) zeroed: the end of a slide-line correction."""
    for k in range(local.shape[0]):
        for j in range(2):
            fx[local[k], j] = xn[pos[k], j]
            fv[local[k], j] = vn[pos[k], j]
    for a in range(fixed.shape[0]):
        for j in range(2):
            if fixed[a, j]:
                fv[a, j] = 0.0


@numba.njit(cache=True)
def _particle_slide_kernel(px, pv, pm, reach, R, best_k, best_d, inside, wall_p, wall_n,
                           xn, vn, mn, seg, nrm, move_positions):  # pragma: no cover
    """The particle slide-line pass after the search (see ``Simulation._slide_lines``).

    A particle with a penetrated pushed-out segment ``best_k`` (depth ``best_d`` below it)
    is in contact when its centre is within its own radius outside the segment, or when it
    lies inside an active cell. Each such pair gets its slave, the particle's centre moved
    in by its radius (mass ∞ if the particle touches a wall), and the pairs are corrected in
    particle order by :func:`_slide_line_kernel`. Velocities of particles and nodes are
    updated in place, and positions too if ``move_positions``.

    Returns (status, slave particles, segments, energy per pair): status −1 if applied;
    k ≥ 0 if pair k has a mass ≤ 0 or NaN (or all three infinite), nothing modified; −2 − k
    if pair k is degenerate (pairs before it applied).
    """
    n = px.shape[0]
    count = 0
    for p in range(n):
        k = best_k[p]
        if k >= 0 and ((best_d[p] - R <= 0.0 and best_d[p] >= R - reach[p]) or inside[p]):
            count += 1
    sl = np.empty(count, dtype=np.int64)
    sg = np.empty(count, dtype=np.int64)
    c = 0
    for p in range(n):
        k = best_k[p]
        if k >= 0 and ((best_d[p] - R <= 0.0 and best_d[p] >= R - reach[p]) or inside[p]):
            sl[c] = p
            sg[c] = k
            c += 1
    xs = np.empty((count, 2))
    vs = np.empty((count, 2))
    ms = np.empty(count)
    for c in range(count):
        p, k = sl[c], sg[c]
        xs[c, 0] = px[p, 0] - reach[p] * nrm[k, 0]
        xs[c, 1] = px[p, 1] - reach[p] * nrm[k, 1]
        vs[c, 0], vs[c, 1] = pv[p, 0], pv[p, 1]
        on = False
        for w in range(wall_p.shape[0]):
            gap = ((px[p, 0] - wall_p[w, 0]) * wall_n[w, 0]
                   + (px[p, 1] - wall_p[w, 1]) * wall_n[w, 1] - reach[p])
            if gap <= 1e-9 * reach[p]:
                on = True
        ms[c] = np.inf if on else pm[p]
    energy = np.zeros(count)
    for c in range(count):  # the zero-mass guard, before anything is modified
        a, b = seg[sg[c], 0], seg[sg[c], 1]
        m1, m2 = mn[a], mn[b]
        if (not ms[c] > 0.0 or not m1 > 0.0 or not m2 > 0.0
                or (np.isinf(ms[c]) and np.isinf(m1) and np.isinf(m2))):
            return c, sl, sg, energy
    xm = xn if move_positions else xn.copy()
    approaching = np.zeros(count, dtype=np.bool_)
    status = _slide_line_kernel(xs, vs, ms, xm, vn, mn, np.arange(count), seg, sg, energy,
                                approaching, 0.0)
    if status != _OK:
        return -2 - status, sl, sg, energy
    for c in range(count):
        p, k = sl[c], sg[c]
        pv[p, 0], pv[p, 1] = vs[c, 0], vs[c, 1]
        if move_positions:
            px[p, 0] = xs[c, 0] + reach[p] * nrm[k, 0]
            px[p, 1] = xs[c, 1] + reach[p] * nrm[k, 1]
    return _OK, sl, sg, energy


# --------------------------------------------------------------------------------------------
# Rigid wall
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def wall_velocity_constraint(x, v_old, v, mass, dt, reach, n_owned, wall_p,
                             wall_n):  # pragma: no cover
    """Rigid frictionless walls on point velocities (push, never pull), in place.

    For each wall (point ``wall_p[w]``, unit normal ``wall_n[w]`` into the allowed side),
    a point (a node, or a particle centre ``reach[i]`` from its surface; ``reach`` empty for
    0) that would cross it in this step gets the normal velocity that puts it on the wall:
    gap = max((x − p)·n − reach, 0), v·n ≥ −gap/dt. Returns the work the walls take out
    of the first ``n_owned`` points, −Σ m Δv·(vⁿ⁻½ + vⁿ⁺½)/2, J.
    """
    removed = 0.0
    for w in range(wall_p.shape[0]):
        nx, ny = wall_n[w, 0], wall_n[w, 1]
        for i in range(x.shape[0]):
            r = reach[i] if reach.shape[0] else 0.0
            gap = max((x[i, 0] - wall_p[w, 0]) * nx + (x[i, 1] - wall_p[w, 1]) * ny - r, 0.0)
            vn = v[i, 0] * nx + v[i, 1] * ny
            limit = -gap / dt
            if vn < limit:
                dvx, dvy = (limit - vn) * nx, (limit - vn) * ny
                v[i, 0] += dvx
                v[i, 1] += dvy
                if i < n_owned:
                    removed -= mass[i] * (dvx * 0.5 * (v_old[i, 0] + v[i, 0])
                                          + dvy * 0.5 * (v_old[i, 1] + v[i, 1]))
    return removed


def rigid_wall_correct(x: npt.ArrayLike, v: npt.ArrayLike, m: npt.ArrayLike,
                       point: npt.ArrayLike, normal: npt.ArrayLike) -> WallResult:
    """Planar, frictionless rigid wall (an infinite-mass master, ALGORITHM.md §5.2).

    The wall is the line through ``point`` with unit normal n̂ = normal/|normal| pointing
    into the allowed half-plane. A point with d = (x − point)·n̂ < 0 is behind the wall: it
    is put back on the plane (x′ = x − d n̂) and, if it approaches (v·n̂ < 0), its normal
    velocity is set to zero (v′ = v − (v·n̂) n̂), removing ΔE = ½ m (v·n̂)². This is the
    m₁, m₂ → ∞ limit of :func:`slide_line_correct`. A point behind the wall that moves
    away keeps its velocity (never pull); a point on or in front of the plane is untouched.

    Args:
        x: (N, 2) positions, m.
        v: (N, 2) velocities, m/s.
        m: (N,) masses, kg (only used for the energy).
        point: (2,) a point of the wall plane, m.
        normal: (2,) wall normal towards the allowed side (any length > 0).

    Returns:
        :class:`WallResult` (new arrays) with the (N,) removed kinetic energy, J.
    """
    x_ = np.array(x, dtype=np.float64).reshape(-1, 2)
    v_ = np.array(v, dtype=np.float64).reshape(-1, 2)
    nrm = np.asarray(normal, dtype=np.float64)
    length = np.hypot(nrm[0], nrm[1])
    if not length > 0.0:
        raise ValueError(f"rigid wall: normal {nrm.tolist()} has no direction")
    nrm = nrm / length
    d = (x_ - np.asarray(point, dtype=np.float64)) @ nrm
    vn = v_ @ nrm
    contact = d < 0.0
    push = contact & (vn < 0.0)
    x_[contact] -= d[contact, None] * nrm
    v_[push] -= vn[push, None] * nrm
    with np.errstate(invalid="ignore"):  # inf mass · 0 on untouched points is discarded
        energy = np.where(push, 0.5 * np.broadcast_to(m, d.shape) * vn * vn, 0.0)
    return WallResult(x_, v_, energy, contact)


# --------------------------------------------------------------------------------------------
# Geometry: segments, contact search
# --------------------------------------------------------------------------------------------


def _segment_vectors(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike) -> Array:
    """(S, 2) node 2 − node 1 of each segment, m."""
    seg = np.asarray(seg_nodes, dtype=np.int64).reshape(-1, 2)
    xn = np.asarray(node_x, dtype=np.float64)
    return xn[seg[:, 1]] - xn[seg[:, 0]]


def segment_lengths(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike) -> Array:
    """(S,) lengths of segments (node 1 → node 2), m: the length of :func:`segment_geometry`
    without its tangents and normals."""
    t = _segment_vectors(seg_nodes, node_x)
    return np.hypot(t[:, 0], t[:, 1])


def segment_geometry(seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike
                     ) -> tuple[Array, Array, Array]:
    """Length, unit tangent and outward unit normal of oriented segments.

    Args:
        seg_nodes: (S, 2) node indices, node 1 → node 2, master body on the left.
        node_x: (Nn, 2) node positions, m.

    Returns:
        ``(length, tangent, normal)``: (S,) m, (S, 2), (S, 2) with n = (τ_y, −τ_x).
    """
    t = _segment_vectors(seg_nodes, node_x)
    length = np.hypot(t[:, 0], t[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = t / length[:, None]
    return length, tau, np.stack([tau[:, 1], -tau[:, 0]], axis=1)


def find_contacts(slave_x: npt.ArrayLike, seg_nodes: npt.ArrayLike, node_x: npt.ArrayLike,
                  *, depth_fraction: float = DEPTH_FRACTION_DEFAULT,
                  max_depth: float | None = None, xi_tol: float = XI_TOL_DEFAULT,
                  slave_node: npt.ArrayLike | None = None,
                  candidates: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
                  seg_length: npt.ArrayLike | None = None) -> Contacts:
    """Penetrating slave points vs master segments (spatial search, not all pairs).

    A slave p penetrates segment k (x₁ → x₂, length L, outward normal n) when
    −xi_tol ≤ ξ = (p − x₁)·τ/L ≤ 1 + xi_tol and −D_k ≤ d = (p − x₁)·n < 0, with the depth limit
    D_k = ``max_depth`` if given, else ``depth_fraction`` · L_k (so points near the far side of
    a thin body are not grabbed). Candidates come from a k-d tree over segment midpoints and
    slaves with the radius that bounds such a point's distance to the midpoint,
    √(((½ + xi_tol) L_max)² + D_max²). A slave behind several segments keeps the one with the
    smallest depth (ties: lowest segment index). ξ is returned clipped to [0, 1].

    Args:
        slave_x: (Ns, 2) slave positions, m.
        seg_nodes: (S, 2) segments, node 1 → node 2, master body on the left.
        node_x: (Nn, 2) master node positions, m.
        depth_fraction: depth limit as a fraction of each segment's length, 1.
        max_depth: absolute depth limit, m (overrides ``depth_fraction``).
        xi_tol: tolerance on ξ ∈ [0, 1], 1.
        slave_node: (Ns,) optional node index of each slave in ``node_x`` (−1 for none); a
            slave is never paired with a segment it is an end node of.
        candidates: (slave indices, segment indices) of candidate pairs that include every
            penetrating pair (e.g. from :class:`VerletPairs` with
            :func:`contact_search_radius`), instead of the k-d tree search.
        seg_length: (S,) the segments' lengths at ``node_x`` if the caller has them (m).

    Returns:
        :class:`Contacts`, one row per penetrating slave, sorted by slave index.
    """
    xsl = np.asarray(slave_x, dtype=np.float64).reshape(-1, 2)
    seg = np.asarray(seg_nodes, dtype=np.int64).reshape(-1, 2)
    xn = np.asarray(node_x, dtype=np.float64).reshape(-1, 2)
    if xsl.shape[0] == 0 or seg.shape[0] == 0:
        return Contacts(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    length = (segment_lengths(seg, xn) if seg_length is None
              else np.asarray(seg_length, dtype=np.float64))
    if length.shape != (seg.shape[0],):
        raise ValueError(f"find_contacts: seg_length has shape {length.shape}, "
                         f"expected ({seg.shape[0]},)")
    if not np.all(length > 0.0):
        k = int(np.flatnonzero(~(length > 0.0))[0])
        raise ValueError(f"find_contacts: segment {k} (nodes {seg[k].tolist()}) has zero length")
    dmax = np.full(seg.shape[0], max_depth) if max_depth is not None else depth_fraction * length
    if candidates is None:
        radius = contact_search_radius(length, dmax, xi_tol)
        mid = 0.5 * (xn[seg[:, 0]] + xn[seg[:, 1]])
        cand = cKDTree(mid).sparse_distance_matrix(cKDTree(xsl), radius, output_type="ndarray")
        ps, ks = cand["j"].astype(np.int64), cand["i"].astype(np.int64)
    else:
        ps, ks = (np.asarray(a, dtype=np.int64) for a in candidates)
    sn = (np.full(xsl.shape[0], -1, dtype=np.int64) if slave_node is None
          else np.asarray(slave_node, dtype=np.int64))
    best_k, best_xi, best_d = _best_contacts(ps, ks, xsl, seg, xn, dmax, float(xi_tol), sn)
    hit = np.flatnonzero(best_k >= 0)
    # ξ clipped to [0, 1] (np.clip's scalar checks cost more than the clip here)
    xi = np.minimum(np.maximum(best_xi[hit], 0.0), 1.0)
    return Contacts(hit, best_k[hit], xi, best_d[hit])


def contact_search_radius(length: Array, dmax: Array, xi_tol: float = XI_TOL_DEFAULT) -> float:
    """Distance from a segment's midpoint within which every slave that penetrates it lies
    (:func:`find_contacts`): √(((½ + xi_tol) L_max)² + D_max²), m."""
    if length.size == 0:
        return 0.0
    return float(np.hypot((0.5 + xi_tol) * length.max(), dmax.max())) * (1.0 + 1e-12)


@numba.njit(cache=True)
def _best_contacts(ps, ks, xsl, seg, xn, dmax, xi_tol, slave_node):  # pragma: no cover
    """Over candidate pairs (ps[c], ks[c]): per slave the penetrated segment of least depth
    (ties: lowest segment index); best_k = −1 where none."""
    ns = xsl.shape[0]
    best_k = np.full(ns, -1, dtype=np.int64)
    best_xi = np.zeros(ns)
    best_d = np.full(ns, np.inf)
    for c in range(ps.shape[0]):
        p, k = ps[c], ks[c]
        a, b = seg[k, 0], seg[k, 1]
        if slave_node[p] == a or slave_node[p] == b:
            continue
        tx, ty = xn[b, 0] - xn[a, 0], xn[b, 1] - xn[a, 1]
        length = np.hypot(tx, ty)
        tx, ty = tx / length, ty / length
        rx, ry = xsl[p, 0] - xn[a, 0], xsl[p, 1] - xn[a, 1]
        xi = (rx * tx + ry * ty) / length
        d = rx * ty - ry * tx  # n = (τ_y, −τ_x)
        if xi < -xi_tol or xi > 1.0 + xi_tol or not d < 0.0 or -d > dmax[k]:
            continue
        depth = -d
        if depth < best_d[p] or (depth == best_d[p] and k < best_k[p]):
            best_k[p], best_xi[p], best_d[p] = k, xi, depth
    return best_k, best_xi, best_d


class VerletPairs:
    """Candidate pairs between two moving point sets with a Verlet skin.

    :meth:`pairs` returns index pairs (a, b) that include every pair with
    |x_a − x_b| < radius. At a build they are the pairs within (1 + skin)·radius; the list is
    reused while radius + d_a + d_b ≤ the build radius, d_a and d_b bounds on how far the
    points of each set moved since the build (by default the largest displacement of the
    points given), and the caller's ``key`` and both set sizes are unchanged.
    Rank-local: no communication.
    """

    def __init__(self, skin: float = 0.25):
        if not skin >= 0.0:
            raise ValueError(f"VerletPairs: 'skin' must be >= 0, got {skin!r}")
        self.skin = float(skin)
        self.n_builds = 0
        self._key = None
        self._radius = -1.0
        self._xa0 = self._xb0 = np.zeros((0, 2))
        self.a = self.b = np.zeros(0, dtype=np.int64)

    def pairs(self, xa: Array, xb: Array, radius: float, key=None,
              moved_b: float | None = None) -> tuple[IntArray, IntArray]:
        """Candidate pairs; ``moved_b`` overrides the displacement bound of set b (m)."""
        same = (key == self._key and xa.shape == self._xa0.shape
                and xb.shape == self._xb0.shape)
        if same:
            da = _max_displacement(xa, self._xa0)
            db = _max_displacement(xb, self._xb0) if moved_b is None else moved_b
            if radius + da + db <= self._radius:
                return self.a, self.b
        self._radius = (1.0 + self.skin) * radius
        if xa.shape[0] and xb.shape[0] and radius > 0.0:
            self.a, self.b = pairs_within(np.ascontiguousarray(xa, dtype=np.float64),
                                          np.ascontiguousarray(xb, dtype=np.float64),
                                          self._radius)
        else:
            self.a = self.b = np.zeros(0, dtype=np.int64)
        self._xa0, self._xb0 = xa.copy(), xb.copy()
        self._key = key
        self.n_builds += 1
        return self.a, self.b

    def state(self, key) -> tuple:
        """The list's state for a compiled :meth:`pairs` (:func:`_verlet_candidates`):
        (whether ``key`` is the list's, reference positions of sets a and b, build radius,
        skin, pairs a, pairs b)."""
        return key == self._key, self._xa0, self._xb0, self._radius, self.skin, self.a, self.b

    def adopt(self, key, a: IntArray, b: IntArray, xa0: Array, xb0: Array,
              radius: float) -> None:
        """Take a list that :func:`_verlet_candidates` rebuilt (pairs, reference positions,
        build radius) for ``key``: as if :meth:`pairs` had built it."""
        self.a, self.b, self._xa0, self._xb0, self._radius = a, b, xa0, xb0, radius
        self._key = key
        self.n_builds += 1


@numba.njit(cache=True)
def pairs_within(xa, xb, r):  # pragma: no cover
    """All index pairs (a, b) with |xa[a] − xb[b]| ≤ r, ordered by b, then by xa's first
    coordinate: a sweep over ``xa`` sorted by that coordinate, once to count, once to fill."""
    order = np.argsort(xa[:, 0], kind="mergesort")
    xs = xa[order, 0]
    r2 = r * r
    pa = np.empty(0, dtype=np.int64)
    pb = np.empty(0, dtype=np.int64)
    for fill in (False, True):
        k = 0
        for b in range(xb.shape[0]):
            bx, by = xb[b, 0], xb[b, 1]
            for j in range(np.searchsorted(xs, bx - r),
                           np.searchsorted(xs, bx + r, side="right")):
                a = order[j]
                dx, dy = xa[a, 0] - bx, xa[a, 1] - by
                if dx * dx + dy * dy <= r2:
                    if fill:
                        pa[k], pb[k] = a, b
                    k += 1
        if not fill:
            pa = np.empty(k, dtype=np.int64)
            pb = np.empty(k, dtype=np.int64)
    return pa, pb


@numba.njit(cache=True)
def _max_displacement(x, x0):  # pragma: no cover
    """max |x − x0| over the rows (0 for none), m."""
    d2 = 0.0
    for i in range(x.shape[0]):
        dx, dy = x[i, 0] - x0[i, 0], x[i, 1] - x0[i, 1]
        d2 = max(d2, dx * dx + dy * dy)
    return np.sqrt(d2)


@numba.njit(cache=True)
def points_in_cells(pts, x, cells, pt, cell, tol=-1e-12):  # pragma: no cover
    """Whether each point lies in (or on) one of the triangles (node positions ``x``,
    vertices ``cells``) it is paired with in the candidate pairs (pt[k], cell[k])
    (barycentric test, tolerance ``tol``)."""
    inside = np.zeros(pts.shape[0], dtype=np.bool_)
    for k in range(pt.shape[0]):
        p, c = pt[k], cell[k]
        if inside[p]:
            continue
        ax, ay = x[cells[c, 0], 0], x[cells[c, 0], 1]
        bx, by = x[cells[c, 1], 0], x[cells[c, 1], 1]
        cx, cy = x[cells[c, 2], 0], x[cells[c, 2], 1]
        px, py = pts[p, 0], pts[p, 1]
        d = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / d
        l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / d
        if l1 >= tol and l2 >= tol and 1.0 - l1 - l2 >= tol:
            inside[p] = True
    return inside


@numba.njit(cache=True)
def points_in_active_cells(pts, x, cells, active, tol=-1e-12):  # pragma: no cover
    """Whether each point lies in (or on) an active triangle: :func:`points_in_cells` with
    every active cell a candidate, found by sweeping each cell's bounding box over the
    points sorted by their first coordinate (O(cells · log points + matches))."""
    k = pts.shape[0]
    inside = np.zeros(k, dtype=np.bool_)
    if k == 0:
        return inside
    order = np.argsort(pts[:, 0])
    xs = pts[order, 0]
    pair_pt = np.zeros(1, dtype=np.int64)
    pair_cell = np.zeros(1, dtype=np.int64)
    for c in range(cells.shape[0]):
        if not active[c]:
            continue
        a, b, d = cells[c, 0], cells[c, 1], cells[c, 2]
        x0 = min(x[a, 0], x[b, 0], x[d, 0])
        x1 = max(x[a, 0], x[b, 0], x[d, 0])
        y0 = min(x[a, 1], x[b, 1], x[d, 1])
        y1 = max(x[a, 1], x[b, 1], x[d, 1])
        pad = 1e-9 * max(x1 - x0, y1 - y0)
        lo = np.searchsorted(xs, x0 - pad)
        hi = np.searchsorted(xs, x1 + pad, side="right")
        for q in range(lo, hi):
            p = order[q]
            if inside[p] or pts[p, 1] < y0 - pad or pts[p, 1] > y1 + pad:
                continue
            pair_pt[0], pair_cell[0] = p, c
            if points_in_cells(pts, x, cells, pair_pt, pair_cell, tol)[p]:
                inside[p] = True
    return inside


@numba.njit(cache=True)
def any_point_within(q, pts, dist):  # pragma: no cover
    """For each query point q[i]: is some point of ``pts`` closer than ``dist`` (m)?

    A few points are tested directly. Otherwise the points are binned (a counting sort) in
    square cells of side a hair over ``dist`` (so a point within ``dist`` is never two cells
    away after rounding) and each query looks at the 3 × 3 cells around its own:
    O(q + pts + matches) for a cloud that fills its bounding box, strip-like or not (a
    sweep along one coordinate degrades to O(q · pts) when the points crowd into a strip,
    as the particles of a crater do along the axis). Where that grid would need more than
    ~4 cells a point (``dist`` small against the spacing, or a far outlier stretching the
    box) the sweep (:func:`_any_point_within_sweep`) is used, and likewise for points
    with a non-finite coordinate."""
    k, m = q.shape[0], pts.shape[0]
    out = np.zeros(k, dtype=np.bool_)
    if k == 0 or m == 0 or not dist > 0.0:
        return out
    d2 = dist * dist
    if m <= 16:
        for i in range(k):
            for p in range(m):
                dx, dy = pts[p, 0] - q[i, 0], pts[p, 1] - q[i, 1]
                if dx * dx + dy * dy < d2:
                    out[i] = True
                    break
        return out
    x0, x1 = pts[:, 0].min(), pts[:, 0].max()
    y0, y1 = pts[:, 1].min(), pts[:, 1].max()
    if not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(y0) and np.isfinite(y1)):
        return _any_point_within_sweep(q, pts, dist)
    nx, ny, x0, y0, side = _grid_shape(pts, dist * (1.0 + 1e-9))
    if float(nx) * float(ny) > 4.0 * m + 16.0:
        return _any_point_within_sweep(q, pts, dist)
    _, _, start, members = _bin_points(pts, nx, ny, x0, y0, side)
    for i in range(k):
        fx, fy = (q[i, 0] - x0) / side, (q[i, 1] - y0) / side
        if -2.0 < fx < nx + 1.0 and -2.0 < fy < ny + 1.0:  # else ≥ one cell (dist) away
            out[i] = _near_binned(pts, start, members, nx, ny, int(np.floor(fx)),
                                  int(np.floor(fy)), q[i, 0], q[i, 1], d2)
    return out


@numba.njit(cache=True)
def _near_binned(pts, start, members, nx, ny, cx, cy, qx, qy, d2):  # pragma: no cover
    """Is a point of ``pts`` in the 3 × 3 cells around (cx, cy) closer than √d2 to
    (qx, qy)? (The grid of :func:`any_point_within`.)"""
    for bx in range(max(cx - 1, 0), min(cx + 1, nx - 1) + 1):
        for by in range(max(cy - 1, 0), min(cy + 1, ny - 1) + 1):
            b = bx * ny + by
            for j in range(start[b], start[b + 1]):
                p = members[j]
                dx, dy = pts[p, 0] - qx, pts[p, 1] - qy
                if dx * dx + dy * dy < d2:
                    return True
    return False


@numba.njit(cache=True)
def _any_point_within_sweep(q, pts, dist):  # pragma: no cover
    """:func:`any_point_within` by a sweep over the points sorted by their first coordinate
    (O((q + pts) log pts + q · strip)); the reference of the binned search."""
    k = q.shape[0]
    out = np.zeros(k, dtype=np.bool_)
    if k == 0 or pts.shape[0] == 0:
        return out
    order = np.argsort(pts[:, 0])
    xs = pts[order, 0]
    for i in range(k):
        out[i] = _near_sorted(pts, order, xs, q[i, 0], q[i, 1], dist)
    return out


@numba.njit(cache=True)
def _near_sorted(pts, order, xs, qx, qy, dist):  # pragma: no cover
    """Is a point of ``pts`` closer than ``dist`` to (qx, qy)? ``order`` sorts the points by
    their first coordinate, ``xs`` = those coordinates in that order."""
    d2 = dist * dist
    for j in range(np.searchsorted(xs, qx - dist), np.searchsorted(xs, qx + dist, side="right")):
        p = order[j]
        dx, dy = pts[p, 0] - qx, pts[p, 1] - qy
        if dx * dx + dy * dy < d2:
            return True
    return False


@numba.njit(cache=True)
def _near_scan(pts, qx, qy, dist):  # pragma: no cover
    """:func:`_near_sorted` without the sort: the points with qx − dist ≤ x ≤ qx + dist
    (the range the sorted search scans) and closer than ``dist``, by a scan over all."""
    d2 = dist * dist
    lo, hi = qx - dist, qx + dist
    for p in range(pts.shape[0]):
        if lo <= pts[p, 0] <= hi:
            dx, dy = pts[p, 0] - qx, pts[p, 1] - qy
            if dx * dx + dy * dy < d2:
                return True
    return False


@numba.njit(cache=True)
def sliding_surface_candidates(cand, cells, x, flagged, wall_p, wall_n, wall_tol, px,
                               dist, scan_below=5):  # pragma: no cover
    """Which of the cells ``cand`` have an edge (two nodes) on a sliding surface (paper
    §3.1): a node is on it when ``flagged`` (shared with a converted cell, or in contact
    with another body), within ``wall_tol`` of a wall, or closer than ``dist`` to a
    particle ``px``. Each node is classified once (a sorted sweep over the particles, or
    for fewer than ``scan_below`` cells, the usual few, a scan of the same range without
    the sort: the same answer); the compiled form of ``conversion.sliding_surface_cells``
    over ``Simulation._surface_nodes`` for the candidate cells."""
    state = np.zeros(x.shape[0], dtype=np.int8)  # 0 unknown, 1 on the surface, 2 not
    scan = cand.shape[0] < scan_below
    if scan:
        order, xs = np.zeros(0, dtype=np.int64), np.zeros(0)
    else:
        order = np.argsort(px[:, 0])
        xs = px[order, 0]
    out = np.zeros(cand.shape[0], dtype=np.bool_)
    for k in range(cand.shape[0]):
        count = 0
        for a in range(3):
            nd = cells[cand[k], a]
            if state[nd] == 0:
                on = flagged[nd]
                for w in range(wall_p.shape[0]):
                    if ((x[nd, 0] - wall_p[w, 0]) * wall_n[w, 0]
                            + (x[nd, 1] - wall_p[w, 1]) * wall_n[w, 1] <= wall_tol):
                        on = True
                if not on:
                    if scan:
                        on = _near_scan(px, x[nd, 0], x[nd, 1], dist)
                    else:
                        on = _near_sorted(px, order, xs, x[nd, 0], x[nd, 1], dist)
                state[nd] = 1 if on else 2
            if state[nd] == 1:
                count += 1
        out[k] = count >= 2
    return out


def boundary_segments(cells: npt.ArrayLike, active: npt.ArrayLike | None = None,
                      x: npt.ArrayLike | None = None) -> IntArray:
    """Oriented boundary edges of the active region of a triangle mesh.

    An edge is on the boundary when exactly one active cell uses it. Each edge is returned in
    the orientation it has in that cell. For counter-clockwise cells the region lies on the
    left of a → b, so the outward normal is (x_b − x_a) rotated by −90°: n ∝ (Δy, −Δx), the
    convention of :func:`slide_line_correct` and :func:`find_contacts`. If ``x`` is given,
    clockwise cells (negative signed area) are flipped first, so any mesh (e.g. DOLFINx's
    ordering) gives outward normals.

    Args:
        cells: (n, 3) vertex indices of the triangles.
        active: (n,) mask of active cells (default: all).
        x: (Nn, 2) vertex positions, m, to orient the cells counter-clockwise.

    Returns:
        (S, 2) int64 boundary segments a → b, sorted by (min, max) vertex index.
    """
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    if active is not None:
        c = c[np.asarray(active, dtype=bool)]
    if x is not None:
        xv = np.asarray(x, dtype=np.float64)
        e1 = xv[c[:, 1]] - xv[c[:, 0]]
        e2 = xv[c[:, 2]] - xv[c[:, 0]]
        cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0.0
        c = c.copy()
        c[cw] = c[cw][:, ::-1]
    if c.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    edges = c[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    key = lo * (int(hi.max()) + 1) + hi
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    return edges[first[counts == 1]]


# --------------------------------------------------------------------------------------------
# The FE–SPH interface of the coupled method on a distributed mesh
# --------------------------------------------------------------------------------------------


def gather_active_cells(fe, cells: BoolArray | None = None) -> tuple[IntArray, Array]:
    """Collective. Global node ids (n, 3) and positions (n, 3, 2) of all active cells (or
    of the cells in the mask ``cells``)."""
    sel = fe.active if cells is None else cells
    parts = allgather(fe.comm, (fe.global_node[fe.cells[sel]], fe.x[fe.cells[sel]]))
    gid = np.concatenate([p[0] for p in parts]).astype(np.int64)
    xy = np.concatenate([p[1] for p in parts])
    return gid, xy


def global_boundary_segments(fe, cells: BoolArray | None = None) -> IntArray:
    """Collective. Oriented boundary segments (global node id pairs, outward normal on the
    right of a → b) of the active FE region over all ranks (or of the region of the cells
    in the mask ``cells``), gathered and found afresh: the readable reference of
    :class:`BoundaryTracker`, which the solver uses."""
    gid, xy = gather_active_cells(fe, cells)
    if gid.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    uniq, inv = np.unique(gid.ravel(), return_inverse=True)
    local = inv.reshape(-1, 3)
    xn = np.zeros((uniq.size, 2))
    xn[local.ravel()] = xy.reshape(-1, 2)
    seg = boundary_segments(local, None, xn)
    return uniq[seg]


class BoundaryTracker:
    """Collective to build. :func:`global_boundary_segments` for any mask of cells without
    re-gathering the mesh: the cells' oriented edges are gathered and numbered once; a call
    gathers only the mask and counts, per edge, the masked cells that use it.

    The orientation is the cells' own (``fe.orientation``, the sign of the initial area:
    cells do not invert, an inverted cell stops the run). The segments come in the same
    order as from :func:`global_boundary_segments`: sorted by (min, max) global node id.
    """

    def __init__(self, fe):
        self.comm = fe.comm
        parts = allgather(fe.comm, (fe.global_node[fe.cells], fe.orientation))
        gid = np.concatenate([p[0] for p in parts]).astype(np.int64)
        cw = np.concatenate([p[1] for p in parts]) < 0.0
        gid[cw] = gid[cw][:, ::-1]
        self._edges = gid[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # (3 n_cells, 2), oriented
        lo, hi = self._edges.min(axis=1), self._edges.max(axis=1)
        key = lo * (int(hi.max(initial=0)) + 1) + hi
        _, self._edge_id = np.unique(key, return_inverse=True)
        self._n_edges = int(self._edge_id.max(initial=-1)) + 1

    def segments(self, mask: BoolArray) -> IntArray:
        """Collective. Oriented boundary segments (global node ids) of the region of the
        cells in the rank-local ``mask``."""
        mask = np.asarray(mask, dtype=bool)
        if self.comm.size == 1:  # the same segments, counted in one compiled pass
            if mask.shape != (self._edge_id.shape[0] // 3,):
                raise ValueError(f"BoundaryTracker: the mask has shape {mask.shape}, the mesh "
                                 f"{self._edge_id.shape[0] // 3} cells")
            return _edges_used_once(self._edges, self._edge_id, self._n_edges, mask)
        sel = np.concatenate(allgather(self.comm, mask))
        entries = np.flatnonzero(np.repeat(sel, 3))
        eid = self._edge_id[entries]
        count = np.bincount(eid, minlength=self._n_edges)
        once = entries[count[eid] == 1]
        return self._edges[once[np.argsort(self._edge_id[once])]]


@numba.njit(cache=True)
def _edges_used_once(edges, edge_id, n_edges, sel):  # pragma: no cover
    """:meth:`BoundaryTracker.segments` on one rank: the rows of ``edges`` (three per cell,
    numbered ``edge_id``) of the cells in ``sel`` whose edge no other selected cell uses, in
    the order of their edge numbers (each such number occurs once)."""
    count = np.zeros(n_edges, dtype=np.int64)
    for c in range(sel.shape[0]):
        if sel[c]:
            for j in range(3 * c, 3 * c + 3):
                count[edge_id[j]] += 1
    row = np.full(n_edges, -1, dtype=np.int64)
    m = 0
    for c in range(sel.shape[0]):
        if sel[c]:
            for j in range(3 * c, 3 * c + 3):
                if count[edge_id[j]] == 1:
                    row[edge_id[j]] = j
                    m += 1
    out = np.empty((m, 2), dtype=edges.dtype)
    k = 0
    for e in range(n_edges):
        if row[e] >= 0:
            out[k, 0], out[k, 1] = edges[row[e], 0], edges[row[e], 1]
            k += 1
    return out


class GatheredNodes(NamedTuple):
    """The current state of a set of FE nodes gathered from their owners (global order)."""

    gid: IntArray  # (k,) sorted global node ids
    x: Array
    v: Array
    m: Array


def _sorted_lookup(ids: IntArray, query: IntArray) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """(position in ``ids``, found) of each query id; ``ids`` sorted (positions of ids not
    found are clipped into range, not meaningful)."""
    if ids.size == 0:
        return np.zeros(query.shape, dtype=np.int64), np.zeros(query.shape, dtype=bool)
    pos = np.minimum(np.searchsorted(ids, query), ids.size - 1)
    return pos, ids[pos] == query


def owned_nodes_among(fe, gids: IntArray) -> IntArray:
    """Local indices of this rank's owned nodes whose global id is in ``gids``, which must
    be sorted and unique (e.g. from ``np.unique``)."""
    return np.flatnonzero(_sorted_lookup(np.asarray(gids, dtype=np.int64),
                                         fe.global_node[:fe.n_owned_nodes])[1])


def gather_nodes(fe, gids: IntArray, mine: IntArray | None = None) -> GatheredNodes:
    """Collective. Position, velocity and mass of the FE nodes ``gids`` (sorted, unique);
    ``mine`` = :func:`owned_nodes_among` (fe, gids) if already known."""
    if mine is None:
        mine = owned_nodes_among(fe, gids)
    parts = allgather(fe.comm, (fe.global_node[mine], fe.x[mine], fe.v[mine], fe.mass[mine]))
    g = np.concatenate([p[0] for p in parts]).astype(np.int64)
    order = np.argsort(g)
    cat = [np.concatenate([p[k] for p in parts])[order] for k in (1, 2, 3)]
    return GatheredNodes(g[order], np.ascontiguousarray(cat[0]), np.ascontiguousarray(cat[1]),
                         np.ascontiguousarray(cat[2]))


def scatter_nodes(fe, nodes: GatheredNodes, x: Array, v: Array) -> None:
    """Write gathered node positions and velocities back into the rank's local nodes
    (owned and ghost copies alike, so every rank holds the same values)."""
    pos, here = _sorted_lookup(nodes.gid, fe.global_node)
    fe.x[here] = x[pos[here]]
    fe.v[here] = v[pos[here]]


class NodeExchange:
    """Collective to build. :func:`gather_nodes` and :func:`scatter_nodes` for one fixed set
    of nodes ``gids`` (sorted, unique), with the index maps worked out once: a gather then
    moves only the nodes' values, a scatter writes them back through stored indices."""

    def __init__(self, fe, gids: IntArray, mine: IntArray | None = None):
        self.comm = fe.comm
        self.gid = np.asarray(gids, dtype=np.int64)
        self.rows = None  # one rank: the gathered nodes' local rows, mine[order]
        if self.comm.size == 1:  # the same maps, in one compiled pass
            ok, self.mine, self.order, self.local, self.pos, self.rows = _one_rank_exchange(
                np.asarray(fe.global_node, dtype=np.int64), int(fe.n_owned_nodes), self.gid,
                np.zeros(0, dtype=np.int64) if mine is None else np.asarray(mine, np.int64),
                mine is None)
            if not ok:
                raise ValueError("NodeExchange: the owners of the nodes do not cover gids")
            return
        self.mine = owned_nodes_among(fe, self.gid) if mine is None else mine
        g = np.concatenate(allgather(fe.comm, fe.global_node[self.mine])).astype(np.int64)
        self.order = np.argsort(g)
        if not np.array_equal(g[self.order], self.gid):
            raise ValueError("NodeExchange: the owners of the nodes do not cover gids")
        pos, here = _sorted_lookup(self.gid, fe.global_node)
        self.local = np.flatnonzero(here)  # local nodes (owned and ghost) among gids
        self.pos = pos[self.local]  # ... and their rows in the gathered arrays

    def gather(self, fe) -> GatheredNodes:
        """Collective. The nodes' current position, velocity and mass (global order)."""
        m = self.mine
        if self.comm.size == 1:
            o = self.rows
            return GatheredNodes(self.gid, fe.x[o], fe.v[o], fe.mass[o])
        parts = self.comm.allgather((fe.x[m], fe.v[m], fe.mass[m]))
        cat = [np.concatenate([p[k] for p in parts])[self.order] for k in range(3)]
        return GatheredNodes(self.gid, np.ascontiguousarray(cat[0]),
                             np.ascontiguousarray(cat[1]), np.ascontiguousarray(cat[2]))

    @classmethod
    def one_rank(cls, fe, gids: IntArray, maps: tuple) -> NodeExchange:
        """One rank: the exchange of the nodes ``gids`` from maps already worked out,
        (mine, order, local, pos, rows) as :func:`_one_rank_exchange` returns them."""
        ex = cls.__new__(cls)
        ex.comm, ex.gid = fe.comm, gids
        ex.mine, ex.order, ex.local, ex.pos, ex.rows = maps
        return ex

    def positions(self, fe) -> Array:
        """Collective. The nodes' current positions (global order): :meth:`gather`'s x."""
        if self.comm.size == 1:
            return fe.x[self.rows]
        return np.concatenate(self.comm.allgather(fe.x[self.mine]))[self.order]

    def scatter(self, fe, x: Array, v: Array) -> None:
        """Write gathered positions and velocities back into the rank's local nodes."""
        fe.x[self.local] = x[self.pos]
        fe.v[self.local] = v[self.pos]


@numba.njit(cache=True)
def _one_rank_exchange(global_node, n_owned, gids, mine, find_mine):  # pragma: no cover
    """The maps of :class:`NodeExchange` on one rank, as its general path works them out:
    ``mine`` the owned nodes (local index < ``n_owned``) among ``gids`` (sorted, unique) if
    ``find_mine`` (:func:`owned_nodes_among`), ``order`` the argsort of their global ids,
    ``local``/``pos`` the local nodes among gids and their rows in gids, ``rows`` =
    mine[order]. Returns (ok, mine, order, local, pos, rows); ok False when the nodes
    ``mine`` are not gids exactly once each (the maps are then not meaningful)."""
    n, nn = gids.shape[0], global_node.shape[0]
    at = np.full(nn, -1, dtype=np.int64)  # row in gids of each local node, −1: not there
    for a in range(nn):
        if n > 0:
            p = np.searchsorted(gids, global_node[a])
            if p < n and gids[p] == global_node[a]:
                at[a] = p
    return _exchange_maps(at, n, n_owned, mine, find_mine)


@numba.njit(cache=True)
def _exchange_maps(at, n, n_owned, mine, find_mine):  # pragma: no cover
    """:func:`_one_rank_exchange` from ``at``, the row among the n gids of each local node
    (−1: not among them)."""
    nn = at.shape[0]
    count = 0
    for a in range(nn):
        if at[a] >= 0:
            count += 1
    local = np.empty(count, dtype=np.int64)
    pos = np.empty(count, dtype=np.int64)
    k = 0
    for a in range(nn):
        if at[a] >= 0:
            local[k], pos[k] = a, at[a]
            k += 1
    if find_mine:
        k = 0
        for a in range(min(n_owned, nn)):
            if at[a] >= 0:
                k += 1
        mine = np.empty(k, dtype=np.int64)
        k = 0
        for a in range(min(n_owned, nn)):
            if at[a] >= 0:
                mine[k] = a
                k += 1
    m = mine.shape[0]
    order = np.zeros(m, dtype=np.int64)
    rows = np.zeros(m, dtype=np.int64)
    ok = m == n
    seen = np.zeros(n, dtype=np.bool_)
    for i in range(m):
        if not ok:
            break
        a = mine[i]
        p = at[a] if 0 <= a < nn else -1
        if p < 0 or seen[p]:
            ok = False
        else:
            seen[p] = True
            order[p], rows[p] = i, a
    return ok, mine, order, local, pos, rows


@numba.njit(cache=True)
def _one_rank_surface(seg_gid, global_node, n_owned, x, off_axis, tol):  # pragma: no cover
    """One rank's slide-line surface from its boundary segments ``seg_gid`` (global node
    ids) in one pass, as ``Simulation._surface_segments`` composes it: the sorted unique
    node ids ``gids`` (``np.unique``), the maps of their :class:`NodeExchange`
    (:func:`_one_rank_exchange`), the segments as rows of gids (``np.searchsorted``) and,
    if ``off_axis``, without those whose two nodes are within ``tol`` of the symmetry axis
    r = 0 (|x_r| ≤ tol, positions ``x`` of the local nodes). Returns (ok, gids, seg, mine,
    order, local, pos, rows); ok False as from :func:`_one_rank_exchange` (seg then
    without the axis filter).

    The ids are numbered through a table over their range (one rank's global ids are
    0 … N − 1); ids spread much wider than their count are sorted and looked up instead.
    """
    flat = seg_gid.ravel()
    nn, ns = global_node.shape[0], seg_gid.shape[0]
    lo, hi = 0, -1
    if flat.shape[0] > 0:
        lo, hi = flat.min(), flat.max()
        if nn > 0:
            lo, hi = min(lo, global_node.min()), max(hi, global_node.max())
    at = np.full(nn, -1, dtype=np.int64)  # row in gids of each local node, −1: not there
    idx = np.empty((ns, 2), dtype=np.int64)
    if hi - lo < 4 * (flat.shape[0] + nn) + 64:  # a table over the id range
        slot = np.full(hi - lo + 1, -1, dtype=np.int64)
        for g in flat:
            slot[g - lo] = 0
        n = 0
        for j in range(slot.shape[0]):
            if slot[j] == 0:
                slot[j] = n
                n += 1
        gids = np.empty(n, dtype=np.int64)
        for j in range(slot.shape[0]):
            if slot[j] >= 0:
                gids[slot[j]] = lo + j
        for k in range(ns):
            idx[k, 0], idx[k, 1] = slot[seg_gid[k, 0] - lo], slot[seg_gid[k, 1] - lo]
        for a in range(nn):
            if lo <= global_node[a] <= hi:  # (always, unless there is no segment)
                at[a] = slot[global_node[a] - lo]
    else:  # sorted, then looked up
        srt = np.sort(flat)
        n = 0
        for i in range(srt.shape[0]):
            if i == 0 or srt[i] != srt[i - 1]:
                n += 1
        gids = np.empty(n, dtype=np.int64)
        n = 0
        for i in range(srt.shape[0]):
            if i == 0 or srt[i] != srt[i - 1]:
                gids[n] = srt[i]
                n += 1
        for k in range(ns):
            idx[k, 0] = np.searchsorted(gids, seg_gid[k, 0])
            idx[k, 1] = np.searchsorted(gids, seg_gid[k, 1])
        for a in range(nn):
            p = np.searchsorted(gids, global_node[a]) if n > 0 else 0
            if p < n and gids[p] == global_node[a]:
                at[a] = p
    ok, mine, order, local, pos, rows = _exchange_maps(at, n, n_owned,
                                                       np.zeros(0, dtype=np.int64), True)
    if not ok or not off_axis or ns == 0:
        return ok, gids, idx, mine, order, local, pos, rows
    on = np.empty(n, dtype=np.bool_)
    for i in range(n):
        on[i] = np.abs(x[rows[i], 0]) <= tol
    keep = 0
    for k in range(ns):
        if not (on[idx[k, 0]] and on[idx[k, 1]]):
            keep += 1
    seg = np.empty((keep, 2), dtype=np.int64)
    keep = 0
    for k in range(ns):
        if not (on[idx[k, 0]] and on[idx[k, 1]]):
            seg[keep, 0], seg[keep, 1] = idx[k, 0], idx[k, 1]
            keep += 1
    return ok, gids, seg, mine, order, local, pos, rows


@numba.njit(cache=True)
def active_counts(active, failed):  # pragma: no cover
    """(number of active cells, number of active and not failed ones) of one rank."""
    n_act = n_alive = 0
    for c in range(active.shape[0]):
        if active[c]:
            n_act += 1
            if not failed[c]:
                n_alive += 1
    return n_act, n_alive


#: Ghost ids pack the owning rank above this many bits of the rank-local cell index.
_GHOST_CELL_BITS = 40


def ghost_ids(rank: int, cells: IntArray) -> IntArray:
    """Replicated ghost ids of this rank's cells (unique over ranks)."""
    return (int(rank) << _GHOST_CELL_BITS) + np.asarray(cells, dtype=np.int64)


def ghost_owner(ids: IntArray) -> tuple[IntArray, IntArray]:
    """(owning rank, rank-local cell) of ghost ids."""
    ids = np.asarray(ids, dtype=np.int64)
    return ids >> _GHOST_CELL_BITS, ids & ((1 << _GHOST_CELL_BITS) - 1)


class GhostSearch:
    """Verlet-skin list of this rank's ghost-candidate cells (paper §3.3, ALGORITHM.md §5.1).

    At a build it keeps the active cells whose centroid lies within
    R = (1 + skin) κ (max h_particle + max h_cell)/2 of a particle. The list is reused while
    2 d_max + κ (max h_particle + max h_cell)/2 ≤ R, d_max the largest displacement of a
    particle or of an FE node of this rank since the build (a centroid moves no more than
    its nodes): then every cell that is now in a particle's support was a candidate.

    Between builds the list follows the conversions instead of being rebuilt: deactivated
    cells leave it (a ghost is an active cell), and particles appended at the end (converted
    cells) bring the active cells within R of them at that moment, with their positions then
    as their reference. A centroid had moved up to d_ext (the d_max of that moment) when
    such a particle was placed, so the reuse test becomes 2 d_max + d_ext + κ(…)/2 ≤ R until
    the next build. Any other change of the particle set (a removal) rebuilds. Candidates outside
    every support have no pair in the SPH sums, so they change nothing but the order of
    summation (and not even that: the candidates stay sorted by cell).

    The decision is rank-local (each rank keeps its own cells); :func:`fe_ghosts` is the
    collective part.
    """

    def __init__(self, skin: float = 0.3):
        if not skin >= 0.0:
            raise ValueError(f"GhostSearch: 'skin' must be >= 0, got {skin!r}")
        self.skin = float(skin)
        self.n_builds = 0
        self.n_appends = 0
        self.cells = np.zeros(0, dtype=np.int64)
        self._radius = -1.0
        self._n_particles = -1
        self._ids = (-1, -1)  # ids of the first and last particle the list knows
        self._d_ext = 0.0  # largest d_max at an append since the build, m
        self._xp0 = np.zeros((0, 2))
        self._xn0 = np.zeros((0, 2))

    def update(self, fe, particles, h_factor: float, support: float) -> IntArray:
        """This rank's candidate cells, rebuilt if needed."""
        P = particles
        n0 = self._n_particles
        known = self._knows(P)
        if not known and (P.n == 0 or not fe.active.any()):
            self._n_particles = -1
            self.cells = np.zeros(0, dtype=np.int64)
            return self.cells
        if known:  # (without active cells the list empties: its cells are all inactive)
            if P.n > n0:
                self._append(fe, P, n0)
            reach, all_active, fits = _ghost_list_test(
                self.cells, fe.active, fe.area0, fe.par.rho0, fe.state.rho, float(h_factor),
                NU[fe.scene.mode], P.h, float(support), P.x, self._xp0, fe.x, self._xn0,
                self._d_ext, self._radius)
            if not all_active:
                self.cells = self.cells[fe.active[self.cells]]
            if fits:
                return self.cells
        else:
            reach = _ghost_reach(fe.area0, fe.par.rho0, fe.state.rho, fe.active,
                                 float(h_factor), NU[fe.scene.mode], P.h, float(support))
        act = np.flatnonzero(fe.active)
        self._radius = (1.0 + self.skin) * reach
        xc = fe.node_mean(fe.x, act)
        self.cells = act[any_point_within(xc, np.ascontiguousarray(P.x), self._radius)]
        self._xn0 = fe.x.copy()
        self._xp0 = P.x.copy()
        self._n_particles = P.n
        self._ids = (int(P.id[0]), int(P.id[P.n - 1]))
        self._d_ext = 0.0
        self.n_builds += 1
        return self.cells

    def list_test_state(self, particles):
        """The reference state of the reuse test of :meth:`update` (particle and node
        positions at the build, d_ext, R), or None when the next :meth:`update` would not
        be that test alone: the list does not know these particles, or some were
        appended since. For a caller that runs the test itself in a compiled call
        (``_ghost_list_test``) and keeps the list where it holds."""
        if not (self._knows(particles) and particles.n == self._n_particles):
            return None
        return self._xp0, self._xn0, self._d_ext, self._radius

    def _knows(self, P) -> bool:
        """Whether the list was made for these particles (or their first ones: appended
        particles come at the end)."""
        n0 = self._n_particles
        return n0 > 0 and P.n >= n0 and (int(P.id[0]), int(P.id[n0 - 1])) == self._ids

    def _append(self, fe, P, n0: int) -> None:
        """Particles n0.. were appended: add the active cells within R of them (and drop
        the cells that left, as :meth:`update` would next), in one compiled call
        (:func:`_ghost_append_kernel`; its steps: :func:`_ghost_append_numpy`)."""
        d_now, self.cells, self._xp0 = _ghost_append_kernel(
            np.ascontiguousarray(P.x), n0, self._xp0, fe.x, self._xn0, fe.active, fe.cells,
            self.cells, self._radius)
        self._d_ext = max(self._d_ext, d_now)
        self._n_particles = P.n
        self._ids = (int(P.id[0]), int(P.id[P.n - 1]))
        self.n_appends += 1



@numba.njit(cache=True)
def _ghost_reach(area0, rho0, rho, active, h_factor, nu, hp, support):  # pragma: no cover
    """The ghost list's reach κ (max h_particle + max h_cell)/2, m (the largest cell h with
    a hair of margin for its ulps against NumPy's h)."""
    h_cell = _max_cell_h(area0, rho0, rho, active, h_factor, nu) * (1.0 + 1e-12)
    return support * 0.5 * (hp.max() + h_cell)


@numba.njit(cache=True)
def _ghost_list_test(cells, active, area0, rho0, rho, h_factor, nu, hp, support, xp, xp0, xn,
                     xn0, d_ext, radius):  # pragma: no cover
    """:meth:`GhostSearch.update`'s reuse test in one call: (reach, whether every listed
    cell is still active, whether 2 d_max + d_ext + reach ≤ R)."""
    reach = _ghost_reach(area0, rho0, rho, active, h_factor, nu, hp, support)
    all_active = True
    for k in range(cells.shape[0]):
        if not active[cells[k]]:
            all_active = False
            break
    d = max(_max_displacement(xp, xp0), _max_displacement(xn, xn0))
    return reach, all_active, 2.0 * d + d_ext + reach <= radius


def _ghost_append_numpy(px, n0, xp0, fe, xn0, cells, radius):
    """:meth:`GhostSearch._append` in separate steps: the reference of
    :func:`_ghost_append_kernel`."""
    # a cell left out now can close in by the new particle's move from now (≤ d_max
    # later) plus its centroid's, ≤ d_max(later) + d_max(now) from the build
    d_now = max(_max_displacement(np.ascontiguousarray(px[:n0]), xp0),
                _max_displacement(fe.x, xn0))
    act = np.flatnonzero(fe.active)
    near = any_point_within(fe.node_mean(fe.x, act), np.ascontiguousarray(px[n0:]), radius)
    cells = np.union1d(cells, act[near])
    return d_now, cells[fe.active[cells]], np.concatenate([xp0, px[n0:]])


@numba.njit(cache=True)
def _ghost_append_kernel(px, n0, xp0, x, xn0, active, cells, old, radius):  # pragma: no cover
    """:func:`_ghost_append_numpy` in one pass: (d_now, the sorted active cells of ``old``
    and those whose centroid ((x₀ + x₁) + x₂)/3 is within ``radius`` of a particle n0..,
    the particles' reference positions with the new ones appended)."""
    d_a = _max_displacement(px[:n0], xp0)
    d_b = _max_displacement(x, xn0)
    d_now = d_b if d_b > d_a else d_a  # Python's max(d_a, d_b)
    n_act = 0
    for c in range(active.shape[0]):
        if active[c]:
            n_act += 1
    act = np.empty(n_act, dtype=np.int64)
    xc = np.empty((n_act, 2))
    k = 0
    for c in range(active.shape[0]):
        if active[c]:
            act[k] = c
            a, b, d = cells[c, 0], cells[c, 1], cells[c, 2]
            for j in range(2):
                xc[k, j] = (x[a, j] + x[b, j] + x[d, j]) / 3.0
            k += 1
    near = any_point_within(xc, np.ascontiguousarray(px[n0:]), radius)
    keep = np.zeros(active.shape[0], dtype=np.bool_)
    for i in range(old.shape[0]):
        keep[old[i]] = active[old[i]]
    for i in range(n_act):
        if near[i]:
            keep[act[i]] = True
    xp = np.empty((px.shape[0] - n0 + xp0.shape[0], 2))
    xp[:xp0.shape[0]] = xp0
    xp[xp0.shape[0]:] = px[n0:]
    return d_now, np.flatnonzero(keep).astype(np.int64), xp


@numba.njit(cache=True)
def _max_cell_h(area0, rho0, rho, active, h_factor, nu):  # pragma: no cover
    """The largest ghost h (eq. 2, h₀ = h_factor √A₀, ν = 2 or 3) over the active cells, m,
    to a few ulps: h^ν = h₀^ν ρ₀/ρ is monotone in h, so its maximum is taken and the one
    power comes last (a power per cell cost more than the rest of the ghost list's reuse
    test)."""
    out = 0.0
    for c in range(area0.shape[0]):
        if active[c]:
            t = h_factor * np.sqrt(area0[c])
            tn = t * t * t if nu == 3.0 else t * t
            out = max(out, tn * rho0[c] / rho[c])
    return out ** (1.0 / nu)


@numba.njit(cache=True)
def _node_means_into(x, v, cells, e, xg, vg, i):  # pragma: no cover
    """Row i of a ghost's position and velocity: the means over cell e's nodes."""
    a, b, d = cells[e, 0], cells[e, 1], cells[e, 2]
    for j in range(2):
        xg[i, j] = (x[a, j] + x[b, j] + x[d, j]) / 3.0
        vg[i, j] = (v[a, j] + v[b, j] + v[d, j]) / 3.0


@numba.njit(cache=True)
def _ghost_node_means(x, v, cells, c):  # pragma: no cover
    """Positions and velocities of the ghosts of cells ``c`` (node means)."""
    xg = np.empty((c.shape[0], 2))
    vg = np.empty((c.shape[0], 2))
    for i in range(c.shape[0]):
        _node_means_into(x, v, cells, c[i], xg, vg, i)
    return xg, vg


#: Rows of the scalar-field block that :func:`_ghost_fields` returns.
_GF_M, _GF_RHO, _GF_C, _GF_P, _GF_Q, _GF_H = range(6)


@numba.njit(cache=True)
def _ghost_fields(x, v, cells, cand, active, cell_mass, rho, p, q, sdev, rho0, c0, s,
                  gamma0, area0, h_factor, nu):  # pragma: no cover
    """The active cells of ``cand`` (in that order) as ghost particles, in one pass: their
    index, node-mean position and velocity, deviator, and a (6, k) block whose rows
    (contiguous, see the ``_GF_*`` indices) are mass, density, bulk sound speed, p, q and
    h of eq. (2), h_factor √A₀ (ρ₀/ρ)^(1/ν) (the bits of :func:`_cell_h`). Few arrays cross
    back into Python: each costs a microsecond."""
    k = 0
    for i in range(cand.shape[0]):
        if active[cand[i]]:
            k += 1
    c = np.empty(k, dtype=np.int64)
    xg = np.empty((k, 2))
    vg = np.empty((k, 2))
    sg = np.empty((k, 3, 3))
    f = np.empty((6, k))
    i = 0
    for n in range(cand.shape[0]):
        e = cand[n]
        if not active[e]:
            continue
        c[i] = e
        _node_means_into(x, v, cells, e, xg, vg, i)
        f[0, i] = cell_mass[e]
        f[1, i] = rho[e]
        f[2, i] = bulk_sound_speed_point(rho[e], p[e], rho0[e], c0[e], s[e], gamma0[e])
        f[3, i] = p[e]
        f[4, i] = q[e]
        f[5, i] = h_factor * np.sqrt(area0[e]) * eq2_root(rho0[e] / rho[e], nu)
        for r in range(3):
            for t in range(3):
                sg[i, r, t] = sdev[e, r, t]
        i += 1
    return c, xg, vg, sg, f


def _cell_h(fe, c: IntArray, h_factor: float) -> Array:
    """h of cells ``c`` as ghosts: eq. (2) with h₀ = h_factor √A₀ (``smoothing_length``);
    the reference of :func:`_max_cell_h` and of the compiled ghost fields."""
    return smoothing_length(h_factor * np.sqrt(fe.area0[c]), fe.par.rho0[c], fe.state.rho[c],
                            fe.scene.mode)


def fe_ghosts(fe, cells: IntArray, h_factor: float):
    """Collective. This rank's ghost cells ``cells`` (from :class:`GhostSearch`) as ghost
    ("virtual") particles of all ranks (paper §3.3, ALGORITHM.md §5.1): the cell's mass,
    density and stress, the mean of its nodes' positions and velocities, h from eq. (2) with
    h₀ = h_factor √A₀. They take part in the particles' sums and are moved by FE.
    Replicated on every rank (like the particles). Returns a GhostSet, or None if no rank
    has ghosts.
    """
    st, par = fe.state, fe.par
    c, xg, vg, sg, f = _ghost_fields(
        fe.x, fe.v, fe.cells, cells, fe.active, fe.cell_mass, st.rho, st.p, st.q, st.sdev,
        par.rho0, par.c0, par.s, par.gamma0, fe.area0, float(h_factor), NU[fe.scene.mode])
    if fe.comm.size == 1:  # nothing to gather; rank 0's ids are the cell indices
        if not c.size:
            return None
        return _GhostSet.of_checked_arrays(
            x=xg, v=vg, m=f[_GF_M], rho=f[_GF_RHO], h=f[_GF_H], c=f[_GF_C],
            sdev=sg, p=f[_GF_P], q=f[_GF_Q], ids=c)
    data = None
    if c.size:
        data = (xg, vg, f[_GF_M], f[_GF_RHO], f[_GF_H], f[_GF_C], sg,
                f[_GF_P], f[_GF_Q], ghost_ids(fe.comm.rank, c))
    parts = [p for p in allgather(fe.comm, data) if p is not None]
    if not parts:
        return None
    cat = parts[0] if len(parts) == 1 else [np.concatenate([p[k] for p in parts])
                                            for k in range(10)]
    return _GhostSet.of_checked_arrays(x=cat[0], v=cat[1], m=cat[2], rho=cat[3], h=cat[4],
                                       c=cat[5], sdev=cat[6], p=cat[7], q=cat[8],
                                       ids=cat[9])


def fe_ghosts_moved(fe, ghosts):
    """One rank. The ghost set ``ghosts`` (:func:`fe_ghosts` of this rank's cells) at the
    nodes' current positions and velocities: the caller knows that neither the cells' state
    nor the set of cells changed since (the FE step between the force call of one time step
    and the first rate call of the next only moves the nodes), so mass, density, stress,
    sound speed and h are taken over and only the node means are new."""
    if fe.comm.size != 1:
        raise ValueError("fe_ghosts_moved: one rank only (ghosts are gathered under MPI)")
    xg, vg = _ghost_node_means(fe.x, fe.v, fe.cells, ghosts.ids)
    return _GhostSet.of_checked_arrays(x=xg, v=vg, m=ghosts.m, rho=ghosts.rho, h=ghosts.h,
                                       c=ghosts.c, sdev=ghosts.sdev, p=ghosts.p, q=ghosts.q,
                                       ids=ghosts.ids)


def ghost_reaction(fe, ghosts, ghost_force: Array) -> Array:
    """Local nodal forces (N, (n_nodes, 2)) that return the ghosts' push on the particles to
    the FE cells, so the FE–particle interaction through the SPH sums conserves momentum.

    ``ghost_force`` (n_ghosts, 2) is :attr:`sph.Rates.ghost_force`: minus the pair forces
    each ghost put on the particles. Each ghost's force goes to its cell's three nodes by the
    centroid's shape-function values (1/3 each, matching the ghost's velocity, the node
    mean); only this rank's ghost cells are applied (ghosts are replicated, their ids carry
    the owning rank).
    """
    out = np.zeros((fe.n_nodes, 2))
    if ghosts is None or len(ghosts) == 0:
        return out
    _ghost_reaction_kernel(np.asarray(ghosts.ids, dtype=np.int64), int(fe.comm.rank),
                           _GHOST_CELL_BITS, fe.cells,
                           np.ascontiguousarray(ghost_force, dtype=np.float64), out)
    return out


@numba.njit(cache=True)
def _ghost_reaction_kernel(ids, rank, bits, cells, force, out):  # pragma: no cover
    """Add a third of each of this rank's ghosts' force to its cell's nodes (the ghost sits
    at the centroid: φ_a = 1/3 each), summed vertex slot by vertex slot in ghost order (the
    order of one ``np.bincount`` per slot, so the sums are the same to the bit)."""
    mask = (1 << bits) - 1
    part = np.zeros((out.shape[0], 2))
    for a in range(3):
        part[:] = 0.0
        for g in range(ids.shape[0]):
            if ids[g] >> bits != rank:
                continue
            node = cells[ids[g] & mask, a]
            part[node, 0] += force[g, 0] / 3.0
            part[node, 1] += force[g, 1] / 3.0
        for k in range(out.shape[0]):
            out[k, 0] += part[k, 0]
            out[k, 1] += part[k, 1]
