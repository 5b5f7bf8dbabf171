"""Command-line helpers shared by the demos: a quiet console, checked numbers with units,
negative numbers that parse, and the exit status of a run.

argparse reads ``--end-time -1e-6`` as two options ("expected one argument"), so
:func:`parse` joins an option and a negative number that follows it (``--end-time=-1e-6``)
before parsing; the option's type then says what is wrong with the value.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys

#: Simulated times above this are refused by :func:`end_time`: impact runs last µs to ms,
#: so a larger value is a time meant in µs (``--end-time 150``).
MAX_END_TIME = 1.0e-2  # s

_NEGATIVE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def quiet_console(comm, notice: bool = True) -> None:
    """Keep the console to the run's own output: FFCx, UFL and DOLFINx log warnings only,
    and the INFO lines of the C compiler runs (FFCx 0.5 compiles forms through cffi and
    distutils, which set the root logger to INFO: "INFO:root:running build_ext", some 40
    lines; FEniCS/ffcx#553) are dropped. With ``notice``, rank 0 says so when the kernels
    are not compiled yet (the first run after a change, without set-up's warm-up)."""
    for name in ("ffcx", "UFL", "ufl", "dolfinx"):
        logging.getLogger(name).setLevel(logging.WARNING)
    root = logging.getLogger()
    if _drop_build_info not in root.filters:
        root.addFilter(_drop_build_info)
    from .warmup import is_current

    if notice and comm.rank == 0 and not is_current():
        print("fesph_fenicsx: compiling kernels, once (about 2 min; set-up does it ahead: "
              "python -m fesph_fenicsx warm-up)", file=sys.stderr, flush=True)


def _drop_build_info(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or not any(
        part in record.pathname for part in ("distutils", "setuptools", "cffi"))


def parse(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """``parser.parse_args(argv)`` with negative numbers accepted as option values."""
    argv = list(sys.argv[1:] if argv is None else argv)
    joined = []
    for arg in argv:
        if (joined and joined[-1].startswith("--") and "=" not in joined[-1]
                and _NEGATIVE.match(arg)):
            joined[-1] = f"{joined[-1]}={arg}"
        else:
            joined.append(arg)
    return parser.parse_args(joined)


def positive(unit: str, integer: bool = False):
    """An argparse type: a finite number > 0 (an integer ≥ 1 with ``integer``), ``unit``
    named in the error."""

    def convert(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind} ({unit}), got {text!r}")
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be > 0 ({unit}), got {text}")
        return value

    convert.__name__ = "positive integer" if integer else "positive number"
    return convert


def end_time(text: str) -> float:
    """An argparse type: a simulated end time in s, > 0 and at most :data:`MAX_END_TIME`."""
    value = positive("s")(text)
    if value > MAX_END_TIME:
        raise argparse.ArgumentTypeError(
            f"{text} s is longer than any impact run ({MAX_END_TIME:g} s at most here); "
            f"times are in s: {text} µs is {value * 1e-6:g}")
    return value


def exit_status(status: str, signum: int = 0) -> int:
    """The process exit code of a run that ended with ``status`` (Simulation.status, or
    "unstable"): 0 when it reached its end, 128 + the signal when interrupted (the shell's
    convention), 2 when stopped unstable, 3 at max_steps."""
    if status in ("end_time", "rest"):
        return 0
    if status == "interrupted":
        return 128 + (signum or signal.SIGINT)
    return {"unstable": 2, "max_steps": 3}.get(status, 1)
