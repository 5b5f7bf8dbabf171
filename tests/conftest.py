"""Shared fixtures: the communicator, small rectangle scenes on DOLFINx meshes, and the
paper's runs that several test files read (session-scoped: each is run once per session).

Every fixture here is collective-safe: it builds the same global mesh on every rank of
``MPI.COMM_WORLD`` and tags it from positions only, so the suite runs unchanged under
``mpirun -n 2 python3 -m mpi4py -m pytest``.
"""

from __future__ import annotations

import math

import dolfinx.mesh
import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.cases import TAYLOR_L0, taylor_scene
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.measures import gather_boundary_edges, taylor_measures
from fesph_fenicsx.scene import GEOMETRY_MODES, Body, Scene
from fesph_fenicsx.solver import InstabilityError, Settings, Simulation

BODY_TAG = 1  # cell tag of the one body of a rectangle scene
AXIS_TAG = 1  # facet tag of the side x[0] = 0 (the symmetry axis in axisymmetric mode)
#: The paper's SPH lattice of the Taylor bar (10 × 63 = 630 particles), per resolution step.
TAYLOR_LATTICE = (10, 63)


@pytest.fixture
def comm():
    return MPI.COMM_WORLD


@pytest.fixture(params=GEOMETRY_MODES)
def mode(request) -> str:
    """Every geometry mode of the package."""
    return request.param


def distort(x: np.ndarray, extent: tuple[float, float], h: float, amplitude: float = 0.2
            ) -> np.ndarray:
    """A smooth, non-affine perturbation of the nodes that keeps every triangle valid.

    The shift is at most ``amplitude * h`` and vanishes on the sides of the rectangle
    [0, Lx] × [0, Ly], so r = x[0] ≥ 0 is kept in axisymmetric mode. It is a function of the
    position only, so owners and ghosts on different ranks move the same node identically.
    """
    Lx, Ly = extent
    sx, sy = np.sin(np.pi * x[:, 0] / Lx), np.sin(np.pi * x[:, 1] / Ly)
    out = x.copy()
    out[:, 0] += amplitude * h * sx * sy * np.cos(3.0 * x[:, 1] / Ly)
    out[:, 1] += amplitude * h * sx * sy * np.sin(2.0 * x[:, 0] / Lx + 0.5)
    return out


def rectangle_mesh(comm, n=(4, 6), extent=(4e-3, 6e-3), cell_type="triangle",
                   distorted: bool = False):
    """Collective. A DOLFINx mesh of [0, Lx] × [0, Ly] (m), no ghost cells."""
    msh = dolfinx.mesh.create_rectangle(
        comm, [np.zeros(2), np.asarray(extent, dtype=float)], list(n),
        cell_type=getattr(dolfinx.mesh.CellType, cell_type),
        ghost_mode=dolfinx.mesh.GhostMode.none)
    if distorted:
        h = min(extent[0] / n[0], extent[1] / n[1])
        msh.geometry.x[:, :2] = distort(msh.geometry.x[:, :2], extent, h)
    return msh


def rectangle_tags(msh, cell_values=None):
    """(cell tags, facet tags): every owned cell BODY_TAG (or ``cell_values(centroids)``);
    exterior facets on x[0] = 0 get AXIS_TAG."""
    tdim = msh.topology.dim
    n_cells = msh.topology.index_map(tdim).size_local
    cells = np.arange(n_cells, dtype=np.int32)
    if cell_values is None:
        values = np.full(n_cells, BODY_TAG, dtype=np.int32)
    else:
        geo = _dolfinx.geometry_dofs(msh)[:n_cells]
        values = np.asarray(cell_values(msh.geometry.x[geo].mean(axis=1)), dtype=np.int32)
    ct = _dolfinx.meshtags(msh, tdim, cells, values)
    facets = dolfinx.mesh.locate_entities_boundary(
        msh, tdim - 1, lambda x: np.isclose(x[0], 0.0))
    ft = _dolfinx.meshtags(msh, tdim - 1, facets, np.full(facets.size, AXIS_TAG))
    return ct, ft


