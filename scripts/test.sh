#!/usr/bin/env bash
# Sets everything up, then runs the test suite (headless rendering included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# one worker a core (the tests are single-threaded), local Ray instances one at a time
exec .venv/bin/python -m pytest -q -n logical --dist loadgroup "$@"
