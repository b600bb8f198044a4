#!/usr/bin/env bash
# Run the test suite (creates/reuses .venv). Extra arguments go to pytest.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
ruff check .
ruff format --check .
python -m pytest "$@"
