"""demos/demo_rod_target.py (the paper's §4.2 rod on a plate, §4.3 half-space), coarse and
short, in-process on every rank (serial suite: one rank; parallel suite: two).

The plate case runs fe, sph and coupled at 2.5 mm cells (128 triangles / 64 particles) to
4 µs: seconds, not the paper's resolution — the checks are on what the demo writes and on
physics that holds at any resolution (the rod goes in, gets shorter, the figures show the
right discretisation in the right colours).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx.output import FE_COLORS, PARTICLE_COLORS

COMM = MPI.COMM_WORLD
ROOT = Path(__file__).resolve().parents[1]
TIMES = (2e-6, 4e-6)
ARGS = ["--case", "plate", "--cell-size", "2.5e-3", "--times", *map(repr, TIMES), "--quiet"]
HISTORY_COLUMNS = ("time", "kinetic", "total", "momentum_y", "tip_z", "rear_z", "rod_length",
                   "penetration", "tip_velocity")


def _load_demo():
    spec = importlib.util.spec_from_file_location("demo_rod_target",
                                                  ROOT / "demos" / "demo_rod_target.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def plate_run(tmp_path_factory):
    out = Path(COMM.bcast(str(tmp_path_factory.mktemp("rod_plate")), root=0))
    summary = _load_demo().main([*ARGS, "--out", str(out)])
    COMM.barrier()  # rank 0 has written the files
    return out, summary


def _has(img: np.ndarray, color: str) -> np.ndarray:
    """Pixels of ``img`` (h, w, 3) within 0.02 of the colour '#rrggbb'."""
    rgb = np.array([int(color[k:k + 2], 16) / 255 for k in (1, 3, 5)])
    return np.abs(img - rgb).max(axis=2) < 0.02


def test_summary_and_histories(plate_run):
    """Each method ran to the last figure time; its summary and history hold the rod's
    measures; the rod is in the plate and shorter at 4 µs than at 2 µs. Energy: FE and
    coupled balance within 2 % (central differences, booked contact work and erosion); the
    64-particle SPH run within 10 % (at 2.5 mm spacing the particles are 1/4 of the rod
    radius — its balance tightens with resolution, see the README's table)."""
    out, summary = plate_run
    assert summary["case"] == "plate"
    assert set(summary["methods"]) == {"fe", "sph", "coupled"}
    for method, r in summary["methods"].items():
        assert r["ranks"] == COMM.size
        assert r["end_time_s"] == pytest.approx(TIMES[-1], rel=1e-9)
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
            missing = [c for c in HISTORY_COLUMNS if c not in rows[0]]
            assert not missing, f"{method}: history lacks {missing}"
            for row in rows:
                assert all(math.isfinite(float(row[c])) for c in HISTORY_COLUMNS), row
            # Momentum along z (no wall): FE keeps it to round-off. Axisymmetric SPH does
            # not: its pair forces m_i m'_j ∇W (m' = m/2πr) are not antisymmetric when
            # r_i ≠ r_j, and mirror particles return no reaction — a known drift of the
            # planar-volume form (ALGORITHM.md §3.2 [choice]), measured at 3.8 % (sph) and
            # 1.4 % (coupled) over 10 µs at the paper's resolution, ~6 % here (README).
            pz = np.array([float(row["momentum_y"]) for row in rows])
            drift = np.abs(pz - pz[0]).max() / abs(pz[0])
            assert drift < (1e-9 if method == "fe" else 0.1), (method, drift)
    if COMM.rank == 0:
        assert json.loads((out / "summary.json").read_text()) == summary
        for method in summary["methods"]:  # a ParaView series per method
            pv = out / f"paraview_{method}"
            assert (pv / "fe.xdmf").stat().st_size > 0, method
            assert (pv / "particles.xdmf").is_file() == (method != "fe"), method


def test_figures_show_each_discretisation(plate_run):
    """fe figures hold only cell colours, sph figures only particle colours, both bodies
    (rod light, plate dark); the coupled figure at 4 µs holds cells and particles, the
    particles near the axis (the image's middle column: the figure mirrors r → −r)."""
    import matplotlib.image

    out, summary = plate_run
    if COMM.rank != 0:
        return
    for t in TIMES:
        tag = f"{t * 1e6:.0f}us"
        fe = matplotlib.image.imread(out / f"fe_{tag}.png")[:, :, :3]
        assert _has(fe, FE_COLORS[0]).any() and _has(fe, FE_COLORS[1]).any()
        assert not (_has(fe, PARTICLE_COLORS[0]).any() or _has(fe, PARTICLE_COLORS[1]).any())
        sph = matplotlib.image.imread(out / f"sph_{tag}.png")[:, :, :3]
        assert _has(sph, PARTICLE_COLORS[0]).any() and _has(sph, PARTICLE_COLORS[1]).any()
        assert not (_has(sph, FE_COLORS[0]).any() or _has(sph, FE_COLORS[1]).any())
    coupled = matplotlib.image.imread(out / "coupled_4us.png")[:, :, :3]
    assert summary["methods"]["coupled"]["at"]["4us"]["particles"] > 0
    assert _has(coupled, FE_COLORS[0]).any() and _has(coupled, FE_COLORS[1]).any()
    particle = _has(coupled, PARTICLE_COLORS[0]) | _has(coupled, PARTICLE_COLORS[1])
    assert particle.any()
    cols = np.flatnonzero(particle.any(axis=0))
    width = coupled.shape[1]
    assert abs(0.5 * (cols.min() + cols.max()) - 0.5 * width) < 0.1 * width


def test_comparison_panels(plate_run):
    """One side-by-side figure per figure time, fe | sph | coupled from left to right."""
    import matplotlib.image

    out, _ = plate_run
    if COMM.rank != 0:
        return
    for t in TIMES:
        img = matplotlib.image.imread(out / f"comparison_{t * 1e6:.0f}us.png")[:, :, :3]
        fe, sph, coupled = np.array_split(img, 3, axis=1)
        assert _has(fe, FE_COLORS[1]).any() and not _has(fe, PARTICLE_COLORS[1]).any()
        assert _has(sph, PARTICLE_COLORS[1]).any() and not _has(sph, FE_COLORS[1]).any()
        assert _has(coupled, FE_COLORS[1]).any()


def test_half_space_case_runs(tmp_path):
    """The §4.3 case (4 km/s into a thick block, graded cells) with the coupled method,
    coarse and 1 µs: cells converted to particles near the impact point, the rod went in."""
    out = Path(COMM.bcast(str(tmp_path), root=0))
    summary = _load_demo().main(["--case", "half_space", "--methods", "coupled",
                                 "--cell-size", "2e-3", "--times", "1e-6", "--quiet",
                                 "--out", str(out)])
    r = summary["methods"]["coupled"]
    assert r["at"]["1us"]["penetration"] > 0.0
    assert r["at"]["1us"]["particles"] > 0
    assert r["energy_error"] < 0.02
