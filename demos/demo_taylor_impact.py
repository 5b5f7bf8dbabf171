# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
#       format_version: '1.5'
# ---

# # Taylor impact: a steel bar onto a rigid wall (Wang, Wang & Bian 2007, §4.1)
#
# A steel bar (D₀ = 7.6 mm, L₀ = 25.4 mm) hits a rigid, frictionless wall at 221 m/s. With
# the coupled method (the default) every cell starts as a finite element; cells at the wall
# whose plastic strain passes 0.5 become SPH particles. The model is axisymmetric: x[0] = r,
# x[1] = z, the wall is the plane z = 0. The run goes on until the bar has come to rest
# (kinetic energy below 1 % of its initial value) and then reports Table 1's measures: the
# final length L, the impact-face diameter D and the diameter W at 0.2 L₀ from the wall.
#
# Run: `python3 demos/demo_taylor_impact.py --method coupled --resolution 1`; its options
# are those of `fesph run taylor` (`--help`), which runs the same functions. Under MPI:
# `mpirun -n 2 python3 demos/demo_taylor_impact.py`. In a notebook (jupytext) the values
# below stand.

# +
import sys

from mpi4py import MPI

from fesph_fenicsx import cli, runs
from fesph_fenicsx.cases import TAYLOR_V0
from fesph_fenicsx.output import check_writable

# -

# ## Parameters (SI units)
#
# The scene and the run: the method, the mesh (refinements of the paper's 7 × 47 quads, each
# split into two triangles: 658 triangles of 0.54 mm at resolution 1), the impact speed, an
# upper bound of the simulated time (the run stops earlier once the bar is at rest) and the
# Courant number. Then the outputs: ParaView frames over the end time, the output folder.

case = {"method": "coupled", "resolution": 1, "velocity": TAYLOR_V0, "end_time": 150e-6,
        "cfl": 0.5, "rest_fraction": 0.01}
outputs = {"out": "out_taylor_impact", "paraview": 25, "paraview_every": None,
           "checkpoint_every": None, "quiet": False}
if __name__ == "__main__":  # a script: the command line sets them
    args = cli.demo_arguments("taylor", prog="demo_taylor_impact.py")
    if args is not None:
        case, outputs = cli.case_options(args), {**outputs, **cli.output_options(args)}

# ## The simulation
#
# `taylor_simulation` meshes the bar (gmsh, `meshes/taylor_bar.geo`), makes the scene (the
# bar's material, its initial velocity, the axis as a symmetry line, the wall z = 0) and the
# `Simulation`; pure SPH gets the paper's 10 × 63 particle lattice. Every call is collective:
# under MPI each rank holds its part of the mesh.

comm = MPI.COMM_WORLD
cli.quiet_console(comm)  # FFCx's compiler lines off; says so when kernels compile
out_dir = check_writable(comm, outputs["out"])  # fails now, not after the run
sim = runs.taylor_simulation(comm, **case)

# ## The run with its outputs
#
# `drive` runs to the end and writes as it goes: `history.csv` (energies, momentum, the bar's
# length and rear-face velocity), a ParaView series (`fe.xdmf`, `particles.xdmf`: from t = 0
# to the end, wherever the run ends), and deformation figures at the paper's 10 and 40 µs.
# Ctrl-C stops it cleanly: the files are closed and the summary says "interrupted".

frames = runs.outputs_for(out_dir, sim.settings.end_time, outputs["paraview"],
                          outputs["paraview_every"], figure_times=runs.TAYLOR_FIGURE_TIMES,
                          checkpoint_every=outputs["checkpoint_every"],
                          quiet=outputs["quiet"])
record = runs.drive(sim, frames)

# ## Table 1's measures
#
# L, D and W from the outline of the deformed bar (cells and particles), the particle counts
# at the figure times, how the run ended and what it cost: `summary.json`, then the final
# deformation figure.

summary = runs.taylor_summary(record, case)
runs.finish(record, summary, outputs["quiet"], final_figure="deformation_final.png")

if __name__ == "__main__":
    sys.exit(cli.exit_status(summary["status"], summary["signal"] or 0))
