"""PyTorch for the methods that need it: where it is, which devices it can use, and installing
it with pip into a folder the add-on owns. No bpy.

The learned methods (Neural, Occupancy, Shape As Points, Prior) and the shape spaces need
torch, which Blender does not ship. It can come from three places, in the order Python finds
them: Blender's own Python, the wheels bundled in the add-on's "with PyTorch" zip (Blender
installs those into its extensions' site-packages), or :class:`Folder` — a folder in the add-on's
user directory into which :func:`install` runs pip (``pip install --target``). That folder
holds one ``site`` folder per Python minor version (wheels are built per Python), outside
Blender's install, so it survives add-on updates; :meth:`Folder.remove` deletes it.

An install never leaves a half-written ``site``: pip writes into a staging folder beside it,
the result is imported in a fresh process (so a wheel without its libraries is caught before
it is used), and only then is it swapped in. A cancel kills pip and removes the staging folder.
"""

from __future__ import annotations

import json
import os
import platform
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import Cancelled, SDFReconError
from ..progress import ensure

#: the PyTorch release the add-on is tested with (requirements.txt pins the same)
TORCH_VERSION = "2.13.0"
#: PyTorch's own index of CPU-only builds (PyPI's Linux wheels are CUDA builds)
PYTORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
#: PyTorch's index of Windows CUDA builds for this release
PYTORCH_CUDA_INDEX = "https://download.pytorch.org/whl/cu130"

#: the phases of an install, for one progress bar
PHASES = {"resolving": 0.05, "downloading": 0.55, "installing": 0.3, "verifying": 0.1}


@dataclass(frozen=True)
class Build:
    """A kind of torch build the installer offers on this platform."""

    id: str
    label: str
    description: str
    #: the index pip installs from; None: pip's default (PyPI, or the user's pip config)
    index_url: str | None
    #: roughly what the install takes on disk, for the panel
    size_note: str = ""


def platform_id() -> str:
    """Blender's name for this platform: linux-x64, linux-arm64, windows-x64, macos-arm64,
    macos-x64 (or the raw system/machine pair elsewhere)."""
    system = {"Linux": "linux", "Windows": "windows", "Darwin": "macos"}.get(
        platform.system(), platform.system().lower())
    machine = platform.machine().lower()
    arch = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64", "arm64": "arm64"}.get(
        machine, machine)
    return f"{system}-{arch}"


def builds(platform_name: str | None = None) -> list[Build]:
    """The builds the installer offers on ``platform_name`` (default: this one), the first the
    default. PyPI's Linux torch is a CUDA build whose libraries come as separate packages
    (several GB, and it runs on the CPU too); the CPU build comes from PyTorch's own index.
    PyPI's Windows and macOS wheels are CPU builds (macOS: with Apple's MPS)."""
    name = platform_name or platform_id()
    if name.startswith("linux"):
        return [Build("cpu", "CPU", "CPU-only build from PyTorch's index (about 0.8 GB)",
                      PYTORCH_CPU_INDEX, "about 0.8 GB"),
                Build("cuda", "CUDA", "NVIDIA GPUs: PyPI's build with its CUDA libraries "
                      "(about 6 GB; also runs on the CPU)", None, "about 6 GB")]
    if name == "windows-x64":
        return [Build("cpu", "CPU", "CPU-only build from PyPI (about 0.5 GB)", None,
                      "about 0.5 GB"),
                Build("cuda", "CUDA", "NVIDIA GPUs: the CUDA build from PyTorch's index "
                      "(about 3 GB)", PYTORCH_CUDA_INDEX, "about 3 GB")]
    if name == "macos-arm64":
        return [Build("cpu", "CPU and Apple MPS", "PyPI's build: the CPU and Apple-silicon "
                      "GPUs (MPS)", None, "about 0.4 GB")]
    return []


