"""The extension zips with and without PyTorch: what each carries, how big it is, and how long
Blender takes to install it (docs/benchmarks.md, "PyTorch in Blender").

    .venv/bin/python bench/torch_bundle_bench.py [--no-doc] [--platform all] [--no-installer]

1. Builds every platform's zip twice (``build_addon.py`` and ``--with-torch``): size, wheels,
   and which Pythons carry torch (the zip's bundled_torch.json; why not, where not).
2. Installs the Linux zips into every Blender this machine has: the bpy modules of
   scripts/blender_matrix.txt and scripts/blender_bare.txt (Python 3.11 and 3.13) and Debian's
   Blender 4.3 in the real-window chroot (Python 3.13), each with a fresh profile, timing
   ``extensions.package_install_files``; then, in a fresh session, whether torch imports and
   from where.
3. Unless --no-installer: Preferences' *Install PyTorch* in Debian's Blender 4.3 (headless, the
   chroot's own torch hidden, blocking as a script runs it): PyPI's build for Python 3.13 (the
   CUDA build; PyTorch's CPU index is not reachable from here), seconds and size on disk.

Prints the tables, writes them into docs/benchmarks.md and bench/results/torch_bundle.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
import zipfile
from pathlib import Path

from common import ROOT, table, update_doc

from blender_sdf_recon.core.io import safeio

INSTALL = textwrap.dedent("""
    import os, sys, time, json
    root = sys.argv[-2]
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        os.environ[key] = os.path.join(root, sub)
    sys.path = [p for p in sys.path if p not in ("", ".")]
    import bpy, addon_utils
    t = time.perf_counter()
    bpy.ops.extensions.package_install_files(filepath=sys.argv[-1], repo="user_default",
                                             enable_on_install=True)
    seconds = time.perf_counter() - t
    ok = addon_utils.check("bl_ext.user_default.blender_sdf_recon")
    bpy.ops.wm.save_userpref()
    print("RESULT " + json.dumps({"seconds": seconds, "enabled": list(ok)}))
""")

CHECK = textwrap.dedent("""
    import os, sys, json
    root = sys.argv[-1]
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        os.environ[key] = os.path.join(root, sub)
    sys.path = [p for p in sys.path if p not in ("", ".")]
    import bpy, addon_utils, importlib
    addon_utils.enable("bl_ext.user_default.blender_sdf_recon", default_set=True)
    ts = importlib.import_module("bl_ext.user_default.blender_sdf_recon.blender.torchsetup")
    st = ts.status()
    print("RESULT " + json.dumps({"torch": st.info.version if st.available else None,
                                  "source": st.info.source if st.info else None,
                                  "python": sys.version.split()[0]}))
""")

INSTALLER = textwrap.dedent("""
    import os, sys, json, time
    root = sys.argv[-1]
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        os.environ[key] = os.path.join(root, sub)
    import bpy, addon_utils, importlib
    addon_utils.enable("bl_ext.user_default.blender_sdf_recon", default_set=True)
    pkg = "bl_ext.user_default.blender_sdf_recon"
    ts = importlib.import_module(pkg + ".blender.torchsetup")
    Progress = importlib.import_module(pkg + ".core.progress").Progress
    bpy.context.preferences.system.use_online_access = True
    task = ts.install_task(build_id="cuda")
    t = time.perf_counter()
    task.run_blocking(Progress())
    st = ts.status()
    print("RESULT " + json.dumps({"seconds": time.perf_counter() - t, "summary": task.summary,
                                  "available": st.available,
                                  "source": st.info.source if st.info else None}))
