"""Side-by-side comparison figures of methods, with metrics, from files or from scene objects.

:func:`figure_from_files` reconstructs every input with every method (core), scores each result
against its reference, renders the grid and writes a CSV and a Markdown table beside the PNG.
:func:`figure_from_objects` renders what is already in the scene (the operator's path).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from .. import core
from ..core.eval import metrics as M
from ..core.eval.report import METHOD_TITLES, FigureRow, run_methods, write_tables
from ..core.meshing.mesh import spheres_at
from ..core.settings import ReconstructionSettings
from . import objects, pipeline, render


@dataclass
class FigureOutput:
    png: Path
    csv: Path
    markdown: Path
    rows: list
    #: each cell's image box (x0, y0, x1, y1) in the PNG, row by row
    boxes: list = field(default_factory=list)


def caption(m: dict | None, seconds: float | None = None, faces: int | None = None) -> str:
    parts = []
    if m:
        parts.append(f"CD {100 * m['chamfer_l1_rel']:.3f}%  NC {m['normal_consistency']:.3f}")
        emd = f"  EMD {100 * m['emd_rel']:.2f}%" if m.get("emd_rel") is not None else ""
        parts.append(f"F@{100 * m['tau_rel']:.2g}% {m['fscore']:.3f}{emd}")
    tail = []
    if faces is not None:
        tail.append(f"{faces:,} faces")
    if seconds is not None:
        tail.append(f"{seconds:.2f} s")
    if tail:
        parts.append("  ".join(tail))
    return "\n".join(parts)


def guess_up(name: str) -> str:
    """The Stanford bunny clouds use the scan's y-up frame; everything else here is z-up."""
    return "y" if "bunny" in Path(name).name.lower() else "z"


def figure_from_files(inputs, methods, references=None, out="figure.png", resolution=128,
                      settings: ReconstructionSettings | None = None, engine="WORKBENCH",
                      cell_size=400, samples=M.EVALUATION.samples,
                      emd_samples=M.EVALUATION.emd_samples, tau_rel=M.EVALUATION.tau_rel,
                      up="auto", echo=print, mesh_dir=None, reference_labels=None
                      ) -> FigureOutput:
    """Reconstruct ``inputs`` (point files) with ``methods`` and render the comparison.

    ``references``: one entry per input: a reference accepted by :func:`metrics.parse_reference`
    (mesh path, ``sphere``, ``sphere:cx,cy,cz,r``), a Mesh/Sphere, or None for no scoring.
    ``mesh_dir``: also write every result there as ``<input>_<method>.ply``.
    """
    references = list(references) if references is not None else [None] * len(inputs)
    if len(references) != len(inputs):
        raise core.SDFReconError(f"give one reference per input ({len(inputs)} inputs, "
                                 f"{len(references)} references); use 'none' to skip one.")
    rows = []
    for i, (path, ref_spec) in enumerate(zip(inputs, references, strict=True)):
        cloud = core.read_points(path)
        ref, ref_label = _reference(ref_spec)
        if reference_labels is not None and reference_labels[i]:
            ref_label = reference_labels[i]
        row = FigureRow(label=Path(path).stem, points=cloud.points, normals=cloud.normals,
                        up=guess_up(path) if up == "auto" else up, reference=ref,
                        reference_label=ref_label)
        rows.append(run_methods(row, methods,
                                lambda method: _settings_for(settings, method, resolution),
                                samples=samples, emd_samples=emd_samples, tau_rel=tau_rel,
                                mesh_dir=mesh_dir, echo=echo))
    return render_rows(rows, methods, out, engine=engine, cell_size=cell_size)


def _settings_for(base, method, resolution):
    import copy

    s = copy.deepcopy(base) if base is not None else ReconstructionSettings()
    s.method = method
    s.resolution = resolution
    return s


def _reference(spec):
    if spec is None or (isinstance(spec, str) and spec.lower() in ("", "none")):
        return None, ""
    if isinstance(spec, (core.Mesh, M.Sphere)):
        return spec, "reference"
    ref = M.parse_reference(spec)
    label = "exact sphere" if isinstance(ref, M.Sphere) else Path(str(spec)).stem
    return ref, label


