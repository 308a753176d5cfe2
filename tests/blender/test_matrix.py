"""The Blender tests in every other supported Blender, each through its own bpy module.

The main suite runs on bpy 5.0.1 (the main venv). For each line of scripts/blender_matrix.txt
(4.2 LTS, 4.5 LTS, 5.3 on Python 3.13), ``./scripts/setup.sh --tests`` makes a venv with that
bpy and the numpy that Blender ships; here every test marked ``blender`` (install the built zip,
import, the display modifier, reconstruct, panels, modal jobs, evaluation, figures; neural where
torch installs) runs again inside it, on the zip built once below.

Without the venvs these tests skip; with ``SDF_RECON_REQUIRE_MATRIX=1`` (CI) they fail instead.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.matrix]

INNER = os.environ.get("SDF_RECON_MATRIX_INNER") == "1"
REQUIRED = os.environ.get("SDF_RECON_REQUIRE_MATRIX") == "1"


def matrix_versions() -> list[tuple[str, str, list[str]]]:
    """(bpy version, Python version, extra pins) of every line of scripts/blender_matrix.txt."""
    rows = []
    for line in (ROOT / "scripts" / "blender_matrix.txt").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            version, python, *extra = line.split()
            rows.append((version, python, extra))
    return rows


def installed() -> dict[str, str]:
    """bpy version -> its venv's python, as ./scripts/setup.sh --tests recorded them."""
    listing = ROOT / ".venv" / "blender_matrix.txt"
    if not listing.exists():
        return {}
    found = {}
    for line in listing.read_text().splitlines():
        if line.strip():
            version, python = line.split(maxsplit=1)
            found[version] = python
    return found


def unavailable(reason: str):
    if REQUIRED:
        pytest.fail(reason + " (SDF_RECON_REQUIRE_MATRIX=1)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def matrix_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("matrix_dist")
    proc = subprocess.run([sys.executable, str(ROOT / "build_addon.py"), "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return next(out.glob("*.zip"))


def test_the_matrix_lists_every_supported_series():
    """README's support matrix: 4.2 LTS, 4.5 LTS, 5.3 here and 5.0 as the main venv, on
    Python 3.11 and 3.13."""
    versions = {v.rsplit(".", 1)[0]: py for v, py, _ in matrix_versions()}
    assert versions == {"4.2": "3.11", "4.5": "3.11", "5.3": "3.13"}
    requirements = (ROOT / "requirements.txt").read_text()
    assert re.search(r"^bpy==5\.0\.\d+$", requirements, flags=re.M)


@pytest.mark.skipif(INNER, reason="already inside a matrix run")
@pytest.mark.parametrize("version", [v for v, _, _ in matrix_versions()])
def test_blender_tests_pass_in(version, matrix_zip, tmp_path):
    python = installed().get(version)
    if python is None or not Path(python).exists():
        unavailable(f"no venv for bpy {version}: run ./scripts/setup.sh --tests")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update({"SDF_RECON_MATRIX_INNER": "1", "SDF_RECON_ADDON_ZIP": str(matrix_zip),
                "SDF_RECON_REQUIRE_MATRIX": "0"})
    proc = subprocess.run(
        [python, "-m", "pytest", "-q", "-m", "blender", "-p", "no:cacheprovider",
         "--basetemp", str(tmp_path / "inner"), "-rs", "tests"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
    output = proc.stdout[-6000:] + proc.stderr[-2000:]
    print(f"bpy {version}:\n{output}")
    assert proc.returncode == 0, output
    summary = output.strip().splitlines()[-1]
    passed = int(re.search(r"(\d+) passed", summary).group(1))
    assert passed >= 40, summary  # every Blender test ran, not a handful
    assert "failed" not in summary and "error" not in summary, summary
    # where torch is missing only the torch tests skip, and the panel test says why
    has_torch = any(p.startswith("torch") for v, _, extra in matrix_versions()
                    if v == version for p in extra)
    skipped = re.findall(r"SKIPPED \[\d+\] (\S+?):\d+: (.*)", output)
    for where, why in skipped:
        # a venv without laspy cannot write the LAZ test file; test_colours_in brings one
        if "laspy" in why and not _has(python, "laspy"):
            continue
        assert not has_torch and "torch" in why, (where, why)


def _has(python: str, module: str) -> bool:
    proc = subprocess.run([python, "-c", f"import {module}"], capture_output=True, timeout=120)
    return proc.returncode == 0


@pytest.mark.skipif(INNER, reason="already inside a matrix run")
@pytest.mark.parametrize("version", [v for v, _, _ in matrix_versions()])
def test_colours_in(version, tmp_path):
    """A coloured LAZ (written here, with this venv's laspy) imported in that Blender: its
    colours on the points object, carried onto the tangent-plane mesh with its material,
    drawn by Render Comparison and exported to PLY (tests/blender/test_blender_colour.py)."""
    python = installed().get(version)
    if python is None or not Path(python).exists():
        unavailable(f"no venv for bpy {version}: run ./scripts/setup.sh --tests")
    if not _has(python, "laspy") or not _has(python, "lazrs"):
        unavailable(f"bpy {version}'s venv has no laspy/lazrs to read LAZ files: run "
                    "./scripts/setup.sh --tests")
    pytest.importorskip("laspy")
    from test_blender_colour import sphere_points, write_laz

    laz = write_laz(tmp_path / "ball.laz", sphere_points())
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update({"SDF_RECON_MATRIX_INNER": "1", "SDF_RECON_REQUIRE_MATRIX": "0",
                "SDF_RECON_COLOUR_LAZ": str(laz)})
    proc = subprocess.run(
        [python, "-m", "pytest", "-q", "-m", "blender", "-p", "no:cacheprovider",
         "--basetemp", str(tmp_path / "inner"), "-rs", "tests/blender/test_blender_colour.py"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    output = proc.stdout[-6000:] + proc.stderr[-2000:]
    print(f"bpy {version}:\n{output}")
    assert proc.returncode == 0, output
    summary = output.strip().splitlines()[-1]
    assert int(re.search(r"(\d+) passed", summary).group(1)) >= 9, summary
    assert "skipped" not in summary and "failed" not in summary, summary
