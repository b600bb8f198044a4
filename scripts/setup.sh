#!/usr/bin/env bash
# Create or reuse the local virtual environment and install what the project needs.
# Sourced by scripts/test.sh and scripts/reproduce.sh; safe to run on its own.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CROWDSWITCH_VENV:-$ROOT/.venv}"
PY="$(command -v python3.11 || command -v python3)"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
fi
STAMP="$VENV/.crowdswitch-installed"
WANT="$(cat "$ROOT/pyproject.toml" "$ROOT/scripts/setup.sh" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  echo "[setup] installing dependencies into $VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
  # torch first and pinned: the local CPU wheel; an unpinned torch would pull a CUDA build.
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$ROOT[dev,zoo,docs]"
  # the RVO2 oracle for the ORCA tests; its declared dependency (ir-sim) is not needed
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps "pyrvo==0.4.3"
  # ROS 2 Jazzy's Python client, the [ros] extra (its pins: pyproject.toml), for the ROS node's tests; where
  # it cannot be installed (no wheels for this platform or Python) tests/test_ros.py skips and says why
  if ! "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$ROOT[ros]"; then
    echo "[setup] ROS 2 Python client (the [ros] extra) not installed: the ROS tests will be skipped"
  fi
  # Ray (the [ray] extra) for the sweep's Ray executor; without it tests/test_sweep.py skips its Ray tests
  if ! "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$ROOT[ray]"; then
    echo "[setup] Ray (the [ray] extra) not installed: the Ray sweep tests will be skipped"
  fi
  echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
# numba compiles the simulator's kernels on first use, one at a time inside whatever runs first: compile
# them here instead, side by side (crowdsim.precompile; a few seconds when they are cached already). A
# failure here stops nothing: the kernels then compile on first use, and the job reports what is wrong.
if ! "$VENV/bin/python" -m crowdsim.precompile; then
  echo "[setup] crowdsim.precompile failed: the simulator's kernels will compile on first use"
fi
