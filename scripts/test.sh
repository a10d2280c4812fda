#!/usr/bin/env bash
# Set up (a venv with the project and its test extra) and run the default test suite.
#   bash scripts/test.sh            # uses ./.venv, creating it if needed
#   VENV=/tmp/v bash scripts/test.sh -k physics   # extra args go to pytest
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
"$VENV/bin/python" -m pip install -q -e ".[test]"
# Layering contracts (STYLE.md): core never imports envs/rigs, envs never imports rigs,
# the physics engine never imports torch.
# import-linter reads the package tree from disk, and envs/ and rigs/ only become subfolders of
# swarm_rl/ in a real install: lint a throw-away regular install of the current tree.
lint_dir=$(mktemp -d)
trap 'rm -rf "$lint_dir"' EXIT
"$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation --target "$lint_dir" . 2>/dev/null
rm -rf build
(cd "$lint_dir" && PYTHONPATH="$lint_dir" "$VENV/bin/lint-imports" --no-cache "$OLDPWD/pyproject.toml")
set +e
"$VENV/bin/pytest" "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$rc"
