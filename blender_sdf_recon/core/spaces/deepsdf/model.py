"""DeepSDF's auto-decoder over a shape collection (Park et al. 2019): one decoder f(z, x) shared by
every shape, one latent code z per training shape, both optimised jointly; a new shape is then
found by optimising a code alone against the frozen decoder (:func:`fit_code`).

Frames and units
    Every coordinate here is in the *unit-sphere frame*: each training shape was normalised (by
    whoever made its samples) to lie inside the sphere of radius 1 around the origin, and every
    SDF value is in the same units (negative inside, positive outside). Nothing is rescaled
    here; a caller that meshes a fitted code in world units maps the grid itself.

Training (:func:`train_space`)
    A step draws ``shapes_per_batch`` shapes (a fresh seeded permutation each epoch, as
    DeepSDF's shuffled DataLoader with ``drop_last``) and ``samples_per_shape`` of each shape's
    samples (with replacement, half inside and half outside when ``balance_signs``, as
    DeepSDF's ``unpack_sdf_samples``). The loss is the clamped L1 over those samples plus the
    code regulariser; Adam with one learning rate for the decoder and one for the codes.

Code regulariser (what was chosen and why)
    The paper's prior on a code is N(0, sigma^2 I), i.e. a term ``||z||^2 / sigma^2`` next to a
    *sum* of per-sample losses. Written against the *mean* per-sample loss that every
    implementation optimises, that weight becomes ``1 / (sigma^2 K)`` for K samples per shape:
    0.61 for sigma = 0.01 and K = 16384, strong enough to pin every code to zero, so the released
    code does not use it: it adds ``1e-4 * min(1, epoch / 100) * mean_batch ||z||`` (the norm,
    not squared) in training and ``1e-4 * mean(z^2)`` when reconstructing. We use one form for
    both, the Gaussian prior's: ``code_reg * ramp * mean over the batch's shapes of ||z||^2``
    with ``code_reg`` = 1e-4 and ``ramp = min(1, epoch / code_reg_ramp)`` (DeepSDF: 100 epochs).
    ``code_std`` is the standard deviation of the initial codes (the paper's sigma, 0.01) and of
    :func:`fit_code`'s random start; ``code_bound`` is DeepSDF's ``CodeBound`` (the embedding's
    ``max_norm``).

Distributed training
    Under ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1 in the environment) every process
    calls :func:`train_space` with the same collection and settings. Shape ``i`` and its code
    belong to rank ``i % N``; every process keeps only its own shapes' samples and codes. The
    shapes of a step, the sample indices of every shape and every dropout mask are functions of
    (seed, global step, shape) only, so the global batch is the single-process batch whatever
    the world size; each rank computes the loss of its share scaled by ``N / (B K)``, the
    decoder is wrapped in DistributedDataParallel (whose gradient average then equals the
    single-process gradient) and each code's gradient, made on exactly one rank, is divided by
    ``N`` back. Adam is elementwise, so sharded code optimisers equal the single one. The only
    difference left is the order of floating-point sums (see the distributed test for the
    measured deviation). The codes are gathered at the end; only rank 0 writes the file.
    Shapes are owned, not dealt per step, so a rank's share of a step varies (binomially) when
    ``shapes_per_batch`` is smaller than the collection.

Model files
    :meth:`Space.save` writes weights, codes and a ``meta`` with ``kind: "deepsdf"`` through
    :mod:`.modelfile` (safetensors by default; no pickle); :meth:`Space.load` validates every
    value in it with the rules user settings follow and bounds the decoder before building it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ...errors import Cancelled, InputFileError, ModelFileError, ResourceError, SDFReconError
from ...io import modelfile
from ...io.spacefile import (
    LatentCodes,
    check_fields,
    check_names,
    defaults,
    header,
    make_preset,
    read_header,
)
from ...progress import Progress, ensure
from ...runtime import load_torch
from ...runtime.training import Loop
from ...spec import ACTIVATIONS, device_spec, seed_spec, spec, threads_spec

KIND = "deepsdf"
LABEL = "DeepSDF"
DESCRIPTION = "Auto-decoder: one decoder and one latent code per shape (Park et al. 2019)"
#: the phases train_space and fit_code report, with their share of a training job
PHASES = {"training": 1.0}
NEEDS = ("torch",)
#: latent numbers (shapes x latent_dim) a space may hold (1 GB of float32)
MAX_CODE_VALUES = 1 << 28
#: rows a samples file (.npz) may declare for one shape
MAX_SAMPLES_PER_SHAPE = 20_000_000

PRESETS = [
    ("fast", "Fast", "Small decoder, few samples per step, one-cycle schedule: minutes on a CPU "
                     "for a few dozen shapes"),
    ("reference", "Reference", "DeepSDF's published recipe (8 x 512, 2000 epochs): a GPU job"),
    ("custom", "Custom", "Your own values in the advanced section"),
]
SCHEDULES = [
    ("step", "Step", "Multiply the rates by Gamma every Interval epochs (DeepSDF)"),
    ("onecycle", "One cycle", "Linear warm-up over 5% of the steps, then cosine annealing"),
    ("constant", "Constant", "No schedule"),
]


@dataclass
class DeepSDFSettings:
    """Everything that decides a trained DeepSDF space. Distances are in the unit-sphere frame
    (see the module docstring); epochs are passes over the collection's shapes."""

    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset")
    latent_dim: int = spec(64, "Numbers in each shape's latent code", min=1, max=4096,
                           label="Latent Size", advanced=True)
    hidden_dim: int = spec(128, "Width of every hidden layer", min=8, max=4096, label="Width",
                           advanced=True)
    num_layers: int = spec(5, "Hidden layers of Width (the output layer to one value comes on "
                           "top, unlike the per-shape Neural method's count; DeepSDF: 8)",
                           min=1, max=32, label="Hidden Layers", advanced=True)
    skip_layer: int = spec(3, "The decoder's input (code and x y z) is concatenated back before "
                           "this hidden layer (0-based; the layer before it outputs Width - "
                           "code - 3); 0 for none (DeepSDF: 4)", min=0, max=31,
                           label="Skip Before Layer", advanced=True)
    weight_norm: bool = spec(False, "Weight normalisation on the hidden layers", label="Weight "
                             "Norm", advanced=True)
    dropout: float = spec(0.0, "Dropout probability after each hidden layer", min=0.0, max=0.9,
                          label="Dropout", advanced=True)
    activation: str = spec("relu", "Activation after each hidden layer", choices=ACTIVATIONS,
                           label="Activation", advanced=True)
    output_tanh: bool = spec(True, "tanh on the output (DeepSDF always applies it)",
                             label="Tanh Output", advanced=True)
    clamp: float = spec(0.1, "Clamp distance delta of the L1 loss, in unit-sphere units",
                        min=1e-4, max=10.0, label="Loss Clamp", advanced=True)
    balance_signs: bool = spec(True, "Draw half of each shape's samples inside and half outside "
                               "(DeepSDF)", label="Balance Inside/Outside", advanced=True)
    code_std: float = spec(0.01, "Standard deviation of the initial codes (and of a fitted "
                           "code's random start)", min=0.0, max=10.0, label="Code Init Std",
                           advanced=True)
    code_reg: float = spec(1e-4, "Weight of the code prior: loss += weight * ||z||^2 (mean over "
                           "the batch's shapes)", min=0.0, max=100.0,
                           label="Code Regularisation", advanced=True)
    code_reg_ramp: int = spec(100, "Epochs over which the code prior's weight rises linearly "
                              "from 0 (DeepSDF: 100; 0: full weight from the start)", min=0,
                              max=100000, label="Prior Ramp (epochs)", advanced=True)
    code_bound: float = spec(0.0, "Largest norm of a code (the embedding's max_norm; DeepSDF: "
                             "1); 0: unbounded", min=0.0, max=1000.0, label="Code Bound",
                             advanced=True)
    lr_decoder: float = spec(2e-3, "Adam learning rate of the decoder (peak rate for one "
                             "cycle)", min=1e-7, max=1.0, label="Decoder Rate", advanced=True)
    lr_codes: float = spec(1e-2, "Adam learning rate of the codes (peak rate for one cycle)",
                           min=1e-7, max=10.0, label="Code Rate", advanced=True)
    lr_schedule: str = spec("onecycle", "Learning-rate schedule", choices=SCHEDULES,
                            label="Schedule", advanced=True)
    lr_interval: int = spec(500, "Epochs between the step schedule's reductions", min=1,
                            max=100000, label="Interval", advanced=True)
    lr_gamma: float = spec(0.5, "Factor of the step schedule", min=0.0, max=1.0, label="Gamma",
                           advanced=True)
    epochs: int = spec(300, "Passes over the collection", min=1, max=100000, label="Epochs",
                       advanced=True)
    shapes_per_batch: int = spec(8, "Shapes in one optimisation step (the whole collection if "
                                 "it has fewer)", min=1, max=100000, label="Shapes per Step",
                                 advanced=True)
    samples_per_shape: int = spec(1024, "Samples of each of those shapes in one step", min=2,
                                  max=1 << 20, label="Samples per Shape", advanced=True)
    chunk_samples: int = spec(0, "Samples that go through the network at once (gradients "
                              "accumulate over chunks: bounds memory and the time a cancel "
                              "waits, not the result); 0: automatic (about a third of a "
                              "second of work on a CPU core, 65536 on a GPU)", min=0,
                              max=1 << 24, label="Chunk Size", advanced=True)
    seed: int = seed_spec("Random seed: the same collection and seed give the same space on the "
                          "CPU, with any number of processes")
    device: str = device_spec()
    threads: int = threads_spec("CPU threads torch trains with per process (with several "
                                "processes, the automatic count is divided among them)")

    def check(self) -> DeepSDFSettings:
        """Raise :class:`SDFReconError` naming the first value of the wrong type, not finite,
        out of range, or inconsistent with the others (and :class:`ResourceError` for a decoder
        larger than :data:`neural.MAX_DECODER_PARAMETERS`); returns ``self``."""
        check_fields(self)
        if self.skip_layer and not 0 < self.skip_layer < self.num_layers:
            raise SDFReconError(f"setting 'skip_layer' is {self.skip_layer}; it must be between "
                                f"1 and num_layers - 1 ({self.num_layers - 1}), or 0 for none.")
        if self.skip_layer and self.hidden_dim <= self.latent_dim + 3:
            raise SDFReconError(f"hidden_dim ({self.hidden_dim}) must exceed latent_dim + 3 "
                                f"({self.latent_dim + 3}) to concatenate the input back at "
                                "skip_layer; widen the layers or set skip_layer to 0.")
        check_decoder_size(self)
        return self


