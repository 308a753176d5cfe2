"""Build the installable Blender extension zip(s) into dist/.

    python build_addon.py                      # Linux x86_64 (default)
    python build_addon.py --platform all       # one zip per platform
    python build_addon.py --platform windows-x64 macos-arm64
    python build_addon.py --with-torch         # the zip that also carries PyTorch (CPU)

Blender ships numpy but not scipy or scikit-image, so each zip bundles those wheels and their
dependencies (never numpy: a bundled numpy would shadow Blender's own) for one platform and for
every Python the supported Blenders run (3.11: Blender 4.2 to 5.0; 3.13: 5.1 on, and Linux
distributions' own builds such as Debian's 4.3). They are listed in the zip's
blender_manifest.toml, as the extension format requires, and Blender installs only the wheels
that match its platform and Python. Wheels are downloaded with pip into
build/wheels/<platform>/<python tag>/ once and reused.

``--with-torch`` builds, per platform, the zip that also bundles PyTorch's CPU wheels and their
dependencies for each of those Pythons where the registry has a CPU wheel (Linux: PyTorch's
own CPU index, as PyPI's Linux torch is a CUDA build; Windows and macOS arm64: PyPI). A pair
without one is named in the build's output and in the zip's ``bundled_torch.json``, which the
add-on's preferences read to say so; a platform with none gets no such zip. Every zip carries a
pip wheel in ``vendor/`` (not installed by Blender) for the preferences' PyTorch installer.

Every zip also bundles the readers of scanner formats (:data:`FORMATS`: laspy and lazrs for
LAS/LAZ, pye57 for E57) wherever the registry has their wheels; the ones it lacks are named in
the build's output and in ``bundled_formats.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGE = ROOT / "blender_sdf_recon"

#: pinned so every build bundles the same code. scipy 1.15 is the newest that imports with the
#: numpy 1.24 of Blender 4.2/4.3 (1.16+ needs numpy.exceptions from numpy 1.25).
BUNDLED = ["scipy==1.15.3", "scikit-image==0.26.0", "networkx==3.6.1", "pillow==13.0.0",
           "imageio==2.38.2", "tifffile==2026.3.3", "packaging==26.4", "lazy_loader==0.6"]

#: the readers of scanner formats (LAS/LAZ: laspy + lazrs; E57: pye57 + pyquaternion), each
#: bundled where the registry has a wheel for the platform and Python: a missing one is named
#: in the build's output and in the zip's ``bundled_formats.json`` (the reader then says which
#: format cannot be read there and why), never a build failure
FORMATS = {"laspy": ["laspy==2.7.0"], "lazrs": ["lazrs==0.8.2"],
           "pye57": ["pye57==0.4.19", "pyquaternion==0.9.9"]}

#: Python versions of the supported Blenders -> their wheel ABI tag
PYTHONS = {"3.11": "cp311", "3.13": "cp313"}

#: Blender platform id -> pip --platform tags (pip does not fall back between manylinux tags)
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64",
                  "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_12_0_arm64"],
    "macos-x64": ["macosx_12_0_x86_64"],
}
#: pip --platform tags for torch and its dependencies where they differ from PLATFORMS: torch's
#: macOS wheels need macOS 14 (Blender's own minimum is older; the README says so)
TORCH_PLATFORMS = {"macos-arm64": ["macosx_14_0_arm64"], "macos-x64": ["macosx_14_0_x86_64"]}
#: the pip the preferences' installer runs (from its wheel: Debian's Blender has no pip)
PIP = "pip==26.3.1"
#: where each platform's CPU build of torch is (None: PyPI, whose wheels there are CPU builds)
TORCH_CPU_INDEX = {"linux-x64": "https://download.pytorch.org/whl/cpu"}
#: marker environments of the target platforms, to evaluate a wheel's Requires-Dist
MARKER_ENV = {
    "linux-x64": {"platform_system": "Linux", "sys_platform": "linux", "os_name": "posix",
                  "platform_machine": "x86_64"},
    "windows-x64": {"platform_system": "Windows", "sys_platform": "win32", "os_name": "nt",
                    "platform_machine": "AMD64"},
    "macos-arm64": {"platform_system": "Darwin", "sys_platform": "darwin", "os_name": "posix",
                    "platform_machine": "arm64"},
    "macos-x64": {"platform_system": "Darwin", "sys_platform": "darwin", "os_name": "posix",
                  "platform_machine": "x86_64"},
}
#: requirement names that make a torch wheel a CUDA build
CUDA_PACKAGES = ("nvidia-", "cuda-", "triton")
EXCLUDE_DIRS = {"__pycache__"}
EXCLUDE_SUFFIXES = {".pyc", ".pyo", ".blend1"}


def _write_marker(path: Path, text: str) -> None:
    """Writes a cache marker (a "no wheel" verdict, the dependency list) whole or not at all, so
    a build killed mid-write leaves no short marker that the next build would read as the
    registry's answer: the package's own atomic writer."""
    from blender_sdf_recon.core.io import safeio

    safeio.write_text(path, text)


def download_wheels(platform: str, cache: Path) -> list[Path]:
    """The bundled wheels for ``platform``, for every Python in :data:`PYTHONS` (pure-Python
    wheels once)."""
    by_name: dict[str, Path] = {}
    for python, abi in PYTHONS.items():
        for wheel in _download(platform, python, abi, cache / platform / abi):
            by_name.setdefault(wheel.name, wheel)
    return sorted(by_name.values(), key=lambda w: w.name)


def download_formats(platform: str, cache: Path) -> tuple[list[Path], dict]:
    """The scanner-format readers' wheels for ``platform`` (:data:`FORMATS`), for every Python:
    (wheels, {package: {python: why there is none}})."""
    by_name: dict[str, Path] = {}
    missing: dict = {}
    for python, abi in PYTHONS.items():
        for package, pins in FORMATS.items():
            target = cache / platform / abi / "formats" / package
            target.mkdir(parents=True, exist_ok=True)
            none = target / "no-wheel.txt"
            have = sorted(target.glob("*.whl"))
            if len(have) < len(pins) and not none.exists():
                proc = _pip_download(["--no-deps", *_target_args(platform, python, abi, False),
                                      "--dest", str(target), *pins])
                have = sorted(target.glob("*.whl"))
                if proc.returncode != 0 or len(have) < len(pins):
                    _write_marker(none, f"the registry has no {pins[0]} wheel for Python {python} "
                                        f"on {platform}")
            if none.exists():
                missing.setdefault(package, {})[python] = none.read_text()
                continue
            for wheel in have:
                by_name.setdefault(wheel.name, wheel)
    return sorted(by_name.values(), key=lambda w: w.name), missing


def _download(platform: str, python: str, abi: str, target: Path) -> list[Path]:
    target.mkdir(parents=True, exist_ok=True)
    have = sorted(target.glob("*.whl"))
    if len(have) >= len(BUNDLED):
        return have
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
           "--python-version", python, "--implementation", "cp", "--abi", abi,
           "--dest", str(target), "--quiet", "--disable-pip-version-check"]
    for tag in PLATFORMS[platform]:
        cmd += ["--platform", tag]
    cmd += BUNDLED
    print(f"[build] downloading wheels for {platform}, Python {python}", flush=True)
    subprocess.run(cmd, check=True)
    wheels = sorted(target.glob("*.whl"))
    if any(w.name.startswith("numpy-") for w in wheels):
        raise SystemExit("refusing to bundle numpy (Blender ships its own)")
    if len(wheels) < len(BUNDLED):
        raise SystemExit(f"expected {len(BUNDLED)} wheels for {platform} (Python {python}), "
                         f"got {[w.name for w in wheels]}")
    return wheels


def torch_version() -> str:
    """The torch release the add-on is tested with: one home, core/runtime/install.py."""
    text = (PACKAGE / "core" / "runtime" / "install.py").read_text()
    return re.search(r'^TORCH_VERSION = "([^"]+)"', text, flags=re.M).group(1)


def _pip_download(args: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--quiet",
           "--disable-pip-version-check", *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def _no_match(proc: subprocess.CompletedProcess) -> bool:
    """Whether pip failed because the index has no such wheel (its answer), not for another
    reason (no network, a crash) that must not be remembered as one."""
    text = (proc.stderr or "") + (proc.stdout or "")
    return any(answer in text for answer in ("No matching distribution found",
                                             "Could not find a version", "ResolutionImpossible"))


def _target_args(platform: str, python: str, abi: str, torch: bool = True) -> list[str]:
    args = ["--python-version", python, "--implementation", "cp", "--abi", abi]
    for tag in (TORCH_PLATFORMS.get(platform, PLATFORMS[platform]) if torch
                else PLATFORMS[platform]):
        args += ["--platform", tag]
    return args


def wheel_requirements(wheel: Path, platform: str, python: str) -> list[str]:
    """The wheel's Requires-Dist that apply on ``platform`` under ``python`` (no extras)."""
    from packaging.markers import Marker
    from packaging.requirements import Requirement

    with zipfile.ZipFile(wheel) as zf:
        meta = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        text = zf.read(meta).decode("utf-8", "replace")
    env = {"python_version": python, "python_full_version": f"{python}.0",
           "implementation_name": "cpython", "platform_python_implementation": "CPython",
           "extra": "", **MARKER_ENV[platform]}
    wanted = []
    for line in text.splitlines():
        if not line.startswith("Requires-Dist:"):
            continue
        req = Requirement(line.split(":", 1)[1].strip())
        if req.marker is None or Marker(str(req.marker)).evaluate(env):
            wanted.append(str(req).split(";")[0].strip())
    return wanted


