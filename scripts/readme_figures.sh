#!/usr/bin/env bash
# Regenerate the README's figures (docs/figures/*.png), one per paper case: the three
# methods side by side at the paper's last figure time. Takes a few minutes serially;
# the demos' full outputs stay in out_*/ (not kept in the repository).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
mkdir -p docs/figures
.venv/bin/python demos/demo_taylor_compare.py --time 40e-6 --out out_taylor_compare
cp out_taylor_compare/comparison_40us.png docs/figures/taylor_40us.png
.venv/bin/python demos/demo_rod_target.py rod-plate --quiet --out out_rod_plate
cp out_rod_plate/comparison_10us.png docs/figures/rod_plate_10us.png
.venv/bin/python demos/demo_rod_target.py half-space --quiet --out out_rod_half_space
cp out_rod_half_space/comparison_20us.png docs/figures/half_space_20us.png
