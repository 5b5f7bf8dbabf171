"""Runs with their outputs, as functions: what the demos and the ``fesph`` command do.

:func:`drive` runs a :class:`~fesph_fenicsx.Simulation` and writes what a run leaves behind
as it goes (a history CSV, a ParaView series, figures at given times, checkpoints), closing
the files whatever ends the run. A run of a paper case is three calls: its simulation
(:func:`taylor_simulation`, :func:`rod_simulation`), :func:`drive`, and its summary
(:func:`taylor_summary`, :func:`rod_summary`), written by :func:`finish`; :func:`taylor`,
:func:`rod_target` and :func:`scene_run` (any scene: a user's mesh) make those calls.
Collective, every function: call them on every rank.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from mpi4py import MPI

from .cases import (
    TAYLOR_L0,
    TAYLOR_V0,
    rod_target_lattice,
    rod_target_scene,
    taylor_scene,
)
from .jit import compile_seconds
from .measures import (
    gather_boundary_edges,
    rod_target_measures,
    taylor_history,
    taylor_measures,
)
from .output import (
    HistoryCSV,
    ParaViewWriter,
    Progress,
    check_writable,
    save_comparison_png,
    save_deformation_png,
    snapshot,
)
from .solver import InstabilityError, Settings, Simulation

#: The Taylor impact's figure times, s (the paper's Figs. 7–8).
TAYLOR_FIGURE_TIMES = (10e-6, 40e-6)
#: The rod cases: the paper's methods, figure times (s) and cell size per method (m; the
#: paper's point counts: plate 2 048 FE triangles, 1 024 particles, 800 coupled triangles).
ROD_CASES = {
    "plate": {"methods": ("fe", "sph", "coupled"), "figure_times": (3e-6, 10e-6),
              "cell_size": {"fe": 0.625e-3, "sph": 0.625e-3, "coupled": 1.0e-3}},
    "half_space": {"methods": ("sph", "coupled"), "figure_times": (5e-6, 10e-6, 20e-6),
                   "cell_size": {"fe": 0.3e-3, "sph": 0.45e-3, "coupled": 0.3e-3}},
}
_LENGTHS = ("tip_z", "rear_z", "rod_length", "penetration")  # rod measures in m (mm out)


@dataclass
class Outputs:
    """What :func:`drive` writes into ``out_dir`` as a run goes.

    Attributes:
        out_dir: the folder (see :func:`~fesph_fenicsx.output.check_writable`).
        paraview: the ParaView series' subfolder ("" for ``out_dir``; None: no series).
        paraview_every: simulated time between frames, s; frames at t = 0 and at the end
            are written too, wherever the run ends.
        figure_times: s; at each a deformation figure ``{prefix}_{t in µs}us.png``, the
            particle count and ``measures(sim)`` (:attr:`Record.at`), and a snapshot for
            side-by-side panels (:attr:`Record.shots`).
        prefix: of the figures' names.
        history: the history CSV's file name.
        checkpoint_every: simulated time between checkpoints, s (None: none), written as
            ``checkpoints/{method}_t{t in µs}us.pkl``.
        measures: ``sim -> dict`` (collective), recorded at the figure times.
        quiet: no progress bar.
    """

    out_dir: Path
    paraview: str | None = ""
    paraview_every: float = math.inf
    figure_times: tuple = ()
    prefix: str = "deformation"
    history: str = "history.csv"
    checkpoint_every: float | None = None
    measures: object = None
    quiet: bool = False


@dataclass
class Record:
    """What :func:`drive` leaves: the simulation, how it ended and what was recorded.

    Attributes:
        stopped: the message of a run stopped as unstable (None otherwise).
        wall: the time loop's wall time without kernel compilation, s (max over ranks).
        compiled: kernel compilation during the loop, s (none after set-up's warm-up).
        frames: ParaView frames written.
        at: figure time -> {"particles": count, **measures}.
        shots: figure time -> (label, fe snapshot, particle snapshot).
    """

    sim: Simulation
    out_dir: Path
    stopped: str | None
    wall: float
    compiled: float
    frames: int
    at: dict = field(default_factory=dict)
    shots: dict = field(default_factory=dict)

    @property
    def status(self) -> str:
        """"unstable" or the simulation's status ("end_time", "rest", "interrupted", ...)."""
        return "unstable" if self.stopped else self.sim.status


def drive(sim: Simulation, outputs: Outputs) -> Record:
    """Collective. Run ``sim`` to its end, writing ``outputs`` as it goes; an instability
    ends the run with :attr:`Record.stopped` (raised alike on every rank), an interrupt with
    status "interrupted". What an interrupt must not lose is closed first: the ParaView
    files and the history (mpirun kills its ranks soon after it forwards a signal)."""
    comm, o = sim.comm, outputs
    end = sim.settings.end_time
    writer = None
    if o.paraview is not None:
        writer = ParaViewWriter(comm, o.out_dir / o.paraview, sim.fe, sim.output_particles())
        writer.write(sim.t)  # the first frame: the state at the start
    history = HistoryCSV(o.out_dir / o.history, comm)  # written as the run goes
    due = {"frame": sim.t + o.paraview_every,
           "checkpoint": sim.t + (o.checkpoint_every or math.inf)}
    pending = [t for t in sorted(o.figure_times) if sim.t < t <= end * (1 + 1e-9)]
    record = Record(sim, o.out_dir, None, 0.0, 0.0, 0)

    def write(sim: Simulation) -> None:
        history.update(sim.history)
        if writer is not None and sim.t >= due["frame"] * (1 - 1e-9):
            writer.particles = sim.output_particles()
            writer.write(sim.t)
            while due["frame"] <= sim.t * (1 + 1e-9):
                due["frame"] += o.paraview_every
        while pending and sim.t >= pending[0] * (1 - 1e-9):
            t_fig = pending.pop(0)
            label = f"{sim.settings.method}, t = {sim.t * 1e6:.1f} us"
            save_deformation_png(o.out_dir / f"{o.prefix}_{t_fig * 1e6:.0f}us.png", sim.fe,
                                 sim.output_particles(), label)
            record.at[t_fig] = {"particles": sim.particles.n,
                                **(o.measures(sim) if o.measures else {})}
            record.shots[t_fig] = (label, *snapshot(sim.fe, sim.output_particles()))
        if sim.t >= due["checkpoint"]:
            sim.checkpoint(o.out_dir / "checkpoints"
                           / f"{sim.settings.method}_t{sim.t * 1e6:010.4f}us.pkl")
            due["checkpoint"] += o.checkpoint_every

    progress = Progress(comm, end, enabled=False if o.quiet else None)
    t0, c0 = time.perf_counter(), compile_seconds()
    with progress:
        try:
            sim.run(callback=lambda s: (progress.update(s), write(s)))
        except InstabilityError as err:
            record.stopped = str(err)
    record.compiled = comm.allreduce(compile_seconds() - c0, op=MPI.MAX)
    record.wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX) - record.compiled
    if writer is not None:
        if record.stopped is None and sim.t > writer.times[-1]:  # the last frame: the end
            writer.particles = sim.output_particles()
            writer.write(sim.t)
        writer.close()
        record.frames = len(writer.times)
    history.update(sim.history)
    history.close()
    return record


