"""The one unit-sphere frame (core.meshing.frame) and its callers."""

import numpy as np
import pytest

from blender_sdf_recon.core.data import families
from blender_sdf_recon.core.fields import neural
from blender_sdf_recon.core.meshing.frame import unit_sphere
from blender_sdf_recon.core.meshing.mesh import Mesh
from blender_sdf_recon.core.methods import prior


def test_box_and_mean_centres_and_the_farthest_point():
    p = np.array([[0.0, 0, 0], [4, 0, 0], [0, 2, 0], [0, 0, 0]])
    c, r = unit_sphere(p, "box")
    assert np.allclose(c, [2, 1, 0]) and r == pytest.approx(np.sqrt(5))
    c, r = unit_sphere(p, "mean")
    assert np.allclose(c, [1, 0.5, 0]) and r == pytest.approx(np.sqrt(9 + 0.25))
    assert unit_sphere(np.ones((3, 3)))[1] == 0.0
    with pytest.raises(ValueError):
        unit_sphere(p, "median")


def test_every_caller_puts_the_farthest_point_where_it_says():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3)) * [3, 1, 0.5] + [10, -4, 2]
    centre, scale = neural.normalisation(p)  # the mean, farthest point at 1
    assert np.linalg.norm((p - centre) / scale, axis=1).max() == pytest.approx(1.0)
    assert np.allclose(centre, p.mean(axis=0))
    centre, scale = prior.fit_frame(p)  # the box's centre, farthest at the collection radius
    assert np.linalg.norm((p - centre) / scale, axis=1).max() == pytest.approx(
        families.UNIT_RADIUS)
    mesh, centre, scale = families.normalise(Mesh(p, np.zeros((0, 3), dtype=np.int64)))
    assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(families.UNIT_RADIUS)
    assert np.allclose(centre, (p.min(axis=0) + p.max(axis=0)) / 2)
