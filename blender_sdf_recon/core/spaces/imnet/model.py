"""IM-NET (Chen and Zhang 2019, "Learning Implicit Fields for Generative Shape Modeling"): an
occupancy decoder f(z, x) -> inside (1) / outside (0), trained as the decoder of an
auto-encoder over voxels (IM-AE) with progressive resolutions, and a latent WGAN-GP on the
auto-encoder's features for new shapes (IM-GAN). No bpy.

Frames and units
    Every coordinate is in the collection's *unit-sphere frame* (shapes inside radius 0.97,
    see :mod:`.collection`). Voxel grids cover the cube [-1, 1]^3: voxel ``(i, j, k)`` of an
    ``r``-grid has its centre at ``-1 + (i + 0.5) * 2 / r`` on each axis, and a volume array is
    indexed ``[i, j, k]`` (x, y, z).

Sampling (:func:`voxel_samples`, the source document's section 3.2)
    Each shape is voxelised at 16^3, 32^3, 64^3 (and 128^3 when a stage asks for it) from its
    exact signed distance, coarse to fine: a finer voxel whose coarse parent's |SDF| exceeds
    the distance between the two centres inherits the parent's sign (the SDF is 1-Lipschitz),
    so exact queries are made only near the surface. At each resolution the points are voxel
    centres: those within 3 voxels (Chebyshev) of a boundary voxel (one whose 6-neighbour has
    the other occupancy), and, if fewer than the resolution's count (:data:`POINT_COUNTS`, the
    document's table: 16^3, 16^3 x 2, 32^3, 32^3 x 4), random other voxels up to it; more band
    voxels than the count are subsampled. 16^3 takes every voxel. The band flag is kept with
    each point; training weighs band points 1 and the others ``void_weight`` (below 1: the
    surface matters more, small errors far from it are forgiven). Cached per shape in
    ``DIR/voxels/<name>.npz``, keyed by the mesh's SHA-256.

Loss
    The weighted mean squared error of the document: ``L = sum w_p |f(p) - F(p)|^2 / sum w_p``
    (:func:`weighted_mse`).

IM-AE (:func:`train_space`)
    A 3D CNN encoder (64^3 voxels, five 4^3 convolutions: four of stride 2 with instance
    normalisation and leaky ReLU, the last to ``latent_dim`` numbers with a sigmoid) feeds the
    decoder; both are trained together, **progressively** as the document does: the 16^3
    points first, then 32^3, then 64^3, every stage continuing from the weights of the one
    before (``stages``; the reference preset). The fast preset trains straight at 64^3: on 2
    cores that reached a better volume in the same time (bench/imnet_ablation.py).

The decoder
    ``num_layers`` fully connected layers of ``width``, ``width / 2``, ... (halving, at least
    ``min_width``) with leaky ReLU (0.02); with ``skip`` the input (z, x, y, z) is copied and
    concatenated to every hidden layer's input (the document's skip connections; switch them
    off for long feature vectors), then one output, clamped leakily to [0, 1] (IM-NET's
    ``max(min(h, 0.01 h + 0.99), 0.01 h)``). For extraction an occupancy becomes the signed
    value ``(0.5 - f) * TRANSITION`` (negative inside), :data:`TRANSITION` about the width in
    which a trained decoder goes from 0 to 1, so the adaptive extraction's "near the surface"
    test sees values of the size of a distance.

IM-GAN (:func:`train_gan`)
    A WGAN with gradient penalty (Gulrajani et al.) in the feature space: generator noise
    (``noise_dim``) -> width -> width -> ``latent_dim`` (leaky ReLU, sigmoid out), critic
    ``latent_dim`` -> width -> width -> 1; Adam; ``critic_steps`` critic updates per generator
    update. Its generator is stored in the space file; :meth:`Space.generate` draws features.

Model files
    :meth:`Space.save` writes encoder, decoder, the training features (``codes``) and, after
    ``space train-gan``, the generator, with ``kind: "imnet"`` through :mod:`.modelfile`
    (safetensors or ``.pt`` of plain tensors; no pickle); :meth:`Space.load` checks every
    setting like user input and every tensor's shape against the networks it describes.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...errors import ModelFileError, ResourceError, SDFReconError
from ...io import modelfile, npzcache
from ...io.spacefile import (
    LatentCodes,
    check_fields,
    check_size,
    defaults,
    header,
    make_preset,
    read_header,
    settings_from,
)
from ...progress import CheckOnly, Progress, ensure
from ...runtime import load_torch, set_threads
from ...runtime.training import Loop
from ...spec import device_spec, seed_spec, spec, threads_spec

KIND = "imnet"
LABEL = "IM-NET"
#: the document's point counts per voxel resolution (16^3; 16^3 x 2; 32^3; 32^3 x 4)
POINT_COUNTS = {16: 4096, 32: 8192, 64: 32768, 128: 131072}
RESOLUTIONS = tuple(POINT_COUNTS)
#: the encoder's input resolution
ENCODER_RES = 64
#: voxels (Chebyshev) around the boundary that count as near the surface
BAND_VOXELS = 3
VOXEL_DIR = "voxels"
VOXEL_VERSION = 1
#: occupancy -> signed value scale: one 64^3 voxel (2/64), over which a trained decoder goes
#: from inside to outside
TRANSITION = 2.0 / 64
LEAK = 0.02
#: numbers the encoder, decoder and generator together may hold
MAX_PARAMETERS = 200_000_000

PRESETS = [
    ("fast", "Fast", "Narrow encoder and decoder, several shapes per step: about 30-40 minutes "
                     "on one CPU core for 64 shapes"),
    ("reference", "Reference", "IM-NET's published networks and recipe (a GPU job)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]


def _int_list(name: str, text: str, allowed=None, least: int = 1) -> list[int]:
    try:
        values = [int(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise SDFReconError(f"setting '{name}' is {text!r}; give whole numbers separated by "
                            "commas, e.g. 16,32,64.") from None
    if not values or any(v < least for v in values):
        raise SDFReconError(f"setting '{name}' is {text!r}; give at least one whole number of "
                            f"{least} or more.")
    if allowed is not None and any(v not in allowed for v in values):
        raise SDFReconError(f"setting '{name}' is {text!r}; each value must be one of "
                            f"{', '.join(map(str, allowed))}.")
    return values


@dataclass
class IMNetSettings:
    """Everything that decides a trained IM-AE space (coordinates in the unit-sphere frame)."""

    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset")
    latent_dim: int = spec(128, "Numbers in a shape's feature vector (the encoder's output)",
                           min=1, max=4096, label="Feature Size", advanced=True)
    width: int = spec(512, "Width of the decoder's first hidden layer; each next one has half, "
                      "down to Min Width (IM-NET: 2048)", min=8, max=8192, label="Width",
                      advanced=True)
    min_width: int = spec(32, "Narrowest hidden layer of the decoder", min=4, max=8192,
                          label="Min Width", advanced=True)
    num_layers: int = spec(4, "Hidden layers of the decoder (IM-NET: 5)", min=1, max=16,
                           label="Hidden Layers", advanced=True)
    skip: bool = spec(True, "Copy the input (feature and x y z) into every hidden layer (the "
                      "document's skip connections; off for long feature vectors)",
                      label="Skip Connections", advanced=True)
    encoder_channels: int = spec(8, "Channels of the encoder's first convolution, doubled at "
                                 "each of the next three (IM-NET: 32)", min=1, max=256,
                                 label="Encoder Channels", advanced=True)
    stages: str = spec("64", "Voxel resolutions trained on, in order, each stage starting "
                       "from the weights of the one before: '16,32,64' is the document's "
                       "progressive training (the reference preset); straight at 64^3 reached "
                       "a better volume in the same time on 2 cores (bench/imnet_ablation.py)",
                       label="Stages", advanced=True)
    stage_epochs: str = spec("", "Epochs of each stage, comma separated; empty: Epochs "
                             "for every stage (giving Epochs or Stages alone empties it)",
                             label="Stage Epochs", advanced=True)
    epochs: int = spec(800, "Passes over the collection in each stage (when Stage Epochs is "
                       "empty)", min=1, max=100000, label="Epochs", advanced=True)
    shapes_per_batch: int = spec(4, "Shapes in one optimisation step (IM-NET: 1)", min=1,
                                 max=100000, label="Shapes per Step", advanced=True)
    points_per_shape: int = spec(1024, "Of a stage's points of each shape, this many random ones "
                                 "per step; 0: all of them (IM-NET)", min=0, max=1 << 20,
                                 label="Points per Shape", advanced=True)
    void_weight: float = spec(0.5, "Loss weight of points away from the surface band (the band's "
                              "is 1)", min=0.0, max=1.0, label="Void Weight", advanced=True)
    inside_weight: float = spec(1.0, "Loss weight factor of the points inside a shape (1: "
                                "the document's loss). Tried for chairs, whose inside is "
                                "about 1 % of the volume: 10 reached a lower volume IoU of "
                                "unseen chairs in the same time than 1 (0.33 vs 0.41, "
                                "bench/imnet_ablation.py)", min=0.01, max=1000.0,
                                label="Inside Weight", advanced=True)
    lr: float = spec(1e-3, "Adam learning rate of the decoder (IM-NET: 5e-5)", min=1e-7,
                     max=1.0, label="Learning Rate", advanced=True)
    encoder_lr: float = spec(1e-4, "Adam learning rate of the encoder (IM-NET: 5e-5, as the "
                             "decoder's). Keep it about a tenth of the decoder's: at 1e-3 the "
                             "encoder's sigmoid features saturate at 0 or 1 within 50 steps and "
                             "training stalls at the loss of a constant prediction", min=1e-7,
                             max=1.0, label="Encoder Rate", advanced=True)
    beta1: float = spec(0.9, "Adam beta1 (IM-NET: 0.5)", min=0.0, max=0.9999, label="Beta1",
                        advanced=True)
    seed: int = seed_spec("Random seed: the same collection and seed give the same space on the "
                          "CPU")
    device: str = device_spec()
    threads: int = threads_spec()

    def stage_list(self) -> list[int]:
        return _int_list("stages", self.stages, RESOLUTIONS)

    def epoch_list(self) -> list[int]:
        stages = self.stage_list()
        if not str(self.stage_epochs).strip():
            return [int(self.epochs)] * len(stages)
        values = _int_list("stage_epochs", self.stage_epochs)
        if len(values) != len(stages):
            raise SDFReconError(f"setting 'stage_epochs' has {len(values)} value(s) for "
                                f"{len(stages)} stage(s) ({self.stages}); give one per stage.")
        return values

    def widths(self) -> list[int]:
        return [max(self.min_width, self.width >> i) for i in range(self.num_layers)]

    def check(self) -> IMNetSettings:
        check_fields(self)
        stages = self.stage_list()
        if stages != sorted(stages) or len(set(stages)) != len(stages):
            raise SDFReconError(f"setting 'stages' is {self.stages!r}; give resolutions from "
                                "coarse to fine, each once.")
        self.epoch_list()
        check_size(parameters(self), MAX_PARAMETERS, "IM-AE", "Use fewer or narrower layers.")
        return self


_FAST = defaults(IMNetSettings)

IMNET_PRESETS: dict[str, dict] = {
    # the field defaults, chosen by bench/imnet_ablation.py on 64 sofas (one thread, equal
    # training time; docs/benchmarks.md, *IM-AE recipes at equal training time*): straight to
    # 64^3 reached a clearly higher volume IoU on unseen sofas than progressive 16-32-64 (its
    # coarse stages still predicted "outside" everywhere when they ended); 4 shapes x 1024
    # points per step beat 8 x 2048 (more, cheaper steps); the encoder's rate is a tenth of the
    # decoder's (at the same rate it stalls, see encoder_lr). 800 epochs: thin parts come late,
    # chairs' legs and backs after 300-600 passes (the unseen chairs' error epoch by epoch is in
    # docs/benchmarks.md, *IM-NET on chairs and sofas*, "Along the way to 800 epochs"). Width
    # 512 (it was 256): the chairs' reconstruction error fell at every epoch count, the sofas'
    # stayed as it was, for a longer training ("What the width changed", same section)
    "fast": _FAST,
    # the document's networks (decoder 2048-1024-512-256-128 with the input copied into every
    # layer, encoder 32-64-128-256 channels to a 128-d feature, Adam 5e-5 with beta1 0.5, one
    # shape per step with all its points) and IM-NET's released stage lengths (200 epochs at
    # each of 16^3, 32^3 and 64^3)
    "reference": {
        "latent_dim": 128, "width": 2048, "min_width": 128, "num_layers": 5, "skip": True,
        "encoder_channels": 32, "stages": "16,32,64", "stage_epochs": "", "epochs": 200,
        "shapes_per_batch": 1, "points_per_shape": 0, "void_weight": 0.5, "lr": 5e-5,
        "encoder_lr": 5e-5, "beta1": 0.5,
    },
}


def imnet_preset(name: str, **overrides) -> IMNetSettings:
    """Checked :class:`IMNetSettings` of preset ``name``, then ``overrides``. Giving ``epochs``
    or ``stages`` without ``stage_epochs`` clears the preset's per-stage epochs (``epochs``
    then applies to every stage)."""
    if ("epochs" in overrides or "stages" in overrides) and "stage_epochs" not in overrides:
        overrides = dict(overrides, stage_epochs="")
    return make_preset(IMNetSettings, IMNET_PRESETS, "IM-NET", name, **overrides)


GAN_PRESETS_LIST = [
    ("fast", "Fast", "Narrower generator and critic, fewer iterations: minutes on a CPU"),
    ("reference", "Reference", "IM-GAN's table: widths 2048, Adam 5e-5, batch 50"),
    ("custom", "Custom", "Your own values"),
]


@dataclass
class GANSettings:
    """IM-GAN's latent WGAN-GP (features of the IM-AE it is trained on)."""

    preset: str = spec("fast", "Training recipe", choices=GAN_PRESETS_LIST, label="Preset")
    noise_dim: int = spec(128, "Numbers of the generator's input noise", min=1, max=4096,
                          label="Noise Size", advanced=True)
    width: int = spec(256, "Width of the generator's and critic's two hidden layers (IM-GAN: "
                      "2048)", min=8, max=8192, label="Width", advanced=True)
    iterations: int = spec(15000, "Generator updates", min=1, max=10_000_000,
                           label="Iterations", advanced=True)
    critic_steps: int = spec(5, "Critic updates per generator update", min=1, max=100,
                             label="Critic Steps", advanced=True)
    gp_weight: float = spec(10.0, "Weight of the gradient penalty", min=0.0, max=1e4,
                            label="Penalty Weight", advanced=True)
    batch: int = spec(50, "Features per step", min=1, max=100000, label="Batch",
                      advanced=True)
    lr: float = spec(1e-4, "Adam learning rate (IM-GAN: 5e-5)", min=1e-7, max=1.0,
                     label="Learning Rate", advanced=True)
    beta1: float = spec(0.5, "Adam beta1", min=0.0, max=0.9999, label="Beta1", advanced=True)
    beta2: float = spec(0.999, "Adam beta2", min=0.0, max=0.99999, label="Beta2",
                        advanced=True)
    eps: float = spec(1e-8, "Adam epsilon", min=1e-12, max=1.0, label="Epsilon", advanced=True)
    seed: int = seed_spec("Random seed")
    device: str = device_spec("Where to train")
    threads: int = threads_spec("CPU threads")

    def check(self) -> GANSettings:
        check_fields(self)
        return self


