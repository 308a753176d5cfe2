"""The open hemisphere the project ships is scored against its half of the sphere (the demo
had left its row without metrics)."""

from __future__ import annotations

import numpy as np
from conftest import ROOT

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes


def test_the_open_reference_is_the_upper_half_of_the_sphere():
    ref = shapes.open_reference_mesh("hemisphere_open", resolution=64)
    radius = np.linalg.norm(ref.vertices, axis=1)
    assert np.abs(radius - 1.0).max() < 0.01
    assert ref.vertices[:, 2].min() > -0.05 and ref.vertices[:, 2].max() > 0.99
    assert not ref.is_closed()
    # half the sphere's area, to the mesh's resolution
    assert abs(ref.area() / (2 * np.pi) - 1) < 0.03
    cloud = core.read_points(ROOT / "data" / "hemisphere_open.pts")
    assert (cloud.points[:, 2] > 0).all()
