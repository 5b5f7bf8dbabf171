"""Slide lines between particles and the FE surface (paper §3.2, eq. 3; ALGORITHM.md §5.2).

A particle is a disc of radius r = h₀/(2 h_factor) (half its spacing). It is in contact with
a boundary segment of the active FE region when its centre lies within its own radius
outside the segment, or inside an active cell (a particle beside a sloped edge can project
onto a neighbouring segment without being in the FE region). The search runs against the
segments pushed out by the largest radius R, with the depth limit 2R; the in-cell test is
needed only where the distance does not decide. The correction (eq. 3, the surface of the
disc as the slave point; mass ∞ for a particle on a wall) changes velocities, and positions
too with ``settings.slide_positions``. Nodes and particles are replicated on every rank:
every rank makes the same corrections.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from ..contact.segments import XI_TOL_DEFAULT, best_contacts, shifted_segments
from ..contact.slide_line import check_masses, slide_line_kernel
from ..contact.surface import NodeExchange, allgather, joined, put_rows
from ..contact.walls import wall_gap
from ..grid import VerletPairs, points_in_cells, verlet_pairs
from ..jit import kernel


@kernel
def particle_contacts(candidates, px, ends, reach, R, xi_tol):  # pragma: no cover
    """Per particle the penetrated pushed-out segment of least depth (−1: none) within the
    depth limit 2R and that depth; and the particles whose distance alone does not decide
    the contact (deeper than R, or farther than their own radius outside: the in-cell test
    decides those), and whether any particle hit. ``candidates`` = (particles, segments) of
    the candidate pairs, ``ends`` the pushed-out segments' end points (node-1 ends, then
    node-2 ends)."""
    ns = ends.shape[0] // 2
    seg = np.empty((ns, 2), dtype=np.int64)
    for k in range(ns):
        seg[k, 0], seg[k, 1] = k, ns + k
    best_k, _, best_d = best_contacts(candidates[0], candidates[1], px, seg, ends,
                                      np.full(ns, 2.0 * R), xi_tol,
                                      np.full(px.shape[0], -1, dtype=np.int64))
    ask = np.empty(best_k.shape[0], dtype=np.int64)
    k, hit = 0, False
    for i in range(best_k.shape[0]):
        hit |= best_k[i] >= 0
        if best_k[i] >= 0 and not (best_d[i] - R <= 0.0 and best_d[i] >= R - reach[i]):
            ask[k] = i
            k += 1
    return best_k, best_d, ask[:k].copy(), hit


@kernel
def _contact_pairs(reach, R, hits):  # pragma: no cover
    """The (particle, segment) contacts, in particle order: the hits within the particle's
    radius outside the segment, or inside an active cell."""
    best_k, best_d, inside = hits
    count = 0
    for p in range(best_k.shape[0]):
        if best_k[p] >= 0 and ((best_d[p] - R <= 0.0 and best_d[p] >= R - reach[p])
                               or inside[p]):
            count += 1
    sl, sg = np.empty(count, dtype=np.int64), np.empty(count, dtype=np.int64)
    c = 0
    for p in range(best_k.shape[0]):
        if best_k[p] >= 0 and ((best_d[p] - R <= 0.0 and best_d[p] >= R - reach[p])
                               or inside[p]):
            sl[c], sg[c] = p, best_k[p]
            c += 1
    return sl, sg


@kernel
def find_particle_contacts(particles, surface, R, ref, pairs, settings):  # pragma: no cover
    """The search half of the stage: the FE surface pushed out by R
    (:func:`~fesph_fenicsx.contact.segments.shifted_segments`), the candidate pairs from the
    Verlet list over its midpoints (its state ``ref``, ``pairs``, ``settings``:
    :func:`~fesph_fenicsx.grid.verlet_pairs`, with the search radius
    √(((½ + ξ_tol) L_max)² + (2R)²) of the depth limit 2R) and :func:`particle_contacts`.
    ``particles`` = (x, radius), ``surface`` = (node positions, segments).

    Returns (the first segment of zero length or −1, normals, the Verlet list's new state,
    the contacts of :func:`particle_contacts`); with a zero-length segment nothing else is
    meaningful."""
    px, reach = particles
    xn, seg = surface
    length, nrm, ends, mid = shifted_segments(xn, seg, R)
    lmax, bad = 0.0, -1
    for k in range(length.shape[0]):
        if not length[k] > 0.0:
            bad = k
            break
        lmax = max(lmax, length[k])
    radius = np.hypot((0.5 + XI_TOL_DEFAULT) * lmax, 2.0 * R) * (1.0 + 1e-12)
    listed = verlet_pairs(px, mid, radius, ref, pairs, settings) if bad < 0 else (
        False, pairs, ref, settings[1])
    contacts = particle_contacts(listed[1], px, ends, reach, R, XI_TOL_DEFAULT)
    return bad, nrm, listed, contacts


@kernel
def correct_particles(particles, R, hits, walls, nodes, surface, move, fe_nodes, maps,
                      friction):  # pragma: no cover
    """The contacts of :func:`particle_contacts` corrected by eq. 3 in particle order
    (:func:`~fesph_fenicsx.contact.slide_line.slide_line_kernel`): the slave is the point of
    the disc's surface nearest the segment (mass ∞ if the particle touches a wall).

    ``particles`` = (x, v, m, radius), ``hits`` = (best segment, depth, inside a cell),
    ``nodes`` = (x, v, m) of the surface, ``surface`` = (segments, pushed-out normals).
    Particle and node velocities are updated in place, positions too with ``move``; the
    nodes are written back into the rank's FE nodes ``fe_nodes`` = (x, v, held components)
    by ``maps`` = (local rows, rows in ``nodes``) (:func:`~fesph_fenicsx.contact.surface.
    put_rows`). ``friction`` = (particle bodies, segment bodies, μ by body pair): each pair's
    Coulomb coefficient. Returns (status, particles, segments, energy taken out, J): status −1 if
    applied; k ≥ 0 if pair k has a mass ≤ 0 or NaN (or all three infinite), nothing
    modified; −2 − k if pair k is degenerate (pairs before it applied, nothing written
    back)."""
    px, pv, pm, reach = particles
    xn, vn, mn = nodes
    seg, nrm = surface
    sl, sg = _contact_pairs(reach, R, hits)
    count = sl.shape[0]
    xs, vs, ms = np.empty((count, 2)), np.empty((count, 2)), np.empty(count)
    for c in range(count):
        p, k = sl[c], sg[c]
        xs[c, 0], xs[c, 1] = px[p, 0] - reach[p] * nrm[k, 0], px[p, 1] - reach[p] * nrm[k, 1]
        vs[c, 0], vs[c, 1] = pv[p, 0], pv[p, 1]
        on_wall = wall_gap(px[p, 0], px[p, 1], walls) - reach[p] <= 1e-9 * reach[p]
        ms[c] = np.inf if on_wall else pm[p]
    energy = np.zeros(count)
    for c in range(count):  # the zero-mass guard, before anything is modified
        m1, m2 = mn[seg[sg[c], 0]], mn[seg[sg[c], 1]]
        if (not ms[c] > 0.0 or not m1 > 0.0 or not m2 > 0.0
                or (np.isinf(ms[c]) and np.isinf(m1) and np.isinf(m2))):
            return c, sl, sg, 0.0
    xm = xn if move else xn.copy()
    p_body, seg_body, mu_of = friction
    mu = np.zeros(count)
    if mu_of.shape[0]:
        for c in range(count):
            mu[c] = mu_of[p_body[sl[c]], seg_body[sg[c]]]
    status = slide_line_kernel((xs, vs, ms), (xm, vn, mn), (np.arange(count), seg, sg, mu),
                               energy, np.zeros(count, dtype=np.bool_), 0.0)
    if status != -1:
        return -2 - status, sl, sg, 0.0
    total = 0.0
    for c in range(count):
        p, k = sl[c], sg[c]
        pv[p, 0], pv[p, 1] = vs[c, 0], vs[c, 1]
        if move:
            px[p, 0], px[p, 1] = xs[c, 0] + reach[p] * nrm[k, 0], xs[c, 1] + reach[p] * nrm[k, 1]
        total += energy[c]
    if count:
        put_rows(fe_nodes, xn, vn, maps[0], maps[1])
    return -1, sl, sg, total


@kernel
def slide_pass(particles, surface, R, ref, pairs, settings, walls, move, fe_nodes, maps,
               inside, friction):  # pragma: no cover
    """The stage's compiled part in one call: :func:`find_particle_contacts`, then
    :func:`correct_particles` unless a zero-length segment stops it, no particle hit, or
    some contact awaits the in-cell test (``inside`` of no row: not made yet).
    ``particles`` = (x, v, m, radius), ``surface`` = (node x, v, m of the surface, segments).

    Returns (zero-length segment or −1, normals, the Verlet list's new state, the particles
    that await the in-cell test, whether any hit, whether the correction ran, and
    :func:`correct_particles`' status, particles, segments and energy)."""
    px, reach = particles[0], particles[3]
    xn, vn, mn, seg = surface
    bad, nrm, listed, (best_k, best_d, ask, hit) = find_particle_contacts(
        (px, reach), (xn, seg), R, ref, pairs, settings)
    none = np.zeros(0, dtype=np.int64)
    if bad >= 0 or not hit or (ask.shape[0] > 0 and inside.shape[0] == 0):
        return bad, nrm, listed, ask, hit, False, -1, none, none, 0.0
    hits = (best_k, best_d, inside if inside.shape[0] else np.zeros(px.shape[0], np.bool_))
    status, sl, sg, energy = correct_particles(particles, R, hits, walls, (xn, vn, mn),
                                               (seg, nrm), move, fe_nodes, maps, friction)
    return bad, nrm, listed, ask, hit, True, status, sl, sg, energy


_NOT_TESTED = np.zeros(0, dtype=np.bool_)


class ParticleSlideLines:
    """The coupled method's slide lines between the particles and the FE surface (module
    docstring). The surface (its nodes' exchange and its segments, without those on the
    symmetry planes: the axis and the roller groups, :mod:`~fesph_fenicsx.sph.mirrors`) is
    kept until the FE region changes; the candidate (particle, segment)
    pairs come from a Verlet list over the pushed-out segments' midpoints.

    Attributes:
        pairs_corrected: particle–segment corrections so far.
    """

    def __init__(self, model):
        self.model = model
        self.move = bool(model.settings.slide_positions)
        self.pairs_corrected = 0
        self._candidates = VerletPairs()
        self._version = -1
        self._surface = None
        # μ by (particle body, segment body), either way round (a particle is always the
        # slave); no rows without friction (the kernel then skips it)
        n_bodies = len(model.fe.body_tags)
        self._mu = np.zeros((n_bodies, n_bodies) if model.friction else (0, 0))
        for (a, b), mu in model.friction.items():
            self._mu[a, b] = self._mu[b, a] = mu

    def _surface_now(self):
        """Collective. (global ids, :class:`NodeExchange`, segments as rows of the ids, the
        body of each segment)."""
        model = self.model
        if self._version != model.boundary.version or self._surface is None:
            fe = model.fe
            exchange, seg = NodeExchange.of_segments(fe, model.boundary.segment_gids(False))
            gids = exchange.gid
            if model.planes.shape[0] and seg.shape[0]:  # a symmetry plane: no slide line
                x = exchange.positions(fe)
                for k, c, _ in model.planes:
                    on = np.abs(x[:, int(k)] - c) <= model.surface.wall_tol
                    seg = seg[~(on[seg[:, 0]] & on[seg[:, 1]])]
            seg_body = np.zeros(0, dtype=np.int64)
            if self._mu.shape[0]:  # the body of a segment's first node (nodes are one body's)
                body = joined(allgather(fe.comm, fe.node_body[exchange.mine]))[exchange.order]
                seg_body = np.ascontiguousarray(body[seg[:, 0]]) if seg.shape[0] else seg_body
            self._surface = (gids, exchange, np.ascontiguousarray(seg, dtype=np.int64),
                             seg_body)
            self._version = model.boundary.version
        return self._surface

    def __call__(self) -> None:
        """Collective. Correct the particles in contact with the FE surface."""
        model = self.model
        fe, P = model.fe, model.particles
        gids, exchange, seg, seg_body = self._surface_now()
        if seg.shape[0] == 0:
            return
        xn, vn, mn = exchange.gather(fe)
        reach = model.particle_radius()
        R = model.particle_radius_max()
        pairs = self._candidates
        args = ((P.x, P.v, P.m, reach), (xn, vn, mn, seg), R)
        rest = (model.walls, self.move, (fe.x, fe.v, fe.fixed), (exchange.local, exchange.pos))
        friction = (P.body.astype(np.int64, copy=False), seg_body, self._mu)
        bad, nrm, listed, ask, hit, done, status, sl, sg, energy = slide_pass(
            *args, *pairs.state(self._version), *rest, _NOT_TESTED, friction)
        if bad >= 0:
            raise ValueError(f"slide lines: FE surface segment {bad} (global nodes "
                             f"{gids[seg[bad]].tolist()}) has zero length")
        pairs.adopt(self._version, listed)
        if not hit:
            return
        if not done:  # contacts the distance does not decide: the in-cell test, again
            inside = np.zeros(P.n, dtype=bool)
            inside[ask] = self._in_active_cells(P.x[ask])
            status, sl, sg, energy = slide_pass(
                *args, *pairs.state(self._version), *rest, inside, friction)[6:]
        if status >= 0:  # a massless point: report it as slide_line_apply does
            xs = P.x[sl] - reach[sl, None] * nrm[sg]
            gap = np.array([wall_gap(x[0], x[1], model.walls) for x in P.x[sl]])
            ms = np.where(gap - reach[sl] <= 1e-9 * reach[sl], np.inf, P.m[sl])
            check_masses(ms, mn, np.arange(sl.size), seg[sg, 0], seg[sg, 1], xs, xn)
        if status < -1:
            k = -2 - status
            raise ValueError(f"slide lines: pair {k} (particle {int(sl[k])}, segment "
                             f"{int(sg[k])}) is degenerate: zero-length segment or no "
                             f"movable point; pairs 0..{k - 1} were applied")
        model.ledger.particles["slide_line"] += energy
        self.pairs_corrected += int(sl.size)

    def _in_active_cells(self, x: np.ndarray) -> np.ndarray:
        """Collective. Whether the points ``x`` lie inside an active FE cell of any rank."""
        fe = self.model.fe
        inside = points_in_cells(np.ascontiguousarray(x), fe.x, fe.cells, fe.active)
        if fe.comm.size > 1:
            flags = inside.astype(np.uint8)
            fe.comm.Allreduce(MPI.IN_PLACE, flags, op=MPI.MAX)
            inside = flags > 0
        return inside
