"""The PyTorch installer's core (core/runtime/install.py): a real pip installs into the add-on's
folder with progress, is cancelled within a second, explains a missing network or wheel in one
line, and never leaves a half-written folder. A small wheel built here stands in for torch
(the real wheel is installed by tests/blender/test_torch_bundle.py)."""

from __future__ import annotations

import http.server
import os
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import pytest

from blender_sdf_recon.core.errors import Cancelled, SDFReconError
from blender_sdf_recon.core.progress import Progress
from blender_sdf_recon.core.runtime import install as T

PACKAGE = "sdfprobe"


def make_wheel(folder: Path, version: str = "1.0", filler_mb: int = 0,
               name: str = PACKAGE) -> Path:
    """A pure-Python wheel ``name-version-py3-none-any.whl`` whose package has ``__version__``
    (and ``filler_mb`` of incompressible bytes, for a download that takes a while)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}-{version}-py3-none-any.whl"
    info = f"{name}-{version}.dist-info"
    files = {f"{name}/__init__.py": f"__version__ = '{version}'\n",
             f"{name}/version.py": f"__version__ = '{version}'\n",
             f"{info}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
                              "Tag: py3-none-any\n"}
    if filler_mb:
        files[f"{name}/filler.bin"] = os.urandom(filler_mb * 1_000_000)
    with zipfile.ZipFile(path, "w") as zf:
        for arc, data in files.items():
            zf.writestr(arc, data)
        zf.writestr(f"{info}/RECORD", "".join(f"{a},,\n" for a in files) + f"{info}/RECORD,,\n")
    return path


@pytest.fixture
def clean_pip(monkeypatch):
    """pip without this machine's configuration (its find-links and extra indexes)."""
    monkeypatch.setenv("PIP_CONFIG_FILE", os.devnull)
    monkeypatch.setenv("PIP_NO_CACHE_DIR", "1")
    for key in ("PIP_FIND_LINKS", "PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL"):
        monkeypatch.delenv(key, raising=False)


def recording():
    seen = []

    def echo(line):
        seen.append(line)

    progress = Progress(echo=echo)
    original = progress.update

    def update(phase=None, fraction=0.0, detail=None, **kw):
        seen.append((phase, detail))
        original(phase, fraction, detail, **kw)

    progress.update = update
    return progress, seen


def test_a_wheel_from_a_file_installs_with_progress_and_imports(tmp_path, clean_pip):
    wheel = make_wheel(tmp_path / "downloads")
    folder = T.Folder(tmp_path / "addon")
    progress, seen = recording()
    result = T.install(folder, [str(wheel)], no_index=True, find_links=[wheel.parent],
                       progress=progress, package=PACKAGE)
    assert result.version == "1.0" and result.location == str(folder.site)
    assert (folder.site / PACKAGE / "__init__.py").is_file()
    phases = [p for p, _ in (s for s in seen if isinstance(s, tuple))]
    assert phases.index("resolving") < phases.index("installing") < phases.index("verifying")
    log = folder.log.read_text()
    assert "Successfully installed" in log and "# verify" in log
    # nothing else is left beside the installed folder
    assert sorted(p.name for p in folder.base.iterdir()) == ["site"]
    # on sys.path it imports (find_torch's file checks work for any package folder)
    try:
        assert folder.activate() is False  # no torch in it: activate wants torch
        sys.path.append(str(folder.site))
        import importlib

        importlib.invalidate_caches()
        module = importlib.import_module(PACKAGE)
        assert module.__file__.startswith(str(folder.site))
    finally:
        sys.path.remove(str(folder.site))
        sys.modules.pop(PACKAGE, None)


def test_a_second_install_replaces_the_first_whole(tmp_path, clean_pip):
    folder = T.Folder(tmp_path / "addon")
    for version in ("1.0", "2.0"):
        wheel = make_wheel(tmp_path / f"d{version}", version)
        T.install(folder, [str(wheel)], no_index=True, find_links=[wheel.parent],
                  package=PACKAGE)
    text = (folder.site / PACKAGE / "version.py").read_text()
    assert "2.0" in text
    assert sorted(p.name for p in folder.base.iterdir()) == ["site"]


def test_a_file_without_the_package_changes_nothing(tmp_path, clean_pip):
    folder = T.Folder(tmp_path / "addon")
    good = make_wheel(tmp_path / "good")
    T.install(folder, [str(good)], no_index=True, find_links=[good.parent], package=PACKAGE)
    other = make_wheel(tmp_path / "other", name="notit")
    with pytest.raises(SDFReconError, match="installed no sdfprobe"):
        T.install(folder, [str(other)], no_index=True, find_links=[other.parent],
                  package=PACKAGE)
    assert (folder.site / PACKAGE).is_dir() and not (folder.site / "notit").exists()
    assert sorted(p.name for p in folder.base.iterdir()) == ["site"]


