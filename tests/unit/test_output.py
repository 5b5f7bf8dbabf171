"""Tests of fesph_fenicsx.output: ParaView series, figures, history CSV, progress, checks,
and the output of a short coupled run read back.

Collective set-up runs on every rank; files go to rank 0's tmp_path (broadcast) and are read
back and checked on rank 0 only, after the last collective call of each test, so a failed
assertion on rank 0 cannot leave another rank waiting.
"""

from __future__ import annotations

import csv
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import dolfinx.mesh
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.image import imread
from mpi4py import MPI
from scipy.spatial import cKDTree

from fesph_fenicsx import _dolfinx, output
from fesph_fenicsx.fe import FESolid
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, Scene
from fesph_fenicsx.sph import ParticleSet

COMM = MPI.COMM_WORLD
# Written values are float64 copies of the in-memory ones (stored bit for bit); the
# only arithmetic is the cell mean of 3 node velocities and sqrt(3/2 s:s), done in a possibly
# different order: a few ulps of the value.
RTOL = 16 * np.finfo(np.float64).eps
# PNG colours are 8-bit; a pixel inside a filled area has its exact face colour up to the 1/255
# rounding of the quantisation.
COLOR_TOL = 2.5 / 255
R, Z = 0.010, 0.020  # m, mesh size (r, z)
T = (0.0, 2.0e-6)  # s, output times


@pytest.fixture
def shared_dir(tmp_path) -> Path:
    """Rank 0's tmp_path on every rank."""
    return Path(COMM.bcast(str(tmp_path), root=0))


def make_fe(mode: str = "axisymmetric") -> FESolid:
    msh = dolfinx.mesh.create_rectangle(COMM, [np.array([0.0, 0.0]), np.array([R, Z])], [4, 8],
                                        dolfinx.mesh.CellType.triangle,
                                        ghost_mode=dolfinx.mesh.GhostMode.none)
    n_local = msh.topology.index_map(2).size_local
    centroid = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_local]].mean(axis=1)
    tags = np.where(centroid[:, 1] > 0.5 * Z, 1, 2)  # 1: projectile (top), 2: target
    ct = _dolfinx.meshtags(msh, 2, np.arange(n_local), tags)
    scene = Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL, (0.0, -200.0)),
                                               2: Body(TAYLOR_STEEL)}, mode=mode)
    return FESolid(scene, [TAYLOR_STEEL])