#: DeepSDFSettings fields a preset does not set: which preset, the seed, where and on how many
#: threads it runs, and its chunk size (memory and cancel latency, not the result)
_NOT_PRESET = ("preset", "seed", "device", "threads", "chunk_samples")
_FAST = defaults(DeepSDFSettings, _NOT_PRESET)

DEEPSDF_PRESETS: dict[str, dict] = {
    # the field defaults, chosen in scratch runs (not a bench/ script; docs/benchmarks.md has
    # what the preset does on sofas) on 64 analytic shapes (spheres, boxes, tori), one core:
    # a 5 x 128 ReLU decoder with a 64-number code; 8 shapes x 1024 samples per step (more,
    # smaller steps update each code more often: at the same cost, 150 epochs of 2048 samples
    # fitted both the training shapes and unseen ones worse); 300 epochs of a one-cycle
    # schedule with 4x DeepSDF's decoder rate and 10x its code rate (a 192-wide decoder, or
    # twice the epochs, fitted the training shapes closer but unseen ones no better, at twice
    # the time); no dropout or weight norm (both slow a short run down)
    "fast": _FAST,
    # DeepSDF's examples/*/specs.json, unchanged: dims 8 x 512, latent_in [4], weight norm and
    # dropout 0.2 on every hidden layer, ReLU, tanh, CodeLength 256, 2001 epochs, Step schedules
    # 5e-4 / 1e-3 x 0.5 every 500 epochs, 64 scenes x 16384 samples (the sofas' batch; chairs
    # use 8), ClampingDistance 0.1, CodeBound 1; code prior as explained in the module docstring
    "reference": {
        "latent_dim": 256, "hidden_dim": 512, "num_layers": 8, "skip_layer": 4,
        "weight_norm": True, "dropout": 0.2, "activation": "relu", "output_tanh": True,
        "clamp": 0.1, "balance_signs": True, "code_std": 0.01, "code_reg": 1e-4,
        "code_reg_ramp": 100, "code_bound": 1.0, "lr_decoder": 5e-4, "lr_codes": 1e-3,
        "lr_schedule": "step", "lr_interval": 500, "lr_gamma": 0.5, "epochs": 2000,
        "shapes_per_batch": 64, "samples_per_shape": 16384,
    },
}


def deepsdf_preset(name: str, **overrides) -> DeepSDFSettings:
    """Checked :class:`DeepSDFSettings` holding preset ``name``'s values, then ``overrides``
    (``custom`` starts from the fast preset's values)."""
    return make_preset(DeepSDFSettings, DEEPSDF_PRESETS, "DeepSDF", name, **overrides)


# --------------------------------------------------------------------------------------------
# the network




def decoder_parameters(ds: DeepSDFSettings) -> int:
    """Numbers in the decoder ``ds`` describes, computed before anything is allocated."""
    width, depth, skip, inputs = ds.hidden_dim, ds.num_layers, ds.skip_layer, ds.latent_dim + 3
    total, fan_in = 0, inputs
    for i in range(depth):
        out = width - inputs if skip and i + 1 == skip else width
        total += fan_in * out + out + (out if ds.weight_norm else 0)
        fan_in = width if skip and i + 1 == skip else out
    total += fan_in + 1  # the output layer
    return total + (depth if ds.activation == "prelu" else 0)


def check_decoder_size(ds: DeepSDFSettings, what: str = "the decoder") -> None:
    from ...fields.neural import MAX_DECODER_PARAMETERS

    n = decoder_parameters(ds)
    if n > MAX_DECODER_PARAMETERS:
        raise ResourceError(f"{what} has {n:,} weights ({ds.num_layers} layers of "
                            f"{ds.hidden_dim}; about {4 * n / 1024**3:.1f} GB), more than the "
                            f"{MAX_DECODER_PARAMETERS:,} this add-on builds. Use fewer or "
                            "narrower layers.")


#: decoder weights x rows one CPU core gets through per second, forward and backward (timed
#: on the reference decoder: docs/benchmarks.md, *Measurements quoted in the code*), and the
#: seconds an automatic chunk aims at
_CPU_WEIGHT_ROWS_PER_SECOND = 9e9
_CHUNK_SECONDS = 0.33


def chunk_rows(ds: DeepSDFSettings, device_type: str = "cpu") -> int:
    """The samples one chunk sends through the network: ``chunk_samples``, or for 0 a power of
    two near a third of a second of work on a CPU core (between 256 and 65536; 65536 on a GPU,
    where small chunks only add launch overhead). Cancels are honoured between chunks."""
    if ds.chunk_samples:
        return int(ds.chunk_samples)
    if device_type != "cpu":
        return 1 << 16
    rows = _CPU_WEIGHT_ROWS_PER_SECOND * _CHUNK_SECONDS / decoder_parameters(ds)
    return int(min(1 << 16, max(256, 2 ** math.floor(math.log2(max(rows, 1.0))))))


def estimate_memory(ds: DeepSDFSettings, n_shapes: int, device_type: str = "cpu") -> int:
    """Bytes one training process needs at its peak, before the samples themselves: weights,
    gradients and Adam's two moments for the decoder and the codes (4 numbers of 4 bytes each),
    plus one chunk's activations kept for the backward pass (about four tensors per hidden
    layer: the linear output, the activation, the dropout mask and its product)."""
    params = decoder_parameters(ds) + n_shapes * ds.latent_dim
    rows = min(chunk_rows(ds, device_type), ds.samples_per_shape * max(1, min(
        ds.shapes_per_batch, n_shapes)))
    activations = rows * (ds.latent_dim + 3 + 4 * ds.hidden_dim * ds.num_layers + 2) * 4
    return 16 * params + activations


