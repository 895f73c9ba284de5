#!/usr/bin/env bash
# Run the test suite (sets up first when needed). CI runs exactly this (.ci/run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --no-demo
exec .venv/bin/python -m pytest -q -n 2 --durations=15 tests "$@"
