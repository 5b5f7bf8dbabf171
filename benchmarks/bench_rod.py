"""Benchmark: the rod-on-target cases (paper §4.2 plate, §4.3 half-space) per method.

Writes ``benchmarks/results_rod.md`` (and ``.json``): wall time, steps, particles,
penetration and rod length at the end, energy error, per-stage seconds; medians of
``--repeat`` rounds in one process, the methods of a case back to back in each round (so
the machine's drift hits them alike) and the coupled / SPH ratio per round.

    python3 benchmarks/bench_rod.py                  # plate to 10 us, half-space to 20 us
    python3 benchmarks/bench_rod.py --half-space-time 5e-6 --repeat 5
    mpirun -n 2 python3 benchmarks/bench_rod.py --out benchmarks/results_rod_2ranks

The scenes and resolutions are the demo's (demos/demo_rod_target.py: the paper's point
counts), with its particle energy setting (σ:D, ``sph_energy="constitutive"``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from _report import machine_meta, stage_table, title, write
from mpi4py import MPI

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import rod_target_lattice, rod_target_scene
from fesph_fenicsx.measures import rod_target_measures

HERE = Path(__file__).resolve().parent
#: method -> cell size (m) per case: the demo's, i.e. the paper's point counts
CELL_SIZE = {"plate": {"fe": 0.625e-3, "sph": 0.625e-3, "coupled": 1.0e-3},
             "half_space": {"sph": 0.45e-3, "coupled": 0.3e-3}}


def one_run(comm, case: str, method: str, end_time: float) -> dict:
    cell = CELL_SIZE[case][method]
    scene = rod_target_scene(comm, case, cell)
    lattice = rod_target_lattice(case, cell) if method == "sph" else None
    settings = Settings(method=method, end_time=end_time, rest_fraction=None,
                        lattice=lattice, sph_energy="constitutive")
    t0 = time.perf_counter()
    sim = Simulation(scene, settings)
    setup = time.perf_counter() - t0
    comm.Barrier()
    t0 = time.perf_counter()
    sim.run()
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    m = rod_target_measures(sim)
    cells = comm.allreduce(int(sim.fe.active.sum()))
    return {"wall_s": wall, "setup_s": setup, "steps": sim.n, "t_end_s": sim.t,
            "cells": cells, "particles": sim.particles.n,
            "penetration_mm": 1e3 * m["penetration"], "rod_length_mm": 1e3 * m["rod_length"],
            "energy_error": sim.energy_error(), "stages": dict(sim.timers.seconds)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--cases", nargs="+", default=["plate", "half_space"],
                   choices=["plate", "half_space"])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--plate-time", type=float, default=10e-6, help="s")
    p.add_argument("--half-space-time", type=float, default=20e-6, help="s")
    p.add_argument("--out", type=Path, default=HERE / "results_rod")
    args = p.parse_args()
    comm = MPI.COMM_WORLD
    ends = {"plate": args.plate_time, "half_space": args.half_space_time}
    plan = [(case, method) for case in args.cases for method in CELL_SIZE[case]]
    for case, method in plan:  # compile the kernels outside the timing
        one_run(comm, case, method, 1e-6)
    runs = {item: [] for item in plan}
    for rnd in range(args.repeat):
        for case, method in plan:
            runs[(case, method)].append(one_run(comm, case, method, ends[case]))
            if comm.rank == 0:
                print(f"round {rnd + 1}: {case} {method}: "
                      f"{runs[(case, method)][-1]['wall_s']:.2f} s", flush=True)
    if comm.rank != 0:
        return
    rows = []
    for (case, method), rr in runs.items():
        stages = {s: statistics.median(r["stages"].get(s, 0.0) for r in rr)
                  for s in rr[0]["stages"]}
        rows.append({"case": case, "method": method, "end_time_s": ends[case], **rr[0],
                     "wall_s": statistics.median(r["wall_s"] for r in rr),
                     "wall_s_runs": [r["wall_s"] for r in rr], "stages": stages})
    ratios = {case: [c["wall_s"] / s["wall_s"]
                     for c, s in zip(runs[(case, "coupled")], runs[(case, "sph")])]
              for case in args.cases}
    meta = machine_meta(comm)
    lines = [title("Rod-on-target", meta), "",
             f"Medians of {args.repeat} rounds in one process, after a warm-up that compiles "
             "the kernels; each round runs the methods of a case back to back. The scenes "
             "are demos/demo_rod_target.py's (the paper's point counts), particles with "
             "`sph_energy=\"constitutive\"`. Penetration and rod length at the end time.", "",
             "| case | method | end µs | cells at end | particles | steps | wall s (runs) "
             "| penetration mm | rod length mm | energy err |", "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r['case']} | {r['method']} | {1e6 * r['end_time_s']:.0f} | "
                     f"{r['cells']} | {r['particles']} | {r['steps']} | {r['wall_s']:.2f} ("
                     + ", ".join(f"{x:.2f}" for x in r["wall_s_runs"]) + f") | "
                     f"{r['penetration_mm']:.2f} | {r['rod_length_mm']:.2f} | "
                     f"{r['energy_error']:.1e} |")
    lines += ["", "Coupled over pure-SPH wall time, per round and the median:", "",
              "| case | rounds | median |", "|---|---|---|"]
    for case, rr in ratios.items():
        lines.append(f"| {case} | " + ", ".join(f"{x:.2f}" for x in rr)
                     + f" | {statistics.median(rr):.2f} |")
    lines += ["", "Per-stage seconds (medians; `neighbours` is a part of `sph_rates`).", ""]
    lines += stage_table(rows, ("case", "method"), 2)
    write(args.out, {"meta": meta, "rows": rows, "coupled_over_sph": ratios}, lines)


if __name__ == "__main__":
    main()
