"""Prior: reconstruct with a learned shape space (``space train``): optimise a latent code with
the space's decoder frozen so its zero set passes through the points (normals optional), then
mesh that code's field. The space fills in what the cloud lacks (a sparse or partial scan),
within the kind of shapes it was trained on; the fit residual says how far the cloud is from
that kind (implementations: ``core/spaces/``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import SDFReconError
from ..spaces.pose import POSE_PRIOR
from ..spec import device_spec, spec
from . import Method, Prepared

FRAMES = [
    ("pose", "Fit the pose", "Find the turn about the up axis, the shift and the scale that "
                             "put the cloud into the space's frame, together with the code "
                             "(several starting turns and scales, the best kept): for scans "
                             "in any pose, partial ones included"),
    ("fit", "Fit to sphere", "Centre the cloud's bounding box and scale its farthest point to "
                             "the radius the collection's shapes have (for complete clouds in "
                             "any coordinates)"),
    ("space", "Space's frame", "The cloud already lies in the space's frame, like the "
                               "collection's shapes (for partial scans, whose bounding box "
                               "is not the shape's)"),
]


#: the fitted code is reported (stats["prior"]["code"]) when it has at most this many numbers:
#: a DeepSDF or IM-NET latent code, not the oriented points a SAP space predicts
MAX_REPORTED_CODE = 4096


@dataclass
class PriorSettings:
    space: str = spec("", "The shape-space file to reconstruct with (made by 'space train' or "
                      "the Shape Space panel)", label="Space", subtype="FILE_PATH",
                      cli="--space")
    iterations: int = spec(400, "Optimisation steps of the latent code (an IM-NET space "
                           "starts from the feature its encoder gives the cloud's voxels; 0 "
                           "keeps that feature; a DeepSDF space needs at least 1; ONet and "
                           "SAP spaces encode the cloud in one pass and ignore it)", min=0,
                           max=100000, label="Iterations")
    frame: str = spec("pose", "How the cloud is placed in the space's frame", choices=FRAMES,
                      label="Frame")
    up: str = spec("+Z", "The cloud's up axis, turned onto the space's (+Z, as the built-in "
                   "families and Blender's scenes have it) before the pose is fitted",
                   choices=[(k, k, f"{k} is up") for k in ("+Z", "+Y", "+X", "-Z", "-Y", "-X")],
                   label="Up Axis", cli="--prior-up")
    starts: int = spec(8, "Starting turns about the up axis of the pose fit (each at three "
                       "scales); the fit with the lowest residual is refined", min=1, max=64,
                       label="Starting Turns", advanced=True, cli="--pose-starts")
    pose_prior: float = spec(POSE_PRIOR, "How much the code's likelihood counts in the pose "
                             "fit, beside how closely the surface meets the points: a wrong "
                             "turn or scale of a partial scan fits about as closely with a less "
                             "likely code (DeepSDF spaces)", min=0.0, max=100.0,
                             label="Pose Prior", advanced=True, cli="--pose-prior")
    min_piece: float = spec(0.005, "Drop closed pieces of the mesh smaller than this fraction "
                            "of its surface area: specks (a few voxels) where the learned field "
                            "grazes zero, which no shape of a collection has; 0 keeps every "
                            "piece", min=0.0, max=0.5, label="Drop Specks", advanced=True)
    use_normals: bool = spec(True, "Fit the normals too where the cloud has them (off: "
                             "positions only)", label="Use Normals", advanced=True)
    device: str = device_spec("Where the code is fitted and the decoder evaluated",
                              choices=[("cpu", "CPU", "The processor"),
                                       ("cuda", "CUDA", "An NVIDIA GPU (a CUDA build of torch)"),
                                       ("auto", "Automatic", "CUDA where there is one, else CPU")],
                              cli="--prior-device")


def fit_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, scale) putting a complete cloud where a collection puts its shapes: the
    bounding box's centre at the origin, the farthest point at the collection's radius
    (``families.UNIT_RADIUS``, 0.97)."""
    from ..data.families import UNIT_RADIUS
    from ..meshing.frame import unit_sphere

    centre, radius = unit_sphere(points, "box")
    return centre, (radius / UNIT_RADIUS) if radius > 0 else 1.0


def frame(points: np.ndarray, settings, origin=None) -> tuple[np.ndarray, float]:
    """(centre, scale) with unit-sphere coordinates u = (local - centre) / scale (for
    ``pose``: the fit frame the pose search starts from)."""
    if settings.prior.frame == "space":
        origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        return -origin, 1.0
    return fit_frame(points)


def check(settings) -> None:
    """Refuse a run without a space file before any work is done."""
    if not settings.prior.space:
        raise SDFReconError("the Prior method needs a shape space: give --space FILE (made by "
                            "'space train'), or choose one in the panel.")
    from pathlib import Path

    if not Path(settings.prior.space).is_file():
        raise SDFReconError(f"no shape-space file at {settings.prior.space}. Train one with "
                            "'python -m blender_sdf_recon space train DIR --out FILE'.")


