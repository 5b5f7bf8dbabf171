#!/usr/bin/env bash
# The whole test suite: lint, then pytest serially and under mpirun -n 2.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
PY=.venv/bin/python
.venv/bin/ruff check fesph_fenicsx tests demos benchmarks meshes
echo "== serial ==" >&2
$PY -m pytest -q -p no:cacheprovider "$@"
echo "== mpirun -n 2 ==" >&2
mpirun -n 2 $PY -m mpi4py -m pytest -q -p no:cacheprovider "$@"
