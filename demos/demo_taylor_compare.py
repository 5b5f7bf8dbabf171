# # Taylor impact, three methods side by side (the paper's Figs. 7–8 layout)
#
# The same scene as `demo_taylor_impact.py` run with `fe`, `sph` (the paper's 10 × 63
# particle lattice) and `coupled`, stopped at the same time, drawn side by side with common
# axes, and their Table 1 measures at that time written to `OUT/compare.json`.
#
# Run: `python3 demos/demo_taylor_compare.py --time 40e-6` (also under `mpirun`).

# +
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mpi4py import MPI

from fesph_fenicsx import Settings, Simulation, cli
from fesph_fenicsx.cases import TAYLOR_L0, taylor_scene
from fesph_fenicsx.measures import gather_boundary_edges, taylor_measures
from fesph_fenicsx.output import check_writable, save_comparison_png

# -
# ## Parameters (SI units)

# +
t_compare = 40e-6  # s, the paper's later figure time
methods = ("fe", "sph", "coupled")
out = Path("out_taylor_compare")
# -


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="fe / sph / coupled Taylor impact side by side")
    p.add_argument("--time", type=cli.end_time, default=t_compare, help="s")
    p.add_argument("--out", type=Path, default=out, help="output folder")
    args = cli.parse(p, argv)
    comm = MPI.COMM_WORLD
    cli.quiet_console(comm)
    out_dir = check_writable(comm, args.out)  # fails now, not after the runs

    panels, table = [], {}
    for method in methods:
        lattice = {0: (10, 63)} if method == "sph" else None
        sim = Simulation(taylor_scene(comm, 1),
                         Settings(method=method, end_time=args.time, rest_fraction=None,
                                  lattice=lattice))
        sim.run()
        P = sim.particles
        m = taylor_measures(gather_boundary_edges(sim.fe), 0.0, TAYLOR_L0,
                            points=P.x if P.n else None,
                            point_radius=float(sim.particle_radius().mean()) if P.n else 0.0)
        table[method] = {"L_mm": 1e3 * m["L"], "D_mm": 1e3 * m["D"], "W_mm": 1e3 * m["W"],
                         "n_particles": P.n, "energy_error": sim.energy_error()}
        panels.append((f"{method}, t = {sim.t * 1e6:.0f} us", sim.fe, sim.output_particles()))
    save_comparison_png(out_dir / f"comparison_{args.time * 1e6:.0f}us.png", panels)
    if comm.rank == 0:
        (out_dir / "compare.json").write_text(json.dumps(table, indent=2))
        print(json.dumps(table, indent=2))
    return table


if __name__ == "__main__":
    main()
