"""Every reader, fed thousands of mutated files: a valid result or the project's error, never
another exception, a hang or an unbounded allocation (tests/fuzz_readers.py does the work in
a process of its own, with a per-case time limit and a capped address space)."""

import json
import os
import subprocess
import sys

from conftest import ROOT

CASES = 6000


def test_mutated_files_read_or_are_refused(tmp_path):
    out = tmp_path / "fuzz"
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "fuzz_readers.py"), str(out),
                           "--cases", str(CASES), "--seed", "12", "--per-case", "5"],
                          capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    current = out / "current_case"
    hung = current.read_text() if current.exists() else ""
    assert proc.returncode == 0, f"stopped at {hung}: {proc.stderr[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    print(f"fuzz: {summary['cases']} cases {summary['by_kind']}: {summary['read']} read, "
          f"{summary['refused']} refused, {len(summary['failures'])} failures")
    assert summary["cases"] == CASES and set(summary["by_kind"]) >= {"points", "mesh"}
    assert summary["read"] > 0.02 * CASES  # the mutations leave enough files readable
    assert not summary["failures"], json.dumps(summary["failures"][:3], indent=1)
