"""Output of a short coupled run: written serially and under mpirun, read back (issue 5)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial import cKDTree

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.output import FE_FIELDS, PARTICLE_FIELDS, ParaViewWriter

COMM = MPI.COMM_WORLD
# Written values are float64 copies of the in-memory arrays: equal to round-off.
RTOL = 1e-12


@pytest.fixture
def shared_dir(tmp_path) -> Path:
    return Path(COMM.bcast(str(tmp_path), root=0))


def dataset(xdmf: Path, item) -> np.ndarray:
    fname, name = item.text.strip().split(":")
    with h5py.File(xdmf.parent / fname, "r") as h5:
        return h5[name][()]


def last_grid(path: Path):
    grids = ET.parse(path).getroot().findall("Domain/Grid")
    assert len(grids) == 1 and grids[0].get("CollectionType") == "Temporal"
    return grids[0].findall("Grid")


def test_coupled_output_reads_back(shared_dir):
    """A coupled Taylor run to 6 µs (a few cells converted) writes the FE mesh and the
    particles twice; the last step read back has the run's numbers of active cells and
    particles, and its fields equal the in-memory values. Under mpirun the particles,
    replicated on every rank, appear once."""
    sim = Simulation(taylor_scene(COMM, 1), Settings(method="coupled", end_time=6e-6,
                                                     rest_fraction=None))
    with ParaViewWriter(COMM, shared_dir, sim.fe, sim.output_particles()) as writer:
        writer.write(0.0)
        sim.run()
        writer.particles = sim.output_particles()
        writer.write(sim.t)
    fe, P = sim.fe, sim.particles
    assert P.n > 0, "the run converted no cell: the test would not test particles"
    n_active = COMM.allreduce(int((fe.active & ~fe.failed).sum()))
    cen = np.concatenate(COMM.allgather(fe.x[fe.cells].mean(axis=1)))
    act = np.concatenate(COMM.allgather(fe.active & ~fe.failed))
    eps = np.concatenate(COMM.allgather(fe.state.eps_p))
    if COMM.rank != 0:
        return
    fe_step = last_grid(shared_dir / "fe.xdmf")[-1]
    x = dataset(shared_dir / "fe.xdmf", fe_step.find("Geometry/DataItem"))
    cells = dataset(shared_dir / "fe.xdmf", fe_step.find("Topology/DataItem"))
    att = {a.get("Name"): dataset(shared_dir / "fe.xdmf", a.find("DataItem"))
           for a in fe_step.findall("Attribute")}
    assert set(att) == set(FE_FIELDS)
    assert cells.shape[0] == cen.shape[0]  # every cell written, `active` to threshold on
    assert int(att["active"].sum()) == n_active
    dist, order = cKDTree(cen).query(x[cells, :2].mean(axis=1))
    assert dist.max() < 1e-9  # m: the written mesh is the moved one
    np.testing.assert_array_equal(att["active"].ravel().astype(bool), act[order])
    np.testing.assert_allclose(att["plastic_strain"].ravel(), eps[order], rtol=RTOL)

    p_step = last_grid(shared_dir / "particles.xdmf")[-1]
    assert int(p_step.find("Topology").get("NumberOfElements")) == P.n
    xp = dataset(shared_dir / "particles.xdmf", p_step.find("Geometry/DataItem"))
    np.testing.assert_allclose(xp, P.x, rtol=RTOL)
    patt = {a.get("Name"): dataset(shared_dir / "particles.xdmf", a.find("DataItem"))
            for a in p_step.findall("Attribute")}
    assert set(patt) == set(PARTICLE_FIELDS)
    np.testing.assert_allclose(patt["h"].ravel(), P.h, rtol=RTOL)
    np.testing.assert_allclose(patt["density"].ravel(), P.rho, rtol=RTOL)


def test_coupled_figure_has_fe_and_particles(shared_dir):
    """The deformation figure of a short coupled run shows FE cells and particles, the
    particles below the FE cells (they come from the cells at the wall)."""
    import matplotlib.image

    from fesph_fenicsx.output import FE_COLORS, PARTICLE_COLORS, save_deformation_png

    sim = Simulation(taylor_scene(COMM, 1), Settings(method="coupled", end_time=6e-6,
                                                     rest_fraction=None))
    sim.run()
    path = shared_dir / "coupled.png"
    save_deformation_png(path, sim.fe, sim.output_particles(), "coupled")
    if COMM.rank != 0:
        return
    img = matplotlib.image.imread(path)[:, :, :3]

    def rows_with(color: str) -> np.ndarray:
        rgb = np.array([int(color[k:k + 2], 16) / 255 for k in (1, 3, 5)])
        return np.flatnonzero((np.abs(img - rgb).max(axis=2) < 0.02).any(axis=1))

    fe_rows, p_rows = rows_with(FE_COLORS[0]), rows_with(PARTICLE_COLORS[0])
    assert fe_rows.size > 50 and p_rows.size > 0
    # Image rows grow downwards: the particles' lowest row is below most of the bar.
    assert p_rows.max() > np.median(fe_rows)
