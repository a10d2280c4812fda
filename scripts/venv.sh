# Sourced by scripts/test.sh and scripts/train.sh: make sure $VENV (default ./.venv) exists and
# export its absolute path as VENV. Run from the repository root.
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
VENV=$(cd "$VENV" && pwd)
export VENV
