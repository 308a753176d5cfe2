"""Methods are plug-ins: a toy method registered here (nothing else edited) is a valid setting,
runs through reconstruct, has its CLI options and its panel settings, and its memory estimate
and requirements are honoured."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from blender_sdf_recon import cli, core
from blender_sdf_recon.core import methods
from blender_sdf_recon.core import settings as S
from blender_sdf_recon.core.spec import spec


@dataclass
class ToySettings:
    toy_radius: float = spec(0.5, "Radius of the toy's sphere, as a fraction of the points' "
                             "mean distance from their centre", min=0.01, max=10.0,
                             label="Toy Radius")
    toy_detail: int = spec(3, "An advanced toy setting", min=1, max=9, advanced=True,
                           label="Toy Detail")


def _prepare(job):
    centre = job.points.mean(axis=0)
    radius = job.settings.toy.toy_radius * np.linalg.norm(job.points - centre, axis=1).mean()
    job.progress.update("evaluating grid", 0.0)

    def field(q):
        return (np.linalg.norm(np.asarray(q) - centre, axis=1) - radius).astype(np.float32), None

    return methods.Prepared(field=field, stats={"toy_radius_used": float(radius)},
                            timings={"toy": 0.0})


def _toy(**changes):
    values = dict(id="toy", label="Toy", description="A sphere around the points (a test)",
                  settings=ToySettings, prepare=_prepare, needs_normals=False,
                  phases={"cleaning": 0.1, "normals": 0.1, "evaluating grid": 0.7,
                          "meshing": 0.1})
    values.update(changes)
    return methods.Method(**values)


@pytest.fixture
def toy():
    method = methods.register(_toy())
    yield method
    methods.unregister("toy")
    assert "toy" not in S.GROUPS


def test_registering_refuses_clashing_ids_and_options():
    with pytest.raises(ValueError, match="reserved"):
        methods.register(_toy(id="seed"))
    with pytest.raises(ValueError, match="reserved"):
        methods.register(_toy(id="space_file"))

    @dataclass
    class Clashing:
        epochs: int = spec(3, "Clashes with the neural method's --epochs", min=1)

    with pytest.raises(ValueError, match="--epochs"):
        methods.register(_toy(settings=Clashing))
    assert "toy" not in methods.REGISTRY
    for method in list(methods.REGISTRY.values()):  # the built-ins pass the same check
        methods._check_options(method)


def test_options_of_another_method_are_refused(tmp_path, capsys, sphere_cloud):
    points, normals = sphere_cloud
    src = tmp_path / "s.pts"
    core.write_points(src, points, normals)
    assert cli.main(["reconstruct", str(src), "--method", "tangent", "--epochs", "5",
                     "--out", str(tmp_path / "o.ply")]) == 1
    assert "--epochs apply to --method neural only" in capsys.readouterr().err


def test_builtin_methods_come_from_the_registry():
    builtin = ["tangent", "neural", "occupancy", "poisson", "sap", "prior"]
    assert list(methods.REGISTRY) == builtin
    assert [m[0] for m in S.METHODS] == list(methods.REGISTRY)
    assert set(S.GROUPS) == set(builtin)
    assert methods.get("neural").requires == ("torch",)
    with pytest.raises(core.SDFReconError, match="unknown method 'nope'"):
        methods.get("nope")


def test_a_registered_method_is_a_valid_setting_with_its_own_group(toy):
    s = S.ReconstructionSettings(method="toy")
    assert s.toy.toy_radius == 0.5
    S.validate(s)
    s.toy.toy_radius = float("nan")
    with pytest.raises(core.SDFReconError, match="toy.toy_radius"):
        S.validate(s)
    again = S.ReconstructionSettings.from_dict(S.ReconstructionSettings(method="toy").to_dict())
    assert again.method == "toy" and again.toy.toy_radius == 0.5


def test_reconstruct_runs_a_registered_method_without_normals(toy, sphere_cloud):
    points, _ = sphere_cloud
    settings = S.ReconstructionSettings(method="toy", resolution=32)
    settings.toy.toy_radius = 0.5
    result = core.reconstruct(points, None, settings)
    r = np.linalg.norm(result.mesh.vertices - points.mean(axis=0), axis=1)
    assert abs(r.mean() - 0.5) < 0.02
    assert result.stats["toy_radius_used"] == pytest.approx(0.5, rel=1e-2)
    assert result.mesh.info["method"] == "toy"


def test_the_cli_has_the_methods_options(toy, tmp_path, capsys, sphere_cloud):
    points, normals = sphere_cloud
    src = tmp_path / "s.xyz"
    core.write_points(src, points, None)
    with pytest.raises(SystemExit):
        cli.main(["reconstruct", "--help"])
    text = capsys.readouterr().out
    assert "--toy-radius" in text and "toy method options" in text
    out = tmp_path / "s.ply"
    assert cli.main(["reconstruct", str(src), "--method", "toy", "--toy-radius", "0.25",
                     "--resolution", "32", "--out", str(out), "--quiet"]) == 0
    mesh = core.read_mesh(out)
    assert abs(np.linalg.norm(mesh.vertices, axis=1).mean() - 0.25) < 0.02
    assert cli.main(["reconstruct", str(src), "--method", "toy", "--toy-radius", "nan",
                     "--out", str(out)]) == 1
    assert "toy.toy_radius" in capsys.readouterr().err


def test_the_memory_guard_asks_the_method(sphere_cloud):
    methods.register(_toy(memory=lambda n, grid_bytes, s: {"toy tables": 10 << 40}))
    try:
        points, normals = sphere_cloud
        with pytest.raises(core.ResourceError, match="toy tables"):
            core.reconstruct(points, normals, S.ReconstructionSettings(method="toy"))
    finally:
        methods.unregister("toy")


def test_a_missing_requirement_is_named(sphere_cloud):
    methods.register(_toy(requires=("no_such_module_for_sdf_recon",)))
    try:
        points, normals = sphere_cloud
        with pytest.raises(core.SDFReconError, match="no_such_module_for_sdf_recon"):
            core.reconstruct(points, normals, S.ReconstructionSettings(method="toy"))
    finally:
        methods.unregister("toy")


@pytest.mark.blender
def test_the_panel_shows_a_registered_methods_settings(addon):
    """Registered before the add-on is (re-)enabled, the toy gets its PropertyGroup, its
    fields in the main and advanced panels, and the operator's poll sees its requirement."""
    from test_ui_draw import draw

    import blender_sdf_recon
    from blender_sdf_recon.ui import panels

    bpy = addon
    blender_sdf_recon.unregister()
    methods.register(_toy(requires=("no_such_module_for_sdf_recon",)))
    try:
        blender_sdf_recon.register()
        bpy.ops.wm.read_homefile(app_template="", use_empty=True)
        st = bpy.context.scene.sdf_recon
        st.method = "toy"
        assert st.toy.toy_radius == pytest.approx(0.5)
        log = draw(panels.SDF_RECON_PT_main, bpy.context)
        assert ("prop", "toy_radius") in log and ("prop", "toy_detail") not in log
        assert ("prop", "toy_detail") in draw(panels.SDF_RECON_PT_advanced, bpy.context)
        assert any(k == "label" and "Needs no_such_module_for_sdf_recon (not installed)" in t
                   for k, t in log), log
        assert not bpy.ops.sdf_recon.reconstruct.poll()
        from blender_sdf_recon.ui import properties

        st.toy.toy_radius = 0.3
        assert properties.settings_from_props(st).toy.toy_radius == pytest.approx(0.3)
    finally:
        blender_sdf_recon.unregister()
        methods.unregister("toy")
        blender_sdf_recon.register()
    assert not hasattr(bpy.context.scene.sdf_recon, "toy")


def test_a_method_says_its_own_no_surface_advice():
    """A learned field that never reaches its level gets the method's explanation, not the
    extraction's "check the normals" (a prior whose model uses no normals, issue 35)."""
    p = np.random.default_rng(0).normal(size=(500, 3))

    def never(job):
        return methods.Prepared(field=lambda q: (np.ones(len(q), np.float32), None))

    plain = methods.register(_toy(prepare=never))
    try:
        with pytest.raises(core.NoSurfaceError, match="normals' orientation"):
            core.reconstruct(p, p, core.ReconstructionSettings(method="toy", resolution=16))
    finally:
        methods.unregister("toy")
    assert plain.no_surface is None
    methods.register(_toy(prepare=never, no_surface="the toy field stays above its level."))
    try:
        with pytest.raises(core.NoSurfaceError) as err:
            core.reconstruct(p, p, core.ReconstructionSettings(method="toy", resolution=16))
        assert str(err.value) == "no surface found: the toy field stays above its level."
    finally:
        methods.unregister("toy")
    prior = methods.get("prior").no_surface
    assert "whatever their normals" in prior and "--frame space" in prior
