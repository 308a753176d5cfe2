"""The committed data is what the seeded generator makes."""

import sys

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import core


@pytest.mark.slow
def test_generator_reproduces_committed_clouds(tmp_path):
    sys.path.insert(0, str(ROOT / "data"))
    import generate

    for path in generate.generate(tmp_path):
        committed = core.read_points(ROOT / "data" / path.name)
        fresh = core.read_points(path)
        np.testing.assert_allclose(fresh.points, committed.points, atol=2e-6)
        np.testing.assert_allclose(fresh.normals, committed.normals, atol=2e-6)