def test_no_network_is_one_line_and_changes_nothing(tmp_path, clean_pip):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    folder = T.Folder(tmp_path / "addon")
    t0 = time.monotonic()
    with pytest.raises(SDFReconError) as err:
        T.install(folder, ["torch==2.13.0"], index_url=f"http://127.0.0.1:{port}/simple")
    message = str(err.value)
    assert message.startswith(f"could not reach 127.0.0.1:{port}") and "\n" not in message
    assert "from a file" in message
    assert time.monotonic() - t0 < 60
    assert not folder.site.exists() and not list(folder.base.glob(".staging-*"))


def test_an_index_without_the_version_says_so(tmp_path, clean_pip):
    make_wheel(tmp_path / "index" / PACKAGE, "1.0")  # a flat folder works as --find-links
    folder = T.Folder(tmp_path / "addon")
    with pytest.raises(SDFReconError) as err:
        T.install(folder, [f"{PACKAGE}==9.9"], no_index=True,
                  find_links=[tmp_path / "index" / PACKAGE], package=PACKAGE)
    message = str(err.value)
    assert f"no wheel of {PACKAGE}==9.9 for Python 3." in message, message
    assert "online access is off" in message


class _SlowWheelServer(http.server.ThreadingHTTPServer):
    """A PEP 503 index with one wheel, sent slowly (a download a cancel can interrupt)."""


def _serve_slowly(wheel: Path):
    data = wheel.read_bytes()

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            if self.path.rstrip("/").endswith(f"/simple/{PACKAGE}"):
                body = f'<a href="/files/{wheel.name}">{wheel.name}</a>'.encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            elif self.path.startswith("/files/"):
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                try:
                    for start in range(0, len(data), 64_000):
                        self.wfile.write(data[start:start + 64_000])
                        time.sleep(0.05)  # about 1.3 MB/s
                except (BrokenPipeError, ConnectionResetError):
                    pass
            else:
                self.send_response(404)
                self.end_headers()

    server = _SlowWheelServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def test_cancel_during_the_download_stops_pip_at_once_and_keeps_the_old_install(tmp_path,
                                                                                 clean_pip):
    folder = T.Folder(tmp_path / "addon")
    old = make_wheel(tmp_path / "old", "1.0")
    T.install(folder, [str(old)], no_index=True, find_links=[old.parent], package=PACKAGE)
    big = make_wheel(tmp_path / "big", "2.0", filler_mb=30)
    server = _serve_slowly(big)
    try:
        progress = Progress()
        outcome = {}

        def run():
            try:
                T.install(folder, [f"{PACKAGE}==2.0"], progress=progress, package=PACKAGE,
                          index_url=f"http://127.0.0.1:{server.server_port}/simple")
            except BaseException as exc:  # handed to the test below
                outcome["error"] = exc

        worker = threading.Thread(target=run)
        worker.start()
        deadline = time.monotonic() + 60
        while progress.snapshot()[1].phase != "downloading" and time.monotonic() < deadline:
            time.sleep(0.05)
        state = progress.snapshot()[1]
        assert state.phase == "downloading", state  # the phase the cancel is about
        time.sleep(0.5)
        assert "MB" in progress.snapshot()[1].detail
        t0 = time.monotonic()
        progress.cancel()
        worker.join(10)
        assert not worker.is_alive() and time.monotonic() - t0 < 2.0
        assert isinstance(outcome.get("error"), Cancelled)
    finally:
        server.shutdown()
    # pip is gone, the staging folder too, and the old install is whole
    assert not list(folder.base.glob(".staging-*"))
    assert "1.0" in (folder.site / PACKAGE / "version.py").read_text()
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(folder.base) not in ps
    assert "# cancelled" in folder.log.read_text()


def fake_torch(site: Path, version="2.13.0+cpu") -> None:
    (site / "torch").mkdir(parents=True)
    (site / "torch" / "__init__.py").write_text("")
    (site / "torch" / "version.py").write_text(f"__version__ = '{version}'\n")


def test_find_torch_reads_the_version_without_importing_and_skips_empty_folders(tmp_path,
                                                                                 monkeypatch):
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    empty = tmp_path / "hidden"
    (empty / "torch").mkdir(parents=True)  # a hidden install: a folder without __init__.py
    site = tmp_path / "addon" / "site"
    fake_torch(site)
    monkeypatch.setattr(sys, "path", [str(empty)])
    assert T.find_torch() is None
    monkeypatch.setattr(sys, "path", [str(empty), str(site)])
    info = T.find_torch(addon_site=site)
    assert info == T.TorchInfo("2.13.0+cpu", str(site), "addon folder", False)


