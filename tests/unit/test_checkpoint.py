"""Checkpoint and restart (fesph_fenicsx.solver.checkpoint): a restarted run takes the same
steps with the same bits as the run it continues — serially and on the same number of
ranks under mpirun — and a file that is not a checkpoint is refused by name.

(The demo's --checkpoint-every / --restart: tests/physics/test_demos.py.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fesph_fenicsx import Settings, Simulation
from fesph_fenicsx.cases import taylor_scene

from .helpers import COMM, SMALL_LATTICE


def shared_path(tmp_path, name: str) -> Path:
    """A path in rank 0's tmp folder (the checkpoint is written and read by rank 0)."""
    return Path(COMM.bcast(str(tmp_path), root=0)) / name


def state(sim: Simulation) -> dict:
    """What a run's result is made of: nodes, cells, particles, time, steps, energies."""
    fe, P = sim.fe, sim.particles
    st = fe.state
    return {"x": fe.x, "v": fe.v, "active": fe.active, "sdev": st.sdev, "p": st.p,
            "eps_p": st.eps_p, "px": P.x, "pv": P.v, "pm": P.m, "t": sim.t, "n": sim.n,
            "energy_error": sim.energy_error(), "booked": sim.booked_totals(),
            "conversions": sim.conversions}


def assert_same_bits(a: dict, b: dict) -> None:
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].shape == b[k].shape and np.array_equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], (k, a[k], b[k])


@pytest.mark.parametrize(("method", "t_save"), [("coupled", 20e-6), ("sph", 5e-6),
                                                ("fe", 10e-6)])
def test_a_restarted_run_continues_bit_for_bit(tmp_path, method, t_save):
    """The Taylor bar saved at t_save (coupled: 20 µs, after its first conversions) and
    restarted takes the same steps as the run that saved it, to rest: every node, cell and
    particle, the history rows after the save and the energy terms are the same bits."""
    lattice = SMALL_LATTICE if method == "sph" else None
    a = Simulation(taylor_scene(COMM, 1), Settings(method=method, end_time=60e-6,
                                                   lattice=lattice))
    a.run(until=t_save)
    path = shared_path(tmp_path, f"{method}.pkl")
    a.checkpoint(path)
    b = Simulation.restart(path, COMM)
    assert (b.t, b.n, len(b.history)) == (a.t, a.n, len(a.history))
    if method == "coupled":
        assert b.particles.n > 0
    a.run()
    b.run()
    assert b.status == a.status and b.n > len(b.history) > 0
    assert b.history == a.history
    assert_same_bits(state(a), state(b))


def test_not_a_checkpoint_is_refused(tmp_path):
    """A file that is not a checkpoint is a ValueError naming it, on every rank."""
    path = shared_path(tmp_path, "not_a_checkpoint.pkl")
    if COMM.rank == 0:
        path.write_bytes(b"this is not a pickle")
    COMM.barrier()
    with pytest.raises(ValueError, match=r"restart: checkpoint '.*not_a_checkpoint\.pkl'"):
        Simulation.restart(path, COMM)
