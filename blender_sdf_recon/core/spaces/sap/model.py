"""Shape As Points, learned (Peng et al. 2021, the learning-based setting): a point encoder that
turns a noisy *unoriented* cloud into oriented points, trained through the differentiable
spectral Poisson solver (:mod:`.dpsr`) on the mean squared error to ground-truth indicator
grids. No bpy; torch inside the functions.

Frames and units
    Every coordinate is in the collection's *unit-sphere frame* (shapes inside radius 0.97,
    see :mod:`.collection`). The Poisson grid is :func:`.spaces.unit_grid` ``(grid)``: the cube
    ``[-BOX, BOX]^3`` with ``grid`` cells a side, solved on the periodic domain
    :func:`.poisson.fft_shape` ``(grid, pad=4)`` so nothing wraps around.

The network (:class:`SapNet`, SAP's ``Encode2Points``)
    A PointNet with local pooling (ConvONet's ``LocalPoolPointnet``): each point's position
    inside its cell of an ``encoder_grid``^3 lattice over the same cube -> ``width`` features
    through ``pointnet_blocks`` fully connected ResNet blocks, the features of every block after
    the first concatenated with their maximum over the points of the same cell; the last
    features averaged per cell into a volume, a 3D U-Net (``unet_levels``, ``unet_channels``
    doubling per level, group norm); the volume sampled back trilinearly. Two ConvONet local
    decoders read it: one gives ``offsets`` moves per input point (from the point's position
    within its cell, as SAP's offset decoder), bounded by ``max_offset * tanh``; the other
    gives the normal vector at each moved point (from its position in the cube). Normals are
    not normalised (as SAP): their lengths are the weights each point gets in the solve.

Indicator grids and the loss
    The predicted points and normals are splatted and solved (:func:`.dpsr.indicator`, the
    Poisson smoothing ``sigma`` voxels) and the grid normalised by :func:`normalise`: shifted
    so that its mean at the points is 0 and scaled so that the mean over the grid's border is
    +0.5 (negative inside, like the project's fields). That is SAP's own normalisation (its
    DPSR module: 0 at the points, 0.5 in magnitude at the domain's corner), with the whole
    border's mean instead of one corner voxel. It removes the normals' overall length and the
    number of points from the grid, and keeps their orientation: a cloud whose normals all point
    inwards gives the negated grid. The target is the same solve and normalisation of
    ``target_points`` points drawn by area on the exact mesh with their face normals, each
    weighted by the area it stands for (the unnormalised indicator then steps by 1 across the
    surface); cached per shape in ``DIR/sap/<name>.npz`` (:func:`target_grids`). SAP solves
    its targets without smoothing; here they get the same ``sigma`` as the predictions, so a
    perfect prediction has zero loss. The loss is the MSE over the grid of ``tanh`` of both
    (SAP's ``psr_tanh``; the grids lie in about [-0.5, 0.5], where tanh is nearly linear: it
    mostly compresses the overshoots of poor predictions).

Training (:func:`train_space`)
    Adam (``lr``), ``batch_shapes`` shapes per step; each epoch draws a new noisy cloud of
    ``input_points`` points of every training shape (:func:`.collection.input_cloud`, noise in
    the documents' convention), seeded by the seed, the epoch and the shape. The network runs on
    a step's clouds at once (torch's CPU convolutions take a faster path for batches of two or
    more), then each is solved; a cancel takes effect between the solves and before the
    backward pass.

Fitting and the field
    :func:`fit` is one forward pass (nothing is optimised): the code is the predicted oriented
    points, an ``(n, 6)`` float32 array ``[x y z nx ny nz]``. :meth:`Space.field` solves them
    with the numpy solver on the extraction grid :data:`FIELD_RESOLUTION` with ``field_sigma``
    (none by default, see there) (:func:`.methods.sap.indicator_field`: the level through the
    points, scaled to read as a distance, negative inside, the border outside).

Model files
    :meth:`Space.save` writes the network's weights with ``kind: "sap"``, the settings, the
    training names and history through :mod:`.modelfile`; :meth:`Space.load` checks every
    setting like user input and every tensor against the network the settings describe.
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
from ...io.spacefile import check_fields, check_size, defaults, header, make_preset, read_header
from ...progress import CheckOnly, ensure
from ...runtime import load_torch
from ...spec import device_spec, seed_spec, spec, threads_spec

KIND = "sap"
LABEL = "SAP"
#: half the side of the Poisson grid's and the encoder's cube (:func:`.spaces.unit_grid`'s
#: default padding around the unit sphere)
BOX = 1.05
TARGET_DIR = "sap"
#: bumped whenever a change here changes the target grids computed from the same inputs
TARGET_VERSION = 1
#: the extraction grid :meth:`Space.field` solves on (at least; a finer training grid wins)
FIELD_RESOLUTION = 128
MAX_PARAMETERS = 100_000_000
#: predicted points a code may hold (input points times offsets, bounded by the settings)
MAX_CODE_POINTS = 1 << 24

PRESETS = [
    ("fast", "Fast", "Coarse encoder volume, narrow U-Net, one offset per point, 64^3 grid: "
                     "minutes on a CPU for a few dozen shapes"),
    ("reference", "Reference", "SAP's published learning-setting network and recipe (a GPU "
                               "job)"),
    ("custom", "Custom", "Your own values in the advanced section"),
]


@dataclass
class SapNetSettings:
    """Everything that decides a trained SAP space (coordinates in the unit-sphere frame)."""

    preset: str = spec("fast", "Training recipe; editing a value below switches to Custom",
                       choices=PRESETS, label="Preset")
    noise: float = spec(0.005, "Standard deviation of the Gaussian noise of the training clouds, "
                        "in the documents' convention: a fraction of the unit box the shapes "
                        "fill (0.005 and 0.025 in the documents; twice that in the unit-sphere "
                        "frame)", min=0.0, max=0.2, label="Noise")
    input_points: int = spec(3000, "Points of each training cloud; a cloud to fit with more is "
                             "subsampled to this many", min=16, max=1_000_000,
                             label="Input Points")
    grid: int = spec(64, "Cells along each side of the Poisson grid over the unit sphere's cube "
                     "(SAP: 128)", min=16, max=256, label="Grid", advanced=True)
    sigma: float = spec(1.0, "Gaussian smoothing of the Poisson solve, in voxels of the grid "
                        "(SAP: 2 at grid 128, the same width as 1 at 64)", min=0.0, max=20.0,
                        label="Smoothing", advanced=True)
    field_sigma: float = spec(0.0, "Gaussian smoothing of the solve a reconstruction is meshed "
                              "from, in voxels of its 128 grid (the training smoothing is for "
                              "the loss; on the bench sofas 0 gave half the Chamfer-L2 of the "
                              "training width, at both noise levels)", min=0.0, max=20.0,
                              label="Mesh Smoothing", advanced=True)
    target_points: int = spec(30000, "Points drawn on each exact training mesh, with their face "
                              "normals, for its target indicator grid (SAP: 100,000)",
                              min=1000, max=2_000_000, label="Target Points", advanced=True)
    offsets: int = spec(1, "Points predicted around each input point (SAP: 7)", min=1, max=16,
                        label="Offsets", advanced=True)
    max_offset: float = spec(0.1, "Longest move of a predicted point from its input point, "
                             "unit-sphere units", min=0.0, max=1.0, label="Max Offset",
                             advanced=True)
    encoder_grid: int = spec(16, "Cells along each side of the encoder's feature volume (SAP: "
                             "32)", min=4, max=128, label="Encoder Grid", advanced=True)
    width: int = spec(32, "Features of the point encoder, of its volume and of the decoders' "
                      "layers (SAP: 32)", min=4, max=256, label="Width", advanced=True)
    pointnet_blocks: int = spec(5, "ResNet blocks of the point encoder (SAP: 5)", min=1, max=10,
                                label="Encoder Blocks", advanced=True)
    unet_levels: int = spec(3, "Resolutions of the 3D U-Net (SAP: 3)", min=1, max=5,
                            label="U-Net Levels", advanced=True)
    unet_channels: int = spec(16, "Channels of the U-Net's first level, doubled at each next "
                              "(SAP: 32)", min=2, max=128, label="U-Net Channels",
                              advanced=True)
    decoder_blocks: int = spec(3, "ResNet blocks of the offset and normal decoders (SAP: 5)",
                               min=1, max=10, label="Decoder Blocks", advanced=True)
    tanh: bool = spec(True, "Compare tanh of the predicted and target grids (SAP's psr_tanh)",
                      label="Tanh", advanced=True)
    epochs: int = spec(30, "Passes over the training shapes, each with new noisy clouds",
                       min=1, max=1_000_000, label="Epochs", advanced=True)
    batch_shapes: int = spec(4, "Shapes per optimisation step (SAP: 32)", min=1, max=100000,
                             label="Shapes per Step", advanced=True)
    lr: float = spec(1e-3, "Adam learning rate (SAP: 5e-4)", min=1e-7, max=1.0,
                     label="Learning Rate", advanced=True)
    seed: int = seed_spec("Random seed: the same collection and seed give the same space on the "
                          "CPU")
    device: str = device_spec()
    threads: int = threads_spec()

    def check(self) -> SapNetSettings:
        check_fields(self)
        step = 1 << (self.unet_levels - 1)
        if self.encoder_grid % step:
            raise SDFReconError(f"setting 'encoder_grid' is {self.encoder_grid}; with "
                                f"{self.unet_levels} U-Net levels it must be a multiple of "
                                f"{step}.")
        check_size(parameters(self), MAX_PARAMETERS, "SAP network",
                   "Use fewer U-Net levels or channels.")
        return self


_FAST = defaults(SapNetSettings)

SAPNET_PRESETS: dict[str, dict] = {
    # the field defaults, sized for one thread of a 2-core CPU by equal-time runs on the
    # 64 bench sofas (test loss on 8 unseen sofas): an encoder grid of 16 reached a far lower
    # loss than 32 (each epoch much cheaper: torch's CPU convolutions dominate); smoothing
    # 1 voxel (SAP's width) beat 2 voxels on the test sofas' Chamfer-L2; 3 offsets per point
    # and a rate of 2e-3 gained nothing (docs/benchmarks.md, *Measurements quoted in the code*)
    "fast": _FAST,
    # SAP's configs/learning_based/noise_small/ours.yaml: grid_res 128, psr_sigma 2,
    # psr_tanh, num_offset 7, c_dim = hidden_dim = decoder hidden_size 32, encoder
    # grid_resolution 32, unet3d num_levels 3 and f_maps 32, batch_size 32, lr 5e-4; the
    # default n_blocks 5 of ConvONet's encoder and decoder; 100,000 target points as
    # scripts/process_shapenet.py; its pointcloud_n 3000 and noise 0.005 (noise_large: 0.025).
    # SAP trains until its validation psr_l2 stops improving (its 400,000 epochs are a cap);
    # 2000 epochs of a 64-shape collection (4000 steps) is this add-on's choice
    "reference": {
        "noise": 0.005, "input_points": 3000, "grid": 128, "sigma": 2.0,
        "target_points": 100000, "offsets": 7, "max_offset": 0.1, "encoder_grid": 32,
        "width": 32, "pointnet_blocks": 5, "unet_levels": 3, "unet_channels": 32,
        "decoder_blocks": 5, "tanh": True, "epochs": 2000, "batch_shapes": 32, "lr": 5e-4,
    },
}


def sapnet_preset(name: str, **overrides) -> SapNetSettings:
    """Checked :class:`SapNetSettings` of preset ``name``, then ``overrides``."""

    return make_preset(SapNetSettings, SAPNET_PRESETS, "SAP", name, **overrides)


def _linear(i: int, o: int, bias: bool = True) -> int:
    return i * o + (o if bias else 0)


def _resnet_block(i: int, o: int) -> int:
    h = min(i, o)
    return _linear(i, h) + _linear(h, o) + (0 if i == o else _linear(i, o, bias=False))


def _conv3(i: int, o: int) -> int:
    return 27 * i * o + o


def _double_conv(i: int, o: int) -> int:
    """GroupNorm(i), conv i->o, GroupNorm(o), conv o->o (norm weights and biases)."""
    return 2 * i + _conv3(i, o) + 2 * o + _conv3(o, o)


def parameters(s: SapNetSettings) -> int:
    """Weights of the network ``s`` describes (without building it)."""
    w = s.width
    enc = _linear(3, 2 * w) + s.pointnet_blocks * _resnet_block(2 * w, w) + _linear(w, w)
    chans = [s.unet_channels << i for i in range(s.unet_levels)]
    unet = _double_conv(w, chans[0])
    unet += sum(_double_conv(a, b) for a, b in zip(chans[:-1], chans[1:], strict=True))
    unet += sum(_double_conv(b + a, a) for a, b in zip(chans[:-1], chans[1:], strict=True))
    unet += chans[0] * w + w
    dec = _linear(3, w) + s.decoder_blocks * (_linear(w, w) + _resnet_block(w, w))
    return enc + unet + 2 * dec + _linear(w, 3 * s.offsets) + _linear(w, 3)


# --------------------------------------------------------------------------------------------
# the network




def _groups(channels: int) -> int:
    """Groups of a group norm: 8 as pytorch-3dunet's (SAP's U-Net), fewer for narrow layers."""
    g = min(8, channels)
    while channels % g:
        g -= 1
    return g


def build_network(s: SapNetSettings):
    """The :class:`SapNet` of settings ``s`` (an ``nn.Module``): ``forward(points (B, N, 3))``
    -> ``(points (B, N * offsets, 3), normals (B, N * offsets, 3))``."""
    torch = load_torch()
    nn = torch.nn
    F = nn.functional

    class ResnetBlockFC(nn.Module):
        """ConvONet's fully connected ResNet block (its second layer starts at zero)."""

        def __init__(self, size_in, size_out):
            super().__init__()
            h = min(size_in, size_out)
            self.fc_0 = nn.Linear(size_in, h)
            self.fc_1 = nn.Linear(h, size_out)
            self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out,
                                                                        bias=False)
            nn.init.zeros_(self.fc_1.weight)

        def forward(self, x):
            dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
            return (x if self.shortcut is None else self.shortcut(x)) + dx

    def double_conv(i, o):
        return nn.Sequential(nn.GroupNorm(_groups(i), i), nn.Conv3d(i, o, 3, padding=1),
                             nn.ReLU(), nn.GroupNorm(_groups(o), o),
                             nn.Conv3d(o, o, 3, padding=1), nn.ReLU())

    class UNet3D(nn.Module):
        def __init__(self, channels, first, levels):
            super().__init__()
            chans = [first << i for i in range(levels)]
            self.down = nn.ModuleList([double_conv(channels, chans[0])] + [
                double_conv(a, b) for a, b in zip(chans[:-1], chans[1:], strict=True)])
            self.up = nn.ModuleList(double_conv(b + a, a) for a, b in
                                    zip(chans[:-1], chans[1:], strict=True))
            self.out = nn.Conv3d(chans[0], channels, 1)

        def forward(self, x):
            skips = []
            for i, block in enumerate(self.down):
                if i:
                    x = F.max_pool3d(x, 2)
                x = block(x)
                skips.append(x)
            for block, skip in zip(reversed(self.up), reversed(skips[:-1]), strict=True):
                x = F.interpolate(x, scale_factor=2, mode="nearest")
                x = block(torch.cat([skip, x], dim=1))
            return self.out(x)

    class LocalDecoder(nn.Module):
        """ConvONet's local decoder: the position's layer plus, at every block, the sampled
        features' layer."""

        def __init__(self, width, blocks, out):
            super().__init__()
            self.fc_p = nn.Linear(3, width)
            self.fc_c = nn.ModuleList(nn.Linear(width, width) for _ in range(blocks))
            self.blocks = nn.ModuleList(ResnetBlockFC(width, width) for _ in range(blocks))
            self.fc_out = nn.Linear(width, out)

        def forward(self, position, features):
            net = self.fc_p(position)
            for fc_c, block in zip(self.fc_c, self.blocks, strict=True):
                net = block(net + fc_c(features))
            return self.fc_out(F.relu(net))

    r, w = s.encoder_grid, s.width

    class SapNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc_pos = nn.Linear(3, 2 * w)
            self.blocks = nn.ModuleList(ResnetBlockFC(2 * w, w)
                                        for _ in range(s.pointnet_blocks))
            self.fc_c = nn.Linear(w, w)
            self.unet = UNet3D(w, s.unet_channels, s.unet_levels)
            self.offset_decoder = LocalDecoder(w, s.decoder_blocks, 3 * s.offsets)
            self.normal_decoder = LocalDecoder(w, s.decoder_blocks, 3)

        @staticmethod
        def cube(p):
            """Positions in [0, 1)^3 of the cube, clamped (SAP's normalize_3d_coordinate)."""
            return ((p + BOX) / (2 * BOX)).clamp(0.0, 1.0 - 1e-6)

        def cells(self, u):
            """(B, N) flat cell index of every point, batch-major."""
            c = (u * r).long()
            flat = (c[..., 0] * r + c[..., 1]) * r + c[..., 2]
            return flat + torch.arange(len(u), device=u.device)[:, None] * r ** 3

        @staticmethod
        def local(u):
            """The position within the encoder cell, in [0, 1)^3 (SAP's map2local)."""
            return torch.remainder(u * r, 1.0)

        def volume(self, u):
            """(B, width, r, r, r): the point features averaged per cell, through the U-Net.
            Pooling and averaging run over the occupied cells only (a few thousand of the
            lattice's r^3 per cloud)."""
            b, n, _ = u.shape
            cells, inverse = torch.unique(self.cells(u).reshape(-1), return_inverse=True)
            net = self.blocks[0](self.fc_pos(self.local(u))).reshape(b * n, -1)
            for block in self.blocks[1:]:
                pooled = torch.full((len(cells), net.shape[1]), -torch.inf, dtype=net.dtype,
                                    device=net.device)
                pooled = pooled.scatter_reduce(0, inverse[:, None].expand_as(net), net, "amax",
                                               include_self=False)
                net = block(torch.cat([net, pooled[inverse]], dim=1))
            c = self.fc_c(net)
            total = torch.zeros((len(cells), c.shape[1]), dtype=c.dtype, device=c.device)
            count = torch.bincount(inverse, minlength=len(cells)).to(c.dtype)
            mean = total.index_add(0, inverse, c) / count[:, None]
            vol = torch.zeros((b * r ** 3, c.shape[1]), dtype=c.dtype, device=c.device)
            vol = vol.index_copy(0, cells, mean).reshape(b, r, r, r, -1)
            return self.unet(vol.permute(0, 4, 1, 2, 3).contiguous())

        @staticmethod
        def sample(vol, u):
            """(B, M, width) features of the volume at cube positions ``u`` (B, M, 3),
            trilinear, cell centres at (i + 0.5) / r (the cells the points were averaged
            into)."""
            g = (2.0 * u - 1.0).flip(-1)[:, :, None, None]  # grid_sample reads (z, y, x)
            out = F.grid_sample(vol, g, mode="bilinear", padding_mode="border",
                                align_corners=False)
            return out[..., 0, 0].transpose(1, 2)

        def forward(self, points):
            b, n, _ = points.shape
            u = self.cube(points)
            vol = self.volume(u)
            feat = self.sample(vol, u)
            move = torch.tanh(self.offset_decoder(self.local(u), feat)) * s.max_offset
            moved = (points[:, :, None] + move.reshape(b, n, s.offsets, 3)).reshape(b, -1, 3)
            moved = moved.clamp(-BOX, BOX)
            um = self.cube(moved)
            normals = self.normal_decoder(2.0 * um - 1.0, self.sample(vol, um))
            return moved, normals

    return SapNet()


