"""compare-spaces (core/eval/compare.py): the Table-1-style comparison of learned spaces and per-
shape methods on a tiny collection — both tables, the per-shape scores, reuse of trained models
and results, the figure, and clear errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from blender_sdf_recon import cli, core
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.eval import compare

torch = pytest.importorskip("torch")

TINY_DEEPSDF = ["--latent-dim", "8", "--hidden-dim", "48", "--num-layers", "3", "--skip-layer",
                "1", "--samples-per-shape", "512", "--shapes-per-batch", "3"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """4 sofas (3 train, 1 test) and a DeepSDF space of a few epochs on them."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("compare")
    coll_dir = root / "coll"
    assert cli.main(["collection", "generate", "--family", "sofa", "--count", "4", "--seed",
                     "5", "--test-fraction", "0.25", "--resolution", "48", "--out",
                     str(coll_dir), "--quiet"]) == 0
    space = root / "deepsdf.safetensors"
    assert cli.main(["space", "train", str(coll_dir), "--out", str(space), "--epochs", "20",
                     *TINY_DEEPSDF, "--threads", "1", "--quiet"]) == 0
    return root, coll_dir, space


def _run(tiny, out, *extra):
    root, coll_dir, space = tiny
    return cli.main(["compare-spaces", str(coll_dir), "--models", "deepsdf", "--space",
                     f"deepsdf={space}", "--noise", "0.005", "0.025", "--methods", "poisson",
                     "--points", "800", "--resolution", "48", "--iterations", "30",
                     "--samples", "3000", "--emd-samples", "200", "--no-figure", "--out",
                     str(out), "--quiet", *extra])


@pytest.mark.slow
def test_the_command_writes_both_tables_and_the_scores(tiny, capsys):
    out = tiny[0] / "report"
    assert _run(tiny, out) == 0
    printed = capsys.readouterr().out
    md = (out / "table.md").read_text()
    assert md in printed
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| method | σ | Chamfer-L2")
    body = lines[1:]
    assert [ln.split(" | ")[:2] for ln in body] == [
        ["| DeepSDF (space)", "0.005"], ["| Poisson", "0.005"],
        ["| DeepSDF (space)", "0.025"], ["| Poisson", "0.025"]]
    with (out / "table.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [(r["key"], r["failed"]) for r in table] == [
        ("deepsdf-space@0.005", "0"), ("poisson@0.005", "0"), ("deepsdf-space@0.025", "0"),
        ("poisson@0.025", "0")]
    with (out / "per_shape.csv").open() as fh:
        per_shape = list(csv.DictReader(fh))
    assert len(per_shape) == 4
    coll = collection.load(tiny[1])
    assert {r["shape"] for r in per_shape} == set(coll.test)
    for r in table:
        cd = float(r["chamfer_l2_mean"])
        # one test shape: the median is the mean; a surface about the sofa (the tiny space's
        # is a blob: 0.07)
        assert cd == float(r["chamfer_l2_median"]) and 0 < cd < 0.2
        assert 0 < float(r["emd_mean"]) < 0.5
        assert 0.5 < float(r["normal_consistency"]) <= 1
    # the table's numbers are the per-shape scores, in units of 1e-3 and 1e-2
    first = next(r for r in per_shape if r["row"] == "poisson@0.005")
    assert f"{1e3 * float(first['chamfer_l2']):.3f}" in body[1]
    # more noise, a worse Poisson surface
    pois = {r["key"]: float(r["chamfer_l2_mean"]) for r in table if r["id"] == "poisson"}
    assert pois["poisson@0.025"] > pois["poisson@0.005"]
    models = json.loads((out / "models.json").read_text())
    assert models["deepsdf"]["trained"] is False


def test_a_second_run_reuses_every_result(tiny, capsys, monkeypatch):
    out = tiny[0] / "report"
    if not (out / "results.json").is_file():
        assert _run(tiny, out) == 0
    before = json.loads((out / "results.json").read_text())

    def refuse(*args, **kwargs):
        raise AssertionError("recomputed a result that was stored")

    monkeypatch.setattr(compare, "reconstruct_space", refuse)
    monkeypatch.setattr(compare, "reconstruct_method", refuse)
    assert _run(tiny, out) == 0
    assert json.loads((out / "results.json").read_text()) == before
    capsys.readouterr()


