"""A demo is also a test: the demos with short settings.

demos/demo_taylor_impact.py: run serially, the suite starts the demo as a subprocess twice —
with ``sys.executable`` and under ``mpirun -n 2`` — and checks its exit code, its outputs
and that both runs agree. Under an outer ``mpirun`` a nested mpirun is not started; the
demo's ``main([...])`` then runs in-process on every rank (collectively) into rank 0's tmp
folder, so the parallel suite still exercises the demo.

demos/demo_taylor_compare.py and demos/demo_rod_target.py (the paper's §4.2 rod on a plate,
§4.3 half-space) run in-process on every rank (serial suite: one rank; parallel suite: two),
coarse and short: the checks are on what the demos write and on physics that holds at any
resolution (the bar shortens, the rod goes in and gets shorter, the figures show the right
discretisation in the right colours).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx import cli
from fesph_fenicsx.output import FE_COLORS, PARTICLE_COLORS, read_series

COMM = MPI.COMM_WORLD
ROOT = Path(__file__).resolve().parents[2]
DEMOS = ROOT / "demos"
DEMO = DEMOS / "demo_taylor_impact.py"
MPIRUN = shutil.which("mpirun")

END_TIME = 3e-6  # s: ~70 steps, the impact wave has run ~18 mm up the bar
SHORT = ["--end-time", repr(END_TIME), "--paraview", "2"]  # (no tty: no progress bar)
SUMMARY_KEYS = ("method", "L_mm", "D_mm", "W_mm", "n_cells", "n_particles", "steps",
                "end_time_s", "wall_time_s", "compile_time_s", "energy_error")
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
    env.setdefault("OMPI_MCA_odls_base_sigkill_timeout", "5")
    return env


def run_demo(prefix: list[str], out: Path, *extra: str, timeout: float = 300.0
             ) -> subprocess.CompletedProcess:
    """The demo as a subprocess (``prefix`` is the interpreter, maybe after mpirun)."""
    return subprocess.run([*prefix, str(DEMO), *SHORT, "--out", str(out), *extra],
                          cwd=ROOT, env=demo_env(), capture_output=True, text=True,
                          timeout=timeout)


def fesph(argv: list[str]) -> dict:
    """``fesph run ARGV`` in-process (collective under an outer mpirun): its summary."""
    return cli.run(cli.arguments(argv), COMM)


def run_demo_here(name: str, argv: list[str], out: Path, result: str = "summary.json"
                  ) -> tuple[dict, int | None]:
    """demos/<name>.py in-process as a script with the command line ``argv`` (collective
    under an outer mpirun): the JSON file ``result`` it wrote into ``out`` and its exit
    code (None if it did not call sys.exit)."""
    path, saved, code = DEMOS / f"{name}.py", sys.argv, None
    sys.argv = [str(path), *argv, "--out", str(out)]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as stop:
        code = stop.code
    finally:
        sys.argv = saved
    COMM.barrier()  # rank 0 has written its files
    return json.loads((out / result).read_text()), code


def has_color(img: np.ndarray, color: str) -> np.ndarray:
    """Pixels of ``img`` (h, w, 3) within 0.02 of the colour '#rrggbb'."""
    rgb = np.array([int(color[k:k + 2], 16) / 255 for k in (1, 3, 5)])
    return np.abs(img - rgb).max(axis=2) < 0.02


def read_png(path: Path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(path)[:, :, :3]


def assert_times(summary: dict) -> None:
    """The summary's wall time of the time loop and the kernel compile time in it (s)."""
    assert summary["wall_time_s"] > 0
    compile_s = summary["compile_time_s"]
    assert isinstance(compile_s, (int, float)) and not isinstance(compile_s, bool)
    assert math.isfinite(compile_s) and compile_s >= 0, compile_s


# -- demos/demo_taylor_impact.py -----------------------------------------------------------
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
    assert_times(summary)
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

    check_figure(out / "deformation_final.png", summary["n_particles"])
    assert not (out / "deformation_10us.png").exists()  # 10 µs is past the end time
    check_frames(out, summary, every=END_TIME / 2)
    return summary


