"""Occupancy Networks (Mescheder et al. 2019, "Occupancy Networks: Learning 3D Reconstruction in
Function Space") for point clouds: a PointNet encoder of the input cloud and an occupancy
decoder with conditional batch normalisation, trained end to end with binary cross entropy.
No bpy.

Frames and units
    Every coordinate is in the collection's *unit-sphere frame* (shapes inside radius 0.97,
    see :mod:`.collection`). Noise is given in the documents' convention (a fraction of the
    unit box their shapes fill) and turned into this frame by :func:`.collection.noise_sigma`.

Training data (:func:`occupancy_samples`)
    ONet's ``points.npz``: ``box_points`` points drawn uniformly in a padded box, each labelled
    inside or outside. Here the box is the cube ``[-BOX, BOX]^3`` (:data:`BOX` = 1.05), the
    cube the shape-space extraction grid covers (:func:`.spaces.unit_grid`, padding 0.05), so
    the decoder is trained wherever it is later asked; ONet's box is the shape's unit bounding
    cube padded by 10 %, which for shapes normalised into the unit sphere is about this cube.
    Positions are stored as float16, as ONet stores them, and labelled after rounding. The
    labels come from the exact signed distance (:class:`.collection.SignedDistance`), asked
    only where needed: the distance at a coarse lattice's node ``c`` decides every point ``p``
    with ``|p - c| < |sdf(c)|`` (the distance is 1-Lipschitz), so exact queries are made at
    the lattices' nodes and at the points near the surface (:func:`label_points`). Cached per
    shape in ``DIR/onet/<name>.npz``, keyed by the mesh's SHA-256 and the sampling settings; a
    damaged cache is made again.

Each step (:func:`train_space`)
    ``batch_shapes`` shapes; for each an input cloud of ``input_points`` points drawn by area
    on its mesh with Gaussian noise ``noise``, as :func:`.collection.input_cloud` draws the
    clouds the space is tested with (:class:`SurfaceSampler`; a fresh cloud every epoch, as
    ONet subsamples a new one from its 100,000 surface points at every load),
    and ``points_per_shape`` random points of its labelled ones. The loss is the binary cross
    entropy of the decoder's logits, averaged over the points (ONet sums over a shape's points
    and averages over shapes: the same gradient direction, ``points_per_shape`` times smaller,
    which Adam's step normalises away). Adam, one learning rate, as ONet.

The encoder (ONet's ``ResnetPointnet``)
    Positions only (normals are never used). ``fc_pos`` 3 -> 2h, then five fully connected
    ResNet blocks 2h -> h; after each of the first four, the max over the points is
    concatenated back to every point (h + h = 2h); after the fifth, the max over the points,
    ReLU, and a linear layer to ``latent_dim`` numbers, the code ``c``. Max-pooling makes it
    invariant to the order of the points.

The decoder (ONet's ``DecoderCBatchNorm``)
    A point (3) -> linear to ``hidden_dim``, ``num_blocks`` conditional ResNet blocks
    (CBN, ReLU, linear, CBN, ReLU, linear, plus the input), then CBN, ReLU and a linear layer to
    one logit; occupancy probability ``sigmoid(logit)``. Conditional batch normalisation
    (:func:`build_cbn`): batch normalisation without its own affine part, then ``gamma(c) * x +
    beta(c)`` with ``gamma`` and ``beta`` linear in the code, starting at 1 and 0 (ONet's
    initialisation; every block's last layer starts at zero, so a fresh block is the identity).

Batch normalisation at inference
    Trained like ONet (statistics of each batch, running averages kept). Evaluated in eval
    mode, with the running averages, so that a point's value does not depend on the other
    points it is evaluated with (the adaptive extraction asks in batches of every size). After
    training the running averages are replaced by the exact averages over one pass of
    training batches (:func:`recalibrate`): ONet's exponential average (momentum 0.1) follows
    the last few batches, which on a short run with a high rate swing from step to step (on a
    short fast-preset run on 64 sofas, recalibrating raised the unseen sofas' volume IoU by
    far: docs/benchmarks.md, *Measurements quoted in the code*).

Extraction field
    ``(threshold - sigmoid(logit)) * TRANSITION`` (IM-NET's :data:`.imnet.TRANSITION`),
    negative inside. ONet meshes its point-cloud model at probability 0.2 (the ``threshold``
    setting, the reference preset's); 0.5 is the default: the fast sofa space's unseen sofas
    reached a higher volume IoU at 0.5 than at 0.2 (bench/space_checks.py; docs/benchmarks.md,
    the `compare` section, "Reading the table against the document's Table 1").

Model files
    :meth:`Space.save` writes encoder, decoder (with the batch-norm statistics) and the codes
    of the training shapes (each encoded from one seeded cloud, for ``nearest``) with ``kind:
    "onet"`` through :mod:`.modelfile`; :meth:`Space.load` checks every setting like user input
    and every tensor's shape, type and values against the networks the settings describe.
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ModelFileError, SDFReconError
from ...io import modelfile, npzcache
from ...io.spacefile import (
    LatentCodes,
    check_fields,
    check_size,
    defaults,
    header,
    make_preset,
    read_header,
)
from ...progress import CheckOnly, Progress, ensure
from ...runtime import load_torch, set_threads
from ...runtime.training import Loop
from ...spec import device_spec, seed_spec, spec, threads_spec
from ..imnet.model import TRANSITION

KIND = "onet"
LABEL = "ONet"
#: half the side of the cube the labelled points fill (the extraction grid's, see the module
#: docstring)
BOX = 1.05
SAMPLE_DIR = "onet"
SAMPLE_VERSION = 1
#: lattices whose nodes' distances decide the labels of the points far from the surface
LABEL_LATTICES = (16, 32)
#: numbers the encoder and decoder together may hold
MAX_PARAMETERS = 200_000_000
#: seed stream of the clouds the training codes are encoded from (for ``nearest``)
CODE_CLOUD_SEED = 0xC0DE

PRESETS = [
    ("fast", "Fast", "Narrow encoder and decoder: minutes on a CPU for a few dozen shapes"),
    ("reference", "Reference", "ONet's published point-cloud networks and recipe (a GPU job)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]


@dataclass
class ONetSettings:
    """Everything that decides a trained ONet space (coordinates in the unit-sphere frame)."""

    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset")
    latent_dim: int = spec(128, "Numbers in a shape's code (the encoder's output; ONet: 512)",
                           min=1, max=4096, label="Code Size", advanced=True)
    encoder_dim: int = spec(32, "Width h of the PointNet encoder (its blocks map 2h to h; "
                            "ONet: 512)", min=4, max=4096, label="Encoder Width",
                            advanced=True)
    hidden_dim: int = spec(128, "Width of the decoder's layers (ONet: 256)", min=4, max=4096,
                           label="Width", advanced=True)
    num_blocks: int = spec(5, "Conditional ResNet blocks of the decoder (ONet: 5)", min=1,
                           max=32, label="Blocks", advanced=True)
    input_points: int = spec(3000, "Points of an input cloud: each training cloud has this "
                             "many, and a larger cloud to fit is subsampled to it (ONet: 300)",
                             min=16, max=1 << 20, label="Input Points", advanced=True)
    noise: float = spec(0.005, "Standard deviation of the Gaussian noise added to training "
                        "clouds, in the documents' convention (a fraction of the unit box "
                        "the shapes fill; twice this in the unit-sphere frame)", min=0.0,
                        max=0.5, label="Noise", advanced=True)
    box_points: int = spec(100_000, "Points drawn uniformly in the padded cube of each shape "
                           "and labelled inside or outside once (cached)", min=16,
                           max=10_000_000, label="Labelled Points", advanced=True)
    points_per_shape: int = spec(1024, "Of a shape's labelled points, this many random ones "
                                 "per step", min=1, max=10_000_000, label="Points per Shape",
                                 advanced=True)
    batch_shapes: int = spec(8, "Shapes in one optimisation step", min=1, max=100000,
                             label="Shapes per Step", advanced=True)
    epochs: int = spec(60, "Passes over the collection", min=1, max=1_000_000,
                       label="Epochs", advanced=True)
    lr: float = spec(5e-4, "Adam learning rate (ONet: 1e-4)", min=1e-7, max=1.0,
                     label="Learning Rate", advanced=True)
    threshold: float = spec(0.5, "Occupancy probability of the surface (ONet meshes its "
                            "point-cloud model at 0.2)", min=0.01, max=0.99,
                            label="Threshold", advanced=True)
    seed: int = seed_spec("Random seed: the same collection and seed give the same space on the "
                          "CPU")
    device: str = device_spec()
    threads: int = threads_spec()

    def check(self) -> ONetSettings:
        check_fields(self)
        if self.points_per_shape > self.box_points:
            raise SDFReconError(f"setting 'points_per_shape' is {self.points_per_shape}, more "
                                f"than the {self.box_points} labelled points of a shape "
                                "(box_points).")
        check_size(parameters(self), MAX_PARAMETERS, "ONet", "Use fewer or narrower layers.")
        return self


_FAST = defaults(ONetSettings)

ONET_PRESETS: dict[str, dict] = {
    # the field defaults, for 64 shapes in minutes on one CPU thread: narrower networks than
    # ONet's, 8 shapes per step, 1024 points per shape, a five times higher rate. On the 64
    # training sofas of out/bench/space/sofa, at equal training time, this gave the unseen
    # sofas the highest volume IoU of the variants tried (a wider encoder with more points and
    # a lower rate: fewer epochs in the time; a higher rate; docs/benchmarks.md,
    # *Measurements quoted in the code*)
    "fast": _FAST,
    # ONet's point-cloud completion recipe (autonomousvision/occupancy_networks):
    # configs/pointcloud/onet.yaml: encoder pointnet_resnet with hidden_dim 512, c_dim 512,
    #   decoder cbatchnorm, points_subsample 2048, batch_size 64, pointcloud_noise 0.005,
    #   test threshold 0.2 (pointcloud_n 300; we keep 3000 input points, the SAP comparison's)
    # im2mesh/onet/models/decoder.py: DecoderCBatchNorm's hidden_size 256 and its 5 blocks
    # train.py: Adam, lr 1e-4; scripts/sample_mesh.py: 100,000 uniform points per shape
    # (the number of epochs is not fixed there: ONet trains until validation IoU stops rising)
    "reference": {
        "latent_dim": 512, "encoder_dim": 512, "hidden_dim": 256, "num_blocks": 5,
        "input_points": 3000, "noise": 0.005, "box_points": 100_000, "points_per_shape": 2048,
        "batch_shapes": 64, "epochs": 3000, "lr": 1e-4, "threshold": 0.2,
    },
}


def onet_preset(name: str, **overrides) -> ONetSettings:
    """Checked :class:`ONetSettings` of preset ``name``, then ``overrides``."""
    return make_preset(ONetSettings, ONET_PRESETS, "ONet", name, **overrides)


def parameters(s: ONetSettings) -> int:
    """Weights of the encoder and decoder ``s`` describes (batch-norm statistics not counted)."""
    h, c, d = s.encoder_dim, s.latent_dim, s.hidden_dim
    block = 2 * h * h + h + h * h + h + 2 * h * h  # fc_0, fc_1, shortcut
    encoder = 3 * 2 * h + 2 * h + 5 * block + h * c + c
    cbn = 2 * (c * d + d)
    decoder = 3 * d + d + s.num_blocks * (2 * cbn + 2 * (d * d + d)) + cbn + d + 1
    return encoder + decoder


# --------------------------------------------------------------------------------------------
# the networks






_CLASSES = None


def _classes():
    """The network classes (made on first use: ``torch`` is imported only then)."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    torch = load_torch()
    nn = torch.nn

    class ResnetBlockFC(nn.Module):
        """ONet's fully connected ResNet block: ``shortcut(x) + fc_1(relu(fc_0(relu(x))))``;
        ``fc_1`` starts at zero."""

        def __init__(self, size_in: int, size_out: int):
            super().__init__()
            size_h = min(size_in, size_out)
            self.fc_0 = nn.Linear(size_in, size_h)
            self.fc_1 = nn.Linear(size_h, size_out)
            self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out,
                                                                       bias=False)
            nn.init.zeros_(self.fc_1.weight)

        def forward(self, x):
            dx = self.fc_1(torch.relu(self.fc_0(torch.relu(x))))
            return (x if self.shortcut is None else self.shortcut(x)) + dx

    class ResnetPointNet(nn.Module):
        """(B, T, 3) points -> (B, latent_dim) codes, invariant to the order of the T points."""

        def __init__(self, latent_dim: int, hidden: int):
            super().__init__()
            self.fc_pos = nn.Linear(3, 2 * hidden)
            self.blocks = nn.ModuleList(ResnetBlockFC(2 * hidden, hidden) for _ in range(5))
            self.fc_c = nn.Linear(hidden, latent_dim)

        def forward(self, p):
            net = self.fc_pos(p)
            for block in self.blocks[:-1]:
                net = block(net)
                pooled = net.max(dim=1, keepdim=True)[0].expand_as(net)
                net = torch.cat([net, pooled], dim=2)
            net = self.blocks[-1](net).max(dim=1)[0]
            return self.fc_c(torch.relu(net))

    class CBatchNorm(nn.Module):
        """Conditional batch normalisation of (B, T, F) features by (B, C) codes: batch
        normalisation over all B x T rows without an affine part, then ``gamma(c) x +
        beta(c)`` per shape."""

        def __init__(self, code_dim: int, features: int):
            super().__init__()
            self.gamma = nn.Linear(code_dim, features)
            self.beta = nn.Linear(code_dim, features)
            self.bn = nn.BatchNorm1d(features, affine=False)
            nn.init.zeros_(self.gamma.weight)
            nn.init.zeros_(self.beta.weight)
            nn.init.ones_(self.gamma.bias)
            nn.init.zeros_(self.beta.bias)

        def forward(self, x, c):
            b, t, f = x.shape
            net = self.bn(x.reshape(b * t, f)).reshape(b, t, f)
            return self.gamma(c)[:, None, :] * net + self.beta(c)[:, None, :]

    class CResnetBlock(nn.Module):
        """ONet's conditional ResNet block: ``x + fc_1(relu(cbn_1(fc_0(relu(cbn_0(x))))))``."""

        def __init__(self, code_dim: int, size: int):
            super().__init__()
            self.bn_0 = CBatchNorm(code_dim, size)
            self.bn_1 = CBatchNorm(code_dim, size)
            self.fc_0 = nn.Linear(size, size)
            self.fc_1 = nn.Linear(size, size)
            nn.init.zeros_(self.fc_1.weight)

        def forward(self, x, c):
            net = self.fc_0(torch.relu(self.bn_0(x, c)))
            return x + self.fc_1(torch.relu(self.bn_1(net, c)))

    class DecoderCBatchNorm(nn.Module):
        """(B, T, 3) points and (B, latent_dim) codes -> (B, T) occupancy logits."""

        def __init__(self, latent_dim: int, hidden: int, num_blocks: int):
            super().__init__()
            self.fc_p = nn.Linear(3, hidden)
            self.blocks = nn.ModuleList(CResnetBlock(latent_dim, hidden)
                                        for _ in range(num_blocks))
            self.bn = CBatchNorm(latent_dim, hidden)
            self.fc_out = nn.Linear(hidden, 1)

        def forward(self, p, c):
            net = self.fc_p(p)
            for block in self.blocks:
                net = block(net, c)
            return self.fc_out(torch.relu(self.bn(net, c))).squeeze(-1)

    _CLASSES = {"ResnetBlockFC": ResnetBlockFC, "ResnetPointNet": ResnetPointNet,
                "CBatchNorm": CBatchNorm, "CResnetBlock": CResnetBlock,
                "DecoderCBatchNorm": DecoderCBatchNorm}
    return _CLASSES


