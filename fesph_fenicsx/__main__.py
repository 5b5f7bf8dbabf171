"""``python -m fesph_fenicsx warm-up``: compile and cache every kernel (see
:mod:`fesph_fenicsx.warmup`)."""

from __future__ import annotations

import argparse


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fesph_fenicsx",
                                     description="fesph_fenicsx maintenance commands")
    sub = parser.add_subparsers(dest="command", required=True)
    warm = sub.add_parser("warm-up", help="compile and cache every kernel (run by set-up)")
    warm.add_argument("--quiet", action="store_true", help="print nothing")
    args = parser.parse_args(argv)
    if args.command == "warm-up":
        from mpi4py import MPI

        from .cli import quiet_console
        from .warmup import warm_up

        quiet_console(MPI.COMM_WORLD, notice=False)
        warm_up(MPI.COMM_WORLD, quiet=args.quiet)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