def rectangle_scene(comm, mode: str, n=(4, 6), extent=(4e-3, 6e-3), material=TAYLOR_STEEL,
                    velocity=(0.0, 0.0), distorted: bool = False, walls=(), **mesh_kw) -> Scene:
    """Collective. A one-body scene on a rectangle; the side x[0] = 0 is the axis in
    axisymmetric mode and free in plane strain."""
    msh = rectangle_mesh(comm, n, extent, distorted=distorted, **mesh_kw)
    ct, ft = rectangle_tags(msh)
    boundaries = {AXIS_TAG: "axis"} if mode == "axisymmetric" else {}
    return Scene.from_dolfinx(msh, ct, ft, {BODY_TAG: Body(material, velocity)}, boundaries,
                              mode=mode, walls=walls)


@pytest.fixture
def make_scene(comm):
    """Factory fixture: ``make_scene(mode, **kw)`` -> :func:`rectangle_scene` on ``comm``."""
    def factory(mode: str, **kw) -> Scene:
        return rectangle_scene(comm, mode, **kw)
    return factory


@pytest.fixture
def make_mesh(comm):
    """Factory fixture: ``make_mesh(**kw)`` -> :func:`rectangle_mesh` on ``comm``."""
    def factory(**kw):
        return rectangle_mesh(comm, **kw)
    return factory


@pytest.fixture
def make_tags():
    """Factory fixture: ``make_tags(msh, cell_values=None)`` -> :func:`rectangle_tags`."""
    return rectangle_tags


def taylor_measures_of(sim: Simulation) -> dict:
    """Collective. Table 1's L, D, W (mm) of a Taylor run, from the outline of its active
    cells and its particles."""
    P = sim.particles
    m = taylor_measures(gather_boundary_edges(sim.fe), wall_z=0.0, L0=TAYLOR_L0,
                        points=P.x if P.n else None,
                        point_radius=float(sim.particle_radius().mean()) if P.n else 0.0)
    return {k: 1e3 * v for k, v in m.items()}


def run_taylor(comm, method: str, resolution: int = 1, per_cell: bool = False) -> dict:
    """Collective. The Taylor impact of §4.1 to rest (KE < 1 % of KE₀) with one method
    (pure SPH on the paper's lattice, or with ``per_cell`` one particle per triangle of the
    mesh): L, D, W (mm), the energy error, the time and steps,
    the particle and active-cell counts, the kinetic-energy fraction at the end, the stage
    calls and the error message if the run stopped."""
    lattice = ({0: tuple(resolution * c for c in TAYLOR_LATTICE)}
               if method == "sph" and not per_cell else None)
    sim = Simulation(taylor_scene(comm, resolution),
                     Settings(method=method, end_time=150e-6, lattice=lattice))
    error = None
    try:
        sim.run()
    except InstabilityError as err:
        error = str(err)
    fe = sim.fe
    area = fe.area()[fe.active]
    return {**taylor_measures_of(sim), "energy_error": sim.energy_error(), "t": sim.t,
            "steps": sim.n, "particles": sim.particles.n, "error": error,
            "end_time": sim.settings.end_time,
            "ke_fraction": sim.kinetic_energy() / sim.KE0,
            "active_cells": comm.allreduce(int(fe.active.sum())),
            "min_area": comm.allreduce(float(area.min(initial=math.inf)), op=MPI.MIN),
            "calls": dict(sim.timers.calls)}


@pytest.fixture(scope="session")
def taylor():
    """Session-scoped: ``taylor(method, resolution=1, serial=False, per_cell=False)`` ->
    :func:`run_taylor` on COMM_WORLD (or COMM_SELF with ``serial``), each run once per
    session."""
    runs: dict[tuple, dict] = {}

    def get(method: str, resolution: int = 1, serial: bool = False,
            per_cell: bool = False) -> dict:
        key = (method, resolution, serial, per_cell)
        if key not in runs:
            runs[key] = run_taylor(MPI.COMM_SELF if serial else MPI.COMM_WORLD, method,
                                   resolution, per_cell)
        return runs[key]
    return get


