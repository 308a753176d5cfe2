"""A seeded mutation fuzzer for every file the add-on reads (tests/core/io/test_fuzz.py runs it).

    python tests/core/io/fuzz_readers.py OUT_DIR --cases 3000 --seed 0 [--per-case 5]
    python tests/core/io/fuzz_readers.py OUT_DIR --writers 200 --seed 0

Valid files of every kind (.pts/.xyz text, ASCII and binary PLY clouds and meshes, OBJ meshes,
LAS, LAZ and E57 scans, .safetensors and .pt decoders, a DeepSDF space file) are mutated: bytes
flipped, inserted, deleted, ranges repeated or cut off, numbers swapped for NaN, huge, negative
or non-numeric tokens, header and list counts rewritten; half the .safetensors cases get a
header that lies instead (tensor shapes whose byte count wraps or overflows, impossible dtypes
and offsets, metadata of another kind or with absurd settings), and most E57 cases are mutated
inside their checksummed pages, which are then sealed again (:func:`mutate_e57`). Each case
must either read (a valid cloud, mesh, decoder or space) or raise the project's error type;
anything else is a failure, saved to OUT_DIR with its traceback. A case that runs longer than
--per-case seconds ends the process (faulthandler), and the address space is capped so that an
unbounded allocation is a MemoryError, i.e. a failure (or, inside lazrs, an abort).
Writes OUT_DIR/summary.json: cases run per kind, outcomes, failures.

``--writers N`` fuzzes the writers instead (see :func:`writers`): N rounds of forked writers of
one output, some killed or stopped at random moments.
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
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # lidar_files, the LAS/E57 writers

from lidar_files import E57Pages  # noqa: E402 - after the path it is found on

TOKENS = [b"nan", b"-nan", b"inf", b"-inf", b"1e309", b"-1", b"0", b"-2147483648",
          b"4294967295", b"99999999999999999999", b"0x10", b"1,5", b"--", b"e", b".", b"+",
          b"\xff\xfe", b"#", b"\t", b"\r", b"\x00", b"1e-400", b"3.4e38", b"  "]


def seeds(tmp: Path) -> list[tuple[str, Path]]:
    """Valid files: (kind, path); kinds: points, mesh, model."""
    from blender_sdf_recon import core
    from blender_sdf_recon.core.data import shapes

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
        from lidar_files import write_e57, write_las
    except ImportError:  # laspy or pye57 missing: the LiDAR readers are not fuzzed
        write_las = None
    if write_las is not None:
        rng = np.random.default_rng(0)
        ints = np.round(p / 1e-4).astype(np.int64)
        rgb = rng.integers(0, 256, (len(p), 3))
        add("points", "f.las", lambda f: write_las(
            f, ints, point_format=3, scales=(1e-4,) * 3, offsets=(5e5, 4e6, 0.0), rgb=rgb,
            intensity=rng.integers(0, 65536, len(p)), classification=np.arange(len(p)) % 3))
        add("points", "g.laz", lambda f: write_las(
            f, ints, version="1.4", point_format=7, scales=(1e-4,) * 3, rgb=rgb * 257,
            normals=n))
        half = len(p) // 2
        add("points", "h.e57", lambda f: write_e57(f, [
            dict(xyz=p[:half], rgb=rgb[:half], intensity=np.ones(half), normals=n[:half],
                 rotation=(0.5, 0.5, 0.5, 0.5), translation=(1.0, 2.0, 3.0)),
            dict(xyz=p[half:], rgb=rgb[half:], intensity=np.ones(len(p) - half),
                 normals=n[half:])]))
        rae = np.column_stack([np.linalg.norm(p, axis=1), np.arctan2(p[:, 1], p[:, 0]),
                               np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))])
        add("points", "i.e57", lambda f: write_e57(f, [dict(
            rae=rae, invalid=np.arange(len(p)) % 9 == 0, rgb=rgb, color_limits=(0, 255))]))
    try:
        import torch  # noqa: F401

        from blender_sdf_recon.core import settings
        from blender_sdf_recon.core.fields import neural

        ns = settings.neural_preset("fast", hidden_dim=16, num_layers=3)
        model = neural.build_decoder(ns)
        trained = neural.Trained(model, np.zeros(3), 1.0, ns, (-np.ones(3), np.ones(3)))
        add("model", "m.safetensors", lambda f: neural.save(trained, f))
        add("model", "m.pt", lambda f: neural.save(trained, f))
        from blender_sdf_recon.core.spaces.deepsdf import model as A

        sdfs = [shapes.sphere(radius=r) for r in (0.4, 0.7)]
        space = A.train_space([A.samples_from_sdf(f, 500, seed=i) for i, f in enumerate(sdfs)],
                              ["a", "b"], A.deepsdf_preset(
                                  "custom", latent_dim=4, hidden_dim=16, num_layers=3,
                                  skip_layer=0, epochs=1, shapes_per_batch=2,
                                  samples_per_shape=64, threads=1))
        add("space", "s.safetensors", lambda f: space.save(f))
    except ImportError:
        pass
    return out


#: what a lying safetensors header may claim (shapes whose byte count wraps or overflows,
#: impossible dtypes and offsets, metadata of another kind or with absurd settings)
HOSTILE_SHAPES = [[2**61, 8], [2**62, 2**62, 2**62], [2**64], [-1, 4], [10**30], [0], [],
                  [1] * 9, [2**31, 2**31], ["4"], [4.0], [True, 4], None, 3, [[4]]]
HOSTILE_DTYPES = ["F64", "I8", "BOOL", "U8", "F16", "X", 7, None, "f32"]
HOSTILE_OFFSETS = [[0, 2**63], [-8, 0], [16, 8], [0.0, 8.0], [0], None, [2**64, 2**64 + 4],
                   [0, 1]]


def lie_in_header(data: bytes, rng: random.Random) -> bytes:
    """A safetensors file whose JSON header says something else about one tensor or the
    metadata; the data after the header is left as it was."""
    if len(data) < 8:
        return data
    n = struct.unpack("<Q", data[:8])[0]
    try:
        header = json.loads(data[8:8 + n])
    except (ValueError, UnicodeDecodeError):
        return data
    if not isinstance(header, dict) or len(header) < 2:
        return data
    names = [k for k in header if k != "__metadata__"]
    what = rng.randrange(5)
    if what == 0 and names:
        header[rng.choice(names)]["shape"] = rng.choice(HOSTILE_SHAPES)
    elif what == 1 and names:
        header[rng.choice(names)]["dtype"] = rng.choice(HOSTILE_DTYPES)
    elif what == 2 and names:
        header[rng.choice(names)]["data_offsets"] = rng.choice(HOSTILE_OFFSETS)
    elif what == 3 and names:  # two tensors swap their descriptions
        a, b = rng.choice(names), rng.choice(names)
        header[a], header[b] = header[b], header[a]
    else:  # the metadata: another kind, version, absurd settings or names
        meta = header.get("__metadata__", {})
        key = next(iter(meta), None)
        if key is None:
            return data
        try:
            inner = json.loads(meta[key])
        except ValueError:
            return data
        field = rng.choice(["kind", "version", "settings", "names", "format", "history"])
        value = rng.choice([None, -1, 2**63, "deepsdf", "imnet", "onet", "sap", [], ["a"] * 3,
                            json.dumps({"latent_dim": 10**9}), json.dumps({"epochs": -1}),
                            "x" * 300, {"nested": [1]}])
        inner[field] = value
        meta[key] = json.dumps(inner)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data[8 + n:]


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


def mutate_e57(data: bytes, rng: random.Random) -> bytes:
    """An E57 file mutated *inside* its checksummed pages: libE57 refuses any page whose
    CRC-32C fails, so plain byte mutations never reach its XML parser or its point decoder.
    The logical bytes are mutated (``lidar_files.E57Pages``), the XML section (most cases:
    counts, limits, names, structure) or the binary sections, then paged again with fresh
    checksums and the header's lengths updated."""
    pages = E57Pages.of(data)
    if pages is None:
        return mutate(data, rng)
    if rng.random() < 0.7:
        pages.xml = mutate(pages.xml, rng)
    else:  # the binary sections, their length kept (the XML's offsets stay right)
        pages.body = mutate(pages.body, rng)
    return pages.bytes()