def check_frames(out: Path, summary: dict, every: float) -> None:
    """The ParaView series read back with output.read_series: a frame at t = 0 with the
    initial state (no displacement, the impact velocity at every node), one per ``every``
    of simulated time up to the run's end and a last one at its end, with the run's
    particle count."""
    frames = read_series(out / "fe.xdmf")
    times = [f["time"] for f in frames]
    t_end = summary["end_time_s"]
    expected = 1 + math.floor(t_end / every * (1 + 1e-9))
    assert len(frames) in (expected, expected + 1) and times[0] == 0.0, times
    assert times[-1] == t_end and summary["paraview_frames"] == len(frames)
    first = frames[0]["fields"]  # (DOLFINx evaluates P1 fields at the nodes: round-off)
    np.testing.assert_array_equal(first["displacement"], 0.0)
    np.testing.assert_allclose(first["velocity"][:, :2],
                               np.tile([0.0, -221.0], (len(frames[0]["points"]), 1)),
                               rtol=1e-14, atol=0.0)
    if summary["n_particles"]:
        particles = read_series(out / "particles.xdmf")
        assert particles[-1]["time"] == t_end
        assert len(particles[-1]["points"]) == summary["n_particles"]


def check_figure(path: Path, n_particles: int) -> None:
    """The bar in the FE colour; particles (if any) in the particle colour at its foot: below
    the middle of the bar's pixel rows (the wall is at the bottom of the picture)."""
    img = read_png(path)
    fe_rows = np.flatnonzero(has_color(img, FE_COLORS[0]).any(axis=1))
    assert fe_rows.size > 20, f"{path.name}: no bar in the FE colour"
    p_rows = np.flatnonzero(has_color(img, PARTICLE_COLORS[0]).any(axis=1))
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


