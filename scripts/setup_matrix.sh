#!/usr/bin/env bash
# One venv per Blender version of scripts/blender_matrix.txt, under
# ${XDG_CACHE_HOME:-~/.cache}/blender_sdf_recon/matrix/, keyed by its pinned packages, so a
# later run (or CI on a warm cache) reuses it. Each holds bpy, the numpy that Blender ships, the
# scipy/scikit-image the extension zips bundle, pytest, and torch where it is listed.
# Writes .venv/blender_matrix.txt (and prints) one line per version: "<bpy version> <python>";
# tests/blender/test_matrix.py reads it. Then the bare venvs of scripts/blender_bare.txt (below).
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE="${XDG_CACHE_HOME:-$HOME/.cache}/blender_sdf_recon/matrix"
BUNDLED="scipy==1.15.3 scikit-image==0.26.0 pytest==9.2.0 laspy==2.7.0 lazrs==0.8.2 pye57==0.4.19"
mkdir -p "$CACHE" .venv
LIST=.venv/blender_matrix.txt
: > "$LIST.part"

pip_install() {  # venv pins...: a pip failure stops the setup (its machine-noise lines hidden)
    local venv=$1; shift
    local log; log=$(mktemp)
    if ! "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$@" >"$log" 2>&1; then
        grep -v "^WARNING: Location" "$log" >&2; rm -f "$log"
        echo "setup_matrix: pip install $* failed in $venv" >&2; exit 1
    fi
    rm -f "$log"
}

check_numpy() {  # venv "numpy==X ..." : the numpy that Blender ships, as the README promises
    local want; want=$(echo "$2" | tr ' ' '\n' | sed -n 's/^numpy==//p')
    [ -n "$want" ] || return 0
    local have; have=$("$1/bin/python" -c "import numpy; print(numpy.__version__)")
    [ "$have" = "$want" ] || { echo "setup_matrix: $1 has numpy $have, not $want" >&2; exit 1; }
}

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
        pip_install "$venv" "bpy==$bpy_version"
        pip_install "$venv" $pins
        "$venv/bin/python" -c "import bpy, numpy, scipy, skimage, pytest, laspy, lazrs, pye57" \
            || { echo "setup_matrix: the venv for bpy $bpy_version does not import" >&2; exit 1; }
        check_numpy "$venv" "$extra"
        touch "$venv/.done"
    fi
    echo "$bpy_version $venv/bin/python" | tee -a "$LIST.part"
done
mv "$LIST.part" "$LIST"

# Bare venvs, like a Blender as a user installs it: bpy and the numpy that Blender ships, and
# nothing else (no scipy, no torch), so what the add-on needs must come from its zip
# (tests/blender/test_torch_bundle.py). Writes .venv/blender_bare.txt: "<bpy version> <python>".
BARE=.venv/blender_bare.txt
: > "$BARE.part"
grep -v '^\s*#' scripts/blender_bare.txt | while read -r bpy_version py numpy_pin; do
    [ -n "$bpy_version" ] || continue
    key=$(echo "bpy==$bpy_version $numpy_pin" | sha256sum | cut -c1-10)
    venv="$CACHE/bare-bpy-$bpy_version-py$py-$key"
    if [ ! -x "$venv/bin/python" ] || [ ! -f "$venv/.done" ]; then
        interp=$(python_for "$py") || { echo "setup_matrix: no Python $py for bpy $bpy_version" >&2; exit 1; }
        rm -rf "$venv"
        "$interp" -m venv "$venv"
        echo "setup_matrix: bare bpy $bpy_version (Python $py): installing bpy and $numpy_pin" >&2
        pip_install "$venv" "bpy==$bpy_version"
        pip_install "$venv" "$numpy_pin"
        check_numpy "$venv" "$numpy_pin"
        if "$venv/bin/python" -c "import importlib.util as u, sys; sys.exit(not any(u.find_spec(m) for m in ('torch', 'scipy', 'skimage')))"; then
            echo "setup_matrix: the bare venv $venv has torch, scipy or scikit-image" >&2; exit 1
        fi
        touch "$venv/.done"
    fi
    echo "$bpy_version $venv/bin/python" | tee -a "$BARE.part"
done
mv "$BARE.part" "$BARE"