def build_decoder(ds: DeepSDFSettings):
    """The decoder ``ds`` describes: an ``nn.Module`` mapping (B, latent_dim + 3) rows
    ``[z, x, y, z]`` to (B, 1) SDF values, DeepSDF's layout (``networks/deep_sdf_decoder.py``).

    ``forward(x, masks=None)``: ``masks`` is a list of ``(torch.Generator, rows)`` covering the
    batch's rows in order; in training mode each block of rows draws its dropout masks from its
    own generator, so a shape's masks do not depend on which other rows share the batch (that
    is what makes one process and several follow the same trajectory)."""
    check_decoder_size(ds)
    torch = load_torch()
    nn = torch.nn
    from ...fields.neural import _activation

    class AutoDecoder(nn.Module):
        def __init__(self):
            super().__init__()
            width, depth, skip = ds.hidden_dim, ds.num_layers, ds.skip_layer
            inputs = ds.latent_dim + 3
            self.skip, self.tanh, self.p = skip, ds.output_tanh, float(ds.dropout)
            self.layers = nn.ModuleList()
            self.acts = nn.ModuleList()
            fan_in = inputs
            for i in range(depth):
                out = width - inputs if skip and i + 1 == skip else width
                layer = nn.Linear(fan_in, out)
                if ds.weight_norm:
                    layer = nn.utils.parametrizations.weight_norm(layer)
                self.layers.append(layer)
                self.acts.append(_activation(nn, ds.activation))
                fan_in = width if skip and i + 1 == skip else out
            self.out = nn.Linear(fan_in, 1)

        def _dropout(self, h, masks):
            if not self.training or self.p <= 0:
                return h
            if masks is None:
                return nn.functional.dropout(h, self.p, training=True)
            keep = torch.cat([torch.rand((rows, h.shape[1]), generator=g, device=h.device)
                              for g, rows in masks]) >= self.p
            return h * keep / (1.0 - self.p)

        def forward(self, x, masks=None):
            h = x
            for i, layer in enumerate(self.layers):
                if self.skip and i == self.skip:
                    h = torch.cat([h, x], dim=-1)
                h = self._dropout(self.acts[i](layer(h)), masks)
            h = self.out(h)
            return torch.tanh(h) if self.tanh else h

    return AutoDecoder()


# --------------------------------------------------------------------------------------------
# the space


class Space(LatentCodes):
    """A trained shape space: the decoder, one code per training shape, the settings and the
    training history.

    ``codes`` is a float32 array (shapes, latent_dim) whose row ``i`` belongs to ``names[i]``.
    Fields take and return unit-sphere-frame coordinates and distances."""

    kind = KIND

    def __init__(self, decoder, codes, names, settings: DeepSDFSettings, history=None,
                 device=None):
        self.decoder = decoder
        self.codes = np.ascontiguousarray(codes, dtype=np.float32)
        self.names = list(names)
        self.settings = settings
        self.history = history or {}
        self.device = device or next(decoder.parameters()).device
        self.decoder.eval()

    def field(self, code, batch: int = 1 << 13, progress: Progress | None = None):
        """An extraction field for :func:`core.meshing.extract.extract_surface`: ``f(points)`` with
        points (n, 3) in the unit-sphere frame returns ``(sdf float32 (n,), None)``. Points go
        through the decoder ``batch`` rows at a time; a cancel is honoured between batches."""
        torch = load_torch()
        decoder, device = self.decoder, self.device
        z = torch.from_numpy(self._code(code)).to(device)
        decoder.eval()

        def f(q):
            q = np.asarray(q, dtype=np.float64)
            out = np.empty(len(q), dtype=np.float32)
            with torch.inference_mode():
                for start in range(0, len(q), batch):
                    if progress is not None:
                        progress.check()
                    xb = torch.from_numpy(q[start:start + batch].astype(np.float32)).to(device)
                    rows = torch.cat([z.expand(len(xb), -1), xb], dim=1)
                    out[start:start + len(xb)] = decoder(rows).squeeze(-1).float().cpu().numpy()
            return out, None

        return f

    def evaluate(self, code, points) -> np.ndarray:
        """SDF (float32 (n,)) of ``code``'s shape at ``points`` (n, 3), unit-sphere frame."""
        return self.field(code)(points)[0]

    # -- files -------------------------------------------------------------------------------

    def save(self, path) -> Path:
        """Write the space to ``path`` (``.safetensors`` when it has no suffix; ``.pt`` gives a
        torch archive of plain tensors) atomically; returns the path written."""
        p = Path(path)
        if not p.suffix:
            p = p.with_suffix(".safetensors")
        state = {"decoder." + k: v.detach().cpu().contiguous()
                 for k, v in self.decoder.state_dict().items()}
        state["codes"] = self.codes
        keep = ("epoch_loss", "epochs", "steps", "seconds", "world_size", "device", "shapes")
        meta = header(KIND, self.settings, self.names, self.history, keep)
        return modelfile.write(p, meta, state)

    @classmethod
    def load(cls, path, device: str = "cpu") -> Space:
        """Read a space written by :meth:`save`. Never executes code from the file; every value
        in its meta passes the checks user settings do, the decoder's size is bounded before it
        is built, and the weights and codes must have exactly the shapes the meta describes.
        Raises :class:`ModelFileError` saying what is wrong."""
        torch = load_torch()
        from ...runtime import resolve_device

        p = Path(path)
        meta, state = modelfile.read(p)
        ds, names, history = _read_meta(p, meta)
        ds.device = device
        codes = state.pop("codes", None)
        if codes is None or codes.dtype != np.float32 or codes.shape != (len(names),
                                                                         ds.latent_dim):
            what = "none" if codes is None else f"{codes.dtype} {tuple(codes.shape)}"
            raise ModelFileError(f"{p.name}: its codes ({what}) are not the float32 "
                                 f"{len(names)} shapes x {ds.latent_dim} numbers it describes.")
        if not np.isfinite(codes).all():
            raise ModelFileError(f"{p.name}: its codes hold NaN or infinite values.")
        decoder = build_decoder(ds)
        expected = {"decoder." + k: tuple(v.shape) for k, v in decoder.state_dict().items()}
        given = {k: tuple(v.shape) for k, v in state.items()}
        if expected != given:
            wrong = sorted(set(expected) ^ set(given)) or sorted(
                k for k in expected if expected[k] != given[k])
            raise ModelFileError(f"{p.name}: the weights do not match the decoder described in "
                                 f"the file ({', '.join(wrong)[:120]}).")
        if any(v.dtype != np.float32 for v in state.values()):
            raise ModelFileError(f"{p.name}: the weights are not float32.")
        decoder.load_state_dict({k[len("decoder."):]: torch.from_numpy(np.array(v))
                                 for k, v in state.items()}, strict=True)
        if not all(torch.isfinite(v).all() for v in decoder.state_dict().values()):
            raise ModelFileError(f"{p.name}: the weights hold NaN or infinite values.")
        dev = resolve_device(device)
        decoder.to(dev).eval()
        return cls(decoder, codes, names, ds, history, dev)


def _read_meta(p: Path, meta) -> tuple[DeepSDFSettings, list[str], dict]:
    """The settings, names and history a space file declares, checked like user input."""
    ds, names, history, _ = read_header(p, meta, KIND, DeepSDFSettings, what="decoder",
                                        max_code_values=MAX_CODE_VALUES)
    return ds, names, history


# --------------------------------------------------------------------------------------------
# distributed context


