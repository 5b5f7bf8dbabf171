"""Coulomb friction on a rigid wall: a block sliding on it under a body force stops where a
rigid block would, and the heat of sliding is booked.

A steel block (4 × 2 mm, plane strain) rests on the wall y = 0 (friction coefficient μ) under
a uniform body acceleration g = 10⁶ m/s² (a centrifuge's: it lets the block stop within
20 µs, a thousand steps) and starts sliding at v₀ = 5 m/s. A rigid block decelerates at
μg and stops after v₀²/(2μg) = 50 µm. The elastic block's normal load oscillates about Mg
(gravity is switched on at t = 0) and its shear waves stir its base by τ/(ρ c_s) ≈ 0.16 m/s,
far less than its sliding speed, so it slides as a whole until it stops: the stopping
distance of its centre of mass matches the rigid block's within 2 % (the issue's
tolerance; what is left is the vertical oscillation's effect on the normal impulse over
the few periods before the stop).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rectangle_mesh, rectangle_tags
from mpi4py import MPI

from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene, gmsh_session
from fesph_fenicsx.solver import Settings, Simulation

COMM = MPI.COMM_WORLD
BLOCK = (4e-3, 2e-3)  # m
QUADS = (16, 8)  # 0.25 mm cells
MU = 0.25
G = 1.0e6  # m/s²
V0 = 5.0  # m/s
T_STOP = V0 / (MU * G)  # 20 µs
STOP = V0**2 / (2 * MU * G)  # 50 µm


def block_run(method: str) -> Simulation:
    msh = rectangle_mesh(COMM, QUADS, BLOCK)
    ct, _ = rectangle_tags(msh)
    wall = RigidWall((0.0, 0.0), (0.0, 1.0), friction=MU)
    scene = Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL, (V0, 0.0))},
                               mode="plane_strain", walls=(wall,))
    lattice = {0: QUADS} if method == "sph" else None
    sim = Simulation(scene, Settings(method=method, end_time=1.5 * T_STOP, rest_fraction=None,
                                     gravity=(0.0, -G), lattice=lattice,
                                     history_interval=T_STOP / 40))
    sim.run()
    return sim


@pytest.fixture(scope="module", params=["fe", "sph"])
def sliding(request):
    return block_run(request.param)


def centre_x(sim: Simulation) -> float:
    """Collective. The x of the bodies' centre of mass, m."""
    fe, P = sim.fe, sim.particles
    own = slice(0, fe.n_owned_nodes)
    mass = fe.masses[0][own]
    local = np.array([float(mass @ fe.x[own, 0]), float(mass.sum())])
    total = COMM.allreduce(local)
    if P.n:
        total = total + np.array([float(P.m @ P.x[:, 0]), float(P.m.sum())])
    return total[0] / total[1]


def test_the_block_stops_where_a_rigid_block_would(sliding):
    """Its centre of mass slides v₀²/(2μg) within 2 % and then stays (it sticks)."""
    moved = centre_x(sliding) - BLOCK[0] / 2  # (it starts centred)
    assert moved == pytest.approx(STOP, rel=0.02), (moved, STOP)
    assert abs(sliding.momentum()[0]) < 0.02 * sliding.history[0]["momentum_x"]


def test_it_decelerates_at_mu_g(sliding):
    """The x momentum falls at μ g M while the block slides (a straight-line fit over its
    first 3/4, within 2 %)."""
    rows = [r for r in sliding.history if r["time"] < 0.75 * T_STOP]
    t = np.array([r["time"] for r in rows])
    px = np.array([r["momentum_x"] for r in rows])
    mass = px[0] / V0
    slope = np.polyfit(t, px, 1)[0]
    assert -slope / mass == pytest.approx(MU * G, rel=0.02)


def test_the_heat_of_sliding_is_booked(sliding):
    """Friction takes the block's kinetic energy (what the elastic vibration keeps aside,
    within 3 %); gravity's work is booked too and the balance closes within 1 %."""
    booked = sliding.booked_totals()
    friction = booked["friction"] + booked["particle_friction"]
    ke0 = sliding.history[0]["kinetic"]
    assert friction == pytest.approx(ke0, rel=0.03), (friction, ke0)
    assert friction > 0
    assert booked["gravity"] + booked["particle_gravity"] != 0.0
    assert sliding.energy_error() < 0.01


