"""Comparison figures: a grid of renders (rows = inputs, columns = points, methods, reference)
with titles and metric captions, composited with Pillow.

Rendering happens in a temporary scene that links the objects, with one collection per cell
switched on and off in the view layer, so the user's scene (its camera, engine, visibility
flags) is never touched. The scene is removed afterwards.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from . import compat, display

MESH_COLOR = (0.62, 0.70, 0.82, 1.0)
REFERENCE_COLOR = (0.66, 0.80, 0.62, 1.0)
BACKGROUND = (255, 255, 255)


@contextlib.contextmanager
def _render_log_muted():
    """Headless, Blender prints a line per rendered image ("Saved: ...") on the process's
    stdout; a figure of 15 cells would bury the CLI's own output. Mute file descriptor 1 for
    the render (stderr, where real errors go, stays open); in the UI nothing is changed."""
    if not bpy.app.background:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


#: what Blender's EGL backend prints (three times, from C) while it tries surface
#: configurations for the first headless render on a machine without a GPU; the render then
#: succeeds, so these lines are not errors a user should see
_EGL_NOISE = re.compile(rb"^EGL Error \(0x3009\): EGL_BAD_MATCH")


@contextlib.contextmanager
def _gpu_noise_filtered():
    """Headless, pass what a render prints on stderr (file descriptor 2, where C code
    writes) through, except :data:`_EGL_NOISE`; in the UI nothing is changed."""
    if not bpy.app.background:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            caught.seek(0)
            for line in caught.read().splitlines(keepends=True):
                if not _EGL_NOISE.match(line):
                    os.write(2, line)


@dataclass
class Cell:
    """One image of the grid: the objects to show and the caption under them."""

    objects: list
    caption: str = ""
    #: draw the objects with their colour attribute (:data:`COLOR_ATTRIBUTE`), not materials
    vertex_colors: bool = False


#: the colour attribute a figure's object is drawn with when its cell asks for vertex colours
COLOR_ATTRIBUTE = "sdf_fig_color"


@dataclass
class Row:
    label: str
    cells: list[Cell]
    #: world-space points that define the framing of the whole row
    frame_points: np.ndarray
    #: the up axis of the data: "x", "y" or "z"
    up: str = "z"


@dataclass
class FigureSpec:
    titles: list[str]
    rows: list[Row]
    cell_size: int = 400
    engine: str = "WORKBENCH"  # or "CYCLES"
    samples: int = 16
    extra: dict = field(default_factory=dict)


def _material(name, color):
    return display._ensure_material(name, color)


def mesh_material():
    return _material("SDF Recon Mesh", MESH_COLOR)


def points_material():
    return _material(display.MATERIAL_NAME, display.POINT_COLOR)


def reference_material():
    return _material("SDF Recon Reference", REFERENCE_COLOR)


def vertex_color_material():
    """A material showing :data:`COLOR_ATTRIBUTE` (Cycles; Workbench reads the attribute
    itself when the cell switches its shading to it)."""
    name = "SDF Recon Vertex Colours"
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    tree = compat.material_node_tree(mat)
    bsdf = next((n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        bsdf = tree.nodes.new("ShaderNodeBsdfPrincipled")
        out = next((n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"), None) or \
            tree.nodes.new("ShaderNodeOutputMaterial")
        tree.links.new(bsdf.outputs[0], out.inputs[0])
    attr = tree.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = COLOR_ATTRIBUTE
    tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def add_vertex_colors(obj, colors) -> None:
    """Give a figure object the per-vertex RGBA ``colors`` to be drawn with."""
    mesh = obj.data
    attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", np.asarray(colors, dtype=np.float32).ravel())
    mesh.color_attributes.active_color = attr
    assign_material(obj, vertex_color_material())


def assign_material(obj, mat) -> None:
    if obj.type != "MESH":
        return
    if not obj.data.materials:
        obj.data.materials.append(mat)
    else:
        obj.data.materials[0] = mat


def _camera_matrix(center, radius, up_axis: str, lens_mm: float, sensor_mm: float):
    from mathutils import Matrix, Vector

    up = Vector({"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[up_axis])
    # a three-quarter view from the front-right and a little above, in the data's own frame
    if up_axis == "z":
        direction = Vector((0.9, -1.4, 0.75))
    elif up_axis == "y":
        direction = Vector((0.9, 0.75, 1.4))
    else:
        direction = Vector((0.75, 0.9, 1.4))
    direction.normalize()
    half_fov = math.atan(0.5 * sensor_mm / lens_mm)
    distance = radius / math.sin(half_fov) * 1.08
    location = Vector(center) + direction * distance
    forward = (Vector(center) - location).normalized()
    right = forward.cross(up).normalized()
    true_up = right.cross(forward)
    rot = Matrix((right, true_up, -forward)).transposed()
    m = rot.to_4x4()
    m.translation = location
    return m, distance


def _setup_scene(spec: FigureSpec):
    scene = bpy.data.scenes.new("SDF Recon Figure")
    scene.render.resolution_x = scene.render.resolution_y = spec.cell_size
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.view_settings.view_transform = "Standard"
    if spec.engine == "CYCLES":
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = spec.samples
        scene.cycles.use_denoising = False
        world = bpy.data.worlds.new("SDF Recon Figure World")
        world.color = (0.9, 0.9, 0.9)
        if world.node_tree is not None:
            bg = world.node_tree.nodes.get("Background")
            if bg is not None:
                bg.inputs["Color"].default_value = (0.9, 0.9, 0.9, 1.0)
                bg.inputs["Strength"].default_value = 1.0
        scene.world = world
    else:
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "MATERIAL"
        shading.show_cavity = False
        shading.show_shadows = False
        shading.show_specular_highlight = True
    cam_data = bpy.data.cameras.new("SDF Recon Figure Camera")
    cam = bpy.data.objects.new("SDF Recon Figure Camera", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene, cam


def _add_light(scene, center, radius, up_axis):
    from mathutils import Vector

    light_data = bpy.data.lights.new("SDF Recon Figure Light", type="AREA")
    light_data.energy = 400.0 * radius**2
    light_data.size = 3.0 * radius
    light = bpy.data.objects.new("SDF Recon Figure Light", light_data)
    up = Vector({"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[up_axis])
    light.location = Vector(center) + up * 3 * radius + Vector((1, -1, 0)) * radius
    direction = Vector(center) - light.location
    light.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    scene.collection.objects.link(light)
    return light


def drain(steps):
    """Run a step generator (``*_steps``) to its end on this thread; its return value."""
    try:
        while True:
            next(steps)
    except StopIteration as stop:
        return stop.value


def render_blocking(scene, path: Path):
    """Render ``scene`` to ``path`` on this thread (a step generator that never yields)."""
    with bpy.context.temp_override(scene=scene), _render_log_muted(), _gpu_noise_filtered():
        bpy.ops.render.render(write_still=True, scene=scene.name)
    return
    yield  # noqa: B901  (a step generator: render_cells_steps yields from it)


def render_cells(spec: FigureSpec, out_dir: Path) -> list[list[Path]]:
    """Render every cell to a transparent PNG; returns their paths, row by row."""
    return drain(render_cells_steps(spec, out_dir))


def render_cells_steps(spec: FigureSpec, out_dir: Path, render_cell=render_blocking):
    """:func:`render_cells` one cell at a time: yields (cells done, cells in all) before each
    cell, and whatever ``render_cell(scene, path)`` (a step generator) yields while it
    renders; returns the paths. Closing it part-way removes the figure's scene too."""
    scene, cam = _setup_scene(spec)
    total = sum(len(row.cells) for row in spec.rows)
    done = 0
    made = [scene, cam.data, cam]
    paths = []
    try:
        collections = []
        for r, row in enumerate(spec.rows):
            row_cols = []
            for c, cell in enumerate(row.cells):
                coll = bpy.data.collections.new(f"sdf_fig_{r}_{c}")
                scene.collection.children.link(coll)
                for obj in cell.objects:
                    coll.objects.link(obj)
                row_cols.append(coll)
                made.append(coll)
            collections.append(row_cols)
        layers = compat.layer_collection(scene.view_layers[0]).children

        def show_only(target):
            for coll in (c for row_cols in collections for c in row_cols):
                layers[coll.name].exclude = coll is not target

        for r, row in enumerate(spec.rows):
            pts = np.asarray(row.frame_points, dtype=np.float64)
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            center = 0.5 * (lo + hi)
            radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
            m, distance = _camera_matrix(center, radius, row.up, cam.data.lens,
                                         cam.data.sensor_width)
            cam.matrix_world = m
            cam.data.clip_start = max(distance - 3 * radius, distance * 1e-3)
            cam.data.clip_end = distance + 3 * radius
            light = None
            if spec.engine == "CYCLES":
                light = _add_light(scene, center, radius, row.up)
            row_paths = []
            for c, cell in enumerate(row.cells):
                show_only(collections[r][c])
                if spec.engine != "CYCLES":
                    scene.display.shading.color_type = "VERTEX" if cell.vertex_colors else \
                        "MATERIAL"
                path = out_dir / f"cell_{r}_{c}.png"
                scene.render.filepath = str(path)
                yield done, total
                yield from render_cell(scene, path)
                done += 1
                row_paths.append(path)
            if light is not None:
                data = light.data
                bpy.data.objects.remove(light)
                bpy.data.lights.remove(data)
            paths.append(row_paths)
    finally:
        world = scene.world
        for coll in [m for m in made if isinstance(m, bpy.types.Collection)]:
            bpy.data.collections.remove(coll)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(made[1])
        bpy.data.scenes.remove(scene)
        if world is not None and world.users == 0:
            bpy.data.worlds.remove(world)
    return paths


