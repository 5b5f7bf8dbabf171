"""The warm-up and the kernel cache (:mod:`fesph_fenicsx.warmup`, :mod:`fesph_fenicsx.jit`).

The warm-up compiles every kernel with the types real runs use, so a run after it loads and
never compiles: :func:`fesph_fenicsx.jit.compile_seconds` stays where it was. The check runs
in this process (collective) and, from the serial session, in fresh interpreters on one and
on two ranks (in this process earlier tests may already have loaded every kernel). The cache
is dropped when any source of the package changes (:func:`fesph_fenicsx.jit.drop_stale_cache`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fesph_fenicsx import jit
from fesph_fenicsx.warmup import warm_up

from .helpers import COMM, coupled_taylor, fe_rod_plate, run_fresh, sph_taylor

TESTS = Path(__file__).resolve().parents[1]  # (the child imports unit.helpers from here)

#: The runs of the check: a coupled Taylor run to 6 µs (conversions, ghosts, particle slide
#: lines), a pure-SPH Taylor run on the paper's lattice, an FE rod on a plate (two bodies).
RUNS = """
from mpi4py import MPI
from fesph_fenicsx import jit
from fesph_fenicsx.warmup import warm_up
from unit.helpers import coupled_taylor, fe_rod_plate, sph_taylor
comm = MPI.COMM_WORLD
warm_up(comm, quiet=True)
c0 = jit.compile_seconds()
sim = coupled_taylor(comm, end_time=6e-6)
sim.run()
assert sim.particles.n > 0, "no conversion"
sph_taylor(comm, end_time=2e-6).run()
fe_rod_plate(comm, end_time=3e-6).run()
compiled = comm.gather(jit.compile_seconds() - c0)
if comm.rank == 0:
    print("compiled", " ".join(repr(c) for c in compiled))
"""


def test_warm_up_covers_the_types_of_real_runs():
    """Collective. After warm_up (a no-op: the cache of this checkout is current) a coupled
    Taylor run to 6 µs, a pure-SPH Taylor run and an FE rod-on-plate run compile nothing."""
    assert warm_up(COMM, quiet=True) == 0.0
    c0 = jit.compile_seconds()
    sim = coupled_taylor(end_time=6e-6)
    sim.run()
    assert sim.particles.n > 0, "no conversion: the coupled stages did not run"
    sph_taylor(end_time=2e-6).run()
    fe_rod_plate(end_time=3e-6).run()
    compiled = COMM.allgather(jit.compile_seconds() - c0)
    assert compiled == [0.0] * COMM.size, f"seconds compiling per rank: {compiled}"


@pytest.mark.parametrize("ranks", [1, 2])
def test_a_fresh_process_compiles_nothing(ranks):
    """In a fresh interpreter (one rank, and two under mpirun) the runs of
    :func:`test_warm_up_covers_the_types_of_real_runs` after the warm-up compile nothing:
    every kernel they call loads from the cache."""
    if COMM.size > 1:
        pytest.skip("spawned from the serial session (an MPI rank does not start mpirun)")
    code = f"import sys; sys.path.insert(0, {str(TESTS)!r})\n{RUNS}"
    out = run_fresh(code, ranks=ranks)
    assert out.returncode == 0, f"exit {out.returncode}: {out.stderr[-3000:]}"
    lines = [line.split()[1:] for line in out.stdout.splitlines()
             if line.startswith("compiled")]
    assert len(lines) == 1 and [float(c) for c in lines[0]] == [0.0] * ranks, out.stdout


def make_package(root):
    """A fake package: two sources and a cache of one kernel of b.py."""
    (root / "a.py").write_text("x = 1\n")
    (root / "b.py").write_text("y = 2\n")
    (root / "__pycache__").mkdir()


def fill_cache(root) -> None:
    for name in ("b.f-1.py311.nbi", "b.f-1.py311.1.nbc"):
        (root / "__pycache__" / name).write_bytes(b"kernel")


def cached(root) -> list[str]:
    return sorted(p.name for p in (root / "__pycache__").glob("*.nb?"))


def test_drop_stale_cache(tmp_path):
    """drop_stale_cache stamps the cache with the hash of the sources: without a stamp it
    drops the cached kernels and writes one; with the sources unchanged it keeps them; a
    change in any source (not only the kernel's own module) drops them and updates the
    stamp (Numba notices changes in a kernel's own file only)."""
    make_package(tmp_path)
    fill_cache(tmp_path)
    stamp = tmp_path / "__pycache__" / "fesph_sources.sha1"
    assert jit.drop_stale_cache(tmp_path) is True  # no stamp yet: unknown sources
    assert cached(tmp_path) == [] and stamp.read_text() == jit.sources_hash(tmp_path)
    fill_cache(tmp_path)
    assert jit.drop_stale_cache(tmp_path) is False  # unchanged sources keep the cache
    assert cached(tmp_path) == ["b.f-1.py311.1.nbc", "b.f-1.py311.nbi"]
    before = stamp.read_text()
    (tmp_path / "a.py").write_text("x = 3\n")  # a change in another module than b's
    assert jit.drop_stale_cache(tmp_path) is True
    assert cached(tmp_path) == []
    assert stamp.read_text() == jit.sources_hash(tmp_path) != before
    fill_cache(tmp_path)
    assert jit.drop_stale_cache(tmp_path) is False and len(cached(tmp_path)) == 2


def test_sources_hash_covers_names_and_contents(tmp_path):
    """sources_hash changes with a file's contents, a file's name and a new file, and is
    the same for the same sources."""
    make_package(tmp_path)
    h0 = jit.sources_hash(tmp_path)
    assert jit.sources_hash(tmp_path) == h0
    (tmp_path / "b.py").write_text("y = 3\n")
    h1 = jit.sources_hash(tmp_path)
    (tmp_path / "b.py").rename(tmp_path / "c.py")
    h2 = jit.sources_hash(tmp_path)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "d.py").write_text("")
    h3 = jit.sources_hash(tmp_path)
    assert len({h0, h1, h2, h3}) == 4
