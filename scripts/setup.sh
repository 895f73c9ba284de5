#!/usr/bin/env bash
# Set up synth on a fresh Debian machine (root, Python 3.11) and render the bundled demo.
#   bash scripts/setup.sh            # system libraries, .venv, pinned packages, then the demo
#   bash scripts/setup.sh --no-demo  # set up only (what scripts/test.sh and CI call)
# Safe to rerun: each step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=1
[ "${1:-}" = "--no-demo" ] && DEMO=0

# 1. System libraries: Mesa EGL/OSMesa (offscreen OpenGL on the CPU), what Blender's module links,
#    libusb (Open3D imports it) and Chromium (the status page's browser test, driven by Playwright).
PKGS="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 libosmesa6 libglu1-mesa libglx-mesa0
      libx11-6 libxext6 libxrender1 libxi6 libxkbcommon0 libsm6 libice6 libxxf86vm1 libxfixes3
      libgomp1 libusb-1.0-0 libgbm1 chromium fonts-dejavu-core"
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY="$c"; break; fi
  done
fi
[ -n "$PY" ] || { echo "setup: Python 3.11 is required (set PYTHON=/path/to/python3.11)" >&2; exit 2; }
missing=""
for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
"$PY" -c 'import ensurepip, venv' 2>/dev/null || missing="$missing python3-venv python3.11-venv"
if [ -n "$missing" ]; then
  echo "setup: installing system packages:$missing"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

# 2. The virtual environment with pinned packages (constraints pin every transitive package too).
[ -x .venv/bin/python ] || "$PY" -m venv .venv
want="$(cat pyproject.toml scripts/constraints.txt | sha256sum | cut -c1-16)"
if [ "$(cat .venv/.synth-installed 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade "pip==26.3"
  # torch (the [torch] extra) is pinned as 2.13.0: a CPU build (2.13.0+cpu) where the machine's wheel
  # store or PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu offers one, else PyPI's.
  # No extra index is named here: where it cannot be reached, pip waits ~8 s on it for every package.
  .venv/bin/python -m pip install -q -c scripts/constraints.txt -e ".[all]"
  echo "$want" > .venv/.synth-installed
fi
[ -f assets/environments/license.txt ] || .venv/bin/python scripts/make_assets.py >/dev/null
echo "setup: ready ($(.venv/bin/python --version), $(.venv/bin/synth --version 2>/dev/null || echo synth))"

# 3. Warm caches: compile the numba kernels and build the sensor tables (once per machine, a few
#    minutes on a small CPU; the first generate would otherwise sit at 0 % meanwhile).
.venv/bin/synth warm

# 4. The main job on the bundled demo.
if [ "$DEMO" = 1 ]; then
  .venv/bin/synth validate scene_specs/demo.yaml
  .venv/bin/synth generate scene_specs/demo.yaml --out out/demo
  .venv/bin/synth preview scene_specs/demo.yaml --out out/demo_preview.png
  .venv/bin/synth info out/demo
fi
echo "setup: the command line is .venv/bin/synth (or: source .venv/bin/activate, then synth ...)"
