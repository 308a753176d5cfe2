"""bpy without UI: point objects, result meshes, rendering; the functions operators call.

Scripts can use these directly (blocking)::

    from blender_sdf_recon import blender as sdf
    points = sdf.import_points("bunny.pts")
    result_obj, result = sdf.reconstruct_object(points, sdf.ReconstructionSettings())
    items = sdf.reconstruct_objects([a, b, c], sdf.ReconstructionSettings())  # each in turn
"""

from ..core.settings import ReconstructionSettings
from .objects import create_points_object, insert_mesh, read_mesh, read_points, set_normals
from .pipeline import (
    export_points,
    finish_job,
    import_points,
    job_inputs,
    reconstruct_object,
    reconstruct_objects,
    remesh_object,
    result_record,
    run_job,
)

__all__ = ["ReconstructionSettings", "create_points_object", "insert_mesh", "read_mesh",
           "read_points", "set_normals", "export_points", "finish_job", "import_points",
           "job_inputs", "reconstruct_object", "reconstruct_objects", "remesh_object",
           "result_record", "run_job"]
