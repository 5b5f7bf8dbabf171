"""Compiled kernels: the one decorator, the on-disk cache and the compile-time record.

Every hot loop of the package is a function decorated with :func:`kernel` (Numba, no
Python objects, cached on disk). Conventions for a kernel that Python calls:

- **Arguments**: arrays, scalars and tuples of them, at most 15 parameters. A tuple groups
  arrays that belong together (``nodes = (x, v, mass)``) and holds **at most four arrays**:
  Numba 0.56 (Debian 12) types a tuple argument by a fingerprint of at most 40 bytes, about
  four arrays; a longer one is garbled and every call then falls back to the slow typing in
  Python (``_typeof.c``, ``string_writer_ensure`` copies nothing out of its static buffer;
  fixed in later Numba). ``tests/unit/test_dispatch.py`` runs scenes of every method and
  checks that no kernel call of the time loop takes that path.
- **Arrays** are C-contiguous and writeable (a read-only or strided array is another type:
  another compilation), float64 or int64 (bool for masks).
- Kernels compose: a kernel may call others (their arguments are free of that limit).
  LLVM inlines small functions of scalars; a function called per point or per pair that
  takes arrays (and so reference-counts them on every call) is inlined at Numba's level
  with ``kernel(inline=True)`` (measured in benchmarks/MEASUREMENTS.md: a per-point
  constitutive update not inlined cost twice the loop; small scalar helpers inlined that
  way cost 70 % more than left to LLVM).

The cache (``__pycache__`` next to each module) is made at set-up by ``python -m
fesph_fenicsx warm-up`` (:mod:`fesph_fenicsx.warmup`). Numba notices a change in a kernel's
own file, not in a kernel it calls from another module, so :func:`drop_stale_cache` stamps
the cache with a hash of all the package's sources and drops it when they change.
:func:`compile_seconds` is the time spent compiling in this process so far.
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import numba
from numba.core import event

_STAMP = "fesph_sources.sha1"
_PACKAGE = Path(__file__).parent


def kernel(fn=None, *, inline: bool = False):
    """Compile ``fn`` with Numba (nopython, cached, NumPy's error model: 0/0 is NaN, not an
    exception). ``inline=True`` inlines it into its callers at Numba's IR level (see the
    module docstring)."""
    options = {"cache": True, "error_model": "numpy"}
    if inline:
        options["inline"] = "always"
    if fn is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(fn)


class _CompileTimer(event.Listener):
    """Adds up the wall time of the outermost Numba compilations (nested ones are inside)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._depth = 0
        self._t0 = 0.0

    def on_start(self, ev) -> None:
        if self._depth == 0:
            self._t0 = time.perf_counter()
        self._depth += 1

    def on_end(self, ev) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._t0


_TIMER = _CompileTimer()
event.register("numba:compile", _TIMER)


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels so far (0 with a warm cache)."""
    return _TIMER.seconds


def sources_hash(package_dir: Path = _PACKAGE) -> str:
    """SHA-1 over the package's ``*.py`` files (relative names and contents, in order)."""
    h = hashlib.sha1()
    for f in sorted(package_dir.rglob("*.py")):
        h.update(str(f.relative_to(package_dir)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def drop_stale_cache(package_dir: Path = _PACKAGE) -> bool:
    """Remove the package's cached kernels if its sources changed since they were stamped;
    True if it removed anything. Best effort: a read-only install is left alone."""
    package_dir = Path(package_dir)
    stamp = package_dir / "__pycache__" / _STAMP
    digest = sources_hash(package_dir)
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    removed = False
    try:
        for f in [*package_dir.rglob("__pycache__/*.nbi"), *package_dir.rglob("__pycache__/*.nbc")]:
            try:
                f.unlink()
                removed = True
            except FileNotFoundError:  # another rank got there first
                pass
        stamp.parent.mkdir(exist_ok=True)
        tmp = stamp.parent / f"{_STAMP}.{os.getpid()}"
        tmp.write_text(digest)
        os.replace(tmp, stamp)  # atomic: ranks starting together write the same stamp
    except OSError:
        pass
    return removed