_GAN_FAST = defaults(GANSettings)
GAN_PRESETS = {
    # chosen on the sofa and chair spaces of bench/imnet_bench.py (docs/benchmarks.md, *IM-NET
    # on chairs and sofas*). The iterations by a feature-space check (COV / MMD of 48 generated
    # features against the 16 test shapes' encoded ones, Euclidean, mean of 5 seeds): 15,000
    # reached the Gaussian's on sofas where fewer fell short and more did no better; a wider
    # generator or a higher rate was no better. Re-checked on meshes against 16 fresh
    # validation sofas (a collection of seed 1, not the test split): on the 256-wide sofa
    # space 15,000 beat the Gaussian on both COV and MMD; on the 512-wide one (the IM-AE preset
    # since, bench/imnet_gan_check.py) no count wins on both, 15,000 kept (the figures: same
    # section, "An earlier stop's notes on the IM-GAN preset" and "The IM-GAN's iterations
    # re-checked"; the time: *Measurements quoted in the code*)
    "fast": _GAN_FAST,
    # the document's table: 128 -> 2048 -> 2048 -> 128 and 128 -> 2048 -> 2048 -> 1, Adam lr
    # 5e-5, betas (0.5, 0.999), eps 1e-8, batch 50; WGAN-GP's own lambda 10 and 5 critic steps;
    # the number of iterations is not in the table (IM-GAN's code runs 10,000 epochs)
    "reference": {"noise_dim": 128, "width": 2048, "iterations": 10000, "critic_steps": 5,
                  "gp_weight": 10.0, "batch": 50, "lr": 5e-5, "beta1": 0.5, "beta2": 0.999,
                  "eps": 1e-8},
}


