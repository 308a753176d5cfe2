"""The zip that carries PyTorch (``build_addon.py --with-torch``), installed into a Blender that
has no torch at all, and the Preferences installer in such a Blender.

"Blender" here is a bare bpy venv (scripts/blender_bare.txt: bpy and the numpy Blender ships,
nothing else), as a user's fresh Blender; the real window (Debian's 4.3, Python 3.13) is
tests/blender/test_real_window.py. Each step runs in its own process, as Blender sessions do,
with the repository off ``sys.path`` so everything comes from the installed zip."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from conftest import ROOT, SHARED

# not marked ``blender``: it drives other Blenders itself and need not run again inside each
# one of the version matrix (tests/blender/test_matrix.py)
pytestmark = pytest.mark.slow

REQUIRED = os.environ.get("SDF_RECON_REQUIRE_MATRIX") == "1"


def unavailable(reason: str):
    if REQUIRED:
        pytest.fail(reason + " (SDF_RECON_REQUIRE_MATRIX=1)")
    pytest.skip(reason)


def listed(name: str) -> dict[str, str]:
    """bpy version -> python of .venv/<name> (written by scripts/setup_matrix.sh)."""
    path = ROOT / ".venv" / name
    if not path.exists():
        return {}
    return dict(line.split(maxsplit=1) for line in path.read_text().splitlines() if line.strip())


def bare_python() -> str:
    pythons = listed("blender_bare.txt")
    if not pythons:
        unavailable("no bare bpy venv: run ./scripts/setup.sh --tests")
    return next(iter(pythons.values()))


@pytest.fixture(scope="module")
def torch_zip(tmp_path_factory):
    """(zip, what the build printed): ``SDF_RECON_TORCH_ZIP`` when set, else built here (the
    wheels are cached in build/wheels)."""
    given = os.environ.get("SDF_RECON_TORCH_ZIP")
    if given:
        return Path(given), ""
    out = tmp_path_factory.mktemp("dist_torch")
    proc = subprocess.run([sys.executable, str(ROOT / "build_addon.py"), "--with-torch",
                           "--out", str(out)], capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zips = list(out.glob("*-torch.zip"))
    assert len(zips) == 1, proc.stdout
    return zips[0], proc.stdout


def test_the_linux_zip_carries_cpu_torch_for_3_11_and_says_why_not_for_3_13(torch_zip):
    path, printed = torch_zip
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        manifest = zf.read("blender_manifest.toml").decode()
        note = json.loads(zf.read("bundled_torch.json"))
    wheels = [n for n in names if n.startswith("wheels/")]
    torch_wheels = [w for w in wheels if os.path.basename(w).startswith("torch-")]
    # one torch, for Python 3.11, a CPU build: none of CUDA's libraries came with it
    assert [os.path.basename(w).split("-")[2] for w in torch_wheels] == ["cp311"], torch_wheels
    assert not any(os.path.basename(w).startswith(("nvidia", "cuda", "triton", "numpy"))
                   for w in wheels)
    for dep in ("sympy", "mpmath", "filelock", "jinja2", "fsspec", "typing_extensions"):
        assert any(os.path.basename(w).startswith(dep + "-") for w in wheels), dep
    for w in wheels:
        assert f'"./{w}"' in manifest
    # pip travels as a file for the installer, not as a wheel Blender would install
    assert any(n.startswith("vendor/pip-") for n in names) and "pip-" not in manifest
    assert note["pythons"] == ["3.11"] and note["version"] == "2.13.0"
    assert "CUDA build" in note["missing"]["3.13"], note
    if printed:
        assert "Python 3.13: no PyTorch bundled" in printed and "CUDA build" in printed
        assert "PyTorch 2.13.0 for Python 3.11" in printed
    from test_addon_install import _extension_tool

    proc = subprocess.run([sys.executable, _extension_tool(), "validate", str(path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr


PROFILE = textwrap.dedent("""
    import os, sys, json, time
    root = {profile!r}
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        os.environ[key] = os.path.join(root, sub)
    sys.path = [p for p in sys.path if p not in ("", ".")
                and os.path.abspath(p) != os.path.abspath({repo!r})]
    import importlib, importlib.util
    import bpy, addon_utils
    MOD = "bl_ext.user_default.blender_sdf_recon"
    SITE = os.path.join(os.environ["BLENDER_USER_EXTENSIONS"], ".local", "lib",
                        "python{{}}.{{}}".format(*sys.version_info[:2]), "site-packages")
    out = {{}}
