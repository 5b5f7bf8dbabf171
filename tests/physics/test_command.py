"""The ``fesph`` command (:mod:`fesph_fenicsx.cli`): its help, a user's gmsh mesh and scene
file run through it, its errors, and ``fesph run taylor`` giving the demo's summary.

(The demos' own outputs and interrupts: test_demos.py.)
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mpi4py import MPI

from fesph_fenicsx import cli

from .test_demos import SHORT, demo_env, fesph, run_demo_here

COMM = MPI.COMM_WORLD
ROOT = Path(__file__).resolve().parents[2]
FESPH = shutil.which("fesph", path=str(Path(sys.executable).parent))

#: A 2 × 6 mm bar on the axis, 10 µm above the wall z = 0 (axisymmetric, r = x, z = y).
BAR_GEO = """\
lc = 0.5e-3;
Point(1) = {0, 1e-5, 0, lc}; Point(2) = {2e-3, 1e-5, 0, lc};
Point(3) = {2e-3, 6.01e-3, 0, lc}; Point(4) = {0, 6.01e-3, 0, lc};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};
Physical Surface("bar") = {1};
Physical Curve("axis") = {4};
"""

#: The same bar as a scene file: a function scene(comm) that returns a Scene.
SCENE_PY = """\
from fesph_fenicsx import Body, RigidWall, Scene, STEEL

def scene(comm):
    return Scene.from_file({geo!r}, comm, bodies={{"bar": Body(STEEL, (0.0, -100.0))}},
                           boundaries={{"axis": "axis"}},
                           walls=(RigidWall((0.0, 0.0), (0.0, 1.0)),))
