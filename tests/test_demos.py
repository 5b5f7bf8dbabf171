"""A demo is also a test: demos/demo_taylor_impact.py with short settings.

Run serially, the suite starts the demo as a subprocess twice — with ``sys.executable`` and
under ``mpirun -n 2`` — and checks its exit code, its outputs and that both runs agree.
Under an outer ``mpirun`` a nested mpirun is not started; the demo's ``main([...])`` then
runs in-process on every rank (collectively) into rank 0's tmp folder, so the parallel suite
still exercises the demo.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

COMM = MPI.COMM_WORLD
ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "demos" / "demo_taylor_impact.py"
MPIRUN = shutil.which("mpirun")

END_TIME = 3e-6  # s: ~70 steps, the impact wave has run ~18 mm up the bar
SHORT = ["--end-time", repr(END_TIME), "--paraview", "2", "--quiet"]
SUMMARY_KEYS = ("method", "L_mm", "D_mm", "W_mm", "n_cells", "n_particles", "steps",
                "end_time_s", "wall_time_s", "energy_error")
HISTORY_COLUMNS = ("time", "dt", "step", "active_cells", "particles", "kinetic", "internal",
                   "total", "momentum_x", "momentum_y", "bar_length", "tip_velocity")
N_CELLS = 658  # the paper's 7 x 47 quads, each split into two triangles
L0_MM = 25.4  # initial bar length
# Serial and 2-rank runs take the same steps on the same mesh; only the summation order of
# the assembled forces and reductions differs (round-off), and the measures are read from the
# same outline. 0.5 % leaves room for a step more or less at the end time (~1/70 of the run).
AGREE_RTOL = 5e-3
# Wall-clock limit (s) of a run that must fail before the first step: imports and the check
# of the output folder only. The run it is asked for (1 ms, no rest stop) would take minutes.
FAIL_FAST_S = 30.0

serial_only = pytest.mark.skipif(COMM.size > 1, reason="runs the demo as a subprocess; under "
                                 "an outer mpirun the in-process test runs it instead")


def demo_env() -> dict[str, str]:
    """os.environ plus what Open MPI needs to run as root in a container (scripts/env.sh)."""
    env = dict(os.environ)
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    env.setdefault("OMPI_MCA_rmaps_base_oversubscribe", "1")
    env.setdefault("OMPI_MCA_btl_tcp_if_include", "lo")
    env.setdefault("HWLOC_COMPONENTS", "-linux")
    return env


def run_demo(prefix: list[str], out: Path, *extra: str, timeout: float = 300.0
             ) -> subprocess.CompletedProcess:
    """The demo as a subprocess (``prefix`` is the interpreter, maybe after mpirun)."""
    return subprocess.run([*prefix, str(DEMO), *SHORT, "--out", str(out), *extra],
                          cwd=ROOT, env=demo_env(), capture_output=True, text=True,
                          timeout=timeout)


def check_run(out: Path, ranks: int) -> dict:
    """Check the outputs of a short run in ``out`` and return its summary."""
    summary_path = out / "summary.json"
    assert summary_path.is_file(), f"no summary.json in {out}"
    summary = json.loads(summary_path.read_text())
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    assert not missing, f"summary.json lacks {missing}"
    assert summary["method"] == "coupled"  # the demo's default, the paper's method
    assert summary.get("ranks") == ranks
    for k in SUMMARY_KEYS[1:]:
        assert math.isfinite(summary[k]), f"{k} = {summary[k]!r}"
    # Physical: 3 µs after impact the bar is shorter (the wall has pushed ~0.66 mm in) but
    # still far from its final ~19 mm; the foot has spread beyond D0 = 7.6 mm.
    assert 20.0 < summary["L_mm"] < L0_MM
    assert summary["D_mm"] > 7.6
    assert 7.0 < summary["W_mm"] < 10.0
    assert summary["n_cells"] == N_CELLS
    # Every converted cell became exactly one particle.
    assert summary["n_particles"] + summary["n_active_cells"] == N_CELLS
    assert summary["steps"] > 0
    assert summary["end_time_s"] == pytest.approx(END_TIME, rel=0.05)
    assert summary["wall_time_s"] > 0
    # Energy: central differences with bulk viscosity keep the balance to well under 1 %.
    assert 0 <= summary["energy_error"] < 1e-2

    with open(out / "history.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, "history.csv has no rows"
    missing = [c for c in HISTORY_COLUMNS if c not in rows[0]]
    assert not missing, f"history.csv lacks columns {missing}"
    for row in rows:
        for c in HISTORY_COLUMNS:
            assert math.isfinite(float(row[c])), f"history.csv: {c} = {row[c]!r}"
    assert float(rows[0]["time"]) == 0.0
    assert float(rows[-1]["time"]) <= summary["end_time_s"]

    _check_figure(out / "deformation_final.png", summary["n_particles"])
    assert not (out / "deformation_10us.png").exists()  # 10 µs is past the end time
    assert (out / "fe.xdmf").stat().st_size > 0
    assert (out / "fe.h5").stat().st_size > 0
    return summary


def _check_figure(path: Path, n_particles: int) -> None:
    """The bar in the FE colour; particles (if any) in the particle colour at its foot: below
    the middle of the bar's pixel rows (the wall is at the bottom of the picture)."""
    import matplotlib.image

    from fesph_fenicsx.output import FE_COLORS, PARTICLE_COLORS

    img = matplotlib.image.imread(path)[:, :, :3]

    def mask(color):
        rgb = np.array([int(color[k:k + 2], 16) / 255 for k in (1, 3, 5)])
        return np.abs(img - rgb).max(axis=2) < 0.02

    fe_rows = np.flatnonzero(mask(FE_COLORS[0]).any(axis=1))
    assert fe_rows.size > 20, f"{path.name}: no bar in the FE colour"
    p_rows = np.flatnonzero(mask(PARTICLE_COLORS[0]).any(axis=1))
    assert (p_rows.size > 0) == (n_particles > 0), f"{path.name}: particles {n_particles}"
    if p_rows.size:
        assert p_rows.min() > 0.5 * (fe_rows.min() + fe_rows.max()), "particles not at the foot"


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("demo_serial")
    proc = run_demo([sys.executable], out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return check_run(out, ranks=1)


@pytest.fixture(scope="module")
def mpirun_run(tmp_path_factory) -> dict:
    if MPIRUN is None:
        pytest.skip("mpirun not found")
    out = tmp_path_factory.mktemp("demo_mpirun")
    # --tag-output prefixes every line with [job,rank]<stream>: who printed what.
    proc = run_demo([MPIRUN, "--tag-output", "-n", "2", sys.executable, "-m", "mpi4py"], out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = check_run(out, ranks=2)
    summary["_stdout"] = proc.stdout
    return summary


@serial_only
def test_demo_serial(serial_run):
    assert serial_run["ranks"] == 1


@serial_only
def test_demo_mpirun(mpirun_run):
    assert mpirun_run["ranks"] == 2


@serial_only
def test_demo_mpirun_prints_on_rank_0_only(mpirun_run):
    """The timing table and the summary are printed by rank 0 alone (no progress bar either:
    without a terminal it is off, and on other ranks it is never made)."""
    import re

    tagged = [re.match(r"\[\d+,(\d+)\]<stdout>:(.*)", ln) for ln in
              mpirun_run["_stdout"].splitlines()]
    by_rank = [(int(m.group(1)), m.group(2)) for m in tagged if m]
    table = [r for r, text in by_rank if "stage" in text and "calls" in text
             and "seconds" in text]
    assert table == [0], f"timing-table headers by rank: {table}"
    assert {r for r, text in by_rank if text.strip()} == {0}, "another rank printed"


@serial_only
def test_demo_serial_and_mpirun_agree(serial_run, mpirun_run):
    for k in ("L_mm", "D_mm", "W_mm"):
        assert mpirun_run[k] == pytest.approx(serial_run[k], rel=AGREE_RTOL), k
    assert mpirun_run["n_cells"] == serial_run["n_cells"]


@serial_only
def test_demo_unwritable_out_fails_fast(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    out = blocker / "out"  # cannot be created, not even by root
    t0 = time.perf_counter()
    proc = run_demo([sys.executable], out, "--end-time", "1e-3", "--no-rest-stop",
                    timeout=2 * FAIL_FAST_S)
    elapsed = time.perf_counter() - t0
    assert proc.returncode != 0
    assert str(out) in proc.stderr
    assert "not writable" in proc.stderr
    assert elapsed < FAIL_FAST_S
    assert not out.exists()


def _load_demo():
    spec = importlib.util.spec_from_file_location("demo_taylor_impact", DEMO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(COMM.size == 1, reason="the serial suite runs the demo as subprocesses")
def test_demo_in_process(tmp_path):
    """Collective: the demo's main() on every rank of the outer mpirun."""
    out = Path(COMM.bcast(str(tmp_path), root=0)) / "out"
    summary = _load_demo().main([*SHORT, "--out", str(out)])
    assert summary["ranks"] == COMM.size
    COMM.barrier()  # rank 0 has written summary.json and history.csv
    if COMM.rank == 0:
        check_run(out, ranks=COMM.size)


@pytest.mark.skipif(COMM.size == 1, reason="the serial suite runs the demo as a subprocess")
def test_demo_in_process_unwritable_out(tmp_path):
    """Collective: every rank raises, naming the folder, before the scene is built."""
    blocker = Path(COMM.bcast(str(tmp_path), root=0)) / "a_file"
    if COMM.rank == 0:
        blocker.write_text("not a folder\n")
    COMM.barrier()
    out = blocker / "out"
    with pytest.raises(OSError, match="not writable") as err:
        _load_demo().main([*SHORT, "--out", str(out)])
    assert str(out) in str(err.value)


def test_compare_demo(tmp_path):
    """demos/demo_taylor_compare.py (fe / sph / coupled side by side, paper Figs. 7–8), run
    in-process on every rank at 3 µs: one panel per method in the PNG — the FE colour in the
    fe and coupled panels, the particle colour in the sph and coupled panels — and a
    compare.json with each method's measures (sph: the paper's 630 particles)."""
    import matplotlib.image

    from fesph_fenicsx.output import FE_COLORS, PARTICLE_COLORS

    comm = MPI.COMM_WORLD
    out = Path(comm.bcast(str(tmp_path), root=0))
    path = ROOT / "demos" / "demo_taylor_compare.py"
    spec = importlib.util.spec_from_file_location("demo_taylor_compare", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    table = module.main(["--time", "3e-6", "--out", str(out)])
    if comm.rank != 0:
        return
    assert set(table) == {"fe", "sph", "coupled"}
    assert table["fe"]["n_particles"] == 0 and table["sph"]["n_particles"] == 630
    assert json.loads((out / "compare.json").read_text()) == table
    for m in table.values():  # 3 µs in, every method has shortened the bar a little
        assert 20.0 < m["L_mm"] < L0_MM
    img = matplotlib.image.imread(out / "comparison_3us.png")[:, :, :3]
    thirds = np.array_split(img, 3, axis=1)

    def has(panel, color):
        rgb = np.array([int(color[k:k + 2], 16) / 255 for k in (1, 3, 5)])
        return bool((np.abs(panel - rgb).max(axis=2) < 0.02).any())

    assert has(thirds[0], FE_COLORS[0]) and not has(thirds[0], PARTICLE_COLORS[0])
    assert has(thirds[1], PARTICLE_COLORS[0]) and not has(thirds[1], FE_COLORS[0])
    assert has(thirds[2], FE_COLORS[0])