def build_encoder(latent_dim: int, hidden: int):
    """ONet's ResNet-PointNet: (B, T, 3) -> (B, latent_dim)."""
    return _classes()["ResnetPointNet"](latent_dim, hidden)


def build_decoder(latent_dim: int, hidden: int, num_blocks: int = 5):
    """ONet's DecoderCBatchNorm: ((B, T, 3), (B, latent_dim)) -> (B, T) logits."""
    return _classes()["DecoderCBatchNorm"](latent_dim, hidden, num_blocks)


def build_cbn(code_dim: int, features: int):
    """One conditional batch normalisation layer: ((B, T, features), (B, code_dim)) -> same."""
    return _classes()["CBatchNorm"](code_dim, features)


def networks(s: ONetSettings):
    return build_encoder(s.latent_dim, s.encoder_dim), build_decoder(s.latent_dim,
                                                                     s.hidden_dim, s.num_blocks)


# --------------------------------------------------------------------------------------------
# labelled points


def label_points(sdf, points, lattices=LABEL_LATTICES, half: float = BOX) -> tuple[np.ndarray,
                                                                                     int]:
    """Inside flags (bool (n,)) of ``points`` in the cube ``[-half, half]^3`` for the shape
    whose signed distance (negative inside) ``sdf(points (m, 3)) -> (m,)`` gives, the same as
    ``sdf(points) < 0`` (see the module docstring). Returns the flags and the number of exact
    queries made."""
    pts = np.asarray(points, dtype=np.float64)
    inside = np.zeros(len(pts), dtype=bool)
    todo = np.arange(len(pts))
    queries = 0
    for r in lattices:
        if not len(todo):
            break
        h = 2.0 * half / r
        cell = np.clip(np.floor((pts[todo] + half) / h).astype(np.int64), 0, r - 1)
        flat = (cell[:, 0] * r + cell[:, 1]) * r + cell[:, 2]
        cells, owner = np.unique(flat, return_inverse=True)
        ijk = np.stack([cells // (r * r), (cells // r) % r, cells % r], axis=1)
        centres = -half + (ijk + 0.5) * h
        values = np.asarray(sdf(centres), dtype=np.float64)
        queries += len(cells)
        gap = np.linalg.norm(pts[todo] - centres[owner], axis=1)
        decided = np.abs(values[owner]) > gap + 1e-9
        inside[todo[decided]] = values[owner[decided]] < 0
        todo = todo[~decided]
    if len(todo):
        inside[todo] = np.asarray(sdf(pts[todo])) < 0
        queries += len(todo)
    return inside, queries


def box_samples(sdf, count: int, seed: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points (float16 (count, 3)) uniform in the padded cube and their inside flags,
    labelled at their float16 positions; the same seed and name give the same points."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode()),
                                                        SAMPLE_VERSION]))
    points = rng.uniform(-BOX, BOX, (int(count), 3)).astype(np.float16)
    inside, _ = label_points(sdf, points.astype(np.float64))
    return points, inside


