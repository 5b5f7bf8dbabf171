"""The Taylor impact of §4.1 (ALGORITHM.md §7) with the three methods, to rest: Table 1's
L, D, W against the paper and between methods, under refinement, and serial vs mpirun.

The runs come from conftest's session-scoped ``taylor`` fixture (each run once per
session): ``taylor("fe")`` the 658-triangle mesh, ``taylor("sph")`` the paper's 10 × 63 =
630-particle lattice, ``taylor("coupled")`` the 658 triangles converting into particles;
``taylor(m, 2)`` one refinement (2× in each direction), ``taylor(m, serial=True)`` the same
run on COMM_SELF under mpirun.

An independent calculation of the stated model (elastic–perfectly plastic, no hardening)
gives L ≈ 18.9 mm, about 5 % short of the paper's 19.8 mm, so 19.8 is not expected exactly;
D and W scatter by ±10 % with the triangulation and the foot measure (ALGORITHM.md §7).
"""

from __future__ import annotations

import math

import pytest
from conftest import TAYLOR_LATTICE, assert_close, run_taylor, skip_unless_parallel
from mpi4py import MPI


def assert_ran_to_rest(r: dict) -> None:
    """The run stopped without error before its end time, at rest (KE < 1 % of KE₀)."""
    assert r["error"] is None, r["error"]
    assert r["t"] < r["end_time"] and r["ke_fraction"] < 0.01, r


# -- FE (erosion), 658 triangles -----------------------------------------------------------
def test_taylor_fe_paper_resolution(taylor):
    """L within 6 % of the paper's 19.8 mm. D and W are tested against bands that span
    the paper's coupled values and the experiment (D 12.0–13.7, W 8.4–8.6 mm) widened by the
    ±10 % by which the independent calculation scatters with mesh and foot measurement
    (D 13.7–15.8, W 8.3–8.8): D in [10.8, 16.0] mm, W in [7.5, 9.5] mm. Energy balance
    within 1 %."""
    r = taylor("fe")
    assert_ran_to_rest(r)
    assert r["particles"] == 0, r
    assert abs(r["L"] / 19.8 - 1) < 0.06, r
    assert 10.8 <= r["D"] <= 16.0, r
    assert 7.5 <= r["W"] <= 9.5, r
    assert r["energy_error"] < 0.01, r


@pytest.mark.slow
def test_taylor_fe_refinement(taylor):
    """L, D and W measured from the outline change by less than 5 % under one refinement
    (2× in each direction, 2 632 triangles)."""
    coarse, fine = taylor("fe"), taylor("fe", 2)
    assert_ran_to_rest(fine)
    for k in ("L", "D", "W"):
        assert abs(fine[k] / coarse[k] - 1) < 0.05, (k, coarse, fine)


def test_taylor_fe_parallel_equals_serial(taylor):
    """Under mpirun the distributed run equals a serial run of the same scene (each rank
    repeats it on COMM_SELF) within 0.5 % on L, D, W."""
    skip_unless_parallel()
    assert_close(taylor("fe"), taylor("fe", serial=True), rel_tol=5e-3)


# -- pure SPH, the paper's 630 particles ---------------------------------------------------
def test_taylor_sph_paper_resolution(taylor):
    """630 particles (10 × 63, the paper's SPH run) come to rest with the paper's shape.

    L within 7.5 % of the paper's SPH 19.8 mm: the independent calculation of this model
    gives 18.5–18.8 mm with SPH and ≈ 18.9 mm with FE (ALGORITHM.md §3.2, §7), 5–7 % short.
    D and W in bands spanning the paper's SPH (11.3 / 9.2 mm) and the experiment
    (13.7 / 8.6 mm) widened by 10 %: D in [10.2, 15.1], W in [7.7, 10.1] mm. Energy
    balance within 2 %. The comparison with FE is :func:`test_taylor_sph_length_vs_fe`."""
    r = taylor("sph")
    assert r["particles"] == TAYLOR_LATTICE[0] * TAYLOR_LATTICE[1] == 630, r
    assert r["active_cells"] == 0, r
    assert_ran_to_rest(r)
    assert abs(r["L"] / 19.8 - 1) < 0.075, r
    assert 10.2 <= r["D"] <= 15.1, r
    assert 7.7 <= r["W"] <= 10.1, r
    assert r["energy_error"] < 0.02, r


def test_taylor_sph_length_vs_fe(taylor):
    """L of the 630-particle run within 3 % of the project's FE result at the paper's
    resolution: the same model in two discretisations, which differ by the particles'
    half-spacing at the top and the foot's shape (a thin margin: measured +2.93 %,
    benchmarks/MEASUREMENTS.md)."""
    r, fe = taylor("sph"), taylor("fe")
    assert abs(r["L"] / fe["L"] - 1) < 0.03, (r, fe)


