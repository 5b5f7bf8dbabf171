#!/usr/bin/env bash
# The main demo: the Taylor impact with the coupled method; results and figures in
# out_taylor_impact/. Extra arguments go to the demo (see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
exec .venv/bin/python demos/demo_taylor_impact.py "$@"
