"""Tangent plane: the signed distance to the nearest point's tangent plane (Hoppe et al.),
trusted within a cut-off of the points (implementation: ``core/fields/tangent.py``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..spec import spec
from . import Method, Prepared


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



def prepare(job) -> Prepared:
    from ..fields.tangent import TangentPlaneField, cutoff_distance
    from ..meshing import extract

    t0 = time.perf_counter()
    ts, grid = job.settings.tangent, job.grid
    job.progress.update("building field", 0.0)
    cutoff = cutoff_distance(job.points, ts.cutoff, grid.spacing, ts.cutoff_voxels, job.progress)
    coarse = extract._coarse_stride(grid, 16) * grid.spacing * np.sqrt(3.0)
    field_fn = TangentPlaneField(job.points, job.normals, cutoff, far_bound=coarse)
    return Prepared(field=field_fn, stats={"cutoff_distance": cutoff},
                    timings={"field": time.perf_counter() - t0})


METHOD = Method(
    id="tangent", label="Tangent plane",
    description="Signed distance to the nearest point's tangent plane (Hoppe)",
    settings=TangentSettings, prepare=prepare,
    phases={"cleaning": 0.03, "normals": 0.05, "building field": 0.05, "evaluating grid": 0.77,
            "meshing": 0.1},
    # adaptive extraction: evaluations grow with the surface, the lattice arrays with the volume
    auto_resolution=(128, 1024),
)
