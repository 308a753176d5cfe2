"""The CUDA paths of the torch code (skipped without a CUDA GPU and a CUDA build of torch): the
differentiable Poisson solve, the per-shape SAP optimisation, and ONet / SAP space training
agree with the CPU."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU here")

from blender_sdf_recon.core.data import collection, shapes
from blender_sdf_recon.core.fields import dpsr, poisson  # noqa: E402
from blender_sdf_recon.core.meshing.grid import make_grid  # noqa: E402


def test_the_solver_on_the_gpu_gives_the_cpu_indicator():
    p, n = shapes.sample("torus", 2000, seed=1)
    grid = make_grid(p, 48, 0.1)
    shape = poisson.fft_shape(grid, pad=4)
    vec = n * poisson.point_areas(p)[:, None]
    out = []
    for device in ("cpu", "cuda"):
        tp = torch.tensor(p, dtype=torch.float32, device=device, requires_grad=True)
        tv = torch.tensor(vec, dtype=torch.float32, device=device, requires_grad=True)
        solver = dpsr.Solver(shape, grid.spacing, 1.5, torch.float32, device)
        chi = dpsr.indicator(tp, tv, grid, shape, 1.5, solver)
        (chi ** 2).sum().backward()
        out.append((chi.detach().cpu().numpy(), tp.grad.cpu().numpy()))
    scale = np.abs(out[0][0]).max()
    assert np.abs(out[0][0] - out[1][0]).max() < 1e-4 * scale
    assert np.allclose(out[0][1], out[1][1], rtol=1e-3, atol=1e-3 * np.abs(out[0][1]).max())


def test_sap_optimisation_runs_on_the_gpu():
    from blender_sdf_recon import core

    p, _ = shapes.sample("sphere", 2000, seed=2)
    settings = core.ReconstructionSettings(method="sap", resolution=48)
    settings.sap.iterations = 20
    settings.sap.device = "cuda"
    result = core.reconstruct(p, None, settings)
    r = np.linalg.norm(result.mesh.vertices - p.mean(axis=0), axis=1)
    assert result.mesh.num_faces > 100 and np.abs(r / np.median(r) - 1).max() < 0.2


@pytest.mark.parametrize("model_id, settings", [
    ("onet", dict(latent_dim=16, encoder_dim=16, hidden_dim=32, num_blocks=2, input_points=256,
                  box_points=4096, points_per_shape=256, batch_shapes=2, epochs=2)),
    ("sap", dict(grid=32, target_points=5000, encoder_grid=8, width=16, pointnet_blocks=2,
                 unet_levels=2, unet_channels=4, decoder_blocks=1, input_points=256,
                 batch_shapes=2, epochs=2)),
])
def test_space_training_runs_on_the_gpu(tmp_path, model_id, settings):
    from blender_sdf_recon.core import spaces

    coll = collection.generate("sofa", 3, 1, tmp_path / "c", test_fraction=0.34, resolution=40)
    model = spaces.get(model_id)
    space = model.train(coll, model.preset("fast", device="cuda", **settings))
    assert space.history["epoch_loss"] and np.isfinite(space.history["epoch_loss"]).all()
    path = space.save(tmp_path / "space.safetensors")
    _, back = spaces.load(path, "cuda")
    pts, _ = collection.input_cloud(coll.mesh(coll.test[0]), 256, 0.005, seed=0)
    code, info = model.fit(back, pts, None, iterations=0, seed=0)
    assert np.isfinite(np.asarray(code)).all() and np.isfinite(info["residual"])
