#!/usr/bin/env bash
# Builds .venv-open3d: Open3D for the benchmark's side-by-side rows only (never a dependency of
# the add-on, never imported by the project's own environment; bench/open3d_worker.py runs in it).
# Open3D's declared dependencies are mostly its web visualiser's; importing it needs only numpy,
# plotly and dash, and a libusb this machine lacks (the libusb-package wheel ships one).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
[ -x .venv-open3d/bin/python ] || "$PY" -m venv .venv-open3d
.venv-open3d/bin/pip install -q --no-deps open3d==0.20.0
.venv-open3d/bin/pip install -q "numpy>=1.26,<2" plotly dash libusb-package
.venv-open3d/bin/python bench/open3d_worker.py --check
