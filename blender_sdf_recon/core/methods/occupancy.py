"""Occupancy: IM-NET's occupancy decoder (``core/spaces/imnet/model.py``, without a latent code)
fitted to this one cloud; needs torch.

Labels (:func:`labels`)
    The training points are the Neural method's (:class:`..neural.Samples`, in the cloud's
    unit-sphere frame): ``p + e n`` around every point, half of them with the small noise, and
    a share uniform in the extraction grid's box. A sample's signed distance is its Neural
    target (``target``: ``e`` along its point's normal, so ``p - e n`` is inside and ``p + e n``
    outside; or the tangent-plane distance at its nearest point, which stays right near thin
    parts; ``mixed``: ``e`` for the near samples); a space sample's sign is the coarse Poisson
    indicator's, which a few wrong normals do not turn. The label is the occupancy ``F = 1``
    where that distance is negative (inside), else 0.

Loss
    IM-NET's weighted squared error ``sum w |f - F|^2 / sum w`` (:func:`..imnet.weighted_mse`):
    ``w = 1`` for samples within one sample noise (``noise_std``) of the surface, ``far_weight``
    for the others: the surface matters more, small errors far from it are forgiven.

The field
    The mesh is the decoder's 0.5 level. The extraction sees IM-NET's signed value
    ``(0.5 - f) * s`` (:data:`..imnet.TRANSITION`'s convention, negative inside) with
    ``s = 2 * noise_std * radius``, in the cloud's units: the value saturates at +-one sample
    noise, the band the surface samples span, beyond which an occupancy says nothing about the
    distance. Near the surface the value is the distance times ``s / w``, ``w`` the decoder's
    transition width (1 / median |grad f| at the points, reported as
    ``stats["occupancy"]["transition_width_rel"]``, in units of the radius; a fraction of the
    sample noise). The zero crossings, so the mesh, do not depend on ``s``; only the adaptive
    extraction's "near the surface" test does. Scaling by ``w`` itself (a first-order
    distance) saturates under one cell at grid 128, and the extraction then refines every
    block: many times the field evaluations for the same mesh (bench/occupancy_bench.py, the
    sweep's "field scaled by the transition width"; docs/benchmarks.md, *Measurements quoted
    in the code*).

Pieces far from the points (:func:`far_pieces`)
    Beyond the surface samples' band only the space samples label the decoder, and between them
    its leaky ReLUs extrapolate linearly: some settings left a closed speck of a few dozen faces
    in a corner of the grid's box, and on bunny-500 a flat one under the bunny's open base
    (the sweep's "far pieces kept"). The cloud's surface passes through its points, so pieces
    with no vertex within one sample noise (``s / 2``) of a point are none of it and are
    dropped.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from ..errors import ResourceError, SDFReconError
from ..spec import device_spec, spec, threads_spec
from . import Method, Prepared
from .neural import TARGETS, NeuralSettings

PRESETS = [
    ("fast", "Fast", "Measured for seconds of training on a CPU "
                     "(bench/occupancy_bench.py)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]


@dataclass
class OccupancySettings:
    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset", cli="--occupancy-preset")
    width: int = spec(128, "Width of the first hidden layer; each next one is half as wide, "
                      "down to Narrowest Layer (IM-NET's decoder)", min=4, max=4096,
                      label="Width", advanced=True, cli="--occupancy-width")
    num_layers: int = spec(4, "Hidden layers (the output layer not counted)", min=1, max=16,
                           label="Hidden Layers", advanced=True, cli="--occupancy-layers")
    min_width: int = spec(64, "The narrowest a hidden layer gets", min=1, max=4096,
                          label="Narrowest Layer", advanced=True, cli="--occupancy-min-width")
    skip: bool = spec(True, "Copy the input (x, y, z) into every hidden layer (IM-NET's skip "
                      "connections)", label="Skip Connections", advanced=True,
                      cli="--occupancy-skip")
    target: str = spec("mixed", "Which side a sample p + e*n is on: 'normal' is the sign of e "
                       "(p - e*n inside, p + e*n outside); 'nearest' the side of p''s nearest "
                       "input point's tangent plane, which stays right near thin parts",
                       choices=TARGETS, label="Labels", advanced=True,
                       cli="--occupancy-target")
    samples_per_point: int = spec(100, "Training samples p + e*n drawn per input point", min=1,
                                  max=10000, label="Samples per Point", advanced=True,
                                  cli="--occupancy-samples")
    noise_std: float = spec(0.05, "Standard deviation of e, in units of the cloud's radius",
                            min=1e-5, max=1.0, label="Sample Noise", advanced=True,
                            cli="--occupancy-noise")
    near_fraction: float = spec(0.5, "Fraction of the samples drawn with Near Noise instead "
                                "of Sample Noise", min=0.0, max=1.0, label="Near Fraction",
                                advanced=True, cli="--occupancy-near-fraction")
    near_noise_std: float = spec(0.01, "Standard deviation of the near samples' noise, in "
                                 "units of the radius", min=1e-5, max=1.0, label="Near Noise",
                                 advanced=True, cli="--occupancy-near-noise")
    space_samples: float = spec(0.3, "Extra samples uniform in the grid's box, as a fraction "
                                "of the surface samples, signed by a coarse Poisson indicator "
                                "(nothing far from the points is left to chance)", min=0.0,
                                max=10.0, label="Space Samples", advanced=True,
                                cli="--occupancy-space-samples")
    far_weight: float = spec(0.5, "Loss weight of samples farther than Sample Noise from the "
                             "surface (those within weigh 1)", min=0.0, max=1.0,
                             label="Far Weight", advanced=True, cli="--occupancy-far-weight")
    lr: float = spec(1e-2, "Adam learning rate (the peak of the one-cycle schedule)", min=1e-7,
                     max=1.0, label="Learning Rate", advanced=True, cli="--occupancy-lr")
    batch_size: int = spec(512, "Samples per optimisation step", min=1, max=1 << 22,
                           label="Batch Size", advanced=True, cli="--occupancy-batch-size")
    steps: int = spec(6000, "Optimisation steps", min=1, max=10**8, label="Steps",
                      advanced=True, cli="--occupancy-steps")
    device: str = device_spec(cli="--occupancy-device")
    drop_far: bool = spec(True, "Remove closed pieces of the mesh that come no nearer to any "
                          "input point than one sample noise (specks the decoder leaves in the "
                          "grid's corners, where few space samples land, and under open parts "
                          "of the cloud)",
                          label="Drop Far Pieces", advanced=True, cli="--occupancy-drop-far")
    threads: int = threads_spec(cli="--occupancy-threads")

    def check(self) -> None:
        """Checks beyond each field's own (run by ``settings.validate``)."""
        if self.min_width > self.width:
            raise SDFReconError(f"occupancy: Narrowest Layer ({self.min_width}) is wider than "
                                f"Width ({self.width}); make it at most the width.")
        n = decoder_parameters(self)
        if n > MAX_PARAMETERS:
            raise ResourceError(f"occupancy: the decoder would have {n:,} weights (about "
                                f"{4 * n / 1024**3:.1f} GB), more than the {MAX_PARAMETERS:,} "
                                "this add-on builds; use fewer hidden layers or a smaller "
                                "Width or Narrowest Layer.")