""")

INSTALL = PROFILE + textwrap.dedent("""
    out["torch_before"] = importlib.util.find_spec("torch") is not None
    out["scipy_before"] = importlib.util.find_spec("scipy") is not None
    t = time.perf_counter()
    bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default",
                                             enable_on_install=True)
    out["install_seconds"] = time.perf_counter() - t
    out["enabled"] = addon_utils.check(MOD)
    bpy.ops.wm.save_userpref()
    print("RESULT " + json.dumps(out))
""")

# a fresh session: the extension's site-packages (with the zip's torch) is on sys.path
LEARNED = PROFILE + textwrap.dedent("""
    addon_utils.enable(MOD, default_set=True)
    torchsetup = importlib.import_module(MOD + ".blender.torchsetup")
    status = torchsetup.status()
    out["status"] = status.line()
    out["source"] = status.info.source if status.info else None
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.sdf_recon.import_pts(filepath={pts!r})
    st = bpy.context.scene.sdf_recon
    pipeline = importlib.import_module(MOD + ".blender.pipeline")
    for method in ("neural", "occupancy"):
        st.method = method
        getattr(st, method).preset = "fast"
        t = time.perf_counter()
        result = bpy.ops.sdf_recon.reconstruct(object_name="bunny-1000")
        made = bpy.data.objects[f"bunny-1000_{{method}}"]
        out[method] = {{"result": sorted(result), "faces": len(made.data.polygons),
                        "seconds": time.perf_counter() - t,
                        "device": pipeline.device_used(pipeline.result_record(made))}}
    # a shape space from three shapes, trained in this Blender, and a Prior reconstruction
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0, location=(0, 0, 0))
    bpy.ops.mesh.primitive_cube_add(size=1.6, location=(4, 0, 0))
    bpy.ops.mesh.primitive_cylinder_add(radius=0.7, depth=2.0, location=(8, 0, 0))
    for obj in bpy.data.objects:
        obj.select_set(obj.name.startswith(("Icosphere", "Cube", "Cylinder")))
    st.space_collection = os.path.join(root, "coll")
    st.space_file = os.path.join(root, "space.safetensors")
    st.space_epochs = 60
    t = time.perf_counter()
    assert bpy.ops.sdf_recon.space_collection() == {{"FINISHED"}}
    assert bpy.ops.sdf_recon.space_train() == {{"FINISHED"}}
    out["space_train_seconds"] = time.perf_counter() - t
    collection = importlib.import_module(MOD + ".core.data.collection")
    from_mesh = importlib.import_module(MOD + ".core.meshing.mesh")
    objects = importlib.import_module(MOD + ".blender.objects")
    coll = collection.load(os.path.join(root, "coll"))
    p, n = from_mesh.sample_surface(coll.mesh(coll.train[0]), 400, seed=2)
    cloud = objects.create_points_object("partial", p, n)
    st.method, st.resolution = "prior", 32
    st.prior.frame, st.prior.iterations = "space", 80
    t = time.perf_counter()
    result = bpy.ops.sdf_recon.reconstruct(object_name="partial")
    made = bpy.data.objects["partial_prior"]
    out["prior"] = {{"result": sorted(result), "faces": len(made.data.polygons),
                     "seconds": time.perf_counter() - t}}
    import torch
    out["torch"] = torch.__file__
    out["torch_version"] = torch.__version__
    out["site"] = SITE
    print("RESULT " + json.dumps(out))
