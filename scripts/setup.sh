#!/usr/bin/env bash
# Create .venv (once) and install llm4marl into it with the pinned versions. Idempotent; sourced
# by scripts/main.sh and scripts/test.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev]" 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import llm4marl, multigrid, pyarrow, duckdb" # fail here, not later, if the install is broken
export PATH="$PWD/.venv/bin:$PATH"