#: decoders with more weights than this are refused (Neural's bound)
MAX_PARAMETERS = 64_000_000


def decoder_parameters(oc: OccupancySettings) -> int:
    """How many numbers the decoder ``oc`` describes, counted before anything is built."""
    from ..spaces.imnet import model as imnet

    return sum(i * o + o for i, o in imnet.decoder_widths(0, oc.width, oc.num_layers, oc.skip,
                                                          oc.min_width))


#: fields a preset does not set: which preset it is, where and on how many threads it runs
_NOT_PRESET = ("preset", "device", "threads")
#: the fast preset is the field defaults (one place to change it; bench/occupancy_bench.py)
OCCUPANCY_PRESETS: dict[str, dict] = {
    "fast": {f.name: f.default for f in fields(OccupancySettings) if f.name not in _NOT_PRESET},
}


def occupancy_preset(name: str, **overrides) -> OccupancySettings:
    """OccupancySettings holding preset ``name``'s values, then ``overrides``."""
    if name not in OCCUPANCY_PRESETS:
        raise SDFReconError(f"unknown occupancy preset '{name}'; choose one of "
                            f"{', '.join(OCCUPANCY_PRESETS)}.")
    return OccupancySettings(preset=name, **{**OCCUPANCY_PRESETS[name], **overrides})


# --------------------------------------------------------------------------------------------
# labels


def _sampling(oc: OccupancySettings):
    """The Neural sampler's settings that draw these samples."""
    # space samples closer than twice the sample noise are dropped: this near the surface the
    # surface samples say which side is which, and a coarse indicator's sign is least sure
    return NeuralSettings(samples_per_point=oc.samples_per_point, noise_std=oc.noise_std,
                          near_fraction=oc.near_fraction, near_noise_std=oc.near_noise_std,
                          target=oc.target, space_samples=oc.space_samples,
                          clamp=2.0 * oc.noise_std, val_fraction=0.0)


