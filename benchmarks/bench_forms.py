"""Benchmark: the cost per particle-step of the particles' momentum forms (issue 17).

Pure SPH on the Taylor bar's lattice at a resolution (4: 40 × 252 = 10 080 particles) to a
fixed time, one run per form, interleaved in simulated time (``_report.run_interleaved``:
each run in turn to the same t = k·piece, so the VM's drifting speed hits them alike). The
cost is the wall over steps × particles, µs; the ratio is per round, against the first form.
Each form with the energy equation it is meant for (symmetric: pairwise, adjoint: σ:D).

    python3 benchmarks/bench_forms.py                       # symmetric and adjoint, res 4
    python3 benchmarks/bench_forms.py --res 2 --rounds 5 --end 10e-6

Writes ``benchmarks/results_forms.md`` (and ``.json``).
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from _report import machine_meta, run_interleaved, title, write
from mpi4py import MPI

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.sph import SPHOptions

HERE = Path(__file__).resolve().parent
ENERGY = {"symmetric": "pairwise", "corrected": "constitutive", "adjoint": "constitutive"}


def make(comm, form: str, resolution: int, end_time: float) -> Simulation:
    """Pure SPH on the Taylor bar's lattice (10 × 63 particles per resolution step)."""
    return Simulation(taylor_scene(comm, resolution), Settings(
        method="sph", end_time=end_time, rest_fraction=None,
        lattice={0: (10 * resolution, 63 * resolution)}, sph=SPHOptions(momentum_form=form),
        sph_energy=ENERGY[form]))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--forms", nargs="+", default=["symmetric", "adjoint"])
    p.add_argument("--res", type=int, default=4)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--end", type=float, default=6e-6, help="simulated time, s")
    p.add_argument("--piece", type=float, default=1e-6, help="simulated time per piece, s")
    p.add_argument("--out", type=Path, default=HERE / "results_forms")
    args = p.parse_args()
    comm = MPI.COMM_WORLD
    for form in args.forms:  # compile the kernels outside the timing
        make(comm, form, 1, 2e-6).run()
    rounds = []
    for r in range(args.rounds):
        sims = {f: make(comm, f, args.res, args.end) for f in args.forms}
        order = args.forms[::-1] if r % 2 else args.forms
        wall, _ = run_interleaved(sims, order, args.piece)
        cost = {f: comm.allreduce(wall[f], op=MPI.MAX) / (s.n * s.particles.n) * 1e6
                for f, s in sims.items()}
        rounds.append({"us_per_particle_step": cost, "steps": {f: s.n for f, s in sims.items()},
                       "particles": {f: s.particles.n for f, s in sims.items()}})
        if comm.rank == 0:
            print(f"round {r + 1}: " + ", ".join(f"{f} {c:.3f} us" for f, c in cost.items()),
                  flush=True)
    if comm.rank != 0:
        return
    base = args.forms[0]
    med = {f: statistics.median(x["us_per_particle_step"][f] for x in rounds)
           for f in args.forms}
    ratios = {f: [x["us_per_particle_step"][f] / x["us_per_particle_step"][base]
                  for x in rounds] for f in args.forms}
    meta = machine_meta(comm)
    lines = [title("Particle momentum forms: cost per particle-step", meta), "",
             f"Pure SPH, the Taylor bar's lattice at resolution {args.res} "
             f"({rounds[0]['particles'][base]} particles) to {1e6 * args.end:g} µs, the forms "
             f"interleaved in pieces of {1e6 * args.piece:g} µs, {args.rounds} rounds; each "
             "form with its energy equation (symmetric: pairwise; adjoint: σ:D).", "",
             f"| form | steps | µs per particle-step, median | / {base}, per round | median |",
             "|---|---|---|---|---|"]
    for f in args.forms:
        lines.append(f"| {f} | {rounds[0]['steps'][f]} | {med[f]:.3f} | "
                     + ", ".join(f"{x:.3f}" for x in ratios[f])
                     + f" | {statistics.median(ratios[f]):.3f} |")
    write(args.out, {"meta": meta, "forms": args.forms, "resolution": args.res,
                     "rounds": rounds}, lines)


if __name__ == "__main__":
    main()