def _sample_key(sha: str, count: int, seed: int, sign: str) -> str:
    return json.dumps({"onet_samples": SAMPLE_VERSION, "mesh_sha256": sha, "count": count,
                       "seed": seed, "box": BOX, "sign": sign}, sort_keys=True)


def _read_samples(path: Path, key: str, count: int):
    data = npzcache.read(path, key)
    if data is None or "points" not in data or "inside" not in data:
        return None
    points, packed = data["points"], data["inside"]
    if points.dtype != np.float16 or points.shape != (count, 3) or \
            packed.dtype != np.uint8 or packed.shape != ((count + 7) // 8,):
        return None
    if not np.isfinite(points).all() or np.abs(points).max() > BOX + 1e-2:
        return None
    return points, np.unpackbits(packed)[:count].astype(bool)


def _write_samples(path: Path, key: str, points: np.ndarray, inside: np.ndarray) -> None:
    npzcache.write(path, key, points=points, inside=np.packbits(inside))


def occupancy_samples(collection, names, count: int = 100_000, seed: int = 0,
                      progress=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """ONet's training points of ``names``: ``{name: (points float16 (count, 3), inside bool
    (count,))}``, cached in ``DIR/onet/<name>.npz`` and made again when the mesh, the count or
    the seed changes, or the file is damaged."""
    from ...data.collection import SignedDistance, checked_sha256

    progress = ensure(progress)
    names = list(names)
    out = {}
    for n, name in enumerate(names):
        progress.update("sampling", n / max(1, len(names)),
                        detail=f"{name} ({n + 1} of {len(names)})")
        record = collection.record(name)
        key = _sample_key(checked_sha256(collection, name), int(count), int(seed),
                          record["sign"])
        got, cache = collection.find_cache(SAMPLE_DIR, name,
                                           lambda p, k=key: _read_samples(p, k, int(count)))
        if got is None:
            signed = SignedDistance(collection.mesh(name), record["sign"], progress=progress)
            got = box_samples(lambda p, s=signed: s.query(p, progress)[0], count, seed, name)
            _write_samples(cache, key, *got)
        out[name] = got
    progress.update("sampling", 1.0, detail=f"{len(names)} shape(s)")
    return out


# --------------------------------------------------------------------------------------------
# training


def cloud_seed(seed: int, epoch: int, shape: int) -> int:
    """Seed of the input cloud of training shape ``shape`` in ``epoch``."""
    return int(np.random.SeedSequence([int(seed), int(epoch), int(shape)]).generate_state(1)[0])


class SurfaceSampler:
    """Input clouds of one mesh, drawn as :func:`.collection.input_cloud` draws them (by area,
    Gaussian noise of :func:`.collection.noise_sigma`), with the triangles and their area
    distribution kept between draws: drawing a training cloud is then cheap next to a step
    (input_cloud recomputes them and the face normals every time)."""

    def __init__(self, mesh):
        self.triangles = mesh.triangles()
        areas = mesh.face_areas()
        if not areas.sum() > 0:
            raise SDFReconError("a training shape has no surface area to draw a cloud from.")
        self.cdf = np.cumsum(areas) / areas.sum()

    def draw(self, count: int, noise: float, seed: int) -> np.ndarray:
        from ...data.collection import noise_sigma

        rng = np.random.default_rng(seed)
        face = np.minimum(np.searchsorted(self.cdf, rng.random(count), side="right"),
                          len(self.cdf) - 1)
        u = rng.random((count, 2))
        flip = u.sum(axis=1) > 1.0
        u[flip] = 1.0 - u[flip]
        tri = self.triangles[face]
        pts = tri[:, 0] + u[:, :1] * (tri[:, 1] - tri[:, 0]) + u[:, 1:] * (tri[:, 2] - tri[:, 0])
        if noise > 0:
            pts = pts + rng.normal(scale=noise_sigma(noise), size=pts.shape)
        return pts.astype(np.float32)


def training_clouds(samplers, s: ONetSettings, epoch: int, idx) -> np.ndarray:
    """(len(idx), input_points, 3) float32 input clouds of shapes ``idx`` for ``epoch``
    (``samplers``: one :class:`SurfaceSampler` per training shape)."""
    return np.stack([samplers[i].draw(s.input_points, s.noise, cloud_seed(s.seed, epoch, i))
                     for i in idx])


def _queries(samples, idx, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    pts, occ = [], []
    for i in idx:
        points, inside = samples[i]
        sel = rng.choice(len(points), count, replace=False) if count < len(points) else \
            np.arange(len(points))
        pts.append(points[sel].astype(np.float32))
        occ.append(inside[sel].astype(np.float32))
    return np.stack(pts), np.stack(occ)


def train_space(meshes, samples, names, s: ONetSettings, progress=None,
                on_epoch=None) -> Space:
    """Train an ONet on shapes ``names``: ``meshes`` (for the input clouds) and ``samples``
    (``(points, inside)`` of :func:`occupancy_samples`) one per name. ``on_epoch(epoch,
    train_seconds, space)`` (optional) is called after every epoch, its own time not counted,
    with a space of the networks in eval mode (the running batch-norm averages as they are,
    the codes zeros). Returns the space with ``history`` holding the mean loss of every epoch
    (``epoch_loss``) and times."""
    torch = load_torch()
    from ...runtime import resolve_device

    s.check()
    progress = ensure(progress)
    if not (len(meshes) == len(samples) == len(names)) or not names:
        raise SDFReconError("train_space needs one mesh and one sample set per shape name, "
                            "and at least one.")
    if any(len(p) < s.points_per_shape for p, _ in samples):
        raise SDFReconError(f"a shape has fewer labelled points than points_per_shape "
                            f"({s.points_per_shape}).")
    device = resolve_device(s.device)
    threads = set_threads(s.threads) if device.type == "cpu" else 0
    samplers = [SurfaceSampler(m) for m in meshes]
    torch.manual_seed(s.seed)
    encoder, decoder = networks(s)
    encoder.to(device)
    decoder.to(device)
    opt = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=s.lr)
    rng = np.random.default_rng(s.seed)
    batch = min(s.batch_shapes, len(names))
    steps_per_epoch = len(names) // batch
    total_steps = steps_per_epoch * s.epochs
    loop = Loop(progress, total_steps)
    history = {"epoch_loss": loop.epoch_loss, "epoch_seconds": loop.epoch_seconds,
               "threads": threads}
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    for epoch in range(s.epochs):
        with loop.epoch():
            encoder.train()
            decoder.train()
            order = rng.permutation(len(names))
            for idx in loop.batches(order, batch, steps_per_epoch):
                clouds = torch.from_numpy(training_clouds(samplers, s, epoch, idx)).to(device)
                q, occ = (torch.from_numpy(a).to(device) for a in
                          _queries(samples, idx, s.points_per_shape, rng))
                loss = bce(decoder(q, encoder(clouds)), occ)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loop.stepped(float(loss.detach()), detail=f"epoch {epoch + 1} of {s.epochs}")
        if on_epoch is not None:
            encoder.eval()
            decoder.eval()
            on_epoch(epoch, loop.seconds,
                     Space(encoder, decoder, np.zeros((len(names), s.latent_dim), np.float32),
                           names, s, history, device))
    t0 = time.perf_counter()
    recalibrate(encoder, decoder, samplers, samples, s, device, rng, progress)
    history["recalibrate_seconds"] = time.perf_counter() - t0
    history["seconds"] = loop.seconds
    history["shapes"] = len(names)
    history["steps"] = loop.step
    history["device"] = str(device)
    encoder.eval()
    decoder.eval()
    codes = np.concatenate([
        encode(encoder, training_clouds(samplers, s, CODE_CLOUD_SEED, [i]), device)
        for i in range(len(names))]) if names else np.zeros((0, s.latent_dim), np.float32)
    return Space(encoder, decoder, codes, names, s, history, device)


def recalibrate(encoder, decoder, samplers, samples, s: ONetSettings, device, rng,
                progress=None) -> None:
    """Replace the decoder's batch-norm running averages by the plain average of the batch
    statistics over one pass of training batches (no weights change)."""
    torch = load_torch()
    progress = CheckOnly(progress)
    norms = [m for m in decoder.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average
    batch = min(s.batch_shapes, len(samplers))
    order = rng.permutation(len(samplers))
    encoder.eval()
    decoder.train()
    try:
        with torch.no_grad():
            for b in range(len(samplers) // batch):
                progress.check()
                idx = order[b * batch:(b + 1) * batch]
                clouds = torch.from_numpy(training_clouds(samplers, s, s.epochs, idx)).to(device)
                q, _ = _queries(samples, idx, s.points_per_shape, rng)
                decoder(torch.from_numpy(q).to(device), encoder(clouds))
    finally:
        for m in norms:
            m.momentum = 0.1
        decoder.eval()


def encode(encoder, clouds, device, batch: int = 8) -> np.ndarray:
    """Codes (n, latent_dim) float32 of ``clouds`` (n, T, 3)."""
    torch = load_torch()
    clouds = np.asarray(clouds, dtype=np.float32)
    out = []
    encoder.eval()
    with torch.inference_mode():
        for start in range(0, len(clouds), batch):
            out.append(encoder(torch.from_numpy(clouds[start:start + batch]).to(device))
                       .float().cpu().numpy())
    return np.concatenate(out).astype(np.float32)


# --------------------------------------------------------------------------------------------
# the space


class Space(LatentCodes):
    """A trained ONet: encoder, decoder (eval mode), the training shapes' names and codes."""

    kind = KIND
    #: how :func:`.spaces.mesh_of` extracts this space's fields: an occupancy gives no distance
    #: to skip empty blocks by, so blocks are refined where their corners change sign, from a
    #: coarse lattice of 64 blocks across (IM-NET's, see imnet.Space.extraction)
    extraction = {"coarse_cells": 64, "margin": 0.0}

    def __init__(self, encoder, decoder, codes, names, settings: ONetSettings, history=None,
                 device=None):
        self.encoder = encoder.eval()
        self.decoder = decoder.eval()
        self.codes = np.ascontiguousarray(codes, dtype=np.float32)
        self.names = list(names)
        self.settings = settings
        self.history = history or {}
        self.device = device or next(decoder.parameters()).device

    #: ONet has no generator of new codes
    can_generate = False

    def encode(self, points, seed: int = 0) -> np.ndarray:
        """The code of a cloud (n, 3) in the unit-sphere frame. A cloud of more than
        ``input_points`` points is subsampled to that many, from the points sorted by
        position, so the code does not depend on their order."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
            raise SDFReconError(f"encoding needs finite points (n, 3) with n > 0; got "
                                f"{pts.shape}.")
        m = self.settings.input_points
        if len(pts) > m:
            ordered = pts[np.lexsort(pts.T[::-1])]
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0E7]))
            pts = ordered[np.sort(rng.choice(len(ordered), m, replace=False))]
        return encode(self.encoder, pts[None], self.device)[0]

    def logits(self, code, points, batch: int = 1 << 14, progress=None) -> np.ndarray:
        """The decoder's logits (float32 (n,)) at ``points``; a cancel is honoured between
        batches."""
        torch = load_torch()
        z = torch.from_numpy(self._code(code)).to(self.device)[None]
        q = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        out = np.empty(len(q), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, len(q), batch):
                if progress is not None:
                    progress.check()
                xb = torch.from_numpy(q[start:start + batch]).to(self.device)[None]
                out[start:start + xb.shape[1]] = self.decoder(xb, z)[0].float().cpu().numpy()
        return out

    def occupancy(self, code, points, batch: int = 1 << 14, progress=None) -> np.ndarray:
        """Occupancy probability (float32 (n,), 1 inside) at ``points``."""
        logits = self.logits(code, points, batch, progress).astype(np.float64)
        return (0.5 * (1.0 + np.tanh(0.5 * logits))).astype(np.float32)  # a stable sigmoid

    def field(self, code, batch: int = 1 << 14, progress: Progress | None = None):
        """An extraction field (unit-sphere frame): ``(threshold - occupancy) * TRANSITION``,
        negative inside."""
        z = self._code(code)
        threshold = float(self.settings.threshold)

        def f(q):
            occ = self.occupancy(z, np.asarray(q, dtype=np.float64), batch, progress)
            return ((threshold - occ) * TRANSITION).astype(np.float32), None

        return f

    # -- files -------------------------------------------------------------------------------

    def save(self, path) -> Path:
        p = Path(path)
        if not p.suffix:
            p = p.with_suffix(".safetensors")
        state = {}
        for prefix, net in (("encoder.", self.encoder), ("decoder.", self.decoder)):
            state.update({prefix + k: v.detach().cpu().contiguous()
                          for k, v in net.state_dict().items()})
        state["codes"] = self.codes
        keep = ("epoch_loss", "epoch_seconds", "seconds", "shapes", "steps", "device",
                "threads", "recalibrate_seconds")
        meta = header(KIND, self.settings, self.names, self.history, keep)
        return modelfile.write(p, meta, state)

    @classmethod
    def load(cls, path, device: str = "cpu") -> Space:
        """Read a file :meth:`save` wrote; every setting is checked like user input and every
        tensor against the networks the settings describe before any is used."""
        torch = load_torch()
        from ...runtime import resolve_device

        p = Path(path)
        meta, state = modelfile.read(p)
        s, names, history = _read_meta(p, meta)
        s.device = device
        codes = state.pop("codes", None)
        if codes is None or codes.dtype != np.float32 or codes.shape != (len(names),
                                                                         s.latent_dim):
            what = "none" if codes is None else f"{codes.dtype} {tuple(codes.shape)}"
            raise ModelFileError(f"{p.name}: its codes ({what}) are not the float32 "
                                 f"{len(names)} shapes x {s.latent_dim} numbers it describes.")
        if not np.isfinite(codes).all():
            raise ModelFileError(f"{p.name}: its codes hold NaN or infinite values.")
        encoder, decoder = networks(s)
        nets = {"encoder.": encoder, "decoder.": decoder}
        expected = {prefix + k: v for prefix, net in nets.items()
                    for k, v in net.state_dict().items()}
        shapes = {k: tuple(v.shape) for k, v in expected.items()}
        given = {k: tuple(v.shape) for k, v in state.items()}
        if shapes != given:
            wrong = sorted(set(shapes) ^ set(given)) or sorted(
                k for k in shapes if shapes[k] != given[k])
            raise ModelFileError(f"{p.name}: the weights do not match the networks described "
                                 f"in the file ({', '.join(wrong)[:120]}).")
        for k, v in state.items():
            want = expected[k].numpy().dtype
            if v.dtype != want:
                raise ModelFileError(f"{p.name}: weight {k} is {v.dtype}, not {want}.")
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise ModelFileError(f"{p.name}: weight {k} holds NaN or infinite values.")
            if k.endswith("running_var") and not (v > 0).all():
                raise ModelFileError(f"{p.name}: batch-norm variance {k} is not positive.")
            if k.endswith("num_batches_tracked") and not (v >= 0).all():
                raise ModelFileError(f"{p.name}: {k} is negative.")
        for prefix, net in nets.items():
            own = {k[len(prefix):]: torch.from_numpy(np.array(v)) for k, v in state.items()
                   if k.startswith(prefix)}
            net.load_state_dict(own, strict=True)
        dev = resolve_device(device)
        encoder.to(dev)
        decoder.to(dev)
        return cls(encoder, decoder, codes, names, s, history, dev)


def _read_meta(p: Path, meta):
    s, names, history, _ = read_header(p, meta, KIND, ONetSettings, max_code_values=1 << 28)
    return s, names, history


# --------------------------------------------------------------------------------------------
# fitting a cloud: one pass of the encoder


def fit(space: Space, points, normals=None, iterations: int = 0, progress=None, seed: int = 0):
    """The code of a cloud (unit-sphere frame): one pass of the encoder over its positions
    (subsampled to ``input_points``, see :meth:`Space.encode`). ONet has no optimisation at
    test time, so ``normals`` and ``iterations`` are ignored (``info["iterations"]`` is 0,
    ``info["iterations_ignored"]`` what was asked). ``info["residual"]`` is the mean
    first-order distance ``|p - threshold| / |grad p|`` of the points to the surface
    (:func:`distance_residual`)."""
    progress = ensure(progress)
    t0 = time.perf_counter()
    progress.update("fitting", 0.0, detail="encoding the cloud")
    pts = np.asarray(points, dtype=np.float64)
    code = space.encode(pts, seed)
    progress.check()
    residual = distance_residual(space, code, pts)
    nearest, distance = space.nearest(code)
    progress.update("fitting", 1.0, detail="encoded")
    info = {"residual": float(residual.mean()), "residual_median": float(np.median(residual)),
            "iterations": 0, "iterations_ignored": int(iterations),
            "seconds": time.perf_counter() - t0, "points": len(pts),
            "encoded_points": min(len(pts), space.settings.input_points),
            "nearest": nearest, "nearest_distance": distance, "normals": False}
    return code, info


def distance_residual(space: Space, code, points, batch: int = 8192) -> np.ndarray:
    """``|p - threshold| / |grad p|`` at ``points`` (``p`` the occupancy probability):
    first-order distance to the surface, capped at 1 (the unit sphere's radius: where the
    occupancy is flat, far from any surface, the estimate is unbounded)."""
    torch = load_torch()
    z = torch.from_numpy(space._code(code)).to(space.device)[None]
    pts = np.asarray(points, dtype=np.float32)
    out = np.empty(len(pts))
    threshold = float(space.settings.threshold)
    for start in range(0, len(pts), batch):
        x = torch.from_numpy(pts[start:start + batch]).to(space.device).requires_grad_(True)
        prob = torch.sigmoid(space.decoder(x[None], z)[0])
        (g,) = torch.autograd.grad(prob.sum(), x)
        d = ((prob.detach() - threshold).abs() / g.norm(dim=1).clamp_min(1e-6)).clamp_max(1.0)
        out[start:start + len(x)] = d.cpu().numpy()
    return out


def volume_iou(space: Space, code, points, inside) -> float:
    """Volume IoU of the space's shape ``code`` and labelled ``points`` (ONet's metric)."""
    pred = space.occupancy(code, points) >= space.settings.threshold
    truth = np.asarray(inside, dtype=bool)
    return float((pred & truth).sum() / max(1, (pred | truth).sum()))