def _reference_mesh(ref):
    if isinstance(ref, M.Sphere):
        from ..core.meshing.mesh import icosphere

        ball = icosphere(5)
        return core.Mesh(np.asarray(ref.center) + ref.radius * ball.vertices, ball.faces)
    return ref


def error_legend(scale_rel: float) -> dict:
    """The figure's key to the error colours of results evaluated with colours up to
    ``scale_rel`` (a fraction of the reference's diagonal)."""
    t = np.linspace(0.0, 1.0, 256)
    colors = np.round(255 * M.error_colors(t, 1.0)[:, :3]).astype(int)
    pct = 100 * scale_rel
    # ASCII only: Pillow's default font has no "≥" or "τ"
    return {"title": ["Error: distance to the reference, % of its bounding-box diagonal",
                      "Distance to reference, % of diagonal", "Error, % of diagonal"],
            "colors": colors,
            "ticks": [(0.0, "0"), (0.5, f"{pct / 2:.3g}% (tau)"), (1.0, f">= {pct:.3g}%")]}


def render_rows(rows: list[FigureRow], methods, out, engine="WORKBENCH",
                cell_size=400, caption_of=None, tables: bool = True,
                legend: dict | None = None, point_colors=None) -> FigureOutput:
    """Build the Blender objects for ``rows``, render, clean up and write the tables: see
    :func:`render_rows_steps`."""
    return render.drain(render_rows_steps(rows, methods, out, engine, cell_size, caption_of,
                                          tables, legend, point_colors=point_colors))


def render_rows_steps(rows: list[FigureRow], methods, out, engine="WORKBENCH",
                      cell_size=400, caption_of=None, tables: bool = True,
                      legend: dict | None = None, render_cell=render.render_blocking,
                      point_colors=None):
    """Build the Blender objects for ``rows``, render, clean up, write the tables (unless
    ``tables`` is False). ``caption_of(metrics, seconds, faces)`` writes a result's caption
    (default :func:`caption`, which needs :func:`..core.eval.metrics.evaluate`'s keys). Results
    with colours in ``row.colors`` are drawn with them, and ``legend`` (:func:`error_legend`)
    is drawn under the grid. ``point_colors``: per row, (N, 4) colours of its input points
    (or None: the points' material)."""
    caption_of = caption_of or caption
    out = Path(out)
    has_ref = any(r.reference is not None for r in rows)
    titles = ["Input points"] + [METHOD_TITLES.get(m, m) for m in methods]
    if has_ref:
        titles.append("Reference")
    made = []
    spec_rows = []
    try:
        for r, row in enumerate(rows):
            cells = []
            # small spheres, which every engine renders the same way
            radius = objects.default_point_radius(row.points)
            shown = row.points
            shown_colors = point_colors[r] if point_colors else None
            if shown_colors is not None and len(shown_colors) != len(shown):
                shown_colors = None
            if len(shown) > MAX_SHOWN_POINTS:  # 80 faces a point: keep the figure light
                pick = np.random.default_rng(0).choice(len(shown), MAX_SHOWN_POINTS,
                                                       replace=False)
                shown = shown[pick]
                shown_colors = shown_colors[pick] if shown_colors is not None else None
            balls = spheres_at(shown, radius)
            pts_obj = objects.insert_mesh(f"fig_points_{r}", balls,
                                          collection=_holding(), validate=False)
            render.assign_material(pts_obj, render.points_material())
            made.append(pts_obj)
            if shown_colors is not None:  # every ball's vertices get its point's colour
                per_ball = balls.num_vertices // max(len(shown), 1)
                render.add_vertex_colors(pts_obj, np.repeat(shown_colors, per_ball, axis=0))
            cells.append(render.Cell([pts_obj], f"{len(row.points):,} points",
                                     vertex_colors=shown_colors is not None))
            for method, mesh, seconds, m in row.results:
                if mesh.num_faces == 0:
                    cells.append(render.Cell([], "no result"))
                    continue
                obj = objects.insert_mesh(f"fig_{method}_{r}", mesh, collection=_holding())
                render.assign_material(obj, render.mesh_material())
                made.append(obj)
                colors = row.colors.get(method)
                if colors is not None and len(colors) == mesh.num_vertices:
                    render.add_vertex_colors(obj, colors)
                cells.append(render.Cell([obj], caption_of(m, seconds, mesh.num_faces),
                                         vertex_colors=colors is not None))
            if has_ref:
                if row.reference is not None:
                    obj = objects.insert_mesh(f"fig_reference_{r}", _reference_mesh(
                        row.reference), collection=_holding())
                    render.assign_material(obj, render.reference_material())
                    made.append(obj)
                    cells.append(render.Cell([obj], row.reference_label))
                else:
                    cells.append(render.Cell([], "no reference"))
            spec_rows.append(render.Row(row.label, cells, row.points, row.up))
        spec = render.FigureSpec(titles, spec_rows, cell_size=cell_size,
                                 engine="CYCLES" if engine.upper() == "CYCLES" else "WORKBENCH",
                                 extra={"legend": legend} if legend else {})
        png, boxes = yield from render.render_figure_steps(spec, out, render_cell)
    finally:
        for obj in made:
            data = obj.data
            bpy.data.objects.remove(obj)
            if data is not None and data.users == 0:
                bpy.data.meshes.remove(data)
        holding = bpy.data.collections.get(_HOLDING)
        if holding is not None and not holding.objects:
            bpy.data.collections.remove(holding)
    csv_path, md_path = write_tables(rows, out) if tables else (None, None)
    return FigureOutput(png, csv_path, md_path, rows, boxes)