def no_build_reason(platform_name: str | None = None) -> str:
    """Why the installer offers nothing here ('' where it offers builds)."""
    name = platform_name or platform_id()
    if builds(name):
        return ""
    if name == "macos-x64":
        return ("PyTorch publishes no builds for Intel Macs since 2.2; the learned methods need "
                "an Apple-silicon Mac, Linux or Windows.")
    return f"PyTorch publishes no wheels for {name}."


def python_tag(version_info=None) -> str:
    """'py3.13': the folder name for one Python minor version."""
    v = version_info or sys.version_info
    return f"py{v[0]}.{v[1]}"


# ---------------------------------------------------------------------------------------------
# where torch is


@dataclass(frozen=True)
class TorchInfo:
    """An importable torch, found without importing it (that takes seconds)."""

    version: str
    #: the folder holding the ``torch`` package
    location: str
    #: 'addon folder', 'bundled' (the zip's wheels) or 'python' (Blender's own Python)
    source: str
    #: True when torch is already imported in this process
    loaded: bool


def find_torch(addon_site: str | os.PathLike | None = None) -> TorchInfo | None:
    """The torch Python would import, or None. A folder named ``torch`` without
    ``__init__.py`` (a namespace package, e.g. a hidden or half-removed install) does not
    count."""
    loaded = sys.modules.get("torch")
    if loaded is not None and getattr(loaded, "__file__", None):
        pkg = Path(loaded.__file__).parent
        return TorchInfo(str(getattr(loaded, "__version__", "?")), str(pkg.parent),
                         _source(pkg.parent, addon_site), True)
    import importlib.machinery

    for entry in sys.path:
        if not entry or not os.path.isdir(entry):
            continue
        init = os.path.join(entry, "torch", "__init__.py")
        if os.path.isfile(init):
            return TorchInfo(_read_version(Path(entry) / "torch"), entry,
                             _source(Path(entry), addon_site), False)
    # zip imports and other finders: ask the machinery (rare; costs more)
    spec = importlib.machinery.PathFinder.find_spec("torch")
    if spec is not None and spec.origin not in (None, "namespace") and spec.origin:
        pkg = Path(spec.origin).parent
        return TorchInfo(_read_version(pkg), str(pkg.parent), _source(pkg.parent, addon_site),
                         False)
    return None


def _read_version(pkg: Path) -> str:
    try:
        text = (pkg / "version.py").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return "?"
    match = re.search(r"^__version__\s*=\s*['\"]([^'\"]+)['\"]", text, flags=re.M)
    return match.group(1) if match else "?"


def _source(location: Path, addon_site) -> str:
    location = Path(location).resolve()
    if addon_site is not None and location == Path(addon_site).resolve():
        return "addon folder"
    parts = location.parts
    # Blender installs an extension's wheels into <extensions>/.local/lib/pythonX.Y/site-packages
    if ".local" in parts and "site-packages" in parts:
        return "bundled"
    return "python"


SOURCE_LABELS = {"addon folder": "installed by the add-on", "bundled": "bundled with the add-on",
                 "python": "from Blender's Python"}


@dataclass(frozen=True)
class Device:
    id: str  #: a device setting's value: 'cpu', 'cuda', 'mps'
    label: str  #: 'CPU', 'CUDA: NVIDIA H100 80GB HBM3', 'Apple MPS'


_DEVICES: list[Device] | None = None
_DEVICES_LOCK = threading.Lock()


def devices(refresh: bool = False) -> list[Device]:
    """The devices the importable torch can use (CPU first); imports torch (seconds the first
    time), so call it off the UI thread or when torch is loaded. [CPU] without torch."""
    global _DEVICES
    with _DEVICES_LOCK:
        if _DEVICES is not None and not refresh:
            return list(_DEVICES)
        found = [Device("cpu", "CPU")]
        try:
            import torch
        except Exception:  # no torch, or a broken one: the CPU is all there is
            torch = None
        if torch is not None:
            try:
                if torch.cuda.is_available():
                    names = [torch.cuda.get_device_name(i)
                             for i in range(torch.cuda.device_count())]
                    found.append(Device("cuda", "CUDA: " + ", ".join(names)))
            except Exception:  # a CUDA build without a driver says so by raising on some calls
                pass
            try:
                mps = getattr(torch.backends, "mps", None)
                if mps is not None and mps.is_available():
                    found.append(Device("mps", "Apple MPS"))
            except Exception:
                pass
        _DEVICES = found
        return list(found)


