"""The explicit step as a list of stages, the time step and the balances.

Central difference (ALGORITHM.md §3.1): v^{n+½} = v^{n−½} + Δt̄ M⁻¹(f_ext − f_int),
x^{n+1} = x^n + Δt v^{n+½}. A scene pays only for the stages it uses; every stage counts its
calls and time in :attr:`Simulation.timers`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numba
import numpy as np
from mpi4py import MPI

from . import constitutive
from . import sph as _sph
from .constitutive import (
    _bulk_sound_speed_kernel,
    _min_stable_step_kernel,
    all_finite,
    first_bad_point,
)
from .conversion import (
    H_FACTOR,
    allgather_particle_data,
    cell_particle_data,
    conversion_candidates,
    count_conversion_candidates,
    lattice_particle_data,
    sliding_surface_conversions,
)
from .fe import FESolid, _predict_velocity_kernel, _stable_time_step_kernel
from .interface import (
    _GHOST_CELL_BITS,
    DEPTH_FRACTION_DEFAULT,
    XI_TOL_DEFAULT,
    BoundaryTracker,
    GhostSearch,
    NodeExchange,
    VerletPairs,
    _check_masses,
    _ghost_fields,
    _ghost_list_test,
    _ghost_node_means,
    _ghost_reaction_kernel,
    _one_rank_surface,
    _particle_contacts,
    _particle_slide_kernel,
    _particle_slide_step,
    active_counts,
    any_point_within,
    booked_sum,
    contact_search_radius,
    fe_ghosts,
    fe_ghosts_moved,
    find_contacts,
    ghost_reaction,
    owned_nodes_among,
    points_in_active_cells,
    segment_lengths,
    shifted_segments,
    slide_line_apply,
    sliding_surface_candidates,
    wall_velocity_constraint,
    write_back_nodes,
)
from .materials import PointParameters
from .scene import Scene
from .sph import (
    HAVE_NUMBA,
    NU,
    GhostSet,
    NeighbourSearch,
    ParticleSet,
    SPHOptions,
    _needs_build_loop,
    _rates_loop,
    compute_rates,
)

METHODS = ("fe", "sph", "coupled")
_NO_REACH = np.zeros(0)


#: One rank rebuilds the slide-line surface in one compiled pass and does each particle
#: slide-line step (gather of the surface nodes, pushed-out segments, candidate pairs,
#: search, in-cell test, correction, write-back) in one compiled call; tests switch it off
#: to compare with the separate steps.
_ONE_CALL_SLIDE = True

#: The particles' predictor (v^{n+½}, walls, x^{n+1}, axis reflection) and the constitutive
#: part of their update (continuity, the shared update, the energy, the base of eq. (2)) each
#: in one compiled call (:func:`_sph_predict_kernel`, :func:`_sph_update_kernel`) instead of
#: ~10–20 small NumPy calls; tests switch it off to compare with the NumPy steps.
_ONE_CALL_PARTICLES = True

#: The FE nodes' predictor (v^{n+½} with the held components, walls, x^{n+1}) in one
#: compiled call (:func:`_fe_predict_kernel`); tests switch it off to compare.
_ONE_CALL_FE = True

#: With particles, the time step's FE and particle limits and its health checks (a bad
#: particle, non-finite forces) in one compiled call (:func:`_time_step_kernel`); tests
#: switch it off to compare.
_ONE_CALL_TIME_STEP = True

#: One rank: the first rate call of a step takes the ghosts' state (mass, density, stress,
#: sound speed, h) from the force call of the step before when neither the cells nor their
#: state changed in between (only the nodes moved); tests switch it off to compare.
_REUSE_GHOST_STATE = True

#: One rank, coupled: a step's first rate call and the particles' update after it (the
#: ghost list's reuse test, the ghosts' node means, the neighbour list's reuse test, the
#: rates, :func:`_sph_update_kernel`) in one compiled call (:func:`_rate_update_kernel`)
#: when both lists stand and the ghosts' state is the force call's; tests switch it off.
_ONE_CALL_RATE_UPDATE = True

#: One rank, coupled: the force call at the end of a step (sound speeds, the ghosts' fields,
#: the neighbour list's reuse test, the rates and the ghosts' reaction on the FE nodes) in
#: one compiled call (:func:`_force_rates_kernel`) when the ghost cells are those of the
#: step's first rate call; tests switch it off to compare.
_ONE_CALL_FORCES = True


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
        dt_min_fraction: stop (InstabilityError) when the time step falls below this
            fraction of the first one, as LS-DYNA's DTMIN does.
        sph: options of the SPH rate evaluation (kernel, viscosity, momentum form).
        h_factor: h₀ / (cell or lattice size), ALGORITHM.md §3.2 [choice] 1.2–1.5.
        lattice: method "sph" only: body index -> (n_x, n_y) particle counts on a regular
            lattice over the body (default: one particle per cell, same state as the cell).
        convert_anywhere: method "coupled": convert past the conversion strain anywhere, not
            only on a sliding surface (for comparison).
        ghost_momentum: method "coupled": ghost cells act in the particles' momentum sums too,
            and their push is returned to the FE nodes (momentum-conserving two-way
            coupling); False: ghosts only complete the velocity gradient and the FE feels
            the particles through the slide lines alone.
        slide_positions: method "coupled": let the slide line also move particle and nodes
            back onto the contact (eq. 3's positional step); off, it corrects velocities only
            (a particle that appears overlapping its neighbours' cells is not kicked out).
        sph_energy: how particles integrate their internal energy: "pairwise" (the rate of
            the symmetric momentum form, which conserves total energy with it) or
            "constitutive" (σ:D/ρ from the corrected D, as FE cells do, plus the viscous
            heating). See benchmarks/MEASUREMENTS.md for the choice.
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
    dt_min_fraction: float = 1e-3
    sph: SPHOptions = dataclasses.field(default_factory=SPHOptions)
    h_factor: float = H_FACTOR
    lattice: dict | None = None
    sph_energy: str = "pairwise"
    convert_anywhere: bool = False
    ghost_momentum: bool = True
    slide_positions: bool = False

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
        if not (0 < self.dt_min_fraction < 1):
            raise ValueError("Settings: field 'dt_min_fraction' must be in (0, 1), "
                             f"got {self.dt_min_fraction!r}")
        if self.max_steps < 1:
            raise ValueError("Settings: field 'max_steps' must be >= 1")
        if not (self.h_factor > 0 and math.isfinite(self.h_factor)):
            raise ValueError(f"Settings: field 'h_factor' (h0 / cell size) must be > 0, "
                             f"got {self.h_factor!r}")
        if self.sph_energy not in ("pairwise", "constitutive"):
            raise ValueError("Settings: field 'sph_energy' must be 'pairwise' or "
                             f"'constitutive', got {self.sph_energy!r}")
        if self.lattice is not None and self.method != "sph":
            raise ValueError("Settings: field 'lattice' is only for method 'sph'")

    @property
    def erode(self) -> bool:
        return self.method == "fe" if self.erosion is None else self.erosion


class StageTimers:
    """Wall time and call count per stage (rank-local).

    ``with timers("name"):`` times a block. Each stage is one reused object that adds to
    its own two numbers (a stage must not be nested in itself); :attr:`seconds` and
    :attr:`calls` are dicts made from them on request."""

    def __init__(self) -> None:
        self._stages: dict[str, _Stage] = {}

    def __call__(self, name: str) -> _Stage:
        stage = self._stages.get(name)
        if stage is None:
            stage = self._stages[name] = _Stage()
        return stage

    def add(self, name: str, seconds: float, calls: int = 1) -> None:
        """Book time measured elsewhere (e.g. inside a call) to a stage."""
        stage = self(name)
        stage.seconds += seconds
        stage.calls += calls

    @property
    def seconds(self) -> Mapping[str, float]:
        """Seconds per stage so far (a read-only snapshot: book time with :meth:`add`)."""
        return MappingProxyType({k: st.seconds for k, st in self._stages.items()})

    @property
    def calls(self) -> Mapping[str, int]:
        """Calls per stage so far (a read-only snapshot)."""
        return MappingProxyType({k: st.calls for k, st in self._stages.items()})

    def table(self, wall: float | None = None) -> str:
        """Stages by time. The share is of ``wall`` (the run's wall time, s) if given, else of
        the sum over stages; stages nest (``neighbours`` and part of ``ghosts`` are inside
        ``sph_rates``), so the shares of a sum count those twice."""
        seconds, calls = self.seconds, self.calls
        total = (wall if wall else sum(seconds.values())) or 1.0
        rows = [f"{'stage':<16}{'calls':>10}{'seconds':>12}"
                f"{'of wall' if wall else 'of sum':>9}"]
        for k in sorted(seconds, key=seconds.get, reverse=True):
            rows.append(f"{k:<16}{calls[k]:>10}{seconds[k]:>12.4f}"
                        f"{100 * seconds[k] / total:>8.1f}%")
        return "\n".join(rows)


class _Stage:
    __slots__ = ("calls", "seconds", "t0")

    def __init__(self) -> None:
        self.seconds, self.calls, self.t0 = 0.0, 0, 0.0

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.seconds += time.perf_counter() - self.t0
        self.calls += 1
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
        self._coupled = settings.method == "coupled"
        if self._coupled and not any(math.isfinite(m.conversion_strain) for m in materials):
            raise ValueError("Settings: method 'coupled' needs a body that can convert; every "
                             "material has conversion_strain = inf")
        self._converted = np.zeros(self.fe.n_cells, dtype=bool)
        self._converted_nodes = np.zeros(self.fe.n_nodes, dtype=bool)  # on any rank
        # m: a node this close to a wall is on it (the same on every rank).
        self._wall_tol = 1e-6 * math.sqrt(self.comm.allreduce(
            float(self.fe.area0.min(initial=math.inf)), op=MPI.MIN))
        self._segments = None
        self._segments_version = 0
        self._boundary_cache: dict[bool, tuple] = {}
        self._boundary: BoundaryTracker | None = None  # built on first use
        # Slide lines between FE bodies (ALGORITHM.md §5.2): only with two bodies or more.
        node_body = np.full(self.fe.n_nodes, -1, dtype=np.int64)
        node_body[self.fe.cells] = self.fe.body[:, None]
        self._node_body = node_body
        self._body_contact = (settings.method in ("fe", "coupled")
                              and len(self.fe.body_tags) > 1)
        self._body_surface, self._body_surface_key = None, None
        self._contact_gids = np.zeros(0, dtype=np.int64)  # nodes in body contact this step
        self._body_pairs: dict[tuple[int, int], VerletPairs] = {}  # candidates per body pair
        self.body_contact_pairs = 0
        self._slide_pairs = VerletPairs()  # particle–segment candidates of the slide lines
        self._wall_points = np.array([w.point for w in scene.walls], dtype=np.float64
                                     ).reshape(-1, 2)
        self._wall_normals = np.array([w.normal for w in scene.walls], dtype=np.float64
                                      ).reshape(-1, 2)
        self.conversions = 0
        self.slide_line_pairs = 0
        self.history_measures = history_measures
        self.t = 0.0
        self.n = 0
        self.dt_prev = 0.0
        self.dt_limits = {"fe": math.inf, "particles": math.inf}  # of the last step, s
        self.walls = scene.walls
        self.mode = scene.mode
        # Energy booked outside the bodies' kinetic + internal energy, J. FE terms are
        # rank-local (summed on demand); particle terms are replicated on every rank.
        # Every key exists on every rank from the start: reductions run over a fixed list.
        self.booked = {"contact": 0.0, "eroded_kinetic": 0.0, "eroded_internal": 0.0,
                       "body_contact": 0.0}
        self.booked_particles = defaultdict(float)  # particle_contact, conversion
        self.eroded_mass = 0.0
        self.eroded_momentum = np.zeros(2)
        self._pending_error: str | None = None
        # Particles are replicated on every rank (a halo exchange comes later); the SPH
        # pair sums are split over the ranks (NeighbourSearch with the comm).
        self.particles = ParticleSet()
        self.search = NeighbourSearch(support=settings.sph.support, skin=settings.sph.skin,
                                      comm=self.comm)
        self.search_plain = NeighbourSearch(support=settings.sph.support,
                                            skin=settings.sph.skin, comm=self.comm)
        self.a_particles = np.zeros((0, 2))
        self._ppar: PointParameters | None = None
        self._ppar_key: tuple[int, int] | None = None  # _particle_par() cache
        self._radius_key: tuple[int, int] | None = None  # particle_radius() cache
        if settings.method == "sph":
            with self.timers("setup"):
                self._all_cells_to_particles()
        self._fe_on = self.comm.allreduce(int(self.fe.active.any())) > 0
        self._last_ghosts = None
        self.ghost_search = GhostSearch(skin=settings.sph.ghost_skin)
        self._ghost_conversions = -1
        self._fe_updates = 0  # FE state updates so far
        self._trD = np.zeros(self.fe.n_cells)  # tr D of the last FE update (for the time step)
        self._ghost_reuse = None  # (cells, (FE updates, conversions), ghosts) of a force call
        self._de_at_n = np.zeros(0)
        self.f = np.zeros_like(self.fe.x)
        self._forces()
        self.history: list[dict] = []
        self.E0 = self.total_energy()
        self.KE0 = self.kinetic_energy()
        self._next_history = 0.0
        self._rested = False  # run() found the body at rest
        self.history_interval = settings.history_interval or settings.end_time / 400.0

    def _all_cells_to_particles(self) -> None:
        """Collective. Method sph: every body becomes particles at t = 0."""
        fe, s = self.fe, self.settings
        if s.lattice:
            for body, counts in sorted(s.lattice.items()):
                self.particles.append(**lattice_particle_data(fe, body, counts, s.h_factor))
            missing = set(range(len(fe.body_tags))) - set(s.lattice)
            cells = np.flatnonzero(np.isin(fe.body, sorted(missing)))
        else:
            cells = np.arange(fe.n_cells)
        data = allgather_particle_data(self.comm, cell_particle_data(fe, cells, s.h_factor))
        if data["m"].size:
            self.particles.append(**data)
        fe.active[:] = False
        fe.update_mass()

    def n_particles(self) -> int:
        return self.particles.n

    def output_particles(self):
        """The particle set for writers and figures that gather from all ranks: the particles
        are replicated on every rank, so only rank 0 hands them on (None elsewhere, and
        None when there are none)."""
        return self.particles if self.particles.n and self.comm.rank == 0 else None

    def particle_radius(self) -> np.ndarray:
        """Half the particle spacing, h₀/(2 h_factor) (m): the particle's reach to a wall.
        Read-only, kept until particles are added or removed: h₀ is fixed per particle
        once appended (nothing writes ``ParticleSet.h0`` afterwards; code that does must
        not rely on this cache)."""
        P = self.particles
        key = (P.n, P.next_id)
        if self._radius_key != key:
            r = 0.5 * P.h0 / self.settings.h_factor
            r.flags.writeable = False
            self._radius, self._radius_max = r, float(r.max(initial=0.0))
            self._radius_key = key
        return self._radius

    def _particle_radius_max(self) -> float:
        """The largest :meth:`particle_radius` (m; 0 without particles)."""
        self.particle_radius()
        return self._radius_max

    # -- reductions (collective) --------------------------------------------------------
    def _any_rank(self, flag) -> bool:
        """Collective. Whether ``flag`` holds on some rank."""
        flag = bool(flag)
        return flag if self.comm.size == 1 else bool(self.comm.allreduce(int(flag)))

    def _sum(self, value):
        """Collective. ``value`` summed over the ranks (itself on one rank)."""
        return value if self.comm.size == 1 else self.comm.allreduce(value, op=MPI.SUM)

    def _sum_counts(self, *counts: int) -> tuple[int, ...]:
        """Collective. Integer counts summed over the ranks (no collective on one rank)."""
        buf = np.array(counts, dtype=np.int64)
        if self.comm.size > 1:
            self.comm.Allreduce(MPI.IN_PLACE, buf, op=MPI.SUM)
        return tuple(int(c) for c in buf)

    def kinetic_energy(self) -> float:
        P = self.particles
        return self._sum(self.fe.kinetic_energy()) + float(
            0.5 * (P.m * (P.v**2).sum(axis=1)).sum())

    def internal_energy(self) -> float:
        P = self.particles
        return self._sum(self.fe.internal_energy()) + float((P.m * P.e).sum())

    def momentum(self) -> np.ndarray:
        P = self.particles
        return self._sum(self.fe.momentum()) + (P.m[:, None] * P.v).sum(axis=0)

    def total_energy(self) -> float:
        """Kinetic + internal + everything booked (contact, erosion), J. Collective."""
        return (self.kinetic_energy() + self.internal_energy()
                + self._sum(sum(self.booked.values())) + sum(self.booked_particles.values()))

    def energy_error(self) -> float:
        """|E_total − E₀| / E₀. Collective."""
        return abs(self.total_energy() - self.E0) / max(abs(self.E0), 1e-300)

    # -- stages ----------------------------------------------------------------------------
    def _time_step(self) -> float:
        """Collective. CFL time step over cells and particles; also the health check that
        stops a bad run (with time, step and where)."""
        fe, s = self.fe, self.settings
        with self.timers("time_step"):
            dt_fe = dt_p = math.inf
            P = self.particles
            trD = self._trD
            if _ONE_CALL_TIME_STEP and P.n and self._pending_error is None:
                st, par, pp = fe.state, fe.par, self._particle_par()
                dt_fe, dt_p, i, forces_ok = _time_step_kernel(
                    self._fe_on, fe.x, fe.cells, fe.orientation, fe.active, st.rho, st.p,
                    par.rho0, par.c0, par.s, par.gamma0, par.G, trD, float(s.Cq),
                    float(s.Cl), P.x, P.v, P.rho, P.h, P.e, P.p, pp.rho0, pp.c0, pp.s,
                    pp.gamma0, pp.G, float(s.h_factor), self.f)
                if i >= 0:
                    self._check_particles()  # names the particle
            else:
                if self._fe_on:  # (inf on a rank without active cells)
                    dt_fe = fe.stable_time_step(trD, s.Cq, s.Cl)
                if P.n:
                    self._check_particles()
                    if self._pending_error is None:
                        dt_p = constitutive.min_stable_step(P.rho, P.p, self._particle_par(),
                                                            P.h, P.v, s.h_factor)
                forces_ok = constitutive.all_finite(self.f)
            dt_local = min(dt_fe, dt_p)
            bad = (self._pending_error is not None or not forces_ok
                   or math.isnan(dt_local) or dt_local <= 0.0)
            out = (dt_fe if math.isfinite(dt_fe) else 1e300,
                   dt_p if math.isfinite(dt_p) else 1e300, -float(bad))
            if self.comm.size > 1:
                out = np.array(out)
                self.comm.Allreduce(MPI.IN_PLACE, out, op=MPI.MIN)
        if out[2] < 0:
            self._raise_collective()
        # The two stable steps (s, with the Courant number; inf without cells/particles).
        lim_fe, lim_p = float(out[0]), float(out[1])
        self.dt_limits = {"fe": s.cfl * lim_fe if lim_fe < 1e300 else math.inf,
                          "particles": s.cfl * lim_p if lim_p < 1e300 else math.inf}
        dt = s.cfl * min(lim_fe, lim_p)
        if self.n == 0:
            self._dt0 = dt
        elif dt < s.dt_min_fraction * self._dt0:
            # A blow-up that stays finite shows as a collapsing time step: stop it here.
            self._pending_error = (f"time step collapsed to {dt:.3e} s, below "
                                   f"{s.dt_min_fraction:g} x the first step {self._dt0:.3e} s"
                                   f" (Settings.dt_min_fraction)")
            self._raise_collective()
        return min(dt, s.end_time - self.t) if self.t + dt > s.end_time else dt

    def _check_particles(self) -> None:
        P = self.particles
        i = constitutive.first_bad_point(P.x, P.v, P.rho, P.h, P.e)
        if i >= 0 and self._pending_error is None:
            self._pending_error = (f"particle {i} (id {int(P.id[i])}) at x = {P.x[i]} m has "
                                   f"density {P.rho[i]:.6g} kg/m^3, h = {P.h[i]:.6g} m, "
                                   f"v = {P.v[i]} m/s")

    def _particle_par(self) -> PointParameters:
        P = self.particles
        key = (P.n, P.next_id)  # (the particles' materials change only with the set)
        if self._ppar_key != key:
            self._ppar = PointParameters.gather(self.materials, P.mat)
            self._ppar_key = key
        return self._ppar

    def _particle_rates(self, for_momentum: bool = False):
        """SPH rates of the particles at their current state (ALGORITHM.md §3.2).

        In the coupled method FE cells near the particles join the sums as ghosts (§5.1) for
        the velocity gradient; for the momentum too if ``settings.ghost_momentum``, and then
        the ghosts' push is returned to the FE cells (see :meth:`_forces`)."""
        P = self.particles
        with self.timers("sph_rates"):
            P.c = constitutive.bulk_sound_speed(P.rho, P.p, self._particle_par())
            gs = None
            use_ghosts = self._coupled and self._fe_on and (
                not for_momentum or self.settings.ghost_momentum)
            if use_ghosts:
                with self.timers("ghosts"):
                    h_factor = self.settings.h_factor
                    # The force call at the end of a step sees the positions of the rate
                    # call before it: its ghost cells stand unless a conversion came between.
                    if not (for_momentum and self._ghost_conversions == self.conversions):
                        self.ghost_search.update(self.fe, P, h_factor,
                                                 self.settings.sph.support)
                        self._ghost_conversions = self.conversions
                    cells = self.ghost_search.cells
                    key = (self._fe_updates, self.conversions)
                    prev = self._ghost_reuse
                    if (_REUSE_GHOST_STATE and not for_momentum and prev is not None
                            and prev[0] is cells and prev[1] == key):
                        gs = fe_ghosts_moved(self.fe, prev[2])  # the same cells and state
                    else:
                        gs = fe_ghosts(self.fe, cells, h_factor)
                    self._ghost_reuse = ((cells, key, gs) if for_momentum and gs is not None
                                         and self.comm.size == 1 else None)
            self._last_ghosts = gs
            search = self.search if gs is not None or not self._coupled else self.search_plain
            try:
                rates = compute_rates(P, self.mode, self.settings.sph, gs, search)
            except FloatingPointError as err:  # replicated particles: on every rank alike
                raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                                       f"{err}") from err
        self.timers.add("neighbours", rates.timings["neighbours"])
        return rates

    def _raise_collective(self) -> None:
        msg = self._pending_error
        if msg is None and not np.isfinite(self.f).all():
            node = int(np.flatnonzero(~np.isfinite(self.f).all(axis=1))[0])
            msg = (f"non-finite internal force at node {int(self.fe.global_node[node])} "
                   f"(x = {self.fe.x[node]} m)")
        msgs = [m for m in self.comm.allgather(msg) if m]
        raise InstabilityError(f"run stopped at t = {self.t:.6e} s, step {self.n}: "
                               + "; ".join(msgs or ["non-finite time step"]))

    def _wall_constraint(self, x, v_old, v, mass, dt, reach=None, n_owned=None) -> float:
        """Rigid frictionless walls on point velocities (push, never pull), in place on
        ``v``: :func:`~fesph_fenicsx.interface.wall_velocity_constraint` (a node, or a
        particle centre ``reach`` from its surface). Returns the work the walls take out
        (J, of the first ``n_owned`` points): zero for a point resting on the wall, ½mv² for
        a point stopped dead."""
        if not self.walls:
            return 0.0
        return float(wall_velocity_constraint(
            x, v_old, v, mass, float(dt), _NO_REACH if reach is None else reach,
            x.shape[0] if n_owned is None else int(n_owned), self._wall_points,
            self._wall_normals))

    def step(self) -> None:
        """Collective. Advance by one time step.

        Stages (each only when the scene has what it needs): FE predictor (velocities, walls,
        positions); SPH predictor; slide lines between particles and FE surfaces (coupled);
        FE strain rate and constitutive update; SPH rates and constitutive update;
        cell-to-particle conversion (coupled); internal forces and particle accelerations.
        """
        dt = self._time_step()
        dt_avg = 0.5 * dt if self.n == 0 else 0.5 * (self.dt_prev + dt)
        record = self.t >= self._next_history
        fe_v = self._fe_predict(dt, dt_avg) if self._fe_on else None
        if self._body_contact and self._fe_on:
            self._body_contacts(dt, fe_v[0])
        p_v = self._sph_predict(dt, dt_avg) if self.particles.n else None
        if self._coupled and self.particles.n and self._fe_on:
            self._slide_lines()
            p_v = (p_v[0], self.particles.v)  # after the slide-line correction
        if record:
            self._record(fe_v, p_v, dt)
        if self.particles.n:  # first, so its ghosts carry σⁿ like the particles
            self._sph_update(dt)
        if self._fe_on:
            self._fe_update(dt)
        if self._coupled and self._fe_on:
            self._convert()
        self.dt_prev = dt
        self.t += dt
        self.n += 1
        self._forces()

    def _forces(self) -> None:
        """Collective. Particle accelerations and FE nodal forces at the new state; in the
        coupled method the ghosts' push on the particles goes back to the FE cells."""
        external = None
        if self.particles.n:
            external = self._forces_one_call() if _ONE_CALL_FORCES else None
            if external is None:
                rates = self._particle_rates(for_momentum=True)
                self.a_particles = rates.dv_dt
                self._de_at_n = rates.de_dt  # the energy rate that pairs with aⁿ (xⁿ, σⁿ)
                gs = self._last_ghosts
                if gs is not None and self.settings.ghost_momentum:
                    with self.timers("ghosts"):
                        external = ghost_reaction(self.fe, gs, rates.ghost_force[:len(gs)])
        if self._fe_on:
            with self.timers("force"):
                self.fe.set_geometry()
                self.f = self.fe.internal_force(external)

    def _one_call_rates_apply(self) -> bool:
        """What both one-call rate calls ask first: one rank, the coupled method with FE
        cells, the fused compiled rates of :func:`~fesph_fenicsx.sph.compute_rates` (no
        artificial stress), and a neighbour list made for these particles with ghosts."""
        search, opt = self.search, self.settings.sph
        return (self.comm.size == 1 and self._coupled and self._fe_on
                and search._ghost_ids is not None and search._key is not None
                and search._key[:2] == (self.mode, self.particles.n)
                and search.support == opt.support and opt.backend == "numba" and HAVE_NUMBA
                and _sph._FUSED and not opt.artificial_stress > 0.0)

    def _one_call_blocks(self) -> tuple[tuple, tuple, tuple]:
        """The argument blocks both one-call kernels take: the particles (with their sound
        speeds' parameters), the neighbour list (ghost ids, reference state, mirrors,
        candidate pairs) and the rate options (:func:`~fesph_fenicsx.sph._rates_loop`'s)."""
        P, search, opt, pp = self.particles, self.search, self.settings.sph, self._particle_par()
        particles = (P.x, P.v, P.h, P.m, P.rho, P.c, P.sdev, P.p, P.q, pp.rho0, pp.c0, pp.s,
                     pp.gamma0)
        neighbour_list = (search._ghost_ids, search._x_real0, search._reach_real,
                          search._x_ghost0, search._reach_ghost, search.radius,
                          search.mirror_real, search.mirror_ghost, search.pairs_i,
                          search.pairs_j)
        options = (self.mode == "axisymmetric", float(opt.r_min_factor), float(opt.support),
                   float(opt.alpha), float(opt.beta), float(opt.eps_visc),
                   opt.momentum_form == "corrected", float(opt.axis_blend),
                   float(opt.cond_tol))
        return particles, neighbour_list, options

    def _rate_update_one_call(self, dt: float) -> bool:
        """The first rate call of a step and the particles' update after it in one compiled
        call (:func:`_rate_update_kernel`: the same kernels in the same order as
        :meth:`_particle_rates` with the ghost state of the force call before and
        :func:`_sph_update_kernel`, so the same bits), on one rank in the coupled method when
        the ghost list and the neighbour list both stand and the ghosts' state is that of
        the force call before (only the nodes moved). Returns whether it applied; if not,
        nothing was changed but the particles' sound speeds, to the values the separate
        stages give them."""
        s, P, fe, gsearch = self.settings, self.particles, self.fe, self.ghost_search
        prev = self._ghost_reuse
        if not (_REUSE_GHOST_STATE and prev is not None and prev[0] is gsearch.cells
                and prev[1] == (self._fe_updates, self.conversions)
                and self._one_call_rates_apply()):
            return False
        ref = gsearch.list_test_state(P)
        if ref is None:
            return False
        g = prev[2]
        with self.timers("sph_rates"):
            particles, neighbour_list, options = self._one_call_blocks()
            pp = self._particle_par()
            pairwise = s.sph_energy == "pairwise"
            out = _rate_update_kernel(
                gsearch.cells, fe.active, fe.area0, fe.par.rho0, fe.state.rho,
                float(s.h_factor), NU[self.mode], *ref, fe.x, fe.v, fe.cells, g.ids, g.h, g.m,
                g.rho, g.c, g.sdev, g.p, g.q, *particles, P.e, P.eps_p, P.rho0, P.h0, pp.G,
                pp.Y0, *neighbour_list, *options, float(dt),
                self._de_at_n if pairwise else _NO_RATES, pairwise)
            if out[0] == -2:
                raise AssertionError("unreachable: the update and the EOS disagree")
            if out[0] == 0:  # (the sound speeds are written either way)
                return False
            self.search.n_calls += 1
            self._ghost_conversions = self.conversions
            self._ghost_reuse = None
            self._last_ghosts = GhostSet.of_checked_arrays(
                x=out[1], v=out[2], m=g.m, rho=g.rho, h=g.h, c=g.c, sdev=g.sdev, p=g.p, q=g.q,
                ids=g.ids)
        return True

    def _forces_one_call(self):
        """The particles' part of :meth:`_forces` in one compiled call
        (:func:`_force_rates_kernel`: the same kernels in the same order as
        :meth:`_particle_rates`, :func:`~fesph_fenicsx.interface.fe_ghosts`,
        :func:`~fesph_fenicsx.sph.compute_rates` and
        :func:`~fesph_fenicsx.interface.ghost_reaction`, so the same bits), on one rank in the
        coupled method when the ghost cells are those of the step's first rate call (no
        conversion since) and its neighbour list stands. Returns the ghosts' reaction on the
        FE nodes (N), or None where it does not apply (then nothing was changed but the
        particles' sound speeds, to the values the separate stages give them)."""
        s, fe = self.settings, self.fe
        if not (s.ghost_momentum and self._ghost_conversions == self.conversions
                and self.ghost_search.cells.size and self._one_call_rates_apply()):
            return None
        with self.timers("sph_rates"):
            st, par = fe.state, fe.par
            out = _force_rates_kernel(
                fe.x, fe.v, fe.cells, self.ghost_search.cells, fe.active, fe.cell_mass, st.rho,
                st.p, st.q, st.sdev, par.rho0, par.c0, par.s, par.gamma0, fe.area0,
                float(s.h_factor), NU[self.mode], *itertools.chain(*self._one_call_blocks()),
                _GHOST_CELL_BITS, fe.n_nodes)
            if not out[0]:  # (the sound speeds are written either way)
                return None
            self.search.n_calls += 1
            _, dv, de, ids, xg, vg, sg, f, external = out
            gs = GhostSet.of_checked_arrays(x=xg, v=vg, m=f[0], rho=f[1], h=f[5], c=f[2],
                                            sdev=sg, p=f[3], q=f[4], ids=ids)
        self.a_particles = dv
        self._de_at_n = de  # the energy rate that pairs with aⁿ (at xⁿ, σⁿ)
        self._last_ghosts = gs
        self._ghost_reuse = (self.ghost_search.cells, (self._fe_updates, self.conversions),
                             gs)
        return external

    def _fe_predict(self, dt, dt_avg):
        """v^{n+½} = v^{n−½} + Δt̄ M⁻¹(−f_int), constraints, walls, x^{n+1} (kept aside)."""
        fe = self.fe
        if _ONE_CALL_FE:
            with self.timers("velocity"):  # the walls ("contact") included
                v_old = fe.v
                v, x_new, work = _fe_predict_kernel(
                    fe.x, v_old, self.f, fe.inv_mass, float(dt), float(dt_avg), fe.fixed_flat,
                    fe.node_active, fe.mass, int(fe.n_owned_nodes), self._wall_points,
                    self._wall_normals, _NO_REACH)
            self.booked["contact"] += work
            self._x_old = fe.x
            fe.v = v
            fe.x = x_new
            return v_old, v
        with self.timers("velocity"):
            v_old = fe.v
            v = fe.predict_velocity(self.f, dt_avg)
        with self.timers("contact"):
            self.booked["contact"] += self._wall_constraint(fe.x, v_old, v, fe.mass, dt,
                                                            n_owned=fe.n_owned_nodes)
        self._x_old = fe.x
        fe.v = v
        fe.x = fe.x + dt * v
        return v_old, v

    def _fe_update(self, dt) -> None:
        """Strain rate at the mid-step geometry, density, viscosity, constitutive update."""
        fe, s = self.fe, self.settings
        self._fe_updates += 1  # (the ghosts' state is the cells' state: see _particle_rates)
        if not s.erode:
            with self.timers("constitutive"):  # strain rate included
                status, self._trD = fe.update_cells(self._x_old, dt, s.Cq, s.Cl)
            if status == 0:
                return
            # An inverted cell or a density past the EOS limit (the state is unchanged):
            # the separate stages below report it.
        x_new, v = fe.x, fe.v
        with self.timers("strain_rate"):
            D, W, self._trD, area = fe.kinematics(self._x_old, x_new, v)
        self._check_cells(area)  # may erode cells: density and q see the active ones after
        with self.timers("constitutive"):
            rho_new, q = fe.density_and_viscosity(x_new, self._trD, s.Cq, s.Cl)
            try:
                constitutive.update(fe.state, rho_new, D, W, dt, fe.par, q,
                                    failed=fe.failed if s.erode else None)
            except constitutive.EOSLimitError as err:
                c = err.index
                self._pending_error = f"cell {c} at {fe.centroid(x_new)[c]} m: {err}"
            if s.erode:
                fe.failed |= fe.active & (fe.state.eps_p >= fe.par.failure_strain)

    def _sph_predict(self, dt, dt_avg):
        """Particles: v^{n+½}, the walls, x^{n+1} (rings reflected at the axis). Returns
        (v^{n−½}, v^{n+½}); one compiled call (:func:`_sph_predict_kernel`) unless
        ``_ONE_CALL_PARTICLES`` is off."""
        P = self.particles
        a = self.a_particles
        if _ONE_CALL_PARTICLES and a.shape[0] == P.n:
            with self.timers("velocity"):  # the walls ("contact") included
                x, v = P.x, P.v
                v_old, work = _sph_predict_kernel(
                    x, v, a, P.m, float(dt), float(dt_avg), self.particle_radius(),
                    self._wall_points, self._wall_normals, self.mode == "axisymmetric")
            self.booked_particles["particle_contact"] += work
            return v_old, v
        with self.timers("velocity"):
            v_old = P.v.copy()
            v = v_old + dt_avg * self.a_particles
        with self.timers("contact"):
            self.booked_particles["particle_contact"] += self._wall_constraint(
                P.x, v_old, v, P.m, dt, reach=self.particle_radius())
        x = P.x + dt * v
        if self.mode == "axisymmetric":  # a ring cannot cross the axis: reflect it
            behind = x[:, 0] < 0.0
            x[behind, 0] *= -1.0
            v[behind, 0] *= -1.0
        P.v = v
        P.x = x
        return v_old, v

    def _sph_update(self, dt) -> None:
        """D and W from v^{n+½} at x^{n+1} (eq. 1), continuity, the shared constitutive
        update and eq. (2) for h. After the rates, one compiled call
        (:func:`_sph_update_kernel`), unless ``_ONE_CALL_PARTICLES`` is off or a particle is
        past the EOS limit (the NumPy steps then report it)."""
        P = self.particles
        if _ONE_CALL_RATE_UPDATE and _ONE_CALL_PARTICLES and self._rate_update_one_call(dt):
            return
        rates = self._particle_rates()
        if _ONE_CALL_PARTICLES:
            with self.timers("constitutive"):
                par = self._particle_par()
                pairwise = self.settings.sph_energy == "pairwise"
                status = _sph_update_kernel(
                    P.rho, P.e, P.p, P.sdev, P.eps_p, P.q, rates.D, rates.W, float(dt),
                    rates.de_dt if pairwise else rates.de_visc_dt,
                    self._de_at_n if pairwise else _NO_RATES, pairwise,
                    par.rho0, par.c0, par.s, par.gamma0, par.G, par.Y0, P.rho0, P.h0,
                    NU[self.mode], P.h)
                if status == -1:
                    return
                if status == -2:
                    raise AssertionError("unreachable: the update and the EOS disagree")
            # A particle past the EOS limit (nothing written): the steps below report it.
        with self.timers("constitutive"):
            trD = np.trace(rates.D, axis1=1, axis2=2)
            rho_new = P.rho * (1.0 - 0.5 * dt * trD) / (1.0 + 0.5 * dt * trD)
            state = P.point_state()
            e_old = P.e.copy()
            par = self._particle_par()
            try:
                constitutive.update(state, rho_new, rates.D, rates.W, dt, par)
                if self.settings.sph_energy == "pairwise":
                    # The energy rate that the symmetric momentum form conserves exactly.
                    # Time-centred: the rate at (xⁿ, σⁿ, v^{n−½}) that pairs with aⁿ and
                    # the one at (x^{n+1}, σⁿ, v^{n+½}); with the second alone the balance
                    # misses ½Δt² Σ m|a|² every step.
                    de = rates.de_dt.copy()
                    prev = self._de_at_n
                    k = min(prev.shape[0], de.shape[0])
                    de[:k] = 0.5 * (de[:k] + prev[:k])
                    P.e = e_old + dt * de
                    P.p = constitutive.pressure(P.rho, P.e, par)
                else:
                    P.e = P.e + dt * rates.de_visc_dt
            except constitutive.EOSLimitError as err:
                i = err.index
                self._pending_error = f"particle {i} at {P.x[i]} m: {err}"
            P.update_smoothing_length(self.mode)

    # -- coupled method ---------------------------------------------------------------------
    def _surface_nodes(self, nodes: np.ndarray | None = None) -> np.ndarray:
        """FE nodes on a sliding surface: in contact with a wall, shared with a converted
        cell, or within one particle spacing of a particle. Only the nodes ``nodes`` (local
        indices) are tested if given; the mask is False elsewhere."""
        fe, P = self.fe, self.particles
        idx = np.arange(fe.n_nodes) if nodes is None else np.unique(nodes)
        x = fe.x[idx]
        on = self._converted_nodes[idx].copy()
        if self._contact_gids.size:  # touching another body
            on |= np.isin(fe.global_node[idx], self._contact_gids)
        for w in self.walls:
            on |= (x - np.asarray(w.point)) @ np.asarray(w.normal) <= self._wall_tol
        if P.n:
            on |= any_point_within(np.ascontiguousarray(x), P.x,
                                   2.0 * self._particle_radius_max())
        surf = np.zeros(fe.n_nodes, dtype=bool)
        surf[idx] = on
        return surf

    def _on_sliding_surface(self, cells: np.ndarray) -> np.ndarray:
        """Whether each of the active cells ``cells`` has an edge on a sliding surface: the
        compiled form of ``sliding_surface_cells(fe, self._surface_nodes(...))``."""
        return sliding_surface_candidates(cells, *self._surface_test_args())

    def _surface_test_args(self) -> tuple:
        """The arguments of :func:`~fesph_fenicsx.interface.sliding_surface_candidates`
        after the cells: the mesh, the flagged nodes (shared with a converted cell, or in
        contact with another body), the walls and the particles with their distance."""
        fe, P = self.fe, self.particles
        flagged = self._converted_nodes
        if self._contact_gids.size:  # touching another body
            flagged = flagged | np.isin(fe.global_node, self._contact_gids)
        dist = 2.0 * self._particle_radius_max() if P.n else 0.0
        return (fe.cells, fe.x, flagged, self._wall_points, self._wall_normals,
                self._wall_tol, P.x, dist)

    def _surface_segments(self):
        """Collective. The FE surface for the slide lines, kept until the surface changes:
        the sorted global ids of its nodes, their :class:`NodeExchange` (this rank's owned
        ones among them and the index maps) and the segments as indices into the gathered
        nodes. In axisymmetric mode segments on the symmetry axis are left out (its nodes
        stay on it: v_r = 0)."""
        fe = self.fe
        seg_gid = self._boundary_segment_gids(alive_only=False)
        if self.comm.size == 1 and _ONE_CALL_SLIDE:  # the same steps in one compiled pass
            ok, gids, seg, *maps = _one_rank_surface(
                seg_gid, fe.global_node, fe.n_owned_nodes, fe.x, self.mode == "axisymmetric",
                self._wall_tol)
            if not ok:
                raise ValueError("NodeExchange: the owners of the nodes do not cover gids")
            return gids, NodeExchange.one_rank(fe, gids, maps), seg
        gids = np.unique(seg_gid)
        exchange = NodeExchange(fe, gids)
        seg = self._off_axis(np.searchsorted(gids, seg_gid).reshape(-1, 2), exchange)
        return gids, exchange, seg

    def _off_axis(self, seg: np.ndarray, exchange: NodeExchange) -> np.ndarray:
        """Collective. The segments (indices into ``exchange``'s nodes) without those on the
        symmetry axis in axisymmetric mode (their nodes stay on it: v_r = 0)."""
        if self.mode != "axisymmetric" or seg.shape[0] == 0:
            return seg
        on_axis = np.abs(exchange.positions(self.fe)[:, 0]) <= self._wall_tol
        return seg[~(on_axis[seg[:, 0]] & on_axis[seg[:, 1]])]

    def _boundary_segment_gids(self, alive_only: bool) -> np.ndarray:
        """Collective. The boundary segments of the active cells, or of the active
        and not failed ones, kept until the numbers of such cells change (the particles'
        slide lines and the body contacts share it while no cell has failed)."""
        fe = self.fe
        if self.comm.size == 1:
            n_act, n_alive = active_counts(fe.active, fe.failed)
        else:
            n_act, n_alive = self._sum_counts(*active_counts(fe.active, fe.failed))
        use_alive = alive_only and n_alive != n_act
        key = (n_act, n_alive if use_alive else -1)
        cached = self._boundary_cache.get(use_alive)
        if cached is None or cached[0] != key:
            if self._boundary is None:
                self._boundary = BoundaryTracker(fe)
            cached = (key, self._boundary.segments(fe.active & ~fe.failed if use_alive
                                                   else fe.active))
            self._boundary_cache[use_alive] = cached
        return cached[1]

    def _particle_on_wall(self, idx: np.ndarray) -> np.ndarray:
        """Whether particles ``idx`` touch a wall (their surface within round-off of it)."""
        P = self.particles
        reach = self.particle_radius()[idx]
        on = np.zeros(idx.size, dtype=bool)
        for w in self.walls:
            gap = (P.x[idx] - np.asarray(w.point)) @ np.asarray(w.normal) - reach
            on |= gap <= 1e-9 * reach
        return on

    def _convert(self) -> None:
        """Collective. Cells past the conversion strain on a sliding surface become particles
        (paper §3.1): mass, volume, stress, e, ε̄ᵖ of the cell; node-mean position; the
        momentum of its node shares. The averaging loss goes into the particle's e."""
        fe, s = self.fe, self.settings
        with self.timers("conversion"):
            cand = (fe.active, fe.state.eps_p, fe.par.conversion_strain)
            if not self._any_rank(count_conversion_candidates(*cand) > 0):
                return  # most steps
            if s.convert_anywhere:
                cells = conversion_candidates(*cand)
            elif self.comm.size == 1:  # the same cells in one call
                cells = sliding_surface_conversions(*cand, *self._surface_test_args())
            else:
                cells = conversion_candidates(*cand)
                cells = cells[self._on_sliding_surface(cells)]
            if not self._any_rank(cells.size > 0):
                return
            # In input-mesh order, the particles' order (allgather_particle_data then has
            # nothing to sort on one rank); the order changes nothing else here.
            src = fe.input_cell[cells]
            if cells.size > 1 and not (src[1:] > src[:-1]).all():
                cells = cells[np.argsort(src, kind="stable")]
            data = cell_particle_data(fe, cells, s.h_factor)  # books the averaging loss
            fe.deactivate(cells, report=False)
            self._converted[cells] = True
            self._converted_nodes = fe.nodes_of(self._converted)
            data = allgather_particle_data(self.comm, data)
            self.particles.append(**data)
            self.a_particles = np.zeros((self.particles.n, 2))
            fe.update_mass()
            if (fe.mass < 0).any():
                node = int(np.flatnonzero(fe.mass < 0)[0])
                self._pending_error = (f"conversion left node {int(fe.global_node[node])} "
                                       f"with negative mass {fe.mass[node]:.3g} kg")
            self._fe_on = self._any_rank(fe.active.any())
            self._segments = None  # the FE surface moved inward
            self.conversions += 1

    def _slide_lines(self) -> None:
        """Collective. Particles that penetrated an FE surface are put back on it with the
        momentum-conserving correction of eq. (3) (nodes and particles replicated).

        A particle is a disc of radius ``particle_radius()``: it is in contact with a segment
        when its centre is within that radius outside the segment (found by the search over
        segments pushed out by the radius), or when its centre is inside an active cell
        (a particle beside a sloped edge can project onto a neighbouring segment without
        being in the FE region). The correction puts the disc just touching the segment.
        """
        fe, P = self.fe, self.particles
        with self.timers("slide_lines"):
            if self._segments is None:  # the FE surface changed (conversion, erosion)
                self._segments = self._surface_segments()
                self._segments_version += 1
            gids, exchange, seg = self._segments
            if seg.shape[0] == 0:
                return
            reach = self.particle_radius()
            R = self._radius_max  # (_particle_radius_max(), kept with reach)
            move = bool(self.settings.slide_positions)
            px, pv = P.x, P.v  # views of the particle buffers, corrected in place
            one_call = self.comm.size == 1 and _ONE_CALL_SLIDE
            if one_call:  # gather, surface, candidates, pass and write-back in one call
                sp = self._slide_pairs
                key = self._segments_version
                out = _particle_slide_step(
                    exchange.rows, seg, fe.x, fe.v, fe.mass, px, pv, P.m, reach, R,
                    XI_TOL_DEFAULT, fe.cells, fe.active, fe.fixed, self._wall_points,
                    self._wall_normals, move, exchange.local, exchange.pos, *sp.state(key))
                bad, status, sl, sg, energy = out[:5]
                if out[5]:  # the candidate list was rebuilt
                    sp.adopt(key, *out[6:])
                nodes = None  # (not kept: gathered again for an error report)
            else:
                nodes = exchange.gather(fe)
                # Segments pushed out by the largest radius (each with its own two nodes).
                length, nrm, shifted, mid = shifted_segments(nodes.x, seg, R)
                bad = -1 if (length > 0.0).all() else int(np.flatnonzero(~(length > 0.0))[0])
            if bad >= 0:
                raise ValueError(f"slide lines: FE surface segment {bad} (global nodes "
                                 f"{gids[seg[bad]].tolist()}) has zero length")
            if not one_call:
                ns = seg.shape[0]
                # Candidate (particle, segment) pairs from a Verlet list over the pushed-out
                # segments' midpoints, kept while the FE surface is the same one.
                radius = float(np.hypot((0.5 + XI_TOL_DEFAULT) * length.max(), 2.0 * R)) * (
                    1.0 + 1e-12)  # contact_search_radius with the depth limit 2R
                ps, ks = self._slide_pairs.pairs(P.x, mid, radius,
                                                 key=self._segments_version)
                # Centre within its own radius outside the segment, or inside an active
                # cell: the cell test is needed only where the distance does not decide (the
                # same particles on every rank: nodes and particles are replicated here).
                best_k, best_d, any_hit, ask = _particle_contacts(
                    ps, ks, P.x, self._shifted_pairs(ns), shifted, reach, R, XI_TOL_DEFAULT)
                status = -1 if any_hit else -3
                if any_hit:
                    inside = np.zeros(P.n, dtype=bool)
                    if ask.size:
                        inside[ask] = self._particles_in_cells(ask)
                    status, sl, sg, energy = _particle_slide_kernel(
                        px, pv, P.m, reach, R, best_k, best_d, inside, self._wall_points,
                        self._wall_normals, nodes.x, nodes.v, nodes.m, seg, nrm, move)
                    energy = float(booked_sum(energy))
            if status == -3:  # no contact
                return
            if status >= 0:  # a massless point: report it as slide_line_apply does
                if nodes is None:  # (one call: nothing was changed)
                    nodes = exchange.gather(fe)
                    nrm = shifted_segments(nodes.x, seg, R)[1]
                xs = P.x[sl] - reach[sl, None] * nrm[sg]
                ms = np.where(self._particle_on_wall(sl), np.inf, P.m[sl])
                _check_masses(ms, nodes.m, np.arange(sl.size), seg[sg, 0], seg[sg, 1], xs,
                              nodes.x)
            if status < -1:
                k = -2 - status
                raise ValueError(f"slide lines: pair {k} (particle {int(sl[k])}, segment "
                                 f"{int(sg[k])}) is degenerate: zero-length segment or no "
                                 f"movable point; pairs 0..{k - 1} were applied")
            if sl.size == 0:
                return
            if not one_call:  # (one call: written back by the pass)
                write_back_nodes(fe.x, fe.v, nodes.x, nodes.v, exchange.local, exchange.pos,
                                 fe.fixed)
            self.booked_particles["slide_line"] += energy
            self.slide_line_pairs += int(sl.size)

    def _shifted_pairs(self, ns: int) -> np.ndarray:
        """Segment k of the pushed-out surface joins end points k and ns + k."""
        if getattr(self, "_s2", None) is None or self._s2.shape[0] != ns:
            self._s2 = np.stack([np.arange(ns), ns + np.arange(ns)], axis=1)
        return self._s2

    def _body_surface_segments(self):
        """Collective. The contact surface between FE bodies: boundary segments of the
        active, not failed cells (a failed cell leaves the sliding surfaces, §6), without
        the symmetry axis; with the body of each gathered node. Kept while the numbers of
        active and failed cells stay the same."""
        fe = self.fe
        alive = fe.active & ~fe.failed
        key = self._sum_counts(int(fe.active.sum()), int(alive.sum()))
        if self._body_surface is not None and key == self._body_surface_key:
            return self._body_surface
        seg_gid = self._boundary_segment_gids(alive_only=True)
        gids = np.unique(seg_gid)
        mine = owned_nodes_among(fe, gids)
        exchange = NodeExchange(fe, gids, mine)
        seg = self._off_axis(np.searchsorted(gids, seg_gid).reshape(-1, 2), exchange)
        parts = self.comm.allgather((fe.global_node[mine], self._node_body[mine],
                                     fe.input_node[mine]))
        g = np.concatenate([p[0] for p in parts]).astype(np.int64)
        pos = np.searchsorted(gids, g)
        body = np.empty(gids.size, dtype=np.int64)
        body[pos] = np.concatenate([p[1] for p in parts])
        order_key = np.empty(gids.size, dtype=np.int64)
        order_key[pos] = np.concatenate([p[2] for p in parts])
        # The pairs are corrected one after the other (a Gauss–Seidel sweep), so their order
        # matters: order slaves and segments by the input mesh's node numbers, which do not
        # depend on the partition (DOLFINx's global numbers do).
        seg = seg[np.lexsort((order_key[seg[:, 1]], order_key[seg[:, 0]]))]
        # Per (slave body, master body): the slave nodes in input-node order and the master
        # segments, and the node maps of the gather and scatter, all fixed with the surface.
        seg_body = body[seg[:, 0]]
        passes = []
        for a in np.unique(body):
            slaves = np.flatnonzero(body == a)
            slaves = slaves[np.argsort(order_key[slaves], kind="stable")]
            passes += [(int(a), int(b), slaves, seg[seg_body == b])
                       for b in np.unique(seg_body) if b != a]
        self._body_surface = (gids, seg, passes, exchange)
        self._body_surface_key = key
        return self._body_surface

    def _body_contacts(self, dt: float, v_old: np.ndarray) -> None:
        """Collective. Slide lines between FE bodies (ALGORITHM.md §5.2, eq. 3): boundary nodes
        of each body that penetrated a boundary segment of another body at x^{n+1} get the
        momentum-conserving velocity and position correction (both passes: projectile nodes
        on target segments, then target nodes on projectile segments). Nodes are gathered
        and corrected identically on every rank; the energy removed is booked."""
        fe = self.fe
        with self.timers("body_contact"):
            gids, seg, passes, exchange = self._body_surface_segments()
            self._contact_gids = np.zeros(0, dtype=np.int64)
            if seg.shape[0] == 0:
                return
            nodes = exchange.gather(fe)
            x, v, m = nodes.x.copy(), nodes.v.copy(), nodes.m
            touched, pairs = [], 0
            for a, b, slaves, sb in passes:
                # Candidates from a Verlet list over the segments' midpoints, one per
                # (slave body, master body), kept while the surface is the same.
                length = segment_lengths(sb, x)
                radius = contact_search_radius(length, DEPTH_FRACTION_DEFAULT * length)
                search = self._body_pairs.setdefault((a, b), VerletPairs())
                cand = search.pairs(x[slaves], 0.5 * (x[sb[:, 0]] + x[sb[:, 1]]), radius,
                                    key=self._body_surface_key)
                hits = find_contacts(x[slaves], sb, x, candidates=cand, seg_length=length)
                if hits.slave.size == 0:
                    continue
                sl = slaves[hits.slave]
                slide_line_apply(x, v, m, x, v, m, sl, sb, hits.segment, dt=dt)
                pairs += int(sl.size)
                touched += [sl, sb[hits.segment].ravel()]
            if not touched:
                return
            held = fe.x[fe.fixed]  # a held component (axis: r = 0) keeps its position too
            v_pred = fe.v.copy()
            exchange.scatter(fe, x, v)
            fe.v[fe.fixed] = 0.0
            fe.x[fe.fixed] = held
            # Booked: the work of the contact impulses on the time-centred velocity,
            # −Σ m Δv·(v^{n−½} + v^{n+½})/2, the form the central-difference energy balance
            # sees (the kinetic energy the correction removes from v^{n+½} alone is not).
            o = fe.owned_nodes()
            dv = fe.v[o] - v_pred[o]
            self.booked["body_contact"] -= float(
                (fe.mass[o, None] * dv * 0.5 * (v_old[o] + fe.v[o])).sum())
            self.body_contact_pairs += pairs
            self._contact_gids = gids[np.unique(np.concatenate(touched))]

    def _particles_in_cells(self, idx: np.ndarray) -> np.ndarray:
        """Collective. Whether the centres of particles ``idx`` lie inside an active FE cell
        (of any rank)."""
        fe, P = self.fe, self.particles
        inside = points_in_active_cells(np.ascontiguousarray(P.x[idx]), fe.x, fe.cells,
                                        fe.active)
        if self.comm.size > 1:
            flags = inside.astype(np.uint8)
            self.comm.Allreduce(MPI.IN_PLACE, flags, op=MPI.MAX)
            inside = flags > 0
        return inside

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
        if self.settings.erode and self.comm.allreduce(changed):
            self._segments = None  # the FE surface changed: on every rank (collective rebuild)
            with self.timers("mass"):
                fe.update_mass()
        bad = np.flatnonzero(fe.active & (ratio <= 0.0))
        if bad.size and self._pending_error is None:
            c = int(bad[0])
            self._pending_error = (f"cell {c} inverted (area ratio {ratio[c]:.3g}) at "
                                   f"{fe.centroid()[c]} m")

    def _erode(self, cells) -> None:
        lost = self.fe.deactivate(cells)
        self.booked["eroded_kinetic"] += lost["kinetic"]  # cells are always owned
        self.booked["eroded_internal"] += lost["internal"]
        self.eroded_mass += lost["mass"]
        self.eroded_momentum += lost["momentum"]

    def _record(self, fe_v, p_v, dt) -> None:
        """Collective. One history row at tⁿ (kinetic energy from v^{n−½} and v^{n+½})."""
        fe, P = self.fe, self.particles
        o = fe.owned_nodes()
        v_old, v_new = fe_v if fe_v is not None else (fe.v, fe.v)
        ke = self._sum(float(0.25 * (fe.mass[o] * ((v_old[o] ** 2).sum(1)
                                                    + (v_new[o] ** 2).sum(1))).sum()))
        mom = self._sum((fe.mass[o, None] * v_new[o]).sum(axis=0))
        if p_v is not None:
            ke += float(0.25 * (P.m * ((p_v[0] ** 2).sum(1) + (p_v[1] ** 2).sum(1))).sum())
            mom = mom + (P.m[:, None] * p_v[1]).sum(axis=0)
        ie = self.internal_energy()
        keys = sorted(self.booked)
        booked = dict(zip(keys, self._sum(np.array([self.booked[k] for k in keys]))))
        booked.update(self.booked_particles)
        row = {"time": self.t, "dt": dt, "step": self.n,
               "active_cells": self._sum(int(fe.active.sum())), "particles": P.n,
               "kinetic": ke, "internal": ie, **{f"booked_{k}": b for k, b in booked.items()},
               "total": ke + ie + sum(booked.values()),
               "momentum_x": float(mom[0]), "momentum_y": float(mom[1])}
        if self.history_measures is not None:
            row.update(self.history_measures(self))
        self.history.append(row)
        self._next_history += self.history_interval

    def at_rest(self) -> bool:
        frac = self.settings.rest_fraction
        return frac is not None and self.kinetic_energy() < frac * self.KE0

    @property
    def finished(self) -> bool:
        """Whether :meth:`run` has nothing left to do: end_time or max_steps reached, or the
        body found at rest."""
        s = self.settings
        return self._rested or not (self.t < s.end_time * (1 - 1e-12) and self.n < s.max_steps)

    def run(self, callback=None, until: float | None = None) -> bool:
        """Collective. Step until end_time, rest (KE below rest_fraction·KE₀, looked at every
        20 steps) or max_steps. With ``until`` (s) it also stops at the first step that
        reaches that time, and a later call goes on: a run in pieces takes the same steps as
        a run in one call. Returns :attr:`finished`."""
        if until is not None and math.isnan(until):
            raise ValueError("Simulation.run: 'until' must be a time in s, got NaN")
        check_every = 20
        while not self.finished:
            if until is not None and self.t >= until:
                return False
            self.step()
            if callback is not None:
                callback(self)
            if self.n % check_every == 0 and self.at_rest():
                self._rested = True
        return True