def compare_figures(report, collection, points: int, engine="WORKBENCH", cell_size=300,
                    shapes: int | None = None) -> list[Path]:
    """One figure per noise level of a :func:`..core.eval.compare.run` report (REPORT/figure-σ.png):
    the first test shapes (those whose meshes the run kept), the input cloud, every row's
    mesh, the ground truth (Figure 3 of the Shape As Points document)."""
    from ..core.data.collection import input_cloud
    from ..core.eval import compare
    from ..core.io.pointio import read_mesh

    pngs = []
    test = list(collection.test)[: min(shapes or compare.FIGURE_SHAPES, compare.FIGURE_SHAPES)]
    for noise in sorted({row.noise for row in report.rows}):
        rows_here = [r for r in report.rows if r.noise == noise]
        labels = [r.label + (" (space)" if r.kind == "space" else "") for r in rows_here]
        fig_rows = []
        for i, name in enumerate(test):
            gt = collection.mesh(name)
            pts, _ = input_cloud(gt, points, noise, compare.cloud_seed(i, noise))
            row = FigureRow(name, pts, np.zeros_like(pts), up="z", reference=gt,
                            reference_label="ground truth")
            for r, label in zip(rows_here, labels, strict=True):
                value = report.result(r, name) or {}
                path = compare.mesh_path(report.out, r, name)
                mesh = read_mesh(path) if path.is_file() and not value.get("failed") else None
                if mesh is None:
                    from ..core.meshing.mesh import Mesh

                    mesh = Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
                row.results.append((label, mesh, value.get("seconds"), value))
            fig_rows.append(row)
        out = report.out / f"figure-{noise:g}.png"
        render_rows(fig_rows, labels, out, engine=engine, cell_size=cell_size,
                    caption_of=compare.caption, tables=False)
        pngs.append(out)
    return pngs


_HOLDING = "SDF Recon Figure Objects"
#: at most this many input points are drawn (as small spheres) in a figure cell
MAX_SHOWN_POINTS = 20_000


def _holding():
    """A collection in no scene: figure objects live here until a cell links them."""
    coll = bpy.data.collections.get(_HOLDING)
    if coll is None:
        coll = bpy.data.collections.new(_HOLDING)
    return coll


