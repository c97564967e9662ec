#!/usr/bin/env bash
# Set up and run the checks: lint, then every test (CI runs exactly this via .ci/run).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/setup.sh
ruff check .
python -m pytest -q "$@"
