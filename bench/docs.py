"""The one command behind the published numbers: check them, refresh them, or regenerate them.

    .venv/bin/python bench/docs.py              # check: every quoted number and included table
                                                # matches what the benches wrote; which records
                                                # are stale (other code) or missing
    .venv/bin/python bench/docs.py --write      # copy the records' numbers into the docs
    .venv/bin/python bench/docs.py --run cheap  # rerun the jobs whose record is missing or was
                                                # made by other code or settings, then --write
    .venv/bin/python bench/docs.py --run all    # the same for every job (many hours on 2 cores)
    .venv/bin/python bench/docs.py --run repair tangent --force   # these, even if current
    .venv/bin/python bench/docs.py --changes HEAD~3   # every record cell that changed since

Each bench writes its section of docs/benchmarks.md and a record, ``bench/results/<section>.json``
(the tables cell by cell, the machine, the day, the command and the hash of the code: see
``common.write_record``). The README and the other docs never type a number a bench measured;
they either include a generated file::

    <!-- include:docs/figures/comparison.md -->
    ...the file's text, kept equal by --write...
    <!-- /include -->

or cite one cell of a record's table, by its row's first cell and its column's header::

    <!-- cite:repair "thin_figure (1,000)" "Neural repaired %" -->0.103<!-- /cite -->

``tests/test_citations.py`` runs the check, so a number edited by hand, or a table left behind by
a rerun, fails the tests. A job's record is reused only when its code hash and its command (all
its settings) are the current ones; ``--run`` redoes the others.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from dataclasses import dataclass

from common import RESULTS, ROOT, code_hash, file_hash

from blender_sdf_recon.core.io import safeio

#: the files whose numbers are checked
DOCS = ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))]

INCLUDE = re.compile(r"<!-- include:(\S+) -->\n(.*?)<!-- /include -->", re.S)
CITE = re.compile(r'<!-- cite:(\S+) "([^"]*)" "([^"]*)" -->(.*?)<!-- /cite -->')


@dataclass
class Job:
    """One command that writes some records (sections) or files; ``minutes`` on the 2-core
    machine, roughly, to choose what ``--run cheap`` does."""

    name: str
    command: list[str]
    records: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    minutes: float = 1.0

    def argv(self) -> list[str]:
        return [sys.executable, *self.command]


PY = ["-m", "blender_sdf_recon"]
JOBS = [
    Job("figure", [*PY, "figure", "--out", "docs/figures/comparison.png"],
        files=("docs/figures/comparison.md", "docs/figures/comparison.csv",
               "docs/figures/comparison.png"), minutes=2),
    Job("figure-all", [*PY, "figure", "--methods", "tangent", "poisson", "neural", "--out",
                       "docs/figures/comparison_all.png"],
        files=("docs/figures/comparison_all.md", "docs/figures/comparison_all.csv",
               "docs/figures/comparison_all.png"), minutes=3),
    Job("demo", [*PY, "demo", "--out", "docs/figures/demo"],
        files=("docs/figures/demo/comparison.md", "docs/figures/demo/comparison.csv",
               "docs/figures/demo/comparison.png"), minutes=3),
    Job("tangent", ["bench/tangent.py"], ("tangent",), minutes=1),
    Job("repair", ["bench/repair_bench.py"], ("repair",), minutes=10),
    Job("normals", ["bench/normals_bench.py"], ("normals",), minutes=10),
    Job("io", ["bench/io_bench.py"], ("io",), minutes=10),
    Job("threads", ["bench/threads_bench.py"], ("threads",), minutes=15),
    Job("cancel", ["bench/cancel_bench.py"], ("cancel",), minutes=10),
    Job("safety", ["bench/safety_bench.py"], ("safety",), minutes=15),
    Job("fast_ablation", ["bench/fast_ablation.py"], ("fast_ablation",), minutes=40),
    Job("occupancy", ["bench/occupancy_bench.py", "--doc"], ("occupancy",), minutes=30),
    Job("sap", ["bench/sap_bench.py", "--doc"], ("sap",), minutes=30),
    Job("sweep", ["bench/sweep_bench.py", "--doc", "sweep"], ("sweep",), minutes=30),
    # the speed claim on three shapes of different genus and detail, each over three clouds
    Job("dense", ["bench/dense_bench.py", "--points", "1000000", "--depths", "10", "--seeds",
                  "0", "1", "2", "--doc", "dense"], ("dense",), minutes=12),
    *[Job(f"dense-{shape}", ["bench/dense_bench.py", "--points", "1000000", "--depths", "10",
                             "--seeds", "0", "1", "2", "--shape", shape, "--doc",
                             f"dense-{shape}"], (f"dense-{shape}",), minutes=12)
      for shape in ("torus", "thin_figure")],
    # how the quality and the cost move with the grid, per shape: one cloud each, every
    # resolution from half of Open3D's depth 10 to 1.5 times it beside the automatic one (the
    # evidence for, or against, a rule that stops refining where quality stops improving)
    *[Job(f"resolution-{shape}", ["bench/dense_bench.py", "--points", "1000000",
                                  *(["--shape", shape] if shape != "bunny" else []),
                                  "--skip-open3d", "--no-floor", "--rows", "defaults=",
                                  *(f"r{r}=--resolution {r}" for r in (512, 768, 1024, 1536)),
                                  "--doc", f"resolution-{shape}"], (f"resolution-{shape}",),
          minutes=9) for shape in ("bunny", "torus", "thin_figure")],
    Job("dense10m", ["bench/dense_bench.py", "--points", "10000000", "--seed", "2", "--depths",
                     "11", "--no-floor", "--doc", "dense10m"], ("dense10m",), minutes=40),
    Job("run_all", ["bench/run_all.py"], ("fast_vs_reference", "neural_reference",
                                          "generalisation", "speed", "poisson"), minutes=70),
    Job("spaces", ["bench/space_bench.py"], ("spaces",), minutes=60),
    Job("imnet-ablation", ["bench/imnet_ablation.py"], ("imnet-ablation",), minutes=40),
    # the chairs' check of the two recipes that differ by the inside weight (IM-NET's option)
    Job("imnet-ablation-chair", ["bench/imnet_ablation.py", "--collection", "out/bench/imnet/chair",
                                 "--out", "out/bench/imnet/ablation-chair.json", "--section",
                                 "imnet-ablation-chair", "--only", "1", "4"],
        ("imnet-ablation-chair",), minutes=15),
    Job("imnet", ["bench/imnet_bench.py"], ("imnet",), minutes=90),
    Job("compare", ["bench/compare_bench.py", "--doc"], ("compare",), minutes=90),
    Job("torch-bundle", ["bench/torch_bundle_bench.py"], ("torch-bundle",), minutes=30),
    Job("lidar", ["bench/lidar_bench.py", "--points", "10000000"], ("lidar",), minutes=5),
    Job("colour", ["bench/colour_bench.py", "--doc", "colour"], ("colour",), minutes=15),
    Job("batch", ["bench/batch_bench.py", "--doc", "batch"], ("batch",), minutes=10),
    Job("pose", ["bench/pose_bench.py", "--doc", "pose"], ("pose",), minutes=40),
]
CHEAP_MINUTES = 10


# ---- the records


def load_record(section: str) -> dict | None:
    path = RESULTS / f"{section}.json"
    return json.loads(path.read_text()) if path.exists() else None


def cell(record: dict, row: str, column: str) -> str:
    """The cell of the first table of ``record`` with a row whose first cell is ``row`` (or,
    where the first cells repeat, whose first cells are ``row``'s parts: "bunny-1000 :: + Hermite
    refinement (default)"; not "|", which would split a table cell the citation stands in) and
    a column headed ``column``."""
    key = [part.strip() for part in row.split(" :: ")]
    for table in record["tables"]:
        if column in table["headers"]:
            at = table["headers"].index(column)
            for cells in table["rows"]:
                if cells[:len(key)] == key:
                    return cells[at]
    raise KeyError(f"no row '{row}' with a column '{column}' in {record['section']}.json")


def job_code(job: Job) -> str:
    """The hash of the code ``job`` depends on (``common.code_hash`` of its script)."""
    script = job.command[0]
    return code_hash(ROOT / script if script.endswith(".py") else None)


def status(job: Job) -> str:
    """'current', 'stale: …' or 'missing' for a job's records; a command that writes files has
    a record of its own (its name) with the files' hashes, which must still match."""
    current = job_code(job)
    found = [load_record(s) for s in job.records or (job.name,)]
    if any(r is None for r in found):
        return "missing"
    for r in found:
        if r.get("code") != current:
            return f"stale: code {r.get('code')} (now {current})"
        if r.get("command", [None])[1:] != job.command:
            return "stale: command " + " ".join(r.get("command", [])[1:])
        for name, digest in r.get("files", {}).items():
            if not (ROOT / name).exists() or file_hash(ROOT / name) != digest:
                return f"stale: {name} changed since the run"
    return "current"


def _env() -> dict:
    """The jobs' environment: the package importable, and a Blender profile of their own (the
    figures import bpy), so nothing is read from or left in the user's."""
    import os
    import tempfile

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    profile = tempfile.mkdtemp(prefix="sdf_docs_profile_")
    for key in ("BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS"):
        env.setdefault(key, profile)
    return env


def record_files(job: Job, code: str) -> None:
    """bench/results/<job>.json for a command that writes files (a figure and its tables)."""
    from common import machine

    record = {"section": job.name, "measured": time.strftime("%Y-%m-%d"), "machine": machine(),
              "command": ["python", *job.command], "code": code,
              "files": {name: file_hash(ROOT / name) for name in job.files}}
    RESULTS.mkdir(parents=True, exist_ok=True)
    safeio.write_json(RESULTS / f"{job.name}.json", record)


def changed_cells(old: dict, new: dict) -> list[tuple[str, str, str, str]]:
    """(row, column, before, after) for every cell of ``new``'s tables whose value differs
    from the cell of ``old`` with the same row (its first cells, as ``cell`` matches them) and
    column; a row or column ``old`` lacks has '–' before it. Rows are keyed by as many first
    cells as needed to tell them apart, the way a citation names them."""
    def keyed(record):
        out = {}
        for t, table in enumerate(record.get("tables", [])):
            rows = table["rows"]
            for cells in rows:
                width = 1
                while width < len(cells) and sum(r[:width] == cells[:width] for r in rows) > 1:
                    width += 1
                for at, header in enumerate(table["headers"][width:], start=width):
                    out[(t, " :: ".join(cells[:width]), header)] = cells[at]
        return out

    before, after = keyed(old), keyed(new)
    return [(row, column, before.get((t, row, column), "–"), value)
            for (t, row, column), value in after.items()
            if before.get((t, row, column)) != value]


def markdown_tables(text: str) -> list[dict]:
    """The pipe tables of a markdown text, as a record's ``tables``."""
    tables, lines = [], text.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.startswith("|") and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[i + 1].strip()):
            split = lambda row: [c.strip() for c in row.strip().strip("|").split("|")]  # noqa: E731
            rows = []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                rows.append(split(row))
            tables.append({"headers": split(line), "rows": rows})
    return tables