def read(kind: str, path: Path, case: int):
    from blender_sdf_recon import core

    if kind == "points":
        return core.read_points(path, require_normals=bool(case % 2))
    if kind == "mesh":
        return core.read_mesh(path)
    if kind == "space":
        from blender_sdf_recon.core import spaces

        return spaces.load(path)
    from blender_sdf_recon.core.fields import neural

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
    elif kind == "space":
        _model, space = value
        assert len(space.names) >= 1 and len(set(space.names)) == len(space.names)
        if hasattr(space, "codes"):
            assert space.codes.shape == (len(space.names), space.latent_dim)
            assert np.isfinite(space.codes).all()


# --------------------------------------------------------------------------------------------
# concurrent and killed writers


def _writer_child(target: Path, mesh, repeats: int, grace: float) -> None:
    """A forked writer, as the command line runs: signal handlers installed, ``repeats``
    writes of ``mesh`` to ``target`` with a progress check between them (where the CLI's
    commands check), then exit 0; stopped by a signal: the CLI's exit code."""
    from blender_sdf_recon import core
    from blender_sdf_recon.core import progress
    from blender_sdf_recon.core.io import safeio

    safeio.STOP_GRACE_SECONDS = grace  # a short grace: the interrupt lands inside a write
    safeio.install_signal_handlers()
    code = 0
    try:
        for _ in range(repeats):
            core.write_mesh(target, mesh)
            progress.NullProgress().update()
    except KeyboardInterrupt as exc:
        safeio.remove_live_temporaries()
        code = getattr(exc, "exit_code", 128 + (safeio.stop_signal() or 2))
    except BaseException:  # noqa: BLE001 - reported by the exit code
        traceback.print_exc()
        code = 1
    os._exit(code)