""")


def run(python: str, code: str, cwd: Path, timeout: int = 1200) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([python, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    line = next(x for x in reversed(proc.stdout.splitlines()) if x.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def test_a_blender_without_torch_runs_the_learned_methods_on_the_zips_torch(torch_zip,
                                                                          tmp_path):
    python = bare_python()
    path, _ = torch_zip
    args = {"profile": str(tmp_path / "profile"), "repo": str(ROOT), "zip": str(path),
            "pts": str(SHARED / "bunny-1000.pts")}
    installed = run(python, INSTALL.format(**args), tmp_path)
    assert installed["torch_before"] is False and installed["scipy_before"] is False
    assert installed["enabled"] == [True, True]
    used = run(python, LEARNED.format(**args), tmp_path)
    assert used["torch"].startswith(used["site"]) and used["torch_version"] == "2.13.0+cpu"
    assert used["source"] == "bundled" and "bundled with the add-on" in used["status"]
    for method in ("neural", "occupancy", "prior"):
        assert used[method]["result"] == ["FINISHED"], (method, used[method])
        assert used[method]["faces"] > (1000 if method != "prior" else 100), used[method]
    assert used["neural"]["device"].startswith("CPU") and used["occupancy"]["device"]
    (ROOT / "out" / "test-artifacts").mkdir(parents=True, exist_ok=True)
    (ROOT / "out" / "test-artifacts" / "torch_bundle.json").write_text(json.dumps(
        {"zip": path.name, "zip_mb": round(path.stat().st_size / 1e6, 1),
         "install_seconds": round(installed["install_seconds"], 1),
         **{m: used[m] for m in ("neural", "occupancy", "prior")}}, indent=1))


INSTALLER = PROFILE + textwrap.dedent("""
    addon_utils.enable(MOD, default_set=True)
    torchsetup = importlib.import_module(MOD + ".blender.torchsetup")
    torch_ops = importlib.import_module(MOD + ".ui.torch_ops")
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.sdf_recon.import_pts(filepath={pts!r})
    st = bpy.context.scene.sdf_recon
    st.method = "neural"
    out["before"] = {{"available": torchsetup.available(),
                     "poll": bpy.ops.sdf_recon.reconstruct.poll(),
                     "why": torchsetup.why_missing()}}
    # offline (Blender's default until the user allows it): Install PyTorch refuses to go online
    try:
        bpy.ops.sdf_recon.torch_install("INVOKE_DEFAULT")
    except RuntimeError as exc:
        out["offline"] = str(exc)
    bpy.context.preferences.system.use_online_access = True
    t = time.perf_counter()
    out["from_file"] = sorted(bpy.ops.sdf_recon.torch_install_file(filepath={wheel!r}))
    out["install_seconds"] = time.perf_counter() - t
    status = torchsetup.status()
    out["after"] = {{"available": status.available, "source": status.info.source,
                    "poll": bpy.ops.sdf_recon.reconstruct.poll(),
                    "log": torchsetup.log_path().read_text()[-2000:]}}
    st.neural.preset = "fast"
    out["neural"] = sorted(bpy.ops.sdf_recon.reconstruct(object_name="bunny-1000"))
    import torch
    out["torch"] = torch.__file__
    out["removed"] = sorted(bpy.ops.sdf_recon.torch_remove())
    out["after_remove"] = {{"available": torchsetup.available(),
                           "poll": bpy.ops.sdf_recon.reconstruct.poll(),
                           "left": sorted(os.listdir(torchsetup.folder().base))}}
    print("RESULT " + json.dumps(out))
""")


def torch_wheel(tmp_path) -> Path:
    """The torch 2.13.0 CPU wheel for Python 3.11 as a user would download it (pip download
    finds it on this machine's disk, else on the registry)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / \
        "blender_sdf_recon" / "wheels"
    cache.mkdir(parents=True, exist_ok=True)
    found = sorted(cache.glob("torch-2.13.0*-cp311-*.whl"))
    if not found:
        proc = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps",
                               "--only-binary=:all:", "--python-version", "3.11",
                               "--platform", "manylinux_2_28_x86_64", "--dest", str(cache),
                               "--extra-index-url", "https://download.pytorch.org/whl/cpu",
                               "torch==2.13.0"], capture_output=True, text=True, timeout=1200)
        assert proc.returncode == 0, proc.stderr[-2000:]
        found = sorted(cache.glob("torch-2.13.0*-cp311-*.whl"))
    return found[-1]