# --------------------------------------------------------------------------------------------
# indicator grids


def poisson_grid(resolution: int):
    """(Grid, periodic domain shape) of the Poisson solve at ``resolution``."""
    from ...fields.poisson import fft_shape
    from .. import unit_grid

    grid = unit_grid(resolution, BOX - 1.0)
    return grid, fft_shape(grid, pad=4)


def border_mean(chi):
    """The mean of a lattice volume (torch) over its six faces."""
    torch = load_torch()
    return torch.cat([chi[[0, -1]].reshape(-1), chi[:, [0, -1]].reshape(-1),
                      chi[:, :, [0, -1]].reshape(-1)]).mean()


def normalise(chi, grid, points):
    """``chi`` (torch, on ``grid``'s lattice) shifted so that its mean at ``points`` is 0 and
    scaled so that its border's mean is +0.5 in magnitude: the sign is kept, so a grid solved
    from inward normals comes out negated (its border at -0.5)."""
    from ...fields import dpsr

    at_points = dpsr.sample(chi, grid, points).mean()
    spread = (border_mean(chi) - at_points).abs().clamp_min(1e-30)
    return (chi - at_points) * (0.5 / spread)


def indicator_grid(points, vectors, grid, shape, sigma_voxels: float, solver=None):
    """The normalised indicator (torch, on ``grid``'s lattice) of oriented points (torch
    (n, 3) each), differentiable in both."""
    from ...fields import dpsr

    chi = dpsr.indicator(points, vectors, grid, shape, sigma_voxels, solver)
    return normalise(chi, grid, points)