def run_summary(record: Record) -> dict:
    """Collective. How a run ended and what it cost: the summary fields every run has."""
    sim = record.sim
    comm = sim.comm
    return {
        "status": record.status, "stopped": record.stopped,
        "signal": sim.interrupted_by or None, "steps": sim.n, "end_time_s": sim.t,
        "wall_time_s": record.wall, "compile_time_s": record.compiled,
        "paraview_frames": record.frames,
        "n_cells": comm.allreduce(int(sim.fe.n_cells)),
        "n_active_cells": comm.allreduce(int(sim.fe.active.sum())),
        "n_particles": sim.particles.n,
        "energy_error": sim.energy_error(), "ranks": comm.size,
        "booked_J": {k: float(v) for k, v in sorted(sim.booked_totals().items())},
    }


def finish(record: Record, summary: dict, quiet: bool = False,
           final_figure: str | None = None) -> None:
    """Collective. Rank 0 writes ``summary.json`` (and, unless ``quiet``, prints it and the
    stage timings); then the final deformation figure ``final_figure`` of a run that was
    neither stopped nor interrupted."""
    sim, comm = record.sim, record.sim.comm
    write_summary(comm, record.out_dir, summary, quiet)
    if comm.rank == 0 and not quiet and record.stopped is None:
        print(sim.timers.table(record.wall))
    if final_figure and record.stopped is None and sim.status != "interrupted":
        save_deformation_png(record.out_dir / final_figure, sim.fe, sim.output_particles(),
                             f"{sim.settings.method}, final, t = {sim.t * 1e6:.1f} us")


