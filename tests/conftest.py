"""Shared fixtures. Importing this module isolates Blender's user folders *before* any test
imports bpy, so nothing leaks into the machine's Blender profile."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

_PROFILE = tempfile.mkdtemp(prefix="sdf_recon_test_profile_")
for _key, _sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                   ("BLENDER_USER_EXTENSIONS", "extensions")):
    os.environ[_key] = os.path.join(_PROFILE, _sub)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
#: the tests mirror the package (tests/core/io/ ...); a test's helpers are imported by module
#: name from any folder (``from test_ui_draw import draw``)
for _folder in sorted({p.parent for p in Path(__file__).parent.rglob("test_*.py")}):
    if str(_folder) not in sys.path:
        sys.path.append(str(_folder))


#: markers of the full tier: a plain ``pytest`` (the fast tier, for every commit) leaves these
#: out; ``pytest --full`` (what .ci/run runs) includes them
FULL_TIER = ("slow", "matrix", "realwindow")


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true", default=False,
                     help="the full tier: also the slow, Blender-matrix and real-window tests "
                          "(what CI runs); without it only the fast tier runs")


def pytest_collection_modifyitems(config, items):
    """The fast tier by default: tests marked slow, matrix or realwindow are deselected unless
    --full (or SDF_RECON_FULL=1) is given, a -m expression chooses, or tests were named
    (``pytest tests/test_x.py`` runs everything in that file)."""
    if config.getoption("--full") or os.environ.get("SDF_RECON_FULL") == "1":
        return
    if config.getoption("-m") or os.environ.get("SDF_RECON_MATRIX_INNER") == "1":
        return
    named = [a for a in config.args if Path(a.split("::")[0]).resolve() != ROOT / "tests"]
    if named:
        return
    keep, dropped = [], []
    for item in items:
        slow = any(item.get_closest_marker(m) is not None for m in FULL_TIER)
        (dropped if slow else keep).append(item)
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = keep


def shared(name: str) -> Path:
    path = SHARED / name
    if not path.exists():
        pytest.skip(f"shared data {path} not available")
    return path


@pytest.fixture
def torch_one_thread():
    """torch on one thread for the test, restored after: the timings and seeded trainings of the
    torch tests do not depend on how many cores the machine has."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def shared_data():
    return shared


@pytest.fixture
def sphere_cloud():
    """600 points on the unit sphere with outward normals (seeded)."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(600, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def write_text(tmp_path: Path, name: str, text: str, newline: str = "\n") -> Path:
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


@pytest.fixture(scope="session")
def addon():
    """bpy with the add-on registered from the source tree (once per session)."""
    import bpy

    import blender_sdf_recon

    blender_sdf_recon.register()
    yield bpy
    blender_sdf_recon.unregister()


@pytest.fixture
def bpy_clean(addon):
    """A fresh, empty scene for each Blender test."""
    bpy = addon
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    return bpy


_EXIT_STATUS = 0


def pytest_sessionfinish(session, exitstatus):
    global _EXIT_STATUS
    _EXIT_STATUS = int(exitstatus)


def pytest_unconfigure(config):
    """The bpy module of Blender 4.2 LTS crashes while the interpreter shuts down once any
    property with an ``update`` callback was registered (ten lines without this add-on do it;
    4.3 and later do not, nor does a real Blender 4.2). When that module was used, leave
    without the shutdown, after pytest has written its report, so the exit code is the tests'."""
    bpy = sys.modules.get("bpy")
    if bpy is not None and tuple(bpy.app.version[:2]) == (4, 2):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS)
