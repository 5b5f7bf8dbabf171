# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
#       format_version: '1.5'
# ---

# # Taylor impact, three methods side by side (the paper's Figs. 7–8 layout)
#
# The same scene as `demo_taylor_impact.py` run with `fe`, `sph` (the paper's 10 × 63
# particle lattice) and `coupled`, stopped at the same time, drawn side by side with common
# axes, and their Table 1 measures at that time written to `OUT/compare.json`.
#
# Run: `python3 demos/demo_taylor_compare.py --time 40e-6` (also under `mpirun`).

# +
import argparse
import json
from pathlib import Path

from mpi4py import MPI

from fesph_fenicsx import cli, runs
from fesph_fenicsx.output import check_writable, save_comparison_png

# -

# ## Parameters (SI units)

t_compare = 40e-6  # s, the paper's later figure time
methods = ("fe", "sph", "coupled")
out = Path("out_taylor_compare")
if __name__ == "__main__" and not cli.in_notebook():  # a script: the command line sets them
    p = argparse.ArgumentParser(description="fe / sph / coupled Taylor impact side by side")
    p.add_argument("--time", type=cli.end_time, default=t_compare,
                   help="s, the time of the comparison (default 40e-6)")
    p.add_argument("--out", type=Path, default=out, help="output folder")
    args = cli.parse(p)
    t_compare, out = args.time, args.out

# ## The three runs
#
# Each method's run of the same bar to the same time, its Table 1 measures from the
# deformed outline and a snapshot for the panels.

comm = MPI.COMM_WORLD
cli.quiet_console(comm)
out_dir = check_writable(comm, out)  # fails now, not after the runs
panels, table = [], {}
for method in methods:
    sim = runs.taylor_simulation(comm, method, end_time=t_compare, rest_fraction=None)
    record = runs.drive(sim, runs.Outputs(out_dir, paraview=None, quiet=True,
                                          history=f"history_{method}.csv"))
    m = runs.taylor_summary(record, {})
    table[method] = {k: m[k] for k in ("L_mm", "D_mm", "W_mm", "n_particles", "energy_error")}
    panels.append((f"{method}, t = {sim.t * 1e6:.0f} us", sim.fe, sim.output_particles()))

# ## The panels and the table

save_comparison_png(out_dir / f"comparison_{t_compare * 1e6:.0f}us.png", panels)
if comm.rank == 0:
    (out_dir / "compare.json").write_text(json.dumps(table, indent=2))
    print(json.dumps(table, indent=2))
