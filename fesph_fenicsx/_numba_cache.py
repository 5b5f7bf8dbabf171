"""Numba's on-disk cache, kept in step with the package's sources.

``cache=True`` stores each compiled kernel in ``__pycache__`` and recompiles it when its own
source file changes, but not when a kernel it calls from another module changes
(``fe._cell_update_kernel`` calls ``constitutive._update_kernel``, for instance): after such
an edit the caller would keep running the old callee. So the package stamps the cache with a
hash of all its sources and drops every cached kernel when the hash changes. A fresh
checkout has no cache; an installed, unchanged package finds its stamp and keeps its cache.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_STAMP = "fesph_sources.sha1"


def sources_hash(package_dir: Path) -> str:
    """SHA-1 over the package's ``*.py`` files (names and contents, in name order)."""
    h = hashlib.sha1()
    for f in sorted(package_dir.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def drop_stale(package_dir: Path | None = None) -> bool:
    """Remove the package's cached kernels if its sources changed since they were stamped;
    True if it removed anything. Best effort: a read-only install is left alone."""
    package_dir = Path(__file__).parent if package_dir is None else Path(package_dir)
    cache = package_dir / "__pycache__"
    stamp = cache / _STAMP
    digest = sources_hash(package_dir)
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    removed = False
    try:
        for f in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
            try:
                f.unlink()
                removed = True
            except FileNotFoundError:  # another rank got there first
                pass
        cache.mkdir(exist_ok=True)
        tmp = cache / f"{_STAMP}.{os.getpid()}"
        tmp.write_text(digest)
        os.replace(tmp, stamp)  # atomic: ranks starting together write the same stamp
    except OSError:
        pass
    return removed
