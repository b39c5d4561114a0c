#!/usr/bin/env bash
# Set-up for a fresh machine, idempotent: system packages, a virtual environment at .venv/, the project.
# Used by scripts/demo.sh and scripts/test.sh; safe to run again (it skips what is already done).
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need_apt+=(libusb-1.0-0)
# GNU OpenMP: the threading layer of the compiled fusion kernels (reconstruct/tsdfkernels.py)
dpkg -s libgomp1 >/dev/null 2>&1 || need_apt+=(libgomp1)
# the browser tests (pytest -m browser) drive Debian's chromium through playwright: no browser download
dpkg -s chromium >/dev/null 2>&1 || need_apt+=(chromium)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get install -y -q "${need_apt[@]}" >/dev/null 2>&1 || {
    $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q "${need_apt[@]}" >/dev/null
  }
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi

# reinstall only when the project's dependencies changed
stamp=.venv/.rigcap-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing the project and its dependencies into .venv (first time: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first, pinned: the CPU build that lies on this machine's disk (a plain 'torch' pulls CUDA)
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[dev]"
  echo "$want" > "$stamp"
fi

# the anny body model is built once (~50 s) and cached here
export ANNY_CACHE_DIR="${ANNY_CACHE_DIR:-$PWD/.cache/anny}"
mkdir -p "$ANNY_CACHE_DIR"

# the compiled fusion kernels (Numba) are compiled once into their cache beside the modules (~30 s the first
# time, ~3 s to check later), so no job, test or demo process compiles them again
.venv/bin/python -c "from reconstruct.tsdfkernels import compile_kernels; compile_kernels()"

# what a first start of the default rig needs, built once (~3 min the first time, ~2 s to check later), so no
# camera worker builds it: the anny body model's cache, and every camera's live clip (rig/backends/sim.py) in
# the clip cache of this checkout (RIGCAP_CACHE, which the daemon tests use too): 8 frames for `rig daemon` and
# `rig demo`, 4 for the daemon tests (CLIP_FRAMES in tests/rig/daemon/conftest.py)
export RIGCAP_CACHE="${RIGCAP_CACHE:-$PWD/.cache}"
.venv/bin/python - <<'EOF'
import os
from pathlib import Path

from rig.backends.sim import DEFAULT_CLIP_FRAMES, warm_clips
from rig.config import load_rig_config

if not any(Path(os.environ["ANNY_CACHE_DIR"]).glob("v*/*.safetensors")):
    print("setup: building the anny body model's cache (first time: a minute or two)", flush=True)
    from rig.sim.body import anny_model

    anny_model()
config = Path("configs/rigs/sim-4cam.yaml")
rig = load_rig_config(config)
for frames in (DEFAULT_CLIP_FRAMES, 4):

    def said(phase: str, done: int | None, total: int | None, frames: int = frames) -> None:
        if phase == "rendering clips" and done == 0:
            print(f"setup: rendering the {rig.name} clips ({frames} frames per camera)", flush=True)

    warm_clips(rig, frames, config.parent, said)
EOF
