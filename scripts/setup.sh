#!/usr/bin/env bash
# Create .venv (once) and install llm4marl into it with the pinned versions. Idempotent; sourced
# by scripts/main.sh and scripts/test.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv and installing llm4marl (the first time builds llama-cpp-python: ~5 min)" >&2
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip > /dev/null 2>&1 || true  # an old pip still works
fi
log=$(mktemp)  # pip's chatter (build-backend notices) is shown only if the install fails
if ! .venv/bin/python -m pip install -q -c constraints.txt -e ".[dev]" > "$log" 2>&1; then
  cat "$log" >&2
  echo "setup: installing llm4marl failed (the log is above)" >&2
  exit 1
fi
rm -f "$log"
.venv/bin/python -c "import llm4marl, multigrid, pyarrow, duckdb" # fail here, not later, if the install is broken
export PATH="$PWD/.venv/bin:$PATH"