def run_with_drift_bound(sim: Simulation) -> dict:
    """Collective. Run the particles' ``sim`` to its end: its momentum drift, the round-off
    bound 4 ε Σ_steps Σ m|v| of the tests that state it (a velocity update, the pair forces'
    cancellation and the sum Σ m v, each ≈ ε Σ m|v| a step, accumulated linearly), the
    energy error, the kinetic-energy fraction, the steps and the particle count."""
    p0 = sim.momentum()
    scale = [0.0]  # Σ_steps Σ m|v|, kg m/s

    def add_scale(s):
        P = s.particles
        scale[0] += float((P.m * np.abs(P.v).sum(axis=1)).sum())

    sim.run(callback=add_scale)
    return {"p0": p0, "drift": np.abs(sim.momentum() - p0), "steps": sim.n,
            "bound": 4.0 * np.finfo(float).eps * scale[0], "energy_error": sim.energy_error(),
            "ke_fraction": sim.kinetic_energy() / sim.KE0, "n": sim.particles.n}


def skip_unless_parallel() -> None:
    """Skip serially: the comparison needs ``mpirun`` (the suite runs again under it)."""
    if MPI.COMM_WORLD.size == 1:
        pytest.skip("needs mpirun -n 2 (the suite runs again under mpirun)")


def assert_close(par: dict, ser: dict, keys=("L", "D", "W"), rel_tol: float = 5e-3) -> None:
    """``par`` and ``ser`` agree on ``keys`` within ``rel_tol``."""
    for k in keys:
        assert math.isclose(par[k], ser[k], rel_tol=rel_tol), (k, par, ser)


# -- particle blocks ------------------------------------------------------------------------------
DX = 1.0e-3  # m, particle spacing of the test blocks
RHO0 = 7800.0  # kg/m^3


def make_block(mode: str, nx: int = 12, ny: int = 10, jitter: float = 0.25, seed: int = 0,
               h_factor: float = 1.4, random_state: bool = False):
    """A jittered nx × ny block of particles, spacing DX, starting at r = DX/2 (axisymmetric:
    mirrors are needed), with variable h (±10 %) and density (±2 %), planar volume DX²;
    with ``random_state`` random velocities, deviators, pressures and viscosities."""
    from fesph_fenicsx.sph import ParticleSet

    rng = np.random.default_rng(seed)
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * DX, (np.arange(ny) + 0.5) * DX, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel()], axis=1)
    x += rng.uniform(-jitter, jitter, x.shape) * DX
    x[:, 0] = np.abs(x[:, 0])
    k = x.shape[0]
    rho = RHO0 * (1.0 + 0.02 * rng.uniform(-1.0, 1.0, k))
    m = rho * DX**2 * (2.0 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
    h = h_factor * DX * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, k))
    ps = ParticleSet()
    if random_state:
        s = rng.standard_normal((k, 3, 3)) * 1.0e8
        s = 0.5 * (s + s.transpose(0, 2, 1))
        s -= np.trace(s, axis1=1, axis2=2)[:, None, None] / 3.0 * np.eye(3)
        kw = dict(v=rng.standard_normal((k, 2)) * 50.0, sdev=s,
                  p=rng.standard_normal(k) * 1.0e9, q=np.abs(rng.standard_normal(k)) * 1e7)
    else:
        kw = dict(v=np.zeros((k, 2)))
    ps.append(m=m, rho=rho, rho0=RHO0, x=x, h=h, h0=h, c=4500.0, **kw)
    return ps


def tie_point(rng, trial: int):
    """A case near a grid's rounding: (dist, x0, k, p) with a random dist, a grid origin x0
    (0 on even trials), a cell index k of 1-5 and p = x0 + (k + 1)·dist moved 0-3 ulps down
    (the tie tests of grid.any_within in tests/unit and tests/oracles)."""
    dist = rng.uniform(0.01, 1.0)
    x0 = rng.uniform(-1.0, 1.0) if trial % 2 else 0.0
    k = int(rng.integers(1, 6))
    p = x0 + (k + 1) * dist
    for _ in range(int(rng.integers(0, 4))):
        p = np.nextafter(p, -np.inf)
    return dist, x0, k, p
