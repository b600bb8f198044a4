#!/usr/bin/env bash
# The main job: rerun the paper's study (creates/reuses .venv). Results land in ${OUT:-results/paper}.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
crowdswitch reproduce --out "${OUT:-results/paper}" --preset "${PRESET:-paper}" "$@"