def download_torch(platform: str, cache: Path) -> tuple[list[Path], dict, dict]:
    """PyTorch's CPU wheels and their dependencies for ``platform``: (wheels, {python: torch
    wheel name}, {python: why there is none})."""
    version = torch_version()
    wheels: dict[str, Path] = {}
    have: dict[str, str] = {}
    missing: dict[str, str] = {}
    for python, abi in PYTHONS.items():
        target = cache / platform / f"torch-{version}-{abi}"
        target.mkdir(parents=True, exist_ok=True)
        rejected = target / "no-cpu-wheel.txt"
        if rejected.exists():
            missing[python] = rejected.read_text().strip()
            continue
        torch_wheels = sorted(target.glob("torch-*.whl"))
        if not torch_wheels:
            args = _target_args(platform, python, abi) + ["--no-deps", "--dest", str(target)]
            if platform in TORCH_CPU_INDEX:
                args += ["--extra-index-url", TORCH_CPU_INDEX[platform]]
            print(f"[build] looking for PyTorch {version} (CPU) for {platform}, Python {python}",
                  flush=True)
            proc = _pip_download(args + [f"torch=={version}"])
            torch_wheels = sorted(target.glob("torch-*.whl"))
            if proc.returncode != 0 and not _no_match(proc):
                # not the registry's answer (offline, a proxy, a crash): say what pip said and
                # remember nothing, so the next build asks again
                raise SystemExit(f"could not ask the registry for PyTorch {version} for "
                                 f"{platform}, Python {python}: pip exited {proc.returncode}: "
                                 f"{(proc.stderr or proc.stdout).strip()[-800:]}")
            if proc.returncode != 0 or not torch_wheels:
                reason = (f"the registry has no PyTorch {version} wheel for Python {python} on "
                          f"{platform}")
                if platform == "macos-x64":
                    reason += " (PyTorch has published no Intel-Mac builds since 2.2)"
                missing[python] = reason
                _write_marker(rejected, reason + "\n")
                continue
        torch_wheel = torch_wheels[-1]
        requirements = wheel_requirements(torch_wheel, platform, python)
        cuda = [r for r in requirements if r.lower().startswith(CUDA_PACKAGES)]
        if cuda:
            names = ", ".join(sorted({re.split(r"[<>=!~\[ ]", r)[0] for r in cuda}))
            reason = (f"the registry has only PyTorch's CUDA build for Python {python} on "
                      f"{platform} ({torch_wheel.name} needs {names}: several GB), no CPU wheel")
            missing[python] = reason
            _write_marker(rejected, reason + "\n")
            torch_wheel.unlink()  # hundreds of MB that no zip will carry
            continue
        deps_done = target / "deps.done"
        if not deps_done.exists():
            proc = _pip_download(_target_args(platform, python, abi)
                                 + ["--dest", str(target), *requirements])
            if proc.returncode != 0:
                raise SystemExit(f"could not download PyTorch's dependencies for {platform}, "
                                 f"Python {python}: {proc.stderr.strip()[-800:]}")
            _write_marker(deps_done, "\n".join(requirements) + "\n")
        if any(w.name.startswith("numpy-") for w in target.glob("*.whl")):
            raise SystemExit("refusing to bundle numpy (Blender ships its own)")
        have[python] = torch_wheel.name
        for wheel in sorted(target.glob("*.whl")):
            wheels.setdefault(wheel.name, wheel)
    return sorted(wheels.values(), key=lambda w: w.name), have, missing