def interrupt_demo(prefix: list[str], out: Path, signum: int) -> tuple[int, int, str]:
    """Start the coupled Taylor demo for 1 ms (no rest stop, a ParaView frame every 2.5 µs),
    send ``signum`` once its history has 10 rows (25 µs simulated, well inside the run)
    and wait. Returns the exit code, the history rows seen before the signal and stderr."""
    proc = subprocess.Popen([*prefix, str(DEMO), "--end-time", "1e-3", "--no-rest-stop",
                             "--paraview", "400", "--quiet", "--out", str(out)], cwd=ROOT,
                            env=demo_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    history, rows = out / "history.csv", 0
    deadline = time.monotonic() + 300
    while rows < 11 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
        rows = len(history.read_text().splitlines()) if history.exists() else 0
    assert proc.poll() is None, "the demo ended before the signal: " + proc.communicate()[1]
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, rows - 1, err


def check_interrupted(out: Path, rows_before: int) -> None:
    """summary.json says interrupted; history.csv has the rows up to the signal and a few
    more (the steps to the end of the step under way); every ParaView frame reads back."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] in (2, 15), summary
    with open(out / "history.csv", newline="") as f:
        times = [float(r["time"]) for r in csv.DictReader(f)]
    assert len(times) >= rows_before and times[-1] <= summary["end_time_s"] < 1e-3
    assert summary["end_time_s"] >= times[rows_before - 1]
    frames = read_series(out / "fe.xdmf")
    assert len(frames) >= 10 and frames[-1]["time"] == summary["end_time_s"]
    for frame in frames:
        assert frame["points"].shape[0] > 0 and np.isfinite(frame["points"]).all()
        assert all(np.isfinite(v).all() for v in frame["fields"].values())
    particles = read_series(out / "particles.xdmf")
    assert particles and all(np.isfinite(p["points"]).all() for p in particles)


@serial_only
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_demo_interrupted(tmp_path, signum):
    """SIGINT or SIGTERM mid-run: the demo finishes the step, closes its files, writes the
    summary with status "interrupted" and exits with 128 + the signal."""
    code, rows, err = interrupt_demo([sys.executable], tmp_path, signum)
    assert code == 128 + signum, err
    check_interrupted(tmp_path, rows)


@serial_only
@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_demo_interrupted_under_mpirun(tmp_path):
    """SIGINT to mpirun -n 2 (Open MPI sends the ranks SIGCONT, then SIGTERM and SIGKILL
    odls_base_sigkill_timeout s apart: scripts/env.sh sets 5): every rank stops at the same
    step, the files are whole and mpirun exits non-zero."""
    code, rows, err = interrupt_demo([MPIRUN, "-n", "2", sys.executable, "-m", "mpi4py"],
                                     tmp_path, signal.SIGINT)
    assert code != 0, err
    check_interrupted(tmp_path, rows)


@serial_only
def test_demo_console_is_quiet_with_a_cold_form_cache(tmp_path):
    """With FFCx's cache empty (XDG_CACHE_HOME in tmp), the demo compiles its forms and
    prints none of the ~40 "INFO:root: running build_ext / gcc ..." lines FFCx 0.5's
    compiler runs used to print; the stderr it has is the run's own."""
    env = {**demo_env(), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, str(DEMO), *SHORT, "--paraview", "0", "--out",
                           str(tmp_path / "out")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "cache" / "fenics").is_dir()  # the forms were compiled afresh
    assert "INFO" not in proc.stderr and "INFO" not in proc.stdout, proc.stderr[:2000]


RESTART_SAME = ("L_mm", "D_mm", "W_mm", "n_cells", "n_active_cells", "n_particles",
                "status", "steps", "end_time_s", "energy_error")


@serial_only
def test_demo_restarted_from_a_checkpoint(tmp_path):
    """The coupled Taylor demo with --checkpoint-every 20e-6 to rest, then again with
    --restart from its first checkpoint (at 20 µs): the same summary (L, D, W, counts,
    steps, end time, energy error) and the same history.csv, to the bit."""
    first, second = tmp_path / "first", tmp_path / "restarted"
    proc = run_demo([sys.executable], first, "--end-time", "150e-6", "--paraview", "0",
                    "--checkpoint-every", "20e-6")
    assert proc.returncode == 0, proc.stderr
    saved = sorted((first / "checkpoints").glob("*.pkl"))
    assert len(saved) >= 2, saved
    proc = run_demo([sys.executable], second, "--paraview", "0", "--restart", str(saved[0]))
    assert proc.returncode == 0, proc.stderr
    a, b = (json.loads((d / "summary.json").read_text()) for d in (first, second))
    assert a["status"] == "rest" and a["end_time_s"] > 20e-6
    assert {k: b[k] for k in RESTART_SAME} == {k: a[k] for k in RESTART_SAME}
    assert (second / "history.csv").read_text() == (first / "history.csv").read_text()


STRESS = {"sph_1000": ("sph", 1000.0), "coupled_2000": ("coupled", 2000.0)}
ENERGY_GUARD = 0.15  # Settings.max_energy_error's default


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(STRESS))
def test_demo_far_past_the_paper_speed(tmp_path, case):
    """Pure SPH at 1 000 m/s and coupled at 2 000 m/s (4.5 and 9 times the paper's speed):
    either a physical result (the bar shorter than it was, the energy error under the
    guard) or a stop that says why — never "finished" past the guard, never exit 0 with
    garbage (it was exit 0 with a 62 % energy error and a bar 37 mm long)."""
    method, v = STRESS[case]
    args = ["--method", method, "--velocity", repr(v), "--end-time", "150e-6", "--quiet"]
    if COMM.size == 1:
        proc = subprocess.run([sys.executable, str(DEMO), *args, "--paraview", "0", "--out",
                               str(tmp_path)], cwd=ROOT, env=demo_env(), capture_output=True,
                              text=True, timeout=600)
        summary = json.loads((tmp_path / "summary.json").read_text())
        code = proc.returncode
    else:
        out = Path(COMM.bcast(str(tmp_path), root=0)) / "out"
        summary = fesph(["taylor", *args, "--paraview", "0", "--out", str(out)])
        code = None
    if summary["status"] == "unstable":
        assert "run stopped at t = " in summary["stopped"], summary
        assert code in (None, 2)
    else:
        assert summary["status"] in ("rest", "end_time"), summary
        assert summary["energy_error"] < ENERGY_GUARD and summary["L_mm"] < L0_MM, summary
        assert code in (None, 0)


@pytest.mark.skipif(COMM.size == 1, reason="the serial suite runs the demo as subprocesses")
def test_demo_in_process(tmp_path):
    """Collective: the demo as a script on every rank of the outer mpirun."""
    out = Path(COMM.bcast(str(tmp_path), root=0)) / "out"
    summary, code = run_demo_here("demo_taylor_impact", SHORT, out)
    assert summary["ranks"] == COMM.size and code == 0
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
        run_demo_here("demo_taylor_impact", SHORT, out)
    assert str(out) in str(err.value)