def test_a_frictionless_wall_lets_it_slide():
    """μ = 0: the same block keeps its speed (the wall only pushes)."""
    msh = rectangle_mesh(COMM, (8, 4), BLOCK)
    ct, _ = rectangle_tags(msh)
    scene = Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL, (V0, 0.0))},
                               mode="plane_strain", walls=(RigidWall((0.0, 0.0), (0.0, 1.0)),))
    sim = Simulation(scene, Settings(method="fe", end_time=0.5 * T_STOP, rest_fraction=None,
                                     gravity=(0.0, -G)))
    p0 = sim.momentum()[0]
    sim.run()
    assert sim.momentum()[0] == pytest.approx(p0, rel=1e-9)
    assert sim.booked_totals()["friction"] == 0.0


def test_friction_and_gravity_are_checked():
    with pytest.raises(ValueError, match="'friction'"):
        RigidWall((0.0, 0.0), (0.0, 1.0), friction=-0.1)
    with pytest.raises(ValueError, match="'gravity'"):
        Settings(gravity=(0.0, float("nan")))
    with pytest.raises(ValueError, match="'gravity'"):
        Settings(gravity=9.81)
    msh = rectangle_mesh(COMM, (2, 2), BLOCK)
    ct, _ = rectangle_tags(msh)
    scene = Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL)})  # axisymmetric
    with pytest.raises(ValueError, match="radial"):
        Simulation(scene, Settings(gravity=(9.81, 0.0)))


# -- between bodies: the block on an FE plate -----------------------------------------------------
def block_on_plate(mu: float, end_time: float) -> Simulation:
    """The same block sliding on a steel plate (8 × 1 mm, its base held), through the slide
    line between the two meshes with friction coefficient ``mu``."""
    with gmsh_session(COMM) as gmsh:
        model = None
        if COMM.rank == 0:
            occ = gmsh.model.occ
            plate = occ.addRectangle(-2e-3, -1e-3, 0, 8e-3, 1e-3)
            block = occ.addRectangle(0.0, 0.0, 0, *BLOCK)  # its own nodes: not fragmented
            occ.synchronize()
            for dim, tags, name in ((2, [block], "block"), (2, [plate], "plate")):
                gmsh.model.setPhysicalName(dim, gmsh.model.addPhysicalGroup(dim, tags), name)
            base = [t for _, t in gmsh.model.getEntitiesInBoundingBox(
                -3e-3, -1.1e-3, -1, 7e-3, -0.9e-3, 1, dim=1)]
            gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, base), "base")
            gmsh.option.setNumber("Mesh.MeshSizeMax", 0.25e-3)
            model = gmsh.model
        scene = Scene.from_gmsh(model, COMM, bodies={"block": Body(TAYLOR_STEEL, (V0, 0.0)),
                                                     "plate": Body(TAYLOR_STEEL)},
                                boundaries={"base": "fixed"}, mode="plane_strain")
    settings = Settings(method="fe", end_time=end_time, rest_fraction=None, gravity=(0.0, -G),
                        friction={("block", "plate"): mu}, history_interval=T_STOP / 40)
    sim = Simulation(scene, settings)
    sim.run()
    return sim


def block_centre_x(sim: Simulation) -> float:
    """Collective. The x of the block's centre of mass, m."""
    fe = sim.fe
    own = np.arange(fe.n_owned_nodes)
    block = fe.body_tags.index(min(fe.scene.bodies,
                                   key=lambda t: fe.scene.body_names[t] != "block"))
    nodes = np.intersect1d(np.unique(fe.cells[fe.body == block]), own)
    mass = fe.masses[0][nodes]
    total = COMM.allreduce(np.array([float(mass @ fe.x[nodes, 0]), float(mass.sum())]))
    return total[0] / total[1]


def test_a_block_on_a_plate_stops_as_on_a_wall():
    """Friction on the slide line between two FE bodies: the block stops after v₀²/(2μg)
    within 2 % (the plate, held at its base, hardly moves), the sliding heat is booked with
    the slide lines (``body_contact``) and the balance closes within 1 %."""
    sim = block_on_plate(MU, 1.5 * T_STOP)
    moved = block_centre_x(sim) - BLOCK[0] / 2
    assert moved == pytest.approx(STOP, rel=0.02), (moved, STOP)
    ke0 = sim.history[0]["kinetic"]
    assert sim.booked_totals()["body_contact"] == pytest.approx(ke0, rel=0.05)
    assert sim.energy_error() < 0.01