def test_taylor_sph_one_particle_per_cell(taylor):
    """One particle per triangle of the paper's 658-cell mesh (the irregular set that
    conversion makes, not a lattice) runs to rest, with L within 3 % of the 630-particle
    lattice run (issue 17; measured −0.3 %: 19.45 against 19.51 mm, energy error 4.6 %
    against the lattice's 1.3 %), and D, W within 5 % of it (measured +0.2 %, −1.7 %)."""
    cells, lattice = taylor("sph", per_cell=True), taylor("sph")
    assert cells["particles"] == 658, cells
    assert_ran_to_rest(cells)
    assert abs(cells["L"] / lattice["L"] - 1) < 0.03, (cells, lattice)
    for k in ("D", "W"):
        assert abs(cells[k] / lattice[k] - 1) < 0.05, (k, cells, lattice)


@pytest.mark.slow
def test_taylor_sph_refinement(taylor):
    """2 520 particles (20 × 126) run to rest without blowing up (the collapse of the time
    step stops a blow-up with an InstabilityError, reported as the run's error), and L, D,
    W change by less than 5 % from the 630-particle run (the FE run changes D and W by less
    than that under the same refinement)."""
    coarse, fine = taylor("sph"), taylor("sph", 2)
    assert fine["particles"] == 4 * coarse["particles"], fine
    assert_ran_to_rest(fine)
    for k in ("L", "D", "W"):
        assert abs(fine[k] / coarse[k] - 1) < 0.05, (k, coarse, fine)


def test_taylor_sph_parallel_equals_serial(taylor):
    """Under mpirun the run on COMM_WORLD equals a serial run (each rank repeats it on
    COMM_SELF) within 0.5 % on L, D, W; only the gathering of the FE cells the lattice is
    tested against and the split of the pair sums differ, so they should agree far closer."""
    skip_unless_parallel()
    assert_close(taylor("sph"), taylor("sph", serial=True), rel_tol=5e-3)


# -- coupled, 658 triangles ----------------------------------------------------------------
def test_taylor_coupled_paper_resolution(taylor):
    """The coupled Taylor bar (658 triangles) runs to rest with the FE region intact.

    L within 7.5 % of the paper's 19.8 mm and within 3 % of this project's FE run of the
    same scene (the conversion should change the outline only near the foot). D in
    [10.8, 15.1] mm and W in [7.6, 9.5] mm: the paper's coupled 12.0 / 8.4 and the
    experiment's 13.7 / 8.6 mm, widened by 10 % (the scatter of D and W with the
    triangulation and the foot measure). Energy balance within 2 %; cells converted, cells
    left, none inverted."""
    r, fe = taylor("coupled"), taylor("fe")
    assert_ran_to_rest(r)
    assert abs(r["L"] / 19.8 - 1) < 0.075, r
    assert abs(r["L"] / fe["L"] - 1) < 0.03, (r, fe)
    assert 10.8 <= r["D"] <= 15.1, r
    assert 7.6 <= r["W"] <= 9.5, r
    assert r["energy_error"] < 0.02, r
    assert r["particles"] > 0 and r["active_cells"] > 0, r
    assert r["particles"] + r["active_cells"] == 658, r  # one particle per converted cell
    assert r["min_area"] > 0.0, r


def test_taylor_coupled_parallel_equals_serial(taylor):
    """Under mpirun the distributed coupled run equals a serial run of the same scene (each
    rank repeats it on COMM_SELF): L, D, W within 1 % and the particle count within 10 %.
    Conversion is a threshold on ε̄ᵖ, so round-off in the summation order can flip a cell's
    conversion by a step or two; the outline then moves by much less than a cell."""
    skip_unless_parallel()
    par, ser = taylor("coupled"), taylor("coupled", serial=True)
    assert par["error"] is None and ser["error"] is None, (par["error"], ser["error"])
    assert_close(par, ser, rel_tol=0.01)
    assert math.isclose(par["particles"], ser["particles"], rel_tol=0.10), (par, ser)


def test_taylor_coupled_runs_repeat_bit_for_bit(taylor):
    """Runs are deterministic: a second coupled run to rest on a scene meshed anew (gmsh,
    DOLFINx, conversions, ghosts, slide lines) ends with the same bits in every measure,
    step count and particle count, serially (under mpirun: each rank on COMM_SELF) and, under
    mpirun, with the same number of ranks (the same partition: _dolfinx's module docstring)."""
    keys = ("L", "D", "W", "t", "steps", "particles", "active_cells", "energy_error")
    comms = [MPI.COMM_SELF] + ([MPI.COMM_WORLD] if MPI.COMM_WORLD.size > 1 else [])
    for comm in comms:
        first = taylor("coupled", serial=comm.size == 1 and MPI.COMM_WORLD.size > 1)
        again = run_taylor(comm, "coupled")
        assert {k: again[k] for k in keys} == {k: first[k] for k in keys}, comm.size
