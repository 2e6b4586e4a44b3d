#!/usr/bin/env bash
# Create/refresh the project's virtual environment and "install the project" into it.
#   tools/setup_venv.sh [VENV_DIR] [PYTHON] [REQUIREMENTS]
# Idempotent: a stamp file holding the sha256 of the requirements file makes a second run
# a no-op (well under a second).  Installing the project means
#   <site-packages>/kaustika -> repository root (the add-on uses relative imports)
#   <venv>/bin/kaustika      -> runs kaustika.engine.cli:main
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$(realpath -m "${1:-$ROOT/.venv}")"
PY="${2:-python3.11}"
if ! command -v "$PY" >/dev/null 2>&1; then PY=python3; fi
REQ="${3:-$ROOT/requirements.txt}"
STAMP="$VENV/.kaustika-requirements.sha256"
want="$(sha256sum "$REQ" | cut -d' ' -f1)"

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup_venv: creating $VENV with $PY ($("$PY" --version 2>&1))"
    "$PY" -m venv "$VENV"
fi
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$want" ]; then
    echo "setup_venv: installing $(basename "$REQ") into $VENV"
    "$VENV/bin/python" -m pip install --disable-pip-version-check -q -r "$REQ"
    echo "$want" > "$STAMP"
fi

site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
link="$site/kaustika"
if [ "$(readlink "$link" 2>/dev/null || true)" != "$ROOT" ]; then
    rm -rf "$link"
    ln -s "$ROOT" "$link"
fi
launcher="$VENV/bin/kaustika"
body="#!$VENV/bin/python
# Kaustika command line (installed by tools/setup_venv.sh).
import sys
from kaustika.engine.cli import main
sys.exit(main(sys.argv[1:]))"
if [ ! -x "$launcher" ] || [ "$(cat "$launcher")" != "$body" ]; then
    printf '%s\n' "$body" > "$launcher"
    chmod +x "$launcher"
fi
