"""Runs that end early without losing what they have: SIGINT and SIGTERM end Simulation.run
after the step under way on every rank alike; history rows are written as they come; the
demos' command lines refuse bad numbers by name and give a run's end as their exit code.

(The demos interrupted mid-run, serial and under mpirun, are tests/physics/test_demos.py.)
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import signal

import pytest

from fesph_fenicsx import cli
from fesph_fenicsx.output import HistoryCSV

from .helpers import COMM, SMALL_LATTICE, sph_taylor


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_the_run_after_the_step_under_way(signum):
    """A signal caught on rank 0 only, during step 5, ends the run at the end of step 6
    (the step under way when the ranks next agree) on every rank, with status
    "interrupted" and the signal; the handlers in place before run() are restored."""
    sim = sph_taylor(lattice=SMALL_LATTICE, end_time=20e-6)
    before = signal.getsignal(signum)  # (gmsh, which made the scene, sets SIGINT's)

    def send(s):
        if s.n == 5 and COMM.rank == 0:
            os.kill(os.getpid(), signum)

    assert sim.run(callback=send) is False
    assert (sim.n, sim.status, sim.interrupted_by) == (6, "interrupted", signum)
    assert COMM.allgather(sim.n) == [6] * COMM.size
    assert signal.getsignal(signum) is before
    assert sim.t < 20e-6


@pytest.mark.skipif(COMM.size > 1, reason="a second signal stops one rank at once: serial")
def test_a_second_signal_stops_at_once():
    """Two signals: the second raises KeyboardInterrupt where the run is."""
    sim = sph_taylor(lattice=SMALL_LATTICE, end_time=20e-6)

    def send(s):
        if s.n == 3:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        sim.run(callback=send)
    assert sim.n == 3


def test_signals_are_left_alone_when_asked():
    """With catch_signals=False run() installs no handler."""
    sim = sph_taylor(lattice=SMALL_LATTICE, end_time=20e-6)
    seen = []
    sim.run(callback=lambda s: seen.append(signal.getsignal(signal.SIGTERM)),
            until=1e-6, catch_signals=False)
    assert seen and all(h is signal.getsignal(signal.SIGTERM) for h in seen)


# -- history rows as they come --------------------------------------------------------------
def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_history_csv_holds_every_row_written_so_far(tmp_path):
    """Each update appends the new rows and flushes them (a reader sees them before close);
    a row with a new key rewrites the file with that column."""
    path = tmp_path / "history.csv"
    rows = [{"time": 0.0, "kinetic": 1.5}, {"time": 1e-7, "kinetic": 1.25}]
    h = HistoryCSV(path)
    h.update(rows[:1])
    assert read_rows(path) == [{"time": "0.0", "kinetic": "1.5"}]
    h.update(rows)
    assert [r["kinetic"] for r in read_rows(path)] == ["1.5", "1.25"]
    rows.append({"time": 2e-7, "kinetic": 1.0, "particles": 3})
    h.update(rows)
    got = read_rows(path)
    assert list(got[0]) == ["time", "kinetic", "particles"]
    assert [r["particles"] for r in got] == ["", "", "3"]
    h.close()
    h.close()
    assert len(read_rows(path)) == 3


# -- the demos' command lines ---------------------------------------------------------------
def parser():
    p = argparse.ArgumentParser(prog="demo")
    p.add_argument("--end-time", type=cli.end_time)
    p.add_argument("--cell-size", type=cli.positive("m"))
    p.add_argument("--resolution", type=cli.positive("refinement", integer=True))
    p.add_argument("--shift", type=float)
    return p


@pytest.mark.parametrize(("argv", "words"), [
    (["--end-time", "-1e-6"], r"--end-time: must be > 0 \(s\), got -1e-6"),
    (["--end-time", "150"], r"--end-time: 150 s is longer .* 150 µs is 0.00015"),
    (["--end-time", "nan"], r"--end-time: must be > 0"),
    (["--cell-size", "0"], r"--cell-size: must be > 0 \(m\), got 0"),
    (["--cell-size", "1mm"], r"--cell-size: expected a number \(m\), got '1mm'"),
    (["--resolution", "0"], r"--resolution: must be > 0"),
    (["--resolution", "1.5"], r"--resolution: expected an integer"),
])
def test_bad_numbers_on_the_command_line(capsys, argv, words):
    """A negative, zero, µs-looking or unreadable number is refused naming the option, its
    unit and the value (a negative number was argparse's "expected one argument")."""
    with pytest.raises(SystemExit) as stop:
        cli.parse(parser(), argv)
    assert stop.value.code == 2
    assert re.search(words, capsys.readouterr().err)


def test_negative_numbers_parse():
    """A negative value reaches the option's type (here one that allows it)."""
    assert cli.parse(parser(), ["--shift", "-2.5e-3"]).shift == -2.5e-3
    assert cli.parse(parser(), ["--end-time", "3e-6"]).end_time == 3e-6


def test_exit_status():
    """0 only for a run that reached its end; 128 + the signal, 2 unstable, 3 max_steps."""
    assert cli.exit_status("end_time") == cli.exit_status("rest") == 0
    assert cli.exit_status("interrupted", signal.SIGTERM) == 143
    assert cli.exit_status("unstable") == 2 and cli.exit_status("max_steps") == 3
