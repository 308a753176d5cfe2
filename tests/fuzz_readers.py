"""A seeded mutation fuzzer for every file the add-on reads (tests/test_fuzz.py runs it).

    python tests/fuzz_readers.py OUT_DIR --cases 3000 --seed 0 [--per-case 5]

Valid files of every kind (.pts/.xyz text, ASCII and binary PLY clouds and meshes, OBJ meshes,
.safetensors and .pt decoders) are mutated: bytes flipped, inserted, deleted, ranges repeated
or cut off, numbers swapped for NaN, huge, negative or non-numeric tokens, header and list
counts rewritten. Each case must either read (a valid cloud, mesh or decoder) or raise the
project's error type; anything else is a failure, saved to OUT_DIR with its traceback. A case
that runs longer than --per-case seconds ends the process (faulthandler), and the address
space is capped so that an unbounded allocation is a MemoryError, i.e. a failure.
Writes OUT_DIR/summary.json: cases run per kind, outcomes, failures.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import random
import re
import resource
import struct
import sys
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TOKENS = [b"nan", b"-nan", b"inf", b"-inf", b"1e309", b"-1", b"0", b"-2147483648",
          b"4294967295", b"99999999999999999999", b"0x10", b"1,5", b"--", b"e", b".", b"+",
          b"\xff\xfe", b"#", b"\t", b"\r", b"\x00", b"1e-400", b"3.4e38", b"  "]


def seeds(tmp: Path) -> list[tuple[str, Path]]:
    """Valid files: (kind, path); kinds: points, mesh, model."""
    from blender_sdf_recon import core
    from blender_sdf_recon.core import shapes

    p, n = shapes.sample("sphere", 60, seed=0)
    out = []

    def add(kind, name, writer):
        path = tmp / name
        writer(path)
        out.append((kind, path))

    add("points", "a.pts", lambda f: core.write_points_text(f, p, n))
    add("points", "b.xyz", lambda f: core.write_points_text(f, p, None))
    add("points", "c.pts", lambda f: f.write_bytes(
        b"# comment\r\n" + b"\r\n".join(b"%g %g %g  %g %g %g # x" % tuple(r)
                                        for r in np.hstack([p, n])) + b"\r\n"))
    add("points", "leica.pts", lambda f: f.write_bytes(
        b"%d\n" % len(p) + b"".join(b"%g %g %g -120 10 20 30\n" % tuple(r) for r in p)))
    add("points", "d.ply", lambda f: core.write_points_ply(f, p, n, binary=True))
    add("points", "e.ply", lambda f: core.write_points_ply(f, p, n, binary=False))
    mesh = shapes.reference_mesh("sphere", resolution=8)
    add("mesh", "m.ply", lambda f: core.write_mesh(f, mesh))
    add("mesh", "m.obj", lambda f: core.write_mesh(f, mesh))
    quads = (b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\n"
             b"property double y\nproperty double z\nelement face 2\n"
             b"property list uchar uint vertex_indices\nproperty uchar flags\nend_header\n"
             + struct.pack(">12d", 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 1)
             + struct.pack(">B4IB", 4, 0, 1, 2, 3, 7) + struct.pack(">B3IB", 3, 0, 2, 3, 1))
    add("mesh", "q.ply", lambda f: f.write_bytes(quads))
    ascii_mesh = (b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                  b"property float y\nproperty float z\nelement face 2\n"
                  b"property list uchar int vertex_indices\nend_header\n"
                  b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n4 0 1 3 2\n")
    add("mesh", "a_mesh.ply", lambda f: f.write_bytes(ascii_mesh))
    try:
        import torch  # noqa: F401

        from blender_sdf_recon.core import neural, settings

        ns = settings.neural_preset("fast", hidden_dim=16, num_layers=3)
        model = neural.build_decoder(ns)
        trained = neural.Trained(model, np.zeros(3), 1.0, ns, (-np.ones(3), np.ones(3)))
        add("model", "m.safetensors", lambda f: neural.save(trained, f))
        add("model", "m.pt", lambda f: neural.save(trained, f))
    except ImportError:
        pass
    return out


def mutate(data: bytes, rng: random.Random) -> bytes:
    data = bytearray(data)
    for _ in range(rng.choice([1, 1, 1, 2, 3, 8])):
        op = rng.randrange(9)
        at = rng.randrange(len(data) + 1)
        if op == 0 and data:  # flip bits
            i = min(at, len(data) - 1)
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1:  # insert bytes
            data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 2:  # delete a range
            del data[at:at + rng.randint(1, 64)]
        elif op == 3:  # truncate
            del data[at:]
        elif op == 4 and data:  # repeat a range
            end = min(len(data), at + rng.randint(1, 256))
            data[at:at] = data[at:end] * rng.randint(1, 4)
        elif op == 5:  # a hostile token where a number was
            numbers = [m.span() for m in re.finditer(rb"-?\d+(\.\d+)?(e-?\d+)?", bytes(data))]
            if numbers:
                a, b = rng.choice(numbers)
                data[a:b] = rng.choice(TOKENS)
        elif op == 6:  # a header count rewritten
            text = bytes(data)
            counts = [m.span(1) for m in re.finditer(rb"element \w+ (\d+)", text)]
            if counts:
                a, b = rng.choice(counts)
                data[a:b] = str(rng.choice([-1, 0, 1, 2**31 - 1, 2**63, 10**30,
                                            rng.randint(0, 200)])).encode()
        elif op == 7 and len(data) > 8:  # a binary integer rewritten (list counts, lengths)
            i = rng.randrange(0, len(data) - 4)
            data[i:i + 4] = struct.pack("<i", rng.choice([-1, 0, 2**31 - 1, 65535, 3, 4]))
        elif op == 8:  # the safetensors header length
            if len(data) >= 8:
                data[:8] = struct.pack("<Q", rng.choice([0, 1, 2**63, len(data), 16 << 20,
                                                         rng.randrange(len(data) + 64)]))
    return bytes(data)


def read(kind: str, path: Path, case: int):
    from blender_sdf_recon import core

    if kind == "points":
        return core.read_points(path, require_normals=bool(case % 2))
    if kind == "mesh":
        return core.read_mesh(path)
    from blender_sdf_recon.core import neural

    return neural.load(path)


def check(kind: str, value) -> None:
    """A read that succeeded must have produced a valid object."""
    if kind == "points":
        assert value.points.ndim == 2 and value.points.shape[1] == 3 and len(value.points) >= 4
        assert np.isfinite(value.points).all()
        if value.normals is not None:
            assert value.normals.shape == value.points.shape
            assert np.allclose(np.linalg.norm(value.normals, axis=1), 1.0)
    elif kind == "mesh":
        assert np.isfinite(value.vertices).all()
        if value.num_faces:
            assert value.faces.min() >= 0 and value.faces.max() < value.num_vertices


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--cases", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--per-case", type=float, default=5.0)
    parser.add_argument("--memory-gb", type=float, default=3.0)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from blender_sdf_recon.core.errors import SDFReconError

    pool = seeds(out)
    # after the imports (torch reserves address space when it loads)
    limit = int(args.memory_gb * 1024**3)
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))
    rng = random.Random(args.seed)
    summary = {"cases": 0, "by_kind": {}, "read": 0, "refused": 0, "failures": []}
    current = out / "current_case"
    for case in range(args.cases):
        kind, seed_path = pool[case % len(pool)]
        data = mutate(seed_path.read_bytes(), rng)
        path = out / f"case{seed_path.suffix}"
        path.write_bytes(data)
        current.write_text(json.dumps({"case": case, "kind": kind, "seed": seed_path.name}))
        faulthandler.dump_traceback_later(args.per_case, exit=True)
        try:
            value = read(kind, path, case)
            check(kind, value)
            summary["read"] += 1
        except SDFReconError:
            summary["refused"] += 1
        except BaseException as exc:  # noqa: BLE001 - every other outcome is the finding
            keep = out / f"failure_{case}{seed_path.suffix}"
            keep.write_bytes(data)
            summary["failures"].append({"case": case, "kind": kind, "seed": seed_path.name,
                                        "file": keep.name, "error": f"{type(exc).__name__}: "
                                        f"{str(exc)[:200]}",
                                        "traceback": traceback.format_exc()[-1500:]})
        finally:
            faulthandler.cancel_dump_traceback_later()
        summary["cases"] += 1
        summary["by_kind"][kind] = summary["by_kind"].get(kind, 0) + 1
    current.unlink(missing_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"} |
                     {"failures": len(summary["failures"])}))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