class _Dist:
    """World size, rank and device of this process; initialises torch.distributed from the
    torchrun environment (gloo on CPU, nccl on CUDA) and tears down only what it set up."""

    def __init__(self, device_name: str):
        torch = load_torch()
        import torch.distributed as dist

        from ...runtime import resolve_device

        self.dist = dist
        self.owned = False
        env_world = int(os.environ.get("WORLD_SIZE", "1") or 1)
        active = dist.is_available() and (dist.is_initialized() or env_world > 1)
        device = resolve_device(device_name)
        if active and device.type == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0") or 0)
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
        if active and not dist.is_initialized():
            if device.type not in ("cpu", "cuda"):
                raise SDFReconError(f"distributed training runs on CPUs or CUDA GPUs, not "
                                    f"'{device.type}'.")
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
            self.owned = True
        self.active = active
        self.world = dist.get_world_size() if active else 1
        self.rank = dist.get_rank() if active else 0
        self.device = device

    def all_reduce(self, tensor):
        if self.active:
            self.dist.all_reduce(tensor)
        return tensor

    def barrier(self):
        if self.active:
            self.dist.barrier()

    def close(self):
        if self.owned and self.dist.is_initialized():
            # DistributedDataParallel's reducer holds the group through reference cycles; left
            # to the interpreter's exit, gloo's threads were torn down unjoined and one rank in
            # about eight died of SIGABRT ("terminate called without an active exception")
            # after its work was done. Collect it and wait for every rank, then destroy.
            import gc

            gc.collect()
            self.dist.barrier()
            self.dist.destroy_process_group()


# --------------------------------------------------------------------------------------------
# training


def _check_collection(samples, names) -> list[tuple[np.ndarray, np.ndarray]]:
    if len(samples) != len(names):
        raise SDFReconError(f"{len(samples)} sample sets but {len(names)} names; give one name "
                            "per shape.")
    try:
        check_names(list(names))
    except ValueError as exc:
        raise SDFReconError(f"the shape names are not usable: {exc}.") from None
    out = []
    for name, pair in zip(names, samples, strict=True):
        try:
            xyz, sdf = pair
        except (TypeError, ValueError):
            raise SDFReconError(f"shape '{name}': give its samples as (xyz, sdf).") from None
        xyz = np.asarray(xyz, dtype=np.float32)
        sdf = np.asarray(sdf, dtype=np.float32).reshape(-1)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) != len(sdf) or not len(xyz):
            raise SDFReconError(f"shape '{name}': its samples must be xyz (M, 3) and sdf (M,) "
                                f"with M > 0; got {xyz.shape} and {sdf.shape}.")
        if not (np.isfinite(xyz).all() and np.isfinite(sdf).all()):
            raise SDFReconError(f"shape '{name}': its samples hold NaN or infinite values.")
        radius = float(np.sqrt((xyz.astype(np.float64) ** 2).sum(axis=1).max()))
        if radius > 1.5:
            raise SDFReconError(f"shape '{name}': samples reach {radius:.3g} from the origin; "
                                "normalise each shape into the unit sphere first.")
        out.append((xyz, sdf))
    return out


