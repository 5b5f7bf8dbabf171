"""What the benchmark scripts share: the machine's description and the report's tables."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), or "" where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def machine_meta(comm) -> dict:
    """The machine, Python, ranks, date and load average of a benchmark run."""
    return {"machine": platform.node(), "processor": platform.processor() or _cpu_model(),
            "python": platform.python_version(), "ranks": comm.size,
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "load_average_at_end": [round(x, 2) for x in os.getloadavg()]}


def title(name: str, meta: dict) -> str:
    return (f"# {name} benchmark ({meta['date']}, {meta['ranks']} rank(s), "
            f"{meta['processor'] or 'cpu'}, Python {meta['python']}, load average at end "
            f"{meta['load_average_at_end']})")


def stage_table(rows: list[dict], keys: tuple[str, str], digits: int) -> list[str]:
    """Markdown rows of the per-stage seconds, one row per run, labelled by ``keys``."""
    names = sorted({s for r in rows for s in r["stages"]})
    lines = [f"| {keys[0]} | {keys[1]} | " + " | ".join(names) + " |",
             "|" + "---|" * (2 + len(names))]
    for r in rows:
        lines.append(f"| {r[keys[0]]} | {r[keys[1]]} | "
                     + " | ".join(f"{r['stages'].get(s, 0.0):.{digits}f}" for s in names)
                     + " |")
    return lines


def write(out: Path, payload: dict, lines: list[str], echo: bool = True) -> None:
    """``out``.json (the numbers) and ``out``.md (the tables), and the tables printed
    (unless not ``echo``)."""
    out.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    if echo:
        print("\n".join(lines))


def run_interleaved(sims: dict, order: list, piece: float) -> tuple[dict, int]:
    """Each simulation of ``sims`` in turn (``order``) to t = k·piece, k = 1, 2, ..., until
    none is still running: (this rank's wall per simulation, s; the number of pieces). So
    the machine's drifting speed hits them alike. A run stopped at max_steps counts as done
    (``status``; a version without it: ``finished``)."""
    def running(sim) -> bool:
        return sim.status == "running" if hasattr(sim, "status") else not sim.finished

    wall = dict.fromkeys(sims, 0.0)
    k = 0
    while any(running(s) for s in sims.values()):
        k += 1
        for name in order:
            t0 = time.perf_counter()
            sims[name].run(until=k * piece)
            wall[name] += time.perf_counter() - t0
    return wall, k
