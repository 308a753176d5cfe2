"""The numbers the README and the docs show are the benches' (bench/docs.py): an included file
equals the file, a cited cell equals the cell of the record it names. A number edited by hand,
or a table left behind by a rerun, fails here."""

from __future__ import annotations

import json
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import docs as D  # noqa: E402


def test_every_included_file_and_cited_number_matches_its_source():
    problems = D.check()
    assert not problems, "\n".join(problems)


def test_the_readme_includes_the_figure_table():
    assert "<!-- include:docs/figures/comparison.md -->" in (ROOT / "README.md").read_text()


def test_an_edited_number_fails(tmp_path, monkeypatch):
    """The check on a deliberately edited copy: one digit of the README's table, one cited
    number, an include whose file is gone, a cite of a record that does not exist."""
    monkeypatch.setattr(D, "RESULTS", tmp_path)
    (tmp_path / "demo.json").write_text(json.dumps({"section": "demo", "tables": [
        {"headers": ["cloud", "Chamfer %"], "rows": [["bunny", "0.110"], ["sphere", "0.025"]]}]}))
    good = ('<!-- cite:demo "bunny" "Chamfer %" -->0.110<!-- /cite --> and\n'
            "<!-- include:docs/figures/comparison.md -->\n"
            + (ROOT / "docs/figures/comparison.md").read_text() + "<!-- /include -->\n")
    assert D.problems_in("x.md", good) == []
    edited = good.replace("-->0.110<", "-->0.111<")
    assert "quotes 0.111 for demo 'bunny' / 'Chamfer %', the record says 0.110" in \
        D.problems_in("x.md", edited)[0]
    table = (ROOT / "docs/figures/comparison.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| bunny-1000"))
    cells = row.split("|")
    cells[5] = " 9.999 "
    edited = good.replace(row, "|".join(cells))
    assert "differs from the file" in D.problems_in("x.md", edited)[0]
    gone = good.replace("docs/figures/comparison.md", "docs/figures/nothing.md")
    assert "does not exist" in D.problems_in("x.md", gone)[0]
    nocite = good.replace("cite:demo", "cite:nosuch")
    assert "has no record" in D.problems_in("x.md", nocite)[0]
    wrongrow = good.replace('"bunny"', '"torus"')
    assert "no row 'torus'" in D.problems_in("x.md", wrongrow)[0]
    # --write puts the record's number back
    assert "9.999" not in D.refreshed(edited) and D.problems_in("x.md", D.refreshed(edited)) == []


@pytest.mark.parametrize("job", D.JOBS, ids=lambda j: j.name)
def test_every_job_names_a_script_that_exists(job):
    script = job.command[0]
    if script == "-m":
        assert job.command[1] == "blender_sdf_recon"
    else:
        assert (ROOT / script).is_file(), script


def test_a_row_whose_first_cells_repeat_is_named_by_several(tmp_path, monkeypatch):
    monkeypatch.setattr(D, "RESULTS", tmp_path)
    (tmp_path / "n.json").write_text(json.dumps({"section": "n", "tables": [
        {"headers": ["cloud", "normals", "s"],
         "rows": [["bunny", "PCA", "0.01"], ["bunny", "Hermite", "3.14"]]}]}))
    text = '| x | <!-- cite:n "bunny :: Hermite" "s" -->3.14<!-- /cite --> |'
    assert D.problems_in("x.md", text) == []
    assert "says 3.14" in D.problems_in("x.md", text.replace("3.14<", "0.01<"))[0]
    # the first row of that cloud when only its first cell is given
    assert D.problems_in("x.md", '<!-- cite:n "bunny" "s" -->0.01<!-- /cite -->') == []


def test_changes_name_every_cell_that_moved():
    """--changes REV's before/after: cells keyed by row (as many first cells as tell the rows
    apart, the way a citation names them) and column; a new row's cells have '–' before."""
    old = {"tables": [{"headers": ["shape", "method", "s", "faces"], "rows": [
        ["bunny", "ours", "1.0", "10"], ["bunny", "open3d", "2.0", "12"]]}]}
    new = {"tables": [{"headers": ["shape", "method", "s", "faces"], "rows": [
        ["bunny", "ours", "1.5", "10"], ["bunny", "open3d", "2.0", "12"],
        ["torus", "ours", "0.5", "8"]]}]}
    assert D.changed_cells(old, new) == [("bunny :: ours", "s", "1.0", "1.5"),
                                         ("torus", "method", "–", "ours"),
                                         ("torus", "s", "–", "0.5"),
                                         ("torus", "faces", "–", "8")]
    assert D.changed_cells(new, new) == []
    text = "x\n\n| a | b |\n|---|:---:|\n| 1 | 2 |\n| 3 | 4 |\n\nafter\n"
    assert D.markdown_tables(text) == [{"headers": ["a", "b"], "rows": [["1", "2"], ["3", "4"]]}]


def test_the_status_table_says_which_records_the_code_now_made(tmp_path, monkeypatch):
    """docs/benchmarks.md's status table names, for each record, whether the code as it is made
    it: a record of other code reads 'stale', and a table that still calls it current (or the
    other way round) fails the check until bench/docs.py --write."""
    monkeypatch.setattr(D, "RESULTS", tmp_path)
    monkeypatch.setattr(D, "JOBS", [D.Job("tangent", ["bench/tangent.py"], ("tangent",))])
    record = {"section": "tangent", "measured": "2026-12-25",
              "command": ["python", "bench/tangent.py"], "tables": []}
    (tmp_path / "tangent.json").write_text(json.dumps(record | {"code": "0123456789abcdef"}))
    stale = D.status_block()
    assert "**stale**, the code is now" in stale and ": current" not in stale
    (tmp_path / "tangent.json").write_text(json.dumps(record | {"code": D.job_code(D.JOBS[0])}))
    current = D.status_block()
    assert current.endswith(": current |\n<!-- /status -->")
    doc = tmp_path / "b.md"  # absolute: ROOT / doc is doc
    doc.write_text("# x\n\n" + stale + "\n")
    assert any("status table" in p for p in D.check([str(doc)]))
    doc.write_text("# x\n\n" + current + "\n")
    assert D.check([str(doc)]) == []
