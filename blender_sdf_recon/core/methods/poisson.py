"""Spectral Poisson surface reconstruction, Shape As Points' solver (implementation:
``core/poisson.py``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from ..spec import DEVICES, spec
from . import Method, Prepared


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



def prepare(job) -> Prepared:
    from .. import poisson

    t0 = time.perf_counter()
    job.progress.update("solving", 0.0)
    field_fn, info = poisson.prepare_field(job.points, job.normals, job.grid, job.settings,
                                           job.progress)
    post = None
    if job.settings.poisson.trim:
        post = poisson.trimmer(job.points, job.settings.poisson.trim_distance, job.progress)
    return Prepared(field=field_fn, stats=info, timings={"solve": time.perf_counter() - t0},
                    post=post)


METHOD = Method(
    id="poisson", label="Poisson",
    description="Spectral Poisson surface reconstruction (Shape As Points)",
    settings=PoissonSettings, prepare=prepare,
    phases={"cleaning": 0.03, "normals": 0.05, "solving": 0.35, "evaluating grid": 0.42,
            "meshing": 0.15},
    # the solve holds the whole lattice: the float64 splat (3 channels), its half spectrum, the
    # divergence, the indicator and its gradient
    grid_bytes=96,
)