def _at(rev: str, name: str) -> str | None:
    shown = subprocess.run(["git", "show", f"{rev}:{name}"], cwd=ROOT, capture_output=True,
                           text=True)
    return shown.stdout if shown.returncode == 0 else None


def changes(rev: str) -> str:
    """Markdown: every record cell that differs from the record committed at ``rev`` (the
    before/after a closing note owes its readers), a record new since ``rev`` named as such.
    A command that writes files (a figure) is compared by the tables of its .md files."""
    lines = []
    for path in sorted(RESULTS.glob("*.json")):
        new = json.loads(path.read_text())
        if "section" not in new:  # a bench's own raw data beside its record
            continue
        committed = _at(rev, path.relative_to(ROOT).as_posix())
        if committed is None:
            lines.append(f"- **{path.stem}**: new record ({new.get('measured')})")
            continue
        old = json.loads(committed)
        for name in new.get("files", {}):
            if name.endswith(".md") and (ROOT / name).exists():
                new.setdefault("tables", []).extend(markdown_tables((ROOT / name).read_text()))
                old.setdefault("tables", []).extend(markdown_tables(_at(rev, name) or ""))
        diff = changed_cells(old, new)
        if diff:
            lines.append(f"- **{path.stem}** ({len(diff)} cells): " + "; ".join(
                f"{row} / {column}: {a} → {b}" for row, column, a, b in diff))
    return "\n".join(lines) or "no record changed"