# -- demos/demo_taylor_compare.py ----------------------------------------------------------
def test_compare_demo(tmp_path):
    """demos/demo_taylor_compare.py (fe / sph / coupled side by side, paper Figs. 7–8), run
    in-process on every rank at 3 µs: one panel per method in the PNG — the FE colour in the
    fe and coupled panels, the particle colour in the sph and coupled panels — and a
    compare.json with each method's measures (sph: the paper's 630 particles)."""
    out = Path(COMM.bcast(str(tmp_path), root=0))
    table, _ = run_demo_here("demo_taylor_compare", ["--time", "3e-6"], out, "compare.json")
    if COMM.rank != 0:
        return
    assert set(table) == {"fe", "sph", "coupled"}
    assert table["fe"]["n_particles"] == 0 and table["sph"]["n_particles"] == 630
    for m in table.values():  # 3 µs in, every method has shortened the bar a little
        assert 20.0 < m["L_mm"] < L0_MM
    thirds = np.array_split(read_png(out / "comparison_3us.png"), 3, axis=1)

    def has(panel, color):
        return bool(has_color(panel, color).any())

    assert has(thirds[0], FE_COLORS[0]) and not has(thirds[0], PARTICLE_COLORS[0])
    assert has(thirds[1], PARTICLE_COLORS[0]) and not has(thirds[1], FE_COLORS[0])
    assert has(thirds[2], FE_COLORS[0])


# -- demos/demo_rod_target.py --------------------------------------------------------------
#: The plate case: fe, sph and coupled at 2.5 mm cells (128 triangles / 64 particles) to
#: 4 µs, seconds, not the paper's resolution.
ROD_TIMES = (2e-6, 4e-6)
ROD_ARGS = ["rod-plate", "--cell-size", "2.5e-3", "--times", *map(repr, ROD_TIMES),
            "--quiet"]
ROD_HISTORY_COLUMNS = ("time", "kinetic", "total", "momentum_y", "tip_z", "rear_z",
                       "rod_length", "penetration", "tip_velocity")


@pytest.fixture(scope="module")
def plate_run(tmp_path_factory):
    out = Path(COMM.bcast(str(tmp_path_factory.mktemp("rod_plate")), root=0))
    summary = fesph([*ROD_ARGS, "--out", str(out)])
    COMM.barrier()  # rank 0 has written the files
    return out, summary


