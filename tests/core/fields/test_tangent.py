"""The tangent-plane method end to end in core (no bpy)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import NoSurfaceError, ResourceError
from blender_sdf_recon.core.eval import metrics


def tangent(points, normals, **kw):
    s = core.ReconstructionSettings(method="tangent")
    for key, value in kw.items():
        if key == "cutoff":
            s.tangent.cutoff = value
        else:
            setattr(s, key, value)
    return core.reconstruct(points, normals, s)


def test_generated_sphere_within_one_percent_closed_and_outward():
    p, n = shapes.sample("sphere", 4000, seed=5)
    r = tangent(p, n, resolution=128)
    radius = np.linalg.norm(r.mesh.vertices, axis=1)
    assert np.abs(radius - 1.0).max() < 0.01
    assert r.mesh.is_closed()
    assert r.mesh.signed_volume() > 0  # faces wound outward
    # every face normal points away from the centre
    centres = r.mesh.triangles().mean(axis=1)
    assert (np.einsum("ij,ij->i", r.mesh.face_normals(), centres) > 0).mean() > 0.999


def test_shared_sphere_mean_radius_within_one_percent_and_facets_bounded(shared_data):
    """152 points: each tangent plane is a facet of a circumscribed polyhedron, so vertices at a
    facet's far corner sit at 1/cos(theta) of the radius, theta being the angular distance to the
    nearest point. The mean radius is within 1%; no vertex bulges past that facet bound."""
    cloud = core.read_points(shared_data("sphere.pts"))
    r = tangent(cloud.points, cloud.normals, resolution=128)
    radius = np.linalg.norm(r.mesh.vertices, axis=1)
    assert r.mesh.is_closed()
    assert abs(radius.mean() - 1.0) < 0.01
    probe, _ = shapes.sample("sphere", 20000, seed=9)
    cos_far = cKDTree(cloud.normals).query(probe)[0]  # chord to the nearest normal
    theta = 2 * np.arcsin(cos_far.max() / 2)
    voxel = r.stats["voxel_size"]
    assert radius.max() < 1.0 / np.cos(theta) + voxel
    assert radius.min() > 1.0 - voxel


def test_bunny_chamfer_below_half_a_percent(shared_data):
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    gt = core.read_mesh(shared_data("bunny_gt.ply"))
    r = tangent(cloud.points, cloud.normals, resolution=128)
    m = metrics.evaluate(r.mesh, gt, samples=30_000, emd_samples=0)
    assert m["chamfer_l1_rel"] < 0.005
    assert r.mesh.is_closed()


def test_cutoff_removes_phantom_sheets_on_an_open_cloud():
    p, n = shapes.sample("sphere", 2000, seed=1)
    keep = p[:, 2] > 0.0  # an open hemisphere: planes at its rim extend to the grid edge
    p, n = p[keep], n[keep]
    tree = cKDTree(p)
    plain = tangent(p, n, resolution=96, padding=0.6, cutoff=0.0)
    cut = tangent(p, n, resolution=96, padding=0.6, cutoff=4.0)
    far_plain = tree.query(plain.mesh.vertices)[0].max()
    far_cut = tree.query(cut.mesh.vertices)[0].max()
    cutoff = cut.stats["cutoff_distance"]
    # without the cut-off surface reaches far from every point; with it, never past the band
    assert far_plain > 2 * cutoff
    assert far_cut <= cutoff + 2 * cut.stats["voxel_size"]


@pytest.mark.slow
def test_cutoff_removes_phantom_sheets_of_a_sparse_thin_figure():
    """1,000 points on a figure whose limbs are thinner than the point spacing: nearest planes
    behind a limb flip the sign far away and grow sheets to the grid edge."""
    ref = shapes.reference_mesh("thin_figure", resolution=192)
    p, n = shapes.sample("thin_figure", 1000, seed=4)
    plain = metrics.evaluate(tangent(p, n, cutoff=0.0).mesh, ref, samples=20_000, emd_samples=0)
    cut = metrics.evaluate(tangent(p, n).mesh, ref, samples=20_000, emd_samples=0)  # default
    assert plain["hausdorff_rel"] > 0.15 and plain["chamfer_l1_rel"] > 0.01
    assert cut["hausdorff_rel"] < 0.06
    assert cut["chamfer_l1_rel"] < 0.005


@pytest.mark.parametrize("cutoff", [2.0, 3.0, 4.0, 6.0])
@pytest.mark.slow
def test_cutoff_changes_nothing_on_a_dense_clean_cloud(cutoff):
    """Faces are only made where all cube corners are trusted, so a narrow band can lose a
    sliver of surface but never lets the outside in and doubles the surface."""
    p, n = shapes.sample("rounded_box", 5000, seed=2)
    plain = tangent(p, n, resolution=96, cutoff=0.0).mesh
    cut = tangent(p, n, resolution=96, cutoff=cutoff).mesh
    assert cut.is_closed()
    assert abs(cut.num_faces - plain.num_faces) <= 0.002 * plain.num_faces
    d = cKDTree(plain.vertices).query(cut.vertices)[0]
    assert d.max() < 1e-6


def test_identical_points_say_no_surface():
    p = np.ones((10, 3))
    n = np.tile([0, 0, 1.0], (10, 1))
    with pytest.raises(NoSurfaceError, match="same position"):
        tangent(p, n)


def test_coplanar_points_say_no_surface():
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.random(200), rng.random(200), np.zeros(200)])
    n = np.tile([0, 0, 1.0], (200, 1))
    with pytest.raises(NoSurfaceError, match="no surface found.*one plane"):
        tangent(p, n)


def test_inward_normals_everywhere_give_the_surface_inside_out(sphere_cloud):
    """Every normal flipped: the field is negated, so the same closed sphere comes out with
    its faces turned inward (negative volume): the result follows the normals it is given."""
    p, n = sphere_cloud
    m = tangent(p, -n, resolution=48).mesh
    assert m.is_closed()
    assert np.abs(np.linalg.norm(m.vertices, axis=1) - 1.0).mean() < 0.01
    v = m.vertices[m.faces]
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
    assert volume == pytest.approx(-4.0 / 3.0 * np.pi, rel=0.05)


def test_resolution_that_cannot_fit_says_how_much(sphere_cloud):
    p, n = sphere_cloud
    with pytest.raises(ResourceError, match=r"needs about [\d.]+ (GB|TB)"):
        tangent(p, n, resolution=2048, adaptive=False, max_memory_gb=4.0)


def test_same_seed_same_mesh(sphere_cloud):
    p, n = sphere_cloud
    a, b = tangent(p, n, resolution=64).mesh, tangent(p, n, resolution=64).mesh
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.vertices, b.vertices)


def test_settings_out_of_range_are_refused(sphere_cloud):
    p, n = sphere_cloud
    with pytest.raises(core.SDFReconError, match="resolution"):
        tangent(p, n, resolution=2)