def figure_from_objects(point_objs, result_objs, out, engine="WORKBENCH",
                        cell_size=400, colours: bool = True) -> FigureOutput:
    """Render the comparison of objects already in the scene (world space; no reconstruction).

    Rows: the points objects; columns: each method found among ``result_objs`` whose record
    names that points object as its source. Metrics come from the results' records, and
    results evaluated with error colours are drawn with them, with the key under the grid.
    Otherwise, with ``colours``, points and results that carry colours (their
    :data:`objects.COLOR_ATTRIBUTE`) are drawn in them.
    """
    return render.drain(figure_from_objects_steps(point_objs, result_objs, out, engine,
                                                  cell_size, colours=colours))


def figure_from_objects_steps(point_objs, result_objs, out, engine="WORKBENCH", cell_size=400,
                              render_cell=render.render_blocking, colours: bool = True):
    """:func:`figure_from_objects` as steps: yields (cells done, cells in all) between cells
    (and whatever ``render_cell`` yields while it renders), returns the FigureOutput; closing
    it part-way removes everything the figure made. The modal Render Comparison drives it
    from a timer, one cell per tick, so the UI runs between cells.

    Blender's own render job (``render.render('INVOKE_DEFAULT')``), which would draw in a
    thread, is not used: under software OpenGL on X (Debian's 4.3 under Xvfb, the
    real-window test) its Workbench job failed with GLXBadContext and never ended, and its
    Cycles job deadlocked the UI thread in Xlib on the second cell of one run in two."""
    if not point_objs:
        raise core.SDFReconError("select the point objects (and their results) to compare.")
    methods = []
    by_source = {}
    for obj in result_objs:
        rec = pipeline.result_record(obj)
        if not rec:
            continue
        method = rec.get("method", "?")
        if method not in methods:
            methods.append(method)
        by_source.setdefault(rec.get("source_object"), {})[method] = (obj, rec)
    rows = []
    scales = set()
    own_colors = []  # per row: {method: (V, 4)} of the results' own colours
    point_colors = []
    for pobj in point_objs:
        pts, normals = objects.read_points(pobj, world=True)
        if normals is None:
            normals = np.zeros_like(pts)
        row = FigureRow(label=pobj.name, points=pts, normals=normals, up="z")
        point_colors.append(_own_colors(pobj) if colours else None)
        own_colors.append({})
        for method in methods:
            entry = by_source.get(pobj.name, {}).get(method)
            if entry is None:
                row.results.append((method, core.Mesh(np.zeros((0, 3)), np.zeros((0, 3))), 0.0,
                                    None))
                continue
            obj, rec = entry
            seconds, _ = pipeline.mesh_seconds(rec)
            row.results.append((method, objects.read_mesh(obj, world=True), seconds or 0.0,
                                rec.get("metrics")))
            colors = _error_colors(obj, rec)
            if colors is not None:
                row.colors[method] = colors
                scales.add(round(float(rec["error_scale_rel"]), 12))
            own = _own_colors(obj) if colours else None
            if own is not None:
                own_colors[-1][method] = own
        rows.append(row)
    # one key for the figure: its results were evaluated with the same τ (else none is drawn
    # and each result is drawn with its own colours, or its material)
    legend = error_legend(scales.pop()) if len(scales) == 1 else None
    if legend is None:
        for row, own in zip(rows, own_colors, strict=True):
            row.colors.clear()
            row.colors.update(own)
    return (yield from render_rows_steps(rows, methods, out, engine=engine,
                                         cell_size=cell_size, legend=legend,
                                         render_cell=render_cell, point_colors=point_colors))


def _own_colors(obj):
    """(V, 4) colours an object carries (its points' colours, per vertex of its mesh), or
    None."""
    color = objects.read_attributes(obj).get("color")
    if color is None:
        return None
    rgba = np.ones((len(color), 4), dtype=np.float32)
    rgba[:, :3] = color
    return rgba


def _error_colors(obj, record):
    """(V, 4) error colours Evaluate painted on ``obj`` (per vertex of its mesh), or None."""
    from .evaluate import COLOR_ATTRIBUTE

    attr = obj.data.color_attributes.get(COLOR_ATTRIBUTE)
    if attr is None or record.get("error_scale_rel") is None or attr.domain != "POINT":
        return None
    colors = np.empty(len(obj.data.vertices) * 4, dtype=np.float32)
    attr.data.foreach_get("color", colors)
    return colors.reshape(-1, 4)