_NO_RATES = np.zeros(0)


@numba.njit(cache=True)
def _sph_predict_kernel(x, v, a, m, dt, dt_avg, reach, wall_p, wall_n, axi
                        ):  # pragma: no cover
    """:meth:`Simulation._sph_predict` in one pass, in place on the rows ``x`` and ``v``:
    v^{n+½} = v^{n−½} + Δt̄ a, the walls (:func:`~fesph_fenicsx.interface.
    wall_velocity_constraint`), x^{n+1} = xⁿ + Δt v^{n+½}, and (``axi``) a ring behind the
    axis reflected with its radial velocity. Returns (v^{n−½}, the work the walls take
    out, J); same operations and order as the NumPy steps."""
    n = x.shape[0]
    v_old = v.copy()
    for i in range(n):
        for c in range(2):
            v[i, c] = v_old[i, c] + dt_avg * a[i, c]
    work = wall_velocity_constraint(x, v_old, v, m, dt, reach, n, wall_p, wall_n)
    for i in range(n):
        for c in range(2):
            x[i, c] = x[i, c] + dt * v[i, c]
        if axi and x[i, 0] < 0.0:
            x[i, 0] *= -1.0
            v[i, 0] *= -1.0
    return v_old, work


@numba.njit(cache=True, error_model="numpy")
def _time_step_kernel(fe_on, x, cells, orientation, active, rho, p, rho0, c0, s, gamma0, G, trD,
                      Cq, Cl, px, pv, prho, ph, pe, pp, prho0, pc0, ps, pgamma0, pG, h_factor,
                      f):  # pragma: no cover
    """The stable steps and health checks of :meth:`Simulation._time_step` in one call: the
    FE cells' limit (``fe._stable_time_step_kernel``, inf without FE), the first bad particle
    (``constitutive.first_bad_point``, −1 if none; then no particle limit), the particles'
    limit (``constitutive._min_stable_step_kernel``) and whether the forces are finite.
    Returns (dt_fe, dt_particles, bad particle, forces finite)."""
    dt_fe = np.inf
    if fe_on:
        dt_fe = _stable_time_step_kernel(x, cells, orientation, active, rho, p, rho0, c0, s,
                                         gamma0, G, trD, Cq, Cl)
    dt_p = np.inf
    bad = first_bad_point(px, pv, prho, ph, pe)
    if bad < 0:
        dt_p = _min_stable_step_kernel(prho, pp, prho0, pc0, ps, pgamma0, pG, ph, h_factor, pv)
    return dt_fe, dt_p, bad, all_finite(f)


