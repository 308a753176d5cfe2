"""Pure-Python core of blender_sdf_recon: numpy, scipy and scikit-image (torch lazily). No bpy.

The public API for scripts::

    from blender_sdf_recon import core
    cloud = core.read_points("bunny.pts")             # PointCloud(points, normals)
    settings = core.ReconstructionSettings(method="tangent", resolution=128)
    result = core.reconstruct(cloud.points, cloud.normals, settings)
    core.write_mesh("bunny.ply", result.mesh)         # result.mesh.vertices, result.mesh.faces
"""

from .errors import (
    Cancelled,
    InputFileError,
    JobBusyError,
    MissingNormalsError,
    ModelFileError,
    NoSurfaceError,
    ResourceError,
    SDFReconError,
)
from .io.pointio import (
    PointCloud,
    read_mesh,
    validate_cloud,
    write_mesh,
    write_points,
    write_points_ply,
    write_points_text,
)
from .io.readers import read_points
from .meshing.grid import Grid, make_grid
from .meshing.mesh import Mesh, MeshDistance, sample_surface
from .progress import Progress
from .reconstruct import ReconstructionResult, reconstruct, remesh
from .settings import (
    NeuralSettings,
    PoissonSettings,
    ReconstructionSettings,
    TangentSettings,
    validate,
)

__all__ = [
    "Cancelled", "InputFileError", "JobBusyError", "MissingNormalsError", "ModelFileError",
    "NoSurfaceError", "ResourceError", "SDFReconError", "Grid", "make_grid", "Mesh",
    "MeshDistance", "sample_surface", "PointCloud", "read_mesh", "read_points", "validate_cloud",
    "write_mesh", "write_points", "write_points_ply", "write_points_text", "Progress",
    "ReconstructionResult", "reconstruct", "remesh",
    "NeuralSettings", "PoissonSettings", "ReconstructionSettings", "TangentSettings", "validate",
]
