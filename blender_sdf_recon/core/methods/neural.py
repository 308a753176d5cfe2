"""Neural: a DeepSDF-style decoder trained on this one cloud (implementation:
``core/fields/neural.py``; needs torch)."""

from __future__ import annotations

from ..fields.neural import (  # noqa: F401  (the settings and presets are the method's too)
    NEURAL_PRESETS,
    PRESETS,
    TARGETS,
    NeuralSettings,
    neural_preset,
)
from . import Method, Prepared

#: per training sample: float32 position and target, the torch copy, float64 noise; and what
#: loading torch and its kernels takes by itself (tests/core/meshing/test_memory.py keeps these
#: honest)
SAMPLE_BYTES = 40
TORCH_BYTES = 300 << 20


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    ns = settings.neural
    if ns.load_model:
        return {"grid": grid_bytes}
    samples = n_points * ns.samples_per_point * (1.0 + ns.space_samples)
    return {"training samples": int(SAMPLE_BYTES * samples) + TORCH_BYTES, "grid": grid_bytes}


def prepare(job) -> Prepared:
    from ..fields import neural

    field_fn, info = neural.prepare_field(job.points, job.normals, job.settings, job.progress,
                                          origin=job.origin)
    timings = info.pop("timings", {})
    model_path = info.pop("model_path", None)
    model = info.pop("trained")
    return Prepared(field=field_fn, stats=info, timings=timings, model_path=model_path,
                    model=model)


METHOD = Method(
    id="neural", label="Neural",
    description="A DeepSDF-style decoder trained on this point cloud (needs torch)",
    settings=NeuralSettings, prepare=prepare, memory=memory, requires=("torch",),
    phases={"cleaning": 0.01, "normals": 0.01, "sampling": 0.01, "training": 0.87,
            "evaluating grid": 0.08, "meshing": 0.02},
    exclusive=("save_model", "load_model"), presets=NEURAL_PRESETS,
)
