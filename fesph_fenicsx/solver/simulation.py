"""The explicit step as a short list of stages, the time step and the balances.

Central difference (ALGORITHM.md §3.1): v^{n+½} = v^{n−½} + Δt̄ M⁻¹(f_ext − f_int),
x^{n+1} = xⁿ + Δt v^{n+½}. A step is three phases of stages, each stage there only when the
scene has what it needs (:meth:`Simulation.plan`):

- predict: the FE nodes, the slide lines between FE bodies, the particles, the slide lines
  between particles and the FE surface;
- update: the particles' and the cells' strain rate and constitutive update, conversion;
- forces: the particles' accelerations (their push on ghost cells goes to the FE nodes),
  the FE internal force.

Every stage counts its calls and time in :attr:`Simulation.timers`.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading

import numpy as np
from mpi4py import MPI

from ..contact.body_contact import BodyContact
from ..coupling.conversion import (
    Conversion,
    SlidingSurface,
    allgather_particle_data,
    cell_particle_data,
    lattice_particle_data,
)
from ..coupling.ghosts import GhostCoupling
from ..coupling.slide_lines import ParticleSlideLines
from ..fe.stage import FEStage
from ..scene import Scene
from ..sph.stage import ParticleStage
from .model import Model
from .settings import InstabilityError, Settings


class Simulation:
    """One run of a scene with one method.

    Collective: construct, :meth:`step` and :meth:`run` on every rank of ``scene.comm``.

    Attributes:
        model: the state the stages share (:class:`~fesph_fenicsx.solver.model.Model`):
            ``fe`` (nodes and cells), ``particles``, the ``ledger`` of booked energy.
        fe_stage, particle_stage, body_contact, slide_lines, conversion: the stages (None
            where the scene has no use for one; the particle stage comes with the first
            particle).
        t, n: time (s) and steps so far. dt_prev: the last step, s. dt_limits: the last
            step's stable steps (s, with the Courant number) of the cells and particles.
        history: one row per history interval (energies, booked terms, momentum, counts).
        E0, KE0: total and kinetic energy at t = 0, J.
    """

    def __init__(self, scene: Scene, settings: Settings, history_measures=None):
        self.settings = settings
        model = self.model = Model(scene, settings)
        if settings.method == "coupled" and not any(
                math.isfinite(m.conversion_strain) for m in model.materials):
            raise ValueError("Settings: method 'coupled' needs a body that can convert; every "
                             "material has conversion_strain = inf")
        fe = model.fe
        self.fe_stage = FEStage(model)
        self.body_contact = (BodyContact(model) if settings.method in ("fe", "coupled")
                             and len(fe.body_tags) > 1 else None)
        self.particle_stage = self.slide_lines = self.conversion = self._ghosts = None
        if settings.method == "coupled":
            model.surface = SlidingSurface(fe, model.walls, model.node_tol)
            self._ghosts = GhostCoupling(model)
            self.slide_lines = ParticleSlideLines(model)
            self.conversion = Conversion(model, self._particles_appeared)
        elif settings.method == "sph":
            with model.timers("setup"):
                self._all_cells_to_particles()
            self._particles_appeared()
        model.fe_on = model.any_rank(fe.active.any())
        self.history_measures = history_measures
        self.history: list[dict] = []
        self.history_interval = settings.history_interval or settings.end_time / 400.0
        self.t, self.n, self.dt_prev = 0.0, 0, 0.0
        self.dt_limits = {"fe": math.inf, "particles": math.inf}
        self._dt0 = None
        self._next_history = 0.0
        self._rested = False
        self._signal = 0  # a signal caught during run() on this rank
        self.interrupted_by = 0  # the signal that stops the run, the same on every rank
        self._plan = self.plan()
        self._forces()
        self.E0 = model.total_energy()
        self.KE0 = model.kinetic_energy()

    # -- checkpoint and restart -----------------------------------------------------------
    def checkpoint(self, path) -> None:
        """Collective. Write the whole state of the run to the file ``path`` (rank 0 writes;
        :mod:`~fesph_fenicsx.solver.checkpoint`). :meth:`restart` continues it bit for bit."""
        from . import checkpoint

        checkpoint.write(self, path)

    @classmethod
    def restart(cls, path, comm, history_measures=None) -> Simulation:
        """Collective. The run saved by :meth:`checkpoint` in ``path``, on ``comm`` (as many
        ranks as wrote it), with ``history_measures`` (functions are not saved)."""
        from . import checkpoint

        return checkpoint.read(path, comm, history_measures)

    def __getstate__(self) -> dict:
        # (the plan's stages are closures over this object; the user's measures function
        # is passed to restart again)
        return {k: v for k, v in self.__dict__.items()
                if k not in ("_plan", "history_measures")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.history_measures = None
        self._plan = self.plan()

    def _all_cells_to_particles(self) -> None:
        """Collective. Method sph: every body becomes particles at t = 0 (one per cell, or a
        lattice per body of ``settings.lattice``)."""
        model = self.model
        fe, s = model.fe, self.settings
        cells = np.arange(fe.n_cells)
        if s.lattice:
            for body, counts in sorted(s.lattice.items()):
                model.particles.append(**lattice_particle_data(fe, body, counts, s.h_factor))
            cells = np.flatnonzero(~np.isin(fe.body, sorted(s.lattice)))
        data = allgather_particle_data(model.comm, cell_particle_data(fe, cells, s.h_factor))
        if data["m"].size:
            model.particles.append(**data)
        fe.active[:] = False
        fe.update_mass()

    def _particles_appeared(self) -> None:
        """The first particles exist: from now on the step has the particle stages."""
        if self.particle_stage is None:
            self.particle_stage = ParticleStage(self.model, self._ghosts)

    # -- the step -------------------------------------------------------------------------
    def plan(self) -> dict[str, list[tuple[str, callable]]]:
        """The stages of a step for the scene as it is now, by phase: ``predict``,
        ``update``, ``forces`` (the list changes when the first particle appears or the
        last cell converts)."""
        m = self.model
        fe_on, particles = m.fe_on, self.particle_stage is not None
        predict, update, forces = [], [], []
        if fe_on:
            predict.append(("fe_predict", lambda: self.fe_stage.predict(self._dt, self._dt_avg)))
            if self.body_contact is not None:
                predict.append(("body_contact",
                                lambda: self.body_contact(self._dt, self.fe_stage.v_old)))
        if particles:
            predict.append(("sph_predict",
                            lambda: self.particle_stage.predict(self._dt, self._dt_avg)))
            update.append(("sph_update", lambda: self.particle_stage.update(self._dt)))
            forces.append(("sph_forces", self._particle_forces))
        if fe_on and particles and self.slide_lines is not None:
            predict.append(("slide_lines", self.slide_lines))
        if fe_on:
            update.append(("fe_update", lambda: self.fe_stage.update(self._dt)))
            if self.conversion is not None:
                update.append(("conversion", self._convert))
            forces.append(("fe_forces", lambda: self.fe_stage.forces(self._external)))
        return {"predict": predict, "update": update, "forces": forces}

    def _run_phase(self, phase: str) -> None:
        timers = self.model.timers
        for name, run in self._plan[phase]:
            with timers(name):
                run()

    def _particle_forces(self) -> None:
        self._external = self.particle_stage.forces()

    def _convert(self) -> None:
        conversions, fe_on = self.model.conversions, self.model.fe_on
        self.conversion()
        if self.model.conversions != conversions or self.model.fe_on != fe_on:
            self._plan = self.plan()

    def _forces(self) -> None:
        """Collective. The particles' accelerations and the FE forces at the current state."""
        self._external = None
        try:
            self._run_phase("forces")
        except FloatingPointError as err:  # (replicated particles: on every rank alike)
            raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                                   f"{err}") from err

    def step(self) -> None:
        """Collective. Advance by one time step (the phases of :meth:`plan`)."""
        self._dt = dt = self._time_step()
        self._dt_avg = 0.5 * dt if self.n == 0 else 0.5 * (self.dt_prev + dt)
        if self.model.walls_move:
            self.model.move_walls(self.t)
        try:
            self._run_phase("predict")
            if self.t >= self._next_history:
                self._record(dt)
            self._run_phase("update")
        except FloatingPointError as err:
            raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                                   f"{err}") from err
        self.dt_prev = dt
        self.t += dt
        self.n += 1
        self._forces()

    def _time_step(self) -> float:
        """Collective. The CFL step over cells and particles, and the health check that stops
        a bad run (with time, step and where)."""
        m, s = self.model, self.settings
        with m.timers("time_step"):
            dt_fe, forces_ok = self.fe_stage.stable_step() if m.fe_on else (math.inf, True)
            dt_p = self.particle_stage.stable_step() if self.particle_stage else math.inf
            dt_local = min(dt_fe, dt_p)
            bad = bool(m.errors) or not forces_ok or math.isnan(dt_local) or dt_local <= 0.0
            out = (dt_fe if math.isfinite(dt_fe) else 1e300,
                   dt_p if math.isfinite(dt_p) else 1e300, -float(bad), -float(self._signal))
            if m.comm.size > 1:
                out = np.array(out)
                m.comm.Allreduce(MPI.IN_PLACE, out, op=MPI.MIN)
        if out[2] < 0:
            self._raise_collective(forces_ok)
        if out[3] < 0:  # a rank caught SIGINT or SIGTERM: this step is the last
            self.interrupted_by = int(-out[3])
        lim_fe, lim_p = float(out[0]), float(out[1])
        self.dt_limits = {"fe": s.cfl * lim_fe if lim_fe < 1e300 else math.inf,
                          "particles": s.cfl * lim_p if lim_p < 1e300 else math.inf}
        dt = s.cfl * min(lim_fe, lim_p)
        if s.dt is not None:  # a fixed step, checked against the stable one
            if s.dt > min(lim_fe, lim_p):
                raise ValueError(
                    f"Settings: field 'dt' = {s.dt:.6g} s is above the stable time step "
                    f"{min(lim_fe, lim_p):.6g} s (Courant number 1, of the "
                    f"{'cells' if lim_fe <= lim_p else 'particles'}) at t = {self.t:.6e} s, "
                    f"step {self.n}: the run would go unstable")
            dt = s.dt
        if self._dt0 is None:
            self._dt0 = dt
        elif dt < s.dt_min_fraction * self._dt0:
            # A blow-up that stays finite shows as a collapsing time step: stop it here.
            m.report(f"time step collapsed to {dt:.3e} s, below {s.dt_min_fraction:g} x the "
                     f"first step {self._dt0:.3e} s (Settings.dt_min_fraction)")
            self._raise_collective(True)
        return min(dt, s.end_time - self.t) if self.t + dt > s.end_time else dt

    def _raise_collective(self, forces_ok: bool) -> None:
        m = self.model
        msgs = m.errors
        if not msgs and not forces_ok:
            f, fe = self.fe_stage.f, m.fe
            node = int(np.flatnonzero(~np.isfinite(f).all(axis=1))[0])
            msgs = [f"non-finite internal force at node {int(fe.global_node[node])} "
                    f"(x = {fe.x[node]} m)"]
        msgs = [msg for part in m.comm.allgather(msgs) for msg in part]
        raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                               + "; ".join(msgs or ["non-finite time step"]))

    # -- history and balances -------------------------------------------------------------
    def _record(self, dt: float) -> None:
        """Collective. One history row at tⁿ (kinetic energy from v^{n−½} and v^{n+½})."""
        m = self.model
        fe, P = m.fe, m.particles
        o = fe.owned_nodes()
        v_old = self.fe_stage.v_old if m.fe_on else fe.v
        ke = m.sum(float(0.25 * (fe.mass[o] * ((v_old[o] ** 2).sum(1)
                                               + (fe.v[o] ** 2).sum(1))).sum()))
        mom = m.sum((fe.mass[o, None] * fe.v[o]).sum(axis=0))
        if self.particle_stage is not None:
            p_old = self.particle_stage.v_old
            ke += float(0.25 * (P.m * ((p_old ** 2).sum(1) + (P.v ** 2).sum(1))).sum())
            mom = mom + (P.m[:, None] * P.v).sum(axis=0)
        ie = m.internal_energy()
        booked = m.ledger.totals(m.comm)
        row = {"time": self.t, "dt": dt, "step": self.n,
               "active_cells": m.sum(int(fe.active.sum())), "particles": P.n,
               "kinetic": ke, "internal": ie, **{f"booked_{k}": b for k, b in booked.items()},
               "total": ke + ie + sum(booked.values()),
               "momentum_x": float(mom[0]), "momentum_y": float(mom[1])}
        if self.history_measures is not None:
            row.update(self.history_measures(self))
        self.history.append(row)
        self._next_history += self.history_interval

    def kinetic_energy(self) -> float:
        """Collective. Kinetic energy of the nodes and particles, J."""
        return self.model.kinetic_energy()

    def internal_energy(self) -> float:
        """Collective. Internal energy of the active cells and the particles, J."""
        return self.model.internal_energy()

    def momentum(self) -> np.ndarray:
        """Collective. Linear momentum of the nodes and particles, kg m/s."""
        return self.model.momentum()

    def total_energy(self) -> float:
        """Collective. Kinetic + internal + everything booked (contact, erosion), J."""
        return self.model.total_energy()

    def energy_error(self) -> float:
        """Collective. |E_total − E₀| / E₀; when E₀ = 0 (a scene at rest, no internal
        energy) the change over the largest of |E₀| and the energy now in motion, internal
        energy and booked terms (0 while all stay 0)."""
        change = abs(self.total_energy() - self.E0)
        scale = max(abs(self.E0), self.model.energy_magnitude())
        return change / scale if scale > 0.0 else 0.0

    # -- the run --------------------------------------------------------------------------
    def at_rest(self) -> bool:
        """Collective. Whether the kinetic energy is below rest_fraction of its initial."""
        frac = self.settings.rest_fraction
        return frac is not None and self.kinetic_energy() < frac * self.KE0

    @property
    def status(self) -> str:
        """Where the run stands: "running", "end_time" (reached), "rest" (kinetic energy
        below rest_fraction·KE₀), "max_steps" (stopped at the step limit, not finished) or
        "interrupted" (by SIGINT or SIGTERM during :meth:`run`: :attr:`interrupted_by`)."""
        s = self.settings
        if self._rested:
            return "rest"
        if not self.t < s.end_time * (1 - 1e-12):
            return "end_time"
        if self.interrupted_by:
            return "interrupted"
        return "max_steps" if self.n >= s.max_steps else "running"

    @property
    def finished(self) -> bool:
        """Whether the run reached its end: end_time, or the body found at rest (not a run
        stopped at max_steps; see :attr:`status`)."""
        return self.status in ("end_time", "rest")

    def run(self, callback=None, until: float | None = None, catch_signals: bool = True
            ) -> bool:
        """Collective. Step until end_time, rest (KE below rest_fraction·KE₀, looked at every
        20 steps, with the energy error against ``settings.max_energy_error``) or max_steps.
        With ``until`` (s) it also stops at the first step that reaches that time, and a
        later call goes on: a run in pieces takes the same steps as a run in one call.

        With ``catch_signals`` (in the main thread), SIGINT and SIGTERM on any rank end the
        run after the step under way, on every rank at the same step: :attr:`status` is then
        "interrupted" and the caller can write what it has (a second signal stops at once).
        Returns :attr:`finished` (False at max_steps or interrupted: :attr:`status`)."""
        if until is not None and math.isnan(until):
            raise ValueError("Simulation.run: 'until' must be a time in s, got NaN")
        with self._signals_caught(catch_signals):
            while self.status == "running":
                if until is not None and self.t >= until:
                    return False
                self.step()
                if callback is not None:
                    callback(self)
                if self.n % 20 == 0 and not self.interrupted_by:
                    self._check_energy()
                    if self.at_rest():
                        self._rested = True
        return self.finished

    @contextlib.contextmanager
    def _signals_caught(self, enabled: bool):
        """SIGINT and SIGTERM only mark the run as interrupted while the block runs (signals
        that were ignored stay ignored; a second signal raises KeyboardInterrupt)."""
        if not enabled or threading.current_thread() is not threading.main_thread():
            yield
            return

        def caught(signum, frame):
            if self._signal:
                raise KeyboardInterrupt(f"signal {signum} received twice")
            self._signal = signum

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, caught)
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _check_energy(self) -> None:
        """Collective. Stop (InstabilityError) when the energy error passes
        ``settings.max_energy_error``, with the time, step and energy terms."""
        limit = self.settings.max_energy_error
        if limit is None:
            return
        err = self.energy_error()
        if not err > limit:
            return
        m = self.model
        booked = ", ".join(f"{k} {v:.6g}" for k, v in sorted(self.booked_totals().items()))
        raise InstabilityError(
            f"run stopped at t = {self.t:.6e} s, step {self.n}: the energy error {err:.4g} "
            f"passed Settings.max_energy_error = {limit:g} (initial energy {self.E0:.6g} J; "
            f"now kinetic {m.kinetic_energy():.6g} J, internal {m.internal_energy():.6g} J, "
            f"booked {booked or 'nothing'} J)")

    # -- what users read ------------------------------------------------------------------
    @property
    def fe(self):
        """The FE solid (:class:`~fesph_fenicsx.fe.FESolid`): nodes and cells."""
        return self.model.fe

    @property
    def particles(self):
        """The particles (:class:`~fesph_fenicsx.sph.ParticleSet`)."""
        return self.model.particles

    @property
    def comm(self):
        return self.model.comm

    @property
    def timers(self):
        """Wall time and calls per stage (:class:`~fesph_fenicsx.solver.timers.StageTimers`)."""
        return self.model.timers

    @property
    def booked(self) -> dict[str, float]:
        """The energy booked on the FE side, J per term (rank-local; see ``model.ledger``)."""
        return self.model.ledger.fe

    @property
    def booked_particles(self) -> dict[str, float]:
        """The energy booked on the particle side, J per term (the same on every rank)."""
        return self.model.ledger.particles

    def booked_totals(self) -> dict[str, float]:
        """Collective. Every booked energy term over all ranks, J."""
        return self.model.ledger.totals(self.model.comm)

    @property
    def conversions(self) -> int:
        """Steps with a cell conversion so far."""
        return self.model.conversions

    def particle_radius(self) -> np.ndarray:
        """Half the particle spacing h₀/(2 h_factor) of every particle, m (a read-only view of
        the run's own array)."""
        r = self.model.particle_radius().view()
        r.flags.writeable = False
        return r

    def n_particles(self) -> int:
        return self.model.particles.n

    def output_particles(self):
        """The particle set for writers and figures that gather from all ranks: the particles
        are replicated, so only rank 0 hands them on (None elsewhere, and None when there
        are none)."""
        P = self.model.particles
        return P if P.n and self.model.comm.rank == 0 else None