def devices_known() -> list[Device] | None:
    """The probed devices, or None when :func:`devices` has not run (no torch import)."""
    return None if _DEVICES is None else list(_DEVICES)


def forget_devices() -> None:
    global _DEVICES
    with _DEVICES_LOCK:
        _DEVICES = None


# ---------------------------------------------------------------------------------------------
# triton


class _NoTriton:
    """A finder that says triton is not installed. Linux CUDA builds of torch come with
    triton, which carries its own LLVM; torch imports it on first use of an optimiser (to ask
    whether it is being compiled), and in a Blender process, which has loaded an LLVM of its
    own (Mesa's llvmpipe, OSL), the second copy aborts the whole program ("Option
    'print-pipeline-passes' registered more than once"). The add-on never compiles with
    triton, so without it torch runs as on a CPU build (docs/benchmarks.md, *PyTorch in
    Blender*)."""

    def find_spec(self, name, path=None, target=None):
        if name == "triton" or name.startswith("triton."):
            raise ModuleNotFoundError(f"No module named {name!r} (hidden inside Blender: its "
                                      "LLVM clashes with Blender's)", name=name)
        return None


_NO_TRITON = _NoTriton()


def hide_triton() -> None:
    """Make ``import triton`` fail in this process (see :class:`_NoTriton`)."""
    if not any(isinstance(f, _NoTriton) for f in sys.meta_path):
        sys.meta_path.insert(0, _NO_TRITON)


def unhide_triton() -> None:
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _NoTriton)]


# ---------------------------------------------------------------------------------------------
# the add-on's folder


class Folder:
    """``root/<py3.X>/site``: what pip installed for this Python; ``.staging-*`` while an
    install runs, ``.old-*`` for a moment while one is swapped in, ``remove-pending`` when a
    removal has to wait for a restart (Windows keeps loaded libraries locked)."""

    def __init__(self, root: str | os.PathLike, version_info=None):
        self.root = Path(root)
        self.base = self.root / python_tag(version_info)
        self.site = self.base / "site"
        self.log = self.root / "install.log"

    def installed(self) -> bool:
        return (self.site / "torch" / "__init__.py").is_file() and not self.removal_pending()

    def removal_pending(self) -> bool:
        return (self.base / "remove-pending").exists()

    def tidy(self) -> None:
        """At start-up: finish a removal that had to wait, bring back a ``site`` whose swap was
        interrupted, and delete what interrupted installs left."""
        if not self.base.is_dir():
            return
        olds = sorted(self.base.glob(".old-*"))
        if self.removal_pending():
            gone = [_rmtree(path) for path in [self.site, *olds]]
            if all(gone):
                (self.base / "remove-pending").unlink(missing_ok=True)
            olds = []
        elif not self.site.exists() and olds:
            # killed between the two renames of a swap: the newest old one was the good one
            os.replace(olds[-1], self.site)
            olds = olds[:-1]
        for path in olds + sorted(self.base.glob(".staging-*")):
            owner = path.with_name(path.name[:-len(".tmp")]) if path.name.endswith(".tmp") \
                else path
            if not _locked_by_other(owner):
                _rmtree(path)

    def activate(self) -> bool:
        """Put ``site`` on ``sys.path`` (last: Blender's own packages win); True if it is
        there now. Nothing is imported."""
        if not self.installed():
            return False
        entry = str(self.site)
        if entry not in sys.path:
            sys.path.append(entry)
            import importlib

            importlib.invalidate_caches()
        return True

    def deactivate(self) -> None:
        entry = str(self.site)
        while entry in sys.path:
            sys.path.remove(entry)
        import importlib

        importlib.invalidate_caches()

    def remove(self) -> str:
        """Delete the installed torch; returns 'removed', or 'at restart' when its files are
        in use and the removal waits for the next start (:meth:`tidy`)."""
        self.deactivate()
        forget_devices()
        if not self.site.exists():
            (self.base / "remove-pending").unlink(missing_ok=True)
            return "removed"
        # the mark first: a removal killed half-way is finished at the next start
        (self.base / "remove-pending").write_text("remove the installed PyTorch\n")
        old = self.base / f".old-{uuid.uuid4().hex[:8]}"
        try:
            os.replace(self.site, old)
        except OSError:
            return "at restart"
        if not _rmtree(old):
            return "at restart"
        (self.base / "remove-pending").unlink(missing_ok=True)
        return "removed"


