"""Model files that cannot run code and cannot make us allocate what they do not hold.

Two containers, one content: ``{"meta": {...}, "state_dict": {name: tensor}}``.

* ``.safetensors`` (the default for new files): the safetensors layout, read and written here
  without the package: an 8-byte little-endian header length, a JSON header naming every
  tensor's dtype, shape and byte range, then the raw bytes. No pickle at all; every length,
  shape and offset is checked against the file's real size before a byte is used, and the
  tensors must tile the data exactly.
* ``.pt`` (older files): torch's zip archive, loaded with ``torch.load(weights_only=True)``,
  which refuses everything but tensors and plain containers.

Whatever the container, the caller validates ``meta`` with the same rules as user settings
before building anything from it (see ``neural.load``).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np

from ..errors import ModelFileError

#: the largest header we accept (a decoder's header is a few KB)
MAX_HEADER = 16 << 20
_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64,
           "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
_NAMES = {np.dtype(v): k for k, v in _DTYPES.items()}
META_KEY = "blender_sdf_recon"


def write(path, meta: dict, state: dict) -> Path:
    """Write ``state`` (name -> torch tensor or numpy array) with ``meta`` (JSON-serialisable)
    to ``path``: ``.safetensors`` by suffix, else a torch archive. Atomic (a temporary of its
    own, then renamed: :func:`.safeio.atomic_write`)."""
    from .safeio import atomic_write

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(p) as fh:
        if p.suffix.lower() == ".safetensors":
            _write_safetensors(fh, meta, state)
        else:
            import torch

            # numpy arrays would be pickled as numpy objects, which the weights-only loader
            # (rightly) refuses: store every array as a plain tensor
            tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray)
                       else v for k, v in state.items()}
            torch.save({"meta": meta, "state_dict": tensors}, fh)
    return p


def _write_safetensors(fh, meta: dict, state: dict) -> None:
    header, blobs, offset = {}, [], 0
    for name in sorted(state):
        array = _as_numpy(state[name])
        if array.dtype not in _NAMES:
            raise ModelFileError(f"cannot store tensor '{name}' of type {array.dtype}.")
        data = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"),
                                                  copy=False).tobytes()
        header[name] = {"dtype": _NAMES[array.dtype], "shape": list(array.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    header["__metadata__"] = {META_KEY: json.dumps(meta, sort_keys=True)}
    text = json.dumps(header, sort_keys=True).encode("utf-8")
    text += b" " * (-len(text) % 8)  # the format aligns the data to 8 bytes
    fh.write(struct.pack("<Q", len(text)))
    fh.write(text)
    for data in blobs:
        fh.write(data)


def _as_numpy(tensor) -> np.ndarray:
    if isinstance(tensor, np.ndarray):
        return tensor
    return tensor.detach().cpu().contiguous().numpy()


def read(path, tensors: bool = True) -> tuple[dict, dict]:
    """(meta, state) of a model file, state as name -> numpy array; raises
    :class:`ModelFileError` for anything that is not a model file this package wrote.
    ``tensors=False``: a safetensors file's layout is checked but its tensors are not read
    (state is empty), to tell what a file is without reading it all."""
    from .safeio import check_regular

    p = check_regular(path, "model file", ModelFileError)
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(8)
        if p.suffix.lower() == ".safetensors" or _looks_like_safetensors(head, size):
            return _read_safetensors(p, fh, head, size, tensors)
    if head[:4] != b"PK\x03\x04":  # torch.save writes a zip archive; anything else is not ours
        raise ModelFileError(f"{p.name}: refused to load: not a decoder saved by this add-on "
                             "(neither safetensors nor a PyTorch archive; an unknown pickle "
                             "can run code when loaded).")
    return _read_torch(p)


def _looks_like_safetensors(head: bytes, size: int) -> bool:
    if len(head) < 8:
        return False
    n = struct.unpack("<Q", head)[0]
    return 0 < n <= size - 8 and n <= MAX_HEADER


def _read_safetensors(p: Path, fh, head: bytes, size: int,
                      tensors: bool = True) -> tuple[dict, dict]:
    def bad(why: str):
        return ModelFileError(f"{p.name}: not a readable safetensors model file: {why}.")

    if len(head) < 8:
        raise bad("shorter than its 8-byte header length")
    n = struct.unpack("<Q", head)[0]
    if not 2 <= n <= min(MAX_HEADER, size - 8):
        raise bad(f"its header claims {n:,} bytes of a {size:,}-byte file")
    try:
        header = json.loads(fh.read(n).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise bad("the header is not JSON") from None
    if not isinstance(header, dict):
        raise bad("the header is not a JSON object")
    data_size = size - 8 - n
    extra = header.pop("__metadata__", {})
    if not isinstance(extra, dict) or not isinstance(extra.get(META_KEY), str):
        raise ModelFileError(f"{p.name}: a safetensors file, but not a decoder saved by "
                             "blender_sdf_recon (no blender_sdf_recon metadata).")
    try:
        meta = json.loads(extra[META_KEY])
    except ValueError:
        raise bad("its metadata is not JSON") from None
    spans = []
    for name, info in header.items():
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise bad(f"tensor '{name[:40]}' is not described by dtype, shape and offsets")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if dtype not in _DTYPES:
            raise bad(f"tensor '{name[:40]}' has the unknown dtype {str(dtype)[:20]!r}")
        if not isinstance(shape, list) or len(shape) > 8 or not all(
                isinstance(s, int) and not isinstance(s, bool) and 0 <= s for s in shape):
            raise bad(f"tensor '{name[:40]}' has a bad shape")
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(
                isinstance(o, int) and not isinstance(o, bool) for o in offsets)):
            raise bad(f"tensor '{name[:40]}' has bad data offsets")
        begin, end = offsets
        count = math.prod(shape)  # Python integers: a product of huge sides cannot wrap
        if not 0 <= begin <= end <= data_size or end - begin != count * \
                np.dtype(_DTYPES[dtype]).itemsize:
            raise bad(f"tensor '{name[:40]}' does not fit the file (bytes {begin:,}-{end:,} of "
                      f"{data_size:,}, shape {shape})")
        spans.append((begin, end, name, dtype, shape))
    spans.sort()
    at = 0
    for begin, end, _name, _, _ in spans:
        if begin != at:
            raise bad("its tensors overlap or leave gaps")
        at = end
    if at != data_size:
        raise bad(f"{data_size - at:,} bytes follow the last tensor")
    state = {}
    if not tensors:
        return meta, state
    for begin, end, name, dtype, shape in spans:
        fh.seek(8 + n + begin)
        raw = fh.read(end - begin)
        if len(raw) != end - begin:
            raise bad("it is truncated")
        array = np.frombuffer(raw, dtype=np.dtype(_DTYPES[dtype]).newbyteorder("<"))
        state[name] = array.astype(_DTYPES[dtype]).reshape(shape)
    return meta, state


def _read_torch(p: Path) -> tuple[dict, dict]:
    import pickle
    import zipfile

    import torch

    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ModelFileError(f"{p.name}: refused to load: it holds Python objects other than "
                             "plain tensors, and loading such a file can run code. Only "
                             "decoders saved by this add-on can be loaded.") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError, KeyError,
            IndexError, TypeError, AttributeError) as exc:
        raise ModelFileError(f"{p.name}: cannot read the model file: it is truncated or not a "
                             f"saved decoder ({type(exc).__name__}).") from None
    if not isinstance(blob, dict) or not isinstance(blob.get("meta"), dict) or \
            not isinstance(blob.get("state_dict"), dict):
        raise ModelFileError(f"{p.name}: not a decoder saved by blender_sdf_recon.")
    state = {}
    for name, tensor in blob["state_dict"].items():
        if not isinstance(name, str) or not isinstance(tensor, torch.Tensor):
            raise ModelFileError(f"{p.name}: not a decoder saved by blender_sdf_recon (an "
                                 "entry of its weights is not a tensor).")
        state[name] = tensor.numpy()
    return blob["meta"], state