def test_folder_tidy_finishes_interrupted_swaps_and_removals(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "path", list(sys.path))
    folder = T.Folder(tmp_path / "addon")
    # killed between the two renames of a swap: the old install comes back
    fake_torch(folder.base / ".old-1234")
    (folder.base / ".staging-dead").mkdir()
    (folder.base / ".staging-dead" / ".owner").write_text("999999999\n")
    folder.tidy()
    assert folder.installed() and sorted(p.name for p in folder.base.iterdir()) == ["site"]
    # a removal that had to wait (files in use) is finished at the next start
    (folder.base / "remove-pending").write_text("")
    assert not folder.installed()
    folder.tidy()
    assert not folder.site.exists() and not (folder.base / "remove-pending").exists()
    # activate puts only a folder with torch on sys.path; remove takes it off again
    fake_torch(folder.site)
    assert folder.activate() and str(folder.site) in sys.path
    assert folder.remove() == "removed" and str(folder.site) not in sys.path
    assert not folder.site.exists() and list(folder.base.iterdir()) == []


def test_a_staging_folder_of_a_running_install_is_left_alone(tmp_path):
    folder = T.Folder(tmp_path / "addon")
    busy = folder.base / ".staging-busy"
    busy.mkdir(parents=True)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (busy / ".owner").write_text(f"{other.pid}\n")
        folder.tidy()
        assert busy.is_dir()
    finally:
        other.kill()
        other.wait()
    folder.tidy()
    assert not busy.exists()


@pytest.mark.parametrize("name, message", [
    ("torch-2.13.0-cp313-cp313-win_amd64.whl", "CPython 313"),
    ("notes.txt", "not a wheel"),
    ("torch-2.13.0-cp{v}-cp{v}-win_amd64.whl", "another system"),
])
def test_a_wrong_file_is_refused_before_pip_runs(tmp_path, name, message):
    v = f"{sys.version_info[0]}{sys.version_info[1]}"
    if v == "313" and "313" in name:
        name = name.replace("313", "311")
        message = "CPython 311"
    path = tmp_path / name.format(v=v)
    path.write_bytes(b"PK")
    with pytest.raises(SDFReconError, match=message):
        T.check_wheel_file(path)


def test_pip_failures_become_one_line():
    lines = ["ERROR: Could not install packages due to an OSError: [Errno 28] No space left "
             "on device"]
    assert "disk is full" in T.explain_failure(lines, ["torch==2.13.0"], None)
    lines = ["ERROR: torch-2.13.0-cp313-cp313-win_amd64.whl is not a supported wheel on this "
             "platform."]
    assert "is not for this Blender" in T.explain_failure(lines, ["x.whl"], None)
    lines = ["WARNING: Retrying ... NewConnectionError ... Failed to establish a new connection",
             "ERROR: No matching distribution found for torch==2.13.0"]
    assert T.explain_failure(lines, ["torch==2.13.0"], "https://download.pytorch.org/whl/cpu") \
        .startswith("could not reach download.pytorch.org")
    lines = ["Could not fetch URL https://pypi.org/simple/filelock/: There was a problem "
             "confirming the ssl certificate: [SSL: CERTIFICATE_VERIFY_FAILED] certificate "
             "verify failed", "ERROR: No matching distribution found for filelock (from torch)"]
    assert "pypi.org's certificate is not trusted" in T.explain_failure(lines, ["x.whl"], None)


def test_the_builds_offered_per_platform():
    assert [b.id for b in T.builds("linux-x64")] == ["cpu", "cuda"]
    assert T.builds("linux-x64")[0].index_url == T.PYTORCH_CPU_INDEX
    assert T.builds("linux-x64")[1].index_url is None  # PyPI's Linux torch is the CUDA build
    assert [b.id for b in T.builds("windows-x64")] == ["cpu", "cuda"]
    assert T.builds("windows-x64")[0].index_url is None
    assert [b.id for b in T.builds("macos-arm64")] == ["cpu"]
    assert T.builds("macos-x64") == [] and "Intel Macs" in T.no_build_reason("macos-x64")


def test_triton_can_be_hidden_and_shown_again(tmp_path, monkeypatch):
    """Inside Blender a CUDA build's triton would load a second LLVM and abort Blender."""
    import importlib

    hidden_before = any(isinstance(f, T._NoTriton) for f in sys.meta_path)
    T.unhide_triton()  # the add-on, registered by other tests, hides it

    (tmp_path / "triton").mkdir()
    (tmp_path / "triton" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "triton", raising=False)
    importlib.invalidate_caches()
    assert importlib.util.find_spec("triton") is not None
    T.hide_triton()
    T.hide_triton()  # twice is once
    try:
        with pytest.raises(ModuleNotFoundError, match="triton"):
            import triton  # noqa: F401
        assert sum(isinstance(f, T._NoTriton) for f in sys.meta_path) == 1
    finally:
        T.unhide_triton()
    sys.modules.pop("triton", None)
    assert importlib.import_module("triton").__file__.startswith(str(tmp_path))
    sys.modules.pop("triton", None)
    if hidden_before:
        T.hide_triton()