def _rmtree(path: Path) -> bool:
    try:
        shutil.rmtree(path)
    except FileNotFoundError:
        return True
    except OSError:
        return False
    return True


def _locked_by_other(path: Path) -> bool:
    """Whether a staging folder may belong to an install still running in another Blender:
    its owner process is alive (POSIX), or it changed in the last hour (Windows, where probing
    a process id with os.kill would end it)."""
    owner = path / ".owner"
    try:
        pid = int(owner.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return False
    if pid == os.getpid():
        return False
    if os.name == "nt":
        try:
            return time.time() - owner.stat().st_mtime < 3600
        except OSError:
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


# ---------------------------------------------------------------------------------------------
# pip


def pip_command(python: str | None = None, wheel_dirs=()) -> list[str]:
    """How to run pip: a pip wheel from ``wheel_dirs`` run from the wheel itself (pip supports
    ``python pip.whl/pip``; Debian's Blender has no pip of its own), else the Python's own
    ``-m pip``."""
    python = python or sys.executable
    for folder in wheel_dirs:
        wheels = sorted(Path(folder).glob("pip-*-py3-none-any.whl"))
        if wheels:
            return [python, str(wheels[-1] / "pip")]
    return [python, "-m", "pip"]


@dataclass
class Installed:
    version: str
    location: str
    cuda: bool
    mps: bool
    seconds: float
    megabytes: float
    log: str
    packages: list = field(default_factory=list)


def install(folder: Folder, requirements: list[str], *, index_url: str | None = None,
            find_links=(), no_index: bool = False, pip: list[str] | None = None,
            python: str | None = None, progress=None, extra_args=(),
            package: str = "torch") -> Installed:
    """``pip install --target`` ``requirements`` (``['torch==2.13.0']`` or a wheel's path) into
    a staging folder, check that ``package`` imports from it in a fresh process, then swap it
    in as ``folder.site``. pip's whole output goes to ``folder.log``. Raises SDFReconError
    with one line (no network, no matching wheel, disk full, a wheel for another Python or
    platform, a result that does not import) and :class:`Cancelled` on a cancel; either way
    ``folder.site`` is as it was."""
    progress = ensure(progress)
    progress.set_phases(PHASES)
    progress.update("resolving", 0.0, detail="starting pip")
    python = python or sys.executable
    pip = pip or pip_command(python)
    if index_url and not no_index:
        _check_reachable(index_url)
    folder.base.mkdir(parents=True, exist_ok=True)
    staging = folder.base / f".staging-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    (staging / ".owner").write_text(f"{os.getpid()}\n")
    cmd = list(pip) + ["install", "--target", str(staging), "--only-binary=:all:",
                       "--progress-bar", "raw", "--no-input", "--disable-pip-version-check",
                       "--no-compile", "--no-warn-script-location", "--upgrade"]
    if os.name == "posix" and hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd += ["--root-user-action", "ignore"]
    if no_index:
        cmd.append("--no-index")
    elif index_url:
        cmd += ["--index-url", index_url]
    for link in find_links:
        cmd += ["--find-links", str(link)]
    cmd += list(extra_args) + list(requirements)
    t0 = time.monotonic()
    folder.root.mkdir(parents=True, exist_ok=True)
    try:
        with open(folder.log, "w", encoding="utf-8", errors="replace") as log:
            log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            log.flush()
            code, lines = _run_pip(cmd, log, staging, progress)
            if code != 0:
                raise SDFReconError(explain_failure(lines, requirements, index_url, python,
                                                    no_index=no_index))
            progress.update("verifying", 0.0, detail=f"importing {package}")
            info = _verify(python, staging, package, progress, log)
        (staging / ".owner").unlink(missing_ok=True)
        _swap_in(folder, staging)
    except BaseException:
        _rmtree(staging)
        raise
    finally:
        _rmtree(staging.with_name(staging.name + ".tmp"))
    megabytes = _tree_bytes(folder.site) / 1e6
    progress.update("verifying", 1.0, detail=f"{package} {info['version']} installed")
    return Installed(version=info["version"], location=str(folder.site), cuda=info["cuda"],
                     mps=info["mps"], seconds=time.monotonic() - t0, megabytes=megabytes,
                     log=str(folder.log), packages=_installed_names(lines))


def _run_pip(cmd, log, staging: Path, progress) -> tuple[int, list[str]]:
    """Run pip, feeding its lines to the log and the progress; a cancel kills it. pip's
    temporary files go to ``<staging>.tmp`` beside the target (the progress measures it; a
    cancel deletes it with the staging folder)."""
    scratch = staging.with_name(staging.name + ".tmp")
    scratch.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["TMPDIR"] = env["TEMP"] = env["TMP"] = str(scratch)
    kwargs = {}
    if os.name == "nt":
        kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
    else:
        kwargs["start_new_session"] = True  # a cancel kills pip and whatever it started
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, text=True,
                                encoding="utf-8", errors="replace", bufsize=1, **kwargs)
    except OSError as exc:
        raise SDFReconError(f"cannot start pip ({cmd[0]}): {exc.strerror or exc}.") from None
    lines_q: queue.Queue = queue.Queue()

    def read():
        for line in proc.stdout:
            lines_q.put(line)
        lines_q.put(None)

    reader = threading.Thread(target=read, name="sdf-recon-pip", daemon=True)
    reader.start()
    parser = _PipProgress(progress, staging, scratch)
    lines: list[str] = []
    done = False
    try:
        while not done:
            try:
                line = lines_q.get(timeout=0.1)
            except queue.Empty:
                line = ""
            if line is None:
                done = True
            elif line:
                log.write(line)
                lines.append(line.rstrip("\n"))
                parser.feed(line.rstrip("\n"))
            else:
                log.flush()
                parser.tick()
            progress.check()
    except Cancelled:
        _kill(proc)
        log.write("# cancelled\n")
        raise
    finally:
        log.flush()
    code = proc.wait()
    reader.join(5)
    return code, lines