@numba.njit(cache=True)
def _same_ids(a, b) -> bool:  # pragma: no cover
    """Whether two id arrays are equal (and not empty)."""
    if a.shape[0] == 0 or a.shape[0] != b.shape[0]:
        return False
    for k in range(a.shape[0]):
        if a[k] != b[k]:
            return False
    return True


@numba.njit(cache=True)
def _rate_update_kernel(cand, active, area0, rho0, rho, h_factor, nu, xp0, xn0, d_ext,
                        radius_g, x, v, cells, gids, gh, gm, grho, gc, gsdev, gp, gq, px, pv,
                        ph, pm, prho, pc, psdev, pp, pq, prho0, pc0, ps, pgamma0, pe, peps,
                        prho_ref, ph0, pG, pY0, ids_list, xr0, reach_r, xg0, reach_g, radius,
                        mirror_real, mirror_ghost, pi, pj, axi, r_min_factor, kappa, alpha,
                        beta, eps, corrected, axis_blend, cond_tol, dt, de_prev,
                        pairwise):  # pragma: no cover
    """:meth:`Simulation._rate_update_one_call` (the blocks of
    :meth:`Simulation._one_call_blocks` from ``px`` on, between them the particles' update
    fields): the particles' sound speeds into ``pc``
    (``constitutive._bulk_sound_speed_kernel``); the ghost list's reuse test
    (``interface._ghost_list_test`` on the candidates ``cand``); the node means of the ghost
    cells ``gids`` (``interface._ghost_node_means``), their state taken over; if the ghosts
    are the neighbour list's (``ids_list``) and it stands (``sph._needs_build_loop``), the
    rates (``sph._rates_loop``) and :func:`_sph_update_kernel` in place on the particles.
    Returns (1, ghost positions, ghost velocities); (0, ...) with nothing written but the
    sound speeds where a list would change or a particle is past the EOS limit; (−2, ...)
    where the update and the EOS disagree (cannot happen: the separate stage raises)."""
    no = (0, np.empty((0, 2)), np.empty((0, 2)))
    pc[:] = _bulk_sound_speed_kernel(prho, pp, prho0, pc0, ps, pgamma0)
    _, all_active, fits = _ghost_list_test(cand, active, area0, rho0, rho, h_factor, nu, ph,
                                           kappa, px, xp0, x, xn0, d_ext, radius_g)
    if not (all_active and fits and _same_ids(gids, ids_list)):
        return no
    xg, vg = _ghost_node_means(x, v, cells, gids)
    if _needs_build_loop(px, xr0, ph, reach_r, xg, xg0, gh, reach_g, kappa, radius):
        return no
    out = _rates_loop(px, pv, ph, pm, prho, pc, psdev, pp, pq, xg, vg, gh, gm, grho, gc,
                      gsdev, gp, gq, mirror_real, mirror_ghost, axi, r_min_factor, pi, pj,
                      kappa, alpha, beta, eps, corrected, pm, axis_blend, cond_tol)
    D, W, de, ev = out[0], out[1], out[5], out[6]
    status = _sph_update_kernel(prho, pe, pp, psdev, peps, pq, D, W, dt, de if pairwise else ev,
                                de_prev, pairwise, prho0, pc0, ps, pgamma0, pG, pY0, prho_ref,
                                ph0, nu, ph)
    if status == -2:
        return -2, xg, vg
    if status != -1:
        return no
    return 1, xg, vg


