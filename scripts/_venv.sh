# Sourced by scripts/*: make sure .venv exists and holds this checkout's amorph with its
# dev extras. Reinstalls only when pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY_BOOT="${PYTHON:-python3}"

if ! command -v "$PY_BOOT" >/dev/null 2>&1; then
    echo "error: $PY_BOOT not found; amorph needs Python ≥ 3.11 (set PYTHON=/path/to/python3)" >&2
    exit 2
fi
if ! "$PY_BOOT" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "error: $("$PY_BOOT" --version 2>&1) is too old; amorph needs Python ≥ 3.11 (set PYTHON=...)" >&2
    exit 2
fi
if [ ! -x "$VENV/bin/python" ]; then
    echo "setting up $VENV ..." >&2
    "$PY_BOOT" -m venv "$VENV"
fi
STAMP="$VENV/.amorph-installed"
WANT="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1) $ROOT"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    echo "installing amorph and its dependencies into $VENV ..." >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e "$ROOT[dev]" >&2
    echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