def labels(points: np.ndarray, normals: np.ndarray, oc: OccupancySettings, seed: int = 0,
           progress=None, box=None):
    """Training samples of a cloud already in its unit-sphere frame: (x (M, 3) float32,
    occupancy (M, 1) float32, 1 inside and 0 outside, loss weight (M, 1) float32).

    ``box`` (lo, hi), the extraction grid's box in the same frame, is where the space samples
    are drawn: a decoder of leaky ReLUs extrapolates linearly into any corner left without
    labels, and on bunny-1000 that left closed specks on the faces of the grid's box (it is
    rounded up to whole blocks, so it is larger than the padded bounding box)."""
    from ..fields.neural import Samples

    x, sdf = Samples(points, normals, _sampling(oc), seed, progress,
                     space_bounds=box).draw_train()
    occ = (sdf < 0).astype(np.float32)
    weight = np.where(np.abs(sdf) <= oc.noise_std, 1.0, oc.far_weight).astype(np.float32)
    return x, occ, weight


# --------------------------------------------------------------------------------------------
# the model


class Occupancy:
    """A trained occupancy decoder with what is needed to evaluate it in local coordinates."""

    def __init__(self, decoder, center, radius, settings: OccupancySettings, device,
                 value_scale: float, history: dict):
        self.decoder = decoder
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        self.settings = settings
        self.device = device
        #: the field's (0.5 - f) * value_scale (see the module docstring)
        self.value_scale = float(value_scale)
        self.history = history

    def occupancy(self, q: np.ndarray, batch: int = 1 << 12, progress=None) -> np.ndarray:
        """(n,) float32 occupancy at local points ``q`` (1 inside, 0 outside)."""
        from ..runtime import load_torch

        torch = load_torch()
        x = ((np.asarray(q, dtype=np.float64) - self.center) / self.radius).astype(np.float32)
        out = np.empty(len(x), dtype=np.float32)
        self.decoder.eval()
        with torch.inference_mode():
            for start in range(0, len(x), batch):
                if progress is not None:
                    progress.check()
                xb = torch.from_numpy(x[start:start + batch]).to(self.device)
                out[start:start + len(xb)] = self.decoder(xb).squeeze(-1).float().cpu().numpy()
        return out

    def field(self, progress=None):
        """An extraction field: local points -> ((0.5 - f) * value_scale, None)."""
        scale = np.float32(self.value_scale)

        def f(q):
            return (np.float32(0.5) - self.occupancy(q, progress=progress)) * scale, None

        return f


#: points the transition width is measured at (a subset of a large cloud)
GRADIENT_POINTS = 4096


