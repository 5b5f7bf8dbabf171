# # A tungsten rod into a steel target (Wang, Wang & Bian 2007, §4.2 and §4.3)
#
# A tungsten-alloy rod (L = 20 mm, D = 10 mm) hits a steel target, axisymmetric (x[0] = r,
# x[1] = z, the target's surface is z = 0):
#
# - `--case plate` (§4.2): a 10 mm plate at 1.5 km/s, figures at 3 and 10 µs. The paper runs
#   it with FE (erosion, 2 048 triangles), SPH (1 024 particles) and coupled (800 triangles):
#   the defaults below give exactly those counts.
# - `--case half_space` (§4.3): a thick ("semi-infinite") block at 4 km/s, figures at 5, 10
#   and 20 µs, SPH against coupled.
#
# Every method runs the same scene; each writes its deformation figures at the paper's times
# (FE cells and particles in one picture, rod light, target dark), a history CSV with the
# rod's tip, rear, length and the penetration depth, a ParaView series (OUT/paraview_<method>/)
# and a summary; the methods are then drawn side by side at each figure time (the paper's
# layout).
#
# Run: `python3 demos/demo_rod_target.py --case plate` (see `--help`; also under `mpirun`).

# +
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from mpi4py import MPI

from fesph_fenicsx import InstabilityError, Settings, Simulation, cli
from fesph_fenicsx.cases import rod_target_lattice, rod_target_scene
from fesph_fenicsx.jit import compile_seconds
from fesph_fenicsx.measures import rod_target_measures
from fesph_fenicsx.output import (
    HistoryCSV,
    ParaViewWriter,
    Progress,
    check_writable,
    save_comparison_png,
    save_deformation_png,
    snapshot,
)

# -
# ## Parameters (SI units)

# +
CASES = {
    "plate": {
        "methods": ("fe", "sph", "coupled"),
        "figure_times": (3e-6, 10e-6),
        # cell size (m) per method: the paper's 2 048 / 1 024 / 800 points
        "cell_size": {"fe": 0.625e-3, "sph": 0.625e-3, "coupled": 1.0e-3},
    },
    "half_space": {
        "methods": ("sph", "coupled"),
        "figure_times": (5e-6, 10e-6, 20e-6),
        "cell_size": {"fe": 0.3e-3, "sph": 0.45e-3, "coupled": 0.3e-3},
    },
}
# -


