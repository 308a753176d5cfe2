#!/usr/bin/env bash
# Create .venv at the repository root with every pinned package (idempotent, fast when done).
#   ./scripts/setup.sh           the main venv (Python 3.11, bpy 5.0.1): enough to run everything
#   ./scripts/setup.sh --tests   also what the whole test suite drives: one venv per other
#                                supported Blender (scripts/setup_matrix.sh) and a real Blender
#                                with a window (scripts/setup_real_blender.sh); cached in ~/.cache
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
if ! "$PY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    echo "setup: Python 3.11 is required (bpy 5.0.1 exists only for 3.11); found $("$PY" -V)" >&2
    exit 1
fi
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(sha256sum requirements.txt | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt
    echo "$want" > "$stamp"
fi
if [ "${1:-}" = "--tests" ]; then
    ./scripts/setup_matrix.sh >/dev/null
    ./scripts/setup_real_blender.sh
fi
