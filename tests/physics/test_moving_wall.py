"""A moving rigid wall (a piston) drives a steady shock into a strip at rest: the state
behind it is the Hugoniot state of the material at the piston's speed, and the work the
piston does is booked.

The strip (0.5 × 10 mm, plane strain, rollers on its long sides: uniaxial strain) is of the
Taylor steel with a yield stress of 0.1 MPa, so that it is hydrodynamic at 100 m/s (its
strength adds 2/3 Y₀ ≈ 7 × 10⁴ Pa to a 3 GPa shock). Behind a shock at particle speed u the
jump conditions give, for the linear Us–up Hugoniot the Mie–Grüneisen EOS is built on,
p = ρ₀ (c₀ + s u) u and the material moves at u.
"""

from __future__ import annotations

import dolfinx.mesh
import numpy as np
import pytest
from conftest import rectangle_mesh, rectangle_tags
from mpi4py import MPI

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene
from fesph_fenicsx.solver import Settings, Simulation

COMM = MPI.COMM_WORLD
STRIP = (0.5e-3, 10e-3)  # m
QUADS = (5, 100)  # 0.1 mm cells
UP = 100.0  # m/s, the piston
END = 1.5e-6  # s: the shock has run Us t = 5.7 mm into the strip
BEHIND = (1.5e-3, 4.0e-3)  # m: cells (by initial position) well behind it and off the face
SOFT = TAYLOR_STEEL.replace(name="soft_steel", Y0=1e5)
P_H = SOFT.rho0 * (SOFT.c0 + SOFT.s * UP) * UP  # Pa, 2.98 GPa


@pytest.fixture(scope="module")
def piston_run():
    msh = rectangle_mesh(COMM, QUADS, STRIP)
    ct, _ = rectangle_tags(msh)
    sides = dolfinx.mesh.locate_entities_boundary(
        msh, 1, lambda x: np.isclose(x[0], 0.0) | np.isclose(x[0], STRIP[0]))
    ft = _dolfinx.meshtags(msh, 1, sides, np.full(sides.size, 3))
    wall = RigidWall((0.0, 0.0), (0.0, 1.0), velocity=(0.0, UP))
    scene = Scene.from_dolfinx(msh, ct, ft, {1: Body(SOFT)}, {3: "roller_x"},
                               mode="plane_strain", walls=(wall,))
    sim = Simulation(scene, Settings(method="fe", end_time=END, rest_fraction=None))
    sim.run()
    return sim


def behind(sim):
    """The cells and nodes whose initial y lies in BEHIND (rank-local)."""
    fe = sim.fe
    y0 = np.asarray(fe.scene.x0)[fe.geo_of_node, 1]
    cy = y0[fe.cells].mean(axis=1)
    return ((cy > BEHIND[0]) & (cy < BEHIND[1]),
            (y0[:fe.n_owned_nodes] > BEHIND[0]) & (y0[:fe.n_owned_nodes] < BEHIND[1]))


def test_the_piston_drives_the_hugoniot_pressure(piston_run):
    """The mean pressure of the cells behind the shock is ρ₀(c₀ + s u)u within 2 % (the
    issue's tolerance; FE matches steady shocks to about 1 %), and no cell there is off by
    more than 5 % (the state is uniform, not only right on average)."""
    sim = piston_run
    cells, _ = behind(sim)
    p = np.concatenate(COMM.allgather(sim.fe.state.p[cells]))
    assert p.size >= 2 * 25 * QUADS[0] * 0.9
    assert p.mean() == pytest.approx(P_H, rel=0.02)
    assert np.abs(p / P_H - 1).max() < 0.05


def test_the_material_behind_moves_with_the_piston(piston_run):
    """The nodes behind the shock move at the piston's speed (1 %) and not sideways; the
    piston's face is where the wall is, u t."""
    sim = piston_run
    fe = sim.fe
    _, nodes = behind(sim)
    v = np.concatenate(COMM.allgather(fe.v[:fe.n_owned_nodes][nodes]))
    assert v[:, 1].mean() == pytest.approx(UP, rel=0.01)
    assert np.abs(v[:, 0]).max() < 1e-9 * UP  # uniaxial strain (the rollers), round-off
    y_min = COMM.allreduce(float(fe.x[:, 1].min()), op=MPI.MIN)
    assert y_min == pytest.approx(UP * sim.t, rel=1e-6)


def test_the_piston_work_is_booked(piston_run):
    """The work the piston does, p u t per unit area of its face, is booked (negative: it
    goes into the strip), and the energy balance with it holds to 1 %."""
    sim = piston_run
    booked = sim.booked_totals()["contact"]
    assert booked == pytest.approx(-P_H * STRIP[0] * UP * sim.t, rel=0.03)
    assert sim.energy_error() < 0.01
