"""The unit-sphere frame: where every learned model and collection puts a shape.

One rule, :func:`unit_sphere`: a centre (the bounding box's centre, or the mean) and the
distance of the farthest point from it. Each caller turns that distance into its own scale
with the radius it wants: a collection's shapes at ``families.UNIT_RADIUS``, a per-shape
network's samples at 1 (``neural.normalisation``), a cloud fitted into a space where the
collection put its shapes (``prior.fit_frame``). (Shape As Points works in a unit *cube*, the
domain of its spectral solve, and keeps its own box frame.)
"""

from __future__ import annotations

import numpy as np

CENTRES = ("box", "mean")


def unit_sphere(points: np.ndarray, centre: str = "box") -> tuple[np.ndarray, float]:
    """(centre, farthest): ``centre`` the middle of the points' bounding box (``"box"``) or
    their mean (``"mean"``), ``farthest`` the largest distance of a point from it (0 for a
    single position). ``(points - centre) / farthest`` lies in the unit sphere."""
    if centre not in CENTRES:
        raise ValueError(f"centre is {centre!r}; one of {CENTRES}")
    points = np.asarray(points)
    if centre == "mean":
        c = points.mean(axis=0)
    else:
        c = (points.min(axis=0) + points.max(axis=0)) / 2.0
    return c, float(np.linalg.norm(points - c, axis=1).max())