def target_samples(mesh, count: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points by area on ``mesh`` and their face normals times the area each stands
    for (seeded by the shape's name)."""
    from ...meshing.mesh import sample_surface

    seed = np.random.SeedSequence([zlib.crc32(name.encode()), TARGET_VERSION])
    points, normals = sample_surface(mesh, int(count), seed=int(seed.generate_state(1)[0]))
    area = float(mesh.face_areas().sum()) / int(count)
    return points, normals * area


def target_grid(mesh, s: SapNetSettings, name: str, progress=None) -> np.ndarray:
    """The normalised indicator of ``mesh``'s dense oriented samples on the Poisson grid,
    float16 (as SAP stores its targets)."""
    torch = load_torch()
    CheckOnly(progress).check()
    grid, shape = poisson_grid(s.grid)
    points, vectors = target_samples(mesh, s.target_points, name)
    with torch.no_grad():
        chi = indicator_grid(torch.from_numpy(points), torch.from_numpy(vectors), grid, shape,
                             s.sigma)
    return chi.numpy().astype(np.float16)


def _target_key(sha: str, s: SapNetSettings) -> str:
    return json.dumps({"sap_targets": TARGET_VERSION, "mesh_sha256": sha, "grid": s.grid,
                       "sigma": s.sigma, "points": s.target_points, "box": BOX},
                      sort_keys=True)


def _read_target(path: Path, key: str, shape) -> np.ndarray | None:
    data = npzcache.read(path, key)
    chi = None if data is None else data.get("chi")
    if chi is None or chi.dtype != np.float16 or chi.shape != tuple(shape) or \
            not np.isfinite(chi).all():
        return None
    return chi


def _write_target(path: Path, key: str, chi: np.ndarray) -> None:
    npzcache.write(path, key, chi=chi)


def target_grids(collection, names, s: SapNetSettings, progress=None) -> dict[str, np.ndarray]:
    """The target indicator grid (float16, the Poisson grid's shape) of every shape of
    ``names``, cached in ``DIR/sap/<name>.npz`` and made again when the mesh, the grid, the
    smoothing or the sample count changes, or the file is damaged."""
    from ...data.collection import checked_sha256

    progress = ensure(progress)
    grid, _ = poisson_grid(s.grid)
    names = list(names)
    out = {}
    for n, name in enumerate(names):
        progress.update("targets", n / max(1, len(names)),
                        detail=f"{name} ({n + 1} of {len(names)})")
        key = _target_key(checked_sha256(collection, name), s)
        chi, cache = collection.find_cache(TARGET_DIR, name,
                                           lambda p, k=key: _read_target(p, k, grid.shape))
        if chi is None:
            chi = target_grid(collection.mesh(name), s, name, progress)
            _write_target(cache, key, chi)
        out[name] = chi
    progress.update("targets", 1.0, detail=f"{len(names)} shape(s)")
    return out


# --------------------------------------------------------------------------------------------
# training


def cloud_seed(seed: int, epoch: int, index: int) -> int:
    """The seed of training shape ``index``'s noisy cloud in ``epoch``."""
    return int(np.random.SeedSequence([int(seed), int(epoch), int(index), 0x5A9]
                                      ).generate_state(1)[0])


def grid_loss(pred, target, use_tanh: bool):
    """SAP's loss: the mean squared difference of the two grids (of tanh of them)."""
    torch = load_torch()
    if use_tanh:
        pred, target = torch.tanh(pred), torch.tanh(target)
    return ((pred - target) ** 2).mean()


class _Predictor:
    """The network's predictions of a batch of clouds as normalised indicator grids (torch)."""

    def __init__(self, net, s: SapNetSettings, device):
        from ...fields import dpsr

        torch = load_torch()
        self.net, self.s, self.device = net, s, device
        self.grid, self.shape = poisson_grid(s.grid)
        self.solver = dpsr.Solver(self.shape, self.grid.spacing, s.sigma, torch.float32,
                                  device)

    def grids(self, moved, normals, progress=None):
        """One normalised grid per cloud of the network's output (B, M, 3) each."""
        check = CheckOnly(progress)
        out = []
        for m, n in zip(moved, normals, strict=True):
            check.check()
            # every point stands for 1/M of the surface: keeps the solve's values of order one
            out.append(indicator_grid(m, n / len(m), self.grid, self.shape, self.s.sigma,
                                      self.solver))
        return out

    def __call__(self, points, progress=None):
        """``points`` a float32 tensor (B, n, 3) on the device -> (grids, moved, normals).
        The network runs on the whole batch at once: torch's CPU convolutions take a much
        faster path for batches of two or more."""
        moved, normals = self.net(points)
        return self.grids(moved, normals, progress), moved, normals


def train_space(collection, names, s: SapNetSettings, progress=None, targets=None,
                on_epoch=None) -> Space:
    """Train a SAP network on the shapes ``names`` of ``collection`` (targets from
    :func:`target_grids` unless given, name -> grid). ``on_epoch(epoch, train_seconds, net)``
    (optional) runs after every epoch, its time not counted. Returns the :class:`Space`; its
    ``history`` has the mean loss of every epoch (``epoch_loss``), the first step's loss before
    any update (``start_loss``) and the training time."""
    from ...data.collection import input_cloud
    from ...runtime import resolve_device, set_threads
    from ...runtime.training import Loop

    torch = load_torch()
    s.check()
    progress = ensure(progress)
    names = list(names)
    if not names:
        raise SDFReconError("SAP training needs at least one training shape.")
    if targets is None:
        targets = target_grids(collection, names, s, progress)
    meshes = [collection.mesh(n) for n in names]
    device = resolve_device(s.device)
    threads = set_threads(s.threads) if device.type == "cpu" else 0
    torch.manual_seed(s.seed)
    net = build_network(s).to(device)
    predict = _Predictor(net, s, device)
    target_t = [torch.from_numpy(targets[n].astype(np.float32)).to(device) for n in names]
    opt = torch.optim.Adam(net.parameters(), lr=s.lr)
    rng = np.random.default_rng(s.seed)
    batch = min(s.batch_shapes, len(names))
    steps_per_epoch = max(1, len(names) // batch)
    total_steps = steps_per_epoch * s.epochs
    loop = Loop(progress, total_steps)
    history = {"epoch_loss": loop.epoch_loss, "epoch_seconds": loop.epoch_seconds,
               "start_loss": None, "threads": threads}
    for epoch in range(s.epochs):
        with loop.epoch():
            net.train()
            order = rng.permutation(len(names))
            for idx in loop.batches(order, batch, steps_per_epoch):
                clouds = np.stack([input_cloud(meshes[i], s.input_points, s.noise,
                                               cloud_seed(s.seed, epoch, int(i)))[0]
                                   for i in idx])
                chis, _, _ = predict(torch.from_numpy(clouds.astype(np.float32)).to(device),
                                     progress)
                loss = sum(grid_loss(chi, target_t[i], s.tanh) for chi, i in
                           zip(chis, idx, strict=True)) / len(idx)
                loop.check()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loop.stepped(float(loss.detach()), detail=f"epoch {epoch + 1} of {s.epochs}")
        if on_epoch is not None:
            on_epoch(epoch, loop.seconds, net)
    history.update(start_loss=loop.first_loss, seconds=loop.seconds, shapes=len(names),
                   device=str(device))
    return Space(net.eval(), names, s, history, device)


def evaluate_loss(space: Space, clouds, targets) -> list[float]:
    """The loss of the space's prediction of every cloud (float (n, 3)) against its target
    grid (no gradients)."""
    torch = load_torch()
    predict = _Predictor(space.net, space.settings, space.device)
    out = []
    with torch.inference_mode():
        for pts, target in zip(clouds, targets, strict=True):
            (chi,), _, _ = predict(torch.from_numpy(np.asarray(pts, dtype=np.float32)[None])
                                   .to(space.device))
            out.append(float(grid_loss(chi, torch.from_numpy(np.asarray(target, np.float32))
                                       .to(space.device), space.settings.tanh)))
    return out


# --------------------------------------------------------------------------------------------
# the space


class Space:
    """A trained SAP network; its codes are predicted oriented points."""

    kind = KIND

    def __init__(self, net, names, settings: SapNetSettings, history=None, device=None):
        self.net = net.eval()
        self.names = list(names)
        self.settings = settings
        self.history = history or {}
        self.device = device or next(net.parameters()).device

    def predict(self, points) -> np.ndarray:
        """The oriented points (float32 (n * offsets, 6): x y z and the unnormalised normal)
        the network predicts for a cloud (float (n, 3), unit-sphere frame)."""
        torch = load_torch()
        pts = torch.from_numpy(np.asarray(points, dtype=np.float32)).to(self.device)
        with torch.inference_mode():
            moved, normals = self.net(pts[None])
        return torch.cat([moved[0], normals[0]], dim=1).float().cpu().numpy()

    def _code(self, code) -> np.ndarray:
        c = np.asarray(code, dtype=np.float32)
        if c.ndim != 2 or c.shape[1] != 6 or not 1 <= len(c) <= MAX_CODE_POINTS or \
                not np.isfinite(c).all():
            raise SDFReconError("a SAP code is finite oriented points, an (n, 6) array of x y z "
                                f"nx ny nz; got shape {np.shape(code)}.")
        return c

    def field(self, code, progress=None):
        """An extraction field (unit-sphere frame, negative inside) of the oriented points
        ``code``: their numpy Poisson solve on the :data:`FIELD_RESOLUTION` grid with the
        ``field_sigma`` smoothing (voxels of that grid). Not the training smoothing: the
        predicted points are placed for the loss on the smoothed training grid, and meshing
        them without smoothing lowered the Chamfer-L2 of the bench sofas, unseen and training,
        at both noise levels (bench/space_checks.py; docs/benchmarks.md, the `compare` section,
        "Reading the table against the document's Table 1")."""
        from ...methods.sap import indicator_field
        from .. import unit_grid

        c = self._code(code).astype(np.float64)
        CheckOnly(progress).check()
        grid = unit_grid(max(FIELD_RESOLUTION, self.settings.grid), BOX - 1.0)
        f, _ = indicator_field(c[:, :3], c[:, 3:] / len(c), grid,
                               self.settings.field_sigma * grid.spacing)
        CheckOnly(progress).check()
        return f

    # -- files -------------------------------------------------------------------------------

    def save(self, path) -> Path:
        p = Path(path)
        if not p.suffix:
            p = p.with_suffix(".safetensors")
        state = {k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        keep = ("epoch_loss", "epoch_seconds", "start_loss", "seconds", "shapes", "device",
                "threads")
        meta = header(KIND, self.settings, self.names, self.history, keep)
        return modelfile.write(p, meta, state)

    @classmethod
    def load(cls, path, device: str = "cpu") -> Space:
        """Read a file :meth:`save` wrote; every setting is checked like user input and every
        tensor against the network the settings describe before any is used."""
        torch = load_torch()
        from ...runtime import resolve_device

        p = Path(path)
        meta, state = modelfile.read(p)
        s, names, history = _read_meta(p, meta)
        s.device = device
        net = build_network(s)
        expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
        given = {k: tuple(v.shape) for k, v in state.items()}
        if expected != given:
            wrong = sorted(set(expected) ^ set(given)) or sorted(
                k for k in expected if expected[k] != given[k])
            raise ModelFileError(f"{p.name}: the weights do not match the network described "
                                 f"in the file ({', '.join(wrong)[:120]}).")
        weights = {}
        for k, v in state.items():
            if v.dtype != np.float32 or not np.isfinite(v).all():
                raise ModelFileError(f"{p.name}: weight {k} is not finite float32.")
            weights[k] = torch.from_numpy(np.array(v))
        net.load_state_dict(weights, strict=True)
        dev = resolve_device(device)
        return cls(net.to(dev).eval(), names, s, history, dev)


def _read_meta(p: Path, meta):
    s, names, history, _ = read_header(p, meta, KIND, SapNetSettings, what="network")
    return s, names, history


# --------------------------------------------------------------------------------------------
# fitting a cloud: one forward pass


def fit(space: Space, points, normals=None, iterations: int = 0, progress=None, seed: int = 0):
    """The space's oriented points for a cloud (unit-sphere frame): one forward pass on the
    points (a seeded subsample of ``input_points`` of them when there are more); ``normals``
    and ``iterations`` are ignored (nothing is optimised). Returns ``(code, info)``, the code
    an (n, 6) float32 array; ``info["residual"]`` is the mean |field| at the given points."""
    progress = ensure(progress)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
        raise SDFReconError(f"fitting needs finite points (n, 3) with n > 0; got {pts.shape}.")
    t0 = time.perf_counter()
    progress.update("fitting", 0.0, detail="predicting oriented points")
    use = pts
    if len(pts) > space.settings.input_points:
        rng = np.random.default_rng(seed)
        use = pts[np.sort(rng.choice(len(pts), space.settings.input_points, replace=False))]
    code = space.predict(use)
    progress.update("fitting", 0.5, detail="solving the indicator")
    values, _ = space.field(code, progress)(pts)
    residual = np.abs(values.astype(np.float64))
    progress.update("fitting", 1.0)
    return code, {"residual": float(residual.mean()),
                  "residual_median": float(np.median(residual)), "iterations": 0,
                  "seconds": time.perf_counter() - t0, "points": len(pts),
                  "used_points": len(use), "oriented_points": len(code),
                  "note": "feed-forward: one pass of the encoder; iterations and normals are "
                          "ignored"}
