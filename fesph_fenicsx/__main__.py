"""``python -m fesph_fenicsx``: the ``fesph`` command (:func:`fesph_fenicsx.cli.main`):
``run`` a case, a scene file or a mesh; list the ``materials``; ``warm-up`` the kernels."""

from __future__ import annotations

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