def gan_preset(name: str, **overrides) -> GANSettings:
    return make_preset(GANSettings, GAN_PRESETS, "IM-GAN", name, **overrides)


# --------------------------------------------------------------------------------------------
# the networks




def decoder_widths(latent_dim: int, width: int, num_layers: int, skip: bool,
                   min_width: int = 1) -> list[tuple[int, int]]:
    """(fan-in, fan-out) of each linear layer of a decoder, the output layer last."""
    inputs = latent_dim + 3
    layers, fan_in = [], inputs
    for i in range(num_layers):
        out = max(min_width, width >> i)
        layers.append((fan_in, out))
        fan_in = out + (inputs if skip else 0)
    layers.append((fan_in, 1))
    return layers


def parameters(s: IMNetSettings) -> int:
    dec = sum(i * o + o for i, o in decoder_widths(s.latent_dim, s.width, s.num_layers, s.skip,
                                                   s.min_width))
    c = s.encoder_channels
    chans = [1, c, 2 * c, 4 * c, 8 * c]
    enc = sum(a * b * 64 for a, b in zip(chans[:-1], chans[1:], strict=True))
    enc += chans[-1] * s.latent_dim * 64 + s.latent_dim
    return dec + enc


def leaky_clamp(torch, h):
    """IM-NET's output: ``h`` on [0, 1], slope 0.01 beyond (no dead gradient)."""
    return torch.max(torch.min(h, h * 0.01 + 0.99), h * 0.01)


def build_decoder(latent_dim: int, width: int, num_layers: int, skip: bool = True,
                  min_width: int = 1):
    """The IM-NET decoder: rows ``[z, x, y, z]`` (n, latent_dim + 3) -> occupancy (n, 1).
    ``latent_dim`` 0 gives a decoder of points alone (the per-shape Occupancy method).

    The feature (in (0, 1), the encoder's sigmoid) enters as ``2 z - 1``: a fresh encoder
    gives every shape about 0.5, and 128 inputs of 0.5 copied into every layer act as a large
    random bias that slowed learning the shape several times over (docs/benchmarks.md,
    *Measurements quoted in the code*)."""
    torch = load_torch()
    nn = torch.nn

    class Decoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.skip = bool(skip)
            self.layers = nn.ModuleList(
                nn.Linear(i, o) for i, o in decoder_widths(latent_dim, width, num_layers, skip,
                                                           min_width))

        def forward(self, rows):
            if latent_dim:
                rows = torch.cat([2.0 * rows[:, :latent_dim] - 1.0, rows[:, latent_dim:]], dim=1)
            h = rows
            for layer in self.layers[:-1]:
                h = nn.functional.leaky_relu(layer(h), LEAK)
                if self.skip:
                    h = torch.cat([h, rows], dim=1)
            return leaky_clamp(torch, self.layers[-1](h))

    return Decoder()


def build_encoder(latent_dim: int, channels: int):
    """IM-AE's encoder: (B, 1, 64, 64, 64) voxels -> (B, latent_dim) features in (0, 1)."""
    torch = load_torch()
    nn = torch.nn
    c = channels
    chans = [1, c, 2 * c, 4 * c, 8 * c]
    blocks = []
    for a, b in zip(chans[:-1], chans[1:], strict=True):
        blocks += [nn.Conv3d(a, b, 4, stride=2, padding=1, bias=False),
                   nn.InstanceNorm3d(b, affine=True), nn.LeakyReLU(LEAK)]
    blocks += [nn.Conv3d(chans[-1], latent_dim, 4, stride=1, padding=0, bias=True),
               nn.Flatten(), nn.Sigmoid()]
    return nn.Sequential(*blocks)