def make_grid(points, settings, origin):
    """The grid covers the space's unit sphere (where the completed shape can be), padded;
    with the pose frame a provisional one over the fit frame's, replaced after the fit."""
    from ..spaces.pose import Pose

    return sphere_grid(Pose(*frame(points, settings, origin)), settings)


def sphere_grid(pose, settings):
    """A grid over the space's unit sphere seen from the input through ``pose``, padded."""
    from ..meshing.grid import make_grid as make

    middle = pose.to_local(np.zeros((1, 3)))[0]
    r = (1.0 + settings.padding) * pose.units
    return make(np.stack([middle - r, middle + r]), settings.resolution, 0.0)


def prepare(job) -> Prepared:
    from .. import spaces

    ps = job.settings.prior
    t0 = time.perf_counter()
    job.progress.update("loading", 0.0)
    model, space = spaces.load(ps.space, ps.device)
    t_load = time.perf_counter() - t0
    from ..spaces import pose as P

    centre, scale = frame(job.points, job.settings, job.origin)
    normals = job.normals if ps.use_normals else None
    t0 = time.perf_counter()
    job.progress.update("fitting", 0.0)
    if ps.frame == "pose":
        base = P.Pose(centre, scale, up=P.up_rotation(ps.up))
        code, fitted, info = P.search(model, space, job.points, normals, base,
                                      iterations=ps.iterations, yaws=ps.starts,
                                      progress=job.progress, seed=job.settings.seed,
                                      code_weight=ps.pose_prior)
    else:
        fitted = P.Pose(centre, scale)
        code, info = model.fit(space, fitted.to_space(job.points), normals,
                               iterations=ps.iterations, progress=job.progress,
                               seed=job.settings.seed)
    t_fit = time.perf_counter() - t0
    inner = model.field(space, code, progress=job.progress)
    units = fitted.units

    def field(q):
        values, ok = inner(fitted.to_space(q))
        return (values * units).astype(np.float32), ok

    residual = float(info.get("residual", float("nan")))
    stats = {"prior": {"space": str(ps.space), "kind": model.id, "residual": residual,
                       "residual_median": info.get("residual_median"),
                       "nearest": info.get("nearest"),
                       "nearest_distance": info.get("nearest_distance"),
                       "iterations": info.get("iterations"), "frame": ps.frame,
                       "centre": [float(v) for v in centre], "scale": scale}}
    grid = None
    if ps.frame == "pose":
        stats["prior"]["pose"] = fitted.report(job.origin) | {
            "residual": residual, "starts": info.get("starts"), "up": ps.up}
        grid = sphere_grid(fitted, job.settings)
    flat = np.asarray(code, dtype=np.float64).ravel()
    if flat.size <= MAX_REPORTED_CODE:  # a latent code; not a feed-forward model's point set
        stats["prior"]["code"] = [float(v) for v in flat]
    limit = model.residual_warning
    # judged in the cloud's own size (its fit frame's units): a pose that shrank the cloud
    # would otherwise make it look nearer than it is
    judged = residual / fitted.scale
    if limit is not None and not judged <= limit:
        stats["method_warning"] = (
            f"the cloud is far from the shape space: the fitted surface misses the points by "
            f"{judged:.3f} on average, in units of the space's unit sphere (shapes like the "
            f"training ones "
            f"stay under {limit}); the mesh shows the nearest shape the space knows")

    def post(mesh):
        mesh, dropped = mesh.drop_small_pieces(ps.min_piece)
        stats["prior"]["dropped_pieces"] = dropped
        return mesh, 0

    return Prepared(field=field, stats=stats, timings={"load_space": t_load, "fit": t_fit},
                    post=post, grid=grid)


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    from .neural import TORCH_BYTES

    return {"grid": grid_bytes + TORCH_BYTES}


METHOD = Method(
    id="prior", label="Prior",
    description="Fit a learned shape space (DeepSDF, IM-NET, ONet or SAP) to the points: "
                "completes sparse and partial scans (needs torch and a space file)",
    settings=PriorSettings, prepare=prepare, memory=memory, requires=("torch",),
    needs_normals=False, grid=make_grid, check=check, exclusive=("space",),
    no_surface=("the learned field never reaches its surface level inside the grid: the space "
                "sees no shape of its kind in these points, whatever their normals. The space "
                "may know too few shapes, or be trained too briefly, for one like this (a fast "
                "preset on a few dozen shapes), or the cloud may not sit in the space's frame. "
                "Check the fit residual (--json), try --frame space for a scan already in the "
                "space's frame, or train the space on more shapes or longer (--preset "
                "reference)."),
    phases={"cleaning": 0.02, "normals": 0.02, "loading": 0.03, "fitting": 0.6,
            "evaluating grid": 0.3, "meshing": 0.03},
)
