"""Scenes: bodies, materials, boundary conditions and geometry mode on a DOLFINx mesh.

A scene comes from a gmsh model in memory, a ``.geo``/``.msh`` file, or a DOLFINx mesh with
its cell and facet ``MeshTags`` (the entry point for users with their own DOLFINx script).
Physical groups (tags) of cells name bodies; physical groups of facets name boundary
conditions.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mpi4py import MPI

from . import _dolfinx, checks
from .materials import Material

GEOMETRY_MODES = ("axisymmetric", "plane_strain")

#: Boundary-condition kinds for facet groups: which velocity components are held at zero.
BC_KINDS = {
    "axis": (True, False),  # symmetry axis r = 0: v_r = 0
    "roller_x": (True, False),  # v_x = 0
    "roller_y": (False, True),  # v_y = 0
    "fixed": (True, True),
}


@dataclass(frozen=True)
class Body:
    """A body: a material and an initial velocity, m/s: two numbers, or a function of the
    positions ``velocity(x)`` (x: (n, 2) m) that returns (n, 2) velocities (a spinning or
    converging body), evaluated at the nodes (and at lattice particles)."""

    material: Material
    velocity: tuple[float, float] | object = (0.0, 0.0)  # m/s

    def __post_init__(self) -> None:
        if not isinstance(self.material, Material):
            raise ValueError(f"Body: field 'material' must be a Material, got {self.material!r}")
        if callable(self.velocity):
            return
        if len(self.velocity) != 2 or not all(math.isfinite(c) for c in self.velocity):
            raise ValueError(f"Body: field 'velocity' must be two finite numbers (m/s) or a "
                             f"function of the positions, got {self.velocity!r}")

    def velocity_at(self, x) -> np.ndarray:
        """The initial velocity (n, 2) m/s at the points x (n, 2) m."""
        x = np.asarray(x, dtype=np.float64)
        if not callable(self.velocity):
            return np.repeat(np.asarray(self.velocity, dtype=np.float64)[None], len(x), axis=0)
        v = np.asarray(self.velocity(x.copy()), dtype=np.float64)
        if v.shape != (len(x), 2) or not np.isfinite(v).all():
            raise ValueError(f"field 'velocity': the function must return finite (n, 2) "
                             f"velocities for (n, 2) positions, got shape {v.shape}"
                             + ("" if v.shape != (len(x), 2) else " with non-finite values"))
        return v


@dataclass(frozen=True)
class RigidWall:
    """A planar rigid wall: points are kept on the side the normal points to. With a
    ``velocity`` (m/s) the wall moves (a piston): its point is ``point + velocity t``; the
    work it does on the bodies is booked (``contact``, ``particle_contact``). With a
    ``friction`` coefficient μ > 0 it resists sliding along it (Coulomb: at most μ times its
    push; a point sticks when that suffices); the heat of sliding is booked (``friction``,
    ``particle_friction``)."""

    point: tuple[float, float] = (0.0, 0.0)  # m, at t = 0
    normal: tuple[float, float] = (0.0, 1.0)  # unit vector, normalised here
    velocity: tuple[float, float] = (0.0, 0.0)  # m/s
    friction: float = 0.0  # Coulomb coefficient μ, ≥ 0

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float)
        norm = float(np.linalg.norm(n))
        if n.shape != (2,) or not norm > 0 or not math.isfinite(norm):
            raise ValueError(f"RigidWall: field 'normal' must be a non-zero 2-vector, "
                             f"got {self.normal!r}")
        object.__setattr__(self, "normal", (float(n[0] / norm), float(n[1] / norm)))
        p = np.asarray(self.point, dtype=float)
        if p.shape != (2,) or not np.isfinite(p).all():
            raise ValueError(f"RigidWall: field 'point' must be two finite numbers (m), "
                             f"got {self.point!r}")
        object.__setattr__(self, "point", (float(p[0]), float(p[1])))
        u = np.asarray(self.velocity, dtype=float)
        if u.shape != (2,) or not np.isfinite(u).all():
            raise ValueError(f"RigidWall: field 'velocity' must be two finite numbers (m/s), "
                             f"got {self.velocity!r}")
        object.__setattr__(self, "velocity", (float(u[0]), float(u[1])))
        mu = self.friction
        if isinstance(mu, bool) or not isinstance(mu, (int, float, np.floating)) or not (
                mu >= 0 and math.isfinite(mu)):
            raise ValueError(f"RigidWall: field 'friction' must be a finite number >= 0 "
                             f"(the Coulomb coefficient), got {mu!r}")
        object.__setattr__(self, "friction", float(mu))


@dataclass
class Scene:
    """A validated scene on a DOLFINx mesh.

    Attributes:
        msh: the DOLFINx mesh (triangles, gdim 2).
        cell_tags, facet_tags: DOLFINx MeshTags of cells (bodies) and facets (BCs).
        bodies: cell tag -> Body.
        body_names: cell tag -> name (for output).
        boundaries: facet tag -> BC kind (a key of BC_KINDS).
        mode: geometry mode, "axisymmetric" (x[0] = r >= 0, x[1] = z) or "plane_strain".
        walls: rigid walls.
        x0: the mesh's node coordinates when the scene was made, m (every Simulation of
            the scene starts from them, whatever an earlier one did to the mesh).
    """

    msh: object
    cell_tags: object
    facet_tags: object
    bodies: dict[int, Body]
    body_names: dict[int, str]
    boundaries: dict[int, str] = field(default_factory=dict)
    mode: str = "axisymmetric"
    walls: tuple[RigidWall, ...] = ()
    x0: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # The mesh's coordinates as given: a Simulation moves the mesh in place, and every
        # Simulation of this scene starts from these (the scene can be run again).
        self.x0 = np.array(self.msh.geometry.x, copy=True)
        self.walls = tuple(self.walls)
        self.validate()

    @property
    def comm(self):
        return self.msh.comm

    def validate(self) -> None:
        """Collective. Raise ValueError naming the offending item (before any time step)."""
        if self.mode not in GEOMETRY_MODES:
            raise ValueError(f"Scene: unknown geometry mode {self.mode!r}; "
                             f"expected one of {GEOMETRY_MODES}")
        if not _dolfinx.is_triangle_mesh(self.msh) or self.msh.geometry.dim < 2:
            raise ValueError("Scene: the mesh must be made of triangles (P1 cells in 2D), got "
                             f"{self.msh.topology.cell_type}")
        for tag, body in self.bodies.items():
            if not isinstance(body, Body):
                raise ValueError(f"Scene: body {self.body_names.get(tag, tag)!r} has no "
                                 f"material (got {body!r}, expected a Body)")
        for tag, kind in self.boundaries.items():
            if kind not in BC_KINDS:
                raise ValueError(f"Scene: boundary {tag!r} has unknown kind {kind!r}; "
                                 f"expected one of {sorted(BC_KINDS)}")
        for w in self.walls:
            if not isinstance(w, RigidWall):
                raise ValueError(f"Scene: walls must be RigidWall objects, got {w!r}")
        comm = self.comm
        tdim = self.msh.topology.dim
        n_local = self.msh.topology.index_map(tdim).size_local
        tagged = np.full(n_local, -1, dtype=np.int64)
        idx, val = self.cell_tags.indices, self.cell_tags.values
        own = idx < n_local
        tagged[idx[own]] = val[own]
        tags_present = set().union(*comm.allgather(set(np.unique(tagged).tolist())))
        cell_counts = {}
        for tag in self.bodies:
            count = cell_counts[tag] = comm.allreduce(int(np.count_nonzero(tagged == tag)))
            if count == 0:
                raise ValueError(f"Scene: physical group {self.body_names.get(tag, tag)!r} "
                                 f"(tag {tag}) names no cells")
        missing = sorted(t for t in tags_present if t not in self.bodies and t != -1)
        if missing:
            raise ValueError(f"Scene: cell group(s) {missing} have no body/material assigned")
        untagged = comm.allreduce(int(np.count_nonzero(tagged == -1)))
        if untagged:
            raise ValueError(f"Scene: {untagged} cell(s) belong to no physical group/body")
        for tag in self.boundaries:
            count = comm.allreduce(int(np.count_nonzero(self.facet_tags.values == tag)))
            if count == 0:
                raise ValueError(f"Scene: boundary group {tag!r} names no facets")
        x = self.msh.geometry.x
        if self.mode == "axisymmetric" and x.shape[0] and x[:, 0].min() < -1e-12 * max(
                1.0, float(np.abs(x).max())):
            raise ValueError("Scene: axisymmetric mode needs x[0] = r >= 0 for every node; "
                             f"found r = {x[:, 0].min():.6g} m")
        geo = _dolfinx.geometry_dofs(self.msh)[:n_local]
        p = x[geo][:, :, :2]
        area2 = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                 - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
        scale = np.max(np.abs(p - p[:, :1]), axis=(1, 2)) ** 2 if n_local else np.zeros(0)
        bad = np.flatnonzero(np.abs(area2) <= 1e-12 * scale)
        if comm.allreduce(bad.size):
            msg = (f"cell {int(bad[0])} at {p[bad[0]].mean(axis=0)} m has zero area"
                   if bad.size else "")
            msgs = [m for m in comm.allgather(msg) if m]
            raise ValueError(f"Scene: degenerate (zero-area) cell: {msgs[0]}")
        x2 = np.ascontiguousarray(x[:, :2])
        body = tagged[:geo.shape[0]]
        speeds = self._check_velocities(x2, geo, body)
        checks.check_folded_cells(self.msh, x2)
        checks.check_overlapping_bodies(comm, x2, geo, body, {t: self.body_names.get(t, t)
                                                              for t in self.bodies})
        self._check_walls(x2, geo, body)
        self._warn(x2, geo, body, cell_counts, speeds)

    def _check_velocities(self, x, geo, body) -> dict[int, float]:
        """Collective. A velocity function must give finite (n, 2) values at the nodes.
        Returns each body's largest initial speed at its nodes, m/s."""
        problem, speeds = None, {}
        for tag, b in self.bodies.items():
            try:
                v = b.velocity_at(x[np.unique(geo[body == tag])])
                speeds[tag] = float(np.hypot(v[:, 0], v[:, 1]).max(initial=0.0))
            except Exception as err:  # (the user's function may raise anything)
                problem = problem or f"body {self.body_names.get(tag, tag)!r}: {err}"
        checks.raise_collective(self.comm, problem)
        return {t: self.comm.allreduce(v, op=MPI.MAX) for t, v in sorted(speeds.items())}

    def _warn(self, x, geo, body, cell_counts, speeds) -> None:
        """Collective. Warnings (rank 0) for a body in several pieces and for values far
        from what impact problems in SI units use."""
        names = {t: self.body_names.get(t, f"body{t}") for t in self.bodies}
        for tag, k in checks.body_pieces(self.msh, geo, body, sorted(self.bodies)).items():
            if k > 1:
                checks.warn_rank0(
                    self.comm, f"Scene: body {names[tag]!r} is in {k} unconnected pieces "
                    "(nodes duplicated along a line?): a body has no contact with itself, so "
                    "its pieces pass through each other; merge the nodes (gmsh: Coherence) "
                    "or make each piece a body of its own")
        extents = checks.body_extents(self.comm, x, geo, body, sorted(self.bodies))
        checks.warn_implausible(self.comm, self.bodies, names, extents, cell_counts, speeds)

    def _check_walls(self, x, geo, tagged) -> None:
        """Collective. No rigid wall may cut a body (nodes more than a tolerance on both of
        its sides) or have a body wholly behind it (its normal pointing away from it): the
        wall would freeze part of the body, or move all of it, at the first step."""
        comm = self.comm
        extent = comm.allreduce(float(np.abs(x).max(initial=0.0)), op=MPI.MAX)
        tol = 1e-9 * max(extent, 1e-300)
        for k, wall in enumerate(self.walls):
            gap = (x - np.asarray(wall.point)) @ np.asarray(wall.normal)  # m, per node
            for tag in self.bodies:
                nodes = np.unique(geo[tagged == tag])
                lo = comm.allreduce(float(gap[nodes].min(initial=np.inf)), op=MPI.MIN)
                hi = comm.allreduce(float(gap[nodes].max(initial=-np.inf)), op=MPI.MAX)
                name = self.body_names.get(tag, tag)
                where = f"wall {k} (point {wall.point} m, normal {wall.normal})"
                if lo < -tol and hi > tol:
                    raise ValueError(f"Scene: {where} cuts body {name!r}: its nodes lie up to "
                                     f"{-lo:.6g} m behind the wall and {hi:.6g} m in front")
                if hi <= tol and lo < -tol:
                    raise ValueError(f"Scene: body {name!r} lies behind {where}: the normal "
                                     "points away from it (walls keep points on the side "
                                     "the normal points to)")

    def cell_body_tags(self):
        """Body tag of every local (owned) cell."""
        n_local = self.msh.topology.index_map(self.msh.topology.dim).size_local
        tagged = np.full(n_local, -1, dtype=np.int64)
        own = self.cell_tags.indices < n_local
        tagged[self.cell_tags.indices[own]] = self.cell_tags.values[own]
        return tagged

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_dolfinx(cls, msh, cell_tags, facet_tags, bodies: dict, boundaries: dict | None
                     = None, mode: str = "axisymmetric", walls=(), names: dict | None = None
                     ) -> Scene:
        """A scene from a DOLFINx mesh and MeshTags.

        Args:
            bodies: cell tag (int) or name (with ``names``) -> Body.
            boundaries: facet tag (int) or name -> BC kind.
            names: physical-group name -> tag, to allow names as keys.
        """
        names = dict(names or {})

        def key(k, what):
            if isinstance(k, str):
                if k not in names:
                    raise ValueError(f"Scene: {what} {k!r} is not a physical group of the mesh "
                                     f"(known: {sorted(names)})")
                return int(names[k])
            return int(k)

        inv = {v: k for k, v in names.items()}
        body_map = {key(k, "body"): b for k, b in bodies.items()}
        bc_map = {key(k, "boundary"): kind for k, kind in (boundaries or {}).items()}
        body_names = {t: inv.get(t, f"body{t}") for t in body_map}
        if facet_tags is None:
            facet_tags = _dolfinx.meshtags(msh, msh.topology.dim - 1, [], [])
        return cls(msh, cell_tags, facet_tags, body_map, body_names, bc_map, mode, walls)

    @classmethod
    def from_gmsh(cls, model, comm, bodies: dict, boundaries: dict | None = None,
                  mode: str = "axisymmetric", walls=(), rank: int = 0,
                  source: str = "gmsh model") -> Scene:
        """Collective. A scene from a gmsh model living on ``rank`` (meshed here in 2D if it
        has no surface elements). ``source`` names it in error messages."""
        names = problem = None
        if comm.rank == rank:
            try:
                names = {model.getPhysicalName(d, t): t for d, t in model.getPhysicalGroups()}
                if not len(model.mesh.getElements(2)[0]):
                    model.mesh.generate(2)
                problem = checks.gmsh_model_problem(model)
            except Exception as err:  # gmsh raises Exception with its last error
                problem = f"gmsh: {err}"
        checks.raise_collective(comm, problem, f"Scene: {source}: ")
        names = comm.bcast(names, root=rank)
        msh, ct, ft = _dolfinx.model_to_mesh(model, comm, rank, gdim=2)
        return cls.from_dolfinx(msh, ct, ft, bodies, boundaries, mode, walls, names)

    @classmethod
    def from_file(cls, path: str | Path, comm, bodies: dict, boundaries: dict | None = None,
                  mode: str = "axisymmetric", walls=(), parameters: dict | None = None,
                  rank: int = 0, mesh_size: float | None = None) -> Scene:
        """Collective. A scene from a gmsh ``.geo`` script (meshed here, its cells at most
        ``mesh_size`` m across if given: gmsh's Mesh.MeshSizeMax) or ``.msh`` file."""
        if mesh_size is not None and not (mesh_size > 0 and math.isfinite(mesh_size)):
            raise ValueError(f"Scene: mesh_size must be > 0 m, got {mesh_size!r}")
        if mesh_size is not None and Path(path).suffix != ".geo":
            raise ValueError(f"Scene: mesh_size is for a .geo script (meshed here); "
                             f"{str(path)!r} is meshed already")
        path = Path(path)
        if not comm.bcast(path.is_file() if comm.rank == rank else None, root=rank):
            raise FileNotFoundError(f"Scene: mesh file {str(path)!r} does not exist")
        source = f"mesh file {str(path)!r}"
        with gmsh_session(comm, rank) as gmsh:
            problem = None
            if comm.rank == rank:
                problem = checks.mesh_file_problem(path)
            if comm.rank == rank and not problem:
                try:
                    for k, v in (parameters or {}).items():
                        gmsh.onelab.setNumber(f"Parameters/{k}", [float(v)])
                    gmsh.open(str(path))
                    if path.suffix == ".geo":
                        if mesh_size is not None:
                            gmsh.option.setNumber("Mesh.MeshSizeMax", float(mesh_size))
                        gmsh.model.mesh.generate(2)
                except Exception as err:  # gmsh's last error (a syntax error: file, line)
                    problem = f"gmsh cannot read it: {err}"
            checks.raise_collective(comm, problem, f"Scene: {source}: ")
            return cls.from_gmsh(gmsh.model if comm.rank == rank else None, comm, bodies,
                                 boundaries, mode, walls, rank, source)


@contextlib.contextmanager
def gmsh_session(comm, rank: int = 0):
    """Initialise gmsh on ``rank`` (quietly) if needed and finalise it afterwards."""
    import gmsh

    started = False
    if comm.rank == rank:
        # gmsh < 4.9 has no isInitialized(): there we always own the session.
        running = gmsh.isInitialized() if hasattr(gmsh, "isInitialized") else False
        if not running:
            gmsh.initialize()
            started = True
    if comm.rank == rank:
        gmsh.option.setNumber("General.Terminal", 0)
    try:
        yield gmsh
    finally:
        if started:
            gmsh.finalize()
