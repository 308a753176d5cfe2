"""Neural SDF decoder trained per shape (DeepSDF-style). torch is imported inside functions only,
so the rest of the package works without it.

The reference recipe (preset ``reference``) follows the source documents exactly: 8 linear
layers of 512 with the input concatenated back after layer 4 (which outputs 509), weight norm,
one learnable PReLU slope and dropout 0.1 after layers 1-7, tanh output; samples p + e n with
e ~ N(0, 0.05^2), 100 per point, in the unit sphere; clamped L1 (sigma 0.1); AdamW (lr 1e-4,
weight decay 1e-4), batch 512, 100 epochs, learning rate x0.1 at epochs 40 and 50; the weights
with the lowest validation loss are kept.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..cloud.neighbors import touched
from ..errors import ModelFileError, ResourceError, SDFReconError
from ..io import modelfile
from ..meshing.frame import unit_sphere
from ..progress import CheckOnly, Progress, cancellable, ensure
from ..runtime import (
    autocast_dtype,
    load_torch,
    resolve_device,
    set_threads,
)
from ..runtime.training import Loop
from ..spec import ACTIVATIONS, PRECISIONS, SCHEDULES, device_spec, spec, threads_spec

if TYPE_CHECKING:
    from ..settings import ReconstructionSettings

# --------------------------------------------------------------------------------------------
# the settings (the Neural method's: methods/neural.py registers them)

PRESETS = [
    ("fast", "Fast", "Small network, large batches, one-cycle schedule: seconds, not minutes"),
    ("reference", "Reference", "The source documents' DeepSDF recipe, unchanged (slow)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]
TARGETS = [
    ("normal", "Along normal", "e: the signed distance along the sample's own point normal"),
    ("nearest", "Nearest plane", "Signed distance to the tangent plane of the nearest input "
                                 "point"),
    ("mixed", "Mixed", "Along the normal for the near samples, nearest plane for the others"),
]

@dataclass
class NeuralSettings:
    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset")
    hidden_dim: int = spec(128, "Width of every hidden layer", label="Width", min=8, max=4096,
                           advanced=True)
    num_layers: int = spec(5, "Number of linear layers, the output layer included", min=2, max=32,
                           label="Layers", advanced=True)
    skip_layer: int = spec(0, "The input (x, y, z) is concatenated back after this many layers "
                           "(that layer outputs width - 3); 0 for none", min=0, max=31,
                           label="Skip After Layer", advanced=True)
    weight_norm: bool = spec(False, "Weight normalisation on the hidden layers", advanced=True,
                             label="Weight Norm")
    activation: str = spec("ssilu30", "Activation after each hidden layer", choices=ACTIVATIONS,
                           advanced=True, label="Activation")
    dropout: float = spec(0.0, "Dropout probability after each hidden layer", min=0.0, max=0.9,
                          advanced=True, label="Dropout")
    geometric_init: bool = spec(True, "Initialise the network as the SDF of a sphere (SAL)",
                                advanced=True, label="Geometric Init")
    output_tanh: bool = spec(False, "tanh on the output (bounds the SDF to the unit radius)",
                             advanced=True, label="Tanh Output")
    target: str = spec("mixed", "Training target of a sample p' = p + e*n: 'normal' is e, the "
                       "signed distance along its point's normal (DeepSDF); 'nearest' is the "
                       "tangent-plane distance at p''s nearest input point, which stays right "
                       "near thin parts", choices=TARGETS, advanced=True, label="Target")
    near_fraction: float = spec(0.5, "Fraction of the samples drawn with the small noise "
                                "(Near Noise) instead of Sample Noise", min=0.0, max=1.0,
                                advanced=True, label="Near Fraction")
    space_samples: float = spec(0.1, "Extra samples drawn uniformly in the grid's box, as a "
                                "fraction of the surface samples; their target is the tangent-"
                                "plane distance near the points and the inside/outside sign of "
                                "their region farther away (as the tangent method decides it), "
                                "so nothing unseen is left to chance", min=0.0, max=10.0,
                                advanced=True, label="Space Samples")
    near_noise_std: float = spec(0.01, "Standard deviation of the near samples' noise, in units "
                                 "of the radius", min=1e-5, max=1.0, advanced=True,
                                 label="Near Noise")
    samples_per_point: int = spec(100, "Training samples p + e*n drawn per input point", min=1,
                                  max=10000, advanced=True, label="Samples per Point")
    noise_std: float = spec(0.05, "Standard deviation of e, in units of the cloud's radius",
                            min=1e-5, max=1.0, advanced=True, label="Sample Noise")
    clamp: float = spec(0.1, "Clamp distance of the L1 loss (sigma), in units of the radius",
                        min=1e-4, max=10.0, advanced=True, label="Loss Clamp")
    val_fraction: float = spec(0.0, "Fraction of the points held out for validation (0: every "
                               "point trains and the checkpoint is chosen by the training loss)",
                               min=0.0, max=0.9, advanced=True, label="Validation Fraction")
    lr: float = spec(5e-3, "AdamW learning rate (peak rate for one cycle)", min=1e-7, max=1.0,
                     advanced=True, label="Learning Rate")
    weight_decay: float = spec(0.0, "AdamW weight decay", min=0.0, max=1.0, advanced=True,
                               label="Weight Decay")
    batch_size: int = spec(512, "Samples per optimisation step", min=1, max=1 << 22,
                           advanced=True, label="Batch Size")
    epochs: int = spec(1000, "Passes over the training samples", min=1, max=100000,
                       advanced=True, label="Epochs")
    max_steps: int = spec(2400, "Stop after this many optimisation steps (0: no limit)", min=0,
                          max=10**8, advanced=True, label="Max Steps")
    lr_schedule: str = spec("onecycle", "Learning-rate schedule", choices=SCHEDULES,
                            advanced=True, label="Schedule")
    lr_milestones: str = spec("", "Epochs at which the step schedule multiplies the rate by "
                              "gamma (comma separated)", advanced=True, label="Milestones")
    lr_gamma: float = spec(0.1, "Factor of the step schedule", min=0.0, max=1.0, advanced=True,
                           label="Gamma")
    resample: bool = spec(False, "Draw fresh samples every epoch instead of reusing one set",
                          advanced=True, label="Resample Each Epoch")
    ema: float = spec(0.0, "Average the weights over training (exponential moving average with "
                      "this decay; 0: off); the average is what gets validated and kept, and "
                      "is smoother than the last step's weights", min=0.0, max=0.9999,
                      advanced=True, label="Weight Averaging")
    patience: int = spec(0, "Stop when validation loss has not improved for this many epochs "
                         "(0: never)", min=0, max=100000, advanced=True, label="Patience")
    compile: bool = spec(False, "torch.compile the network before training (pays only for long "
                         "runs: compiling takes tens of seconds)", advanced=True,
                         label="Compile")
    precision: str = spec("fp32", "Arithmetic precision", choices=PRECISIONS, advanced=True,
                          label="Precision")
    device: str = device_spec()
    threads: int = threads_spec()
    save_model: str = spec("", "Save the trained decoder to this file (a torch .pt archive); "
                           "empty: next to the .blend in the UI, not saved in the CLI",
                           ui=False, subtype="FILE_PATH", label="Save Model")
    load_model: str = spec("", "Use this saved decoder instead of training", ui=False,
                           subtype="FILE_PATH", label="Load Model")

    def milestones(self) -> list[int]:
        text = self.lr_milestones.strip()
        if not text:
            return []
        try:
            return sorted(int(x) for x in text.replace(";", ",").split(",") if x.strip())
        except ValueError:
            raise SDFReconError(f"learning-rate milestones '{self.lr_milestones}' must be whole "
                                "epoch numbers separated by commas, e.g. '40,50'.") from None

    def check(self) -> None:
        """Checks beyond each field's own (run by ``settings.validate``)."""
        self.milestones()