def _gradient_scale(torch, decoder, x: np.ndarray, device) -> float:
    """Median |grad f| at the points ``x`` (unit-sphere frame): how steeply the decoder goes
    from outside to inside where the surface is."""
    x = x[:: max(1, len(x) // GRADIENT_POINTS)]
    xt = torch.from_numpy(x.astype(np.float32)).to(device).requires_grad_(True)
    (grad,) = torch.autograd.grad(decoder(xt).sum(), xt)
    value = float(torch.median(grad.norm(dim=1)))
    return value if math.isfinite(value) else 0.0


def train(points: np.ndarray, normals: np.ndarray, settings, progress=None,
          box=None) -> Occupancy:
    """Fit an occupancy decoder to an oriented cloud (local coordinates). ``box``: (lo, hi) of
    the extraction grid (local coordinates; default: the padded bounding box). Seeded inside
    ``torch.random.fork_rng``: the same cloud and seed give the same decoder on a CPU."""
    from ..runtime import load_torch

    torch = load_torch()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        return _train(torch, points, normals, settings, progress, box)


def _train(torch, points, normals, settings, progress, box) -> Occupancy:
    from ..fields.neural import MAX_SAMPLES, _lr_lambda, normalisation
    from ..progress import ensure
    from ..runtime import resolve_device
    from ..runtime.training import Loop
    from ..spaces.imnet import model as imnet

    progress = ensure(progress)
    oc = settings.occupancy
    device = resolve_device(oc.device)
    timings = {}
    t0 = time.perf_counter()
    progress.update("sampling", 0.0)
    total = len(points) * oc.samples_per_point * (1.0 + oc.space_samples)
    if total > MAX_SAMPLES:
        most = max(1, int(MAX_SAMPLES / len(points) / (1 + oc.space_samples)))
        raise ResourceError(f"{len(points):,} points x {oc.samples_per_point} samples per point "
                            f"is {total:,.0f} training samples, more than {MAX_SAMPLES:,}; "
                            f"lower Samples per Point to at most {most}.")
    center, radius = normalisation(points)
    p_norm = (points - center) / radius
    if box is not None:
        box = tuple((np.asarray(b, dtype=np.float64) - center) / radius for b in box)
    x, occ, weight = labels(p_norm, normals, oc, settings.seed, progress, box)
    timings["sampling"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    decoder = imnet.build_decoder(0, oc.width, oc.num_layers, oc.skip, oc.min_width)
    decoder.to(device).train()
    opt = torch.optim.Adam(decoder.parameters(), lr=oc.lr)
    total_steps = oc.steps
    n = len(x)
    batch = min(oc.batch_size, n)
    steps_per_epoch = max(1, n // batch)
    # Neural's one cycle: warm up over the first 10% of the steps, then a cosine to 0.2%
    schedule = _lr_lambda(NeuralSettings(lr_schedule="onecycle"), total_steps, steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    xt, yt, wt = (torch.from_numpy(a).to(device) for a in (x, occ, weight))
    gen = torch.Generator(device="cpu").manual_seed(settings.seed)
    history = {"train": []}
    # the bar (and the loss history) every 16 steps, each the mean since the last; a cancel
    # is honoured within one step
    loop = Loop(progress, total_steps, every=16, first=False, window=True)
    epochs = -(-total_steps // steps_per_epoch)
    while not loop.done:
        perm = torch.randperm(n, generator=gen).to(device)
        for b in range(steps_per_epoch):
            if loop.done:
                break
            idx = perm[b * batch:(b + 1) * batch]
            opt.zero_grad(set_to_none=True)
            loss = imnet.weighted_mse(decoder(xt[idx]), yt[idx], wt[idx])
            loss.backward()
            opt.step()
            sched.step()
            shown = loop.stepped(float(loss.detach()),
                                 detail=f"step {loop.step + 1:,} of {total_steps:,}")
            if shown is not None:
                history["train"].append(shown)
    decoder.eval()
    gradient = _gradient_scale(torch, decoder, p_norm, device)
    timings["training"] = time.perf_counter() - t0
    history.update({"steps": loop.step, "epochs": epochs, "final_loss": history["train"][-1]
                    if history["train"] else float("nan"), "device": str(device),
                    "transition_width": 1.0 / gradient if gradient > 0 else None,
                    "timings": timings})
    return Occupancy(decoder, center, radius, oc, device, 2.0 * oc.noise_std * radius,
                     history)


# --------------------------------------------------------------------------------------------
# the method record


#: per training sample: float32 position, label and weight, their torch copies, the sampler's
#: float64 noise and signed distance
SAMPLE_BYTES = 64


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    from .neural import TORCH_BYTES

    oc = settings.occupancy
    samples = n_points * oc.samples_per_point * (1.0 + oc.space_samples)
    return {"training samples": int(SAMPLE_BYTES * samples) + TORCH_BYTES, "grid": grid_bytes}


def prepare(job) -> Prepared:
    from ..runtime import set_threads

    threads = set_threads(job.settings.occupancy.threads)
    model = train(job.points, job.normals, job.settings, job.progress, job.grid.bounds())
    history = model.history
    timings = history.pop("timings", {})
    losses = history.pop("train")
    stats = {"training": {**history, "threads": threads},
             "loss_history": {"train": losses},
             "occupancy": {"value_scale": model.value_scale,
                           "transition_width_rel": history["transition_width"]}}
    post = None
    if job.settings.occupancy.drop_far:
        post = far_pieces(job.points, job.settings.occupancy.noise_std * model.radius,
                          stats["occupancy"])
    return Prepared(field=model.field(progress=job.progress), stats=stats, timings=timings,
                    post=post, model=model)


def far_pieces(points: np.ndarray, distance: float, report: dict):
    """A post-step removing the mesh's connected pieces with no vertex within ``distance`` of
    a point (the count goes to ``report["dropped_pieces"]``; see the module docstring)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)

    def post(mesh):
        report["dropped_pieces"] = 0
        if mesh.num_faces == 0:
            return mesh, 0
        labels = mesh.component_labels()
        d, _ = tree.query(mesh.vertices, distance_upper_bound=distance)
        near = np.bincount(labels, weights=d[mesh.faces].min(axis=1) <= distance) > 0
        if near.all():
            return mesh, 0
        if not near.any():  # nothing is near the points: keep it all rather than no mesh
            return mesh, 0
        keep = near[labels]
        report["dropped_pieces"] = int((~near).sum())
        return mesh.remove_faces(keep), int((~keep).sum())

    return post


METHOD = Method(
    id="occupancy", label="Occupancy",
    description="An IM-NET occupancy decoder fitted to this point cloud (needs torch)",
    settings=OccupancySettings, prepare=prepare, memory=memory, requires=("torch",),
    phases={"cleaning": 0.01, "normals": 0.01, "sampling": 0.02, "training": 0.86,
            "evaluating grid": 0.08, "meshing": 0.02},
    presets=OCCUPANCY_PRESETS,
)
