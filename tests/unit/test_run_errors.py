"""Bad input to a Simulation and runs that must stop: every refusal names what is wrong,
and a run that goes bad stops with an InstabilityError naming the time, the step and the
point, on every rank alike (collective)."""

from __future__ import annotations

import math

import dolfinx.mesh
import numpy as np
import pytest

from fesph_fenicsx import InstabilityError, _dolfinx
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, Scene
from fesph_fenicsx.solver import Settings, Simulation

from .helpers import COMM, SMALL_LATTICE, fe_rod_plate, sph_taylor

EXTENT = (4e-3, 6e-3)  # m, the rectangle [0, Lx] x [0, Ly] of the small scenes
N_QUADS = (8, 12)  # quads across and along it (each split into two triangles): 0.5 mm cells
DX, DY = EXTENT[0] / N_QUADS[0], EXTENT[1] / N_QUADS[1]
PAST_CONVERSION = 0.6  # plastic strain set on cells that should convert, > 0.5 (§4)


def cells_in_box(fe, lo, hi) -> np.ndarray:
    """Local cells whose centroid lies in the box [lo, hi] (m): a rank-independent choice."""
    c = fe.centroid()
    return np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)


# -- the coupled method ---------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0.0, -0.5, math.nan], ids=["zero", "negative", "nan"])
def test_conversion_strain_must_be_positive(value):
    """A conversion strain that is not a positive number is refused by name."""
    with pytest.raises(ValueError, match="'conversion_strain'"):
        TAYLOR_STEEL.replace(conversion_strain=value)


def test_coupled_needs_a_convertible_material(make_scene):
    """Method coupled with no material that can convert is refused at construction."""
    scene = make_scene("plane_strain",
                       material=TAYLOR_STEEL.replace(conversion_strain=math.inf))
    with pytest.raises(ValueError, match="conversion_strain = inf"):
        Simulation(scene, Settings(method="coupled"))
    Simulation(scene, Settings(method="fe"))  # fine for the other methods


def test_conversion_negative_node_mass_stops_the_run(make_scene):
    """A conversion that leaves a node with negative mass stops the run at the next step
    with the node named. Negative mass cannot come from valid cell shares, so the fault is
    injected (one active neighbour's node shares made negative)."""
    sim = Simulation(make_scene("plane_strain", n=N_QUADS, extent=EXTENT),
                     Settings(method="coupled", convert_anywhere=True))
    fe = sim.fe
    fe.state.eps_p[cells_in_box(fe, (0.0, 0.0), (DX, DY))] = PAST_CONVERSION
    fe.node_share[cells_in_box(fe, (DX, 0.0), (2.0 * DX, DY))] *= -10.0
    sim.step()  # the conversion
    assert sim.particles.n == 2 and sim.conversions == 1
    with pytest.raises(InstabilityError, match=r"step 1: .*conversion left node \d+ with "
                                               r"negative mass"):
        sim.step()


# -- the pure-SPH lattice --------------------------------------------------------------------------


def triangle_scene(comm):
    """Collective. A 4 mm square cut along its diagonal into two bodies: body 0 (tag 1) is
    the triangle below y = x, so its bounding box is twice its area."""
    msh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [4e-3, 4e-3]], [8, 8],
                                        dolfinx.mesh.CellType.triangle,
                                        ghost_mode=dolfinx.mesh.GhostMode.none)
    tdim = msh.topology.dim
    n_cells = msh.topology.index_map(tdim).size_local
    xc = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_cells]].mean(axis=1)
    tags = np.where(xc[:, 1] < xc[:, 0], 1, 2)
    ct = _dolfinx.meshtags(msh, tdim, np.arange(n_cells), tags)
    return Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL), 2: Body(TAYLOR_STEEL)},
                              mode="plane_strain")