#: NeuralSettings fields a preset does not set: which preset it is, where and on how many threads
#: it runs, its files
_NOT_PRESET = ("preset", "device", "threads", "save_model", "load_model")
#: the fast preset is the NeuralSettings defaults (one place to change it)
_PRESET_DEFAULTS = {f.name: f.default for f in fields(NeuralSettings) if f.name not in _NOT_PRESET}

#: the values each neural preset sets (every NeuralSettings field except ``_NOT_PRESET``)
NEURAL_PRESETS: dict[str, dict] = {
    # the default, i.e. the NeuralSettings field defaults; every choice is measured in
    # bench/fast_ablation.py (docs/benchmarks.md, *Fast preset ablation*): a 4x128 MLP with a
    # smooth ReLU (x sigmoid(30x): smooth between sparse points, a rounder sphere than the
    # sharper x sigmoid(50x), and geometric initialisation still starts it as a sphere
    # SDF), no weight norm or dropout, half the samples close to the surface, nearest-plane
    # targets away from it (right near thin parts), 10% space samples that fix the sign far from
    # the points, every point used for training, random batches of 512, a one-cycle schedule
    # over 2400 steps (more, smaller steps beat fewer big ones at the same cost), in float32
    # (bfloat16 autocast is no faster at batch 512 on this CPU and its rounding leaves ripples
    # that lower the sphere's normal consistency)
    "fast": _PRESET_DEFAULTS,
    # the source documents' DeepSDF recipe, unchanged
    "reference": {
        "hidden_dim": 512, "num_layers": 8, "skip_layer": 4, "weight_norm": True,
        "activation": "prelu", "dropout": 0.1, "geometric_init": False, "output_tanh": True,
        "target": "normal", "near_fraction": 0.0, "near_noise_std": 0.01, "space_samples": 0.0,
        "samples_per_point": 100, "noise_std": 0.05, "clamp": 0.1, "val_fraction": 0.2,
        "lr": 1e-4, "weight_decay": 1e-4, "batch_size": 512, "epochs": 100, "max_steps": 0,
        "lr_schedule": "step", "lr_milestones": "40,50", "lr_gamma": 0.1, "patience": 0,
        "ema": 0.0, "resample": False, "compile": False, "precision": "fp32",
    },
}


def neural_preset(name: str, **overrides) -> NeuralSettings:
    """NeuralSettings holding preset ``name``'s values, then ``overrides``."""
    if name not in NEURAL_PRESETS:
        raise SDFReconError(f"unknown neural preset '{name}'; choose one of "
                            f"{', '.join(NEURAL_PRESETS)}.")
    values = dict(NEURAL_PRESETS[name])
    values.update(overrides)
    return NeuralSettings(preset=name, **values)


MODEL_FORMAT = "blender_sdf_recon.decoder"
#: more training samples than this are refused (each costs about 40 bytes with its target)
MAX_SAMPLES = 40_000_000
MODEL_VERSION = 1
#: decoders with more weights than this are refused before they are built (a file saying
#: 60000 x 32 would otherwise ask for 14 GB); the reference recipe has 1.8 million
MAX_DECODER_PARAMETERS = 64_000_000
#: the settings fields that define the network's shape (what a saved file must match)
ARCH_FIELDS = ("hidden_dim", "num_layers", "skip_layer", "weight_norm", "activation", "dropout")


