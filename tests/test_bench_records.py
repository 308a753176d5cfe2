"""The benches' records: a resumed run is reused only when the code, every setting and the
input are the same (bench/run_all.py --resume had matched only the epochs), and a record holds
the tables as printed."""

from __future__ import annotations

import json
import sys

from conftest import ROOT, shared

sys.path.insert(0, str(ROOT / "bench"))
import common  # noqa: E402


def test_a_resumed_run_must_be_this_code_these_settings_this_input(tmp_path, monkeypatch):
    import run_all

    calls = []
    monkeypatch.setattr(run_all, "_neural_run", lambda *a: calls.append(a) or {"faces": 1})
    monkeypatch.setattr(run_all, "RESUME", True)
    cloud = shared("sphere.pts")
    for name in ("sphere_fast.ply", "sphere_fast.pt", "sphere_reference.ply",
                 "sphere_reference.pt"):
        (tmp_path / name).write_text("x")
    run_all.neural_run(cloud, "fast", tmp_path)
    run_all.neural_run(cloud, "fast", tmp_path)
    assert len(calls) == 1                      # the same run: reused
    record = tmp_path / "sphere_fast.json"
    row = json.loads(record.read_text())
    row["key"]["code"] = "0123456789abcdef"     # made by other code
    record.write_text(json.dumps(row))
    run_all.neural_run(cloud, "fast", tmp_path)
    assert len(calls) == 2
    run_all.neural_run(cloud, "reference", tmp_path, epochs=100)
    run_all.neural_run(cloud, "reference", tmp_path, epochs=50)   # another setting
    assert len(calls) == 4
    del row["key"]                              # a record from before keys: rerun
    record.write_text(json.dumps(row))
    run_all.neural_run(cloud, "fast", tmp_path)
    assert len(calls) == 5


def test_the_code_hash_follows_the_code_a_bench_depends_on(tmp_path, monkeypatch):
    (tmp_path / "blender_sdf_recon" / "core").mkdir(parents=True)
    bench = tmp_path / "bench"
    bench.mkdir()
    source = tmp_path / "blender_sdf_recon" / "core" / "a.py"
    source.write_text("X = 1\n")
    (bench / "common.py").write_text("C = 1\n")
    (bench / "helper.py").write_text("H = 1\n")
    (bench / "one.py").write_text("import json\nfrom helper import H\nfrom common import C\n")
    (bench / "other.py").write_text("O = 1\n")
    monkeypatch.setattr(common, "ROOT", tmp_path)
    before = common.code_hash(bench / "one.py")
    (bench / "other.py").write_text("O = 2\n")       # another bench: no change
    assert common.code_hash(bench / "one.py") == before
    for path, text in ((bench / "helper.py", "H = 2\n"), (bench / "common.py", "C = 2\n"),
                       (source, "X = 2\n"), (bench / "one.py", "from helper import H\n")):
        path.write_text(text)                          # what it imports, the package, itself
        after = common.code_hash(bench / "one.py")
        assert after != before, path
        before = after


def test_a_record_keeps_the_tables_cell_by_cell(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS", tmp_path)
    md = ("Some text.\n\n| cloud | Chamfer % | faces |\n|---|---|---|\n| bunny | 0.110 | 1,024 |\n"
          "| sphere | 0.025 | 96 |\n\nMore text.\n\n| a | b |\n|:---|---:|\n| x | 1 |\n")
    path = common.write_record("demo", md, data={"seed": 3})
    record = json.loads(path.read_text())
    assert record["tables"] == [
        {"headers": ["cloud", "Chamfer %", "faces"],
         "rows": [["bunny", "0.110", "1,024"], ["sphere", "0.025", "96"]]},
        {"headers": ["a", "b"], "rows": [["x", "1"]]}]
    assert record["data"] == {"seed": 3} and record["code"] == common.CODE_AT_START
    assert record["section"] == "demo" and "cores" in record["machine"]


def test_the_benches_collection_gets_a_validation_split_and_keeps_its_test_split(tmp_path):
    from blender_sdf_recon.core.data import collection

    old = collection.generate("table", 10, 0, tmp_path / "table", resolution=24)
    assert old.val == []
    coll = common.bench_collection(tmp_path / "table", family="table", count=10, resolution=24)
    assert coll.test == old.test and len(coll.val) == 1 and len(coll.train) == 7
    again = common.bench_collection(tmp_path / "table", family="table", count=10,
                                    resolution=24)
    assert again.val == coll.val   # reused, not made again