@pytest.mark.parametrize(("scene", "lattice", "words"), [
    ("taylor", {0: (0, 5)}, ("lattice", "(0, 5)")),
    ("taylor", {3: (10, 63)}, ("lattice", "body 3")),
    ("taylor", {0: (1, 63)}, ("lattice", "(1, 63)", "body 0")),  # below 2 per direction
    ("triangle", {0: (3, 3), 1: (8, 8)}, ("lattice", "3 x 3", "body 0")),  # does not fit
])
def test_bad_lattice(scene, lattice, words):
    """A lattice with no particles along a side, for a body that does not exist, or that
    covers the body's area badly (one point for a triangle: the box is twice the body)."""
    sc = taylor_scene(COMM, 1) if scene == "taylor" else triangle_scene(COMM)
    with pytest.raises(ValueError) as info:
        Simulation(sc, Settings(method="sph", lattice=lattice))
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_lattice_particles_of_a_body():
    """A lattice over the bar: 10 × 63 points all inside, each with its ring mass (the
    body's mass in all), the body's velocity and h₀ = h_factor √(ΔrΔz)."""
    sim = sph_taylor()
    P = sim.particles
    assert P.n == 630
    dr, dz = 3.8e-3 / 10, 25.4e-3 / 63
    np.testing.assert_allclose(P.h0, sim.settings.h_factor * math.sqrt(dr * dz), rtol=1e-12)
    np.testing.assert_allclose(P.v, np.broadcast_to([0.0, -221.0], (630, 2)))
    # lattice rings of 2πr Δr Δz ρ₀ sum to the bar's mass π R² L ρ₀ exactly (midpoints)
    assert P.m.sum() == pytest.approx(math.pi * 3.8e-3**2 * 25.4e-3 * TAYLOR_STEEL.rho0,
                                      rel=1e-10)


@pytest.mark.parametrize("h_factor", [0.0, -1.5, math.nan])
def test_bad_h_factor(h_factor):
    """An h_factor (h0 / cell size) that is not a positive number is refused by name."""
    with pytest.raises(ValueError, match="field 'h_factor'"):
        Settings(method="sph", h_factor=h_factor)


# -- runs that go bad ------------------------------------------------------------------------------


@pytest.mark.parametrize("rho", [-1.0, 0.0, math.nan])
def test_bad_particle_density_stops_run(rho):
    """A particle whose density is not positive and finite stops the run with an
    InstabilityError that names the time, the step, the particle and its position."""
    sim = sph_taylor(lattice=SMALL_LATTICE)
    sim.step()
    P = sim.particles
    P.rho[3] = rho
    where = f"x = {P.x[3]} m"
    with pytest.raises(InstabilityError) as info:
        sim.step()
    msg = str(info.value)
    for w in (f"t = {sim.t:.6e} s", f"step {sim.n}", "particle 3", where):
        assert w in msg, (w, msg)


def test_non_finite_particle_velocity_stops_run_with_time_and_step():
    """A particle acceleration gone non-finite stops the run with an InstabilityError that
    names the time, the step and the particle, never a crash."""
    sim = sph_taylor(lattice=SMALL_LATTICE)
    sim.step()
    sim.particle_stage.a[5] = np.nan
    with pytest.raises(InstabilityError) as info:
        for _ in range(2):
            sim.step()
    msg = str(info.value)
    assert "step" in msg and "t = " in msg and "particle 5" in msg, msg


def test_non_finite_force_stops_the_run():
    """A non-finite nodal force stops the next step, naming the node."""
    sim = fe_rod_plate()
    sim.step()
    if COMM.rank == 0:
        sim.fe_stage.f[0, 1] = np.inf
    with pytest.raises(InstabilityError, match=r"step 1: non-finite internal force at node"):
        sim.step()


def test_an_error_reported_on_one_rank_stops_every_rank():
    """model.report on one rank stops the next step on every rank, with that rank's
    message (gathered)."""
    sim = fe_rod_plate()
    sim.step()
    if COMM.rank == COMM.size - 1:
        sim.model.report("something went wrong on the last rank")
    with pytest.raises(InstabilityError,
                       match=r"t = .* s, step 1: something went wrong on the last rank"):
        sim.step()


def test_a_collapsing_time_step_stops_the_run():
    """A time step below dt_min_fraction of the first stops the run (a blow-up that stays
    finite), naming the setting."""
    sim = Simulation(taylor_scene(COMM, 1), Settings(method="fe", dt_min_fraction=0.999,
                                                     rest_fraction=None))
    with pytest.raises(InstabilityError, match="dt_min_fraction"):
        for _ in range(200):
            sim.step()
