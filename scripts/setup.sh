#!/usr/bin/env bash
# Sets up everything the project needs, from a bare Debian with Python 3.11:
# the system libraries for headless EGL rendering, a virtual environment in .venv,
# torch==2.13.0 (the CPU build) first, then the package with its dev extra, the simulation
# stack pinned by constraints.txt.
# Safe to run again: it skips what is already done.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "error: $PYTHON must be Python >= 3.11 (set PYTHON=/path/to/python3.11)" >&2; exit 1
fi

# EGL through Mesa (llvmpipe when there is no GPU): the loader, Mesa's vendor library,
# its DRI drivers and the GL dispatch library that PyOpenGL loads.
GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libgl1"
missing=""
if command -v dpkg-query >/dev/null; then
    for package in $GL_PACKAGES; do
        dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "ok installed" \
            || missing="$missing $package"
    done
fi
if ! "$PYTHON" -c 'import ensurepip, venv' 2>/dev/null; then
    missing="$missing python3-venv"
fi
if [ -n "$missing" ]; then
    if [ "$(id -u)" != 0 ]; then  # both commands, so that the first is not the last one shown
        echo "error: missing system packages:$missing; run:" >&2
        echo "  sudo apt-get update && sudo apt-get install -y$missing" >&2
        exit 1
    fi
    echo "installing system packages:$missing"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing
fi

stamp="$VENV/.aif-testbed-installed"
digest=$(cat pyproject.toml constraints.txt scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$digest" ]; then exit 0; fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
# The pinned CPU build must come first: an unpinned torch pulls several GB of CUDA.
"$VENV/bin/python" -m pip install -q --disable-pip-version-check torch==2.13.0
# constraints.txt pins the simulation stack the committed results were acted with
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[dev]"
echo "$digest" > "$stamp"
echo "set up $VENV"
