"""Generate the project's own point clouds into data/ (seeded: the same files every run).

    .venv/bin/python data/generate.py

Shapes with exact signed distance functions (blender_sdf_recon.core.data.shapes): a torus, a
box with rounded edges, a stick figure with limbs thinner than the point spacing, and an open
hemisphere. They are clouds none of the methods was tuned on.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402

from blender_sdf_recon.core import write_points_text  # noqa: E402
from blender_sdf_recon.core.data import shapes  # noqa: E402

CLOUDS = {
    # name: (shape, points, seed)
    "torus": ("torus", 1500, 11),
    "rounded_box": ("rounded_box", 1500, 12),
    "thin_figure": ("thin_figure", 1000, 13),
}


def generate(out: Path = HERE) -> list[Path]:
    written = []
    for name, (shape, count, seed) in CLOUDS.items():
        pts, normals = shapes.sample(shape, count, seed=seed)
        path = out / f"{name}.pts"
        write_points_text(path, np.round(pts, 6), np.round(normals, 6))
        written.append(path)
    # an open surface: the upper half of a sphere (shapes.OPEN, which cuts its reference too)
    shape, part = shapes.OPEN["hemisphere_open"]
    pts, normals = shapes.sample(shape, 3000, seed=14)
    keep = part(pts)
    path = out / "hemisphere_open.pts"
    write_points_text(path, np.round(pts[keep], 6), np.round(normals[keep], 6))
    written.append(path)
    return written


if __name__ == "__main__":
    for p in generate():
        print(p.relative_to(HERE.parent))