def _kill(proc) -> None:
    try:
        if os.name == "nt":
            proc.kill()
        else:
            os.killpg(proc.pid, signal.SIGKILL)
    except (OSError, ProcessLookupError):
        pass
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        pass


class _PipProgress:
    """pip's ``--progress-bar raw`` output -> the progress bar: 'Collecting torch',
    'Downloading torch-….whl (527.0 MB)', 'Progress 1048576 of 526602329', 'Installing
    collected packages: …', 'Successfully installed …'."""

    def __init__(self, progress, staging: Path, scratch: Path):
        self.progress = progress
        self.staging = staging
        self.scratch = scratch
        self.file = ""
        self.downloaded = 0  # bytes of finished downloads
        self.current = (0, 0)  # (done, total) of the download in flight
        self.installing_since = None
        self._last_size_at = 0.0

    def feed(self, line: str) -> None:
        text = line.strip()
        match = re.match(r"Progress (\d+) of (\d+)$", text)
        if match:
            done, total = int(match.group(1)), int(match.group(2))
            self.current = (done, total)
            self.progress.update("downloading", self._fraction(),
                                 detail=f"{self.file}: {done / 1e6:.0f} of {total / 1e6:.0f} MB"
                                 f" ({self._mb():.0f} MB in all)")
            if total and done >= total:
                self.downloaded += total
                self.current = (0, 0)
            return
        match = re.match(r"(?:Collecting|Processing|Looking in indexes:|Looking in links:)\s*"
                         r"(.*)", text)
        if match and self.installing_since is None:
            # pip resolves and downloads package by package: once the first download has
            # started the bar stays in "downloading" (a phase that went back would jitter)
            if self.file:
                name = re.split(r"[<>=!~\[ ;(]", match.group(1).strip())[0]
                self.progress.update("downloading", self._fraction(),
                                     detail=_short(f"{name} ({self._mb():.0f} MB so far)"))
            else:
                self.progress.update("resolving", 0.5, detail=_short(text))
            return
        match = re.match(r"Downloading (\S+)", text)
        if match:
            # "torch", not the wheel's 60-character name: the line must fit the panel
            self.file = _short(Path(match.group(1)).name.split("-")[0], 24)
            self.progress.update("downloading", self._fraction(), detail=f"{self.file}")
            return
        if text.startswith("Installing collected packages"):
            self.installing_since = time.monotonic()
            self.progress.update("installing", 0.0, detail="unpacking")
            return

    def _mb(self) -> float:
        return (self.downloaded + self.current[0]) / 1e6

    def _fraction(self) -> float:
        """Within downloading: the share of what pip has announced so far (it announces one
        file at a time, so this runs ahead; the bar never goes back)."""
        total = self.downloaded + self.current[1]
        return (self.downloaded + self.current[0]) / total if total else 0.0

    def tick(self) -> None:
        """No output for a while: while pip unpacks, show how much it has written (into its
        temporary folder, which it moves into the target at the end)."""
        if self.installing_since is None:
            return
        now = time.monotonic()
        if now - self._last_size_at < 1.0:
            return
        self._last_size_at = now
        written = _tree_bytes(self.staging) + _tree_bytes(self.scratch)
        # wheels unpack to about 3x their size (torch's, measured: docs/benchmarks.md,
        # *Measurements quoted in the code*)
        expected = max(3 * self.downloaded, 1)
        self.progress.update("installing", min(0.95, written / expected),
                             detail=f"unpacking: {written / 1e6:.0f} MB written")


