"""Coarse-to-fine extraction gives the dense surface with far fewer evaluations."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import NoSurfaceError
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.meshing import budget, extract
from blender_sdf_recon.core.meshing import grid as gridmod


def hausdorff(a, b):
    return max(cKDTree(a.vertices).query(b.vertices)[0].max(),
               cKDTree(b.vertices).query(a.vertices)[0].max())


def sphere_field(q):
    return (np.linalg.norm(q, axis=1) - 0.8).astype(np.float32), None


def test_adaptive_equals_dense_on_an_analytic_sphere():
    g = gridmod.Grid((-1.0, -1.0, -1.0), 2.0 / 128, (129, 129, 129))
    dense, ds = extract.extract_dense(sphere_field, g)
    adapt, st = extract.extract_adaptive(sphere_field, g)
    assert hausdorff(dense, adapt) < g.spacing
    assert adapt.num_faces == dense.num_faces
    assert st.evaluations < 0.2 * ds.evaluations


@pytest.mark.parametrize("name", ["bunny-1000.pts", "sphere.pts"])
def test_adaptive_equals_dense_for_tangent_planes(shared_data, name):
    cloud = core.read_points(shared_data(name))
    out = {}
    for adaptive in (False, True):
        s = core.ReconstructionSettings(resolution=128, adaptive=adaptive)
        out[adaptive] = core.reconstruct(cloud.points, cloud.normals, s)
    dense, adapt = out[False], out[True]
    assert hausdorff(dense.mesh, adapt.mesh) < dense.stats["voxel_size"]
    assert adapt.stats["evaluations"] < 0.3 * dense.stats["evaluations"]


def test_adaptive_finds_several_separate_parts():
    def two_balls(q):
        a = np.linalg.norm(q - [0.5, 0, 0], axis=1) - 0.2
        b = np.linalg.norm(q + [0.5, 0, 0], axis=1) - 0.05  # small: between coarse samples
        return np.minimum(a, b).astype(np.float32), None

    g = gridmod.Grid((-1.0, -1.0, -1.0), 2.0 / 128, (129, 129, 129))
    dense, _ = extract.extract_dense(two_balls, g)
    adapt, _ = extract.extract_adaptive(two_balls, g)
    assert hausdorff(dense, adapt) < g.spacing


@pytest.mark.slow
def test_512_grid_is_practical_and_bounded():
    """A 512^3 grid (135M lattice points) estimates well under 4 GB and extracts."""
    g = gridmod.Grid((-1.0, -1.0, -1.0), 2.0 / 512, (513, 513, 513))
    assert budget.estimate_memory(g, adaptive=True) < 4 * 1024**3
    mesh, st = extract.extract_adaptive(sphere_field, g)
    assert st.evaluations < 0.05 * g.num_points
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - 0.8).max() < 0.5 * g.spacing


def test_no_zero_crossing_is_a_message():
    g = gridmod.Grid((-1.0, -1.0, -1.0), 2.0 / 32, (33, 33, 33))
    for fn in (extract.extract_dense, extract.extract_adaptive):
        with pytest.raises(NoSurfaceError, match="no surface"):
            fn(lambda q: (np.ones(len(q), np.float32), None), g)


def test_grid_indexing_is_ij_and_origin_is_added():
    """A sphere off the origin lands where it is (axis 0 = x)."""
    centre = np.array([3.0, -2.0, 0.5])

    def f(q):
        return (np.linalg.norm(q - centre, axis=1) - 0.5).astype(np.float32), None

    g = gridmod.make_grid(np.array([centre - 0.5, centre + 0.5]), 64, 0.1)
    mesh, _ = extract.extract_adaptive(f, g)
    np.testing.assert_allclose(mesh.vertices.mean(axis=0), centre, atol=0.01)
    m = metrics.evaluate(mesh, metrics.Sphere(tuple(centre), 0.5), samples=5000, emd_samples=0)
    assert m["chamfer_l1"] < 0.005


def test_shapes_sample_on_surface():
    p, n = shapes.sample("torus", 2000, seed=0)
    f = shapes.torus()
    assert np.abs(f(p)).max() < 1e-6
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
