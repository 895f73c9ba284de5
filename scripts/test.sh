#!/usr/bin/env bash
# Run the test suite (sets up first when needed). CI runs exactly this (.ci/run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --no-demo
.venv/bin/lint-imports --no-cache >/dev/null || { .venv/bin/lint-imports --no-cache; exit 1; }   # imports run one way (pyproject.toml)
exec .venv/bin/python -m pytest -q -n 2 --durations=15 tests "$@"