def test_friction_names_bodies_of_the_scene():
    with pytest.raises(ValueError, match="'blok', not a body"):
        msh = rectangle_mesh(COMM, (2, 2), BLOCK)
        ct, _ = rectangle_tags(msh)
        scene = Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL)}, mode="plane_strain")
        Simulation(scene, Settings(friction={("blok", "body1"): 0.2}))
    with pytest.raises(ValueError, match="'friction'"):
        Settings(friction={("a", "b"): -1.0})


# -- the slide line's Coulomb impulse (contact.slide_line, shared by every slide line) -----------
@pytest.mark.parametrize("slip, sticks", [(6.0, False), (0.5, True)])
def test_slide_line_friction_is_coulomb_and_conserves_momentum(slip, sticks):
    """A point approaching a segment of two movable nodes with a tangential slip: the normal
    result is the frictionless one; the tangential impulse is μ times the normal one
    (sliding) or what stops the slip (sticking), shared with eq. (3)'s weights, so the
    momentum of the three points is kept; the pair's energy is the kinetic energy lost."""
    from fesph_fenicsx.contact.slide_line import slide_line_apply

    xm = np.array([[0.0, 0.0], [1e-3, 0.0]])
    seg = np.array([[1, 0]])  # node 1 → 0: the outward normal is +y
    mm = np.array([2.0, 3.0])
    xs = np.array([[0.3e-3, -1e-7]])  # 0.1 µm into the master, ξ = 0.7 from node 1
    ms = np.array([1.5])
    vs0 = np.array([[slip, -4.0]])
    vm0 = np.array([[0.0, 1.0], [0.0, 0.5]])
    out = {}
    for mu in (0.0, MU):
        vs, vm = vs0.copy(), vm0.copy()
        e, _ = slide_line_apply(xs.copy(), vs, ms, xm.copy(), vm, mm, [0], seg, [0], dt=1e-9,
                                friction=mu)
        out[mu] = (vs, vm, float(e[0]))
    (vs_f, _, e_f), (vs_c, vm_c, e_c) = out[0.0], out[MU]

    def momentum(vs, vm):
        return ms @ vs + mm @ vm

    def kinetic(vs, vm):
        return 0.5 * (ms @ (vs ** 2).sum(1) + mm @ (vm ** 2).sum(1))

    np.testing.assert_allclose(momentum(vs_c, vm_c), momentum(vs0, vm0), rtol=0, atol=1e-14)
    np.testing.assert_allclose(vs_c[:, 1], vs_f[:, 1], rtol=1e-14)  # normal: frictionless
    J = ms[0] * (vs_f[0, 1] - vs0[0, 1])  # the normal impulse on the slave, N s
    Jt = ms[0] * (vs_c[0, 0] - vs0[0, 0])  # the tangential one
    v_seg = 0.7 * vm_c[0, 0] + 0.3 * vm_c[1, 0]  # the segment's under the slave
    if sticks:
        assert vs_c[0, 0] == pytest.approx(v_seg, abs=1e-12) and abs(Jt) < MU * J
    else:
        assert -Jt == pytest.approx(MU * J, rel=1e-12) and vs_c[0, 0] > v_seg
    assert e_c == pytest.approx(kinetic(vs0, vm0) - kinetic(vs_c, vm_c), rel=1e-10)
    assert e_c > e_f


def test_particles_slide_on_fe_surfaces_with_friction():
    """The coupled rod on the plate (1 mm cells, 150 steps, particles on the crater's FE
    surface) with μ = 0.3 between rod and target:
    the slide lines take more energy out than without friction and the balance closes within
    2 % (the z momentum is not a check here: the particles' axisymmetric forces do not keep
    it, issue 17; the kernel test above shows the friction impulses keep it)."""
    from fesph_fenicsx.cases import rod_target_scene

    booked = {}
    for mu in (0.0, 0.3):
        sim = Simulation(rod_target_scene(COMM, "plate", cell_size=1e-3),
                         Settings(method="coupled", end_time=1.0, rest_fraction=None,
                                  friction={("rod", "target"): mu}))
        for _ in range(150):
            sim.step()
        assert sim.particles.n > 50
        assert sim.energy_error() < 0.02
        b = sim.booked_totals()
        booked[mu] = b["slide_line"] + b["body_contact"]
    assert booked[0.3] > booked[0.0] > 0.0