# ---- the docs


def problems_in(path: str, text: str) -> list[str]:
    """Includes and citations of one doc that differ from their source."""
    found = []
    for match in INCLUDE.finditer(text):
        src = ROOT / match.group(1)
        line = text.count("\n", 0, match.start()) + 1
        if not src.exists():
            found.append(f"{path}:{line}: includes {match.group(1)}, which does not exist")
        elif match.group(2).strip() != src.read_text().strip():
            found.append(f"{path}:{line}: the text included from {match.group(1)} differs from "
                         "the file (bench/docs.py --write copies it)")
    for match in CITE.finditer(text):
        section, row, column, quoted = match.groups()
        line = text.count("\n", 0, match.start()) + 1
        record = load_record(section)
        if record is None:
            found.append(f"{path}:{line}: cites {section}, which has no record "
                         f"(bench/results/{section}.json)")
            continue
        try:
            value = cell(record, row, column)
        except KeyError as err:
            found.append(f"{path}:{line}: {err.args[0]}")
            continue
        if quoted != value:
            found.append(f"{path}:{line}: quotes {quoted} for {section} '{row}' / '{column}', "
                         f"the record says {value}")
    return found


def refreshed(text: str) -> str:
    def include(match):
        src = ROOT / match.group(1)
        if not src.exists():
            return match.group(0)
        return f"<!-- include:{match.group(1)} -->\n{src.read_text().strip()}\n<!-- /include -->"

    def cite(match):
        section, row, column, quoted = match.groups()
        record = load_record(section)
        try:
            value = cell(record, row, column) if record else quoted
        except KeyError:
            value = quoted
        return f'<!-- cite:{section} "{row}" "{column}" -->{value}<!-- /cite -->'

    return CITE.sub(cite, INCLUDE.sub(include, text))


