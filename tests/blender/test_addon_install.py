"""The built extension zip installs into Blender and works from there; the source folder is an
extension Blender's own tools accept. These run in every Blender of the version matrix
(tests/blender/test_matrix.py), with the tool and the Python of that Blender."""

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from conftest import ROOT, SHARED

pytestmark = [pytest.mark.slow, pytest.mark.blender]


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory):
    """The linux-x64 zip: ``SDF_RECON_ADDON_ZIP`` when set (the version matrix builds it once
    for every Blender it tests), else built here."""
    given = os.environ.get("SDF_RECON_ADDON_ZIP")
    if given:
        return Path(given)
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run([sys.executable, str(ROOT / "build_addon.py"), "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zips = list(out.glob("*.zip"))
    assert len(zips) == 1
    return zips[0]


def test_zip_layout_and_manifest(addon_zip):
    with zipfile.ZipFile(addon_zip) as zf:
        names = zf.namelist()
        manifest = zf.read("blender_manifest.toml").decode()
        formats = json.loads(zf.read("bundled_formats.json"))
    assert "__init__.py" in names and "core/meshing/extract.py" in names
    assert not any("__pycache__" in n for n in names)
    wheels = [n for n in names if n.startswith("wheels/")]
    assert not any(os.path.basename(w).startswith("numpy-") for w in wheels)
    for w in wheels:
        assert f'"./{w}"' in manifest
    # wheels for both Pythons of the supported Blenders (3.11: 4.2 to 5.0; 3.13: 5.1 on)
    for tag in ("cp311", "cp313"):
        assert any(f"scipy-1.15.3-{tag}" in w for w in wheels), tag
        assert any(f"scikit_image-0.26.0-{tag}" in w for w in wheels), tag
    # the scanner formats' readers, for both Pythons (Linux has every one of them)
    for tag in ("cp311", "cp313"):
        for name in ("lazrs-0.8.2", "pye57-0.4.19"):
            assert any(f"{name}-{tag}" in w for w in wheels), (name, tag)
    assert any("laspy-2.7.0-py3-none-any" in w for w in wheels)
    assert any("pyquaternion-0.9.9" in w for w in wheels)
    assert formats["missing"] == {} and "pye57" in formats["packages"]
    assert 'id = "blender_sdf_recon"' in manifest and 'blender_version_min = "4.2.0"' in manifest
    assert 'blender_version_max = "5.4.0"' in manifest
    assert 'platforms = ["linux-x64"]' in manifest
    permissions = manifest.split("[permissions]")[1].split("\n[")[0]
    assert "files = " in permissions
    assert "network = " in permissions  # the PyTorch installer's pip (issue 30)


def _extension_tool():
    """Blender's own extension command-line tool, from the bpy module running the tests."""
    import importlib.util

    import bpy

    spec = importlib.util.find_spec("bpy")
    major, minor = bpy.app.version[:2]
    tool = os.path.join(os.path.dirname(spec.origin), f"{major}.{minor}", "scripts",
                        "addons_core", "bl_pkg", "cli", "blender_ext.py")
    if not os.path.exists(tool):
        pytest.skip("Blender's extension tool is not in this bpy build")
    return tool


def test_blender_validates_the_zip(addon_zip):
    proc = subprocess.run([sys.executable, _extension_tool(), "validate", str(addon_zip)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_blender_validates_and_builds_the_source_folder(tmp_path):
    """The source folder is an extension as it is (what ``blender --command extension build``
    does), without the wheels only the zips bundle."""
    tool = _extension_tool()
    source = ROOT / "blender_sdf_recon"
    proc = subprocess.run([sys.executable, tool, "validate", str(source)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run([sys.executable, tool, "build", "--source-dir", str(source),
                           "--output-dir", str(tmp_path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    built = list(tmp_path.glob("*.zip"))
    assert len(built) == 1
    with zipfile.ZipFile(built[0]) as zf:
        assert {"blender_manifest.toml", "core/meshing/grid.py"} <= set(zf.namelist())


PROFILE = textwrap.dedent("""
    import os, sys
    root = {profile!r}
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        os.environ[key] = os.path.join(root, sub)
    # the repository must not be importable: everything has to come from the installed zip
    sys.path = [p for p in sys.path if p not in ("", ".")
                and os.path.abspath(p) != os.path.abspath({repo!r})]
    import bpy, addon_utils, json
    MOD = "bl_ext.user_default.blender_sdf_recon"
    SITE = os.path.join(os.environ["BLENDER_USER_EXTENSIONS"], ".local", "lib",
                        "python{{}}.{{}}".format(*sys.version_info[:2]), "site-packages")
""")

INSTALL = PROFILE + textwrap.dedent("""
    bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default",
                                             enable_on_install=True)
    assert addon_utils.check(MOD) == (True, True), "install or enable failed"
    bpy.ops.wm.save_userpref()
    print(json.dumps({{"wheels": sorted(os.listdir(SITE)), "site": SITE}}))
""")

# a fresh Blender session: the extension's site-packages now comes before the venv's, so the
# add-on runs on the wheels bundled in the zip (scipy 1.15.3) for this Python, as in a Blender
# without extras
# (the module read the saved preferences when it was imported; an explicit
# bpy.ops.wm.read_userpref() crashes the 4.2 LTS module)
USE = PROFILE + textwrap.dedent("""
    addon_utils.enable(MOD, default_set=True)
    assert addon_utils.check(MOD)[1], "not enabled"
    import scipy, skimage
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.sdf_recon.import_pts(filepath={pts!r})
    bpy.ops.sdf_recon.reconstruct()
    obj = bpy.data.objects["bunny-1000_tangent"]
    # the scanner formats, from the wheels the zip bundles: a coloured LAZ and a two-scan E57
    # written by those packages, read by the installed add-on
    import importlib
    import numpy as np
    import laspy, pye57
    core = importlib.import_module(MOD + ".core")
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3))
    las = laspy.LasData(laspy.LasHeader(point_format=7, version="1.4"))
    las.header.offsets, las.header.scales = [512000.0, 4100000.0, 0.0], [0.001] * 3
    las.x, las.y, las.z = xyz[:, 0] + 512000, xyz[:, 1] + 4100000, xyz[:, 2]
    las.red = las.green = las.blue = np.full(500, 65535, dtype=np.uint16)
    las.write({laz!r})
    laz = core.read_points({laz!r}, require_normals=False)
    e57 = pye57.E57({e57!r}, mode="w")
    for shift in (0.0, 5.0):
        e57.write_scan_raw({{"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1],
                            "cartesianZ": xyz[:, 2]}}, translation=np.array([shift, 0.0, 0.0]))
    e57.close()
    scans = core.read_points({e57!r}, require_normals=False)
    print(json.dumps({{"faces": len(obj.data.polygons), "scipy": scipy.__file__,
                      "scipy_version": scipy.__version__, "skimage": skimage.__file__,
                      "module": bpy.types.SDF_RECON_OT_reconstruct.__module__,
                      "laspy": laspy.__file__, "pye57": pye57.__file__,
                      "laz_points": len(laz), "laz_x0": float(laz.points[0, 0]),
                      "x0": float(xyz[0, 0]) + 512000, "laz_white": float(laz.colors.min()),
                      "e57_points": len(scans), "e57_mean_x": float(scans.points[:, 0].mean()),
                      "mean_x": float(xyz[:, 0].mean())}}))
""")


def _run(code, cwd):
    import json

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True,
                          text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_installed_zip_runs_on_its_bundled_wheels(addon_zip, tmp_path):
    pts = SHARED / "bunny-1000.pts"
    if not pts.exists():
        pytest.skip("shared data missing")
    args = {"profile": str(tmp_path / "profile"), "repo": str(ROOT), "zip": str(addon_zip),
            "pts": str(pts), "laz": str(tmp_path / "scan.laz"), "e57": str(tmp_path / "two.e57")}
    installed = _run(INSTALL.format(**args), tmp_path)
    assert "scipy" in installed["wheels"] and "skimage" in installed["wheels"]
    assert not any(w.startswith("numpy") for w in installed["wheels"])
    used = _run(USE.format(**args), tmp_path)
    assert used["faces"] > 10_000
    assert used["module"].startswith("bl_ext.user_default.blender_sdf_recon")
    assert used["scipy"].startswith(installed["site"]), used["scipy"]
    assert used["skimage"].startswith(installed["site"]), used["skimage"]
    assert used["scipy_version"] == "1.15.3"
    for package in ("laspy", "pye57"):
        assert used[package].startswith(installed["site"]), used[package]
    assert used["laz_points"] == 500 and used["laz_white"] == 1.0
    assert abs(used["laz_x0"] - used["x0"]) <= 0.0005  # the LAS grid is 1 mm
    assert used["e57_points"] == 1000
    assert abs(used["e57_mean_x"] - (used["mean_x"] + 2.5)) < 1e-9  # both poses applied