def run_one(comm, args, method: str | None, cell_size: float | None, figure_times,
            out_dir: Path) -> tuple[dict, dict]:
    """One method (None: the run of the checkpoint ``args.restart``): the run, its figures
    and history. Returns its summary and, per figure time, a snapshot of what the figures
    draw (for the side-by-side panels)."""
    quiet, n_paraview = args.quiet, args.paraview
    if args.restart:
        sim = Simulation.restart(args.restart, comm, history_measures=rod_target_measures)
        method = sim.settings.method
    else:
        scene = rod_target_scene(comm, args.case, cell_size, v0=args.velocity)
        lattice = rod_target_lattice(args.case, cell_size) if method == "sph" else None
        sim = Simulation(scene, Settings(method=method, end_time=max(figure_times),
                                         rest_fraction=None, lattice=lattice,
                                         sph_energy=args.sph_energy),
                         history_measures=rod_target_measures)
    end_time = sim.settings.end_time
    at, shots = {}, {}
    pending = [t for t in figure_times if t > sim.t]
    every = args.checkpoint_every or math.inf
    next_checkpoint = [sim.t + every]
    writer = None
    if n_paraview:  # one series per method: OUT/paraview_<method>/fe.xdmf, particles.xdmf
        writer = ParaViewWriter(comm, out_dir / f"paraview_{method}", sim.fe,
                                sim.output_particles())
    pv = {"next": 0.0, "dt": end_time / n_paraview if n_paraview else None}
    if writer is not None:  # the first frame: the state at the start
        writer.write(sim.t)
        pv["next"] = sim.t + pv["dt"]
    history = HistoryCSV(out_dir / f"history_{method}.csv", comm)  # written as the run goes

    def outputs(sim: Simulation) -> None:
        history.update(sim.history)
        if writer is not None and sim.t >= pv["next"] * (1 - 1e-9):
            writer.particles = sim.output_particles()
            writer.write(sim.t)
            while pv["next"] <= sim.t * (1 + 1e-9):
                pv["next"] += pv["dt"]
        while pending and sim.t >= pending[0] * (1 - 1e-9):
            t_fig = pending.pop(0)
            label = f"{method}, t = {sim.t * 1e6:.1f} us"
            save_deformation_png(out_dir / f"{method}_{t_fig * 1e6:.0f}us.png", sim.fe,
                                 sim.output_particles(), label)
            at[t_fig] = {"particles": sim.particles.n, **rod_target_measures(sim)}
            shots[t_fig] = (label, *snapshot(sim.fe, sim.output_particles()))
        if sim.t >= next_checkpoint[0]:
            sim.checkpoint(out_dir / "checkpoints" / f"{method}_t{sim.t * 1e6:010.4f}us.pkl")
            next_checkpoint[0] += every

    progress = Progress(comm, end_time, enabled=False if quiet else None)
    t0, c0 = time.perf_counter(), compile_seconds()
    stopped = None  # the message of a run stopped as unstable
    with progress:
        try:
            sim.run(callback=lambda s: (progress.update(s), outputs(s)))
        except InstabilityError as err:  # (raised alike on every rank)
            stopped = str(err)
    # the time loop's wall time without the kernels compiled in it (none after set-up)
    compiled = comm.allreduce(compile_seconds() - c0, op=MPI.MAX)
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX) - compiled
    if writer is not None:
        if stopped is None and sim.t > writer.times[-1]:  # the last frame: the end
            writer.particles = sim.output_particles()
            writer.write(sim.t)
        writer.close()
    history.update(sim.history)
    history.close()
    summary = {
        "method": method, "cell_size_m": cell_size,
        "restart": str(args.restart) if args.restart else None,
        "n_cells": comm.allreduce(int(sim.fe.n_cells)),
        "n_points_at_start": (sim.particles.n if method == "sph"
                              else comm.allreduce(int(sim.fe.n_cells))),
        "at": {f"{t * 1e6:.0f}us": {k: (1e3 * v if k in ("tip_z", "rear_z", "rod_length",
                                                          "penetration") else v)
                                    for k, v in m.items()} for t, m in at.items()},
        "status": "unstable" if stopped else sim.status, "stopped": stopped,
        "signal": sim.interrupted_by or None, "steps": sim.n, "end_time_s": sim.t,
        "wall_time_s": wall,
        "compile_time_s": compiled,
        "energy_error": sim.energy_error(), "ranks": comm.size,
        "booked_J": {k: float(v) for k, v in sorted(sim.booked_totals().items())},
    }
    if comm.rank == 0 and not quiet and stopped is None:
        print(f"{args.case} / {method}: {wall:.1f} s, {sim.n} steps")
        print(sim.timers.table(wall))
    return summary, shots


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="A tungsten rod into a steel plate (§4.2) or "
                                "half-space (§4.3) of Wang, Wang & Bian 2007; writes "
                                "OUT/summary.json, histories, figures and ParaView series")
    p.add_argument("--case", default="plate", choices=sorted(CASES))
    p.add_argument("--methods", nargs="+", choices=["fe", "sph", "coupled"],
                   help="default: the paper's methods for the case")
    p.add_argument("--cell-size", type=cli.positive("m"), help="m, for every method "
                   "(default: the paper's resolution per method)")
    p.add_argument("--velocity", type=cli.positive("m/s"),
                   help="impact speed, m/s (default: the case's, 1500 or 4000)")
    p.add_argument("--times", type=cli.end_time, nargs="+", help="figure times, s (default: "
                   "the paper's); the runs end at the last one")
    p.add_argument("--out", type=Path, help="default: out_rod_<case>")
    p.add_argument("--checkpoint-every", type=cli.end_time, metavar="DT",
                   help="s of simulated time between checkpoints of each method's run "
                   "(OUT/checkpoints/)")
    p.add_argument("--restart", type=Path, metavar="PATH",
                   help="continue the run saved in this checkpoint (its method and end "
                   "time; pass the same --case and --cell-size); no other method runs")
    p.add_argument("--paraview", type=int, default=10,
                   help="ParaView outputs per method over the run (0: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or tables")
    # The particles' energy from σ:D: with the pairwise rate (the Taylor default) the
    # coupled half-space run collapses at 6.4 µs (benchmarks/MEASUREMENTS.md).
    p.add_argument("--sph-energy", choices=["pairwise", "constitutive"],
                   default="constitutive", help="Settings.sph_energy (default: constitutive)")
    args = cli.parse(p, argv)
    if args.paraview < 0:
        p.error(f"argument --paraview: must be >= 0, got {args.paraview}")
    comm = MPI.COMM_WORLD
    cli.quiet_console(comm)
    case = CASES[args.case]
    out_dir = check_writable(comm, args.out or Path(f"out_rod_{args.case}"))
    times = tuple(sorted(args.times or case["figure_times"]))
    methods = (None,) if args.restart else tuple(args.methods or case["methods"])

    results, shots = {}, {}
    for method in methods:
        size = None if args.restart else args.cell_size or case["cell_size"][method]
        summary, shot = run_one(comm, args, method, size, times, out_dir)
        method = summary["method"]
        results[method], shots[method] = summary, shot
        if summary["status"] == "interrupted":
            break  # (the methods not run yet are left out)
    methods = tuple(results)
    # The methods side by side at each figure time (the paper's layout).
    for t in times:
        panels = [shots[m][t] for m in methods if t in shots[m]]
        if panels:
            save_comparison_png(out_dir / f"comparison_{t * 1e6:.0f}us.png", panels)
    worst = max(results.values(), key=lambda r: cli.exit_status(r["status"], r["signal"] or 0))
    summary = {"case": args.case, "figure_times_s": list(times), "sph_energy": args.sph_energy,
               "status": worst["status"], "signal": worst["signal"], "methods": results}
    if comm.rank == 0:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        if not args.quiet:
            print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    result = main()
    sys.exit(cli.exit_status(result["status"], result["signal"] or 0))
