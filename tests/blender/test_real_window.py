"""The add-on in a real Blender with its window, driven as a person uses it.

Debian 13's Blender 4.3 (Python 3.13, numpy 2.x: another Python and numpy than the bpy modules)
runs under Xvfb in a chroot that ``./scripts/setup.sh --tests`` makes
(scripts/setup_real_blender.sh), with the chroot's own PyTorch hidden.
tests/blender/real_window_driver.py installs the built zip, finds Neural greyed out, follows the
link to Preferences, installs PyTorch from the wheel the registry offers for Python 3.13 (with
its progress), imports bunny-1000, Reconstructs with INVOKE_DEFAULT (modal), watches the
progress, presses ESC (a real key press), Reconstructs to the end, undoes and redoes, Evaluates
and Renders the Comparison, makes a second result and undoes it, removes PyTorch and installs it
again from the index, taking screenshots on the way; they are copied to out/test-artifacts/real-
window/.

Skips without the chroot; fails instead under ``SDF_RECON_REQUIRE_MATRIX=1`` (CI).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, shared

pytestmark = [pytest.mark.slow, pytest.mark.realwindow]

ARTIFACTS = ROOT / "out" / "test-artifacts" / "real-window"


def chroot_root() -> Path:
    listing = ROOT / ".venv" / "real_blender.txt"
    root = Path(listing.read_text().strip()) if listing.exists() else None
    if root is None or not (root / "usr" / "bin" / "blender").exists():
        reason = "no real Blender chroot: run ./scripts/setup.sh --tests (as root)"
        if os.environ.get("SDF_RECON_REQUIRE_MATRIX") == "1":
            pytest.fail(reason + " (SDF_RECON_REQUIRE_MATRIX=1)")
        pytest.skip(reason)
    return root


def registry_wheel(python: str) -> Path:
    """The torch wheel the registry offers for Linux x64 and ``python`` (for 3.13 PyPI's CUDA
    build: its CUDA libraries are separate packages, which pip fetches at install), downloaded
    once into ~/.cache."""
    tag = "cp" + python.replace(".", "")
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / \
        "blender_sdf_recon" / "wheels" / tag
    cache.mkdir(parents=True, exist_ok=True)
    found = sorted(cache.glob(f"torch-2.13.0*-{tag}-*.whl"))
    if not found:
        proc = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps",
                               "--only-binary=:all:", "--python-version", python,
                               "--implementation", "cp", "--abi", tag,
                               "--platform", "manylinux_2_28_x86_64", "--dest", str(cache),
                               "torch==2.13.0"], capture_output=True, text=True, timeout=1200)
        assert proc.returncode == 0, proc.stderr[-2000:]
        found = sorted(cache.glob(f"torch-2.13.0*-{tag}-*.whl"))
    return found[-1]


def write_coloured_ply(path):
    """A unit sphere of 2000 points with normals, colour (a smooth function of position) and
    intensity, as a binary PLY: the chroot's Blender (Python 3.13) has no laspy for a LAZ, and
    its normals spare the background estimation."""
    import numpy as np

    from blender_sdf_recon.core.io.pointio import write_points_ply

    rng = np.random.default_rng(0)
    p = rng.normal(size=(2000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    colour = np.clip(0.5 + 0.45 * p, 0.0, 1.0).astype(np.float32)
    write_points_ply(path, p, p, binary=True,
                     attributes={"color": colour, "intensity": (1000 * p[:, 2]).astype("f4")})
    return path


@pytest.mark.skipif(os.environ.get("SDF_RECON_MATRIX_INNER") == "1",
                    reason="inside a matrix run")
def test_a_person_in_a_real_blender_window(tmp_path_factory):
    root = chroot_root()
    # the chroot sees the host's /tmp at the same path, and nothing else of it
    work = Path(tmp_path_factory.mktemp("real_window"))
    assert str(work).startswith("/tmp/"), work
    dist = work / "dist"
    proc = subprocess.run([sys.executable, str(ROOT / "build_addon.py"), "--out", str(dist)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    points = work / "bunny-1000.pts"
    reference = work / "bunny_gt.ply"
    shutil.copy(shared("bunny-1000.pts"), points)
    shutil.copy(shared("bunny_gt.ply"), reference)
    coloured = write_coloured_ply(work / "ball-colour.ply")
    out = work / "out"
    out.mkdir()
    # what the person downloads for Install from File: the registry's torch for this Python
    wheel = work / "downloads" / registry_wheel("3.13").name
    wheel.parent.mkdir()
    os.link(registry_wheel("3.13"), wheel)
    config = work / "config.json"
    config.write_text(json.dumps({"zip": str(next(dist.glob("*.zip"))), "points": str(points),
                                  "reference": str(reference), "out": str(out),
                                  "wheel": str(wheel), "coloured": str(coloured),
                                  # a step to quit after, to find what a step leaves behind
                                  "stop_after": os.environ.get("SDF_RECON_RW_STOP_AFTER")}))
    driver = work / "driver.py"
    shutil.copy(Path(__file__).with_name("real_window_driver.py"), driver)
    profile = work / "profile"
    env = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": str(work), "LANG": "C.UTF-8",
           "BLENDER_USER_CONFIG": str(profile / "config"),
           "BLENDER_USER_SCRIPTS": str(profile / "scripts"),
           "BLENDER_USER_EXTENSIONS": str(profile / "extensions")}
    # this machine reaches the registry through a proxy whose certificate only the host's
    # bundle has: the person's pip is told so, as pip.conf's 'cert' would
    shutil.copy("/etc/ssl/certs/ca-certificates.crt", work / "ca.crt")
    env["PIP_CERT"] = str(work / "ca.crt")
    # a person who has started Blender before: no first-run splash over the viewport
    subprocess.run(["chroot", str(root), "blender", "-b", "--factory-startup", "--python-expr",
                    "import bpy; bpy.context.preferences.view.show_splash = False; "
                    "bpy.ops.wm.save_userpref()"], env=env, capture_output=True, timeout=120,
                   check=True)
    # the chroot's own PyTorch (Debian's python3-torch) is hidden from this Blender: an empty
    # folder is mounted over it in a mount namespace of this run only (nothing else sees it,
    # and nothing is left mounted if the run is killed)
    empty = work / "no-torch"
    empty.mkdir()
    hidden = root / "usr" / "lib" / "python3" / "dist-packages" / "torch"
    window = ["chroot", str(root), "xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", "blender",
              "--window-geometry", "0", "0", "1600", "1000", "--python", str(driver), "--",
              str(config)]
    proc = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c",
         'mount --bind "$0" "$1" && shift && exec "$@"', str(empty), str(hidden),
         *window],
        env=env, capture_output=True, text=True, timeout=2400)
    output = proc.stdout + proc.stderr
    (out / "blender-output.txt").write_text(output)
    if ARTIFACTS.exists():
        shutil.rmtree(ARTIFACTS)
    shutil.copytree(out, ARTIFACTS)
    log = json.loads((out / "log.json").read_text())
    steps = {s["step"]: s for s in log["steps"]}
    assert log["ok"], log.get("error", "") + "\n" + output[-3000:]
    assert proc.returncode == 0, output[-3000:]
    # no Python error anywhere in Blender's output (the add-on's or Blender's own scripts')
    assert "Traceback" not in output and not re.search(r"^Error", output, flags=re.M), \
        output[-4000:]
    assert log["python"].startswith("3.13")
    # from the next start on, the extension runs on the wheels bundled for this Python, not on
    # Debian's own scipy (the session that installs it keeps the scipy it had already found)
    site = profile / "extensions" / ".local" / "lib" / "python3.13" / "site-packages"
    assert (site / "scipy").is_dir() and (site / "skimage").is_dir()
    proc = subprocess.run(["chroot", str(root), "blender", "-b", "--python-expr",
                           "import addon_utils, scipy, skimage; print('USING', scipy.__file__, "
                           "skimage.__file__, addon_utils.check("
                           "'bl_ext.user_default.blender_sdf_recon'))"],
                          env=env, capture_output=True, text=True, timeout=120)
    using = next(line for line in proc.stdout.splitlines() if line.startswith("USING"))
    assert using.count(str(site)) == 2 and "(True, True)" in using, using
    # the same reconstruction in the same Blender without a window: what the window costs
    headless = ("import time; from bl_ext.user_default.blender_sdf_recon import core; "
                f"c = core.read_points({str(points)!r}); t = time.perf_counter(); "
                "r = core.reconstruct(c.points, c.normals, core.ReconstructionSettings("
                "method='neural')); print('HEADLESS', time.perf_counter() - t, "
                "r.stats['training']['threads'])")
    proc = subprocess.run(["chroot", str(root), "blender", "-b", "--python-expr", headless],
                          env=env, capture_output=True, text=True, timeout=600)
    line = next(x for x in proc.stdout.splitlines() if x.startswith("HEADLESS"))
    log["headless_seconds"], log["threads"] = float(line.split()[1]), int(line.split()[2])
    (ARTIFACTS / "log.json").write_text(json.dumps(log, indent=1))
    # the window may cost some, not the 100x of issue 11 (1,103 s ETA against 8 s)
    assert steps["reconstruct"]["seconds"] < 3 * log["headless_seconds"] + 10, \
        (steps["reconstruct"]["seconds"], log["headless_seconds"])
    assert steps["escape"]["stopped"] and steps["escape"]["seconds"] < 3.0
    assert steps["undo"]["after_undo"] == ["bunny-1000"]
    assert 0 < steps["evaluate"]["chamfer"] < 0.01
    # PyTorch: greyed out without it, installed from a file with visible progress, used by
    # Neural in the same session, removed, installed again from the index
    assert steps["no torch"]["reconstruct_enabled"] is False
    assert "Install PyTorch" in steps["no torch"]["why"]
    assert steps["install from file"]["source"] == "addon folder"
    assert steps["reconstruct"]["device"].startswith("CPU")
    assert steps["remove"]["reconstruct_enabled"] is False
    assert steps["install from the index"]["installed"]
    # the heavy work ran beside the UI: no stretch without a timer tick near the 12 s of the
    # Render Comparison that rendered the whole figure at once (now a cell per tick)
    for step in ("render comparison", "render comparison cycles"):
        assert steps[step]["progress"][-1][1] == 2 and steps[step]["windows"] == 1
        assert steps[step]["longest_ui_gap"] < 3.0, steps[step]
    assert steps["evaluate"]["longest_ui_gap"] < 3.0, steps["evaluate"]
    assert steps["second result"]["hidden"] == {"first": True, "second": False}
    # the comparison's table has the evaluated result's metrics, not dashes
    table_rows = [r for r in steps["render comparison"]["table"].splitlines()
                  if r.startswith("| bunny-1000 |")]
    assert table_rows and "–" not in table_rows[0].split("|")[5], table_rows
    assert steps["coloured"] == {
        "step": "coloured", "t": steps["coloured"]["t"], "point_colour": True,
        "intensity": True, "show_colours": True, "mesh_colour": True,
        "mesh_vertices": steps["coloured"]["mesh_vertices"],
        "material": "SDF Recon Result Colour", "carried": ["color", "intensity"]}
    assert steps["coloured"]["mesh_vertices"] > 500
    for name in ("14_coloured", "1_no_torch_panel", "2_preferences_no_torch", "3_installing_torch",
                 "4_preferences_torch_installed", "5_imported_panel", "2_progress",
                 "6_cancelled", "7_result", "8_evaluated", "8_legend", "9_after_comparison",
                 "10_second_result", "11_removed", "12_cpu_index_unreachable",
                 "13_installed_from_index", "comparison"):
        assert (out / f"{name}.png").stat().st_size > 20_000, name