def build_generator(noise_dim: int, width: int, latent_dim: int):
    nn = load_torch().nn
    return nn.Sequential(nn.Linear(noise_dim, width), nn.LeakyReLU(LEAK),
                         nn.Linear(width, width), nn.LeakyReLU(LEAK),
                         nn.Linear(width, latent_dim), nn.Sigmoid())


def build_critic(latent_dim: int, width: int):
    nn = load_torch().nn
    return nn.Sequential(nn.Linear(latent_dim, width), nn.LeakyReLU(LEAK),
                         nn.Linear(width, width), nn.LeakyReLU(LEAK), nn.Linear(width, 1))


def weighted_mse(pred, target, weight):
    """The document's loss: ``sum w (f - F)^2 / sum w`` (torch tensors of one shape)."""
    return (weight * (pred - target) ** 2).sum() / weight.sum().clamp_min(1e-12)


def gradient_penalty(critic, real, fake, alpha):
    """WGAN-GP's penalty ``mean (||grad D(x_hat)|| - 1)^2`` at ``x_hat = alpha real + (1 -
    alpha) fake`` (alpha (B, 1)); differentiable (for the critic's update)."""
    torch = load_torch()
    x = (alpha * real + (1.0 - alpha) * fake).detach().requires_grad_(True)
    out = critic(x)
    (grad,) = torch.autograd.grad(out.sum(), x, create_graph=True)
    return ((grad.norm(dim=1) - 1.0) ** 2).mean()


# --------------------------------------------------------------------------------------------
# voxels and samples


def centres(r: int) -> np.ndarray:
    """Voxel centres (r^3, 3) of an r-grid over [-1, 1]^3, flat index i r^2 + j r + k."""
    c = -1.0 + (np.arange(r) + 0.5) * (2.0 / r)
    g = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)
    return g.reshape(-1, 3)


