"""The memory a job needs is estimated as a whole (points, cleaning, normals, training samples,
grid) before any of it runs, and the estimate is not below what a job really takes."""

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import ROOT

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import ResourceError
from blender_sdf_recon.core.meshing import budget
from blender_sdf_recon.core.meshing import grid as gridmod


def test_a_job_too_big_for_the_limit_is_refused_before_it_starts():
    """The guard used to count only the grid: 5 M points for the neural method reached 2.8 GB
    (and 19 minutes) before anything stopped it."""
    p, n = shapes.sample("torus", 200_000, seed=0)
    settings = core.ReconstructionSettings(method="neural", max_memory_gb=0.5)
    t0 = time.perf_counter()
    with pytest.raises(ResourceError) as info:
        core.reconstruct(p, n, settings)
    assert time.perf_counter() - t0 < 2.0  # refused up front, not after cleaning or sampling
    message = str(info.value)
    assert "training samples" in message and "Samples per Point" in message
    assert "cleaning" in message and "grid" in message


def test_the_estimate_grows_with_what_the_job_holds():
    g = gridmod.make_grid(shapes.sample("sphere", 100, seed=0)[0], 128, 0.1)
    s = core.ReconstructionSettings()
    small, big = (gridmod.job_total(budget.estimate_job(n, g, s)) - gridmod.SLACK_BYTES
                  for n in (1000, 1_000_000))
    assert big > 100 * small / 10  # the points count, not only the grid
    s.method = "neural"
    neural = budget.estimate_job(1_000_000, g, s)
    assert neural["training samples"] > neural["grid"]


# VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the parent (pytest) through fork+exec
PEAK = """
import json, sys
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.meshing import grid as gridmod
method, n = sys.argv[1], int(sys.argv[2])
p, normals = shapes.sample("torus", n, seed=0)
settings = core.ReconstructionSettings(method=method, resolution=96)
if method == "neural":
    settings.neural.max_steps = 20
before = hwm()
result = core.reconstruct(p, normals, settings)
after = hwm()
print(json.dumps({"peak": after - before, "estimate": result.stats["memory_estimate_bytes"],
                  "points_bytes": p.nbytes + normals.nbytes}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("method, n", [("tangent", 600_000), ("poisson", 300_000),
                                       ("neural", 60_000)])
def test_the_estimate_is_not_below_the_measured_peak(method, n):
    if method == "neural":
        pytest.importorskip("torch")
    proc = subprocess.run([sys.executable, "-c", PEAK, method, str(n)], capture_output=True,
                          text=True, timeout=600, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    # the estimate counts the input arrays, which the caller already holds (in "before")
    measured = m["peak"] + m["points_bytes"]
    print(method, n, m)
    assert measured <= m["estimate"] <= 3.0 * measured, m
