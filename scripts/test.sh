#!/usr/bin/env bash
# Set up (a venv with the project and its test extra) and run the default test suite.
#   bash scripts/test.sh            # uses ./.venv, creating it if needed
#   VENV=/tmp/v bash scripts/test.sh -k physics   # extra args go to pytest
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
"$VENV/bin/python" -m pip install -q -e ".[test]"
# Layering contracts (STYLE.md): core never imports envs/rigs, envs never imports rigs,
# the physics engine never imports torch.
"$VENV/bin/lint-imports" --config pyproject.toml
set +e
"$VENV/bin/pytest" "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$rc"
