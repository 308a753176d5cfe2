"""``read_points``: a point cloud from any format this package reads, by its suffix. No bpy.

Text (``.pts .xyz .txt``) and PLY are :mod:`.pointio`'s; LAS/LAZ and E57 are :mod:`.lidar`'s,
whose packages (laspy, lazrs, pye57) are checked for first, so a Python without them gets the
cure instead of an ImportError.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputFileError
from .pointio import PointCloud, _check_path, read_points_ply, read_points_text


def read_points(path, require_normals: bool = True, progress=None, attributes: bool = True,
                classes=None) -> PointCloud:
    """Read a point cloud from ``.pts``, ``.xyz``, ``.txt``, ``.ply``, ``.las``, ``.laz`` or
    ``.e57``, with its colour and intensity when ``attributes`` (``cloud.attributes``).
    ``classes``: LAS classification codes to keep (None: all)."""
    _check_path(path)  # a missing file, a folder, a FIFO: said as such, whatever the suffix
    suffix = Path(path).suffix.lower()
    if classes is not None and suffix not in (".las", ".laz"):
        raise InputFileError(path, f"classes can only be chosen in LAS/LAZ files, not "
                             f"'{suffix}'; drop --classes.")
    if suffix == ".ply":
        return read_points_ply(path, require_normals, progress, attributes)
    if suffix in (".pts", ".xyz", ".txt"):
        return read_points_text(path, require_normals, progress, attributes)
    if suffix in (".las", ".laz"):
        _needs(path, suffix, ["laspy", "lazrs"] if suffix == ".laz" else ["laspy"])
        from . import lidar

        return lidar.read_las(path, require_normals, progress, attributes, classes)
    if suffix == ".e57":
        _needs(path, suffix, ["pye57", "pyquaternion"])
        from . import lidar

        return lidar.read_e57(path, require_normals, progress, attributes)
    raise InputFileError(path, f"unsupported file type '{suffix}'. Use .pts, .xyz, .ply, "
                         ".las, .laz or .e57.")


#: the pinned readers of scanner formats (requirements.txt, build_addon.FORMATS)
FORMAT_PINS = {"laspy": "laspy==2.7.0", "lazrs": "lazrs==0.8.2", "pye57": "pye57==0.4.19",
               "pyquaternion": "pyquaternion==0.9.9"}


def _needs(path, suffix: str, modules: list[str]) -> None:
    """Refuse, with the cure, a format whose reader is not installed in this Python."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        pins = " ".join(FORMAT_PINS[m] for m in missing)
        raise InputFileError(path, f"reading {suffix} files needs {', '.join(missing)}, which "
                             "is not installed in this Python (the add-on's zips bundle it "
                             "where the package index has a wheel; README, 'Install'). Install "
                             f"it with: pip install {pins}, or convert the file to .ply.")
