"""The one description of every reconstruction setting.

The panel's PropertyGroups, the CLI's options and the Python API are all generated from (or
checked against) these dataclasses, so they cannot drift apart. Each field carries metadata:
``label``, ``help``, ``min``/``max`` (hard limits, also enforced by :func:`validate`),
``choices`` (``[(id, label, description), ...]`` for enums), ``advanced`` (panel sub-section) and
``cli`` (the option name when it is not ``--field-name``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields

import numpy as np

from .errors import SDFReconError

METHODS = [
    ("tangent", "Tangent plane", "Signed distance to the nearest point's tangent plane (Hoppe)"),
    ("neural", "Neural", "A DeepSDF-style decoder trained on this point cloud (needs torch)"),
    ("poisson", "Poisson", "Spectral Poisson surface reconstruction (Shape As Points)"),
]
NORMAL_MODES = [
    ("given", "Use given", "Use the normals stored with the points"),
    ("estimate", "Estimate", "Estimate and orient normals from the positions (PCA + MST)"),
    ("repair", "Repair", "Keep the normals' directions but fix inconsistently flipped ones"),
]
METHOD_LABELS = {m[0]: m[1] for m in METHODS}
PRESETS = [
    ("fast", "Fast", "Small network, large batches, one-cycle schedule: seconds, not minutes"),
    ("reference", "Reference", "The source documents' DeepSDF recipe, unchanged (slow)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]
DEVICES = [
    ("cpu", "CPU", "Train on the processor"),
    ("cuda", "CUDA", "Train on an NVIDIA GPU (needs a CUDA build of torch)"),
    ("mps", "Apple MPS", "Train on an Apple-silicon GPU"),
    ("auto", "Automatic", "CUDA, then MPS, else CPU"),
]
PRECISIONS = [
    ("auto", "Automatic", "bfloat16 where the hardware supports it, else float32"),
    ("fp32", "float32", "Full precision everywhere"),
    ("bf16", "bfloat16", "bfloat16 autocast for training and evaluation (falls back to float32 "
                         "where unsupported)"),
]
ACTIVATIONS = [
    ("prelu", "PReLU", "One learnable slope shared by all channels (DeepSDF)"),
    ("relu", "ReLU", "Rectified linear"),
    ("softplus", "Softplus", "Smooth ReLU (beta 100), pairs with geometric initialisation"),
    ("silu", "SiLU", "x * sigmoid(x): smooth like Softplus, about 3x cheaper on CPUs"),
    ("ssilu10", "SiLU (beta 10)", "x * sigmoid(10 x): a smooth ReLU that keeps geometric "
                                  "initialisation working"),
    ("ssilu30", "SiLU (beta 30)", "x * sigmoid(30 x): closer to ReLU"),
    ("ssilu50", "SiLU (beta 50)", "x * sigmoid(50 x): closer still"),
]
TARGETS = [
    ("normal", "Along normal", "e: the signed distance along the sample's own point normal"),
    ("nearest", "Nearest plane", "Signed distance to the tangent plane of the nearest input "
                                 "point"),
    ("mixed", "Mixed", "Along the normal for the near samples, nearest plane for the others"),
]
SCHEDULES = [
    ("step", "Step", "Multiply the learning rate by gamma at the milestone epochs"),
    ("onecycle", "One cycle", "Warm up then anneal (cosine) over the whole run"),
    ("constant", "Constant", "No schedule"),
]


def spec(default, help: str, *, label: str | None = None, min=None, max=None, choices=None,
         advanced: bool = False, cli: str | None = None, ui: bool = True, subtype: str = "NONE",
         factory=None):
    """A dataclass field with the metadata the UI and CLI generators read."""
    meta = {"help": help, "label": label, "min": min, "max": max, "choices": choices,
            "advanced": advanced, "cli": cli, "ui": ui, "subtype": subtype}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class TangentSettings:
    cutoff: float = spec(
        4.0, "Cells farther than this from every point (in mean point spacings) do not trust "
        "their nearest tangent plane; they take the inside/outside sign of their region, and no "
        "surface is made there. 0 turns the cut-off off", label="Distance Cut-off", min=0.0,
        max=1000.0)
    cutoff_voxels: float = spec(
        2.0, "Added to the cut-off, in grid voxels: faces are only made in grid cubes whose "
        "corners are all trusted, so the band must reach a cube diagonal (1.73 voxels) past "
        "the surface", label="Cut-off Margin (voxels)", min=0.0, max=100.0, advanced=True)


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
    device: str = spec("cpu", "Where to train and evaluate", choices=DEVICES, ui=False,
                       label="Device")
    threads: int = spec(0, "CPU threads torch trains with; 0: automatic (one fewer than the "
                        "machine's cores, at least one: training shares the machine with "
                        "Blender, and a thread that has to wait for a busy core stalls every "
                        "step; bench/threads_bench.py)", min=0, max=1024, advanced=True,
                        label="Threads")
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


#: NeuralSettings fields a preset does not set: which preset it is, where and on how many threads
#: it runs, its files
_NOT_PRESET = ("preset", "device", "threads", "save_model", "load_model")
#: the fast preset is the NeuralSettings defaults (one place to change it)
_PRESET_DEFAULTS = {f.name: f.default for f in fields(NeuralSettings) if f.name not in _NOT_PRESET}

#: the values each neural preset sets (every NeuralSettings field except ``_NOT_PRESET``)
NEURAL_PRESETS: dict[str, dict] = {
    # the default, i.e. the NeuralSettings field defaults; every choice is measured in
    # bench/fast_ablation.py (docs/benchmarks.md): a 4x128 MLP with a smooth ReLU
    # (x sigmoid(30x): smooth between sparse points, the sphere within 0.5% where the sharper
    # x sigmoid(50x) reaches 0.84%, and geometric initialisation still starts it as a sphere
    # SDF), no weight norm or dropout, half the samples close to the surface, nearest-plane
    # targets away from it (right near thin parts), 10% space samples that fix the sign far from
    # the points, every point used for training, random batches of 512, a one-cycle schedule
    # over 2400 steps (more, smaller steps beat fewer big ones at the same cost), in float32
    # (bfloat16 autocast is no faster at batch 512 on this CPU and its rounding leaves ripples:
    # sphere normal consistency 0.997 against 0.9999 in float32)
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


@dataclass
class PoissonSettings:
    sigma: float = spec(1.0, "Width of the Gaussian smoothing of the spectral solve, in voxels; "
                        "larger is smoother (for noisy points), smaller keeps thin parts",
                        label="Smoothing (voxels)", min=0.0, max=50.0)
    trim: bool = spec(False, "Remove surface farther than the trim distance from every input "
                      "point (Poisson closes holes with invented surface)", label="Trim")
    trim_distance: float = spec(3.0, "Trim distance, in mean point spacings", min=0.1,
                                max=1000.0, label="Trim Distance")
    device: str = spec("cpu", "Where the spectral solve runs: numpy/scipy on the CPU, torch.fft "
                       "on CUDA", choices=DEVICES, ui=False, cli="--poisson-device",
                       label="Device")


@dataclass
class ReconstructionSettings:
    """Everything that decides the output of one reconstruction."""

    method: str = spec("tangent", "Reconstruction method", choices=METHODS, label="Method")
    resolution: int = spec(128, "Grid cells along the longest side of the padded bounding box",
                           min=8, max=2048, label="Resolution")
    padding: float = spec(0.1, "Empty margin added on every side, as a fraction of the longest "
                          "side of the points' bounding box", min=0.0, max=2.0, label="Padding")
    adaptive: bool = spec(True, "Coarse-to-fine extraction: evaluate the field finely only near "
                          "the surface (same surface, far fewer evaluations)", label="Adaptive",
                          advanced=True)
    normals: str = spec("given", "Where the normals come from", choices=NORMAL_MODES,
                        label="Normals")
    remove_outliers: bool = spec(
        True, "Drop stray points before the grid is sized: points much farther from their "
        "neighbours than the cloud's typical spacing, and small groups detached from the rest "
        "outside its bounding box (the count is in the report). Off: every point is kept, and "
        "a bounding box dominated by a few far points is only warned about",
        label="Remove Outliers")
    normal_neighbors: int = spec(8, "Neighbours used to estimate or repair normals", min=3,
                                 max=200, label="Normal Neighbours", advanced=True)
    seed: int = spec(0, "Random seed: the same input and seed give the same mesh on the CPU",
                     min=0, max=2**31 - 1, label="Seed")
    max_memory_gb: float = spec(4.0, "Refuse grids whose estimated memory use exceeds this",
                                min=0.1, max=1024.0, label="Memory Limit (GB)", advanced=True)
    tangent: TangentSettings = spec(None, "", factory=TangentSettings)
    neural: NeuralSettings = spec(None, "", factory=NeuralSettings)
    poisson: PoissonSettings = spec(None, "", factory=PoissonSettings)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> ReconstructionSettings:
        data = dict(data)
        groups = {"tangent": TangentSettings, "neural": NeuralSettings,
                  "poisson": PoissonSettings}
        kwargs = {}
        for f in fields(cls):
            if f.name not in data:
                continue
            if f.name in groups:
                sub = groups[f.name]
                known = {g.name for g in fields(sub)}
                kwargs[f.name] = sub(**{k: v for k, v in data[f.name].items() if k in known})
            else:
                kwargs[f.name] = data[f.name]
        return cls(**kwargs)


GROUPS = {"tangent": TangentSettings, "neural": NeuralSettings, "poisson": PoissonSettings}


def iter_fields(cls):
    """(field, metadata) of the plain (non-group) fields of a settings dataclass."""
    for f in fields(cls):
        if f.name in GROUPS:
            continue
        yield f, f.metadata


def check_value(name: str, value, default, meta) -> None:
    """Raise :class:`SDFReconError` unless ``value`` fits a field whose default is
    ``default``: the same type (a whole number for an int field, true or false for a switch), a
    finite number (NaN and infinity compare False with every bound, so they are refused by
    name), within ``min``/``max``, one of the ``choices``."""
    if meta.get("choices"):
        ids = [c[0] for c in meta["choices"]]
        if value not in ids:
            raise SDFReconError(f"setting '{name}' is {value!r}; choose one of "
                                f"{', '.join(ids)}.")
        return
    if isinstance(default, bool):
        if not isinstance(value, (bool, np.bool_)):
            raise SDFReconError(f"setting '{name}' is {value!r}; it must be true or false.")
        return
    if isinstance(default, str):
        if not isinstance(value, str):
            raise SDFReconError(f"setting '{name}' is {value!r}; it must be text.")
        return
    if isinstance(default, int):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise SDFReconError(f"setting '{name}' is {value!r}; it must be a whole number.")
    elif isinstance(default, float):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer,
                                                                          np.floating)):
            raise SDFReconError(f"setting '{name}' is {value!r}; it must be a number.")
        if not math.isfinite(value):
            raise SDFReconError(f"setting '{name}' is {value}; it must be a finite number.")
    else:
        return
    if meta.get("min") is not None and value < meta["min"]:
        raise SDFReconError(f"setting '{name}' is {value}; it must be at least {meta['min']}.")
    if meta.get("max") is not None and value > meta["max"]:
        raise SDFReconError(f"setting '{name}' is {value}; it must be at most {meta['max']}.")


def validate(settings: ReconstructionSettings) -> ReconstructionSettings:
    """Raise :class:`SDFReconError` naming the first setting of the wrong type, not finite, or
    outside its allowed range."""
    def check(obj, prefix=""):
        for f, meta in iter_fields(type(obj)):
            check_value(prefix + f.name, getattr(obj, f.name), f.default, meta)
    check(settings)
    for group in GROUPS:
        check(getattr(settings, group), group + ".")
    settings.neural.milestones()
    return settings
