"""What the stages of a run share: the bodies, the walls, the ledger of booked energy, and the
errors a stage found."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from ..contact.surface import FEBoundary
from ..contact.walls import move_walls, wall_arrays
from ..fe import FESolid
from ..materials import Material, PointParameters
from ..scene import Scene
from ..sph import ParticleSet
from ..sph.mirrors import NO_PLANES, plane_table
from .settings import Settings
from .timers import StageTimers

#: Energy terms booked on the FE side (rank-local: each rank books its own nodes and cells).
FE_TERMS = ("contact", "friction", "gravity", "eroded_kinetic", "eroded_internal",
            "body_contact")
#: Energy terms booked on the particle side (replicated: every rank books the same).
PARTICLE_TERMS = ("particle_contact", "particle_friction", "particle_gravity", "slide_line")


@dataclass
class Ledger:
    """What a run takes out of the bodies' kinetic and internal energy, booked by term.

    Attributes:
        fe: J per term of :data:`FE_TERMS`: the walls' work on the nodes (``contact``:
            their push, ``friction``: sliding on them), the work against gravity (the nodes'
            potential energy gained), the kinetic and internal energy of eroded cells, the
            slide lines between bodies.
            Rank-local; :meth:`totals` sums over the ranks.
        particles: J per term of :data:`PARTICLE_TERMS`: the walls' work on the particles
            (push, friction), the work against gravity, and the slide lines between
            particles and FE surfaces (replicated).
        eroded_mass: kg, and eroded_momentum: kg m/s, of eroded cells (rank-local).
    """

    fe: dict[str, float] = field(default_factory=lambda: dict.fromkeys(FE_TERMS, 0.0))
    particles: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(PARTICLE_TERMS, 0.0))
    eroded_mass: float = 0.0
    eroded_momentum: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def totals(self, comm) -> dict[str, float]:
        """Collective. Every term over all ranks, J (the FE terms in name order)."""
        keys = sorted(self.fe)
        fe = np.array([self.fe[k] for k in keys])
        if comm.size > 1:
            comm.Allreduce(MPI.IN_PLACE, fe, op=MPI.SUM)
        return {**dict(zip(keys, fe.tolist())), **self.particles}


class Model:
    """The state a run's stages share (built once from the scene).

    Attributes:
        scene, settings, comm, mode: the run's.
        materials: the scene's materials in body order (their index is the ``mat`` of a
            particle and the ``material_index`` of a cell).
        fe: the FE solid; particles: the particle set.
        walls: (points, unit normals, velocities) of the rigid walls, for the kernels (the
            points where the walls are now: :meth:`move_walls`).
        ledger: the booked energy (:class:`Ledger`).
        timers: wall time per stage.
        node_tol: a node this close to a wall or the axis is on it, m.
        boundary: the FE region's boundary segments (:class:`FEBoundary`).
        surface: the coupled method's sliding surface (None in the other methods).
        conversions: steps with a cell conversion so far. fe_on: some rank has active cells.
    """

    def __init__(self, scene: Scene, settings: Settings):
        self.scene, self.settings = scene, settings
        self.comm, self.mode = scene.comm, scene.mode
        self.materials: list[Material] = []
        for tag in sorted(scene.bodies):
            if scene.bodies[tag].material not in self.materials:
                self.materials.append(scene.bodies[tag].material)
        self.timers = StageTimers()
        with self.timers("setup"):
            self.fe = FESolid(scene, self.materials)
        self.particles = ParticleSet()
        self.walls = wall_arrays(scene.walls)
        self._walls0 = self.walls[0].copy()  # m, the points at t = 0
        self.walls_move = bool(np.any(self.walls[2]))
        if self.mode == "axisymmetric" and settings.gravity[0] != 0.0:
            raise ValueError(f"Settings: field 'gravity' {settings.gravity} m/s^2 has a radial "
                             "component; an axisymmetric scene takes gravity along the axis "
                             "only (g_x = 0)")
        self.gravity = np.array(settings.gravity, dtype=np.float64)  # m/s²
        names = set(scene.body_names.values())
        for pair in settings.friction or {}:
            unknown = [n for n in pair if n not in names]
            if unknown:
                raise ValueError(f"Settings: field 'friction' names {unknown[0]!r}, not a body "
                                 f"of the scene (bodies: {', '.join(sorted(names))})")
        index = {scene.body_names[t]: k for k, t in enumerate(sorted(scene.bodies))}
        #: Settings.friction by body index (the cells' ``body``, the particles' too):
        #: (slave body, master body) -> μ.
        self.friction = {(index[a], index[b]): float(mu)
                         for (a, b), mu in (settings.friction or {}).items()}
        # m: a node this close to a wall or the axis is on it (the same on every rank).
        self.node_tol = 1e-6 * math.sqrt(self.comm.allreduce(
            float(self.fe.area0.min(initial=math.inf)), op=MPI.MIN))
        self.boundary = FEBoundary(self.fe)
        #: The particles' symmetry planes: the axis (axisymmetric) and the facet groups'
        #: (:func:`~fesph_fenicsx.sph.mirrors.plane_table`; checked here, before any work;
        #: none in method fe, which has no particles).
        self.planes = (plane_table(self.mode, self.fe.symmetry_planes())
                       if settings.method != "fe" else NO_PLANES)
        self.surface = None  # the coupled method's SlidingSurface
        self.ledger = Ledger()
        self.conversions = 0
        self.fe_on = True
        self._errors: list[str] = []
        self._par_key: tuple | None = None
        self._radius_key: tuple | None = None

    def move_walls(self, t: float) -> None:
        """Put the moving walls where they are at time t, s (in place: every stage holds
        the same arrays)."""
        move_walls(self.walls, self._walls0, t)

    # -- errors ---------------------------------------------------------------------------
    def report(self, message: str) -> None:
        """Record a problem found by a stage; the next time step stops the run with it (on
        every rank: see :meth:`errors`)."""
        self._errors.append(message)

    @property
    def errors(self) -> list[str]:
        """The problems recorded on this rank so far (rank-local)."""
        return list(self._errors)

    # -- reductions (collective) ----------------------------------------------------------
    def any_rank(self, flag) -> bool:
        """Collective. Whether ``flag`` holds on some rank."""
        flag = bool(flag)
        return flag if self.comm.size == 1 else bool(self.comm.allreduce(int(flag)))

    def sum(self, value):
        """Collective. ``value`` summed over the ranks."""
        return value if self.comm.size == 1 else self.comm.allreduce(value, op=MPI.SUM)

    # -- the particles' derived data, kept until the set changes --------------------------
    def particle_parameters(self) -> PointParameters:
        """The particles' material parameters (their materials change only with the set)."""
        P = self.particles
        key = (P.n, P.next_id)
        if self._par_key != key:
            self._par = PointParameters.gather(self.materials, P.mat)
            self._par_key = key
        return self._par

    def particle_radius(self) -> np.ndarray:
        """Half the particle spacing, h₀/(2 h_factor) (m): a particle's reach to a wall or
        an FE surface. Kept until particles are added or removed (h₀ is fixed per
        particle)."""
        P = self.particles
        key = (P.n, P.next_id)
        if self._radius_key != key:
            self._radius = 0.5 * P.h0 / self.settings.h_factor
            self._radius_max = float(self._radius.max(initial=0.0))
            self._radius_key = key
        return self._radius

    def particle_radius_max(self) -> float:
        """The largest :meth:`particle_radius`, m (0 without particles)."""
        self.particle_radius()
        return self._radius_max

    # -- balances -------------------------------------------------------------------------
    def kinetic_energy(self) -> float:
        """Collective. Kinetic energy of the nodes and particles, J."""
        P = self.particles
        return self.sum(self.fe.kinetic_energy()) + float(
            0.5 * (P.m * (P.v**2).sum(axis=1)).sum())

    def internal_energy(self) -> float:
        """Collective. Internal energy of the active cells and the particles, J."""
        P = self.particles
        return self.sum(self.fe.internal_energy()) + float((P.m * P.e).sum())

    def momentum(self) -> np.ndarray:
        """Collective. Linear momentum of the nodes and particles, kg m/s."""
        P = self.particles
        return self.sum(self.fe.momentum()) + (P.m[:, None] * P.v).sum(axis=0)

    def total_energy(self) -> float:
        """Collective. Kinetic + internal + everything booked, J."""
        ledger = self.ledger
        return (self.kinetic_energy() + self.internal_energy()
                + self.sum(sum(ledger.fe.values())) + sum(ledger.particles.values()))

    def energy_magnitude(self) -> float:
        """Collective. Kinetic + |internal| + the magnitudes of the booked terms, J: the
        scale of the energy error when the initial energy is zero."""
        ledger = self.ledger
        return (self.kinetic_energy() + abs(self.internal_energy())
                + self.sum(sum(abs(v) for v in ledger.fe.values()))
                + sum(abs(v) for v in ledger.particles.values()))

