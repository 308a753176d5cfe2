"""Build the installable Blender extension zip(s) into dist/.

    python build_addon.py                      # Linux x86_64 (default)
    python build_addon.py --platform all       # one zip per platform
    python build_addon.py --platform windows-x64 macos-arm64

Blender ships numpy but not scipy or scikit-image, so each zip bundles those wheels and their
dependencies (never numpy: a bundled numpy would shadow Blender's own) for one platform and for
every Python the supported Blenders run (3.11: Blender 4.2 to 5.0; 3.13: 5.1 on, and Linux
distributions' own builds such as Debian's 4.3). They are listed in the zip's
blender_manifest.toml, as the extension format requires, and Blender installs only the wheels
that match its platform and Python. Wheels are downloaded with pip into
build/wheels/<platform>/<python tag>/ once and reused.
"""

from __future__ import annotations

import argparse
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
EXCLUDE_DIRS = {"__pycache__"}
EXCLUDE_SUFFIXES = {".pyc", ".pyo", ".blend1"}


def download_wheels(platform: str, cache: Path) -> list[Path]:
    """The bundled wheels for ``platform``, for every Python in :data:`PYTHONS` (pure-Python
    wheels once)."""
    by_name: dict[str, Path] = {}
    for python, abi in PYTHONS.items():
        for wheel in _download(platform, python, abi, cache / platform / abi):
            by_name.setdefault(wheel.name, wheel)
    return sorted(by_name.values(), key=lambda w: w.name)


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


def build(platform: str, out_dir: Path, cache: Path) -> Path:
    wheels = download_wheels(platform, cache)
    manifest = manifest_with((PACKAGE / "blender_manifest.toml").read_text(), platform, wheels)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"blender_sdf_recon-{version()}-{platform.replace('-', '_')}.zip"
    tmp = target.with_suffix(".zip.part")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        # the extension layout: manifest and package files at the zip root
        zf.writestr("blender_manifest.toml", manifest)
        for path in package_files():
            zf.write(path, path.relative_to(PACKAGE).as_posix())
        for wheel in wheels:  # wheels are zips already: store them
            zf.write(wheel, f"wheels/{wheel.name}", compress_type=zipfile.ZIP_STORED)
    tmp.replace(target)
    size = target.stat().st_size / 1e6
    print(f"[build] {target.relative_to(ROOT) if target.is_relative_to(ROOT) else target} "
          f"({size:.1f} MB, {len(wheels)} wheels)")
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
    args = parser.parse_args(argv)
    platforms = list(PLATFORMS) if "all" in args.platform else args.platform
    cache = Path(args.wheel_cache)
    if args.clean and cache.exists():
        shutil.rmtree(cache)
    for platform in platforms:
        build(platform, Path(args.out), cache)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