def outputs_for(out_dir: Path, end_time: float, paraview: int = 0,
                paraview_every: float | None = None, **fields) -> Outputs:
    """:class:`Outputs` with ``paraview`` frames over ``end_time`` s (0: no series) or one
    every ``paraview_every`` s; the other fields as given."""
    on = bool(paraview or paraview_every)
    every = paraview_every or end_time / max(paraview, 1)
    folder = fields.pop("paraview_dir", "")
    return Outputs(Path(out_dir), paraview=folder if on else None, paraview_every=every,
                   **fields)


# -- the Taylor impact (§4.1) ---------------------------------------------------------------------
def taylor_simulation(comm, method: str = "coupled", resolution: int = 1,
                      diagonal: str = "alternate", velocity: float = TAYLOR_V0,
                      end_time: float = 150e-6, cfl: float = 0.5,
                      rest_fraction: float | None = 0.01, particles_per_cell: bool = False,
                      restart: str | os.PathLike | None = None) -> Simulation:
    """Collective. The Taylor bar's simulation (or the run saved in the checkpoint
    ``restart``). Pure SPH uses the paper's lattice (10 × 63 particles at resolution 1)
    unless ``particles_per_cell`` (one per triangle: an irregular, less stable set)."""
    if restart:
        return Simulation.restart(restart, comm, history_measures=taylor_history)
    lattice = ({0: (10 * resolution, 63 * resolution)}
               if method == "sph" and not particles_per_cell else None)
    settings = Settings(method=method, end_time=end_time, cfl=cfl,
                        rest_fraction=rest_fraction, lattice=lattice)
    scene = taylor_scene(comm, resolution, diagonal, v0=velocity)
    return Simulation(scene, settings, history_measures=taylor_history)


def taylor_summary(record: Record, case: dict) -> dict:
    """Collective. Table 1's measures (L, D, W in mm, from the deformed outline), the
    particle counts at the figure times, the scene's options of ``case`` (the keywords of
    :func:`taylor_simulation`) and :func:`run_summary`."""
    sim = record.sim
    P = sim.particles
    m = ({"L": None, "D": None, "W": None} if record.stopped else
         taylor_measures(gather_boundary_edges(sim.fe), wall_z=0.0, L0=TAYLOR_L0,
                         points=P.x if P.n else None,
                         point_radius=float(sim.particle_radius().mean()) if P.n else 0.0))
    counts = {f"n_particles_{t * 1e6:.0f}us": (record.at[t]["particles"] if t in record.at
                                               else None) for t in TAYLOR_FIGURE_TIMES}
    restart = case.get("restart")
    return {"method": sim.settings.method, "resolution": case.get("resolution", 1),
            "diagonal": case.get("diagonal", "alternate"),
            "velocity_m_s": case.get("velocity", TAYLOR_V0),
            "restart": str(restart) if restart else None,
            **{f"{k}_mm": None if v is None else 1e3 * v for k, v in m.items()},
            **counts, **run_summary(record)}