""")


def result(proc) -> dict:
    line = next((x for x in reversed(proc.stdout.splitlines()) if x.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"failed: {proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return json.loads(line[len("RESULT "):])


def build(platforms: list[str], out: Path) -> list[dict]:
    rows = []
    for with_torch in (False, True):
        cmd = [sys.executable, str(ROOT / "build_addon.py"), "--out", str(out), "--platform",
               *platforms]
        if with_torch:
            cmd.append("--with-torch")
        proc = subprocess.run(cmd, capture_output=True, text=True)
        print(proc.stdout, end="")
        if proc.returncode != 0:
            raise SystemExit(proc.stderr[-3000:])
    for path in sorted(out.glob("*.zip")):
        with zipfile.ZipFile(path) as zf:
            wheels = [n for n in zf.namelist() if n.startswith("wheels/")]
            note = json.loads(zf.read("bundled_torch.json")) if "bundled_torch.json" in \
                zf.namelist() else None
        rows.append({"zip": path.name, "mb": round(path.stat().st_size / 1e6, 1),
                     "wheels": len(wheels),
                     "torch_pythons": note["pythons"] if note else [],
                     "missing": note["missing"] if note else {}, "path": str(path)})
    return rows


def blenders() -> list[tuple[str, str, list[str]]]:
    """(label, how, command prefix) of every Blender here that can run a script."""
    found = []
    for listing, kind in (("blender_matrix.txt", "bpy module"), ("blender_bare.txt",
                                                                  "bare bpy module")):
        path = ROOT / ".venv" / listing
        if path.exists():
            for line in path.read_text().splitlines():
                if line.strip():
                    version, python = line.split(maxsplit=1)
                    found.append((f"{version} ({kind})", "venv", [python]))
    found.insert(0, ("5.0.1 (bpy module, main venv)", "venv", [str(ROOT / ".venv" / "bin" /
                                                                  "python")]))
    real = ROOT / ".venv" / "real_blender.txt"
    if real.exists():
        root = real.read_text().strip()
        found.append(("4.3.2 (Debian, real Blender, headless)", "chroot", [root]))
    return found


def run_in(how: str, prefix: list[str], code: str, args: list[str], hide_torch=False):
    if how == "venv":
        with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False, dir="/tmp") as fh:
            fh.write(code)
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        return subprocess.run([*prefix, fh.name, *args], capture_output=True, text=True,
                              timeout=3600, cwd="/tmp", env=env)
    root = prefix[0]
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False, dir="/tmp") as fh:
        fh.write(code)
    env = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/tmp", "LANG": "C.UTF-8"}
    # a real Blender reads its user folders when it starts, not when the script sets them
    profile = args[0]
    for key, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions")):
        env[key] = os.path.join(profile, sub)
    if Path("/etc/ssl/certs/ca-certificates.crt").exists():
        shutil.copy("/etc/ssl/certs/ca-certificates.crt", "/tmp/sdf_bench_ca.crt")
        env["PIP_CERT"] = "/tmp/sdf_bench_ca.crt"
    cmd = ["chroot", root, "blender", "-b", "--factory-startup", "--python", fh.name, "--",
           *args]
    if hide_torch:
        empty = tempfile.mkdtemp(dir="/tmp")
        hidden = Path(root) / "usr" / "lib" / "python3" / "dist-packages" / "torch"
        cmd = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
               'mount --bind "$0" "$1" && shift && exec "$@"', empty, str(hidden), *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=3600, env=env)


def render(record: dict) -> str:
    """The docs section from a run's record (bench/results/torch_bundle.json)."""
    zips, installs, installer = record["zips"], record["installs"], record["installer"]
    zip_table = table(["zip", "MB", "wheels", "PyTorch for Python", "where none"],
                      [[r["zip"], f"{r['mb']:.1f}", r["wheels"],
                        ", ".join(r["torch_pythons"]) or "–",
                        "; ".join(f"{k}: {v}" for k, v in r["missing"].items()) or "–"]
                       for r in zips])
    install_table = table(["Blender", "Python", "zip", "install s", "torch in a new session"],
                          [[r["blender"], r["python"], r["zip"], f"{r['seconds']:.1f}",
                            f"{r['torch']} ({SOURCES.get(r['source'], r['source'])})"
                            if r["torch"] else "none"] for r in installs])
    text = ("Zips (`build_addon.py [--with-torch] --platform all`; macOS x64 gets no -torch "
            "zip: the registry has no torch 2.13 for Intel Macs):\n\n" + zip_table)
    text += ("\n\nInstalled with `bpy.ops.extensions.package_install_files` into a fresh "
             "profile of each Blender here, then a new session (Debian's own torch hidden) "
             "asked where torch comes from (*the venv's own*: the bpy module's venv has "
             "torch installed):\n\n" + install_table)
    if installer:
        text += ("\n\nPreferences > Install PyTorch in Debian's Blender 4.3 (Python 3.13, its "
                 "own torch hidden; the CUDA build from PyPI, the only one the registry has "
                 f"for Linux and 3.13): {installer['seconds']:.0f} s, "
                 f"{installer['profile_gb']:.1f} GB in the profile; "
                 f"\"{installer['summary']}\"")
    return text


SOURCES = {"bundled": "the zip's", "python": "the venv's own", "addon folder": "installed"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--platform", nargs="+", default=["all"])
    parser.add_argument("--no-doc", action="store_true")
    parser.add_argument("--no-installer", action="store_true")
    parser.add_argument("--render", action="store_true",
                        help="only rewrite the docs section from bench/results/torch_bundle.json")
    args = parser.parse_args(argv)
    if args.render:
        record = json.loads((ROOT / "bench" / "results" / "torch_bundle.json").read_text())
        update_doc("torch-bundle", render(record))
        return 0
    out = Path(tempfile.mkdtemp(prefix="sdf_zips_", dir="/tmp"))
    zips = build(args.platform, out)
    installs = []
    for label, how, prefix in blenders():
        for row in zips:
            if "linux" not in row["zip"]:
                continue
            profile = tempfile.mkdtemp(prefix="sdf_bench_profile_", dir="/tmp")
            done = result(run_in(how, prefix, INSTALL, [profile, row["path"]]))
            check = result(run_in(how, prefix, CHECK, [profile], hide_torch=True))
            installs.append({"blender": label, "zip": row["zip"],
                             "seconds": round(done["seconds"], 1), "python": check["python"],
                             "torch": check["torch"], "source": check["source"]})
            print(installs[-1], flush=True)
            shutil.rmtree(profile, ignore_errors=True)
    installer = None
    chroot = next(((how, p) for label, how, p in blenders() if how == "chroot"), None)
    if chroot and not args.no_installer:
        small = next(r for r in zips if r["zip"].endswith("linux_x64.zip"))
        profile = tempfile.mkdtemp(prefix="sdf_bench_profile_", dir="/tmp")
        result(run_in(*chroot, INSTALL, [profile, small["path"]]))
        installer = result(run_in(*chroot, INSTALLER, [profile], hide_torch=True))
        size = sum(f.stat().st_size for f in Path(profile).rglob("*") if f.is_file()) / 1e9
        installer["profile_gb"] = round(size, 2)
        print(installer, flush=True)
        shutil.rmtree(profile, ignore_errors=True)

    record = {"zips": [{k: v for k, v in r.items() if k != "path"} for r in zips],
              "installs": installs, "installer": installer, "when": time.strftime("%Y-%m-%d")}
    results = ROOT / "bench" / "results"
    results.mkdir(parents=True, exist_ok=True)
    safeio.write_json(results / "torch_bundle.json", record)  # whole, or the old one
    text = render(record)
    print(text)
    if not args.no_doc:
        update_doc("torch-bundle", text)
    shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
