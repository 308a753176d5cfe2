"""Panels draw without errors and only name properties that exist (a recording layout stands
in for Blender's, which needs a window)."""

from types import SimpleNamespace

import pytest

from blender_sdf_recon.core import methods

pytestmark = pytest.mark.blender


class RecordingLayout:
    """Records what a panel draws: ("prop", name), ("operator", idname), ("label", text),
    ("progress", factor); and in ``texts`` every string shown, with how much room it gets:
    ("split", label) in a split row's label column, ("half", text) on one of two buttons in a
    row, ("full", text) on a line of its own."""

    def __init__(self, log, texts=None, split=False, in_row=False):
        self.log = log
        self.texts = texts if texts is not None else []
        self.use_property_split = split
        self.use_property_decorate = False
        self.enabled = True
        self.active = True
        self.ui_units_x = 0
        self._in_row = in_row

    def prop(self, data, name, **kw):
        assert hasattr(data, name), f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))
        text = kw.get("text")
        if text is None:
            text = data.bl_rna.properties[name].name
        if text:
            self.texts.append(("split" if self.use_property_split else "full", text))

    def operator(self, idname, **kw):
        category, op = idname.split(".")
        ops = getattr(__import__("bpy").ops, category)
        assert hasattr(ops, op), idname
        self.log.append(("operator", idname))
        text = kw.get("text")
        if text is None:
            text = getattr(ops, op).get_rna_type().name
        self.texts.append(("half" if self._in_row else "full", text))
        return SimpleNamespace()

    def label(self, **kw):
        self.log.append(("label", kw.get("text", "")))
        self.texts.append(("full", kw.get("text", "")))

    def progress(self, **kw):
        self.log.append(("progress", kw.get("factor")))
        self.texts.append(("full", kw.get("text", "")))

    def separator(self, **kw):
        pass

    def row(self, **kw):
        return RecordingLayout(self.log, self.texts, self.use_property_split, in_row=True)

    def column(self, **kw):
        return RecordingLayout(self.log, self.texts, self.use_property_split)

    box = column


def draw(panel_cls, context, texts=None):
    log = []
    layout = RecordingLayout(log, texts)

    def split_layout():
        layout.use_property_split = True
        return layout

    panel_cls.draw(SimpleNamespace(layout=layout, split_layout=split_layout), context)
    return log


@pytest.mark.parametrize("method", list(methods.REGISTRY))
def test_panels_draw_for_every_method(bpy_clean, method):
    bpy = bpy_clean
    from blender_sdf_recon.ui import panels

    st = bpy.context.scene.sdf_recon
    st.method = method
    log = draw(panels.SDF_RECON_PT_main, bpy.context)
    assert ("prop", "method") in log and ("operator", "sdf_recon.reconstruct") in log
    advanced = draw(panels.SDF_RECON_PT_advanced, bpy.context)
    if method == "neural":
        assert ("prop", "hidden_dim") in advanced and ("prop", "lr") in advanced


def test_result_panel_shows_the_record(bpy_clean, shared_data):
    bpy = bpy_clean
    from blender_sdf_recon.ui import panels

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    bpy.context.scene.sdf_recon.resolution = 32
    bpy.ops.sdf_recon.reconstruct()
    assert panels.SDF_RECON_PT_result.poll(bpy.context)
    log = draw(panels.SDF_RECON_PT_result, bpy.context)
    texts = " ".join(t for kind, t in log if kind == "label")
    assert "Tangent plane from sphere" in texts and "faces" in texts


def test_neural_without_torch_is_greyed_out_and_the_panel_says_why(bpy_clean, monkeypatch):
    """Where torch is missing (the 5.3 venv of the matrix: nothing is faked there) Neural is
    refused by poll with the reason, the panel says it, and the other methods work; elsewhere
    torch is hidden from the add-on."""
    import importlib.util

    bpy = bpy_clean
    from blender_sdf_recon.ui import panels, preferences

    if importlib.util.find_spec("torch") is not None:
        monkeypatch.setattr(preferences, "torch_available", lambda: False)
    bpy.ops.mesh.primitive_ico_sphere_add()
    bpy.context.scene.sdf_recon.method = "neural"
    log = draw(panels.SDF_RECON_PT_main, bpy.context)
    assert any(kind == "label" and "Needs PyTorch" in text for kind, text in log), log
    assert not bpy.ops.sdf_recon.reconstruct.poll()
    with pytest.raises(RuntimeError, match="PyTorch"):
        bpy.ops.sdf_recon.reconstruct()
    st = bpy.context.scene.sdf_recon
    st.method, st.resolution = "tangent", 32
    assert bpy.ops.sdf_recon.reconstruct.poll()
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}  # the other methods still work