# --------------------------------------------------------------------------------------------
# the network


def build_decoder(ns: NeuralSettings, init_radius: float = 0.5):
    """The decoder described by ``ns`` (an ``nn.Module`` mapping (B, 3) -> (B, 1)).
    ``init_radius``: the sphere a geometric initialisation starts from (normalised units)."""
    check_decoder_size(ns)
    torch = load_torch()
    nn = torch.nn

    class Decoder(nn.Module):
        def __init__(self):
            super().__init__()
            width, depth, skip = ns.hidden_dim, ns.num_layers, ns.skip_layer
            if skip and not 0 < skip < depth:
                raise SDFReconError(f"skip_layer {skip} must be between 1 and num_layers - 1 "
                                    f"({depth - 1}), or 0 for none.")
            if skip and width <= 3:
                raise SDFReconError("hidden_dim must exceed 3 to concatenate the input.")
            self.skip = skip
            self.tanh = ns.output_tanh
            self.layers = nn.ModuleList()
            self.acts = nn.ModuleList()
            self.drop = nn.Dropout(ns.dropout) if ns.dropout > 0 else nn.Identity()
            fan_in = 3
            for i in range(depth):
                last = i == depth - 1
                out = 1 if last else (width - 3 if skip and i + 1 == skip else width)
                layer = nn.Linear(fan_in, out)
                if ns.geometric_init:
                    _geometric_init(torch, layer, i, depth, skip, out, last, init_radius)
                if ns.weight_norm and not last:
                    layer = nn.utils.parametrizations.weight_norm(layer)
                self.layers.append(layer)
                if not last:
                    self.acts.append(_activation(nn, ns.activation))
                fan_in = width if skip and i + 1 == skip else out

        def forward(self, x):
            h = x
            last = len(self.layers) - 1
            for i, layer in enumerate(self.layers):
                if self.skip and i == self.skip:
                    h = torch.cat([h, x], dim=-1)
                h = layer(h)
                if i < last:
                    h = self.drop(self.acts[i](h))
            return torch.tanh(h) if self.tanh else h

    model = Decoder()
    if ns.geometric_init:
        _through_radius(torch, model, init_radius)
    return model


def _through_radius(torch, model, radius: float):
    """Shift the output bias so the initial zero level set passes through ``radius``. SAL's
    initialisation is exact for ReLU only: a smooth ReLU adds an offset (with x*sigmoid(30x) the
    initial sphere was far larger than asked, and runs of a few dozen steps then found no
    surface at all; docs/benchmarks.md, *Measurements quoted in the code*)."""
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(4096, 3, generator=gen)
    d = d / d.norm(dim=1, keepdim=True) * radius
    was_training, had_tanh = model.training, model.tanh
    model.eval()
    model.tanh = False  # the offset lives before the tanh
    with torch.no_grad():
        model.layers[-1].bias -= model(d).mean()
    model.tanh = had_tanh
    model.train(was_training)


def _activation(nn, name: str):
    if name == "prelu":
        return nn.PReLU(num_parameters=1)
    if name == "relu":
        return nn.ReLU()
    if name == "softplus":
        return nn.Softplus(beta=100)
    if name == "silu":
        return nn.SiLU()
    if name.startswith("ssilu"):  # x * sigmoid(beta x), a smooth ReLU (the fast preset: 30)
        beta = float(name[5:] or 10)

        class ScaledSiLU(nn.Module):
            def forward(self, x):
                return x * nn.functional.sigmoid(beta * x)
        return ScaledSiLU()
    raise SDFReconError(f"unknown activation '{name}'.")


def _geometric_init(torch, layer, i, depth, skip, out, last, radius=0.5):
    """SAL initialisation: the network starts as (roughly) the SDF of a sphere of ``radius``."""
    with torch.no_grad():
        if last:
            torch.nn.init.normal_(layer.weight, mean=math.sqrt(math.pi) / math.sqrt(
                layer.in_features), std=1e-4)
            torch.nn.init.constant_(layer.bias, -radius)
        else:
            torch.nn.init.normal_(layer.weight, 0.0, math.sqrt(2) / math.sqrt(out))
            torch.nn.init.constant_(layer.bias, 0.0)
            if skip and i == skip:  # the concatenated input starts ignored
                torch.nn.init.constant_(layer.weight[:, -3:], 0.0)


def clamped_l1(pred, target, clamp: float):
    """mean |clamp(pred, +-clamp) - clamp(target, +-clamp)| (DeepSDF's loss)."""
    torch = load_torch()
    return torch.mean(torch.abs(torch.clamp(pred, -clamp, clamp)
                                - torch.clamp(target, -clamp, clamp)))


# --------------------------------------------------------------------------------------------
# data


