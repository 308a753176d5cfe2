"""Every reader, fed thousands of mutated files (space files with lying headers among them): a
valid result or the project's error, never another exception, a hang or an unbounded
allocation; and every writer, run concurrently and killed or stopped at random moments: the
output is always one whole file, never a mixture (tests/core/io/fuzz_readers.py does the work in a
process of its own, with a per-case time limit and a capped address space)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

#: the full tier's counts (pytest --full, CI); the fast tier runs a tenth of them
CASES = 6000
WRITER_ROUNDS = 300


@pytest.fixture
def share(request):
    """1 in the full tier, 10 in the fast one: the counts are divided by it."""
    full = request.config.getoption("--full") or os.environ.get("SDF_RECON_FULL") == "1"
    return 1 if full else 10


def test_mutated_files_read_or_are_refused(tmp_path, share):
    cases = CASES // share
    out = tmp_path / "fuzz"
    proc = subprocess.run([sys.executable, str(Path(__file__).with_name("fuzz_readers.py")),
                           str(out),
                           "--cases", str(cases), "--seed", "12", "--per-case", "5"],
                          capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    current = out / "current_case"
    hung = current.read_text() if current.exists() else ""
    assert proc.returncode == 0, f"stopped at {hung}: {proc.stderr[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    print(f"fuzz: {summary['cases']} cases {summary['by_kind']}: {summary['read']} read, "
          f"{summary['refused']} refused, {len(summary['failures'])} failures")
    assert summary["cases"] == cases and set(summary["by_kind"]) >= {"points", "mesh"}
    if "model" in summary["by_kind"]:  # torch is here: decoders and space files too
        assert summary["by_kind"]["space"] > 0.05 * cases
    assert summary["read"] > 0.02 * cases  # the mutations leave enough files readable
    assert not summary["failures"], json.dumps(summary["failures"][:3], indent=1)


def test_concurrent_and_killed_writers_leave_one_whole_output(tmp_path, share):
    rounds = WRITER_ROUNDS // share
    out = tmp_path / "writers"
    proc = subprocess.run([sys.executable, str(Path(__file__).with_name("fuzz_readers.py")),
                           str(out),
                           "--writers", str(rounds), "--seed", "3"],
                          capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    print(f"writers: {summary['rounds']} rounds ({summary['collection_rounds']} of a collection"
          f"), {summary['writers']} writers, {summary['killed']} killed, {summary['stopped']} "
          f"stopped, {summary['completed']} completed, {len(summary['failures'])} failures")
    assert summary["rounds"] == rounds
    assert summary["killed"] > 0.1 * summary["writers"] and summary["stopped"] > 0.2 * \
        summary["writers"] and summary["completed"] > 0.3 * summary["writers"]
    assert not summary["failures"], json.dumps(summary["failures"][:3], indent=1)
