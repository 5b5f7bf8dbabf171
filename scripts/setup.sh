#!/usr/bin/env bash
# Install what fesph_fenicsx needs on Debian 12 (or 13) and the package itself into .venv,
# and compile its kernels. Idempotent: does only what is missing. Run as root (or with sudo
# available).
set -euo pipefail
cd "$(dirname "$0")/.."
# (the package's dependencies, pyproject.toml; python3-pytest for the tests)
PKGS="python3-dolfinx python3-gmsh python3-mpi4py python3-scipy python3-numba \
python3-matplotlib python3-tqdm python3-pytest python3-venv \
python3-pip openmpi-bin"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; fi
missing=""
for p in $PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "setup: installing Debian packages:$missing" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q $missing >/dev/null
fi
# Debian's interpreter, whatever python3 comes first on PATH; the venv sees the system's
# DOLFINx through --system-site-packages.
if [ ! -x .venv/bin/python ]; then
  /usr/bin/python3 -m venv --system-site-packages .venv
fi
if ! .venv/bin/python -c "import fesph_fenicsx, ruff" 2>/dev/null \
   || [ pyproject.toml -nt .venv/.installed ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
  touch .venv/.installed
fi
# Compile and cache every kernel (a no-op once done for these sources; ~2 minutes when not),
# so that the first run after set-up compiles nothing.
source scripts/env.sh
.venv/bin/python -m fesph_fenicsx warm-up