def normalisation(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (the mean) and scale (largest distance to it) that map the cloud into the unit
    sphere."""
    center, scale = unit_sphere(points, "mean")
    if not scale > 0:
        raise SDFReconError("all points are at the same position; nothing to learn.")
    return center, scale


class Samples:
    """Training and validation samples p + e n (normalised coordinates) and their targets.

    Points are split (seeded) into training and validation sets first, so validation measures
    the surface between training points, not the same points again. With ``near_fraction`` a
    share of the samples uses the smaller ``near_noise_std``. The target is e (``"normal"``),
    the tangent-plane distance at the sample's nearest point of its own set (``"nearest"``), or
    e for the near samples and the nearest plane for the others (``"mixed"``). ``draw_train``
    can be called again for fresh samples each epoch.
    """

    def __init__(self, points, normals, ns: NeuralSettings, seed: int, progress=None,
                 space_bounds=None):
        self.points, self.normals, self.ns = points, normals, ns
        self.space_bounds = space_bounds  # the space samples' box (SpaceSampler's ``bounds``)
        self.progress = progress  # the neighbour queries over every sample check it
        self.rng = np.random.default_rng(seed)
        n = len(points)
        order = self.rng.permutation(n)
        n_val = int(round(ns.val_fraction * n)) if ns.val_fraction > 0 else 0
        if n_val >= n:
            n_val = n - 1
        self.val_idx, self.train_idx = order[:n_val], order[n_val:]
        self._trees = {}
        self._space = None

    def _tree(self, name, idx):
        from scipy.spatial import cKDTree

        if name not in self._trees:
            self._trees[name] = cKDTree(self.points[idx])
            if self.progress is not None:
                self.progress.check()  # the build itself cannot be interrupted
        return self._trees[name]

    #: points whose samples are made at a time (and a cancel checked between): bounds the
    #: float64 temporaries to a few tens of MB whatever the cloud
    BLOCK = 1 << 10

    def _expand(self, idx, name, rng, extra: int = 0):
        """(x, y) of ``idx``'s samples, in arrays with ``extra`` more rows after them (for the
        space samples: one allocation, no copy of tens of millions of rows to join them)."""
        ns, points, normals = self.ns, self.points, self.normals
        k = ns.samples_per_point
        near = int(round(ns.near_fraction * k)) if ns.near_fraction > 0 else 0
        rows_out = len(idx) * k + extra
        x = touched((rows_out, 3), np.float32, self.progress)
        y = touched((rows_out, 1), np.float32, self.progress)
        own_points, own_normals = points[idx], normals[idx]
        tree = self._tree(name, idx) if ns.target in ("nearest", "mixed") else None
        for start in range(0, len(idx), self.BLOCK):
            if self.progress is not None:
                self.progress.check()
            rows = slice(start, start + self.BLOCK)
            # drawn block by block: the same numbers as one draw of (len(idx), k), without a
            # second-long uncancellable call on a large cloud
            e = rng.normal(0.0, ns.noise_std, size=(len(own_points[rows]), k))
            if near:
                e[:, :near] *= ns.near_noise_std / ns.noise_std
            p = (own_points[rows][:, None, :] + e[..., None] * own_normals[rows][:, None, :]
                 ).reshape(-1, 3)
            target = e.reshape(-1)
            if tree is not None:
                _, j = tree.query(p, workers=-1)
                plane = np.einsum("ij,ij->i", p - own_points[j], own_normals[j])
                if ns.target == "nearest":
                    target = plane
                else:
                    far = np.ones(e.shape, dtype=bool)
                    far[:, :near] = False
                    target = np.where(far.reshape(-1), plane, target)
            out = slice(start * k, start * k + len(p))
            x[out], y[out, 0] = p, target
        return x, y

    def draw_train(self, rng=None):
        rng = rng or self.rng
        near = len(self.train_idx) * self.ns.samples_per_point
        space = int(round(self.ns.space_samples * near)) if self.ns.space_samples > 0 else 0
        # one allocation for both kinds, written in cancellable blocks: joining the surface
        # and space samples by np.concatenate was a long stretch that no cancel could stop
        # (docs/benchmarks.md, *How soon a cancel is seen*)
        x, y = self._expand(self.train_idx, "train", rng, extra=space)
        if space:
            if self._space is None:
                self._space = SpaceSampler(self.points[self.train_idx],
                                           self.normals[self.train_idx],
                                           progress=self.progress, bounds=self.space_bounds)
            kept = self._space.draw(space, rng, min_distance=self.ns.clamp,
                                    out=(x[near:], y[near:]))
            x, y = x[:near + kept], y[:near + kept]
        return x, y

    def draw_val(self, rng=None):
        if not len(self.val_idx):
            return None
        return self._expand(self.val_idx, "val", rng or self.rng)


def make_samples(points: np.ndarray, normals: np.ndarray, ns: NeuralSettings, seed: int):
    """(training samples, validation samples or None), each (x (M, 3), target (M, 1))."""
    samples = Samples(points, normals, ns, seed)
    return samples.draw_train(), samples.draw_val()


class SpaceSampler:
    """Points uniform in the padded bounding box, away from the surface: their target's size
    is the tangent method's (the nearest plane's distance in the trusted band, the distance to
    the points beyond it), its sign that of a coarse Poisson indicator of the cloud.

    The sign used to come from the tangent method too (the nearest plane, or the region's
    side), and one wrongly oriented normal then turned a whole band or region: on the thin
    stick figure with flipped normals repaired (a few left wrong on limbs thinner than the
    spacing) the decoder's Chamfer was several times that with clean normals. The Poisson
    indicator integrates every point, so a few wrong normals do not move its sign far from the
    surface: most of that loss is gone, the clean clouds unchanged (bench/repair_bench.py;
    docs/benchmarks.md, *Reconstruction after Repair Normals*).

    Samples whose target is under ``min_distance`` are dropped: near the surface a nearest plane
    is a facet (it sags between points), and the surface samples describe that region better;
    beyond the loss's clamp distance only the sign matters, which is what these samples are
    for."""

    #: cells of the Poisson grid that signs the samples (a finer grid gave the same results:
    #: docs/benchmarks.md, *Measurements quoted in the code*; the samples lie at least the loss
    #: clamp, about two cells, from the surface)
    SIGN_RESOLUTION = 64

    def __init__(self, points, normals, padding=0.1, coarse=32, progress=None, bounds=None):
        from ..meshing.grid import make_grid
        from .poisson import solve_field
        from .tangent import TangentPlaneField, cutoff_distance

        g = make_grid(points, coarse, padding, multiple=1)
        self.grid = g
        #: (lo, hi) of the box the samples are drawn in: the padded bounding box, or ``bounds``
        #: (a method whose field has no sign of its own far from the points gives the
        #: extraction grid's box, so no corner of it is left unlabelled)
        self.bounds = g.bounds() if bounds is None else (np.asarray(bounds[0], dtype=float),
                                                         np.asarray(bounds[1], dtype=float))
        self.progress = progress
        self.field = TangentPlaneField(points, normals,
                                       cutoff_distance(points, 4.0, g.spacing, 2.0, progress))
        self.sign_field, _ = solve_field(
            points, normals, make_grid(points, self.SIGN_RESOLUTION, padding),
            progress=CheckOnly(progress))

    #: samples drawn at a time, a cancel checked between: a tangent-plane query and a
    #: trilinear sign lookup each, a fraction of a second on one core (docs/benchmarks.md,
    #: *Measurements quoted in the code*)
    BLOCK = 1 << 14

    def draw(self, count, rng, min_distance=0.0, out=None):
        """(points (M, 3), targets (M, 1)) as float32: ``count`` drawn, the M whose target is
        at least ``min_distance`` kept. With ``out`` (two float32 arrays of at least
        ``count`` rows) they are written to its first M rows and M is returned instead. Drawn
        block by block, the same numbers as one draw of (count, 3)."""
        lo, hi = self.bounds
        if out is None:
            out = (np.empty((count, 3), dtype=np.float32),
                   np.empty((count, 1), dtype=np.float32))
            kept = self.draw(count, rng, min_distance, out)
            return out[0][:kept], out[1][:kept]
        x, y = out
        kept = 0
        for start in range(0, count, self.BLOCK):
            if self.progress is not None:
                self.progress.check()
            block = lo + rng.random((min(self.BLOCK, count - start), 3)) * (hi - lo)
            v, _ = self.field(block)
            sign = np.where(self.sign_field(block)[0] < 0, -1.0, 1.0)
            target = sign * np.abs(v)
            keep = np.abs(target) >= min_distance
            m = int(keep.sum())
            x[kept:kept + m], y[kept:kept + m, 0] = block[keep], target[keep]
            kept += m
        return kept


# --------------------------------------------------------------------------------------------
# devices and precision


# --------------------------------------------------------------------------------------------
# training


class Trained:
    """A trained decoder with what is needed to evaluate it in world coordinates."""

    def __init__(self, model, center, scale, settings: NeuralSettings, bounds, history=None,
                 device=None):
        self.model = model
        self.center = np.asarray(center, dtype=np.float64)
        self.scale = float(scale)
        self.settings = settings
        #: (lo, hi) of the input points, to rebuild the grid when re-meshing
        self.bounds = (np.asarray(bounds[0], dtype=np.float64),
                       np.asarray(bounds[1], dtype=np.float64))
        self.history = history or {}
        self.device = device
        #: the grid padding the decoder was extracted with (re-meshing defaults to it)
        self.padding = 0.1
        #: the local origin of the points it was trained on: world = local + origin
        self.origin = np.zeros(3)

    def field(self, batch: int = 1 << 12, progress: Progress | None = None):
        """An extraction field: points in the decoder's frame (world minus ``origin``) -> SDF
        in world units (float32). Points go through the network ``batch`` at a time: chunks
        whose activations fit the CPU cache (4096 x 128 floats) evaluate float32 several times
        faster than big ones."""
        torch = load_torch()
        model, center, scale = self.model, self.center, self.scale
        device = self.device or next(model.parameters()).device
        dtype = autocast_dtype(self.settings.precision, device)
        model.eval()

        def f(q: np.ndarray):
            x = ((q - center) / scale).astype(np.float32)
            out = np.empty(len(x), dtype=np.float32)
            with torch.inference_mode():
                for start in range(0, len(x), batch):
                    if progress is not None:
                        progress.check()  # a big decoder takes seconds per chunk
                    xb = torch.from_numpy(x[start:start + batch]).to(device)
                    if dtype is not None:
                        with torch.autocast(device.type, dtype=dtype):
                            yb = model(xb)
                    else:
                        yb = model(xb)
                    out[start:start + len(xb)] = yb.float().squeeze(-1).cpu().numpy()
            return out * np.float32(scale), None

        return f


def _lr_lambda(ns: NeuralSettings, total_steps: int, steps_per_epoch: int):
    if ns.lr_schedule == "onecycle":
        warm = max(1, int(0.1 * total_steps))

        def f(step):
            if step < warm:
                return 0.1 + 0.9 * step / warm
            t = (step - warm) / max(1, total_steps - warm)
            return 0.002 + 0.998 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))
        return f
    if ns.lr_schedule == "step":
        milestones = ns.milestones()

        def f(step):
            epoch = step // max(1, steps_per_epoch)
            return ns.lr_gamma ** sum(1 for m in milestones if epoch >= m)
        return f
    return lambda step: 1.0


def train(points: np.ndarray, normals: np.ndarray, settings: ReconstructionSettings,
          progress: Progress | None = None) -> Trained:
    """Train a decoder on an oriented cloud (world coordinates).

    The seed is applied inside ``torch.random.fork_rng``, so a job does not change the global
    random state other code (or another job) relies on."""
    torch = load_torch()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        return _train(points, normals, settings, progress)


def _train(points, normals, settings, progress):
    progress = ensure(progress)
    # importing torch (prepare_field has done it when it called this) and its optimisers
    # (building the first AdamW) take long and cannot check for a cancel by themselves; both
    # run beside a thread that does (docs/benchmarks.md, *How soon a cancel is seen*)
    torch = cancellable(progress, load_torch)
    ns = settings.neural
    seed = settings.seed
    device = resolve_device(ns.device)
    timings = {}

    t0 = time.perf_counter()
    progress.update("sampling", 0.0)
    center, scale = normalisation(points)
    p_norm = (points - center) / scale
    total = len(points) * ns.samples_per_point * (1.0 + ns.space_samples)
    if total > MAX_SAMPLES:
        raise ResourceError(f"{len(points):,} points x {ns.samples_per_point} samples per point "
                            f"is {total:,.0f} training samples (about "
                            f"{total * 40 / 1024**3:.1f} GB); lower Samples per Point to at most "
                            f"{max(1, int(MAX_SAMPLES / len(points) / (1 + ns.space_samples)))}.")
    sampler = Samples(p_norm, normals, ns, seed, progress)
    xt, yt = sampler.draw_train()
    val = sampler.draw_val()
    timings["sampling"] = time.perf_counter() - t0
    progress.check()

    t0 = time.perf_counter()
    # a geometric initialisation starts from the sphere through the points' mean radius
    init_radius = float(np.linalg.norm(p_norm, axis=1).mean())
    model = build_decoder(ns, init_radius).to(device)
    opt = cancellable(progress, torch.optim.AdamW, model.parameters(), lr=ns.lr,
                      weight_decay=ns.weight_decay)
    forward = torch.compile(model) if ns.compile else model
    xt_t, yt_t = torch.from_numpy(xt).to(device), torch.from_numpy(yt).to(device)
    xv_t = yv_t = None
    if val is not None:
        xv_t, yv_t = torch.from_numpy(val[0]).to(device), torch.from_numpy(val[1]).to(device)
    n = len(xt)
    batch = min(ns.batch_size, n)
    steps_per_epoch = max(1, n // batch) if n >= batch else 1
    total_steps = ns.epochs * steps_per_epoch
    if ns.max_steps:
        total_steps = min(total_steps, ns.max_steps)
    # the epochs that will actually run (a step budget ends training before ns.epochs)
    planned = min(ns.epochs, -(-total_steps // steps_per_epoch))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(ns, total_steps, steps_per_epoch))
    dtype = autocast_dtype(ns.precision, device)
    gen = torch.Generator(device="cpu").manual_seed(seed)

    best_val, best_state, best_epoch = math.inf, None, -1
    ema = None
    if ns.ema > 0:
        ema = copy.deepcopy(model)
        for p in ema.parameters():
            p.requires_grad_(False)
        ema_params = [p for p in ema.parameters()]
        live_params = [p.detach() for p in model.parameters()]
    history = {"train": [], "val": []}
    # the bar every 16 steps: a cancel is still honoured within one step
    loop = Loop(progress, total_steps, every=16)
    epochs_run = 0
    since_best = 0
    for epoch in range(ns.epochs):
        model.train()
        if ns.resample and epoch > 0:  # fresh noise every epoch: the network cannot fit it
            x_new, y_new = sampler.draw_train()
            xt_t, yt_t = torch.from_numpy(x_new).to(device), torch.from_numpy(y_new).to(device)
            n = len(x_new)
            batch = min(ns.batch_size, n)
            steps_per_epoch = max(1, n // batch)
        # long for tens of millions of samples, and it cannot check for a cancel by itself
        # (docs/benchmarks.md, *How soon a cancel is seen*)
        perm = cancellable(progress, torch.randperm, n, generator=gen).to(device)
        loop.epoch_start()
        for b in range(steps_per_epoch):
            if loop.done:
                break
            idx = perm[b * batch:(b + 1) * batch]
            xb, yb = xt_t[idx], yt_t[idx]
            opt.zero_grad(set_to_none=True)
            if dtype is not None:
                with torch.autocast(device.type, dtype=dtype):
                    pred = forward(xb)
                loss = clamped_l1(pred.float(), yb, ns.clamp)
            else:
                loss = clamped_l1(forward(xb), yb, ns.clamp)
            loss.backward()
            opt.step()
            sched.step()
            if ema is not None:
                decay = min(ns.ema, (1.0 + loop.step) / (10.0 + loop.step))
                torch._foreach_mul_(ema_params, decay)
                torch._foreach_add_(ema_params, live_params, alpha=1.0 - decay)
            loop.stepped(float(loss.detach()), detail=f"epoch {epoch + 1} of {planned}")
        epochs_run = epoch + 1
        train_loss = loop.epoch_end()
        judged = ema if ema is not None else model
        val_loss = validate(judged, xv_t, yv_t, ns.clamp, dtype) if xv_t is not None \
            else train_loss
        history["train"].append(train_loss)
        history["val"].append(val_loss)
        # no held-out samples (fast preset): there is no validation loss to show
        shown = {"val_loss": val_loss} if xv_t is not None else {}
        loop.update(detail=f"epoch {epoch + 1} of {planned}", train_loss=train_loss, **shown)
        if val_loss < best_val:
            best_val, best_epoch, since_best = val_loss, epoch, 0
            best_state = copy.deepcopy(judged.state_dict())
        else:
            since_best += 1
        if ns.patience and since_best >= ns.patience:
            break
        if loop.done:
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    timings["training"] = time.perf_counter() - t0
    history.update({"best_epoch": best_epoch + 1, "best_val": best_val, "epochs": epochs_run,
                    "steps": loop.step, "timings": timings,
                    "precision": "bf16" if dtype is not None else "fp32",
                    "device": str(device)})
    return Trained(model, center, scale, ns, (points.min(axis=0), points.max(axis=0)), history,
                   device)


def validate(model, x, y, clamp: float, dtype=None, batch: int = 1 << 15) -> float:
    """Mean clamped L1 on held-out samples, in eval mode, without touching the weights."""
    torch = load_torch()
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for start in range(0, len(x), batch):
            xb, yb = x[start:start + batch], y[start:start + batch]
            if dtype is not None:
                with torch.autocast(xb.device.type, dtype=dtype):
                    pred = model(xb)
            else:
                pred = model(xb)
            total += float(clamped_l1(pred.float(), yb, clamp)) * len(xb)
            count += len(xb)
    if was_training:
        model.train()
    return total / max(count, 1)


# --------------------------------------------------------------------------------------------
# saving and loading


def save(trained: Trained, path) -> Path:
    """Weights plus the settings, normalisation and origin needed to use them: safetensors for
    a ``.safetensors`` path (no pickle), else a torch archive of plain tensors (loadable with
    ``weights_only=True``). See :mod:`.modelfile`."""
    state = {k: v.detach().cpu().contiguous() for k, v in trained.model.state_dict().items()}
    meta = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "settings": json.dumps(asdict(trained.settings), sort_keys=True),
        "center": [float(v) for v in trained.center],
        "scale": float(trained.scale),
        "bounds": [[float(v) for v in trained.bounds[0]], [float(v) for v in trained.bounds[1]]],
        "origin": [float(v) for v in trained.origin],
        "history": json.dumps({k: v for k, v in trained.history.items() if k != "timings"},
                              default=float),
        "padding": float(trained.padding),
    }
    return modelfile.write(path, meta, state)


def decoder_parameters(ns: NeuralSettings) -> int:
    """How many numbers the decoder ``ns`` describes, computed before anything is allocated."""
    width, depth, skip = ns.hidden_dim, ns.num_layers, ns.skip_layer
    total, fan_in = 0, 3
    for i in range(depth):
        last = i == depth - 1
        out = 1 if last else (width - 3 if skip and i + 1 == skip else width)
        total += fan_in * out + out + (out if ns.weight_norm and not last else 0)
        fan_in = width if skip and i + 1 == skip else out
    return total + 1  # the PReLU slope, if any


def check_decoder_size(ns: NeuralSettings, what: str = "the decoder") -> None:
    n = decoder_parameters(ns)
    if n > MAX_DECODER_PARAMETERS:
        raise ResourceError(f"{what} has {n:,} weights ({ns.num_layers} layers of "
                            f"{ns.hidden_dim}; about {4 * n / 1024**3:.1f} GB), more than the "
                            f"{MAX_DECODER_PARAMETERS:,} this add-on builds. Use fewer or "
                            "narrower layers.")


def _finite(value, length: int | None = None) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = np.array([np.nan])
    if not np.isfinite(array).all() or array.shape != ((length,) if length else ()):
        raise ValueError(f"{str(value)[:80]} is not {length or 'a'} finite number(s)")
    return array


def _meta_fields(p: Path, meta) -> dict:
    """Everything a model file says about its decoder, checked with the rules user settings
    follow (a file is input like any other: its numbers may be NaN, strings or absurd)."""
    from ..spec import check_value, iter_fields

    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"{p.name}: not a decoder saved by blender_sdf_recon.")
    if meta.get("version") != MODEL_VERSION:
        raise ModelFileError(f"{p.name}: saved by an incompatible version (format "
                             f"{meta.get('version')!r:.20}, this add-on reads {MODEL_VERSION}).")
    try:
        values = json.loads(meta["settings"])
        if not isinstance(values, dict):
            raise ValueError("the settings are not a JSON object")
        known = {f.name: (f, m) for f, m in iter_fields(NeuralSettings)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown setting(s) {', '.join(map(str, unknown))[:80]}")
        for name, value in values.items():
            check_value(name, value, known[name][0].default, known[name][1])
        ns = NeuralSettings(**values)
        ns.milestones()
        center = _finite(meta["center"], 3)
        scale = float(_finite(meta["scale"]))
        if not scale > 0:
            raise ValueError(f"scale {scale} is not positive")
        lo, hi = _finite(meta["bounds"][0], 3), _finite(meta["bounds"][1], 3)
        if not (lo <= hi).all():
            raise ValueError("its bounds are inverted")
        # the training points lie within `scale` of `center` (see normalisation), and so
        # does their box: bounds beyond it (±1e30) would mesh nothing but a few huge cells
        slack = 0.01 * scale + 1e-9 * float(np.abs(center).max())
        if (lo < center - scale - slack).any() or (hi > center + scale + slack).any():
            raise ValueError(f"its stored bounds {lo.tolist()} to {hi.tolist()} lie outside "
                             f"the region its decoder was trained on (within {scale:.6g} of "
                             f"{center.tolist()}); the file was damaged or edited, so train "
                             "the decoder again")
        padding = float(_finite(meta.get("padding", 0.1)))
        if not 0.0 <= padding <= 2.0:
            raise ValueError(f"padding {padding} is outside 0..2")
        origin = _finite(meta.get("origin", [0.0, 0.0, 0.0]), 3)
        history = json.loads(meta.get("history", "{}"))
        if not isinstance(history, dict):
            history = {}
    except (KeyError, TypeError, ValueError, IndexError, SDFReconError) as exc:
        raise ModelFileError(f"{p.name}: the model's settings are damaged ({exc}).") from None
    return {"settings": ns, "center": center, "scale": scale, "bounds": (lo, hi),
            "padding": padding, "origin": origin, "history": history}


def load(path, device: str = "cpu") -> Trained:
    """Load a saved decoder. Never executes code from the file (safetensors, or a torch archive
    read with ``weights_only=True``); every value in it is validated, the decoder's size is
    bounded before it is built, and the weights must have exactly the shapes it describes."""
    torch = load_torch()
    p = Path(path)
    meta, state = modelfile.read(p)
    fields = _meta_fields(p, meta)
    ns = fields["settings"]
    ns.device = device
    try:
        check_decoder_size(ns, f"{p.name}: the decoder in it")
    except ResourceError as exc:
        raise ModelFileError(str(exc)) from None
    model = build_decoder(ns)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    given = {k: tuple(v.shape) for k, v in state.items()}
    if expected != given:
        wrong = sorted(set(expected) ^ set(given)) or sorted(
            k for k in expected if expected[k] != given[k])
        raise ModelFileError(f"{p.name}: the weights do not match the decoder described in the "
                             f"file ({', '.join(wrong)[:120]}).")
    try:
        model.load_state_dict({k: torch.from_numpy(np.array(v, dtype=np.float32))
                               for k, v in state.items()}, strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelFileError(f"{p.name}: the weights do not match the decoder described in the "
                             f"file ({first}).") from None
    if not all(torch.isfinite(v).all() for v in model.state_dict().values()):
        raise ModelFileError(f"{p.name}: the weights hold NaN or infinite values.")
    dev = resolve_device(device)
    model.to(dev).eval()
    trained = Trained(model, fields["center"], fields["scale"], ns, fields["bounds"],
                      fields["history"], dev)
    trained.padding = fields["padding"]
    trained.origin = fields["origin"]
    return trained


# --------------------------------------------------------------------------------------------
# the pipeline hook


def prepare_field(points, normals, settings: ReconstructionSettings, progress=None,
                  origin=None):
    """Train (or load) a decoder and return (field, info) for :func:`core.reconstruct`.

    ``points`` are local coordinates around ``origin`` (world = local + origin); a trained
    decoder keeps the origin (saved with it), and a loaded one is evaluated in its own frame."""
    progress = ensure(progress)
    ns = settings.neural
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    if ns.load_model:
        t0 = time.perf_counter()
        trained = load(ns.load_model, ns.device)
        info = {"timings": {"load_model": time.perf_counter() - t0},
                "model_path": str(Path(ns.load_model).resolve()), "loaded": True}
        shift = origin - trained.origin  # these points' frame -> the decoder's frame
        field = trained.field(progress=progress)
        if np.any(shift):
            inner = field

            def field(q):
                return inner(np.asarray(q, dtype=np.float64) + shift)
        _check_fits(field, points, ns.load_model)
        info["trained"] = trained
        return field, info
    cancellable(progress, load_torch)  # importing torch is slow and cannot check for a cancel
    threads = set_threads(ns.threads)
    trained = train(points, normals, settings, progress)
    trained.padding = settings.padding
    trained.origin = origin
    info = {"timings": dict(trained.history.get("timings", {})),
            "training": {k: v for k, v in trained.history.items()
                         if k not in ("timings", "train", "val")} | {"threads": threads},
            "loss_history": {"train": trained.history["train"],
                             "val": trained.history["val"]}}
    if ns.save_model:
        try:
            info["model_path"] = str(save(trained, ns.save_model).resolve())
        except (OSError, RuntimeError) as exc:
            # keep minutes of training (and the mesh) even if the folder is read-only
            reason = getattr(exc, "strerror", None) or str(exc).splitlines()[0]
            info["model_save_error"] = (f"the decoder could not be saved to {ns.save_model}: "
                                        f"{reason}")
    info["trained"] = trained
    return trained.field(progress=progress), info


#: a loaded decoder whose zero set lies farther than this fraction of the points' bounding-box
#: diagonal from most of the points was trained on something else
MISFIT = 0.05


def _check_fits(field, points, path) -> None:
    """Refuse a loaded decoder that does not describe these points (a sphere's decoder loaded
    for the bunny), with a message that says so instead of a mesh of the wrong shape."""
    sample = points[:: max(1, len(points) // 2000)]
    values, _ = field(sample)
    diag = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    typical = float(np.median(np.abs(values)))
    if not typical <= MISFIT * diag:
        raise SDFReconError(f"the decoder {Path(path).name} does not describe these points: "
                            f"its surface is {typical:.3g} from them on average "
                            f"({100 * typical / diag:.1f}% of their size), so it was trained on "
                            "another cloud (or another placement of it). Train a new decoder, "
                            "or load the one made for these points.")