def voxelize(sdf, resolutions, progress=None) -> tuple[dict[int, np.ndarray], dict]:
    """Occupancy volumes ``{r: bool (r, r, r)}`` (True inside) of the shape whose signed
    distance (negative inside) ``sdf(points (n, 3)) -> (n,)`` gives, for every ``r`` of
    ``resolutions`` (each twice the one before it, from 16); see the module docstring for the
    coarse-to-fine propagation. Returns the volumes and ``{r: exact queries made}``."""
    progress = CheckOnly(progress)
    wanted = sorted(set(int(r) for r in resolutions) | {16})
    levels = [16]
    while levels[-1] < wanted[-1]:
        levels.append(levels[-1] * 2)
    out, queries = {}, {}
    prev_r, prev_v = None, None
    for r in levels:
        progress.check()
        c = centres(r)
        if prev_r is None:
            values = np.asarray(sdf(c), dtype=np.float64)
            queries[r] = len(c)
        else:
            idx = np.arange(r ** 3)
            i, j, k = idx // (r * r), (idx // r) % r, idx % r
            parent = (i // 2) * prev_r * prev_r + (j // 2) * prev_r + (k // 2)
            dist = np.sqrt(3.0) * 0.5 * (2.0 / r)  # child centre to parent centre
            pv = prev_v[parent]
            bound = np.abs(pv) - dist
            known = bound > 1e-12
            values = np.where(known, np.sign(pv) * bound, np.nan)
            todo = np.flatnonzero(~known)
            if len(todo):
                values[todo] = np.asarray(sdf(c[todo]), dtype=np.float64)
            queries[r] = len(todo)
        if r in wanted:
            out[r] = (values < 0).reshape(r, r, r)
        prev_r, prev_v = r, values
    return out, queries


def band(occ: np.ndarray, voxels: int = BAND_VOXELS) -> np.ndarray:
    """Voxels within ``voxels`` (Chebyshev) of a boundary voxel of ``occ``."""
    from scipy import ndimage

    p = np.pad(occ, 1, mode="edge")
    boundary = np.zeros_like(occ)
    core = p[1:-1, 1:-1, 1:-1]
    for a in range(3):
        for s in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[a] = slice(s, s + occ.shape[a])
            boundary |= p[tuple(sl)] != core
    if not boundary.any():
        return boundary
    return ndimage.binary_dilation(boundary, structure=np.ones((3, 3, 3), bool),
                                   iterations=voxels)


def sample_points(occ: np.ndarray, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(flat voxel indices int32, in-band flags) of the points of one resolution."""
    total = occ.size
    near = band(occ).reshape(-1)
    if total <= count:
        idx = np.arange(total)
    else:
        band_idx = np.flatnonzero(near)
        if len(band_idx) >= count:
            idx = np.sort(rng.choice(band_idx, count, replace=False))
        else:
            others = np.flatnonzero(~near)
            idx = np.sort(np.concatenate([band_idx, rng.choice(others, count - len(band_idx),
                                                               replace=False)]))
    return idx.astype(np.int32), near[idx]


@dataclass
class ShapeVoxels:
    """One shape's training data: the encoder's 64^3 volume and, per resolution, the sampled
    voxel indices, their occupancy and their band flags."""

    volume: np.ndarray  # bool (64, 64, 64)
    points: dict  # r -> (idx int32 (n,), inside bool (n,), band bool (n,))

    def coords(self, r: int) -> np.ndarray:
        idx = self.points[r][0].astype(np.int64)
        i, j, k = idx // (r * r), (idx // r) % r, idx % r
        return (-1.0 + (np.stack([i, j, k], axis=1) + 0.5) * (2.0 / r)).astype(np.float32)


def shape_voxels(sdf, resolutions, seed: int, name: str, progress=None) -> ShapeVoxels:
    res = sorted(set(resolutions) | {ENCODER_RES})
    vols, _ = voxelize(sdf, res, progress)
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode()),
                                                        VOXEL_VERSION]))
    points = {}
    for r in sorted(set(resolutions)):
        idx, near = sample_points(vols[r], POINT_COUNTS[r], rng)
        points[r] = (idx, vols[r].reshape(-1)[idx], near)
    return ShapeVoxels(vols[ENCODER_RES], points)


def _voxel_key(sha: str, resolutions, seed: int, sign: str) -> str:
    return json.dumps({"voxels": VOXEL_VERSION, "mesh_sha256": sha, "seed": seed,
                       "resolutions": sorted(resolutions), "band": BAND_VOXELS,
                       "counts": {str(r): POINT_COUNTS[r] for r in sorted(resolutions)},
                       "sign": sign}, sort_keys=True)


def _read_voxels(path: Path, key: str, resolutions) -> ShapeVoxels | None:
    data = npzcache.read(path, key)
    if data is None:
        return None
    try:
        vol = np.unpackbits(data["volume"])[:ENCODER_RES ** 3].astype(bool)
        points = {}
        for r in resolutions:
            idx = data[f"idx{r}"]
            inside = data[f"inside{r}"].astype(bool)
            near = data[f"band{r}"].astype(bool)
            if idx.dtype != np.int32 or not (len(idx) == len(inside) == len(near)) or \
                    (len(idx) and (idx.min() < 0 or idx.max() >= r ** 3)):
                return None
            points[r] = (idx, inside, near)
        return ShapeVoxels(vol.reshape((ENCODER_RES,) * 3), points)
    except (KeyError, TypeError, ValueError):
        return None  # damaged: made again


def _write_voxels(path: Path, key: str, sv: ShapeVoxels) -> None:
    arrays = {"volume": np.packbits(sv.volume.reshape(-1))}
    for r, (idx, inside, near) in sv.points.items():
        arrays[f"idx{r}"] = idx
        arrays[f"inside{r}"] = inside.astype(np.uint8)
        arrays[f"band{r}"] = near.astype(np.uint8)
    npzcache.write(path, key, **arrays)


def voxel_samples(collection, names, resolutions=(16, 32, 64), seed: int = 0,
                  progress=None) -> dict[str, ShapeVoxels]:
    """IM-NET's training data of ``names`` (see the module docstring), cached in
    ``DIR/voxels/<name>.npz`` and made again when the mesh or the sampling changes."""
    from ...data.collection import SignedDistance, checked_sha256

    progress = ensure(progress)
    resolutions = sorted(set(int(r) for r in resolutions))
    for r in resolutions:
        if r not in POINT_COUNTS:
            raise SDFReconError(f"voxel resolution {r} is not one of "
                                f"{', '.join(map(str, RESOLUTIONS))}.")
    names = list(names)
    out = {}
    for n, name in enumerate(names):
        progress.update("voxelising", n / max(1, len(names)),
                        detail=f"{name} ({n + 1} of {len(names)})")
        record = collection.record(name)
        sha = checked_sha256(collection, name)
        key = _voxel_key(sha, resolutions, seed, record["sign"])
        sv, cache = collection.find_cache(VOXEL_DIR, name,
                                          lambda p, k=key: _read_voxels(p, k, resolutions))
        if sv is None:
            signed = SignedDistance(collection.mesh(name), record["sign"], progress=progress)
            sv = shape_voxels(lambda p, s=signed: s.query(p, progress)[0], resolutions, seed,
                              name, progress)
            _write_voxels(cache, key, sv)
        out[name] = sv
    progress.update("voxelising", 1.0, detail=f"{len(names)} shape(s)")
    return out


# --------------------------------------------------------------------------------------------
# training the auto-encoder




class _Batcher:
    """Seeded draws of a stage's points: the same settings give the same steps."""

    def __init__(self, data: list[ShapeVoxels], r: int, s: IMNetSettings, device):
        torch = load_torch()
        self.r = r
        self.coords = [torch.from_numpy(d.coords(r)) for d in data]
        self.inside = [torch.from_numpy(d.points[r][1].astype(np.float32)) for d in data]
        self.weight = [torch.from_numpy((np.where(d.points[r][2], 1.0, s.void_weight)
                                         * np.where(d.points[r][1], s.inside_weight, 1.0))
                                        .astype(np.float32)) for d in data]
        self.count = s.points_per_shape
        self.device = device

    def rows(self, shapes, rng):
        torch = load_torch()
        xs, ys, ws, owner = [], [], [], []
        for b, i in enumerate(shapes):
            n = len(self.coords[i])
            sel = slice(None) if not self.count or self.count >= n else torch.from_numpy(
                rng.choice(n, self.count, replace=False))
            x = self.coords[i][sel]
            xs.append(x)
            ys.append(self.inside[i][sel])
            ws.append(self.weight[i][sel])
            owner.append(torch.full((len(x),), b, dtype=torch.long))
        d = self.device
        return (torch.cat(xs).to(d), torch.cat(ys).to(d), torch.cat(ws).to(d),
                torch.cat(owner).to(d))


def _volumes(torch, data: list[ShapeVoxels], idx, device):
    v = np.stack([data[i].volume for i in idx]).astype(np.float32)[:, None]
    return torch.from_numpy(v).to(device)


def data_loss(encoder, decoder, data: list[ShapeVoxels], r: int, s: IMNetSettings,
              device="cpu") -> float:
    """The weighted MSE over every point of resolution ``r`` of every shape (no gradients)."""
    torch = load_torch()
    batcher = _Batcher(data, r, s, device)
    batcher.count = 0
    num = den = 0.0
    encoder.eval()
    decoder.eval()
    with torch.inference_mode():
        for i in range(len(data)):
            z = encoder(_volumes(torch, data, [i], device))
            x, y, w, _ = batcher.rows([i], None)
            pred = decoder(torch.cat([z.expand(len(x), -1), x], dim=1)).squeeze(-1)
            num += float((w * (pred - y) ** 2).sum())
            den += float(w.sum())
    return num / max(den, 1e-12)


def train_space(data: list[ShapeVoxels], names: list[str], s: IMNetSettings, progress=None,
                on_epoch=None, init=None, stage_seconds=None) -> Space:
    """Train an IM-AE on ``data`` (one :class:`ShapeVoxels` per name) progressively through
    ``s.stages``. ``on_epoch(stage_r, epoch, train_seconds, encoder, decoder)`` (optional)
    is called after every epoch, its own time not counted in ``train_seconds``; ``init``: a
    :class:`Space` whose networks to start from; ``stage_seconds`` (optional, one per stage):
    a stage also ends after that much training time (for comparisons at equal wall time).
    Returns the space, with the training
    features of every shape as its codes and ``history`` holding per-stage epoch losses, the
    loss of each stage's first step before any update (``stage_start_loss``) and times."""
    torch = load_torch()
    from ...runtime import resolve_device

    s.check()
    progress = ensure(progress)
    if len(data) != len(names) or not data:
        raise SDFReconError("train_space needs one voxel set per shape name, and at least one.")
    stages, epochs = s.stage_list(), s.epoch_list()
    for r in stages:
        if any(r not in d.points for d in data):
            raise SDFReconError(f"the voxel samples lack resolution {r}; make them with "
                                f"resolutions including {r}.")
    device = resolve_device(s.device)
    threads = set_threads(s.threads) if device.type == "cpu" else 0
    torch.manual_seed(s.seed)
    encoder = build_encoder(s.latent_dim, s.encoder_channels)
    decoder = build_decoder(s.latent_dim, s.width, s.num_layers, s.skip, s.min_width)
    if init is not None:
        encoder.load_state_dict(init.encoder.state_dict())
        decoder.load_state_dict(init.decoder.state_dict())
    encoder.to(device)
    decoder.to(device)
    opt = torch.optim.Adam([{"params": encoder.parameters(), "lr": s.encoder_lr},
                            {"params": decoder.parameters(), "lr": s.lr}],
                           betas=(s.beta1, 0.999))
    rng = np.random.default_rng(s.seed)
    batch = min(s.shapes_per_batch, len(data))
    steps_per_epoch = len(data) // batch
    total_steps = steps_per_epoch * sum(epochs)
    loop = Loop(progress, total_steps)
    history = {"stages": stages, "stage_epochs": epochs, "epoch_loss": loop.epoch_loss,
               "stage_start_loss": [], "epoch_seconds": loop.epoch_seconds,
               "threads": threads}
    limits = list(stage_seconds) if stage_seconds is not None else [math.inf] * len(stages)
    if len(limits) != len(stages):
        raise SDFReconError("stage_seconds needs one value per stage.")
    for r, n_epochs, limit in zip(stages, epochs, limits, strict=True):
        batcher = _Batcher(data, r, s, device)
        stage_start = loop.seconds
        for epoch in range(n_epochs):
            if loop.seconds - stage_start >= limit:
                break
            with loop.epoch():
                encoder.train()
                decoder.train()
                order = rng.permutation(len(data))
                for b, idx in enumerate(loop.batches(order, batch, steps_per_epoch)):
                    z = encoder(_volumes(torch, data, idx, device))
                    x, y, w, owner = batcher.rows(idx, rng)
                    pred = decoder(torch.cat([z[owner], x], dim=1)).squeeze(-1)
                    loss = weighted_mse(pred, y, w)
                    if epoch == 0 and b == 0:
                        history["stage_start_loss"].append(float(loss.detach()))
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    loop.stepped(float(loss.detach()),
                                 detail=f"{r}^3 stage, epoch {epoch + 1} of {n_epochs}")
            if on_epoch is not None:
                on_epoch(r, epoch, loop.seconds, encoder, decoder)
    history["seconds"] = loop.seconds
    history["shapes"] = len(data)
    history["device"] = str(device)
    encoder.eval()
    decoder.eval()
    codes = encode(encoder, [d.volume for d in data], device, progress)
    return Space(encoder, decoder, codes, names, s, history, device)


def encode(encoder, volumes, device, progress=None, batch: int = 8) -> np.ndarray:
    torch = load_torch()
    progress = CheckOnly(progress)
    out = []
    encoder.eval()
    with torch.inference_mode():
        for start in range(0, len(volumes), batch):
            progress.check()
            v = np.stack([np.asarray(x, dtype=np.float32) for x in
                          volumes[start:start + batch]])[:, None]
            out.append(encoder(torch.from_numpy(v).to(device)).float().cpu().numpy())
    return np.concatenate(out).astype(np.float32)


# --------------------------------------------------------------------------------------------
# the space


class Space(LatentCodes):
    """A trained IM-AE (and, after :func:`train_gan`, its IM-GAN generator)."""

    kind = KIND
    code_noun = "feature"
    #: how :func:`.spaces.mesh_of` extracts this space's fields: the occupancy says only
    #: inside or outside (no distance that would let a coarse block be skipped), so blocks are
    #: refined where their corners change sign, from a coarse lattice of 64 blocks across: the
    #: decoder holds no detail finer than its 64^3 training voxels, so every piece it has
    #: crosses that lattice (the default "near zero" test would refine every block)
    extraction = {"coarse_cells": ENCODER_RES, "margin": 0.0}

    def __init__(self, encoder, decoder, codes, names, settings: IMNetSettings, history=None,
                 device=None, generator=None, gan_settings: GANSettings | None = None,
                 gan_history=None):
        self.encoder = encoder.eval()
        self.decoder = decoder.eval()
        self.codes = np.ascontiguousarray(codes, dtype=np.float32)
        self.names = list(names)
        self.settings = settings
        self.history = history or {}
        self.device = device or next(decoder.parameters()).device
        self.generator = generator.eval() if generator is not None else None
        self.gan_settings = gan_settings
        self.gan_history = gan_history or {}

    @property
    def can_generate(self) -> bool:
        return self.generator is not None

    def occupancy(self, code, points, batch: int = 1 << 14, progress=None) -> np.ndarray:
        """The decoder's occupancy (float32 (n,), about 1 inside, 0 outside) at ``points``."""
        torch = load_torch()
        z = torch.from_numpy(self._code(code)).to(self.device)
        q = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        out = np.empty(len(q), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, len(q), batch):
                if progress is not None:
                    progress.check()
                xb = torch.from_numpy(q[start:start + batch]).to(self.device)
                rows = torch.cat([z.expand(len(xb), -1), xb], dim=1)
                out[start:start + len(xb)] = self.decoder(rows).squeeze(-1).float().cpu().numpy()
        return out

    def field(self, code, batch: int = 1 << 14, progress: Progress | None = None):
        """An extraction field (unit-sphere frame): ``(0.5 - occupancy) * TRANSITION``,
        negative inside; a cancel is honoured between batches."""
        z = self._code(code)

        def f(q):
            occ = self.occupancy(z, np.asarray(q, dtype=np.float64), batch, progress)
            return ((0.5 - occ) * TRANSITION).astype(np.float32), None

        return f

    def evaluate(self, code, points) -> np.ndarray:
        return self.field(code)(points)[0]

    def encode_volume(self, volume) -> np.ndarray:
        v = np.asarray(volume)
        if v.shape != (ENCODER_RES,) * 3:
            raise SDFReconError(f"the encoder takes a {ENCODER_RES}^3 volume; got {v.shape}.")
        return encode(self.encoder, [v], self.device)[0]

    def generate(self, count: int, seed: int = 0) -> np.ndarray:
        """``count`` new features (count, latent_dim) from the IM-GAN generator; the same seed
        gives the same features."""
        if self.generator is None:
            raise SDFReconError("this space has no IM-GAN generator; train one with 'python -m "
                                "blender_sdf_recon space train-gan SPACE --out GAN'.")
        count = int(count)
        if not 1 <= count <= 100_000:
            raise SDFReconError(f"count is {count}; give 1 to 100000 shapes.")
        torch = load_torch()
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A6A]))
        noise = rng.standard_normal((count, self.gan_settings.noise_dim)).astype(np.float32)
        with torch.inference_mode():
            out = self.generator(torch.from_numpy(noise).to(self.device))
        return out.float().cpu().numpy().astype(np.float32)

    # -- files -------------------------------------------------------------------------------

    def save(self, path) -> Path:
        p = Path(path)
        if not p.suffix:
            p = p.with_suffix(".safetensors")
        state = {}
        for prefix, net in (("encoder.", self.encoder), ("decoder.", self.decoder),
                            ("generator.", self.generator)):
            if net is not None:
                state.update({prefix + k: v.detach().cpu().contiguous()
                              for k, v in net.state_dict().items()})
        state["codes"] = self.codes
        keep = ("epoch_loss", "stage_start_loss", "stages", "stage_epochs", "seconds",
                "shapes", "device", "threads", "epoch_seconds")
        meta = header(KIND, self.settings, self.names, self.history, keep)
        if self.generator is not None:
            meta["gan_settings"] = json.dumps(asdict(self.gan_settings), sort_keys=True)
            meta["gan_history"] = json.dumps(self.gan_history, default=float)
        return modelfile.write(p, meta, state)

    @classmethod
    def load(cls, path, device: str = "cpu") -> Space:
        """Read a file :meth:`save` wrote; every setting is checked like user input and every
        tensor against the networks the settings describe before any is used."""
        torch = load_torch()
        from ...runtime import resolve_device

        p = Path(path)
        meta, state = modelfile.read(p)
        s, names, history, gs, gan_history = _read_meta(p, meta)
        s.device = device
        codes = state.pop("codes", None)
        if codes is None or codes.dtype != np.float32 or codes.shape != (len(names),
                                                                         s.latent_dim):
            what = "none" if codes is None else f"{codes.dtype} {tuple(codes.shape)}"
            raise ModelFileError(f"{p.name}: its features ({what}) are not the float32 "
                                 f"{len(names)} shapes x {s.latent_dim} numbers it describes.")
        if not np.isfinite(codes).all():
            raise ModelFileError(f"{p.name}: its features hold NaN or infinite values.")
        nets = {"encoder.": build_encoder(s.latent_dim, s.encoder_channels),
                "decoder.": build_decoder(s.latent_dim, s.width, s.num_layers, s.skip,
                                          s.min_width)}
        if gs is not None:
            nets["generator."] = build_generator(gs.noise_dim, gs.width, s.latent_dim)
        expected = {prefix + k: tuple(v.shape) for prefix, net in nets.items()
                    for k, v in net.state_dict().items()}
        given = {k: tuple(v.shape) for k, v in state.items()}
        if expected != given:
            wrong = sorted(set(expected) ^ set(given)) or sorted(
                k for k in expected if expected[k] != given[k])
            raise ModelFileError(f"{p.name}: the weights do not match the networks described "
                                 f"in the file ({', '.join(wrong)[:120]}).")
        for prefix, net in nets.items():
            own = {}
            for k, v in state.items():
                if k.startswith(prefix):
                    if v.dtype != np.float32 or not np.isfinite(v).all():
                        raise ModelFileError(f"{p.name}: weight {k} is not finite float32.")
                    own[k[len(prefix):]] = torch.from_numpy(np.array(v))
            net.load_state_dict(own, strict=True)
        dev = resolve_device(device)
        for net in nets.values():
            net.to(dev).eval()
        return cls(nets["encoder."], nets["decoder."], codes, names, s, history, dev,
                   nets.get("generator."), gs, gan_history)


