#!/usr/bin/env bash
# Sets everything up, then runs the test suite (headless rendering included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q "$@"