STATUS = re.compile(r"<!-- status -->\n.*?<!-- /status -->", re.S)


def status_block() -> str:
    """What docs/benchmarks.md says about its own sections: for each job, when and by which
    code its record was made, or that it has none (a section written before records existed,
    by code older than the validation splits and the code hashes: its numbers stand as
    measured then, and ``--run`` redoes it)."""
    rows = ["| job | command | record: made, by code, and whether that is the code now |",
            "|---|---|---|"]
    for job in JOBS:
        names = job.records or (job.name,)
        found = [load_record(n) for n in names]
        if all(r is not None for r in found):
            when = ", ".join(sorted({f"{r.get('measured')} (code {r.get('code')})"
                                     for r in found}))
            state = status(job)
            code = re.fullmatch(r"stale: code \S+ \(now (\S+)\)", state)
            when += (": current" if state == "current" else
                     f": **stale**, the code is now {code.group(1)}" if code else
                     f": **stale**, {state.removeprefix('stale: ')}")
        else:
            when = "none: written before records existed, not regenerated since"
        rows.append(f"| {job.name} | `{' '.join(job.command)}` | {when} |")
    return "<!-- status -->\n" + "\n".join(rows) + "\n<!-- /status -->"


def check(docs=DOCS) -> list[str]:
    found, table = [], None
    for doc in docs:
        text = (ROOT / doc).read_text()
        found += problems_in(doc, text)
        match = STATUS.search(text)
        if match:
            table = status_block() if table is None else table  # hashes every job's code
            if match.group(0) != table:
                found.append(f"{doc}: the status table does not say what the records and the "
                             "code say now (which records are current): bench/docs.py --write")
    return found


def write(docs=DOCS) -> list[str]:
    changed = []
    for doc in docs:
        path = ROOT / doc
        text = path.read_text()
        new = refreshed(text)
        if STATUS.search(new):
            new = STATUS.sub(lambda _: status_block(), new)
        if new != text:
            safeio.write_text(path, new)
            changed.append(doc)
    return changed


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help="copy the records into the docs")
    parser.add_argument("--run", nargs="+", metavar="JOB",
                        help="rerun these jobs ('cheap': those of at most "
                             f"{CHEAP_MINUTES} minutes; 'all'), then --write")
    parser.add_argument("--force", action="store_true", help="rerun even current records")
    parser.add_argument("--changes", metavar="REV",
                        help="print every record cell that differs from git revision REV's")
    ns = parser.parse_args(argv)
    if ns.changes:
        print(changes(ns.changes))
        return 0
    current = code_hash()  # the package's alone; each job adds its own scripts
    if ns.run:
        names = {j.name for j in JOBS}
        unknown = set(ns.run) - names - {"cheap", "all"}
        if unknown:
            parser.error(f"unknown job(s) {', '.join(sorted(unknown))}; jobs: "
                         f"{', '.join(sorted(names))}")
        chosen = [j for j in JOBS if "all" in ns.run or j.name in ns.run
                  or ("cheap" in ns.run and j.minutes <= CHEAP_MINUTES)]
        for job in chosen:
            state = status(job)
            if state == "current" and not ns.force:
                print(f"{job.name}: current, reused")
                continue
            print(f"{job.name}: {state}: running {' '.join(job.command)}", flush=True)
            code_before = job_code(job)
            subprocess.run(job.argv(), cwd=ROOT, check=True, env=_env())
            if not job.records:
                record_files(job, code_before)
        ns.write = True
    if ns.write:
        for doc in write():
            print(f"updated {doc}")
    print(f"package code {current}")
    for job in JOBS:
        print(f"  {job.name:15s} {status(job)}")
    found = check()
    for line in found:
        print(line, file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