"""


def shared_dir(tmp_path: Path) -> Path:
    return Path(COMM.bcast(str(tmp_path), root=0))


@pytest.mark.skipif(COMM.size > 1 or FESPH is None, reason="the console script, serially")
def test_help_lists_the_commands_and_units():
    """``fesph --help`` names its commands; ``fesph run --help`` gives every number's unit
    and examples."""
    top = subprocess.run([FESPH, "--help"], capture_output=True, text=True, env=demo_env())
    assert top.returncode == 0, top.stderr
    for command in ("run TARGET", "materials", "warm-up", "exit status"):
        assert command in top.stdout, command
    run = subprocess.run([FESPH, "run", "--help"], capture_output=True, text=True,
                         env=demo_env())
    assert run.returncode == 0, run.stderr
    text = " ".join(run.stdout.split())
    for option, unit in (("--velocity V", "m/s"), ("--end-time T", " s"),
                         ("--cell-size H", " m"), ("--gravity GX,GY", "m/s^2"),
                         ("--paraview-every DT", " s "), ("--wall PX,PY:NX,NY[:MU]", " m ")):
        help_line = text.split(option, 2)[-1][:160]
        assert unit in help_line, (option, help_line)
    assert "examples:" in run.stdout and "fesph run taylor" in run.stdout


def test_a_user_geo_runs_with_its_bodies(tmp_path):
    """A .geo with physical groups, its body, boundary and wall from the options: the run
    reaches its end, the wall has stopped part of the bar (momentum down falls), and the
    ParaView series reads back."""
    base = shared_dir(tmp_path)
    geo = base / "bar.geo"
    if COMM.rank == 0:
        geo.write_text(BAR_GEO)
    COMM.barrier()
    summary = fesph([str(geo), "--method", "fe", "--body", "bar=steel:0,-100", "--boundary",
                     "axis=axis", "--wall", "0,0:0,1", "--end-time", "2e-6", "--paraview",
                     "2", "--quiet", "--out", str(base / "out")])
    assert summary["status"] == "end_time" and summary["target"] == str(geo)
    assert summary["mode"] == "axisymmetric" and summary["ranks"] == COMM.size
    p0, p1 = summary["momentum_kg_m_s"]["start"], summary["momentum_kg_m_s"]["end"]
    assert p0[1] < 0.9 * p0[1] < p1[1] < 0  # the wall has taken part of it
    assert summary["booked_J"]["contact"] > 0 and summary["energy_error"] < 0.01
    assert summary["paraview_frames"] == 3  # t = 0, 1 and 2 µs
    if COMM.rank == 0:
        assert json.loads((base / "out" / "summary.json").read_text()) == summary


def test_a_user_geo_meshed_finer_with_cell_size(tmp_path):
    """--cell-size caps gmsh's cell size: half the script's 0.5 mm gives about four times
    the cells (3 to 5: gmsh's triangulation is not a regular refinement)."""
    base = shared_dir(tmp_path)
    geo = base / "bar.geo"
    if COMM.rank == 0:
        geo.write_text(BAR_GEO)
    COMM.barrier()
    common = ["--body", "bar=steel:0,-100", "--boundary", "axis=axis", "--method", "fe",
              "--end-time", "1e-7", "--paraview", "0", "--quiet"]
    coarse = fesph([str(geo), *common, "--out", str(base / "a")])
    fine = fesph([str(geo), *common, "--cell-size", "0.25e-3", "--out", str(base / "b")])
    assert 3.0 < fine["n_cells"] / coarse["n_cells"] < 5.0, (coarse["n_cells"],
                                                             fine["n_cells"])


def test_a_scene_file_runs(tmp_path):
    """SCENE.py defining scene(comm): the same bar, the same run as from the .geo."""
    base = shared_dir(tmp_path)
    geo, scene = base / "bar.geo", base / "bar_scene.py"
    if COMM.rank == 0:
        geo.write_text(BAR_GEO)
        scene.write_text(SCENE_PY.format(geo=str(geo)))
    COMM.barrier()
    common = ["--method", "fe", "--end-time", "1e-6", "--paraview", "0", "--quiet"]
    a = fesph([str(scene), *common, "--out", str(base / "a")])
    b = fesph([str(geo), *common, "--body", "bar=steel:0,-100", "--boundary", "axis=axis",
               "--wall", "0,0:0,1", "--out", str(base / "b")])
    for k in ("status", "steps", "n_cells", "energy_error", "momentum_kg_m_s"):
        assert a[k] == b[k], k


@pytest.mark.parametrize("argv, message", [
    (["bar.geo", "--resolution", "2", "--body", "bar=steel"], "--resolution: not for"),
    (["bar.geo"], "--body NAME=MATERIAL"),
    (["bar.geo", "--body", "bar=unobtainium"], "unknown material 'unobtainium'"),
    (["bar.geo", "--body", "bar=steel:1"], "expected 2 comma-separated numbers (m/s)"),
    (["bar.geo", "--body", "bar=steel", "--wall", "0,0:0,0"], "non-zero 2-vector"),
    (["bar.geo", "--body", "bar=steel", "--wall", "0,0:0,1:-1"], "'friction'"),
    (["bar.msh", "--body", "bar=steel", "--cell-size", "1e-3"], "is meshed already"),
    (["taylor", "--method", "fe", "sph"], "one method"),
    (["taylor", "--velocity", "-5"], "must be > 0 (m/s)"),
    (["taylor", "--body", "bar=steel"], "--body: not for 'taylor'"),
    (["cube.stl"], "a scene file (.py) or a gmsh mesh"),
])
def test_bad_options_name_what_is_wrong(argv, message, capsys):
    """Refused before any work, with argparse's usage and a message naming the option."""
    with pytest.raises(SystemExit) as stop:
        cli.arguments(argv)
    assert stop.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert message in err, err


def test_fesph_run_taylor_gives_the_demos_summary(tmp_path):
    """``fesph run taylor`` and demos/demo_taylor_impact.py (as a script), same options:
    the same summary but for the wall and compile times (the same functions run)."""
    base = shared_dir(tmp_path)
    ours = fesph(["taylor", "--method", "coupled", *SHORT, "--out", str(base / "cli")])
    demo, code = run_demo_here("demo_taylor_impact", ["--method", "coupled", *SHORT],
                               base / "demo")
    assert code == 0
    timed = ("wall_time_s", "compile_time_s")
    assert {k: v for k, v in ours.items() if k not in timed} == {
        k: v for k, v in demo.items() if k not in timed}
    assert ours["status"] == "end_time" and math.isfinite(ours["L_mm"])


def test_rod_frames_every_paraview_every(tmp_path):
    """--paraview-every DT gives the rod cases a frame every DT of simulated time (it was
    dropped for them): t = 0, 1 and 2 µs."""
    base = shared_dir(tmp_path)
    summary = fesph(["rod-plate", "--method", "fe", "--cell-size", "2.5e-3", "--times", "2e-6",
                     "--paraview-every", "1e-6", "--quiet", "--out", str(base / "out")])
    assert summary["methods"]["fe"]["paraview_frames"] == 3
