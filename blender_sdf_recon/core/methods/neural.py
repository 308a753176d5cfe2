"""Neural: a DeepSDF-style decoder trained on this one cloud (implementation:
``core/neural.py``; needs torch)."""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..errors import SDFReconError
from ..spec import ACTIVATIONS, DEVICES, PRECISIONS, SCHEDULES, spec
from . import Method, Prepared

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


#: per training sample: float32 position and target, the torch copy, float64 noise; and what
#: loading torch and its kernels takes by itself (tests/test_memory.py keeps these honest)
SAMPLE_BYTES = 40
TORCH_BYTES = 300 << 20


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    ns = settings.neural
    if ns.load_model:
        return {"grid": grid_bytes}
    samples = n_points * ns.samples_per_point * (1.0 + ns.space_samples)
    return {"training samples": int(SAMPLE_BYTES * samples) + TORCH_BYTES, "grid": grid_bytes}


def prepare(job) -> Prepared:
    from .. import neural

    field_fn, info = neural.prepare_field(job.points, job.normals, job.settings, job.progress,
                                          origin=job.origin)
    timings = info.pop("timings", {})
    model_path = info.pop("model_path", None)
    model = info.pop("trained")
    return Prepared(field=field_fn, stats=info, timings=timings, model_path=model_path,
                    model=model)


METHOD = Method(
    id="neural", label="Neural",
    description="A DeepSDF-style decoder trained on this point cloud (needs torch)",
    settings=NeuralSettings, prepare=prepare, memory=memory, requires=("torch",),
    phases={"cleaning": 0.01, "normals": 0.01, "sampling": 0.01, "training": 0.87,
            "evaluating grid": 0.08, "meshing": 0.02},
    exclusive=("save_model", "load_model"), presets=NEURAL_PRESETS,
)