@numba.njit(cache=True)
def _force_rates_kernel(x, v, cells, cand, active, cell_mass, rho, p, q, sdev, rho0, c0, s,
                        gamma0, area0, h_factor, nu, px, pv, ph, pm, prho, pc, psdev, pp, pq,
                        prho0, pc0, ps, pgamma0, ids_before, xr0, reach_r, xg0, reach_g,
                        radius, mirror_real, mirror_ghost, pi, pj, axi, r_min_factor, kappa,
                        alpha, beta, eps, corrected, axis_blend, cond_tol, bits,
                        n_nodes):  # pragma: no cover
    """:meth:`Simulation._forces_one_call` (the blocks of :meth:`Simulation._one_call_blocks`
    from ``px`` on): the particles' sound speeds into ``pc``
    (``constitutive._bulk_sound_speed_kernel``), the ghosts of the cells ``cand``
    (``interface._ghost_fields``); if they are the ghosts ``ids_before`` of the neighbour
    list and it stands (``sph._needs_build_loop``), the rates (``sph._rates_loop``) and the
    ghosts' reaction on the nodes (``interface._ghost_reaction_kernel``, one rank: the ids
    are the cells). Returns (applied, dv/dt, de/dt, ghost ids, positions, velocities,
    deviators, the (6, k) field block, the nodal reaction); with applied False the rates
    and the reaction are empty."""
    pc[:] = _bulk_sound_speed_kernel(prho, pp, prho0, pc0, ps, pgamma0)
    ids, xg, vg, sg, f = _ghost_fields(x, v, cells, cand, active, cell_mass, rho, p, q, sdev,
                                       rho0, c0, s, gamma0, area0, h_factor, nu)
    if not _same_ids(ids, ids_before) or _needs_build_loop(px, xr0, ph, reach_r, xg, xg0,
                                                           f[5], reach_g, kappa, radius):
        return (False, np.empty((0, 2)), np.empty(0), ids, xg, vg, sg, f,
                np.empty((0, 2)))
    out = _rates_loop(px, pv, ph, pm, prho, pc, psdev, pp, pq, xg, vg, f[5], f[0], f[1], f[2],
                      sg, f[3], f[4], mirror_real, mirror_ghost, axi, r_min_factor, pi, pj,
                      kappa, alpha, beta, eps, corrected, pm, axis_blend, cond_tol)
    dv, de, ghost_force = out[4], out[5], out[8]
    external = np.zeros((n_nodes, 2))
    _ghost_reaction_kernel(ids, 0, bits, cells, np.ascontiguousarray(ghost_force[:ids.shape[0]]),
                           external)
    return True, dv, de, ids, xg, vg, sg, f, external


