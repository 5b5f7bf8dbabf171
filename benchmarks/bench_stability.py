"""Benchmark: a stability map, method × impact speed × Courant number × resolution.

Every run either reaches its end time or stops with the simulation's own message (time,
step, where). The map records which, with the energy error, steps, particles and wall time.

- The Taylor bar (§4.1) at 221, 500, 1 000 and 2 000 m/s runs to 40 µs at resolutions 1
  and 2.
- The rod on the plate (§4.2) at 1.5, 4 and 8 km/s runs to 10 µs at the case's cell size
  and at half of it.
- Each runs with the Courant numbers 0.3, 0.5 and 0.9.

The half-space (§4.3) is left out: a coupled run of it takes a minute, so its 36 runs
would take most of an hour on this machine.

Writes ``benchmarks/results_stability.md`` (and ``.json``), or ``--out``. The results in
the repository were made by two processes at once, one per case
(``results_stability_taylor``, ``results_stability_plate``), so their wall times include
the other's load.

    python3 benchmarks/bench_stability.py
    python3 benchmarks/bench_stability.py --cases taylor --cfl 0.5 --resolutions 1
    python3 benchmarks/bench_stability.py --cases plate --out benchmarks/results_stability_plate
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

from _report import machine_meta, title, write
from mpi4py import MPI

from fesph_fenicsx import InstabilityError, Settings, Simulation
from fesph_fenicsx.cases import rod_target_lattice, rod_target_scene, taylor_scene
from fesph_fenicsx.runs import ROD_CASES

HERE = Path(__file__).resolve().parent
METHODS = ("fe", "sph", "coupled")
SPEEDS = {"taylor": (221.0, 500.0, 1000.0, 2000.0), "plate": (1500.0, 4000.0, 8000.0)}
END_TIME = {"taylor": 40e-6, "plate": 10e-6}  # s
CFL = (0.3, 0.5, 0.9)
MAX_STEPS = 200_000  # default --max-steps (a run that needs more reports "max_steps")


def make_simulation(comm, case: str, method: str, resolution: int, speed: float,
                    cfl: float, max_steps: int) -> Simulation:
    """Collective. The case's scene at ``resolution`` (Taylor: the mesh's refinement; the
    plate: the case's cell size divided by it) and ``speed`` (m/s)."""
    common = {"method": method, "end_time": END_TIME[case], "cfl": cfl,
              "rest_fraction": None, "max_steps": max_steps}
    if case == "taylor":
        lattice = {0: (10 * resolution, 63 * resolution)} if method == "sph" else None
        return Simulation(taylor_scene(comm, resolution, v0=speed),
                          Settings(**common, lattice=lattice))
    size = ROD_CASES[case]["cell_size"][method] / resolution
    lattice = rod_target_lattice(case, size) if method == "sph" else None
    return Simulation(rod_target_scene(comm, case, size, v0=speed),
                      Settings(**common, lattice=lattice, sph_energy="constitutive"))


def one_run(comm, case: str, method: str, resolution: int, speed: float, cfl: float,
            max_steps: int) -> dict:
    """Collective. One run of the map: its outcome ("end_time", "unstable", "max_steps")
    and the stop's message, simulated time reached, steps, particles, energy error and
    wall time."""
    t0 = time.perf_counter()
    sim = make_simulation(comm, case, method, resolution, speed, cfl, max_steps)
    message = None
    try:
        sim.run(catch_signals=False)
        outcome = sim.status
    except InstabilityError as err:
        outcome, message = "unstable", str(err)
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return {"case": case, "method": method, "resolution": resolution, "speed": speed,
            "cfl": cfl, "outcome": outcome, "message": message, "t_us": 1e6 * sim.t,
            "steps": sim.n, "particles": sim.particles.n,
            "energy_error": sim.energy_error(), "wall_s": wall}


def cell(run: dict) -> str:
    """A map cell: the energy error of a finished run, or where the run stopped."""
    if run["outcome"] == "end_time":
        return f"{run['energy_error']:.1e}"
    return f"**{run['outcome']}** at {run['t_us']:.2f} µs"


def report(runs: list[dict], meta: dict, max_steps: int) -> list[str]:
    lines = [title("Stability map", meta), "",
             "Each cell is one run: the energy error |E − E₀|/E₀ at the end time, or "
             "**unstable** (the run stopped itself; the message is below) or **max_steps** "
             f"({max_steps} steps) with the simulated time reached. Taylor: resolution 1 "
             "and 2 of the mesh, to 40 µs. Plate: the case's cell size and half of it, to "
             "10 µs. Serial."]
    for case in dict.fromkeys(r["case"] for r in runs):
        mine = [r for r in runs if r["case"] == case]
        speeds = sorted({r["speed"] for r in mine})
        cfls = sorted({r["cfl"] for r in mine})
        cols = list(itertools.product(speeds, cfls))
        lines += ["", f"## {case}", "",
                  "| method | res | " + " | ".join(f"{v:g} m/s, C {c:g}" for v, c in cols)
                  + " |", "|---|---|" + "---|" * len(cols)]
        for method, res in dict.fromkeys((r["method"], r["resolution"]) for r in mine):
            by = {(r["speed"], r["cfl"]): r for r in mine
                  if r["method"] == method and r["resolution"] == res}
            lines.append(f"| {method} | {res} | "
                         + " | ".join(cell(by[k]) if k in by else "–" for k in cols) + " |")
    stopped = [r for r in runs if r["outcome"] != "end_time"]
    lines += ["", "## Runs that stopped before their end time", ""]
    if not stopped:
        lines.append("None.")
    for r in stopped:
        lines.append(f"- {r['case']}, {r['method']}, res {r['resolution']}, {r['speed']:g} "
                     f"m/s, C {r['cfl']:g}: {r['outcome']} after {r['steps']} steps — "
                     f"{r['message'] or ''}")
    lines += ["", "## Every run", "",
              "| case | method | res | speed m/s | C | outcome | t µs | steps | particles "
              "| energy error | wall s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['case']} | {r['method']} | {r['resolution']} | {r['speed']:g} | "
                     f"{r['cfl']:g} | {r['outcome']} | {r['t_us']:.2f} | {r['steps']} | "
                     f"{r['particles']} | {r['energy_error']:.2e} | {r['wall_s']:.2f} |")
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", default=list(SPEEDS), choices=list(SPEEDS))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--cfl", nargs="+", type=float, default=list(CFL))
    p.add_argument("--resolutions", nargs="+", type=int, default=[1, 2])
    p.add_argument("--max-steps", type=int, default=MAX_STEPS,
                   help="steps a run may take before it is stopped (max_steps)")
    p.add_argument("--out", type=Path, default=HERE / "results_stability")
    args = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    runs = []
    for case in args.cases:
        for method, res, speed, cfl in itertools.product(args.methods, args.resolutions,
                                                         SPEEDS[case], args.cfl):
            run = one_run(comm, case, method, res, speed, cfl, args.max_steps)
            runs.append(run)
            meta = machine_meta(comm)
            if comm.rank == 0:  # (the files after every run: a stopped map keeps its runs)
                print(f"{case} {method} res {res} {speed:g} m/s C {cfl:g}: {run['outcome']} "
                      f"t {run['t_us']:.2f} us, {run['steps']} steps, "
                      f"E err {run['energy_error']:.1e}, {run['wall_s']:.1f} s", flush=True)
                write(args.out, {"meta": meta,
                                 "args": {k: str(v) for k, v in vars(args).items()},
                                 "runs": runs}, report(runs, meta, args.max_steps),
                      echo=False)


if __name__ == "__main__":
    main()
