"""The explicit step as a list of stages, the time step and the balances.

Central difference (ALGORITHM.md §3.1): v^{n+½} = v^{n−½} + Δt̄ M⁻¹(f_ext − f_int),
x^{n+1} = x^n + Δt v^{n+½}. A scene pays only for the stages it uses; every stage counts its
calls and time in :attr:`Simulation.timers`.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from . import constitutive
from .fe import FESolid
from .scene import Scene

METHODS = ("fe", "sph", "coupled")


class InstabilityError(RuntimeError):
    """The run produced a non-finite value or an impossible state; the message says where."""


@dataclass(frozen=True)
class Settings:
    """Run settings (SI units).

    Attributes:
        method: "fe" (erosion), "sph" or "coupled".
        end_time: simulated time to stop at, s.
        cfl: Courant number, 0 < CFL <= 1 (default 0.5, ALGORITHM.md §3.1 [choice]).
        rest_fraction: stop once the kinetic energy falls below this fraction of its
            initial value (None: run to end_time).
        Cq, Cl: quadratic and linear bulk-viscosity coefficients (§2.3).
        history_interval: simulated time between history rows, s (None: end_time/400).
        erosion: erode failed cells (§6); None means "only for method fe".
        max_steps: safety limit on the number of steps.
    """

    method: str = "fe"
    end_time: float = 100e-6  # s
    cfl: float = 0.5
    rest_fraction: float | None = 0.01
    Cq: float = constitutive.CQ_DEFAULT
    Cl: float = constitutive.CL_DEFAULT
    history_interval: float | None = None  # s
    erosion: bool | None = None
    max_steps: int = 10_000_000

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"Settings: field 'method' must be one of {METHODS}, "
                             f"got {self.method!r}")
        if not (self.end_time > 0 and math.isfinite(self.end_time)):
            raise ValueError(f"Settings: field 'end_time' must be > 0 s, got {self.end_time!r}")
        if not (0 < self.cfl <= 1):
            raise ValueError(f"Settings: field 'cfl' must be in (0, 1], got {self.cfl!r}")
        if self.rest_fraction is not None and not (0 < self.rest_fraction < 1):
            raise ValueError("Settings: field 'rest_fraction' must be in (0, 1) or None, "
                             f"got {self.rest_fraction!r}")
        if self.Cq < 0 or self.Cl < 0:
            raise ValueError("Settings: fields 'Cq' and 'Cl' must be >= 0")
        if self.history_interval is not None and not self.history_interval > 0:
            raise ValueError("Settings: field 'history_interval' must be > 0 s")
        if self.max_steps < 1:
            raise ValueError("Settings: field 'max_steps' must be >= 1")

    @property
    def erode(self) -> bool:
        return self.method == "fe" if self.erosion is None else self.erosion


class StageTimers:
    """Wall time and call count per stage (rank-local)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def __call__(self, name: str):
        return _Stage(self, name)

    def table(self) -> str:
        total = sum(self.seconds.values()) or 1.0
        rows = [f"{'stage':<16}{'calls':>10}{'seconds':>12}{'share':>8}"]
        for k in sorted(self.seconds, key=self.seconds.get, reverse=True):
            rows.append(f"{k:<16}{self.calls[k]:>10}{self.seconds[k]:>12.4f}"
                        f"{100 * self.seconds[k] / total:>7.1f}%")
        return "\n".join(rows)


class _Stage:
    __slots__ = ("t", "name", "t0")

    def __init__(self, timers: StageTimers, name: str):
        self.t, self.name = timers, name

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.t.seconds[self.name] += time.perf_counter() - self.t0
        self.t.calls[self.name] += 1
        return False


