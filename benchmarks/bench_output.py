"""Benchmark: what ParaView output costs a run (issue target: a frame every 1 % of the run
costs under 5 % of its wall time).

The coupled Taylor bar (resolution ``--resolution``) to ``--end-time``, without output and
with a ParaView frame every ``--fraction`` of the run, in turn for ``--repeat`` rounds in
one process (the machine's drift hits both alike). Writes ``benchmarks/results_output.md``
(and ``.json``): wall time of each run, the frames written, the time spent inside
``ParaViewWriter.write`` in the run with output, and per round two costs of the output: that
time over the rest of the same run (what the frames cost, measured in one run) and the
ratio of the two runs' wall times (which also catches indirect costs, but on this VM two
runs of about a second differ by tens of per cent); medians of both.

    python3 benchmarks/bench_output.py
    python3 benchmarks/bench_output.py --resolution 2 --repeat 5
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from _report import machine_meta, title, write
from mpi4py import MPI

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.output import ParaViewWriter

HERE = Path(__file__).resolve().parent


def one_run(comm, resolution: int, end_time: float, every: float | None, out: Path) -> dict:
    """One run; with ``every`` (s) a frame at t = 0, one per ``every`` and one at the end."""
    sim = Simulation(taylor_scene(comm, resolution),
                     Settings(method="coupled", end_time=end_time, rest_fraction=None))
    t0 = time.perf_counter()
    writer = None
    writing = [0.0]  # s inside ParaViewWriter.write

    def write(s) -> None:
        w0 = time.perf_counter()
        writer.particles = s.output_particles()
        writer.write(s.t)
        writing[0] += time.perf_counter() - w0

    if every is not None:
        writer = ParaViewWriter(comm, out, sim.fe, sim.output_particles())
        write(sim)
    next_t = [every or 0.0]

    def frame(s):
        if writer is not None and s.t >= next_t[0]:
            write(s)
            while next_t[0] <= s.t:
                next_t[0] += every

    sim.run(callback=frame, catch_signals=False)
    if writer is not None:
        if sim.t > writer.times[-1]:
            write(sim)
        writer.close()
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return {"wall_s": wall, "steps": sim.n, "frames": len(writer.times) if writer else 0,
            "particles": sim.particles.n,
            "writing_s": comm.allreduce(writing[0], op=MPI.MAX)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=1)
    p.add_argument("--end-time", type=float, default=40e-6, help="s")
    p.add_argument("--fraction", type=float, default=0.01, help="of the run between frames")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results_output")
    args = p.parse_args(argv)
    comm = MPI.COMM_WORLD
    scratch = Path(comm.bcast(tempfile.mkdtemp(prefix="bench_output_") if comm.rank == 0
                              else None, root=0))
    rounds = []
    try:
        for _ in range(args.repeat):
            bare = one_run(comm, args.resolution, args.end_time, None, scratch)
            with_output = one_run(comm, args.resolution, args.end_time,
                                  args.fraction * args.end_time, scratch)
            rounds.append({"without": bare, "with": with_output,
                           "ratio": with_output["wall_s"] / bare["wall_s"],
                           "in_run": with_output["writing_s"]
                           / (with_output["wall_s"] - with_output["writing_s"])})
    finally:
        if comm.rank == 0:
            shutil.rmtree(scratch, ignore_errors=True)
    meta = machine_meta(comm)
    median = statistics.median(r["ratio"] for r in rounds)
    in_run = statistics.median(r["in_run"] for r in rounds)
    lines = [title("ParaView output", meta), "",
             f"Coupled Taylor bar, resolution {args.resolution}, to {args.end_time * 1e6:g} "
             f"µs; a frame every {args.fraction:g} of the run (plus t = 0 and the end) "
             "against none, in turn in one process.", "",
             "| round | without, s | with, s | frames | steps | writing, s | ms per frame "
             "| writing / rest of the run | with / without |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k, r in enumerate(rounds, 1):
        w = r["with"]
        lines.append(f"| {k} | {r['without']['wall_s']:.3f} | {w['wall_s']:.3f} | "
                     f"{w['frames']} | {w['steps']} | {w['writing_s']:.4f} | "
                     f"{1e3 * w['writing_s'] / w['frames']:.3f} | {100 * r['in_run']:.2f} % | "
                     f"{r['ratio']:.3f} |")
    lines += ["", f"Median time inside the writer over the rest of the run: **{100 * in_run:.2f} "
              f"%**; median ratio of the wall times: {median:.3f} "
              f"({100 * (median - 1):+.1f} %)."]
    if comm.rank == 0:
        write(args.out, {"meta": meta, "args": {k: str(v) for k, v in vars(args).items()},
                         "rounds": rounds, "median_ratio": median,
                         "median_in_run": in_run}, lines)


if __name__ == "__main__":
    main()
