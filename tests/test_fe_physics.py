"""Physics of the FE solver: wave speed, energy, and the Taylor impact (ALGORITHM.md §7)."""

from __future__ import annotations

import dolfinx.mesh
import numpy as np
import pytest
from conftest import assert_parallel_equals_serial
from mpi4py import MPI

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.cases import TAYLOR_L0, taylor_scene
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.measures import gather_boundary_edges, taylor_measures
from fesph_fenicsx.scene import Body, RigidWall, Scene
from fesph_fenicsx.solver import Settings, Simulation

ELASTIC_STEEL = TAYLOR_STEEL.replace(name="elastic_steel", Y0=1e15)


def strip_scene(comm, length=20e-3, height=1e-3, n=200, v0=1.0):
    """A plane-strain strip moving at -v0 along x onto the wall x = 0; rollers top and
    bottom hold v_y = 0, so the strip is in uniaxial strain."""
    msh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [length, height]],
                                        [n, max(1, round(n * height / length))],
                                        dolfinx.mesh.CellType.triangle,
                                        ghost_mode=dolfinx.mesh.GhostMode.none)
    tdim = msh.topology.dim
    ncells = msh.topology.index_map(tdim).size_local
    ct = _dolfinx.meshtags(msh, tdim, np.arange(ncells), np.ones(ncells))
    facets = dolfinx.mesh.locate_entities_boundary(
        msh, tdim - 1, lambda x: np.isclose(x[1], 0.0) | np.isclose(x[1], height))
    ft = _dolfinx.meshtags(msh, tdim - 1, facets, np.full(facets.size, 2))
    return Scene.from_dolfinx(msh, ct, ft, {1: Body(ELASTIC_STEEL, (-v0, 0.0))},
                              {2: "roller_y"}, mode="plane_strain",
                              walls=(RigidWall((0.0, 0.0), (1.0, 0.0)),))


def front_position(sim, v0):
    """Collective. Distance from the wall where the strip's speed has dropped by v0/2."""
    fe = sim.fe
    o = fe.owned_nodes()
    x, vx = fe.x[o, 0], fe.v[o, 0]
    slowed = x[np.abs(vx) < 0.5 * v0]
    return sim.comm.allreduce(float(slowed.max()) if slowed.size else 0.0, op=MPI.MAX)


def test_elastic_wave_speed():
    """The compression front runs at c_L = √((K + 4G/3)/ρ₀) within 2 %.

    Two front positions at 1.5 µs and 3 µs are differenced, so the start-up offset and the
    front's smearing over a few cells cancel; 1 m/s keeps the EOS linear.
    """
    comm = MPI.COMM_WORLD
    v0 = 1.0
    sim = Simulation(strip_scene(comm, v0=v0), Settings(end_time=3e-6, rest_fraction=None))
    positions = []
    for t_stop in (1.5e-6, 3.0e-6):
        while sim.t < t_stop * (1 - 1e-12):
            sim.step()
        positions.append((sim.t, front_position(sim, v0)))
    (t1, x1), (t2, x2) = positions
    c_measured = (x2 - x1) / (t2 - t1)
    cL = ELASTIC_STEEL.c_longitudinal
    assert abs(c_measured / cL - 1) < 0.02, (c_measured, cL)


def test_elastic_bounce_energy():
    """An elastic bar bouncing off the rigid wall keeps its total energy within 0.5 %."""
    comm = MPI.COMM_WORLD
    scene = taylor_scene(comm, 1, material=ELASTIC_STEEL, v0=50.0)
    sim = Simulation(scene, Settings(end_time=25e-6, rest_fraction=None))
    sim.run()
    # The bar has bounced: its momentum now points away from the wall.
    assert sim.momentum()[1] > 0.5 * abs(sim.history[0]["momentum_y"])
    assert sim.energy_error() < 5e-3


# -- Taylor impact at the paper's resolution ----------------------------------------------
_RUNS: dict = {}