def download_pip(cache: Path) -> Path:
    target = cache / "pip"
    target.mkdir(parents=True, exist_ok=True)
    found = sorted(target.glob("pip-*.whl"))
    if not found:
        proc = _pip_download(["--no-deps", "--dest", str(target), PIP])
        if proc.returncode != 0:
            raise SystemExit(f"could not download {PIP}: {proc.stderr.strip()[-800:]}")
        found = sorted(target.glob("pip-*.whl"))
    return found[-1]


def manifest_with(text: str, platform: str, wheels: list[Path]) -> str:
    """The source manifest with this zip's ``platforms`` and ``wheels`` added before its first
    table (the source has neither: Blender refuses an empty ``platforms`` list)."""
    if re.search(r"^(platforms|wheels)\s*=", text, flags=re.M):
        raise SystemExit("blender_manifest.toml must not set 'platforms' or 'wheels': the build "
                         "adds them for each zip")
    wheel_list = ",\n".join(f'  "./wheels/{w.name}"' for w in wheels)
    added = f'platforms = ["{platform}"]\nwheels = [\n{wheel_list},\n]\n\n'
    table = re.search(r"^\[", text, flags=re.M)
    at = table.start() if table else len(text)
    return text[:at] + added + text[at:]


def package_files() -> list[Path]:
    files = []
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if path.is_dir() or any(part in EXCLUDE_DIRS or part.startswith(".") for part in
                                rel.parts):
            continue
        if path.suffix in EXCLUDE_SUFFIXES or rel.name == "blender_manifest.toml":
            continue
        files.append(path)
    return files