def set_state(fe: FESolid, k: int) -> None:
    """A moved, random state; node values are functions of position so ranks agree."""
    x0 = fe.x
    fe.x = x0 + 1e-4 * np.column_stack([np.sin(300 * x0[:, 1]), np.cos(200 * x0[:, 0])])
    fe.v = np.column_stack([np.sin(100 * fe.x[:, 1]), 50 + 10 * fe.x[:, 0]]) * (k + 1)
    rng = np.random.default_rng(10 * COMM.rank + k)
    n = fe.n_cells
    st = fe.state
    st.p[:] = rng.normal(0, 1e9, n)
    s = rng.normal(0, 1e8, (n, 3, 3))
    s = 0.5 * (s + s.transpose(0, 2, 1))
    s -= np.trace(s, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3
    st.sdev[:] = s
    st.eps_p[:] = rng.uniform(0, 1, n)
    st.rho[:] = 7850 * rng.uniform(0.9, 1.1, n)
    fe.active[:] = rng.uniform(size=n) > 0.2
    fe.failed[:] = rng.uniform(size=n) > 0.8


def make_particles(k: int) -> ParticleSet:
    """2 + rank particles right of the mesh, alternating bodies, h = 1.5 mm."""
    n = 2 + COMM.rank
    rng = np.random.default_rng(100 + 10 * COMM.rank + k)
    ps = ParticleSet()
    x = np.column_stack([np.full(n, R + 0.004 + 0.003 * COMM.rank),
                         0.002 + 0.004 * np.arange(n)])
    ps.append(m=rng.uniform(1e-4, 2e-4, n), rho=rng.uniform(7000, 8000, n), rho0=7850.0,
              x=x, v=rng.normal(0, 100, (n, 2)), h=1.5e-3, h0=1.5e-3,
              body=np.arange(n) % 2, p=rng.normal(0, 1e9, n), eps_p=rng.uniform(0, 1, n),
              sdev=rng.normal(0, 1e8, (n, 3, 3)))
    return ps


def gather(arr: np.ndarray) -> np.ndarray:
    return np.concatenate(COMM.allgather(np.asarray(arr)))


def expected_fe(fe: FESolid) -> dict[str, np.ndarray]:
    """Every rank's cell and (owned) node values in rank order, computed independently of
    output.py."""
    s = fe.state.sdev
    vm = np.sqrt(1.5 * (s**2).sum(axis=(1, 2)))
    o = slice(0, fe.n_owned_nodes)
    x0 = np.asarray(fe.scene.x0)[fe.geo_of_node, :2]
    return {"centroid": gather(fe.x[fe.cells].mean(axis=1)), "node": gather(fe.x[o]),
            "velocity": gather(fe.v[o]), "displacement": gather((fe.x - x0)[o]),
            "pressure": gather(fe.state.p),
            "von_mises": gather(vm), "plastic_strain": gather(fe.state.eps_p),
            "density": gather(fe.state.rho), "body": gather(fe.body),
            "active": gather(fe.active & ~fe.failed)}


def expected_particles(ps: ParticleSet) -> dict[str, np.ndarray]:
    s = ps.sdev
    return {"geometry": gather(ps.x), "velocity": gather(ps.v), "pressure": gather(ps.p),
            "von_mises": gather(np.sqrt(1.5 * (s**2).sum(axis=(1, 2)))),
            "plastic_strain": gather(ps.eps_p), "density": gather(ps.rho),
            "body": gather(ps.body), "h": gather(ps.h), "active": gather(np.ones(len(ps))),
            "rank": gather(np.full(len(ps), COMM.rank))}


def data_item(xdmf: Path, item: ET.Element) -> np.ndarray:
    """The array of an XDMF Binary DataItem, read from its file at its Seek offset (the
    test's own reader, not output.read_series)."""
    assert item.get("Format") == "Binary" and item.get("Endian") == "Little"
    kind = {"Float": "f", "Int": "i"}[item.get("NumberType")]
    dtype = np.dtype(f"<{kind}{item.get('Precision')}")
    shape = [int(d) for d in item.get("Dimensions").split()]
    raw = (xdmf.parent / item.text.strip()).read_bytes()
    offset = int(item.get("Seek"))
    return np.frombuffer(raw, dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)


@pytest.mark.parametrize("particles", ["some", "none", "empty"])
def test_paraview_series(shared_dir, particles):
    """Two output times of a moved FE solid with random state; particles: a few per rank,
    None, or empty sets (no particle files). The XDMF has one temporal collection per file
    set, the mesh moves, every field reads back equal to the values in memory (cells matched
    by centroid), the package's reader gives every frame on its own points, and the particles of
    all ranks appear once."""
    fe = make_fe()
    with_particles = particles == "some"
    expected, expected_p = [], []
    with output.ParaViewWriter(COMM, shared_dir, fe) as writer:
        for k, t in enumerate(T):
            set_state(fe, k)
            if with_particles:
                writer.particles = make_particles(k)
                expected_p.append(expected_particles(writer.particles))
            elif particles == "empty":
                writer.particles = ParticleSet()
            writer.write(t)
            expected.append(expected_fe(fe))
    if COMM.rank != 0:
        return
    # FE: one temporal collection of uniform grids, mesh moving, all fields per grid.
    path = shared_dir / "fe.xdmf"
    grids = ET.parse(path).getroot().findall("Domain/Grid")
    assert len(grids) == 1 and grids[0].get("CollectionType") == "Temporal"
    steps = grids[0].findall("Grid")
    assert [float(g.find("Time").get("Value")) for g in steps] == list(T)
    for step, exp in zip(steps, expected):
        x = data_item(path, step.find("Geometry/DataItem"))
        cells = data_item(path, step.find("Topology/DataItem"))
        assert cells.shape == (len(exp["pressure"]), 3)
        # Match written cells to in-memory cells by centroid (no assumption on the order).
        dist, order = cKDTree(exp["centroid"]).query(x[cells, :2].mean(axis=1))
        assert dist.max() < 1e-12 * R and len(set(order.tolist())) == len(order)
        att = {a.get("Name"): data_item(path, a.find("DataItem"))
               for a in step.findall("Attribute")}
        assert set(att) == set(output.FE_FIELDS)
        centers = {a.get("Name"): a.get("Center") for a in step.findall("Attribute")}
        assert {k for k, c in centers.items() if c == "Node"} == set(output.NODE_FIELDS)
        # Node fields: match written points to the owned nodes by position.
        dist, nodes = cKDTree(exp["node"]).query(x[:, :2])
        assert dist.max() < 1e-12 * R and sorted(set(nodes.tolist())) == list(
            range(len(exp["node"])))
        for name in output.NODE_FIELDS:
            np.testing.assert_allclose(att[name][:, :2], exp[name][nodes], rtol=RTOL,
                                       atol=RTOL * np.abs(exp[name]).max(), err_msg=name)
            np.testing.assert_array_equal(att[name][:, 2], 0.0)
        for name in ("pressure", "von_mises", "plastic_strain", "density", "body", "active"):
            np.testing.assert_allclose(att[name].ravel(), exp[name][order], rtol=RTOL,
                                       err_msg=name)
    # The package's reader: every frame on its own points.
    frames = output.read_series(path)
    assert [f["time"] for f in frames] == list(T)
    for frame, step in zip(frames, steps):
        np.testing.assert_array_equal(frame["points"],
                                      data_item(path, step.find("Geometry/DataItem"))[:, :2])
        assert frame["cells"].shape == (len(expected[0]["pressure"]), 3)
        assert set(frame["fields"]) == set(output.FE_FIELDS)
    assert not np.array_equal(frames[0]["points"], frames[1]["points"])  # the mesh moved

    # Particles: one file set, Polyvertex grids, all ranks' particles.
    ppath = shared_dir / "particles.xdmf"
    assert ppath.exists() == with_particles  # (heavy data: one file per frame, both series)
    assert len(list((shared_dir / "frames").glob("*.bin"))) == len(T)
    if not with_particles:
        return
    grids = ET.parse(ppath).getroot().findall("Domain/Grid")
    assert len(grids) == 1 and grids[0].get("CollectionType") == "Temporal"
    steps = grids[0].findall("Grid")
    assert [float(g.find("Time").get("Value")) for g in steps] == list(T)
    for step, exp in zip(steps, expected_p):
        n = len(exp["h"])
        assert step.find("Topology").get("TopologyType") == "Polyvertex"
        assert int(step.find("Topology").get("NumberOfElements")) == n
        np.testing.assert_array_equal(data_item(ppath, step.find("Geometry/DataItem")),
                                      exp["geometry"])
        att = {a.get("Name"): data_item(ppath, a.find("DataItem"))
               for a in step.findall("Attribute")}
        assert set(att) == set(output.PARTICLE_FIELDS)
        np.testing.assert_array_equal(att["velocity"][:, :2], exp["velocity"])
        for name in ("pressure", "von_mises", "plastic_strain", "density", "body", "h",
                     "active", "rank"):
            np.testing.assert_allclose(att[name], exp[name], rtol=RTOL, err_msg=name)
        assert len(set(zip(att["rank"].tolist(), att["id"].tolist()))) == n
    frames = output.read_series(ppath)
    assert [f["time"] for f in frames] == list(T)
    for frame, exp in zip(frames, expected_p):
        assert frame["cells"] is None
        np.testing.assert_array_equal(frame["points"], exp["geometry"])
        np.testing.assert_array_equal(frame["fields"]["h"], exp["h"])


def test_fe_series_lists_the_mesh_in_input_order(shared_dir):
    """fe.xdmf lists the nodes and cells in the order of the mesh given to DOLFINx (the
    same on any number of ranks): frame 0's points and cells equal every rank's owned nodes
    and cells sorted by their input index, exactly, and its velocity matches its points."""
    fe = make_fe()
    set_state(fe, 0)
    with output.ParaViewWriter(COMM, shared_dir, fe) as writer:
        writer.write(0.0)
    o = slice(0, fe.n_owned_nodes)
    node_index, node_x = gather(fe.input_node[o]), gather(fe.x[o])
    cell_index, cell_nodes = gather(fe.input_cell), gather(fe.input_node[fe.cells])
    if COMM.rank != 0:
        return
    frame = output.read_series(shared_dir / "fe.xdmf")[0]
    assert sorted(node_index.tolist()) == list(range(len(node_index)))  # (input: 0..n-1)
    np.testing.assert_array_equal(frame["points"], node_x[np.argsort(node_index)])
    np.testing.assert_array_equal(frame["cells"], cell_nodes[np.argsort(cell_index)])
    p = frame["points"]
    np.testing.assert_array_equal(frame["fields"]["velocity"][:, 1], 50 + 10 * p[:, 0])


def test_the_series_is_whole_after_every_frame(shared_dir):
    """fe.xdmf grows by appending a grid per frame and parses after each one (a run that
    stops anywhere leaves a series that reads back); a frame writes the same bytes to it
    whatever frames came before."""
    fe = make_fe()
    sizes = []
    with output.ParaViewWriter(COMM, shared_dir, fe) as writer:
        for k in range(4):
            writer.write(k * 1e-6)
            if COMM.rank == 0:
                grids = ET.parse(shared_dir / "fe.xdmf").getroot().findall("Domain/Grid/Grid")
                assert len(grids) == k + 1
                sizes.append((shared_dir / "fe.xdmf").stat().st_size)
    if COMM.rank == 0:
        growth = np.diff(sizes)
        assert growth.max() - growth.min() <= 8  # (the digits of the time and frame number)
        assert len(output.read_series(shared_dir / "fe.xdmf")) == 4


def color_mask(img: np.ndarray, color: str) -> np.ndarray:
    return (np.abs(img[:, :, :3] - np.array(to_rgb(color))) <= COLOR_TOL).all(axis=2)


def pixel(fig: Figure, ax, xy_m: np.ndarray) -> tuple[int, int]:
    """(row, column) of a point given in m, in the saved image."""
    px, py = ax.transData.transform(np.asarray(xy_m) * output.LENGTH_SCALE)
    return round(fig.bbox.height - py), round(px)


@pytest.mark.parametrize("mirror", [True, False])
def test_deformation_figure(shared_dir, mirror):
    """The deformation figure draws each body's cells and particles in its colours where
    they are (pixels read back at their positions), and the mirror image about r = 0 only
    with ``mirror``; the one-panel and comparison PNGs show every colour."""
    fe = make_fe()
    set_state(fe, 0)
    ps = make_particles(0)
    fe_ref = gather(fe.x[fe.cells[fe.active]].mean(axis=1))
    fe_body = gather(fe.body[fe.active])
    p_ref, p_body = gather(ps.x), gather(ps.body)
    fig = Figure(figsize=(6, 6), dpi=100) if COMM.rank == 0 else None
    ax = fig.add_subplot() if fig is not None else None
    out = output.plot_deformation(ax, fe, ps, mirror=mirror)
    png = shared_dir / "deformation.png"
    if fig is not None:
        fig.savefig(png, dpi=100)
    output.save_deformation_png(shared_dir / "one.png", fe, ps, title="fe")
    output.save_comparison_png(shared_dir / "cmp.png", [("fe", fe, None), ("coupled", fe, ps)])
    if COMM.rank != 0:
        assert out is None
        return
    img = imread(png)
    for b, color in ((0, output.FE_COLORS[0]), (1, output.FE_COLORS[1])):
        c = np.flatnonzero(fe_body == b)[0]
        row, col = pixel(fig, ax, fe_ref[c])
        assert color_mask(img[row - 1:row + 2, col - 1:col + 2], color).any()
    for b, color in ((0, output.PARTICLE_COLORS[0]), (1, output.PARTICLE_COLORS[1])):
        i = np.flatnonzero(p_body == b)[0]
        row, col = pixel(fig, ax, p_ref[i])
        assert color_mask(img[row - 1:row + 2, col - 1:col + 2], color).all()
        mirrored = pixel(fig, ax, p_ref[i] * [-1, 1])
        in_view = 0 <= mirrored[1] < img.shape[1]
        assert in_view == mirror
        if in_view:
            assert color_mask(img[mirrored[0], mirrored[1]][None, None], color).all()
    for name in ("one.png", "cmp.png"):
        img = imread(shared_dir / name)
        for color in (*output.FE_COLORS, *output.PARTICLE_COLORS):
            assert color_mask(img, color).sum() > 10, (name, color)


def test_history_csv(shared_dir):
    """History rows become CSV columns in order of first appearance, floats at full
    precision, missing keys empty; only rank 0 writes."""
    history = [{"time": 0.0, "kinetic": 1.0 / 3.0, "step": 0},
               {"time": 1e-6, "kinetic": 2.0, "step": 5, "crater_depth": 1.25e-3}]
    output.write_history_csv(shared_dir / "history.csv", history, comm=COMM)
    COMM.barrier()
    if COMM.rank != 0:
        return
    with open(shared_dir / "history.csv", newline="") as f:
        rows = list(csv.DictReader(f))
        assert list(rows[0]) == ["time", "kinetic", "step", "crater_depth"]
    assert float(rows[0]["kinetic"]) == 1.0 / 3.0  # full precision
    assert rows[0]["crater_depth"] == "" and float(rows[1]["crater_depth"]) == 1.25e-3
    assert int(rows[1]["step"]) == 5


def test_check_writable(shared_dir):
    """check_writable creates the folder and leaves no test file; a folder that cannot be
    made (a file in its path) is an OSError naming it on every rank, and so is a writer
    on it."""
    blocker = shared_dir / "a_file"
    if COMM.rank == 0:
        blocker.write_text("not a folder")
    COMM.barrier()
    with pytest.raises(OSError, match="a_file"):
        output.check_writable(COMM, blocker / "out")
    ok = output.check_writable(COMM, shared_dir / "new" / "out")
    COMM.barrier()
    assert ok == shared_dir / "new" / "out"
    if COMM.rank == 0:
        assert ok.is_dir() and not list(ok.iterdir())  # the test file is removed
    with pytest.raises(OSError, match="a_file"):
        output.ParaViewWriter(COMM, blocker / "out", make_fe())


def test_a_frame_that_cannot_be_written_fails_on_every_rank(shared_dir):
    """A frame rank 0 cannot write (its folder replaced by a file mid-run) is an OSError
    naming the frame's time on every rank, not a hang of the other ranks."""
    fe = make_fe()
    writer = output.ParaViewWriter(COMM, shared_dir, fe)
    writer.write(0.0)
    if COMM.rank == 0:
        frames = shared_dir / "frames"
        for f in frames.iterdir():
            f.unlink()
        frames.rmdir()
        frames.write_text("not a folder")
    COMM.barrier()
    with pytest.raises(OSError, match=r"ParaView frame at t = 1e-06 s"):
        writer.write(1e-6)
    writer.close()


def test_progress_silent_off_rank0(capsys):
    """The progress bar prints nothing off rank 0, nor when disabled or (by default) not on
    a terminal; forced on at rank 0 it shows the simulated time and the steps per second."""
    sim = SimpleNamespace(t=0.5e-6, n=10)
    for comm, enabled in ((SimpleNamespace(rank=1), True), (COMM, None), (COMM, False)):
        with output.Progress(comm, 1e-6, enabled=enabled) as bar:
            bar.update(sim)
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    # Rank 0, forced on: the bar shows the simulated time and steps.
    with output.Progress(SimpleNamespace(rank=0), 1e-6, enabled=True) as bar:
        bar.update(sim)
        sim.t, sim.n = 1e-6, 20
        bar.update(sim)
    err = capsys.readouterr().err
    assert "µs" in err and "steps/s" in err


# -- the output of a short coupled run ------------------------------------------------------------


def last_grid(path: Path):
    grids = ET.parse(path).getroot().findall("Domain/Grid")
    assert len(grids) == 1 and grids[0].get("CollectionType") == "Temporal"
    return grids[0].findall("Grid")[-1]


@pytest.fixture(scope="module")
def coupled_output(tmp_path_factory):
    """Collective. A coupled Taylor run to 6 µs (a few cells converted) written at t = 0 and
    at its end, and its deformation figure, into rank 0's folder; the run."""
    from fesph_fenicsx import Settings, Simulation
    from fesph_fenicsx.cases import taylor_scene

    out = Path(COMM.bcast(str(tmp_path_factory.mktemp("coupled")), root=0))
    sim = Simulation(taylor_scene(COMM, 1), Settings(method="coupled", end_time=6e-6,
                                                     rest_fraction=None))
    with output.ParaViewWriter(COMM, out, sim.fe, sim.output_particles()) as writer:
        writer.write(0.0)
        sim.run()
        writer.particles = sim.output_particles()
        writer.write(sim.t)
    output.save_deformation_png(out / "coupled.png", sim.fe, sim.output_particles(),
                                "coupled")
    return out, sim


def test_coupled_output_reads_back(coupled_output):
    """The last step of the coupled run read back has the run's numbers of cells, active
    cells and particles, and its fields equal the in-memory values (round-off: float64
    copies). Under mpirun the particles, replicated on every rank, appear once."""
    out, sim = coupled_output
    fe, P = sim.fe, sim.particles
    assert P.n > 0, "the run converted no cell: the test would not test particles"
    n_active = COMM.allreduce(int((fe.active & ~fe.failed).sum()))
    cen = gather(fe.x[fe.cells].mean(axis=1))
    act = gather(fe.active & ~fe.failed)
    eps = gather(fe.state.eps_p)
    if COMM.rank != 0:
        return
    path = out / "fe.xdmf"
    step = last_grid(path)
    x = data_item(path, step.find("Geometry/DataItem"))
    cells = data_item(path, step.find("Topology/DataItem"))
    att = {a.get("Name"): data_item(path, a.find("DataItem")) for a in step.findall("Attribute")}
    assert set(att) == set(output.FE_FIELDS)
    assert cells.shape[0] == cen.shape[0]  # every cell written, `active` to threshold on
    assert int(att["active"].sum()) == n_active
    dist, order = cKDTree(cen).query(x[cells, :2].mean(axis=1))
    assert dist.max() < 1e-9  # m: the written mesh is the moved one
    np.testing.assert_array_equal(att["active"].ravel().astype(bool), act[order])
    np.testing.assert_allclose(att["plastic_strain"].ravel(), eps[order], rtol=1e-12)
    ppath = out / "particles.xdmf"
    pstep = last_grid(ppath)
    assert int(pstep.find("Topology").get("NumberOfElements")) == P.n
    np.testing.assert_allclose(data_item(ppath, pstep.find("Geometry/DataItem")), P.x,
                               rtol=1e-12)
    patt = {a.get("Name"): data_item(ppath, a.find("DataItem"))
            for a in pstep.findall("Attribute")}
    assert set(patt) == set(output.PARTICLE_FIELDS)
    np.testing.assert_allclose(patt["h"].ravel(), P.h, rtol=1e-12)
    np.testing.assert_allclose(patt["density"].ravel(), P.rho, rtol=1e-12)
    np.testing.assert_array_equal(patt["id"].ravel(), P.id)


def test_coupled_figure_has_fe_and_particles(coupled_output):
    """The deformation figure of the coupled run shows FE cells and particles, the
    particles below most of the FE cells (they come from the cells at the wall)."""
    out = coupled_output[0]
    if COMM.rank != 0:
        return
    img = imread(out / "coupled.png")[:, :, :3]

    def rows_with(color: str) -> np.ndarray:
        return np.flatnonzero((np.abs(img - np.array(to_rgb(color))).max(axis=2)
                               < 0.02).any(axis=1))

    fe_rows, p_rows = rows_with(output.FE_COLORS[0]), rows_with(output.PARTICLE_COLORS[0])
    assert fe_rows.size > 50 and p_rows.size > 0
    # Image rows grow downwards: the particles' lowest row is below most of the bar.
    assert p_rows.max() > np.median(fe_rows)


def test_writer_refuses_times_out_of_order_and_writes_after_close(shared_dir):
    """ParaViewWriter.write needs increasing times and an open writer; close is
    idempotent."""
    fe = make_fe()
    writer = output.ParaViewWriter(COMM, shared_dir, fe)
    writer.write(1e-6)
    with pytest.raises(ValueError, match="must be greater"):
        writer.write(1e-6)
    writer.close()
    writer.close()
    with pytest.raises(RuntimeError, match="closed"):
        writer.write(2e-6)
    with pytest.raises(ValueError, match="end_time"):
        output.Progress(COMM, 0.0)
    with pytest.raises(ValueError, match="panels"):
        output.save_comparison_png(shared_dir / "none.png", [])
