"""Keyed ``.npz`` caches (a collection's samples, IM-NET voxels, ONet points, SAP targets): one
file per shape holding a ``key`` (everything that decides its contents) and the arrays; a file
that is missing, damaged or made from other inputs reads as ``None``, so it is made again, and
one is written atomically (:func:`.safeio.atomic_write`)."""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from .safeio import atomic_write


def read(path: Path, key: str) -> dict | None:
    """The arrays of ``path`` when its key is ``key``; None when missing, damaged (a truncated
    file is a bad zip) or stale. The caller checks the arrays' shapes and types."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if "key" not in data.files or str(data["key"]) != key:
                return None
            return {name: data[name] for name in data.files if name != "key"}
    except (OSError, ValueError, KeyError, EOFError, zlib.error, zipfile.BadZipFile):
        return None


def write(path: Path, key: str, compressed: bool = True, **arrays) -> None:
    """``arrays`` and ``key`` to ``path`` atomically (the folder is made when missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save = np.savez_compressed if compressed else np.savez
    with atomic_write(path) as fh:
        save(fh, key=np.array(key), **arrays)
