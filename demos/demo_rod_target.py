# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
#       format_version: '1.5'
# ---

# # A tungsten rod into a steel target (Wang, Wang & Bian 2007, §4.2 and §4.3)
#
# A tungsten-alloy rod (L = 20 mm, D = 10 mm) hits a steel target, axisymmetric (x[0] = r,
# x[1] = z, the target's surface is z = 0):
#
# - case `plate` (§4.2): a 10 mm plate at 1.5 km/s, figures at 3 and 10 µs. The paper runs
#   it with FE (erosion, 2 048 triangles), SPH (1 024 particles) and coupled (800 triangles):
#   the defaults below give exactly those counts.
# - case `half_space` (§4.3): a thick ("semi-infinite") block at 4 km/s, figures at 5, 10
#   and 20 µs, SPH against coupled.
#
# Every method runs the same scene; each writes its deformation figures at the paper's times
# (FE cells and particles in one picture, rod light, target dark), a history CSV with the
# rod's tip, rear, length and the penetration depth, a ParaView series (OUT/paraview_<method>/)
# and a summary; the methods are then drawn side by side at each figure time (the paper's
# layout).
#
# Run: `python3 demos/demo_rod_target.py` (the plate) or `python3 demos/demo_rod_target.py
# half-space`; the options are those of `fesph run rod-plate` (`--help`), which runs the
# same functions. Also under `mpirun`.

# +
import sys

from mpi4py import MPI

from fesph_fenicsx import cli, runs

# -

# ## Parameters (SI units)
#
# The case, its methods (`None`: the paper's), the figure times (`None`: the paper's; the
# runs end at the last) and the scene's options: the cell size per method (`None`: the
# paper's resolution), the impact speed (`None`: the case's). Then the outputs.

case = {"case": "plate", "methods": None, "times": None, "cfl": 0.5}
outputs = {"out": None, "paraview": 10, "checkpoint_every": None, "quiet": False}
if __name__ == "__main__":  # a script: the command line sets them
    target = sys.argv.pop(1) if sys.argv[1:2] in (["rod-plate"], ["half-space"]) else None
    args = cli.demo_arguments(target or "rod-plate", prog="demo_rod_target.py [half-space]")
    if args is not None:
        case, outputs = cli.case_options(args), {**outputs, **cli.output_options(args)}

# ## The runs, the figures and the summary
#
# `rod_target` runs each method in turn (`rod_method`: it meshes the scene with gmsh,
# `meshes/rod_plate.geo`, pure SPH on a regular particle lattice, runs it to the last figure
# time and writes that method's outputs as it goes), then draws the methods side by side at
# each figure time (`comparison_<t>us.png`) and writes `summary.json`: per method the rod's
# tip, rear, length, penetration and velocities at the figure times (mm, m/s), the run's
# cost and its energy balance. A run interrupted (Ctrl-C) ends the loop: the methods not run
# yet are left out.

comm = MPI.COMM_WORLD
cli.quiet_console(comm)
summary = runs.rod_target(comm, **outputs, **case)

if __name__ == "__main__":
    sys.exit(cli.exit_status(summary["status"], summary["signal"] or 0))