def test_the_preferences_installer_lights_the_methods_up_in_the_same_session(tmp_path):
    """The small zip (no torch) in a bare Blender: Neural is greyed out with the way to the
    installer; Install from File (the registry's CPU wheel) installs into the add-on's folder,
    Neural runs in the same session; Remove takes it away and greys Neural out again."""
    python = bare_python()
    wheel = torch_wheel(tmp_path)
    if "+cpu" not in wheel.name:
        pytest.skip(f"{wheel.name} is not a CPU build (its CUDA libraries are several GB)")
    dist = tmp_path / "dist"
    proc = subprocess.run([sys.executable, str(ROOT / "build_addon.py"), "--out", str(dist)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    args = {"profile": str(tmp_path / "profile"), "repo": str(ROOT),
            "zip": str(next(dist.glob("*.zip"))), "pts": str(SHARED / "bunny-1000.pts"),
            "wheel": str(wheel)}
    run(python, INSTALL.format(**args), tmp_path)
    out = run(python, INSTALLER.format(**args), tmp_path)
    before = out["before"]
    assert not before["available"] and not before["poll"]
    assert "Install PyTorch" in before["why"] and "Preferences" in before["why"]
    assert "online access is off" in out["offline"] and "Install from File" in out["offline"]
    assert out["from_file"] == ["FINISHED"], out
    after = out["after"]
    assert after["available"] and after["source"] == "addon folder" and after["poll"]
    assert "Successfully installed" in after["log"] and "torch-2.13.0" in after["log"]
    assert out["neural"] == ["FINISHED"]
    assert "/.user/user_default/blender_sdf_recon/python/" in out["torch"]
    assert out["removed"] == ["FINISHED"]
    gone = out["after_remove"]
    assert not gone["available"] and not gone["poll"] and gone["left"] == []


TOLD = PROFILE + textwrap.dedent("""
    addon_utils.enable(MOD, default_set=True)
    torchsetup = importlib.import_module(MOD + ".blender.torchsetup")
    preferences = importlib.import_module(MOD + ".ui.preferences")
    panels = importlib.import_module(MOD + ".ui.panels")

    class Layout:  # records what is drawn (Blender's layouts need a window)
        def __init__(self, log):
            self.log, self.use_property_split, self.enabled = log, False, True
        def label(self, text="", **kw):
            self.log.append(("label", text))
        def operator(self, idname, text="", **kw):
            self.log.append(("operator", idname))
            return type("Props", (), {{}})()
        def prop(self, data, name, **kw):
            self.log.append(("prop", name))
        def progress(self, **kw):
            self.log.append(("progress", kw.get("text", "")))
        def row(self, **kw):
            return self
        column = box = row
        def separator(self, **kw):
            pass

    log = []
    prefs = bpy.context.preferences.addons[MOD].preferences
    preferences.draw_torch(Layout(log), prefs, bpy.context)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.sdf_recon.import_pts(filepath={pts!r})
    bpy.context.scene.sdf_recon.method = "neural"
    panel = []
    panels.SDF_RECON_PT_main.draw(type("P", (), {{"layout": Layout(panel)}})(), bpy.context)
    out.update(available=torchsetup.available(), why=torchsetup.why_missing(),
               prefs=" ".join(t for k, t in log if k == "label"),
               prefs_ops=[t for k, t in log if k == "operator"],
               panel=panel, poll=bpy.ops.sdf_recon.reconstruct.poll(),
               python=sys.version.split()[0])
    print("RESULT " + json.dumps(out))
""")


def test_a_blender_on_python_3_13_is_told_the_zip_has_no_torch_for_it(torch_zip, tmp_path):
    """Blender 5.1+ (Python 3.13) on Linux: the registry has no CPU torch for it, so the zip
    carries none; the preferences say so and offer the installer, the panel links to it."""
    python = next((p for v, p in listed("blender_matrix.txt").items() if v.startswith("5.3")),
                  None)
    if python is None:
        unavailable("no bpy 5.3 venv: run ./scripts/setup.sh --tests")
    path, _ = torch_zip
    args = {"profile": str(tmp_path / "profile"), "repo": str(ROOT), "zip": str(path),
            "pts": str(SHARED / "bunny-1000.pts")}
    installed = run(python, INSTALL.format(**args), tmp_path)
    assert installed["torch_before"] is False and installed["enabled"] == [True, True]
    out = run(python, TOLD.format(**args), tmp_path)
    assert out["python"].startswith("3.13") and not out["available"] and not out["poll"]
    assert "carries PyTorch for Python 3.11" in out["prefs"] and "CUDA build" in out["prefs"]
    assert "this Blender runs Python 3.13" in out["prefs"]
    assert {"sdf_recon.torch_install", "sdf_recon.torch_install_file"} <= set(out["prefs_ops"])
    assert ["label", "Needs PyTorch (not installed)"] in out["panel"]
    assert ["operator", "sdf_recon.show_torch_install"] in out["panel"]
