"""Slide lines between FE bodies (ALGORITHM.md §5.2, eq. 3 in its predictor form).

Boundary nodes of each body that penetrated a boundary segment of another body at x^{n+1}
get the momentum-conserving velocity correction, and move by dt times their velocity change
(both passes: projectile nodes on target segments, then target nodes on projectile
segments). The surface is the boundary of the active, not failed cells (a failed cell leaves
the sliding surfaces, §6), without the symmetry axis. Nodes are gathered and corrected
identically on every rank; the work of the impulses is booked as ``body_contact``. A body
pair with a Coulomb coefficient (``Settings.friction``, ``Model.friction``) also resists
sliding: in the pass with the first named body's nodes on the second's segments only (one
way, as LS-DYNA's slave side; both passes with μ stop a sliding block 7 % short, the second
pass's normal impulses being corrections of the first's, not load:
tests/physics/test_friction.py).
"""

from __future__ import annotations

import numpy as np

from ..grid import VerletPairs
from .segments import DEPTH_FRACTION_DEFAULT, contact_search_radius, find_contacts, segment_lengths
from .slide_line import slide_line_apply
from .surface import NodeExchange, allgather


class BodyContact:
    """The slide lines between FE bodies (module docstring).

    Attributes:
        pairs_corrected: node–segment corrections so far.
    """

    def __init__(self, model):
        self.model = model
        self._key = None
        self._surface = None
        self._candidates: dict[tuple[int, int], VerletPairs] = {}
        self.pairs_corrected = 0

    def _surface_now(self):
        """Collective. (global ids, passes, exchange), kept while the numbers of active and
        failed cells stay the same. A pass is (slave body, master body, slave nodes in
        input-node order, master segments): the pairs are corrected one after the other (a
        Gauss–Seidel sweep), so slaves and segments are ordered by the input mesh's node
        numbers, which do not depend on the partition."""
        model = self.model
        key = model.boundary.counts()
        if self._surface is not None and key == self._key:
            return self._surface
        fe = model.fe
        exchange, seg = NodeExchange.of_segments(fe, model.boundary.segment_gids(True))
        gids, mine = exchange.gid, exchange.mine
        if model.mode == "axisymmetric" and seg.shape[0]:  # the axis keeps its nodes
            on_axis = np.abs(exchange.positions(fe)[:, 0]) <= model.node_tol
            seg = seg[~(on_axis[seg[:, 0]] & on_axis[seg[:, 1]])]
        parts = allgather(fe.comm, (fe.global_node[mine], fe.node_body[mine],
                                    fe.input_node[mine]))
        pos = np.searchsorted(gids, np.concatenate([p[0] for p in parts]).astype(np.int64))
        body, order_key = np.empty(gids.size, np.int64), np.empty(gids.size, np.int64)
        body[pos] = np.concatenate([p[1] for p in parts])
        order_key[pos] = np.concatenate([p[2] for p in parts])
        seg = seg[np.lexsort((order_key[seg[:, 1]], order_key[seg[:, 0]]))]
        seg_body = body[seg[:, 0]]
        passes = []
        for a in np.unique(body):
            slaves = np.flatnonzero(body == a)
            slaves = slaves[np.argsort(order_key[slaves], kind="stable")]
            passes += [(int(a), int(b), slaves, seg[seg_body == b])
                       for b in np.unique(seg_body) if b != a]
        self._surface, self._key = (gids, passes, exchange), key
        return self._surface

    def __call__(self, dt: float, v_old: np.ndarray) -> None:
        """Collective. Correct the nodes that penetrated another body at x^{n+1}; ``v_old``
        is v^{n−½} (for the booked work) and the nodes in contact go to the sliding
        surface."""
        model = self.model
        fe = model.fe
        gids, passes, exchange = self._surface_now()
        if model.surface is not None:
            model.surface.contact_gids = np.zeros(0, dtype=np.int64)
        if not passes:
            return
        x, v, m = exchange.gather(fe)
        touched, pairs = [], 0
        for a, b, slaves, sb in passes:
            length = segment_lengths(sb, x)
            radius = contact_search_radius(length, DEPTH_FRACTION_DEFAULT * length)
            search = self._candidates.setdefault((a, b), VerletPairs())
            cand = search.pairs(np.ascontiguousarray(x[slaves]),
                                np.ascontiguousarray(0.5 * (x[sb[:, 0]] + x[sb[:, 1]])),
                                radius, key=self._key)
            hits = find_contacts(x[slaves], sb, x, candidates=cand, seg_length=length)
            if hits.slave.size == 0:
                continue
            sl = slaves[hits.slave]
            slide_line_apply(x, v, m, x, v, m, sl, sb, hits.segment, dt=dt,
                             friction=model.friction.get((a, b), 0.0))
            pairs += int(sl.size)
            touched += [sl, sb[hits.segment].ravel()]
        if not touched:
            return
        held = fe.x[fe.fixed]  # a held component (axis: r = 0) keeps its position too
        v_pred = fe.v.copy()
        exchange.scatter(fe, x, v)
        fe.x[fe.fixed] = held
        # Booked: the work of the contact impulses on the time-centred velocity,
        # −Σ m Δv·(v^{n−½} + v^{n+½})/2, the form the central-difference energy balance sees.
        o = fe.owned_nodes()
        dv = fe.v[o] - v_pred[o]
        model.ledger.fe["body_contact"] -= float(
            (fe.mass[o, None] * dv * 0.5 * (v_old[o] + fe.v[o])).sum())
        self.pairs_corrected += pairs
        if model.surface is not None:
            model.surface.contact_gids = gids[np.unique(np.concatenate(touched))]
