#!/usr/bin/env bash
# A real Blender with a window for tests/blender/test_real_window.py: Debian 13's Blender 4.3 (Python
# 3.13, numpy 2.x) with Xvfb in a chroot, made by ../shared/tools/real-blender/setup.sh (about
# 5 minutes the first time, seconds after; cached at ~/.cache/real-blender/trixie). Needs root
# (debootstrap, mounts). Writes the chroot's path to .venv/real_blender.txt; where it cannot be
# made it says why and writes nothing, and the real-window test skips (fails under
# SDF_RECON_REQUIRE_MATRIX=1, as in CI).
set -uo pipefail
cd "$(dirname "$0")/.."
TOOL=../shared/tools/real-blender/setup.sh
ROOT=${ROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/real-blender/trixie}
rm -f .venv/real_blender.txt
if [ ! -f "$TOOL" ]; then
    echo "setup_real_blender: $TOOL not found; the real-window test will skip" >&2; exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "setup_real_blender: needs root (chroot); the real-window test will skip" >&2; exit 0
fi
log=$(mktemp)
if ROOT="$ROOT" bash "$TOOL" >"$log" 2>&1; then
    tail -2 "$log" >&2
    mkdir -p .venv && echo "$ROOT" > .venv/real_blender.txt
else
    echo "setup_real_blender: $TOOL failed; the real-window test will skip. Its log:" >&2
    tail -20 "$log" >&2
fi
rm -f "$log"
