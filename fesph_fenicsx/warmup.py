"""Compile every kernel once, at set-up: a few steps of small scenes that take every stage.

``python -m fesph_fenicsx warm-up`` (run by ``scripts/setup.sh``) runs, on small rectangle
meshes, the three methods in both geometry modes: two bodies that meet (the slide lines
between FE bodies), a wall, a material that converts and erodes at once (so that the
coupled method's conversion, ghosts and particle slide lines run within a few steps), and
the pure-SPH lattice. Numba caches what they compile next to the package's sources
(:mod:`fesph_fenicsx.jit`); the first real run then loads instead of compiling. A stamp of
the sources' hash records a finished warm-up, so a second call returns at once.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import jit

_STAMP = Path(__file__).parent / "__pycache__" / "fesph_warm.sha1"


def _scene(comm, mode: str, material, two_bodies: bool):
    """A bar of 4 × 8 quads (split in two triangles each) over a wall, or (``two_bodies``)
    a bar hitting a block of 6 × 3 quads below it; the axis (x = 0) held in axisymmetric
    mode."""
    from . import _dolfinx
    from .scene import Body, RigidWall, Scene

    def grid(nx, ny, x0, y0, dx):
        xs = np.array([(x0 + i * dx, y0 + j * dx) for j in range(ny + 1) for i in range(nx + 1)])
        cells = []
        for j in range(ny):
            for i in range(nx):
                a = j * (nx + 1) + i
                b, c, d = a + 1, a + nx + 2, a + nx + 1
                cells += [(a, b, c), (a, c, d)] if (i + j) % 2 else [(a, b, d), (b, c, d)]
        return xs, np.array(cells)

    h = 0.5e-3  # m
    parts = [grid(4, 8, 0.0, 0.2e-3 if two_bodies else 0.0, h)]
    if two_bodies:
        parts.append(grid(6, 3, 0.0, -3 * h, h))
    x = np.concatenate([p[0] for p in parts])
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts])
    cells = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    if comm.rank != 0:
        x, cells = x[:0], cells[:0]
    msh = _dolfinx.create_p1_mesh(comm, cells, x)
    n_local = msh.topology.index_map(2).size_local
    centroids = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_local]].mean(axis=1)
    cell_tags = _dolfinx.meshtags(msh, 2, np.arange(n_local),
                                  np.where(centroids[:, 1] > 0.0, 1, 2))
    facets = _dolfinx.exterior_facet_indices(msh)
    fv = _dolfinx.facet_vertices(msh)[facets]
    on_axis = np.all(np.isclose(msh.geometry.x[fv][:, :, 0], 0.0), axis=1)
    facet_tags = _dolfinx.meshtags(msh, 1, facets[on_axis], np.full(on_axis.sum(), 7))
    bodies = {1: Body(material, (0.0, -800.0))}
    if two_bodies:
        bodies[2] = Body(material)
    walls = () if two_bodies else (RigidWall((0.0, 0.0), (0.0, 1.0)),)
    boundaries = {7: "axis"} if mode == "axisymmetric" else {}
    return Scene.from_dolfinx(msh, cell_tags, facet_tags, bodies, boundaries, mode, walls)


def is_current() -> bool:
    """Whether a warm-up has compiled the kernels of the package's present sources."""
    try:
        return _STAMP.read_text() == jit.sources_hash()
    except OSError:
        return False


def warm_up(comm, quiet: bool = False) -> float:
    """Collective. Run the warm-up scenes (module docstring); returns the seconds spent
    compiling. Nothing to do (0) when the stamp says the cache is current."""
    if is_current():
        return 0.0
    digest = jit.sources_hash()
    from .materials import TAYLOR_STEEL
    from .solver import Settings, Simulation

    soft = TAYLOR_STEEL.replace(Y0=0.05e9, conversion_strain=0.02, failure_strain=0.05)
    t0, c0 = time.perf_counter(), jit.compile_seconds()
    runs = [("coupled", True), ("coupled", False), ("fe", True), ("sph", False), ("sph", True)]
    for mode in ("axisymmetric", "plane_strain"):
        for method, two in runs:
            lattice = {0: (4, 8)} if method == "sph" and not two else None
            sim = Simulation(_scene(comm, mode, soft, two),
                             Settings(method=method, end_time=2e-6, max_steps=40,
                                      lattice=lattice, rest_fraction=None,
                                      erosion=method != "sph"))
            sim.run()
            sim.energy_error()
            if not quiet and comm.rank == 0:
                print(f"warm-up: {method:8s} {mode:13s} {sim.n:3d} steps, "
                      f"{sim.particles.n:3d} particles", flush=True)
    _public_kernels()
    if comm.rank == 0:
        _STAMP.parent.mkdir(exist_ok=True)
        _STAMP.write_text(digest)
    compiled = jit.compile_seconds() - c0
    if not quiet and comm.rank == 0:
        print(f"warm-up: {time.perf_counter() - t0:.1f} s, {compiled:.1f} s of it compiling",
              flush=True)
    return compiled


def _public_kernels() -> None:
    """The array functions users call outside a run."""
    from . import constitutive
    from .materials import PRESETS, PointParameters
    from .sph import kernel_dWdr, kernel_W, smoothing_length

    par = PointParameters.gather(list(PRESETS.values()), [0, 1, 2])
    rho = par.rho0 * 1.01
    p = constitutive.pressure(rho, np.zeros(3), par)
    constitutive.bulk_sound_speed(rho, p, par)
    constitutive.artificial_viscosity(rho, np.ones(3), -np.ones(3), np.ones(3))
    kernel_W(np.ones(3), np.ones(3))
    kernel_dWdr(np.ones(3), np.ones(3))
    smoothing_length(np.ones(3), np.ones(3), np.ones(3), "axisymmetric")