def _read_meta(p: Path, meta):
    def generator(meta, s, names):
        if "gan_settings" not in meta:
            return None, {}
        gs = settings_from(GANSettings, meta["gan_settings"])
        n = gs.noise_dim * gs.width + gs.width * gs.width + gs.width * s.latent_dim
        if n > MAX_PARAMETERS:
            raise ResourceError(f"its generator has {n:,} weights, more than "
                                f"{MAX_PARAMETERS:,}")
        gan_history = json.loads(meta.get("gan_history", "{}"))
        return gs, gan_history if isinstance(gan_history, dict) else {}

    s, names, history, (gs, gan_history) = read_header(
        p, meta, KIND, IMNetSettings, max_code_values=1 << 28, extra=generator)
    return s, names, history, gs, gan_history


# --------------------------------------------------------------------------------------------
# IM-GAN


def train_gan(space: Space, gs: GANSettings, progress=None) -> Space:
    """Train IM-GAN's latent WGAN-GP on the space's training features; stores the generator in
    ``space`` (returned) with ``gan_history`` (critic and generator losses, seconds)."""
    torch = load_torch()
    from ...runtime import resolve_device

    gs.check()
    progress = ensure(progress)
    device = resolve_device(gs.device)
    if device.type == "cpu":
        set_threads(gs.threads)
    torch.manual_seed(gs.seed)
    real_all = torch.from_numpy(space.codes).to(device)
    gen = build_generator(gs.noise_dim, gs.width, space.latent_dim).to(device)
    critic = build_critic(space.latent_dim, gs.width).to(device)
    betas = (gs.beta1, gs.beta2)
    opt_g = torch.optim.Adam(gen.parameters(), lr=gs.lr, betas=betas, eps=gs.eps)
    opt_d = torch.optim.Adam(critic.parameters(), lr=gs.lr, betas=betas, eps=gs.eps)
    gen_cpu = torch.Generator().manual_seed(gs.seed)
    n = len(real_all)
    history = {"critic_loss": [], "generator_loss": [], "wasserstein": []}
    t0 = time.perf_counter()
    w_est = g_loss = math.nan
    # the bar and the history every 50 generator updates (and at the last)
    loop = Loop(progress, gs.iterations, every=50)
    for it in range(gs.iterations):
        for _ in range(gs.critic_steps):
            loop.check()
            idx = torch.randint(0, n, (gs.batch,), generator=gen_cpu).to(device)
            real = real_all[idx]
            noise = torch.randn(gs.batch, gs.noise_dim, generator=gen_cpu).to(device)
            with torch.no_grad():
                fake = gen(noise)
            alpha = torch.rand(gs.batch, 1, generator=gen_cpu).to(device)
            d_real, d_fake = critic(real).mean(), critic(fake).mean()
            loss_d = d_fake - d_real + gs.gp_weight * gradient_penalty(critic, real, fake,
                                                                       alpha)
            opt_d.zero_grad(set_to_none=True)
            loss_d.backward()
            opt_d.step()
            w_est = float((d_real - d_fake).detach())
        noise = torch.randn(gs.batch, gs.noise_dim, generator=gen_cpu).to(device)
        for p_ in critic.parameters():
            p_.requires_grad_(False)
        loss_g = -critic(gen(noise)).mean()
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        opt_g.step()
        for p_ in critic.parameters():
            p_.requires_grad_(True)
        g_loss = float(loss_g.detach())
        if loop.stepped(g_loss, detail=f"iteration {it + 1} of {gs.iterations}",
                        shown=w_est) is not None:
            history["critic_loss"].append(float(loss_d.detach()))
            history["generator_loss"].append(g_loss)
            history["wasserstein"].append(w_est)
    history["seconds"] = time.perf_counter() - t0
    history["iterations"] = gs.iterations
    space.generator = gen.eval()
    space.gan_settings = gs
    space.gan_history = history
    return space


