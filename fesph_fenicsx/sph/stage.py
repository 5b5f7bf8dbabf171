"""The particles' part of the explicit step (ALGORITHM.md §3.2): the stable step with its
health check, the predictor, the update from the velocity gradient, and the forces."""

from __future__ import annotations

import numpy as np

from . import integrate
from .kernel import NU
from .neighbours import NeighbourSearch
from .rates import RateEvaluation


class ParticleStage:
    """Leapfrog for the particles: v^{n+½} = v^{n−½} + Δt̄ aⁿ, x^{n+1} = xⁿ + Δt v^{n+½};
    then the rates at x^{n+1} with v^{n+½} (D, W by eq. 1) and the constitutive update;
    then the accelerations at the new state.

    In the coupled method FE cells next to the particles join the sums as ghosts
    (``ghosts``, a :class:`~fesph_fenicsx.coupling.ghosts.GhostCoupling`); the evaluations
    with ghosts and those without (the force sums when the ghosts give no momentum) keep a
    neighbour list each.

    Attributes:
        a: the particles' accelerations aⁿ, m/s². de_at_n: the pairwise energy rate that
            pairs with aⁿ (at xⁿ, σⁿ), W/kg.
        rates, rates_plain: the rate evaluations with and without ghosts.
    """

    def __init__(self, model, ghosts=None):
        self.model = model
        s = model.settings
        self.ghosts = ghosts
        opt = s.sph

        def evaluation():
            search = NeighbourSearch(support=opt.support, skin=opt.skin, comm=model.comm,
                                     planes=model.planes)
            return RateEvaluation(model.mode, opt, search)

        self.rates = evaluation()
        self.rates_plain = evaluation() if ghosts is not None else self.rates
        self.pairwise = s.sph_energy == "pairwise"
        self.nu = NU[model.mode]
        self.h_factor = float(s.h_factor)
        self.a = np.zeros((model.particles.n, 2))
        self.de_at_n = np.zeros(0)
        self.v_old = np.zeros((0, 2))

    def stable_step(self) -> float:
        """The particles' CFL limit before the Courant number, s (inf on a bad particle,
        which is reported)."""
        model = self.model
        P = model.particles
        dt, bad = integrate.stable_step(P.kin, P.rho, P.p, P.e,
                                        model.particle_parameters().table, self.h_factor)
        if bad >= 0:
            model.report(f"particle {bad} (id {int(P.id[bad])}) at x = {P.x[bad]} m has "
                         f"density {P.rho[bad]:.6g} kg/m^3, h = {P.h[bad]:.6g} m, "
                         f"v = {P.v[bad]} m/s")
        return dt

    def predict(self, dt: float, dt_avg: float) -> None:
        """v^{n+½}, the walls, x^{n+1} (reflected at the symmetry planes), in place; v^{n−½} kept
        in :attr:`v_old`. The walls' work is booked as ``particle_contact`` and
        ``particle_friction``, the work against gravity as ``particle_gravity``."""
        model = self.model
        P = model.particles
        if self.a.shape[0] != P.n:
            self.a = np.zeros((P.n, 2))
        self.v_old, (pushed, rubbed), lifted = integrate.predict(
            P.kin, self.a, model.particle_radius(), (float(dt), float(dt_avg)), model.walls,
            model.gravity, model.planes)
        booked = model.ledger.particles
        booked["particle_contact"] += pushed
        booked["particle_friction"] += rubbed
        booked["particle_gravity"] += lifted

    def _evaluate(self, for_momentum: bool):
        """Collective. The rates at the particles' current state, with the ghosts of this
        evaluation; returns (rates, ghosts). The update's evaluation needs no stress forces,
        only the ghosts' share of the work when there are ghosts."""
        model = self.model
        g = self.ghosts.ghosts(for_momentum) if self.ghosts is not None else None
        evaluation = self.rates if g is not None or self.ghosts is None else self.rates_plain
        rates = evaluation(model.particles, g, model.particle_parameters(),
                           forces=for_momentum or g is not None)
        model.timers.add("neighbours", rates.seconds_neighbours, int(rates.rebuilt))
        return rates, g

    def update(self, dt: float) -> None:
        """Collective. D and W from v^{n+½} at x^{n+1} (eq. 1), continuity, the shared
        constitutive update, the energy and eq. (2) for h (:func:`integrate.update`)."""
        model = self.model
        P = model.particles
        rates, _ = self._evaluate(for_momentum=False)
        if self.pairwise:
            energy = (True, rates.de_dt, self.de_at_n)
        else:
            energy = (False, rates.de_visc_dt, np.zeros(0))
        bad = integrate.update(P.state, P.history, model.particle_parameters().table,
                               (rates.D, rates.W), float(dt), energy,
                               (P.h, P.h0, P.rho0, self.nu))
        if bad >= 0 and not (np.isfinite(rates.D[bad]).all() and np.isfinite(P.v[bad]).all()):
            model.report(f"particle {bad} (id {int(P.id[bad])}) at x = {P.x[bad]} m: its "
                         f"velocity {P.v[bad]} m/s or strain rate is not finite (the "
                         f"accelerations went unstable)")
        elif bad >= 0:
            rho = P.rho[bad] * (1.0 - 0.5 * dt * np.trace(rates.D[bad]))
            rho /= 1.0 + 0.5 * dt * np.trace(rates.D[bad])
            par = model.particle_parameters()
            model.report(f"particle {bad} at {P.x[bad]} m: density {rho:.6g} kg/m^3 is past "
                         f"the Mie-Grueneisen limit (eta = {1 - par.rho0[bad] / rho:.4g}, "
                         f"1/s = {1 / par.s[bad]:.4g})")

    def forces(self) -> np.ndarray | None:
        """Collective. The accelerations aⁿ⁺¹ at the new state; returns this rank's nodal
        forces of the ghosts' push on the particles (None without ghosts)."""
        rates, g = self._evaluate(for_momentum=True)
        self.a = rates.dv_dt
        self.de_at_n = rates.de_dt
        if self.ghosts is None:
            return None
        return self.ghosts.reaction(g, rates.ghost_force)
