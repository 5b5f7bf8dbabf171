"""Shared fixtures: the communicator and small rectangular scenes on DOLFINx meshes.

Every fixture here is collective-safe: it builds the same global mesh on every rank of
``MPI.COMM_WORLD`` and tags it from positions only, so the suite runs unchanged under
``mpirun -n 2 python3 -m mpi4py -m pytest``.
"""

from __future__ import annotations

import dolfinx.mesh
import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import GEOMETRY_MODES, Body, Scene

BODY_TAG = 1  # cell tag of the one body of a rectangle scene
AXIS_TAG = 1  # facet tag of the side x[0] = 0 (the symmetry axis in axisymmetric mode)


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
                    velocity=(0.0, 0.0), distorted: bool = False, **mesh_kw) -> Scene:
    """Collective. A one-body scene on a rectangle; the side x[0] = 0 is the axis in
    axisymmetric mode and free in plane strain."""
    msh = rectangle_mesh(comm, n, extent, distorted=distorted, **mesh_kw)
    ct, ft = rectangle_tags(msh)
    boundaries = {AXIS_TAG: "axis"} if mode == "axisymmetric" else {}
    return Scene.from_dolfinx(msh, ct, ft, {BODY_TAG: Body(material, velocity)}, boundaries,
                              mode=mode)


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


def assert_parallel_equals_serial(run, keys=("L", "D", "W"), rel_tol=5e-3):
    """Under mpirun: ``run(comm)`` on COMM_WORLD equals the same run repeated by each rank on
    COMM_SELF (a serial run) within ``rel_tol`` on ``keys``. Skips serially (the suite runs
    again under mpirun)."""
    import math

    import pytest
    from mpi4py import MPI

    if MPI.COMM_WORLD.size == 1:
        pytest.skip("needs mpirun -n 2 (the suite runs again under mpirun)")
    par, ser = run(MPI.COMM_WORLD), run(MPI.COMM_SELF)
    for k in keys:
        assert math.isclose(par[k], ser[k], rel_tol=rel_tol), (k, par, ser)