def taylor(comm, out: str | os.PathLike = "out_taylor_impact", paraview: int = 25,
           paraview_every: float | None = None, checkpoint_every: float | None = None,
           quiet: bool = False, **case) -> dict:
    """Collective. The Taylor impact with its outputs in ``out``: ``case`` holds the
    keywords of :func:`taylor_simulation`. Returns the summary (also ``OUT/summary.json``).
    demos/demo_taylor_impact.py makes the same calls, one cell each."""
    out_dir = check_writable(comm, out)  # fails now, not after the run
    sim = taylor_simulation(comm, **case)
    frames = outputs_for(out_dir, sim.settings.end_time, paraview, paraview_every,
                         figure_times=TAYLOR_FIGURE_TIMES, checkpoint_every=checkpoint_every,
                         quiet=quiet)
    record = drive(sim, frames)
    summary = taylor_summary(record, case)
    finish(record, summary, quiet, final_figure="deformation_final.png")
    return summary


# -- a rod onto a plate (§4.2) or a half-space (§4.3) ---------------------------------------------
def rod_simulation(comm, case: str = "plate", method: str = "coupled",
                   cell_size: float | None = None, velocity: float | None = None,
                   end_time: float | None = None, cfl: float = 0.5,
                   sph_energy: str = "constitutive",
                   restart: str | os.PathLike | None = None) -> Simulation:
    """Collective. A rod-on-target simulation (or the run saved in ``restart``): the case's
    cell size for the method unless ``cell_size`` (m), its speed unless ``velocity`` (m/s),
    to its last figure time unless ``end_time`` (s); pure SPH on the regular lattice.

    ``sph_energy`` defaults to "constitutive": with the pairwise rate the coupled half-space
    collapses at 6.4 µs (benchmarks/MEASUREMENTS.md)."""
    if restart:
        return Simulation.restart(restart, comm, history_measures=rod_target_measures)
    spec = ROD_CASES[case]
    size = cell_size or spec["cell_size"][method]
    lattice = rod_target_lattice(case, size) if method == "sph" else None
    settings = Settings(method=method, end_time=end_time or max(spec["figure_times"]),
                        cfl=cfl, rest_fraction=None, lattice=lattice, sph_energy=sph_energy)
    scene = rod_target_scene(comm, case, size, v0=velocity)
    return Simulation(scene, settings, history_measures=rod_target_measures)


def rod_method(comm, out_dir: Path, times, method: str | None = None, paraview: int = 10,
               checkpoint_every: float | None = None, quiet: bool = False, restart=None,
               case: str = "plate", paraview_every: float | None = None,
               **options) -> Record:
    """Collective. One method's rod run, to the last of ``times`` (s), driven with its
    outputs in ``out_dir``: figures ``{method}_{t}us.png``, ``history_{method}.csv``, the
    series in ``paraview_{method}/`` and the rod's measures at the figure times; ``options``
    as :func:`rod_simulation`'s. Rank 0 prints the stage timings unless ``quiet``."""
    sim = rod_simulation(comm, case, method, end_time=max(times), restart=restart, **options)
    method = sim.settings.method
    frames = outputs_for(out_dir, sim.settings.end_time, paraview, paraview_every,
                         paraview_dir=f"paraview_{method}", figure_times=tuple(times),
                         prefix=method,
                         history=f"history_{method}.csv", checkpoint_every=checkpoint_every,
                         measures=rod_target_measures, quiet=quiet)
    record = drive(sim, frames)
    if comm.rank == 0 and not quiet and record.stopped is None:
        print(f"{case} / {method}: {record.wall:.1f} s, {sim.n} steps")
        print(sim.timers.table(record.wall))
    return record


def rod_summary(record: Record, cell_size: float | None = None, restart=None) -> dict:
    """Collective. One method's summary: the rod's measures at each figure time (lengths in
    mm), the cell size (m; None for a restart), and :func:`run_summary`."""
    sim = record.sim
    method = sim.settings.method
    at = {f"{t * 1e6:.0f}us": {k: 1e3 * v if k in _LENGTHS else v for k, v in m.items()}
          for t, m in record.at.items()}
    summary = run_summary(record)
    return {"method": method, "cell_size_m": cell_size,
            "restart": str(restart) if restart else None,
            "n_points_at_start": sim.particles.n if method == "sph" else summary["n_cells"],
            "at": at, **summary}


