# # Taylor impact: a steel bar onto a rigid wall (Wang, Wang & Bian 2007, §4.1)
#
# A steel bar (D₀ = 7.6 mm, L₀ = 25.4 mm) hits a rigid, frictionless wall at 221 m/s. With
# the coupled method (the default) every cell starts as a finite element; cells at the wall
# whose plastic strain passes 0.5 become SPH particles. The model is axisymmetric: x[0] = r,
# x[1] = z, the wall is the plane z = 0. The run goes on until the bar has come to rest
# (kinetic energy below 1 % of its initial value) and then reports Table 1's measures: the
# final length L, the impact-face diameter D and the diameter W at 0.2 L₀ from the wall.
#
# Run: `python3 demos/demo_taylor_impact.py --method coupled --resolution 1` (see `--help`).
# Under MPI: `mpirun -n 2 python3 demos/demo_taylor_impact.py`.

# +
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mpi4py import MPI

from fesph_fenicsx import InstabilityError, Settings, Simulation, cli
from fesph_fenicsx.cases import TAYLOR_L0, TAYLOR_V0, taylor_scene
from fesph_fenicsx.jit import compile_seconds
from fesph_fenicsx.measures import gather_boundary_edges, taylor_measures
from fesph_fenicsx.output import (
    HistoryCSV,
    ParaViewWriter,
    Progress,
    check_writable,
    save_deformation_png,
)

# -
# ## Parameters (SI units)

# +
method = "coupled"  # "coupled" (the paper's method), "fe" (erosion) or "sph"
resolution = 1  # 1 = the paper's 7 x 47 quads split into 658 triangles (0.54 mm)
velocity = TAYLOR_V0  # m/s, impact speed (the paper: 221 m/s)
diagonal = "alternate"  # how each quad is split: "alternate" or "right"
end_time = 150e-6  # s, upper bound; the run stops earlier once the bar is at rest
cfl = 0.5  # Courant number
rest_fraction = 0.01  # stop when kinetic energy < 1 % of the initial value
out = Path("out_taylor_impact")
figure_times = (10e-6, 40e-6)  # s, the paper's figure times
n_paraview = 25  # ParaView outputs over the run (0: none)
# -