def _collection_child(target: Path, family: str, grace: float) -> None:
    from blender_sdf_recon.core.data import collection
    from blender_sdf_recon.core.errors import SDFReconError
    from blender_sdf_recon.core.io import safeio

    safeio.STOP_GRACE_SECONDS = grace
    safeio.install_signal_handlers()
    code = 0
    try:
        collection.generate(family, 3, 0, target, resolution=24, overwrite=True)
    except KeyboardInterrupt as exc:
        code = getattr(exc, "exit_code", 130)
    except SDFReconError:
        code = 3  # refused: another writer holds the folder
    except BaseException:  # noqa: BLE001
        traceback.print_exc()
        code = 1
    os._exit(code)


def writers(out: Path, rounds: int, rng: random.Random) -> dict:
    """``rounds`` rounds of 2-3 forked writers of one output (a mesh file, or every fifth
    round a collection folder), some killed (SIGKILL), some stopped (SIGTERM, SIGHUP) at a
    random moment. After each round the output must be complete: the old file or one writer's
    whole file (the collection loads and its meshes match their digests), never a mixture; a
    user's ``.part`` beside it untouched; temporaries only of SIGKILLed writers, which the
    next writer's sweep removes."""
    import signal as signals

    from blender_sdf_recon import core
    from blender_sdf_recon.core.data import collection, shapes
    from blender_sdf_recon.core.io import safeio

    meshes = [shapes.reference_mesh("sphere", resolution=r) for r in (24, 32, 40, 48)]
    sizes = {(m.num_vertices, m.num_faces) for m in meshes}
    summary = {"rounds": 0, "writers": 0, "killed": 0, "stopped": 0, "completed": 0,
               "collection_rounds": 0, "failures": []}
    for round_ in range(rounds):
        where = out / f"w{round_}"
        where.mkdir()
        is_collection = round_ % 5 == 4
        target = where / ("coll" if is_collection else "m.ply")
        decoy = where / (target.name + ".part")
        decoy.write_bytes(b"the user's own")
        if is_collection:
            collection.generate("sofa", 2, 1, target, resolution=24)
        elif rng.random() < 0.5:
            core.write_mesh(target, meshes[0])
        children, graces = {}, {}
        for i in range(rng.choice([2, 3])):
            grace = rng.choice([0.0, 0.005, 5.0])
            pid = os.fork()
            if pid == 0:
                if is_collection:
                    _collection_child(target, rng.choice(["chair", "airplane"]), grace)
                _writer_child(target, meshes[1 + i], rng.randint(1, 4), grace)
            children[pid], graces[pid] = None, grace
        time.sleep(rng.random() * (0.3 if is_collection else 0.05))
        for pid in children:
            action = rng.choice(["none", "none", "kill", "term", "hup"])
            sig = {"kill": signals.SIGKILL, "term": signals.SIGTERM,
                   "hup": signals.SIGHUP}.get(action)
            if sig is not None:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            children[pid] = action
        codes = {}
        for pid in children:
            _, status = os.waitpid(pid, 0)
            codes[pid] = os.waitstatus_to_exitcode(status)
        summary["rounds"] += 1
        summary["collection_rounds"] += is_collection
        summary["writers"] += len(children)
        summary["killed"] += sum(a == "kill" for a in children.values())
        summary["stopped"] += sum(a in ("term", "hup") for a in children.values())
        summary["completed"] += sum(c == 0 for c in codes.values())
        problems = []
        allowed = {0, 3, 129, 143} if is_collection else {0, 129, 143}
        signalled = {"kill": -9, "term": -15, "hup": -1}  # before its handlers were installed
        for pid, code in codes.items():
            if code not in allowed and code != signalled.get(children[pid]):
                problems.append(f"writer {pid} ({children[pid]}) exited {code}")
        if decoy.read_bytes() != b"the user's own":
            problems.append("the user's .part file changed")
        try:
            if is_collection:
                coll = collection.load(target)
                for name in coll.names:
                    collection.checked_sha256(coll, name)
                if set(p.name for p in target.iterdir()) != {"collection.json"} | {
                        f"{n}.ply" for n in coll.names}:
                    problems.append("the collection folder holds a mixture")
            elif target.exists():
                mesh = core.read_mesh(target)
                if (mesh.num_vertices, mesh.num_faces) not in sizes:
                    problems.append("the output is none of the writers' meshes")
        except Exception as exc:  # noqa: BLE001 - the finding
            problems.append(f"the output is damaged: {type(exc).__name__}: {exc}")
        left = [p.name for p in where.iterdir() if p.name not in (target.name, decoy.name)]
        # a writer stopped at its next check cleans up; one interrupted wherever it is (no
        # grace: the second-signal path) may leave debris like a SIGKILL, which the next
        # writer must clear (checked below)
        hard = any(a == "kill" or (a in ("term", "hup") and graces[pid] < 1)
                   for pid, a in children.items())
        if left:
            summary["debris_rounds"] = summary.get("debris_rounds", 0) + 1
            if not hard:
                problems.append(f"debris without a SIGKILL or a hard interrupt: {left}")
        if is_collection:
            collection.generate("sofa", 2, 2, target, resolution=24, overwrite=True)
        else:
            safeio.sweep(where, min_age=0)
        left = [p.name for p in where.iterdir() if p.name not in (target.name, decoy.name)]
        if left:
            problems.append(f"debris the next writer did not clear: {left}")
        if problems:
            summary["failures"].append({"round": round_, "collection": is_collection,
                                        "children": list(children.values()),
                                        "codes": list(codes.values()), "problems": problems})
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--cases", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--per-case", type=float, default=5.0)
    parser.add_argument("--memory-gb", type=float, default=3.0)
    parser.add_argument("--writers", type=int, default=0, help="instead of the readers: this "
                        "many rounds of concurrent and killed writers")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.writers:
        summary = writers(out, args.writers, random.Random(args.seed))
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps({k: v for k, v in summary.items() if k != "failures"} |
                         {"failures": len(summary["failures"])}))
        return 0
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
        data = seed_path.read_bytes()
        if seed_path.suffix == ".safetensors" and rng.random() < 0.5:
            data = lie_in_header(data, rng)
            if rng.random() < 0.3:
                data = mutate(data, rng)
        elif seed_path.suffix == ".e57" and rng.random() < 0.7:
            data = mutate_e57(data, rng)
        else:
            data = mutate(data, rng)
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