def rod_comparisons(out_dir: Path, records: dict, times) -> None:
    """Collective. The methods side by side at each figure time (the paper's layout):
    ``comparison_{t}us.png``."""
    for t in times:
        panels = [r.shots[t] for r in records.values() if t in r.shots]
        if panels:
            save_comparison_png(out_dir / f"comparison_{t * 1e6:.0f}us.png", panels)


def rod_target(comm, case: str = "plate", methods=None, times=None,
               out: str | os.PathLike | None = None, quiet: bool = False, restart=None,
               **options) -> dict:
    """Collective. The rod case ``case`` with each of ``methods`` (default: the paper's),
    figures at ``times`` (s; the runs end at the last), outputs in ``out``; ``options`` as
    :func:`rod_method`'s. With ``restart`` only the checkpoint's run continues. Returns the
    summary (also ``OUT/summary.json``): per method, :func:`rod_summary`.
    demos/demo_rod_target.py makes the same calls."""
    spec = ROD_CASES[case]
    out_dir = check_writable(comm, out or f"out_rod_{case}")
    times = tuple(sorted(times or spec["figure_times"]))
    records, results = {}, {}
    for method in (None,) if restart else tuple(methods or spec["methods"]):
        record = rod_method(comm, out_dir, times, method, quiet=quiet, restart=restart,
                            case=case, **options)
        method = record.sim.settings.method
        size = None if restart else options.get("cell_size") or spec["cell_size"][method]
        records[method], results[method] = record, rod_summary(record, size, restart)
        if record.status == "interrupted":
            break  # (the methods not run yet are left out)
    rod_comparisons(out_dir, records, times)
    summary = case_summary(results, case=case, figure_times_s=list(times),
                           sph_energy=options.get("sph_energy", "constitutive"))
    write_summary(comm, out_dir, summary, quiet)
    return summary


def write_summary(comm, out_dir: Path, summary: dict, quiet: bool = False) -> None:
    """Rank 0 writes ``summary.json`` into ``out_dir`` (and prints it unless ``quiet``)."""
    if comm.rank == 0:
        (Path(out_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
        if not quiet:
            print(json.dumps(summary, indent=2))


def case_summary(results: dict, **inputs) -> dict:
    """The summary of several methods' runs: ``inputs``, the status and signal of the
    worst-ended run (by exit status) and each method's summary under "methods"."""
    from .cli import exit_status

    worst = max(results.values(), key=lambda r: exit_status(r["status"], r["signal"] or 0))
    return {**inputs, "status": worst["status"], "signal": worst["signal"],
            "methods": results}


# -- any scene (a user's mesh) ------------------------------------------------------------------
def scene_run(scene, settings: Settings, out: str | os.PathLike = "out_fesph",
              paraview: int = 25, paraview_every: float | None = None,
              checkpoint_every: float | None = None, quiet: bool = False,
              **inputs) -> dict:
    """Collective. Any scene with ``settings``, outputs in ``out`` (a figure at the end);
    ``inputs`` go into the summary. Returns the summary (also ``OUT/summary.json``): the
    bodies' mass and momentum and :func:`run_summary`."""
    comm = scene.comm
    out_dir = check_writable(comm, out)
    sim = Simulation(scene, settings)
    p0 = sim.momentum().tolist()
    record = drive(sim, outputs_for(out_dir, settings.end_time, paraview, paraview_every,
                                    checkpoint_every=checkpoint_every, quiet=quiet))
    summary = {"method": settings.method, "mode": scene.mode, **inputs,
               "momentum_kg_m_s": {"start": p0, "end": sim.momentum().tolist()},
               **run_summary(record)}
    finish(record, summary, quiet, final_figure="deformation_final.png")
    return summary