def _short(text: str, n: int = 48) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _tree_bytes(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def _installed_names(lines: list[str]) -> list[str]:
    for line in reversed(lines):
        if line.startswith("Successfully installed"):
            return line.split()[2:]
    return []


_VERIFY = """
import json, sys
sys.path.insert(0, sys.argv[1])
import {package} as m
info = {{"version": str(getattr(m, "__version__", "?")), "file": m.__file__,
        "cuda": False, "mps": False}}
try:
    info["cuda"] = bool(m.cuda.is_available())
    info["mps"] = bool(getattr(m.backends, "mps", None) and m.backends.mps.is_available())
except Exception:
    pass
print("SDF_RECON_VERIFY " + json.dumps(info))
"""


def _verify(python: str, staging: Path, package: str, progress, log) -> dict:
    """Import ``package`` from ``staging`` in a fresh process (its libraries load, its
    Python matches); the result, or SDFReconError with pip's log's last words."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    code = _VERIFY.format(package=package)
    proc = subprocess.Popen([python, "-c", code, str(staging)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                            text=True, encoding="utf-8", errors="replace")
    out = []
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)
    reader.start()
    start = time.monotonic()
    try:
        while proc.poll() is None:
            try:
                proc.wait(0.1)
            except subprocess.TimeoutExpired:
                pass
            progress.update("verifying", min(0.9, (time.monotonic() - start) / 20.0))
            if time.monotonic() - start > 600:
                _kill(proc)
                raise SDFReconError(f"importing the installed {package} took over 10 minutes; "
                                    f"see the log {log.name}.")
    except Cancelled:
        _kill(proc)
        raise
    reader.join(5)
    log.write("# verify\n" + "".join(out))
    for line in out:
        if line.startswith("SDF_RECON_VERIFY "):
            info = json.loads(line.split(" ", 1)[1])
            if not str(info.get("file", "")).startswith(str(staging)):
                raise SDFReconError(f"pip installed no {package} (the file held another "
                                    "package?); nothing was changed.")
            return info
    last = next((x.strip() for x in reversed(out) if x.strip()), "no output")
    if "ModuleNotFoundError" in last and f"'{package}'" in last:
        raise SDFReconError(f"pip installed no {package} (the file held another package?); "
                            "nothing was changed.")
    raise SDFReconError(f"the installed {package} does not import in this Blender's Python "
                        f"({_short(last, 120)}); nothing was changed. The log has the details.")


def _swap_in(folder: Folder, staging: Path) -> None:
    """``staging`` becomes ``folder.site``; the old ``site`` is deleted (or, in use, at the
    next start)."""
    old = None
    if folder.site.exists():
        old = folder.base / f".old-{uuid.uuid4().hex[:8]}"
        try:
            os.replace(folder.site, old)
        except OSError:
            raise SDFReconError("the PyTorch installed before is in use (Windows locks its "
                                "files); Remove it, restart Blender, then install.") from None
    os.replace(staging, folder.site)
    (folder.base / "remove-pending").unlink(missing_ok=True)
    if old is not None:
        _rmtree(old)  # what remains is deleted by tidy() at the next start


#: pip's words for "the network is not there" (urllib3, requests, pip's own)
_OFFLINE = ("NewConnectionError", "Failed to establish a new connection",
            "Temporary failure in name resolution", "Name or service not known",
            "nodename nor servname", "Network is unreachable", "getaddrinfo failed",
            "ConnectTimeoutError", "Connection refused", "ProxyError", "No route to host",
            "Could not resolve host", "connection timed out", "ReadTimeoutError",
            "Max retries exceeded", "SSLError", "CERTIFICATE_VERIFY_FAILED")


def explain_failure(lines: list[str], requirements: list[str], index_url: str | None,
                    python: str | None = None, no_index: bool = False) -> str:
    """One line for a failed pip run, from its output."""
    text = "\n".join(lines)
    where = index_url or "the package index (PyPI, or your pip configuration's)"
    host = re.sub(r"^[a-z]+://([^/]+).*$", r"\1", index_url) if index_url else "pypi.org"
    want = " ".join(Path(r).name if os.sep in r or r.endswith(".whl") else r
                    for r in requirements)
    pyver = f"Python {sys.version_info[0]}.{sys.version_info[1]}"
    if "No space left on device" in text:
        return "the disk is full: pip could not unpack the wheels; free some space and try again."
    if "CERTIFICATE_VERIFY_FAILED" in text:
        return (f"{host}'s certificate is not trusted here (a proxy that inspects HTTPS?): give "
                "pip its certificate (PIP_CERT or pip's 'cert' setting), or install from a "
                "file.")
    match = re.search(r"ERROR: (\S+\.whl) is not a supported wheel on this platform", text)
    if match:
        return (f"{Path(match.group(1)).name} is not for this Blender ({pyver} on "
                f"{platform_id()}): download the wheel whose name has "
                f"cp{sys.version_info[0]}{sys.version_info[1]} and this platform.")
    no_match = re.search(r"No matching distribution found for (\S+)", text)
    if no_match:
        if any(word in text for word in _OFFLINE):
            return (f"could not reach {host}: no network, or a proxy/firewall blocks it "
                    f"(pip: {_first_offline(lines)}). Install from a file instead, or try "
                    "again online.")
        missing = no_match.group(1)
        if no_index:
            asked = missing in requirements
            what = (f"no wheel of {missing} for {pyver} on {platform_id()} is in the folder"
                    if asked else f"{missing} (which the wheel needs) is not in the wheel's "
                    "folder")
            return (f"{what}, and the index was not asked (online access is off): put the "
                    "wheels in one folder, or allow online access in Preferences > System > "
                    "Network.")
        return (f"{where} has no {missing} for {pyver} on {platform_id()}; choose another "
                "build or version, or install from a file.")
    if any(word in text for word in _OFFLINE):
        return (f"could not reach {host}: no network, or a proxy/firewall blocks it "
                f"(pip: {_first_offline(lines)}). Install from a file instead, or try again "
                "online.")
    errors = [line[7:].strip() for line in lines if line.startswith("ERROR: ")]
    reason = errors[0] if errors else (lines[-1].strip() if lines else "no output")
    return f"pip could not install {want}: {_short(reason, 160)} (see the log)."


def _check_reachable(index_url: str, timeout: float = 10.0) -> None:
    """Refuse at once, in one line, an index whose host does not answer (pip would retry for
    a minute and then say only that it found no version)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(index_url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return
    port = parts.port or (443 if parts.scheme == "https" else 80)
    try:
        socket.create_connection((parts.hostname, port), timeout=timeout).close()
    except OSError as exc:
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise SDFReconError(f"could not reach {parts.netloc}: {reason}. No network, or a proxy "
                            "or firewall blocks it; install from a file instead, or try again "
                            "online.") from None


def _first_offline(lines: list[str]) -> str:
    for line in lines:
        for word in _OFFLINE:
            if word in line:
                return _short(word, 60)
    return "no connection"


def wheel_tags(path: str | os.PathLike) -> tuple[str, str, str] | None:
    """(python tag, abi tag, platform tag) of a wheel's file name, or None if it is not one."""
    name = Path(path).name
    if not name.endswith(".whl"):
        return None
    parts = name[:-4].split("-")
    if not 5 <= len(parts) <= 6:
        return None
    return parts[-3], parts[-2], parts[-1]


def check_wheel_file(path: str | os.PathLike) -> None:
    """Refuse a file that is not a wheel, or a wheel for another Python or system, before pip
    runs (its own message is a page long)."""
    path = Path(path)
    if not path.is_file():
        raise SDFReconError(f"{path} is not a file; choose a downloaded .whl file.")
    tags = wheel_tags(path)
    if tags is None:
        raise SDFReconError(f"{path.name} is not a wheel (a .whl file such as "
                            f"torch-{TORCH_VERSION}-cp{sys.version_info[0]}"
                            f"{sys.version_info[1]}-….whl).")
    py, _abi, plat = tags
    mine = f"cp{sys.version_info[0]}{sys.version_info[1]}"
    pys = py.split(".")
    if not any(p in (mine, f"py{sys.version_info[0]}", "py3") for p in pys):
        raise SDFReconError(f"{path.name} is for {py.replace('cp', 'CPython ')}, but this "
                            f"Blender runs Python {sys.version_info[0]}.{sys.version_info[1]}: "
                            f"download the {mine} wheel.")
    system = platform_id().split("-")[0]
    want = {"linux": ("linux",), "windows": ("win",), "macos": ("macosx",)}.get(system, ())
    if plat != "any" and want and not any(plat.startswith(w) or ("manylinux" in plat and
                                                                 system == "linux")
                                          for w in want):
        raise SDFReconError(f"{path.name} is for another system ({plat}); this Blender runs on "
                            f"{platform_id()}.")