def compose(spec: FigureSpec, cell_paths: list[list[Path]], out: Path) -> tuple[Path, list]:
    """Lay the cells out on a white canvas with column titles, row labels and captions.
    Returns the path and each cell's image box (x0, y0, x1, y1), row by row."""
    from PIL import Image, ImageDraw, ImageFont

    size = spec.cell_size
    title_h = max(18, size // 12)
    caption_lines = max((c.caption.count("\n") + 1 for row in spec.rows for c in row.cells),
                        default=1)
    cap_font_px = max(10, size // 26)
    caption_h = int(caption_lines * cap_font_px * 1.35) + 6
    label_w = max(60, size // 3)
    cols = len(spec.titles)
    width = label_w + cols * size
    legend = spec.extra.get("legend")
    legend_h = max(40, size // 7) if legend else 0
    height = title_h + len(spec.rows) * (size + caption_h) + legend_h
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    title_font = _font(ImageFont, max(12, size // 18))
    cap_font = _font(ImageFont, cap_font_px)
    for c, title in enumerate(spec.titles):
        x = label_w + c * size + size // 2
        draw.text((x, title_h // 2), title, fill=(20, 20, 20), font=title_font, anchor="mm")
    boxes = []
    for r, row in enumerate(spec.rows):
        y0 = title_h + r * (size + caption_h)
        draw.text((8, y0 + size // 2), row.label, fill=(20, 20, 20), font=title_font,
                  anchor="lm")
        boxes.append([])
        for c, cell in enumerate(row.cells):
            tile = Image.open(cell_paths[r][c]).convert("RGBA")
            if tile.size != (size, size):
                tile = tile.resize((size, size))
            x0 = label_w + c * size
            canvas.paste(tile, (x0, y0), tile)
            boxes[-1].append((x0, y0, x0 + size, y0 + size))
            if cell.caption:
                draw.multiline_text((x0 + size // 2, y0 + size + 3), cell.caption,
                                    fill=(40, 40, 40), font=cap_font, anchor="ma",
                                    align="center", spacing=2)
    if legend:
        _draw_legend(draw, legend, label_w, height - legend_h, min(width - label_w - 16,
                                                                  3 * size), legend_h,
                     cap_font)
    out.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(out)
    return out, boxes


def _draw_legend(draw, legend: dict, x0: int, y0: int, width: int, height: int, font) -> None:
    """The key to the error colours: a bar from blue (on the reference) through white (τ) to
    red (2τ and more), with its distances under it. ``legend``: {"title", "colors": (n, 3)
    0..255 along the bar, "ticks": [(fraction, text)]}; "title" may be a list, longest first:
    the first that fits is drawn."""
    colors = legend["colors"]
    bar_h = max(8, height // 4)
    top = y0 + 4
    titles = legend["title"] if isinstance(legend["title"], list) else [legend["title"]]
    title = next((t for t in titles if draw.textlength(t, font=font) <= width), titles[-1])
    draw.text((x0, top), title, fill=(40, 40, 40), font=font, anchor="la")
    bar_top = top + max(12, height // 3)
    n = len(colors)
    for i in range(width):
        r, g, b = (int(v) for v in colors[min(n - 1, i * n // width)])
        draw.line([(x0 + i, bar_top), (x0 + i, bar_top + bar_h)], fill=(r, g, b))
    draw.rectangle([x0, bar_top, x0 + width, bar_top + bar_h], outline=(90, 90, 90))
    for fraction, text in legend["ticks"]:
        x = x0 + int(round(fraction * width))
        draw.line([(x, bar_top + bar_h), (x, bar_top + bar_h + 3)], fill=(40, 40, 40))
        anchor = "la" if fraction <= 0 else ("ra" if fraction >= 1 else "ma")
        draw.text((x, bar_top + bar_h + 4), text, fill=(40, 40, 40), font=font, anchor=anchor)


def _font(ImageFont, px):
    try:
        return ImageFont.load_default(size=px)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def render_figure(spec: FigureSpec, out) -> tuple[Path, list]:
    """Render and compose; returns the PNG path and the cells' boxes."""
    return drain(render_figure_steps(spec, out))


def render_figure_steps(spec: FigureSpec, out, render_cell=render_blocking):
    """:func:`render_figure` as steps (see :func:`render_cells_steps`)."""
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="sdf_recon_fig_") as tmp:
        cells = yield from render_cells_steps(spec, Path(tmp), render_cell)
        return compose(spec, cells, out)