def taylor_history(sim: Simulation) -> dict:
    """Bar length and rear-face velocity for the history (collective)."""
    fe = sim.fe
    alive = fe.node_active
    z = fe.x[alive, 1]
    zmax_local = float(z.max()) if z.size else -1e300
    zmax = sim.comm.allreduce(zmax_local, op=MPI.MAX)
    vz = float(fe.v[alive][z.argmax(), 1]) if z.size and zmax_local == zmax else 0.0
    have = sim.comm.allreduce(int(z.size > 0 and zmax_local == zmax))
    return {"bar_length": zmax, "tip_velocity": sim.comm.allreduce(vz) / max(have, 1)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="Taylor impact of a steel bar on a rigid wall "
                                "(Wang, Wang & Bian 2007, §4.1); writes OUT/summary.json, "
                                "history.csv, figures and a ParaView series")
    p.add_argument("--method", default=method, choices=["fe", "sph", "coupled"])
    p.add_argument("--resolution", type=cli.positive("refinement of 7 x 47 quads",
                                                     integer=True), default=resolution,
                   help="1: the paper's 7 x 47 quads (658 triangles of 0.54 mm)")
    p.add_argument("--diagonal", default=diagonal, choices=["alternate", "right"])
    p.add_argument("--velocity", type=cli.positive("m/s"), default=velocity,
                   help="impact speed, m/s (default 221)")
    p.add_argument("--end-time", type=cli.end_time, default=end_time,
                   help="s, upper bound (default 150e-6); the run stops at rest")
    p.add_argument("--cfl", type=cli.positive("Courant number"), default=cfl,
                   help="Courant number, 1 (default 0.5)")
    p.add_argument("--out", type=Path, default=out, help="output folder")
    p.add_argument("--no-rest-stop", action="store_true",
                   help="run to --end-time even when the bar is at rest")
    p.add_argument("--paraview", type=int, default=n_paraview,
                   help="ParaView frames over --end-time (0: none), at equal intervals of "
                   "simulated time, plus t = 0 and the end of the run wherever it ends")
    p.add_argument("--paraview-every", type=cli.end_time, metavar="DT",
                   help="s of simulated time between ParaView frames (instead of "
                   "--paraview's count)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--particles-per-cell", action="store_true",
                   help="method sph: one particle per cell instead of the 10 x 63 lattice")
    p.add_argument("--checkpoint-every", type=cli.end_time, metavar="DT",
                   help="s of simulated time between checkpoints (OUT/checkpoints/)")
    p.add_argument("--restart", type=Path, metavar="PATH",
                   help="continue the run saved in this checkpoint (its settings: method, "
                   "end time, CFL; pass the same --resolution, --diagonal, --velocity)")
    args = cli.parse(p, argv)
    if args.paraview < 0:
        p.error(f"argument --paraview: must be >= 0, got {args.paraview}")
    comm = MPI.COMM_WORLD
    cli.quiet_console(comm)

    # Pure SPH uses the paper's lattice (63 × 10 = 630 particles at resolution 1); one
    # particle per triangle centroid is an irregular set that is less stable (README).
    lattice = ({0: (10 * args.resolution, 63 * args.resolution)}
               if args.method == "sph" and not args.particles_per_cell else None)
    settings = Settings(method=args.method, end_time=args.end_time, cfl=args.cfl,
                        rest_fraction=None if args.no_rest_stop else rest_fraction,
                        lattice=lattice)
    out_dir = check_writable(comm, args.out)  # fails now, not after the run

    # ## The scene and the run (or the run a checkpoint saved)
    if args.restart:
        sim = Simulation.restart(args.restart, comm, history_measures=taylor_history)
    else:
        scene = taylor_scene(comm, args.resolution, args.diagonal, v0=args.velocity)
        sim = Simulation(scene, settings, history_measures=taylor_history)
    end = sim.settings.end_time
    writer = (ParaViewWriter(comm, out_dir, sim.fe, sim.output_particles())
              if args.paraview or args.paraview_every else None)
    if writer is not None:
        writer.write(sim.t)  # the first frame: the state at the start
    history = HistoryCSV(out_dir / "history.csv", comm)  # written as the run goes
    pv_dt = args.paraview_every or end / max(args.paraview, 1)
    pending = {"pv": sim.t + pv_dt, "figs": [t for t in figure_times if sim.t < t < end],
               "checkpoint": sim.t + (args.checkpoint_every or float("inf"))}
    particles_at = {}  # figure time -> particle count (the paper reports counts at its times)

    def outputs(sim: Simulation) -> None:
        history.update(sim.history)
        for t_fig in figure_times:
            if t_fig not in particles_at and sim.t >= t_fig:
                particles_at[t_fig] = sim.particles.n
        if writer is not None and sim.t >= pending["pv"]:
            writer.particles = sim.output_particles()
            writer.write(sim.t)
            while pending["pv"] <= sim.t:
                pending["pv"] += pv_dt
        if pending["figs"] and sim.t >= pending["figs"][0]:
            t_fig = pending["figs"].pop(0)
            save_deformation_png(out_dir / f"deformation_{t_fig * 1e6:.0f}us.png", sim.fe,
                                 sim.output_particles(),
                                 f"{sim.settings.method}, t = {sim.t * 1e6:.1f} us")
        if sim.t >= pending["checkpoint"]:
            sim.checkpoint(out_dir / "checkpoints" / f"t{sim.t * 1e6:010.4f}us.pkl")
            pending["checkpoint"] += args.checkpoint_every

    progress = Progress(comm, end, enabled=False if args.quiet else None)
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
    # What an interrupt must not lose comes first: the ParaView files, the history, the
    # summary (mpirun kills its ranks soon after it forwards a SIGINT or SIGTERM).
    if writer is not None:
        if stopped is None and sim.t > writer.times[-1]:  # the last frame: the end
            writer.particles = sim.output_particles()
            writer.write(sim.t)
        writer.close()
    history.update(sim.history)
    history.close()

    # ## Table 1's measures, from the outline of the deformed bar
    P = sim.particles
    m = ({"L": None, "D": None, "W": None} if stopped else
         taylor_measures(gather_boundary_edges(sim.fe), wall_z=0.0, L0=TAYLOR_L0,
                         points=P.x if P.n else None,
                         point_radius=float(sim.particle_radius().mean()) if P.n else 0.0))
    summary = {
        "method": sim.settings.method, "resolution": args.resolution,
        "diagonal": args.diagonal, "restart": str(args.restart) if args.restart else None,
        "velocity_m_s": args.velocity,
        **{f"{k}_mm": None if v is None else 1e3 * v for k, v in m.items()},
        "n_cells": comm.allreduce(int(sim.fe.n_cells)),
        "n_active_cells": comm.allreduce(int(sim.fe.active.sum())),
        "n_particles": P.n,
        **{f"n_particles_{t * 1e6:.0f}us": particles_at.get(t) for t in figure_times},
        "status": "unstable" if stopped else sim.status, "stopped": stopped,
        "signal": sim.interrupted_by or None,
        "steps": sim.n, "end_time_s": sim.t, "wall_time_s": wall,
        "paraview_frames": len(writer.times) if writer is not None else 0,
        "compile_time_s": compiled,
        "energy_error": sim.energy_error(), "ranks": comm.size,
    }
    if comm.rank == 0:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary, indent=2))
        if stopped is None:
            print(sim.timers.table(wall))
    if stopped is None and sim.status != "interrupted":
        save_deformation_png(out_dir / "deformation_final.png", sim.fe, sim.output_particles(),
                             f"{sim.settings.method}, final, t = {sim.t * 1e6:.1f} us")
    return summary


if __name__ == "__main__":
    result = main()
    sys.exit(cli.exit_status(result["status"], result["signal"] or 0))
