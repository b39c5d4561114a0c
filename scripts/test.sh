#!/usr/bin/env bash
# The test run, from nothing: set up, then lint (ruff), types (mypy), tests (pytest over every core, at most 4
# workers, the 30 slowest tests listed at the end; extra arguments go to it, e.g. -n 0 for one process).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
echo "== ruff"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
echo "== mypy"
.venv/bin/mypy
echo "== pytest"
exec .venv/bin/python -m pytest -n auto --maxprocesses 4 --durations=30 "$@"