def taylor_fe(comm, resolution=1):
    """Collective. Run (once per communicator size and resolution) the FE Taylor impact."""
    key = (comm.size, resolution)
    if key not in _RUNS:
        sim = Simulation(taylor_scene(comm, resolution), Settings(method="fe"))
        sim.run()
        m = taylor_measures(gather_boundary_edges(sim.fe), 0.0, TAYLOR_L0)
        _RUNS[key] = {**{k: v * 1e3 for k, v in m.items()},
                      "energy_error": sim.energy_error(), "t": sim.t,
                      "ke_fraction": sim.kinetic_energy() / sim.KE0}
    return _RUNS[key]


def test_taylor_fe_paper_resolution():
    """L within 6 % of the paper's 19.8 mm (an independent calculation of this model gives
    ≈ 18.9 mm, so 19.8 is not expected exactly). D and W are tested against bands that span
    the paper's coupled values and the experiment (D 12.0–13.7, W 8.4–8.6 mm) widened by the
    ±10 % by which the independent calculation scatters with mesh and foot measurement
    (D 13.7–15.8, W 8.3–8.8): D in [10.8, 16.0] mm, W in [7.5, 9.5] mm."""
    r = taylor_fe(MPI.COMM_WORLD)
    assert abs(r["L"] / 19.8 - 1) < 0.06, r
    assert 10.8 <= r["D"] <= 16.0, r
    assert 7.5 <= r["W"] <= 9.5, r
    assert r["ke_fraction"] < 0.01  # came to rest
    assert r["energy_error"] < 0.01, r


@pytest.mark.slow
def test_taylor_fe_refinement():
    """D and W measured from the outline change by less than 5 % under one refinement
    (2× in each direction, 2 632 triangles)."""
    comm = MPI.COMM_WORLD
    coarse, fine = taylor_fe(comm, 1), taylor_fe(comm, 2)
    for k in ("L", "D", "W"):
        assert abs(fine[k] / coarse[k] - 1) < 0.05, (k, coarse, fine)


def test_taylor_fe_parallel_equals_serial():
    """Under mpirun the distributed run equals a serial run of the same scene (each rank
    repeats it on COMM_SELF) within 0.5 %; serially this compares a run with itself."""
    assert_parallel_equals_serial(taylor_fe)


def test_erosion_is_booked():
    """Erosion's deletion books what it removes: after cells are deleted on one rank only
    (as happens when only one rank's cells fail), the mass, kinetic and internal energy
    they take are booked, the balance still closes within 1 % (the Taylor run's bound), and
    history rows keep being written on every rank (one collective per booked key, present
    only on the eroding rank, used to hang there)."""
    comm = MPI.COMM_WORLD
    sim = Simulation(taylor_scene(comm, 1), Settings(method="fe", end_time=10e-6,
                                                     rest_fraction=None,
                                                     history_interval=1e-7))
    for _ in range(50):
        sim.step()
    mass0 = comm.allreduce(float(sim.fe.mass[sim.fe.owned_nodes()].sum()))
    cells = np.flatnonzero(sim.fe.active)[:3] if comm.rank == 0 else np.zeros(0, int)
    lost_local = float(sim.fe.node_share[cells].sum())
    sim._erode(cells)  # what _check_cells does with failed cells about to invert
    sim.fe.update_mass()
    rows = len(sim.history)
    sim.run()
    assert len(sim.history) > rows
    lost = comm.allreduce(lost_local)
    mass1 = comm.allreduce(float(sim.fe.mass[sim.fe.owned_nodes()].sum()))
    # Mass: the node shares of the deleted cells, to round-off of the sums.
    assert abs((mass0 - mass1) - lost) < 1e-12 * mass0
    assert abs(comm.allreduce(sim.eroded_mass) - lost) < 1e-12 * mass0
    assert sim.history[-1]["booked_eroded_kinetic"] > 0.0
    assert sim.energy_error() < 1e-2