def too_long(texts):
    from blender_sdf_recon.ui import panels

    room = {"full": panels.FULL_LINE_CHARS, "split": panels.SPLIT_LABEL_CHARS,
            "half": panels.HALF_BUTTON_CHARS}
    return [(kind, text) for kind, text in texts if len(text) > room[kind]]


@pytest.mark.parametrize("method", list(methods.REGISTRY))
def test_every_text_fits_the_default_sidebar(bpy_clean, shared_data, method):
    """Issue 11: the sidebar cut "Distance Cut-off", "Estimate Normals" and the progress line.
    Every panel, with every field of every method open, a result with a decoder and metrics
    and a long job running, draws texts that fit the room the sidebar gives them."""
    import json

    bpy = bpy_clean
    from blender_sdf_recon.core import jobs
    from blender_sdf_recon.ui import panels

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("bunny-1000.pts")))
    st = bpy.context.scene.sdf_recon
    st.method = method
    texts = []
    for panel in (panels.SDF_RECON_PT_main, panels.SDF_RECON_PT_advanced,
                  panels.SDF_RECON_PT_evaluate, panels.SDF_RECON_PT_space):
        draw(panel, bpy.context, texts)
    st.reference_kind = "FILE"
    draw(panels.SDF_RECON_PT_evaluate, bpy.context, texts)
    # a neural result with a saved decoder and metrics, as the Result panel shows it
    from blender_sdf_recon.blender import pipeline

    obj = bpy.context.active_object
    obj["sdf_recon"] = json.dumps({
        "method": method, "source_object": "bunny-1000", "vertices": 39892, "faces": 79780,
        "timings": {"total": 466.48}, "model_path": pipeline.default_model_path("bunny-1000"),
        "reference": "bunny_gt.ply",
        "stats": {"cleaning": {"outliers": 3, "detached": 20, "duplicates": 1_000_002,
                               "warning": "the bounding box is dominated", "outliers_kept": 5}},
        "metrics": {"chamfer_l1_rel": 0.00139, "normal_consistency": 0.9748, "fscore": 0.9957,
                    "tau_rel": 0.01, "hausdorff_rel": 0.0352, "emd_rel": 0.02481,
                    "input_mean_rel": 0.00095, "input_max_rel": 0.005}})
    draw(panels.SDF_RECON_PT_result, bpy.context, texts)
    # a long job in the middle of training
    release = __import__("threading").Event()

    def work(progress):
        progress.set_phases({"training": 1.0})
        progress.update("training", 0.097, detail="epoch 1000 of 1000", train_loss=0.01361,
                        val_loss=0.01402)
        release.wait(10)

    job = jobs.start(obj.name, work)
    try:
        __import__("time").sleep(0.2)
        log = draw(panels.SDF_RECON_PT_main, bpy.context, texts)
        assert ("progress", job.progress.snapshot()[1].fraction) in log
    finally:
        release.set()
        job.join(5)
        jobs.forget(job)
    assert texts and not too_long(texts), too_long(texts)


def test_the_shape_space_panel_s_defaults_are_the_command_line_s(bpy_clean):
    import bpy

    from blender_sdf_recon.core.spaces import GenerationSettings, InterpolationSettings

    st = bpy.context.scene.sdf_recon
    interp, gen = InterpolationSettings(), GenerationSettings()
    assert (st.interp_steps, st.interp_resolution) == (interp.steps, interp.resolution)
    assert (st.gen_count, st.gen_seed, st.gen_resolution) == (gen.count, gen.seed,
                                                                gen.resolution)
    prop = st.bl_rna.properties["interp_resolution"]
    meta = InterpolationSettings.__dataclass_fields__["resolution"].metadata
    assert (prop.hard_min, prop.hard_max) == (meta["min"], meta["max"])
