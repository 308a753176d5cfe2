#!/usr/bin/env bash
# One venv per Blender version of scripts/blender_matrix.txt, under
# ${XDG_CACHE_HOME:-~/.cache}/blender_sdf_recon/matrix/, keyed by its pinned packages, so a
# later run (or CI on a warm cache) reuses it. Each holds bpy, the numpy that Blender ships, the
# scipy/scikit-image the extension zips bundle, pytest, and torch where it is listed.
# Writes .venv/blender_matrix.txt (and prints) one line per version: "<bpy version> <python>";
# tests/test_matrix.py reads it.
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE="${XDG_CACHE_HOME:-$HOME/.cache}/blender_sdf_recon/matrix"
BUNDLED="scipy==1.15.3 scikit-image==0.26.0 pytest==9.2.0"
mkdir -p "$CACHE" .venv
LIST=.venv/blender_matrix.txt
: > "$LIST.part"

python_for() {  # 3.11 -> an interpreter of that version
    local want=$1 cand
    for cand in "python$want" "$(pyenv root 2>/dev/null)/versions/$want"*/bin/"python$want"; do
        if command -v "$cand" >/dev/null 2>&1 && "$cand" -c "import sys; sys.exit(sys.version_info[:2] != tuple(map(int, '$want'.split('.'))))" 2>/dev/null; then
            command -v "$cand"; return 0
        fi
    done
    return 1
}

grep -v '^\s*#' scripts/blender_matrix.txt | while read -r bpy_version py extra; do
    [ -n "$bpy_version" ] || continue
    pins="bpy==$bpy_version $extra $BUNDLED"
    key=$(echo "$pins" | tr ' ' '\n' | sort | sha256sum | cut -c1-10)
    venv="$CACHE/bpy-$bpy_version-py$py-$key"
    if [ ! -x "$venv/bin/python" ] || [ ! -f "$venv/.done" ]; then
        interp=$(python_for "$py") || { echo "setup_matrix: no Python $py for bpy $bpy_version" >&2; exit 1; }
        rm -rf "$venv"
        "$interp" -m venv "$venv"
        echo "setup_matrix: bpy $bpy_version (Python $py): installing $pins" >&2
        # bpy first, then the pins, so the numpy of that Blender wins over bpy's own range
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "bpy==$bpy_version" 2>&1 \
            | grep -v "^WARNING: Location" >&2 || true
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check $pins 2>&1 \
            | grep -v "^WARNING: Location" >&2 || true
        "$venv/bin/python" -c "import bpy, numpy, scipy, skimage, pytest" \
            || { echo "setup_matrix: the venv for bpy $bpy_version does not import" >&2; exit 1; }
        touch "$venv/.done"
    fi
    echo "$bpy_version $venv/bin/python" | tee -a "$LIST.part"
done
mv "$LIST.part" "$LIST"
