"""Scene options users ask for: an initial velocity that is a function of position, and a
fixed time step checked against the stable one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import rectangle_mesh, rectangle_tags

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import TAYLOR_L0, TAYLOR_R0, mesh_path, taylor_scene
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene

from .helpers import COMM

R1, R2, HEIGHT = 1e-3, 4e-3, 2e-3  # m: the ring r in [R1, R2], z in [0, HEIGHT]
U0 = 100.0  # m/s: the speed at r = R2


def converging(x):
    """The incompressible converging flow of a ring: v_r = −U0 R2 / r (m/s)."""
    v = np.zeros_like(x)
    v[:, 0] = -U0 * R2 / x[:, 0]
    return v


def ring_scene(velocity, n=(24, 4)):
    """The ring as a rectangle of the r-z plane shifted off the axis (axisymmetric)."""
    msh = rectangle_mesh(COMM, n, (R2 - R1, HEIGHT))
    msh.geometry.x[:, 0] += R1
    ct, ft = rectangle_tags(msh)
    return Scene.from_dolfinx(msh, ct, ft, {1: Body(TAYLOR_STEEL, velocity)},
                              mode="axisymmetric")


def test_a_converging_ring_starts_with_its_kinetic_energy():
    """v_r = −U0 R2/r at every node; the kinetic energy is π ρ U0² R2² H ln(R2/R1) to the
    lumped mass's second-order error (24 cells across: 0.3 % here, 1 % asked) and the
    axial momentum is zero."""
    sim = Simulation(ring_scene(converging), Settings(method="fe",
                                                                   end_time=1e-6))
    fe = sim.fe
    assert np.array_equal(fe.v, converging(fe.x))
    exact = math.pi * TAYLOR_STEEL.rho0 * U0**2 * R2**2 * HEIGHT * math.log(R2 / R1)
    assert sim.kinetic_energy() == pytest.approx(exact, rel=1e-2)
    assert sim.momentum()[1] == 0.0


def test_a_constant_function_is_the_constant_velocity():
    """velocity(x) = (0, −200) gives the same run as velocity = (0, −200), to the bit."""
    runs = []
    for v in ((0.0, -200.0), lambda x: np.tile([0.0, -200.0], (len(x), 1))):
        sim = Simulation(ring_scene(v), Settings(method="fe", end_time=1e-6))
        sim.run()
        runs.append((sim.fe.x.copy(), sim.n))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]


def test_lattice_particles_take_the_function_at_their_positions():
    """Pure SPH on a lattice: every particle's velocity is the function at its centre."""
    shear = Body(TAYLOR_STEEL, lambda x: np.column_stack([np.zeros(len(x)), -1e5 * x[:, 0]]))
    scene = Scene.from_file(mesh_path("taylor_bar.geo"), COMM, bodies={"bar": shear},
                            boundaries={"axis": "axis"}, walls=(RigidWall(),),
                            parameters={"R": TAYLOR_R0, "L": TAYLOR_L0, "nr": 7, "nz": 47})
    sim = Simulation(scene, Settings(method="sph", end_time=1e-6, lattice={0: (5, 30)}))
    P = sim.particles
    assert P.n == 150 and np.array_equal(P.v[:, 1], -1e5 * P.x[:, 0])


@pytest.mark.parametrize(("velocity", "words"), [
    (lambda x: np.zeros(len(x)), r"shape \(\d+,\)"),
    (lambda x: np.full((len(x), 2), np.nan), "non-finite"),
    (lambda x: 1 / 0, "division by zero")])
def test_a_bad_velocity_function_is_refused_naming_the_body(velocity, words):
    """A function that returns the wrong shape, NaN, or raises is a ValueError naming the
    body, on every rank."""
    with pytest.raises(ValueError, match=rf"body 'body1': .*{words}"):
        ring_scene(velocity)


# -- a fixed time step --------------------------------------------------------------------------
def test_a_fixed_time_step_is_taken_as_given():
    """Settings(dt=...) takes that step every time (the last one cut to end_time)."""
    sim = Simulation(taylor_scene(COMM, 1), Settings(method="fe", end_time=1e-6, dt=2e-8,
                                                     history_interval=1e-8))
    sim.run()
    assert sim.n == 50 and sim.t == pytest.approx(1e-6, rel=1e-12)
    dts = [row["dt"] for row in sim.history]
    assert set(dts[:-1]) == {2e-8} and dts[-1] == pytest.approx(2e-8, rel=1e-9)


def test_a_fixed_time_step_above_the_stable_one_is_an_error():
    """A step above the stable one (Courant number 1) is a ValueError naming the field, the
    stable step and where: here at the first step (the cells' stable step is ~5e-8 s)."""
    sim = Simulation(taylor_scene(COMM, 1), Settings(method="fe", end_time=1e-6, dt=1e-6))
    with pytest.raises(ValueError, match=r"'dt' = 1e-06 s is above the stable time step "
                                         r"[\d.e-]+ s .*cells.* step 0"):
        sim.run()
    with pytest.raises(ValueError, match="'dt'"):
        Settings(dt=-1e-9)
