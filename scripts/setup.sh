#!/usr/bin/env bash
# Installs everything earlywarn needs on a fresh Debian machine: the system libraries for
# headless MuJoCo rendering (EGL and OSMesa), then a Python 3.11 venv with pinned packages.
#   bash scripts/setup.sh        # what `make study` runs
#   bash scripts/setup.sh test   # `make test`: also Debian's Slurm and munge, for the single-node
#                                # cluster tests/workflow/test_slurm.py brings up (never installed
#                                # for a study: a cluster's login node has its own Slurm)
set -euo pipefail
cd "$(dirname "$0")/.."

apt_pkgs=(libegl1 libgl1 libgles2 libglvnd0 libegl-mesa0 libgl1-mesa-dri libosmesa6)
if [ "${1:-}" = test ]; then
  apt_pkgs+=(slurmctld slurmd slurm-client munge)
fi
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11), "earlywarn needs Python 3.11 (Snakemake 9 needs >= 3.11; the pins are for 3.11)"'
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip==24.3.1 2>/dev/null || true
# torch==2.13.0 resolves to the CPU build (pin in constraints.txt); never an unpinned torch.
.venv/bin/python -m pip install -q -c constraints.txt -e ".[test]"
# robosuite's documented switch for its "No private macro file found!" warnings: a private macro
# file (a copy of its defaults, so nothing changes but the warnings on every import)
.venv/bin/python -c "import os, runpy, robosuite; p = os.path.join(robosuite.__path__[0], 'macros_private.py'); os.path.exists(p) or runpy.run_module('robosuite.scripts.setup_macros', run_name='__main__')" >/dev/null 2>&1
.venv/bin/python -c "import earlywarn, libero.libero, torch, sklearn, snakemake; print('setup: ok, torch', torch.__version__)"