def gaussian_features(codes: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """The baseline generator: features drawn from a Gaussian fitted to ``codes`` (mean and
    full covariance), clipped to the encoder's (0, 1)."""
    c = np.asarray(codes, dtype=np.float64)
    rng = np.random.default_rng(seed)
    mean = c.mean(axis=0)
    cov = np.cov(c, rowvar=False) if len(c) > 1 else np.zeros((c.shape[1],) * 2)
    out = rng.multivariate_normal(mean, np.atleast_2d(cov), size=int(count),
                                  method="eigh")
    return np.clip(out, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# fitting a cloud: encode its voxels, then refine the feature


def cloud_volume(points, normals=None, progress=None) -> np.ndarray:
    """A 64^3 occupancy volume of a cloud in the unit-sphere frame: with normals, the inside
    of the spectral Poisson indicator; without, the voxels within 1.5 median 8th-neighbour
    distances (at least 1.5 voxels) of a point, filled and eroded back by that much (complete
    clouds; a partial one fills little and the refinement does the rest)."""
    from scipy import ndimage

    pts = np.asarray(points, dtype=np.float64)
    r = ENCODER_RES
    if normals is not None:
        from ...fields.poisson import point_areas, sample_trilinear, solve_numpy, splat
        from ...meshing.grid import Grid

        h = 2.0 / r
        grid = Grid((-1.0 - 0.5 * h,) * 3, h, (r + 2,) * 3)
        shape = (r + 2 + 8,) * 3
        areas = point_areas(pts, progress=progress)
        v = splat(pts, np.asarray(normals, dtype=np.float64) * areas[:, None], grid, shape)
        chi = solve_numpy(v, h, 1.0)[: r + 2, : r + 2, : r + 2]
        iso = float(sample_trilinear(chi, grid, pts).mean())
        inside = sample_trilinear(chi, grid, centres(r)) < iso  # chi - iso < 0 inside
        return inside.reshape(r, r, r)
    from scipy.spatial import cKDTree

    h = 2.0 / r
    tree = cKDTree(pts)
    k = min(8, len(pts) - 1)
    spacing = float(np.median(tree.query(pts, k=k + 1)[0][:, k])) if k > 0 else h
    # a shell thick enough to close the gaps between neighbouring points (the median distance
    # to the 8th neighbour), filled, then eroded by as much back to the surface
    radius = max(1.5 * h, 1.5 * spacing)
    near = np.isfinite(tree.query(centres(r), distance_upper_bound=radius)[0])
    shell = near.reshape(r, r, r)
    filled = ndimage.binary_fill_holes(shell)
    steps = int(round(radius / h))
    return ndimage.binary_erosion(filled, iterations=steps) if steps else filled


def fit(space: Space, points, normals=None, iterations: int = 200, progress=None, seed: int = 0,
        lr: float = 1e-2, batch: int = 2048, offset: float = TRANSITION):
    """Prior fitting for an IM-AE space: encode the cloud's 64^3 voxels (:func:`cloud_volume`),
    then (``iterations`` > 0) refine the feature by Adam so that the decoder is 0.5 at the
    points and, with normals, 1 at ``p - offset n`` and 0 at ``p + offset n``; the feature is
    kept in (0, 1) through a logit. Returns ``(feature, info)``; ``info["residual"]`` is the
    mean first-order distance ``|f - 0.5| / |grad f|`` from the points to the surface."""
    torch = load_torch()
    progress = ensure(progress)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
        raise SDFReconError(f"fitting needs finite points (n, 3) with n > 0; got {pts.shape}.")
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape or not np.isfinite(nrm).all():
            raise SDFReconError("the normals must be finite and match the points' shape.")
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = nrm / np.maximum(length, 1e-12)
    t0 = time.perf_counter()
    progress.update("fitting", 0.0, detail="encoding the cloud's voxels")
    volume = cloud_volume(pts, nrm, progress)
    z0 = space.encode_volume(volume)
    iterations = int(iterations)
    dev, decoder = space.device, space.decoder
    rng = np.random.default_rng(seed)
    loss_value = math.nan
    if iterations > 0:
        flags = [p.requires_grad for p in decoder.parameters()]
        for p in decoder.parameters():
            p.requires_grad_(False)
        try:
            z0c = np.clip(z0, 1e-4, 1 - 1e-4)
            u = torch.tensor(np.log(z0c / (1 - z0c)), device=dev, requires_grad=True)
            opt = torch.optim.Adam([u], lr=lr)
            p_t = torch.from_numpy(pts.astype(np.float32)).to(dev)
            n_t = None if nrm is None else torch.from_numpy(nrm.astype(np.float32)).to(dev)
            m = min(batch, len(pts))
            loop = Loop(progress, iterations, phase="fitting", every=10)
            for it in range(iterations):
                loop.check()
                sel = torch.from_numpy(rng.integers(0, len(pts), m)).to(dev)
                x = p_t[sel]
                target = torch.full((m,), 0.5, device=dev)
                if n_t is not None:
                    x = torch.cat([x, x - offset * n_t[sel], x + offset * n_t[sel]])
                    target = torch.cat([target, torch.ones(m, device=dev),
                                        torch.zeros(m, device=dev)])
                z = torch.sigmoid(u)
                pred = decoder(torch.cat([z.expand(len(x), -1), x], dim=1)).squeeze(-1)
                loss = ((pred - target) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                loss_value = float(loss.detach())
                loop.stepped(loss_value, detail=f"iteration {it + 1} of {iterations}",
                             shown=loss_value)
        finally:
            for p, flag in zip(decoder.parameters(), flags, strict=True):
                p.requires_grad_(flag)
        code = torch.sigmoid(u).detach().cpu().numpy().astype(np.float32)
    else:
        code = z0
    residual = distance_residual(space, code, pts)
    nearest, distance = space.nearest(code)
    info = {"residual": float(residual.mean()), "residual_median": float(np.median(residual)),
            "loss": loss_value, "iterations": iterations, "seconds": time.perf_counter() - t0,
            "nearest": nearest, "nearest_distance": distance, "normals": nrm is not None,
            "points": len(pts), "encoded_inside_voxels": int(volume.sum())}
    return code, info


def distance_residual(space: Space, code, points, batch: int = 8192) -> np.ndarray:
    """``|f - 0.5| / |grad f|`` at ``points``: first-order distance to the 0.5 level, capped at
    1 (the unit sphere's radius: where the occupancy is flat, far from any surface, the
    estimate is unbounded)."""
    torch = load_torch()
    z = torch.from_numpy(space._code(code)).to(space.device)
    pts = np.asarray(points, dtype=np.float32)
    out = np.empty(len(pts))
    for start in range(0, len(pts), batch):
        x = torch.from_numpy(pts[start:start + batch]).to(space.device).requires_grad_(True)
        f = space.decoder(torch.cat([z.expand(len(x), -1), x], dim=1)).squeeze(-1)
        (g,) = torch.autograd.grad(f.sum(), x)
        d = ((f.detach() - 0.5).abs() / g.norm(dim=1).clamp_min(1e-6)).clamp_max(1.0)
        out[start:start + len(x)] = d.cpu().numpy()
    return out
