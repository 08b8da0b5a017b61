# Sourced by scripts/run-swarm and scripts/test: make sure .venv exists and holds
# this checkout's dependencies (re-installs when pyproject.toml changes).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
    echo "swarmemu: creating virtual environment in $VENV" >&2
    "$PY" -m venv "$VENV"
fi
STAMP="$VENV/.swarmemu-installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
    echo "swarmemu: installing dependencies (first run only)" >&2
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT[test]"
    touch "$STAMP"
fi
# the project's bytecode, once per change of a file: with PYTHONDONTWRITEBYTECODE set (as
# in many CI images) every process of every run would compile every module again
"$VENV/bin/python" -m compileall -q "$ROOT/emulator" "$ROOT/agent" "$ROOT/world" \
    "$ROOT/netem" "$ROOT/dashboard" "$ROOT/sensing" >/dev/null || true
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
