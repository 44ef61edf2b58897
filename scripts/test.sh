#!/usr/bin/env bash
# Sets everything up, then runs the test suite (headless rendering included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# one worker a core (the tests are single-threaded), local Ray instances one at a time;
# the slowest tests listed at the end, to keep the suite's time in view
exec .venv/bin/python -m pytest -q -n logical --dist loadgroup --durations=15 "$@"
