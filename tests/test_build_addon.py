"""build_addon.py's PyTorch download: only the registry's own "no such wheel" is remembered
(as the zip's reason for carrying no torch); any other pip failure stops the build with pip's
words and leaves nothing behind that a later build would read as the registry's answer."""

from __future__ import annotations

import importlib.util
import subprocess

import pytest
from conftest import ROOT


@pytest.fixture
def build_addon():
    spec = importlib.util.spec_from_file_location("build_addon", ROOT / "build_addon.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pip(returncode, stderr):
    def download(args):
        return subprocess.CompletedProcess(args, returncode, "", stderr)
    return download


def test_a_pip_failure_that_is_not_the_registrys_answer_is_not_remembered(build_addon, tmp_path,
                                                                          monkeypatch):
    monkeypatch.setattr(build_addon, "_pip_download",
                        _pip(1, "ERROR: HTTPSConnection: Failed to establish a new connection"))
    with pytest.raises(SystemExit, match="could not ask the registry for PyTorch.*"
                                         "Failed to establish a new connection"):
        build_addon.download_torch("linux-x64", tmp_path)
    assert not list(tmp_path.rglob("no-cpu-wheel.txt"))


@pytest.mark.parametrize("answer", [
    "ERROR: No matching distribution found for torch==2.13.0",
    "ERROR: Could not find a version that satisfies the requirement torch==2.13.0",
    "ERROR: ResolutionImpossible: for help visit https://pip.pypa.io/",
])
def test_the_registrys_no_is_remembered_as_the_reason(build_addon, tmp_path, monkeypatch, answer):
    monkeypatch.setattr(build_addon, "_pip_download", _pip(1, answer))
    wheels, have, missing = build_addon.download_torch("macos-x64", tmp_path)
    assert wheels == [] and have == {}
    assert set(missing) == set(build_addon.PYTHONS)
    assert all("no PyTorch" in why and "Intel-Mac" in why for why in missing.values())
    assert len(list(tmp_path.rglob("no-cpu-wheel.txt"))) == len(build_addon.PYTHONS)


def test_a_build_killed_while_writing_the_reason_leaves_no_marker(build_addon, tmp_path,
                                                                   monkeypatch):
    """The "no wheel" marker is written whole or not at all: a write cut off halfway (the
    process killed, the disk full) must not leave a short marker that the next build would read
    as the registry's answer, and the next build must ask the registry again."""
    import os

    real_fsync = os.fsync

    def killed(fd):  # the text is in the file, the marker not yet in place
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(build_addon, "_pip_download",
                        _pip(1, "ERROR: No matching distribution found for torch==2.13.0"))
    monkeypatch.setattr(os, "fsync", killed)
    with pytest.raises(KeyboardInterrupt):
        build_addon.download_torch("macos-x64", tmp_path)
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()], "debris of the cut-off write"
    asked = []
    monkeypatch.setattr(build_addon, "_pip_download", lambda args: asked.append(args) or
                        subprocess.CompletedProcess(args, 1, "", "ERROR: No matching "
                                                    "distribution found for torch==2.13.0"))
    build_addon.download_torch("macos-x64", tmp_path)
    assert asked, "the next build did not ask the registry again"
