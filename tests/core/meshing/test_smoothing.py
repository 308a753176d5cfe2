"""Taubin smoothing of the meshes (core.meshing.mesh.taubin_smooth) and Poisson's use of it: the
steps on a hand-computed tetrahedron, less facet noise on a marching-cubes sphere without shrinking
it, faces and closedness kept, far-away coordinates, cancel, and the Poisson setting."""

import numpy as np
import pytest
from conftest import SHARED
from skimage.measure import marching_cubes

from blender_sdf_recon import core
from blender_sdf_recon.core.errors import Cancelled
from blender_sdf_recon.core.meshing.mesh import TAUBIN, Mesh, taubin_smooth
from blender_sdf_recon.core.progress import Progress


def _tetrahedron():
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    return Mesh(v, f)


def test_one_pass_on_a_tetrahedron_is_the_two_laplacian_steps():
    # centred regular tetrahedron: a vertex's three neighbours average to -v/3, so a step of
    # size t scales every vertex by 1 - 4t/3
    lam, mu = TAUBIN
    out = taubin_smooth(_tetrahedron(), 1)
    scale = (1 - 4 * lam / 3) * (1 - 4 * mu / 3)
    np.testing.assert_allclose(out.vertices, _tetrahedron().vertices * scale, atol=1e-6)
    two = taubin_smooth(_tetrahedron(), 2)
    np.testing.assert_allclose(two.vertices, _tetrahedron().vertices * scale**2, atol=1e-6)


def test_no_pass_returns_the_mesh_and_a_vertex_in_no_face_stays():
    m = _tetrahedron()
    assert taubin_smooth(m, 0) is m
    lonely = Mesh(np.vstack([m.vertices, [[5.0, 6.0, 7.0]]]), m.faces)
    out = taubin_smooth(lonely, 1)
    np.testing.assert_array_equal(out.vertices[4], [5.0, 6.0, 7.0])
    np.testing.assert_array_equal(out.faces, m.faces)


@pytest.fixture(scope="module")
def mc_sphere():
    """A sphere of radius 0.6 meshed by marching cubes of its exact distance on a 48 grid (its
    vertices lie on the sphere: the noise a solved field adds is put in by the test)."""
    n = 48
    x = np.linspace(-1, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    sdf = np.sqrt(X**2 + Y**2 + Z**2) - 0.6
    v, f, _, _ = marching_cubes(sdf, 0.0, spacing=(x[1] - x[0],) * 3)
    return Mesh(v - 1.0, f[:, ::-1]), x[1] - x[0]


def _normal_error(mesh):
    centres = mesh.triangles().mean(axis=1)
    radial = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    return float(np.mean(1 - np.abs(np.einsum("ij,ij->i", mesh.face_normals(), radial))))


def test_a_pass_takes_out_noise_without_shrinking_the_sphere(mc_sphere):
    # a solved field is noisy at the lattice's scale (the points' sampling): the vertices
    # moved along the radius by a tenth of a voxel, at random
    exact, h = mc_sphere
    r = np.linalg.norm(exact.vertices, axis=1, keepdims=True)
    noise = np.random.default_rng(0).normal(0, 0.1 * h, (exact.num_vertices, 1))
    mesh = Mesh(exact.vertices * (1 + noise / r), exact.faces)
    out = taubin_smooth(mesh, 1)
    assert _normal_error(out) < 0.5 * _normal_error(mesh)
    radius = np.linalg.norm(out.vertices, axis=1)
    before = np.linalg.norm(mesh.vertices, axis=1)
    # Taubin's inflating step: the mean radius moves by under 2 % of a voxel; a lone
    # Laplacian step of the same size shrinks it by several times more
    assert abs(radius.mean() - before.mean()) < 0.02 * h
    shrunk = np.linalg.norm(taubin_smooth(mesh, 1, steps=(TAUBIN[0],)).vertices, axis=1)
    assert before.mean() - shrunk.mean() > 5 * abs(radius.mean() - before.mean())
    np.testing.assert_array_equal(out.faces, mesh.faces)
    assert out.is_closed() and out.vertices.dtype == np.float64


def test_far_away_coordinates_smooth_the_same(mc_sphere):
    mesh, _ = mc_sphere
    offset = np.array([4.5e6, -2.1e6, 350.0])  # georeferenced metres
    near = taubin_smooth(mesh, 1).vertices
    far = taubin_smooth(Mesh(mesh.vertices + offset, mesh.faces), 1).vertices - offset
    np.testing.assert_allclose(far, near, atol=1e-6)


def test_cancel_stops_the_smoothing(mc_sphere):
    progress = Progress()
    progress.cancel()
    with pytest.raises(Cancelled):
        taubin_smooth(mc_sphere[0], 1, progress=progress)


def test_poisson_smooths_its_mesh_once_by_default_and_zero_turns_it_off():
    cloud = core.read_points(SHARED / "bunny-1000.pts")
    runs = {}
    for passes in (0, 1):
        s = core.ReconstructionSettings(method="poisson", resolution=96)
        assert s.poisson.smooth == 1
        s.poisson.smooth = passes
        runs[passes] = core.reconstruct(cloud.points, cloud.normals, s).mesh
    raw, smooth = runs[0], runs[1]
    np.testing.assert_array_equal(raw.faces, smooth.faces)
    moved = np.linalg.norm(smooth.vertices - raw.vertices, axis=1)
    voxel = raw.diagonal() / 96
    assert moved.max() > 0 and moved.max() < voxel
    np.testing.assert_allclose(smooth.vertices, taubin_smooth(raw, 1).vertices, atol=1e-9)
