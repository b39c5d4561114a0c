#!/usr/bin/env bash
# The main job on a simulated rig, from nothing: set up, then `rig demo` (extra arguments are passed on).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
exec .venv/bin/rig demo "$@"