def test_a_space_is_trained_once_and_then_reused(tiny, capsys):
    root, coll_dir, _ = tiny
    out = root / "trained"
    coll = collection.load(coll_dir)
    small = {"deepsdf": {"epochs": 3, "latent_dim": 8, "hidden_dim": 32, "num_layers": 2,
                         "skip_layer": 1, "samples_per_shape": 256}}
    report = compare.run(coll, ["deepsdf"], [0.005], [], out, points=500, resolution=32,
                         iterations=5, samples=1000, emd_samples=50, model_overrides=small)
    assert report.models["deepsdf"]["trained"] is True
    assert (out / "models" / "deepsdf-fast.safetensors").is_file()
    again = compare.run(coll, ["deepsdf"], [0.005], [], out, points=500, resolution=32,
                        iterations=5, samples=1000, emd_samples=50, model_overrides=small)
    assert again.models["deepsdf"]["trained"] is False
    # other settings: a new training
    other = {"deepsdf": dict(small["deepsdf"], epochs=4)}
    third = compare.run(coll, ["deepsdf"], [0.005], [], out, points=500, resolution=32,
                        iterations=5, samples=1000, emd_samples=50, model_overrides=other)
    assert third.models["deepsdf"]["trained"] is True


def test_models_with_a_noise_setting_train_once_per_noise_level():
    from dataclasses import dataclass

    from blender_sdf_recon.core import spaces

    @dataclass
    class WithNoise:
        noise: float = 0.005

    fake = spaces.SpaceModel("fake_noisy", "Fake", "", WithNoise, None, None, None, None)
    assert compare.trains_per_noise(fake)
    assert not compare.trains_per_noise(spaces.get("deepsdf"))
    rows = compare.plan(["deepsdf"], [0.005, 0.025], ["poisson", "sap"])
    assert [r.key for r in rows] == ["deepsdf-space@0.005", "poisson@0.005", "sap@0.005",
                                     "deepsdf-space@0.025", "poisson@0.025", "sap@0.025"]
    # a learned space and a per-shape method of the same id keep apart (results, meshes)
    both = compare.plan(["sap"], [0.005], ["sap"])
    assert len({r.key for r in both}) == 2
    assert len({compare.mesh_path(Path("r"), r, "s") for r in both}) == 2


def test_every_row_gets_the_same_cloud():
    assert compare.cloud_seed(0, 0.005) != compare.cloud_seed(1, 0.005)
    assert compare.cloud_seed(0, 0.005) != compare.cloud_seed(0, 0.025)
    mesh = core.Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
                     np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    a, _ = collection.input_cloud(mesh, 100, 0.01, compare.cloud_seed(2, 0.01))
    b, _ = collection.input_cloud(mesh, 100, 0.01, compare.cloud_seed(2, 0.01))
    clean, _ = collection.input_cloud(mesh, 100, 0.0, compare.cloud_seed(2, 0.01))
    assert np.array_equal(a, b)
    # the noise is Gaussian with 2 sigma in the unit-sphere frame (the documents' unit box)
    assert 0.015 < np.std(a - clean) < 0.025


@pytest.mark.parametrize("extra, message", [
    (["--space", "deepsdf"], "MODEL=FILE"),
    (["--space", "onet=x.safetensors"], "not in --models"),
    (["--noise", "0.5"], "outside 0 to 0.2"),
])
def test_mistakes_are_clear_errors(tiny, tmp_path, capsys, extra, message):
    root, coll_dir, space = tiny
    args = ["compare-spaces", str(coll_dir), "--models", "deepsdf", "--methods", "--no-figure",
            "--out", str(tmp_path / "r"), "--quiet"]
    if "--space" not in extra:
        args += ["--space", f"deepsdf={space}"]
    assert cli.main(args + extra) != 0
    assert message in capsys.readouterr().err


def test_the_figure_shows_every_row_beside_the_ground_truth(tiny, capsys):
    pytest.importorskip("bpy")
    import bpy
    from PIL import Image

    from blender_sdf_recon.blender import figure

    out = tiny[0] / "report"
    if not (out / "results.json").is_file():
        assert _run(tiny, out) == 0
    coll = collection.load(tiny[1])
    report = compare.run(coll, ["deepsdf"], [0.005, 0.025], ["poisson"], out, points=800,
                         resolution=48, iterations=30, samples=3000, emd_samples=200,
                         given={"deepsdf": str(tiny[2])})
    bpy.ops.wm.read_homefile(use_empty=True)
    pngs = figure.compare_figures(report, coll, 800, cell_size=120)
    assert [p.name for p in pngs] == ["figure-0.005.png", "figure-0.025.png"]
    with Image.open(pngs[0]) as im:
        # input, DeepSDF, Poisson, ground truth: four cells across, one test shape down
        assert im.width > 4 * 120 and im.height >= 120
    assert not [o for o in bpy.data.objects if o.name.startswith("fig_")]