@numba.njit(cache=True, error_model="numpy")
def _fe_predict_kernel(x, v_old, f, inv_mass, dt, dt_avg, fixed_flat, node_active, mass,
                       n_owned, wall_p, wall_n, no_reach):  # pragma: no cover
    """:meth:`Simulation._fe_predict` in one pass: v^{n+½} (``fe._predict_velocity_kernel``),
    the walls (:func:`~fesph_fenicsx.interface.wall_velocity_constraint`), x^{n+1} = xⁿ +
    Δt v^{n+½} (new arrays). Returns (v^{n+½}, x^{n+1}, the work the walls take out of the
    owned nodes, J); same operations and order as the separate steps."""
    v = _predict_velocity_kernel(v_old, f, inv_mass, dt_avg, fixed_flat, node_active)
    work = wall_velocity_constraint(x, v_old, v, mass, dt, no_reach, n_owned, wall_p, wall_n)
    x_new = np.empty_like(x)
    for i in range(x.shape[0]):
        for c in range(2):
            x_new[i, c] = x[i, c] + dt * v[i, c]
    return v, x_new, work


@numba.njit(cache=True, error_model="numpy")
def _sph_update_kernel(rho, e, p, sdev, eps_p, q, D, W, dt, de, de_prev, pairwise, rho0, c0,
                       s, gamma0, G, Y0, rho_ref, h0, nu, h):  # pragma: no cover
    """The constitutive part of :meth:`Simulation._sph_update` in one pass, in place on the
    particles' rows: ρⁿ⁺¹ = ρⁿ(1 − ½Δt tr D)/(1 + ½Δt tr D), the shared update
    (:func:`~fesph_fenicsx.constitutive._update_kernel`, q = 0), then the energy: pairwise,
    eⁿ⁺¹ = eⁿ + Δt ½(ė + ė_prev) (ė alone for the rows ``de_prev`` does not have) and
    p(ρⁿ⁺¹, eⁿ⁺¹); else eⁿ⁺¹ += Δt ė (``de`` the viscous heating); and h = h₀ (ρ_ref/ρⁿ⁺¹)^(1/ν)
    of eq. (2) (:func:`~fesph_fenicsx.constitutive.eq2_root`). Same operations and order as
    the NumPy steps.

    Returns:
        −1; or the first particle past the EOS limit (then nothing is written); or −2 if the
        pressure rejects a density the update accepted (cannot happen: the same test).
    """
    n = rho.shape[0]
    hdt = 0.5 * dt
    rho_new = np.empty(n)
    for i in range(n):
        trD = D[i, 0, 0] + D[i, 1, 1] + D[i, 2, 2]
        rho_new[i] = rho[i] * (1.0 - hdt * trD) / (1.0 + hdt * trD)
    e_old = e.copy()
    all_points = np.zeros(0, dtype=np.bool_)  # no point failed; update every point
    bad = constitutive._update_kernel(rho, e, p, sdev, eps_p, q, rho_new, D, W, dt,
                                      np.zeros(n), all_points, all_points, rho0, c0, s,
                                      gamma0, G, Y0)
    if bad >= 0:
        return bad
    if pairwise:
        k = min(de_prev.shape[0], n)
        for i in range(n):
            rate = 0.5 * (de[i] + de_prev[i]) if i < k else de[i]
            e[i] = e_old[i] + dt * rate
        p_new, bad = constitutive._pressure_kernel(rho, e, rho0, c0, s, gamma0)
        if bad >= 0:
            return -2
        p[:] = p_new
    else:
        for i in range(n):
            e[i] = e[i] + dt * de[i]
    for i in range(n):
        h[i] = constitutive.eq2_root(rho_ref[i] / rho[i], nu) * h0[i]
    return -1