def version() -> str:
    text = (PACKAGE / "blender_manifest.toml").read_text()
    return re.search(r'^version = "([^"]+)"', text, flags=re.M).group(1)


def build(platform: str, out_dir: Path, cache: Path, with_torch: bool = False) -> Path | None:
    """One platform's zip; with ``with_torch`` the one that also carries PyTorch (None, and
    the reason printed, where the registry has no CPU wheel for any supported Python)."""
    wheels = download_wheels(platform, cache)
    format_wheels, formats_missing = download_formats(platform, cache)
    for package, pythons in formats_missing.items():
        for python, reason in pythons.items():
            print(f"[build] {platform}, Python {python}: {package} not bundled: {reason}",
                  flush=True)
    wheels = sorted(wheels + format_wheels, key=lambda w: w.name)
    pip_wheel = download_pip(cache)
    torch_note = None
    suffix = ""
    if with_torch:
        torch_wheels, have, missing = download_torch(platform, cache)
        for python, reason in missing.items():
            print(f"[build] {platform}, Python {python}: no PyTorch bundled: {reason}",
                  flush=True)
        if not have:
            print(f"[build] {platform}: no zip with PyTorch (no CPU wheel for any supported "
                  "Python)", flush=True)
            return None
        names = {w.name for w in wheels}
        wheels = sorted(wheels + [w for w in torch_wheels if w.name not in names],
                        key=lambda w: w.name)
        torch_note = {"version": torch_version(), "pythons": sorted(have),
                      "wheels": have, "missing": missing}
        suffix = "-torch"
    manifest = manifest_with((PACKAGE / "blender_manifest.toml").read_text(), platform, wheels)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / (f"blender_sdf_recon-{version()}-{platform.replace('-', '_')}"
                        f"{suffix}.zip")
    tmp = target.with_name(f".{target.name}.{os.getpid()}.part")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            # the extension layout: manifest and package files at the zip root
            zf.writestr("blender_manifest.toml", manifest)
            for path in package_files():
                zf.write(path, path.relative_to(PACKAGE).as_posix())
            if torch_note is not None:
                zf.writestr("bundled_torch.json", json.dumps(torch_note, indent=1))
            zf.writestr("bundled_formats.json", json.dumps(
                {"packages": sorted(FORMATS), "missing": formats_missing}, indent=1))
            for wheel in wheels:  # wheels are zips already: store them
                zf.write(wheel, f"wheels/{wheel.name}", compress_type=zipfile.ZIP_STORED)
            # not in the manifest: Blender must not install pip; the installer runs it
            zf.write(pip_wheel, f"vendor/{pip_wheel.name}", compress_type=zipfile.ZIP_STORED)
        tmp.replace(target)
    finally:
        tmp.unlink(missing_ok=True)
    size = target.stat().st_size / 1e6
    shown = target.relative_to(ROOT) if target.is_relative_to(ROOT) else target
    carried = ""
    if torch_note is not None:
        carried = (f"; PyTorch {torch_note['version']} for Python "
                   f"{', '.join(torch_note['pythons'])}")
    print(f"[build] {shown} ({size:.1f} MB, {len(wheels)} wheels{carried})", flush=True)
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--platform", nargs="+", default=["linux-x64"],
                        choices=list(PLATFORMS) + ["all"],
                        help="Blender platform(s) to build for (default: linux-x64)")
    parser.add_argument("--out", default=str(ROOT / "dist"), help="output folder")
    parser.add_argument("--wheel-cache", default=str(ROOT / "build" / "wheels"),
                        help="where downloaded wheels are kept between builds")
    parser.add_argument("--clean", action="store_true", help="download the wheels again")
    parser.add_argument("--with-torch", action="store_true",
                        help="build the zip that also bundles PyTorch's CPU wheels (where the "
                             "registry has them for the platform and Python)")
    args = parser.parse_args(argv)
    platforms = list(PLATFORMS) if "all" in args.platform else args.platform
    cache = Path(args.wheel_cache)
    if args.clean and cache.exists():
        shutil.rmtree(cache)
    built = [build(platform, Path(args.out), cache, with_torch=args.with_torch)
             for platform in platforms]
    return 0 if any(z is not None for z in built) else 1


if __name__ == "__main__":
    raise SystemExit(main())