def test_rod_summary_and_histories(plate_run):
    """Each method ran to the last figure time; its summary and history hold the rod's
    measures and the run's wall and compile times; the rod is in the plate and shorter at
    4 µs than at 2 µs. Energy: FE and coupled balance within 2 % (central differences,
    booked contact work and erosion); the 64-particle SPH run within 10 % (at 2.5 mm
    spacing the particles are 1/4 of the rod radius — its balance tightens with
    resolution, see the README's table)."""
    out, summary = plate_run
    assert summary["case"] == "plate"
    assert set(summary["methods"]) == {"fe", "sph", "coupled"}
    for method, r in summary["methods"].items():
        assert r["ranks"] == COMM.size
        assert r["end_time_s"] == pytest.approx(ROD_TIMES[-1], rel=1e-9)
        assert_times(r)
        at2, at4 = r["at"]["2us"], r["at"]["4us"]
        assert 0.0 < at2["penetration"] < at4["penetration"] < 20.0, method  # mm
        assert at4["rod_length"] < at2["rod_length"] < 20.0 + 1e-6, method
        assert at4["tip_velocity"] < 0.0, method  # still going in
        limit = 0.10 if method == "sph" else 0.02
        assert 0.0 <= r["energy_error"] < limit, method
        if method == "sph":
            assert at2["particles"] == at4["particles"] == r["n_points_at_start"]
        elif method == "fe":
            assert at4["particles"] == 0
        if COMM.rank == 0:
            with open(out / f"history_{method}.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            assert rows, method
            missing = [c for c in ROD_HISTORY_COLUMNS if c not in rows[0]]
            assert not missing, f"{method}: history lacks {missing}"
            for row in rows:
                assert all(math.isfinite(float(row[c])) for c in ROD_HISTORY_COLUMNS), row
            # Momentum along z (no wall): FE keeps it to round-off. Axisymmetric SPH does
            # not: its pair forces m_i m'_j ∇W (m' = m/2πr) are not antisymmetric when
            # r_i ≠ r_j, and mirror particles return no reaction — a known drift of the
            # planar-volume form (ALGORITHM.md §3.2 [choice]), ~6 % here (README).
            pz = np.array([float(row["momentum_y"]) for row in rows])
            drift = np.abs(pz - pz[0]).max() / abs(pz[0])
            assert drift < (1e-9 if method == "fe" else 0.1), (method, drift)
    if COMM.rank == 0:
        assert json.loads((out / "summary.json").read_text()) == summary
        for method in summary["methods"]:  # a ParaView series per method
            pv = out / f"paraview_{method}"
            assert (pv / "fe.xdmf").stat().st_size > 0, method
            assert (pv / "particles.xdmf").is_file() == (method != "fe"), method


def test_rod_figures_show_each_discretisation(plate_run):
    """fe figures hold only cell colours, sph figures only particle colours, both bodies
    (rod light, plate dark); the coupled figure at 4 µs holds cells and particles, the
    particles near the axis (the image's middle column: the figure mirrors r → −r)."""
    out, summary = plate_run
    if COMM.rank != 0:
        return
    for t in ROD_TIMES:
        tag = f"{t * 1e6:.0f}us"
        fe = read_png(out / f"fe_{tag}.png")
        assert has_color(fe, FE_COLORS[0]).any() and has_color(fe, FE_COLORS[1]).any()
        assert not (has_color(fe, PARTICLE_COLORS[0]).any()
                    or has_color(fe, PARTICLE_COLORS[1]).any())
        sph = read_png(out / f"sph_{tag}.png")
        assert (has_color(sph, PARTICLE_COLORS[0]).any()
                and has_color(sph, PARTICLE_COLORS[1]).any())
        assert not (has_color(sph, FE_COLORS[0]).any() or has_color(sph, FE_COLORS[1]).any())
    coupled = read_png(out / "coupled_4us.png")
    assert summary["methods"]["coupled"]["at"]["4us"]["particles"] > 0
    assert has_color(coupled, FE_COLORS[0]).any() and has_color(coupled, FE_COLORS[1]).any()
    particle = has_color(coupled, PARTICLE_COLORS[0]) | has_color(coupled, PARTICLE_COLORS[1])
    assert particle.any()
    cols = np.flatnonzero(particle.any(axis=0))
    width = coupled.shape[1]
    assert abs(0.5 * (cols.min() + cols.max()) - 0.5 * width) < 0.1 * width


def test_rod_comparison_panels(plate_run):
    """One side-by-side figure per figure time, fe | sph | coupled from left to right."""
    out, _ = plate_run
    if COMM.rank != 0:
        return
    for t in ROD_TIMES:
        img = read_png(out / f"comparison_{t * 1e6:.0f}us.png")
        fe, sph, coupled = np.array_split(img, 3, axis=1)
        assert has_color(fe, FE_COLORS[1]).any() and not has_color(fe, PARTICLE_COLORS[1]).any()
        assert has_color(sph, PARTICLE_COLORS[1]).any() and not has_color(sph, FE_COLORS[1]).any()
        assert has_color(coupled, FE_COLORS[1]).any()


def test_rod_half_space_case_runs(tmp_path):
    """The §4.3 case (4 km/s into a thick block, graded cells) with the coupled method,
    coarse and 1 µs: cells converted to particles near the impact point, the rod went in,
    energy within 2 %."""
    out = Path(COMM.bcast(str(tmp_path), root=0))
    summary = fesph(["half-space", "--method", "coupled", "--cell-size", "2e-3", "--times",
                     "1e-6", "--quiet", "--out", str(out)])
    r = summary["methods"]["coupled"]
    assert_times(r)
    assert r["at"]["1us"]["penetration"] > 0.0
    assert r["at"]["1us"]["particles"] > 0
    assert r["energy_error"] < 0.02


def test_rod_demo_restarted_from_a_checkpoint(tmp_path):
    """The coupled rod on the plate with --checkpoint-every 1.5 µs, then again with --restart
    from its first checkpoint: the measures at the figure time after the checkpoint (4 µs),
    the steps, the end and the energy error are the same bits (in-process on every rank:
    serially, and on 2 ranks under the parallel suite)."""
    base = Path(COMM.bcast(str(tmp_path), root=0))
    args = [*ROD_ARGS, "--method", "coupled", "--paraview", "0"]
    first = fesph([*args, "--checkpoint-every", "1.5e-6", "--out", str(base / "a")])
    saved = sorted((base / "a" / "checkpoints").glob("coupled_*.pkl"))
    assert len(saved) == 2, saved  # at 1.5 and 3 µs
    again = fesph([*ROD_ARGS, "--paraview", "0", "--restart", str(saved[1]), "--out",
                   str(base / "b")])
    a, b = first["methods"]["coupled"], again["methods"]["coupled"]
    assert b["restart"] == str(saved[1]) and list(again["methods"]) == ["coupled"]
    assert list(b["at"]) == ["4us"] and b["at"]["4us"] == a["at"]["4us"]
    for k in ("status", "steps", "end_time_s", "energy_error", "booked_J"):
        assert b[k] == a[k], k