def lr_factor(ds: DeepSDFSettings, step: int, total_steps: int, steps_per_epoch: int) -> float:
    """The learning-rate multiplier at global ``step`` (both rates follow the same curve)."""
    if ds.lr_schedule == "step":
        return ds.lr_gamma ** ((step // max(1, steps_per_epoch)) // ds.lr_interval)
    if ds.lr_schedule == "onecycle":
        warm = max(1, int(0.05 * total_steps))
        if step < warm:
            return 0.1 + 0.9 * step / warm
        t = min(1.0, (step - warm) / max(1, total_steps - warm))
        return 0.002 + 0.998 * 0.5 * (1.0 + math.cos(math.pi * t))
    return 1.0


def _seed(*parts: int) -> int:
    """A 63-bit seed from integers (SeedSequence mixes them: nearby inputs, unrelated seeds)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0]
               >> np.uint64(1))


def epoch_order(seed: int, epoch: int, count: int) -> np.ndarray:
    """The shuffled shape order of ``epoch``: a function of (seed, epoch) alone."""
    return np.random.default_rng(_seed(seed, 1, epoch)).permutation(count)


def draw_indices(seed: int, step: int, shape: int, k: int, inside, outside, total: int):
    """The ``k`` sample rows shape ``shape`` uses at global ``step`` (with replacement; half
    from ``inside`` and half from ``outside`` when both are given and non-empty)."""
    rng = np.random.default_rng(_seed(seed, 2, step, shape))
    if inside is not None and len(inside) and len(outside):
        half = k // 2
        return np.concatenate([inside[rng.integers(0, len(inside), half)],
                               outside[rng.integers(0, len(outside), k - half)]])
    return rng.integers(0, total, k)


def train_space(samples: list[tuple[np.ndarray, np.ndarray]], names: list[str],
                settings: DeepSDFSettings | None = None, progress: Progress | None = None,
                log=None, *, save_path=None) -> Space:
    """Train a DeepSDF space on ``samples`` (one ``(xyz float32 (M, 3), sdf (M,))`` per shape,
    unit-sphere frame, negative inside) named ``names``; returns the :class:`Space` (on every
    rank when distributed).

    ``progress`` gets the phase ``training`` after every step with the fraction of steps done,
    ``detail`` "epoch e of E" and the step's clamped L1 as ``train_loss``; a cancel stops it
    between chunks (one chunk's forward and backward). ``log(line)`` gets about 50 epoch lines.
    ``save_path``: rank 0 writes the space there at the end (the others wait for it).
    Torch's global random state is left as it was."""
    torch = load_torch()
    ds = (settings or DeepSDFSettings()).check()
    data = _check_collection(samples, names)
    ctx = _Dist(ds.device)
    try:
        if ctx.world > len(data):
            raise SDFReconError(f"{ctx.world} processes for {len(data)} shapes: every process "
                                "needs at least one shape; start fewer processes.")
        devices = [ctx.device.index or 0] if ctx.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            space = _train(data, list(names), ds, ensure(progress), log, ctx)
        if save_path is not None:
            if ctx.rank == 0:
                space.history["saved_to"] = str(space.save(save_path))
            ctx.barrier()
        return space
    finally:
        ctx.close()


def _train(data, names, ds: DeepSDFSettings, progress, log, ctx: _Dist) -> Space:
    torch = load_torch()
    from ...runtime import training_threads

    threads = ds.threads or max(1, training_threads(0) // ctx.world)
    if ctx.device.type == "cpu" and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    device, world, rank = ctx.device, ctx.world, ctx.rank
    n_shapes, k = len(data), ds.samples_per_shape
    if n_shapes * ds.latent_dim > MAX_CODE_VALUES:
        raise ResourceError(f"{n_shapes:,} shapes x {ds.latent_dim} code numbers is more than "
                            f"the {MAX_CODE_VALUES:,} this add-on trains; use a smaller code.")
    batch = min(ds.shapes_per_batch, n_shapes)
    steps_per_epoch = n_shapes // batch
    total_steps = ds.epochs * steps_per_epoch
    owned = list(range(rank, n_shapes, world))
    local = {s: j for j, s in enumerate(owned)}

    _report(progress, ctx, 0.0, detail="preparing")
    shape_data = {}
    for s in owned:
        xyz, sdf = data[s]
        inside = outside = None
        if ds.balance_signs:
            inside, outside = np.flatnonzero(sdf < 0), np.flatnonzero(sdf >= 0)
        shape_data[s] = (torch.from_numpy(xyz).to(device), torch.from_numpy(sdf).to(device),
                         inside, outside)
    del data

    torch.manual_seed(ds.seed)
    decoder = build_decoder(ds).to(device)
    gen = torch.Generator().manual_seed(_seed(ds.seed, 3))
    all_codes = torch.randn(n_shapes, ds.latent_dim, generator=gen) * ds.code_std
    codes = torch.nn.Embedding(len(owned), ds.latent_dim,
                               max_norm=ds.code_bound or None).to(device)
    with torch.no_grad():
        codes.weight.copy_(all_codes[owned].to(device))
    model = decoder
    if world > 1:
        import inspect

        from torch.nn.parallel import DistributedDataParallel

        # the decoder has no buffers to keep in step; torch 2.13 renamed the switch
        params = inspect.signature(DistributedDataParallel.__init__).parameters
        no_sync = ({"forward_sync_buffers": False} if "forward_sync_buffers" in params
                   else {"broadcast_buffers": False})
        model = DistributedDataParallel(
            decoder, device_ids=[device.index] if device.type == "cuda" else None, **no_sync)
    opt = torch.optim.Adam([{"params": decoder.parameters(), "lr": ds.lr_decoder},
                            {"params": codes.parameters(), "lr": ds.lr_codes}])
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: lr_factor(ds, step, total_steps, steps_per_epoch))
    chunk_size = chunk_rows(ds, device.type)
    block = min(k, chunk_size)
    dropout = ds.dropout > 0
    # a rank never stops on its own: its cancel goes out with the step's all-reduce
    loop = Loop(progress, total_steps,
                report=lambda phase, fraction, **kw: _report(progress, ctx, fraction, **kw),
                check=lambda: None if ctx.active else progress.check())
    history = {"loss": [], "data_loss": [], "epoch_loss": loop.epoch_loss}
    t0 = time.perf_counter()
    log_every = max(1, ds.epochs // 50)
    decoder.train()
    for epoch in range(ds.epochs):
        with loop.epoch():
            order = epoch_order(ds.seed, epoch, n_shapes)
            ramp = min(1.0, (epoch + 1) / ds.code_reg_ramp) if ds.code_reg_ramp else 1.0
            for j in range(steps_per_epoch):
                step = loop.step
                chosen = order[j * batch:(j + 1) * batch]
                # units of work: (shape, block) with fixed blocks of a shape's k samples, so the
                # dropout generators do not depend on how a rank groups them into chunks
                units = []
                for s in (int(s) for s in chosen if s % world == rank):
                    xyz_t, sdf_t, inside, outside = shape_data[s]
                    idx = draw_indices(ds.seed, step, s, k, inside, outside, len(sdf_t))
                    for b, start in enumerate(range(0, k, block)):
                        units.append((s, b, idx[start:start + block]))
                chunks, current, rows = [], [], 0
                for u in units:
                    if current and rows + len(u[2]) > chunk_size:
                        chunks.append(current)
                        current, rows = [], 0
                    current.append(u)
                    rows += len(u[2])
                chunks.append(current)  # may be empty: the rank still joins the all-reduce
                opt.zero_grad(set_to_none=False)
                data_sum = reg_sum = 0.0
                scale = world / (batch * k)
                for c, chunk in enumerate(chunks):
                    loop.check()
                    sync = contextlib.nullcontext() if world == 1 or c == len(chunks) - 1 \
                        else model.no_sync()
                    with sync:
                        d, r = _chunk_loss(torch, model, codes, chunk, shape_data, local, ds,
                                           step, device, dropout, scale,
                                           world * ramp * ds.code_reg / batch)
                    data_sum += d
                    reg_sum += r
                if world > 1 and codes.weight.grad is not None:
                    codes.weight.grad.div_(world)  # a code's gradient was made on one rank only
                opt.step()
                sched.step()
                cancel = float(getattr(progress, "cancelled", False))
                stats = ctx.all_reduce(torch.tensor([data_sum, reg_sum, cancel],
                                                    dtype=torch.float64,
                                                    device=device)).cpu().numpy()
                if stats[2] > 0:
                    raise Cancelled()
                data_loss = float(stats[0]) / (batch * k)
                loss = data_loss + ramp * ds.code_reg * float(stats[1]) / batch
                history["data_loss"].append(data_loss)
                history["loss"].append(loss)
                loop.stepped(data_loss, detail=f"epoch {epoch + 1} of {ds.epochs}",
                             shown=data_loss)
        if log is not None and rank == 0 and (epoch % log_every == 0 or epoch == ds.epochs - 1):
            log(f"epoch {epoch + 1}/{ds.epochs}  loss {history['epoch_loss'][-1]:.5f}  "
                f"{time.perf_counter() - t0:.1f}s")
    gathered = torch.zeros(n_shapes, ds.latent_dim, dtype=torch.float32, device=device)
    with torch.no_grad():
        gathered[owned] = codes.weight.detach()
    ctx.all_reduce(gathered)
    codes_np = gathered.cpu().numpy()
    history["code_norm"] = float(np.linalg.norm(codes_np, axis=1).mean())
    history.update({"epochs": ds.epochs, "steps": loop.step,
                    "seconds": time.perf_counter() - t0,
                    "memory_estimate": estimate_memory(ds, n_shapes, device.type),
                    "chunk_samples": chunk_size,
                    "world_size": world, "threads": threads, "device": str(device),
                    "shapes": n_shapes})
    decoder.eval()
    return Space(decoder, codes_np, names, ds, history, device)


def _report(progress, ctx: _Dist, fraction: float, **kw) -> None:
    """progress.update("training", ...), except that a distributed rank does not stop on its
    own (the others would wait for it forever): its cancel flag goes out with the next step's
    all-reduce and every rank stops together."""
    try:
        progress.update("training", fraction, **kw)
    except Cancelled:
        if not ctx.active:
            raise


def _chunk_loss(torch, model, codes, chunk, shape_data, local, ds, step, device, dropout,
                scale, reg_weight):
    """Forward and backward of one chunk; returns (sum of clamped L1 over its samples, sum of
    ||z||^2 over the shapes it starts)."""
    xyz_parts, sdf_parts, code_rows, masks, firsts = [], [], [], [], []
    for s, b, idx in chunk:
        xyz_t, sdf_t, _, _ = shape_data[s]
        it = torch.from_numpy(idx).to(device)
        xyz_parts.append(xyz_t[it])
        sdf_parts.append(sdf_t[it])
        code_rows.append(torch.full((len(idx),), local[s], dtype=torch.long, device=device))
        if dropout:
            g = torch.Generator(device=device)
            g.manual_seed(_seed(ds.seed, 4, step, s, b))
            masks.append((g, len(idx)))
        if b == 0:
            firsts.append(local[s])
    if chunk:
        xyz = torch.cat(xyz_parts)
        target = torch.cat(sdf_parts)
        z = codes(torch.cat(code_rows))
    else:
        xyz = torch.zeros((0, 3), device=device)
        target = torch.zeros((0,), device=device)
        z = codes(torch.zeros((0,), dtype=torch.long, device=device))
    pred = model(torch.cat([z, xyz], dim=1), masks=masks or None).squeeze(-1)
    c = ds.clamp
    data = torch.abs(torch.clamp(pred, -c, c) - torch.clamp(target, -c, c)).sum()
    loss = data * scale
    reg = torch.zeros((), device=device)
    if firsts:
        zs = codes(torch.tensor(firsts, dtype=torch.long, device=device))
        reg = (zs * zs).sum()
        loss = loss + reg_weight * reg
    loss.backward()
    return float(data.detach()), float(reg.detach())


# --------------------------------------------------------------------------------------------
# inference: fitting a code, interpolating


def fit_code(space: Space, points, normals=None, iterations: int = 400, *,
             batch: int = 1024, lr: float = 5e-3, offset: float = 0.025, code_reg=None,
             init="random", seed: int = 0, progress: Progress | None = None):
    """DeepSDF inference: the decoder frozen, optimise one code so that ``f(z, p) = 0`` at the
    ``points`` (n, 3), and when ``normals`` (n, 3) are given also ``f(z, p + e n) = e`` for e
    uniform in (-offset, offset); plus the code prior ``code_reg * ||z||^2`` (default: the
    space's). Points and offsets are in the space's unit-sphere frame.

    The data term is a plain L1: every target lies within the training clamp, and clamping the
    prediction as training does leaves no gradient at all while the code's surface is farther
    than the clamp from the points (a fit of the large sphere from a code near zero stalled
    far from it that way: docs/benchmarks.md, *Measurements quoted in the code*).

    ``init``: ``"random"`` (N(0, code_std^2), seeded), ``"zero"``, or a code to start from.
    Adam with ``lr``, reduced x0.1 at half the iterations (DeepSDF's reconstruct.py); each
    iteration uses ``batch`` random points. Works on sparse (a few hundred points) and partial
    clouds: unobserved parts come from the decoder's prior.

    Returns ``(code float32 (latent_dim,), info)``; ``info`` has ``residual`` (mean |f| at all
    the points, unit-sphere units: a cloud far from the space fits badly), ``residual_median``,
    ``loss`` (the last iteration's), ``iterations``, ``seconds``, ``code_norm`` and
    ``nearest`` / ``nearest_distance`` (the closest training code)."""
    torch = load_torch()
    progress = ensure(progress)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
        raise SDFReconError(f"fit_code needs finite points (n, 3) with n > 0; got shape "
                            f"{pts.shape}.")
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape or not np.isfinite(nrm).all():
            raise SDFReconError("the normals must be finite and match the points' shape.")
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        if not (length > 0).all():
            raise SDFReconError("some normals have zero length.")
        nrm = nrm / length
    iterations = int(iterations)
    if iterations < 1:
        raise SDFReconError("fit_code needs at least one iteration.")
    ds = space.settings
    reg = ds.code_reg if code_reg is None else float(code_reg)
    rng = np.random.default_rng(seed)
    if isinstance(init, str):
        if init == "zero":
            z0 = np.zeros(ds.latent_dim, dtype=np.float32)
        elif init == "random":
            z0 = rng.normal(0.0, ds.code_std, ds.latent_dim).astype(np.float32)
        else:
            raise SDFReconError(f"init '{init}' is neither 'random', 'zero' nor a code.")
    else:
        z0 = space._code(init)
    device, decoder = space.device, space.decoder
    decoder.eval()
    flags = [p.requires_grad for p in decoder.parameters()]
    for p in decoder.parameters():
        p.requires_grad_(False)
    t0 = time.perf_counter()
    try:
        z = torch.tensor(z0, device=device, requires_grad=True)
        opt = torch.optim.Adam([z], lr=lr)
        p_t = torch.from_numpy(pts.astype(np.float32)).to(device)
        n_t = None if nrm is None else torch.from_numpy(nrm.astype(np.float32)).to(device)
        m = min(batch, len(pts))
        loss_value = math.nan
        loop = Loop(progress, iterations, phase="fitting", every=10)
        for it in range(iterations):
            loop.check()
            for group in opt.param_groups:
                group["lr"] = lr * (0.1 if it >= iterations // 2 else 1.0)
            sel = torch.from_numpy(rng.integers(0, len(pts), m)).to(device)
            x, target = p_t[sel], torch.zeros(m, device=device)
            if n_t is not None:
                e = torch.from_numpy(rng.uniform(-offset, offset, m).astype(np.float32)
                                     ).to(device)
                x = torch.cat([x, x + e[:, None] * n_t[sel]])
                target = torch.cat([target, e])
            opt.zero_grad()
            pred = decoder(torch.cat([z.expand(len(x), -1), x], dim=1)).squeeze(-1)
            loss = torch.abs(pred - target).mean() \
                + reg * (z * z).sum()
            loss.backward()
            opt.step()
            loss_value = float(loss.detach())
            loop.stepped(loss_value, detail=f"iteration {it + 1} of {iterations}",
                         shown=loss_value)
    finally:
        for p, flag in zip(decoder.parameters(), flags, strict=True):
            p.requires_grad_(flag)
    code = z.detach().cpu().numpy().astype(np.float32)
    residual = np.abs(space.field(code, progress=progress)(pts)[0])
    nearest, distance = space.nearest(code)
    info = {"residual": float(residual.mean()), "residual_median": float(np.median(residual)),
            "loss": loss_value, "iterations": iterations,
            "seconds": time.perf_counter() - t0, "code_norm": float(np.linalg.norm(code)),
            "nearest": nearest, "nearest_distance": distance,
            "normals": nrm is not None, "points": len(pts)}
    return code, info


#: iterations every start of the pose search runs before the best is kept
POSE_SEARCH_ITERATIONS = 60
#: starts that go on after the search, and the share of the refinement they run together
POSE_REFINE, POSE_REFINE_SHARE = 4, 1 / 3
#: Adam step sizes of the pose: yaw (radians), shift (space units), log scale
POSE_LR = (0.02, 5e-3, 5e-3)


def fit_pose(space: Space, points, normals=None, base=None, iterations: int = 400, *,
             yaws: int = 8, scales=None, search_iterations: int = POSE_SEARCH_ITERATIONS,
             refine: int = POSE_REFINE, code_weight: float | None = None,
             batch: int = 1024, lr: float = 5e-3, offset: float = 0.025,
             seed: int = 0, progress: Progress | None = None):
    """:func:`fit_code` with the pose (core/spaces/pose.py): the code, yaw, shift and log
    scale of ``u = scale * R_yaw @ A @ (x - centre) / radius + shift`` optimised together, so
    ``f(z, u(p)) = 0`` at the local ``points`` (and ``f(z, u(p) + e R n) = e`` with normals).

    One objective throughout: the mean |f| at the points (and the normals' offsets), plus how
    far points lie outside the sphere of radius UNIT_RADIUS that every collection's shape is
    normalised into (a lower bound of their distance to any shape of the space), both divided
    by the scale (the error in the cloud's own size), plus ``code_weight`` (default
    pose.POSE_PRIOR) x the code's mean square (its prior: a wrong turn or scale of a partial
    cloud fits about as closely, with a less likely code).

    Every start (``yaws`` turns times ``scales``, default pose.START_SCALES) runs
    ``search_iterations`` in one batch (each start its own code and pose; Adam keeps them
    independent); the ``refine`` starts whose residual (at up to 2,048 of the points, no
    offsets) plus the code prior is lowest go on together for POSE_REFINE_SHARE of
    ``iterations``; the lowest of them by the same measure runs the rest alone (the rate x0.1
    at half, as :func:`fit_code`). The scale stays within pose.SCALE_RANGE of the fit frame's.
    Without normals only the turn is fitted (the fit frame's centre and scale kept).

    Returns ``(code, pose, info)``; ``info`` as :func:`fit_code`'s, with ``starts`` (each
    start's yaw, scale and residual at the end of the search), ``refined`` (those that went on,
    with their residual, code mean square and score) and ``chosen``."""
    from ...data.families import UNIT_RADIUS
    from .. import pose as P

    torch = load_torch()
    progress = ensure(progress)
    base = base if base is not None else P.Pose(np.zeros(3), 1.0)
    scales = P.START_SCALES if scales is None else tuple(scales)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
        raise SDFReconError(f"fit_pose needs finite points (n, 3) with n > 0; got shape "
                            f"{pts.shape}.")
    if int(iterations) < 1:
        raise SDFReconError("fitting a pose needs at least one iteration.")
    ds = space.settings
    device, decoder = space.device, space.decoder
    rng = np.random.default_rng(seed)
    # the fixed part of the map: the fit frame and the up rotation, in float64 here
    u0 = (pts - base.centre) / base.radius @ base.up.T
    n0 = None
    if normals is not None:
        n0 = np.asarray(normals, dtype=np.float64)
        length = np.linalg.norm(n0, axis=1, keepdims=True)
        if n0.shape != pts.shape or not np.isfinite(n0).all() or not (length > 0).all():
            raise SDFReconError("the normals must be finite, non-zero and match the points.")
        n0 = (n0 / length) @ base.up.T
    # without normals nothing stops a fit from shrinking the cloud onto any patch of surface
    # (points scattered through a ball fitted a sofa that way): only the turn is fitted
    turn_only = n0 is None
    if turn_only:
        scales = (1.0,)
    grid = P.starts(int(yaws), scales)
    code_weight = P.POSE_PRIOR if code_weight is None else float(code_weight)
    lo, hi = (math.log(v) for v in P.SCALE_RANGE)
    p_t = torch.from_numpy(u0.astype(np.float32)).to(device)
    n_t = None if n0 is None else torch.from_numpy(n0.astype(np.float32)).to(device)
    m = min(batch, len(pts))
    t0 = time.perf_counter()

    def transform(yaw, log_s, shift, x):
        """x (m, 3) -> (S, m, 3) in every start's pose, and the starts' turns (S, 3, 3)."""
        c, s = torch.cos(yaw), torch.sin(yaw)
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rot = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
                           torch.stack([zero, zero, one], -1)], -2)  # (S, 3, 3)
        u = torch.exp(log_s)[:, None, None] * torch.einsum("sij,mj->smi", rot, x)
        return u + shift[:, None, :], rot

    def losses(z, yaw, log_s, shift, sel, e):
        u, rot = transform(yaw, log_s, shift, p_t[sel])
        x, target = u, torch.zeros(u.shape[:2], device=device)
        if n_t is not None:
            nu = torch.einsum("sij,mj->smi", rot, n_t[sel])
            x = torch.cat([u, u + e[None, :, None] * nu], dim=1)
            target = torch.cat([target, e[None, :].expand(len(u), -1)], dim=1)
        rows = torch.cat([z[:, None, :].expand(-1, x.shape[1], -1), x], dim=-1)
        pred = decoder(rows.reshape(-1, rows.shape[-1])).reshape(x.shape[:2])
        # the error in the cloud's own size (space units / scale): measured in the space's
        # units a shrunken cloud would fit better, anywhere near a surface
        # and a point outside the sphere every shape of the collections lies in is at least
        # that far from any of them, whatever the decoder says there (it never saw it): a
        # partial cloud blown up past its shape's size fits the field's outskirts otherwise
        outside = torch.relu(u.norm(dim=-1) - UNIT_RADIUS).mean(dim=1)
        # the code's prior as in the choice between poses: without it the refinement drifts to
        # unlikely codes that fit a wrong scale about as closely
        return (torch.abs(pred - target).mean(dim=1) + outside) / torch.exp(log_s) \
            + ds.code_reg * (z * z).sum(dim=1) + code_weight * (z * z).mean(dim=1)

    def run(z, yaw, log_s, shift, steps, phase_lr, loop, label, m, decay=None) -> float:
        opt = torch.optim.Adam([{"params": [z], "lr": phase_lr},
                                {"params": [yaw], "lr": POSE_LR[0]},
                                {"params": [shift], "lr": 0.0 if turn_only else POSE_LR[1]},
                                {"params": [log_s], "lr": 0.0 if turn_only else POSE_LR[2]}])
        base_lrs = [g["lr"] for g in opt.param_groups]
        value = math.nan
        for it in range(steps):
            loop.check()
            if decay is not None:
                for g, b in zip(opt.param_groups, base_lrs, strict=True):
                    g["lr"] = b * (0.1 if it >= decay else 1.0)
            sel = torch.from_numpy(rng.integers(0, len(pts), m)).to(device)
            e = torch.from_numpy(rng.uniform(-offset, offset, m).astype(np.float32)).to(device)
            opt.zero_grad()
            per_start = losses(z, yaw, log_s, shift, sel, e)
            per_start.sum().backward()
            opt.step()
            with torch.no_grad():
                log_s.clamp_(lo, hi)
            value = float(per_start.detach().min())
            loop.stepped(value, detail=f"{label}, step {it + 1} of {steps}", shown=value)
        return value

    flags = [p.requires_grad for p in decoder.parameters()]
    for p in decoder.parameters():
        p.requires_grad_(False)
    decoder.eval()
    try:
        loop = Loop(progress, search_iterations + int(iterations), phase="fitting", every=10)
        n_starts = len(grid)
        z0 = rng.normal(0.0, ds.code_std, ds.latent_dim).astype(np.float32)
        z = torch.tensor(np.tile(z0, (n_starts, 1)), device=device, requires_grad=True)
        yaw = torch.tensor([g[0] for g in grid], dtype=torch.float32, device=device,
                           requires_grad=True)
        log_s = torch.tensor([math.log(g[1]) for g in grid], dtype=torch.float32,
                             device=device, requires_grad=True)
        shift = torch.zeros(n_starts, 3, device=device, requires_grad=True)
        # the search sees a quarter of the points per step: many starts, each only compared
        run(z, yaw, log_s, shift, search_iterations, lr, loop, f"{n_starts} starting poses",
            max(64, m // 4))
        # each start judged on the same points, without offsets or the code prior
        judge = torch.from_numpy(rng.choice(len(pts), min(len(pts), 2048), replace=False)
                                 ).to(device)

        def residuals(z, yaw, log_s, shift):
            with torch.no_grad():
                u, _ = transform(yaw, log_s, shift, p_t[judge])
                rows = torch.cat([z[:, None, :].expand(-1, u.shape[1], -1), u], dim=-1)
                res = decoder(rows.reshape(-1, rows.shape[-1])).reshape(u.shape[:2])
                outside = torch.relu(u.norm(dim=-1) - UNIT_RADIUS).mean(dim=1)
                # in the cloud's own size, as the loss
                return ((res.abs().mean(1) + outside) / torch.exp(log_s)).cpu().numpy()

        res = residuals(z, yaw, log_s, shift)
        rank = res + code_weight * (z.detach() ** 2).mean(dim=1).cpu().numpy()
        tried = [{"yaw_degrees": math.degrees(g[0]), "scale": g[1], "residual": float(r)}
                 for g, r in zip(grid, res, strict=True)]
        # the best few go on together for a while (a partial cloud's search does not always
        # rank the right turn first), then the one whose residual and code prior are lowest
        # alone for the rest
        keep = torch.from_numpy(np.argsort(rank)[:max(1, min(refine, len(res)))]).to(device)
        z, yaw, log_s, shift = (t.detach()[keep].clone().requires_grad_(True)
                                for t in (z, yaw, log_s, shift))
        together = int(round(int(iterations) * POSE_REFINE_SHARE)) if len(keep) > 1 else 0
        if together:
            run(z, yaw, log_s, shift, together, lr, loop, f"refining {len(keep)} poses",
                max(64, m // 2))
        final = residuals(z, yaw, log_s, shift)
        prior = (z.detach() ** 2).mean(dim=1).cpu().numpy()
        score = final + code_weight * prior
        best = int(np.argmin(score))
        chosen = int(keep[best])
        refined = [{"start": int(k), "yaw_degrees": math.degrees(float(y)) % 360.0,
                    "scale": float(torch.exp(s_)), "residual": float(r),
                    "code_mean_square": float(c), "score": float(sc)}
                   for k, y, s_, r, c, sc in zip(keep.tolist(), yaw.detach(), log_s.detach(),
                                                 final, prior, score, strict=True)]
        z, yaw, log_s, shift = (t.detach()[best:best + 1].clone().requires_grad_(True)
                                for t in (z, yaw, log_s, shift))
        alone = int(iterations) - together
        loss_value = run(z, yaw, log_s, shift, alone, lr, loop, "refining", m,
                         decay=alone // 2) if alone > 0 else math.nan
        z, yaw, log_s, shift = (t.detach() for t in (z, yaw, log_s, shift))
    finally:
        for p, flag in zip(decoder.parameters(), flags, strict=True):
            p.requires_grad_(flag)
    code = z.detach()[0].cpu().numpy().astype(np.float32)
    pose = P.Pose(base.centre, base.radius, float(yaw.detach()[0]) % (2 * math.pi),
                  float(torch.exp(log_s.detach()[0])),
                  shift.detach()[0].cpu().numpy().astype(np.float64), base.up)
    residual = np.abs(space.field(code, progress=progress)(pose.to_space(pts))[0])
    nearest, distance = space.nearest(code)
    info = {"residual": float(residual.mean()), "residual_median": float(np.median(residual)),
            "loss": loss_value, "iterations": int(iterations),
            "search_iterations": search_iterations, "seconds": time.perf_counter() - t0,
            "code_norm": float(np.linalg.norm(code)), "nearest": nearest,
            "nearest_distance": distance, "normals": normals is not None, "points": len(pts),
            "starts": tried, "chosen": chosen, "refined": refined}
    return code, pose, info


def interpolate(code_a, code_b, steps: int) -> np.ndarray:
    """``steps`` codes (steps, latent_dim) on the straight line from ``code_a`` to ``code_b``;
    the first and last rows are exactly the inputs."""
    a = np.asarray(code_a, dtype=np.float32).reshape(-1)
    b = np.asarray(code_b, dtype=np.float32).reshape(-1)
    if a.shape != b.shape:
        raise SDFReconError(f"cannot interpolate codes of {a.size} and {b.size} numbers.")
    steps = int(steps)
    if steps < 2:
        raise SDFReconError("interpolation needs at least 2 steps (the two ends).")
    t = np.linspace(0.0, 1.0, steps, dtype=np.float64)[:, None]
    out = ((1.0 - t) * a[None].astype(np.float64) + t * b[None].astype(np.float64)
           ).astype(np.float32)
    out[0], out[-1] = a, b
    return out


# --------------------------------------------------------------------------------------------
# sample sets: analytic shapes (tests, demos) and .npz files


def samples_from_sdf(sdf, count: int, seed: int = 0, near_std=(0.05, 0.0158),
                     uniform_fraction: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """DeepSDF-style training samples of an exact SDF ``sdf(p (n, 3) float64) -> (n,)`` whose
    shape lies inside the unit sphere: ``count`` points, ``uniform_fraction`` of them uniform in
    the unit ball and the rest split between surface points perturbed by N(0, s^2) for each s
    in ``near_std`` (DeepSDF's variances 0.0025 and 0.00025); surface points come from
    projecting uniform points along the gradient. Returns ``(xyz float32 (count, 3), sdf float32
    (count,))``, all within the unit ball."""
    from ...data.shapes import gradient

    rng = np.random.default_rng(seed)

    def ball(n):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d * rng.random((n, 1)) ** (1.0 / 3.0)

    n_uniform = int(round(uniform_fraction * count))
    parts = [ball(n_uniform)] if n_uniform else []
    need = count - n_uniform
    per = [need // len(near_std) + (1 if i < need % len(near_std) else 0)
           for i in range(len(near_std))]
    for std, n in zip(near_std, per, strict=True):
        got = []
        while sum(len(g) for g in got) < n:
            p = ball(2 * n + 16)
            for _ in range(4):
                g = gradient(sdf, p)
                p = p - (sdf(p) / np.maximum((g * g).sum(axis=1), 1e-12))[:, None] * g
            p = p + rng.normal(0.0, std, p.shape)
            got.append(p[np.linalg.norm(p, axis=1) <= 1.0])
        parts.append(np.concatenate(got)[:n])
    xyz = np.concatenate(parts)
    return xyz.astype(np.float32), sdf(xyz).astype(np.float32)


def analytic_collection(count: int, samples: int = 20000, seed: int = 0):
    """A family of ``count`` analytic shapes inside the unit sphere (spheres, rounded boxes and
    tori of varying sizes, in turn) with :func:`samples_from_sdf` samples; returns
    ``(samples, names, sdfs)`` where ``sdfs[i]`` is shape i's exact SDF."""
    from ...data import shapes

    rng = np.random.default_rng(seed)
    out, names, sdfs = [], [], []
    for i in range(count):
        kind = ("sphere", "box", "torus")[i % 3]
        if kind == "sphere":
            r = float(rng.uniform(0.3, 0.85))
            f, name = shapes.sphere(radius=r), f"sphere_{i:03d}_r{r:.2f}"
        elif kind == "box":
            half = rng.uniform(0.25, 0.55, 3)
            f = shapes.rounded_box(half=tuple(half), radius=0.05)
            name = f"box_{i:03d}"
        else:
            major = float(rng.uniform(0.4, 0.65))
            minor = float(rng.uniform(0.1, min(0.3, 0.95 - major)))
            f, name = shapes.torus(major, minor), f"torus_{i:03d}"
        out.append(samples_from_sdf(f, samples, seed=seed * 1000 + i))
        names.append(name)
        sdfs.append(f)
    return out, names, sdfs


def read_samples(path) -> tuple[np.ndarray, np.ndarray]:
    """SDF samples of one shape from a ``.npz`` file: arrays ``xyz`` (M, 3) and ``sdf`` (M,),
    or DeepSDF's ``pos`` and ``neg`` (M, 4: x y z sdf). Nothing is unpickled, and every array's
    declared size is checked against :data:`MAX_SAMPLES_PER_SHAPE` before it is read."""
    p = Path(path)
    try:
        zf = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputFileError(p, f"not a readable .npz archive ({exc}).") from None
    with zf:
        members = {n[:-4]: n for n in zf.namelist() if n.endswith(".npy")}

        def array(key, columns):
            with zf.open(members[key]) as fh:
                try:
                    version = np.lib.format.read_magic(fh)
                    header = {(1, 0): np.lib.format.read_array_header_1_0,
                              (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if header is None:
                        raise ValueError(f".npy format version {version} is not supported")
                    shape, fortran, dtype = header(fh)
                except ValueError as exc:
                    raise InputFileError(p, f"array '{key}' is not a .npy array ({exc}).") \
                        from None
                if dtype.hasobject or dtype.kind not in "fiu":
                    raise InputFileError(p, f"array '{key}' holds {dtype}, not numbers.")
                if len(shape) != (2 if columns else 1) or (columns and shape[1] != columns):
                    raise InputFileError(p, f"array '{key}' has shape {shape}; expected (M"
                                            + (f", {columns})" if columns else ",)") + ".")
                if shape[0] > MAX_SAMPLES_PER_SHAPE:
                    raise InputFileError(p, f"array '{key}' declares {shape[0]:,} rows, more "
                                            f"than {MAX_SAMPLES_PER_SHAPE:,}.")
                nbytes = int(np.prod(shape)) * dtype.itemsize
                raw = fh.read(nbytes)
                if len(raw) != nbytes:
                    raise InputFileError(p, f"array '{key}' is truncated.")
                a = np.frombuffer(raw, dtype=dtype).reshape(shape, order="F" if fortran
                                                            else "C")
                return a.astype(np.float32)

        try:
            if "xyz" in members and "sdf" in members:
                xyz, sdf = array("xyz", 3), array("sdf", 0)
            elif "pos" in members and "neg" in members:
                both = np.concatenate([array("pos", 4), array("neg", 4)])
                xyz, sdf = both[:, :3], both[:, 3]
            else:
                raise InputFileError(p, "holds neither arrays 'xyz' and 'sdf' nor DeepSDF's "
                                        "'pos' and 'neg'.")
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise InputFileError(p, f"the archive is damaged ({exc}).") from None
    if len(xyz) != len(sdf) or not len(xyz):
        raise InputFileError(p, f"'xyz' has {len(xyz)} rows and 'sdf' {len(sdf)}; they must "
                                "match and not be empty.")
    return np.ascontiguousarray(xyz), np.ascontiguousarray(sdf)


# --------------------------------------------------------------------------------------------
# command line (usable under torchrun)


def _settings_parser(parser: argparse.ArgumentParser) -> None:
    from ...spec import add_argument

    group = parser.add_argument_group("DeepSDF settings")
    for f in fields(DeepSDFSettings):
        add_argument(group, f, f.name)


def settings_from_args(ns: argparse.Namespace) -> DeepSDFSettings:
    """The settings an argument namespace from :func:`main`'s parser describes: the preset's
    values, then every option given."""
    given = {f.name: getattr(ns, f.name) for f in fields(DeepSDFSettings)
             if getattr(ns, f.name, None) is not None}
    preset = given.pop("preset", "fast")
    return deepsdf_preset(preset, **given)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m blender_sdf_recon.core.spaces.deepsdf.model",
        description="Train a DeepSDF shape space (also under torchrun --nproc-per-node N).")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train a space on .npz sample files or a demo family")
    train.add_argument("inputs", nargs="*", type=Path,
                       help=".npz files with xyz and sdf (or DeepSDF's pos and neg), one per "
                            "shape, already in the unit sphere")
    train.add_argument("--demo", type=int, default=0, metavar="N",
                       help="train on N analytic shapes instead of files")
    train.add_argument("--demo-samples", type=int, default=20000, metavar="M",
                       help="samples per demo shape")
    train.add_argument("--out", type=Path, required=True, help="space file to write (rank 0)")
    train.add_argument("--history-json", type=Path, default=None,
                       help="also write the per-step losses and timings as JSON (rank 0)")
    train.add_argument("--quiet", action="store_true", help="no epoch lines on stderr")
    _settings_parser(train)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rank = int(os.environ.get("RANK", "0") or 0)

    def echo(line):
        print(line, file=sys.stderr, flush=True)

    try:
        ds = settings_from_args(args)
        if args.demo:
            samples, names, _ = analytic_collection(args.demo, args.demo_samples, ds.seed)
        elif args.inputs:
            samples = [read_samples(p) for p in args.inputs]
            names = [p.stem for p in args.inputs]
        else:
            raise SDFReconError("give .npz sample files or --demo N.")
        space = train_space(samples, names, ds, log=None if args.quiet else echo,
                            save_path=args.out)
        if rank == 0 and args.history_json is not None:
            args.history_json.parent.mkdir(parents=True, exist_ok=True)
            from ...io.safeio import write_json

            write_json(args.history_json, space.history, indent=None, default=float)
    except Cancelled:
        return 1
    except SDFReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