class Simulation:
    """One run of a scene with one method.

    Collective: construct, :meth:`step` and :meth:`run` on every rank of ``scene.comm``.
    """

    def __init__(self, scene: Scene, settings: Settings, history_measures=None):
        self.scene = scene
        self.settings = settings
        self.comm = scene.comm
        self.timers = StageTimers()
        materials = []
        for tag in sorted(scene.bodies):
            m = scene.bodies[tag].material
            if m not in materials:
                materials.append(m)
        self.materials = materials
        with self.timers("setup"):
            self.fe = FESolid(scene, materials)
        self.history_measures = history_measures
        self.t = 0.0
        self.n = 0
        self.dt_prev = 0.0
        self.walls = scene.walls
        # Energy booked outside the bodies' kinetic + internal energy, J.
        self.booked = defaultdict(float)  # contact, eroded_kinetic, eroded_internal
        self.eroded_mass = 0.0
        self.eroded_momentum = np.zeros(2)
        self._pending_error: str | None = None
        self.f = self._internal_force()
        self.history: list[dict] = []
        self.E0 = self.total_energy()
        self.KE0 = self.kinetic_energy()
        self._next_history = 0.0
        self.history_interval = settings.history_interval or settings.end_time / 400.0

    # -- reductions (collective) --------------------------------------------------------
    def _sum(self, value):
        return self.comm.allreduce(value, op=MPI.SUM)

    def kinetic_energy(self) -> float:
        return self._sum(self.fe.kinetic_energy())

    def internal_energy(self) -> float:
        return self._sum(self.fe.internal_energy())

    def momentum(self) -> np.ndarray:
        return self._sum(self.fe.momentum())

    def total_energy(self) -> float:
        """Kinetic + internal + everything booked (contact, erosion), J. Collective."""
        return self.kinetic_energy() + self.internal_energy() + self._sum(
            sum(self.booked.values()))

    def energy_error(self) -> float:
        """|E_total − E₀| / E₀. Collective."""
        return abs(self.total_energy() - self.E0) / max(abs(self.E0), 1e-300)

    # -- stages ----------------------------------------------------------------------------
    def _internal_force(self) -> np.ndarray:
        with self.timers("force"):
            self.fe.set_geometry()
            return self.fe.internal_force()

    def _time_step(self) -> float:
        """Collective. CFL time step; also the health check that stops a bad run."""
        fe, s = self.fe, self.settings
        with self.timers("time_step"):
            st = fe.state
            act = fe.active
            if act.any():
                l_alt, _ = fe.characteristic_lengths()
                cb = constitutive.bulk_sound_speed(st.rho, st.p, fe.par)
                cL = np.sqrt(cb * cb + 4.0 * fe.par.G / (3.0 * st.rho))
                Q = s.Cl * cb + s.Cq**2 * l_alt * np.maximum(-self._trD, 0.0) \
                    if hasattr(self, "_trD") else 0.0 * cb
                dt_cells = l_alt / (Q + np.sqrt(Q * Q + cL * cL))
                dt_local = float(np.min(dt_cells[act]))
            else:
                dt_local = math.inf
            bad = self._pending_error is not None or not (
                math.isfinite(dt_local) or not act.any()) or not np.isfinite(self.f).all()
            buf = np.array([dt_local if math.isfinite(dt_local) else 1e300, -float(bad)])
            out = np.empty(2)
            self.comm.Allreduce(buf, out, op=MPI.MIN)
        if out[1] < 0:
            self._raise_collective()
        dt = s.cfl * out[0]
        return min(dt, s.end_time - self.t) if self.t + dt > s.end_time else dt

    def _raise_collective(self) -> None:
        msg = self._pending_error
        if msg is None and not np.isfinite(self.f).all():
            node = int(np.flatnonzero(~np.isfinite(self.f).all(axis=1))[0])
            msg = (f"non-finite internal force at node {int(self.fe.global_node[node])} "
                   f"(x = {self.fe.x[node]} m)")
        msgs = [m for m in self.comm.allgather(msg) if m]
        raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                               + "; ".join(msgs or ["non-finite time step"]))

    def _wall_constraint(self, x, v_old, v, mass, dt) -> float:
        """Rigid frictionless walls on node velocities (push, never pull).

        A node that would cross a wall in this step gets the normal velocity that puts it on
        the wall. Returns the work the walls take out (J, owned nodes), −Σ mΔv·(vⁿ⁻½ + vⁿ⁺½)/2:
        zero for a node resting on the wall, ½mv² for a node stopped dead.
        """
        removed = 0.0
        for w in self.walls:
            n = np.asarray(w.normal)
            gap = np.maximum((x - np.asarray(w.point)) @ n, 0.0)
            vn = v @ n
            limit = -gap / dt
            hit = vn < limit
            if hit.any():
                idx = np.flatnonzero(hit)
                dv = (limit[idx] - vn[idx])[:, None] * n
                v[idx] += dv
                own = idx < self.fe.n_owned_nodes
                work = -(mass[idx, None] * dv * 0.5 * (v_old[idx] + v[idx])).sum(axis=1)
                removed += float(work[own].sum())
        return removed

    def step(self) -> None:
        """Collective. Advance by one time step."""
        fe, s = self.fe, self.settings
        dt = self._time_step()
        dt_avg = 0.5 * dt if self.n == 0 else 0.5 * (self.dt_prev + dt)
        with self.timers("velocity"):
            act = fe.node_active
            v_old = fe.v
            v = v_old.copy()
            v[act] -= dt_avg * self.f[act] / fe.mass[act, None]
            v[fe.fixed] = 0.0
        with self.timers("contact"):
            self.booked["contact"] += self._wall_constraint(fe.x, v_old, v, fe.mass, dt)
        if self.t >= self._next_history:
            self._record(v_old, v, dt)
        with self.timers("strain_rate"):
            x_new = fe.x + dt * v
            x_mid = fe.x + 0.5 * dt * v
            D, W = fe.velocity_gradient(x_mid, v)
            area = fe.area(x_new)
            self._trD = np.trace(D, axis1=1, axis2=2)
        self._check_cells(area)
        with self.timers("constitutive"):
            rho_new = np.where(fe.active, fe.cell_mass / np.maximum(fe.cell_volume(x_new),
                                                                     1e-300), fe.state.rho)
            _, lq = fe.characteristic_lengths(x_new)
            cb = constitutive.bulk_sound_speed(fe.state.rho, fe.state.p, fe.par)
            q = constitutive.artificial_viscosity(rho_new, lq, self._trD, cb, s.Cq, s.Cl)
            try:
                constitutive.update(fe.state, rho_new, D, W, dt, fe.par, q,
                                    failed=fe.failed if s.erode else None)
            except constitutive.EOSLimitError as err:
                c = err.index
                self._pending_error = (f"cell {c} at {fe.centroid(x_new)[c]} m: {err}")
            if s.erode:
                fe.failed |= fe.active & (fe.state.eps_p >= fe.par.failure_strain)
        fe.x = x_new
        fe.v = v
        self.dt_prev = dt
        self.t += dt
        self.n += 1
        self.f = self._internal_force()

    def _check_cells(self, area) -> None:
        """Erode failed cells about to invert; any other inverted cell stops the run."""
        fe = self.fe
        ratio = area / fe.area0
        changed = 0
        if self.settings.erode:
            gone = np.flatnonzero(fe.active & fe.failed & (ratio < 0.05))
            if gone.size:
                self._erode(gone)
                changed = gone.size
        if self.comm.allreduce(changed):
            with self.timers("mass"):
                fe.update_mass()
        bad = np.flatnonzero(fe.active & (ratio <= 0.0))
        if bad.size and self._pending_error is None:
            c = int(bad[0])
            self._pending_error = (f"cell {c} inverted (area ratio {ratio[c]:.3g}) at "
                                   f"{fe.centroid()[c]} m")

    def _erode(self, cells) -> None:
        lost = self.fe.deactivate(cells)
        own = 1.0  # cells are always owned
        self.booked["eroded_kinetic"] += own * lost["kinetic"]
        self.booked["eroded_internal"] += own * lost["internal"]
        self.eroded_mass += lost["mass"]
        self.eroded_momentum += lost["momentum"]

    def _record(self, v_old, v_new, dt) -> None:
        fe = self.fe
        o = fe.owned_nodes()
        ke = self._sum(float(0.25 * (fe.mass[o] * ((v_old[o] ** 2).sum(1)
                                                    + (v_new[o] ** 2).sum(1))).sum()))
        ie = self.internal_energy()
        booked = {k: self._sum(v) for k, v in self.booked.items()}
        row = {"time": self.t, "dt": dt, "step": self.n,
               "active_cells": self._sum(int(fe.active.sum())), "particles": 0,
               "kinetic": ke, "internal": ie, **{f"booked_{k}": b for k, b in booked.items()},
               "total": ke + ie + sum(booked.values()),
               "momentum_x": self._sum(float((fe.mass[o] * v_new[o, 0]).sum())),
               "momentum_y": self._sum(float((fe.mass[o] * v_new[o, 1]).sum()))}
        if self.history_measures is not None:
            row.update(self.history_measures(self))
        self.history.append(row)
        self._next_history += self.history_interval

    def at_rest(self) -> bool:
        frac = self.settings.rest_fraction
        return frac is not None and self.kinetic_energy() < frac * self.KE0

    def run(self, callback=None) -> None:
        """Collective. Step until end_time, rest (KE below rest_fraction·KE₀) or max_steps."""
        s = self.settings
        check_every = 20
        while self.t < s.end_time * (1 - 1e-12) and self.n < s.max_steps:
            self.step()
            if callback is not None:
                callback(self)
            if self.n % check_every == 0 and self.at_rest():
                break
