"""The whole pipeline: oriented points in, triangle mesh out. No bpy.

>>> from blender_sdf_recon import core
>>> cloud = core.read_points("bunny.pts")
>>> result = core.reconstruct(cloud.points, cloud.normals, core.ReconstructionSettings())
>>> core.write_mesh("bunny.ply", result.mesh)
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from . import methods
from .cloud import attributes as attrs
from .cloud import clean
from .errors import NoSurfaceError, SDFReconError
from .io.pointio import validate_cloud
from .meshing import budget, extract
from .meshing import grid as gridmod
from .meshing.mesh import Mesh
from .progress import Progress, ensure
from .settings import ReconstructionSettings, validate


@dataclass
class ReconstructionResult:
    mesh: Mesh
    settings: ReconstructionSettings
    #: seconds per phase, and "total"
    timings: dict = field(default_factory=dict)
    #: counts and facts: evaluations, grid shape, cut-off used, losses...
    stats: dict = field(default_factory=dict)
    #: the points actually used (outliers dropped, duplicates merged), and their normals
    #: (after estimation or repair), in the input's coordinates
    points: np.ndarray | None = None
    normals: np.ndarray | None = None
    #: the per-point attributes of those points (colour, intensity: core.cloud.attributes)
    attributes: dict = field(default_factory=dict)
    #: the local origin the work ran around (``mesh.vertices`` already include it)
    origin: np.ndarray | None = None
    #: where the trained decoder was saved, if it was
    model_path: str | None = None
    #: the trained decoder (neural method), for saving or re-meshing without a file
    decoder: object | None = field(default=None, repr=False)

    def summary(self) -> str:
        text = (f"{self.mesh.num_vertices:,} vertices, {self.mesh.num_faces:,} faces in "
                f"{self.timings.get('total', 0.0):.2f} s")
        cleaned = clean.summary(self.stats.get("cleaning", {}))
        return f"{text}; {cleaned}" if cleaned else text

    @property
    def warnings(self) -> list[str]:
        """What went wrong without failing the job, for the user to read."""
        found = [self.stats.get("model_save_error"),
                 self.stats.get("cleaning", {}).get("warning"),
                 self.stats.get("normals", {}).get("warning"),
                 self.stats.get("method_warning")]
        return [w for w in found if w]


def check_not_flat(points: np.ndarray) -> None:
    """Refuse clouds that cannot enclose a volume (all on one line or one plane)."""
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred[:: max(1, len(points) // 20000)], compute_uv=False)
    if sv[0] <= 0:
        raise NoSurfaceError("all points are at the same position, so there is no surface to "
                             "reconstruct.")
    if sv[-1] / sv[0] < 1e-7:
        kind = "on one line" if sv[1] / sv[0] < 1e-7 else "in one plane"
        raise NoSurfaceError(f"no surface found: all points lie {kind}, so they do not enclose "
                             "a volume. A closed surface needs points around a solid.")


#: given normals whose share of disagreeing same-sheet neighbours (normals.inconsistency) is
#: above this are repaired before the reconstruction: between the clean clouds (the shipped
#: ones, and exact normals of noisy thin shapes, the worst) and 10 % of flipped signs, far
#: below random signs (unoriented normals); bench/safety_bench.py, docs/benchmarks.md
#: "Data safety"
NORMALS_REPAIR_ABOVE = 0.10
#: normals still this inconsistent after a repair are estimated from the positions instead:
#: above every repaired flip and clean cloud, below every repaired set of random signs (same
#: bench)
NORMALS_ESTIMATE_ABOVE = 0.08
#: the consistency is measured on at most this many points (seeded subset) of a larger cloud
NORMALS_CHECK_POINTS = 100_000


def normals_consistency(points: np.ndarray, normals: np.ndarray, k: int = 8) -> float:
    """The share of same-sheet neighbour pairs whose normals disagree
    (:func:`.normals.inconsistency`), on a seeded subset of a large cloud."""
    from .cloud import normals as normals_mod

    if len(points) > NORMALS_CHECK_POINTS:
        keep = np.random.default_rng(0).choice(len(points), NORMALS_CHECK_POINTS, replace=False)
        points, normals = points[keep], normals[keep]
    return normals_mod.inconsistency(points, normals, k)


def checked_normals(points: np.ndarray, normals: np.ndarray, mode: str, k: int = 8,
                    progress=None) -> tuple[np.ndarray, dict]:
    """The normals a reconstruction uses when normals were given (``mode`` "given" or
    "repair"), and the report. Normals with random signs (PCA normals exported unoriented)
    give garbage with exit 0, so they are measured first: "given" normals more inconsistent
    than :data:`NORMALS_REPAIR_ABOVE` are repaired, and normals a repair leaves more
    inconsistent than :data:`NORMALS_ESTIMATE_ABOVE` are estimated from the positions instead;
    ``report["warning"]`` then says what was done (the CLI prints it, Blender reports it)."""
    from .cloud import normals as normals_mod

    progress = ensure(progress)
    measured = normals_consistency(points, normals, k)
    if mode == "given" and measured <= NORMALS_REPAIR_ABOVE:
        return normals, {"mode": "given", "inconsistent": measured}
    repaired, report = normals_mod.repair(points, normals, k, progress)
    after = normals_consistency(points, repaired, k)
    report["inconsistent_after"] = after
    what = (f"{100 * measured:.1f}% of neighbouring normals pointed to opposite sides "
            "(unoriented normals?)")
    if after <= NORMALS_ESTIMATE_ABOVE:
        if mode == "given":
            report.update(automatic=True, warning=(
                f"{what}; they were repaired automatically ({report['flipped']:,} flipped, "
                f"{100 * after:.1f}% disagree now). Use Repair or Estimate Normals "
                "(--repair-normals, --estimate-normals) to choose yourself"))
        return repaired, report
    progress.update("normals", 0.1, detail="estimating (the given normals are inconsistent)")
    estimated, report = normals_mod.estimate_oriented(points, k, progress)
    report.update(fallback_from=mode, inconsistent_given=measured, inconsistent_repaired=after,
                  warning=(f"{what}, and {100 * after:.1f}% still did after repairing them, so "
                           "the normals were estimated from the positions instead (as "
                           "--estimate-normals does); give consistently oriented normals to "
                           "use your own"))
    return estimated, report


def _provisional_grid(points: np.ndarray, settings):
    """The grid a job will use as near as can be told before cleaning: the box of the points
    between their 1st and 99th percentiles on every axis (stray points cannot inflate it);
    returns (grid, settings with the resolution an automatic one would get on it)."""
    sample = points[:: max(1, len(points) // 100_000)]
    lo, hi = np.quantile(sample, [0.01, 0.99], axis=0)
    if not float(np.max(hi - lo)) > 0:
        lo, hi = sample.min(axis=0), sample.max(axis=0) + 1.0
    box = np.stack([lo, hi])
    settings = budget.resolved(settings, box, len(points))
    return gridmod.make_grid(box, settings.resolution, settings.padding), settings


def reconstruct(points: np.ndarray, normals: np.ndarray | None,
                settings: ReconstructionSettings | None = None,
                progress: Progress | None = None,
                attributes: dict | None = None) -> ReconstructionResult:
    """Reconstruct a closed surface from oriented points.

    ``points`` (N, 3) and ``normals`` (N, 3) (outward; any length > 0; may be ``None`` when
    ``settings.normals == "estimate"``). Raises :class:`SDFReconError` subclasses for input the
    user can fix and :class:`~.errors.Cancelled` when ``progress`` was cancelled.
    ``attributes``: per-point colour and intensity (a cloud's ``attributes``); with
    ``settings.colour`` they are carried onto ``result.mesh.attributes`` for every method
    (:func:`.attributes.transfer`; ``stats["attributes"]`` says what was carried).

    The cloud is cleaned first (:func:`.clean.clean`: duplicates merged, outliers dropped when
    ``settings.remove_outliers``) and every method works around a local origin, so
    georeferenced coordinates keep their digits; ``result.mesh`` is in the input's coordinates
    (float64), ``result.points``/``result.normals`` are the cleaned cloud.
    """
    settings = validate(copy.deepcopy(settings) if settings is not None
                        else ReconstructionSettings())
    progress = ensure(progress)
    method = methods.get(settings.method)
    progress.set_phases(method.phases)
    missing = method.missing()
    if missing:
        raise SDFReconError(f"the {method.label} method needs {', '.join(missing)}, which is not "
                            "installed in this Python.")
    timings: dict[str, float] = {}
    stats: dict = {}
    t_start = time.perf_counter()

    t0 = time.perf_counter()
    need_normals = settings.normals == "given" and method.needs_normals
    cloud = validate_cloud(points, normals, require_normals=need_normals)
    given = attrs.check(attributes, len(cloud.points)) if settings.colour else {}
    # the whole job's memory is estimated before any of it runs (and again on the real grid)
    budget.check_job(len(cloud.points), *_provisional_grid(cloud.points, settings))
    progress.update("cleaning", 0.0)
    cleaned = clean.clean(cloud.points, cloud.normals, settings.remove_outliers, progress,
                          given)
    stats["cleaning"] = cleaned.report
    origin = cleaned.origin
    points, normals = cleaned.points, cleaned.normals
    timings["cleaning"] = time.perf_counter() - t0
    if len(points) == 1:
        raise NoSurfaceError("all points are at the same position, so there is no surface to "
                             "reconstruct.")
    if len(points) < 4:
        raise NoSurfaceError(f"only {len(points)} distinct point(s) are left after removing "
                             "outliers and duplicates; at least 4 are needed.")
    check_not_flat(points if cleaned.inliers is None else points[cleaned.inliers])
    t0 = time.perf_counter()
    if method.needs_normals and normals is not None and settings.normals in ("given", "repair"):
        progress.update("normals", 0.0)
        normals, stats["normals"] = checked_normals(points, normals, settings.normals,
                                                    settings.normal_neighbors, progress)
    elif settings.normals != "given":
        from .cloud import normals as normals_mod

        progress.update("normals", 0.0)
        normals, report = normals_mod.prepare_normals(points, normals, settings.normals,
                                                      settings.normal_neighbors, progress)
        stats["normals"] = report
    timings["normals"] = time.perf_counter() - t0

    if not settings.resolution:  # automatic: from the cleaned cloud's measured spacing
        settings.resolution = budget.auto_resolution(
            points, len(points), settings, cleaned.report.get("typical_spacing"))
        stats["resolution_auto"] = settings.resolution
    grid = (method.grid(points, settings, origin) if method.grid is not None
            else gridmod.make_grid(points, settings.resolution, settings.padding))
    stats["grid_shape"] = list(grid.shape)
    stats["voxel_size"] = grid.spacing
    stats["memory_estimate_bytes"] = budget.check_job(len(points), grid, settings, points)

    prepared = method.prepare(methods.Job(points=points, normals=normals, grid=grid,
                                          settings=settings, progress=progress, origin=origin,
                                          mean_neighbour_distance=cleaned.mean_neighbour_distance))
    field_fn, post = prepared.field, prepared.post
    if prepared.grid is not None:
        grid = prepared.grid
        stats["grid_shape"] = list(grid.shape)
        stats["voxel_size"] = grid.spacing
        budget.check_job(len(points), grid, settings, points)
    stats.update(prepared.stats)
    timings.update(prepared.timings)

    t0 = time.perf_counter()
    try:
        mesh, xstats = extract.extract_surface(field_fn, grid, adaptive=settings.adaptive,
                                               progress=progress)
    except NoSurfaceError as exc:
        if method.no_surface is None:
            raise
        raise NoSurfaceError(f"no surface found: {method.no_surface}") from exc
    timings["extract"] = time.perf_counter() - t0 - xstats.seconds_mc
    timings["marching_cubes"] = xstats.seconds_mc
    stats.update(xstats.as_dict())
    if post is not None:
        t0 = time.perf_counter()
        mesh, removed = post(mesh)
        stats["trimmed_faces"] = removed
        # the method's own step on the mesh (Poisson: smoothing, then the optional trim)
        timings["post"] = time.perf_counter() - t0
    if mesh.num_faces == 0:
        raise NoSurfaceError("no surface found: nothing is left of the surface.")
    offered = [n for n in attrs.NAMES if (attributes or {}).get(n) is not None]
    stats["attributes"] = {"carried": [n for n in attrs.NAMES if n in cleaned.attributes],
                           "dropped": [] if settings.colour else offered}
    if cleaned.attributes:
        t0 = time.perf_counter()
        progress.update("meshing", 0.95, detail=f"carrying {attrs.describe(cleaned.attributes)}")
        spacing = cleaned.report.get("typical_spacing") or grid.spacing
        mesh.attributes = attrs.transfer(points, cleaned.attributes, mesh.vertices, spacing,
                                         progress=progress)
        stats["attributes"].update(k=attrs.TRANSFER_K, spacing=float(spacing),
                                   weighting="1/(d^2 + s^2), linear colour")
        timings["attributes"] = time.perf_counter() - t0
    mesh.vertices += origin  # float64: the offset's digits are kept
    timings["total"] = time.perf_counter() - t_start
    progress.update("meshing", 1.0)
    mesh.info.update({"method": settings.method, "faces": mesh.num_faces,
                      "vertices": mesh.num_vertices})
    return ReconstructionResult(mesh=mesh, settings=settings, timings=timings, stats=stats,
                                points=points + origin, normals=normals, origin=origin,
                                attributes=cleaned.attributes,
                                model_path=prepared.model_path, decoder=prepared.model)


def remesh(model, resolution: int = 256, padding: float | None = None, adaptive: bool = True,
           max_memory_gb: float = 8.0, device: str = "cpu",
           progress: Progress | None = None) -> ReconstructionResult:
    """Extract the surface of a saved (or just trained) decoder at another resolution, without
    training. ``model``: a path, or the ``decoder`` of a neural ReconstructionResult. The grid
    spans the training points' bounding box (stored with the decoder) plus ``padding``
    (default: the padding the decoder was first meshed with)."""
    from .fields import neural

    progress = ensure(progress)
    progress.set_phases({"loading": 0.05, "evaluating grid": 0.85, "meshing": 0.1})
    t_start = time.perf_counter()
    progress.update("loading", 0.0)
    trained = model if isinstance(model, neural.Trained) else neural.load(model, device)
    settings = ReconstructionSettings(method="neural", resolution=resolution, adaptive=adaptive,
                                      max_memory_gb=max_memory_gb)
    settings.padding = trained.padding if padding is None else padding
    settings.neural = copy.deepcopy(trained.settings)
    path = None if isinstance(model, neural.Trained) else str(model)
    settings.neural.load_model = path or ""
    validate(settings)
    lo, hi = trained.bounds
    grid = gridmod.make_grid(np.stack([lo, hi]), settings.resolution, settings.padding)
    budget.check_memory(grid, settings.adaptive, settings.max_memory_gb)
    t0 = time.perf_counter()
    mesh, xstats = extract.extract_surface(trained.field(progress=progress), grid,
                                           adaptive=settings.adaptive, progress=progress)
    mesh.vertices += trained.origin  # the decoder works around the origin of its points
    timings = {"load_model": t0 - t_start, "extract": time.perf_counter() - t0 - xstats.seconds_mc,
               "marching_cubes": xstats.seconds_mc}
    timings["total"] = time.perf_counter() - t_start
    stats = {"grid_shape": list(grid.shape), "voxel_size": grid.spacing, **xstats.as_dict()}
    mesh.info.update({"method": "neural", "faces": mesh.num_faces, "vertices": mesh.num_vertices})
    return ReconstructionResult(mesh=mesh, settings=settings, timings=timings, stats=stats,
                                model_path=path, decoder=trained)
