"""Procedural shape families for learned shape spaces: sofas, chairs, tables and airplanes.

Each family turns a seed into a few dozen design parameters (proportions, styles, counts), the
parameters into primitive solids (rounded boxes, capsules, cylinders, ellipsoids, round cones and
extruded convex polygons), and their union into a closed triangle mesh by marching cubes. That
mesh is the ground truth from then on: the analytic field of :func:`sdf` is kept for tests and
for reading, distances and signs of training samples are taken to the mesh.

Frames and units:

* The *design frame* is in metres, z up; sofas, chairs and tables have x across and face -y;
  airplanes (fuselage length 1) have the nose at +x and the span along y.
* The returned mesh is in the *normalised frame*: ``x_n = (x_design - centre) * scale``, with
  ``centre`` the centre of the marching-cubes mesh's bounding box and ``scale`` chosen so that
  the vertex farthest from ``centre`` lies at radius :data:`UNIT_RADIUS` (a little under 1, so
  that the unit sphere holds the shape with a margin). Both are stored in the parameters under
  ``"normalisation"``.
* Signed distances are negative inside.

Every primitive is kept at least :data:`MIN_VOXELS` grid cells thick at the requested
resolution (thinner parts are thickened, deterministically), so that marching cubes neither
perforates nor drops a thin leg or wing; for prisms (wings, fins) that floor is on the
extrusion, their outline keeps its designed chords. Hollows sealed off inside the union (creases
between touching cushions, say) are filled before meshing, so the mesh is the outer surface
only (and, since every family's parts overlap, one closed component). A shape whose surface
would need more than ``max_faces`` triangles at the asked resolution is meshed on a coarser
grid, so meshes stay small enough for many distance queries. The same seed gives the same mesh
bit for bit on one machine (numpy and scikit-image are deterministic on CPU); different seeds
give different parameters, hence different shapes.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import numpy as np

from ..errors import SDFReconError
from ..meshing.frame import unit_sphere
from ..meshing.mesh import Mesh

FAMILIES = ("sofa", "chair", "table", "airplane")
#: marching-cubes cells along the longest side of the shape's bounding box
DEFAULT_RESOLUTION = 128
#: at most this many triangles: a shape whose surface would need more is meshed coarser
DEFAULT_MAX_FACES = 40_000
#: the grid is held in float64 (about 8 bytes times (resolution + 7)^3 at most)
MIN_RESOLUTION, MAX_RESOLUTION = 24, 320
#: the radius of the farthest vertex after normalisation
UNIT_RADIUS = 0.97
#: the thinnest a part may be, in grid cells
MIN_VOXELS = 2.5
#: grid cells of empty space around the shape (and the band in which part fields are exact)
_PAD_VOXELS = 3
_BAND_VOXELS = 4.0
#: grid values this close to 0 (in cells) are pushed off it so that no triangle degenerates
_OFF_ZERO = 1e-3
#: grid points evaluated at a time
_CHUNK_POINTS = 1 << 20
#: bumped whenever a change of this module changes the mesh made from a seed
GENERATOR_VERSION = 1

Field = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------------------------
# primitives: plain dicts (JSON-serialisable), one evaluator and one bounding box per kind


def _rotation(degrees) -> np.ndarray:
    """R = Rz @ Ry @ Rx for Euler angles in degrees; local = (p - centre) @ R."""
    rx, ry, rz = (math.radians(float(a)) for a in degrees)
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def box(centre, half, rounding=0.0, rot=(0.0, 0.0, 0.0)) -> dict:
    """A box of half extents ``half`` with edges rounded by ``rounding``, rotated by ``rot``
    (Euler degrees about x, then y, then z) about its centre."""
    return {"kind": "box", "centre": list(map(float, centre)), "half": list(map(float, half)),
            "round": float(rounding), "rot": list(map(float, rot))}


def capsule(a, b, radius) -> dict:
    return {"kind": "capsule", "a": list(map(float, a)), "b": list(map(float, b)),
            "radius": float(radius)}


def cylinder(a, b, radius, rounding=0.0) -> dict:
    """A capped cylinder from ``a`` to ``b`` with its rim rounded by ``rounding``."""
    return {"kind": "cylinder", "a": list(map(float, a)), "b": list(map(float, b)),
            "radius": float(radius), "round": float(rounding)}


def ellipsoid(centre, radii, rot=(0.0, 0.0, 0.0)) -> dict:
    return {"kind": "ellipsoid", "centre": list(map(float, centre)),
            "radii": list(map(float, radii)), "rot": list(map(float, rot))}


def cone(a, b, ra, rb) -> dict:
    """A round cone: spheres of radius ``ra`` at ``a`` and ``rb`` at ``b`` and their hull."""
    return {"kind": "cone", "a": list(map(float, a)), "b": list(map(float, b)),
            "ra": float(ra), "rb": float(rb)}


def prism(centre, polygon, half_thickness, rounding=0.0, rot=(0.0, 0.0, 0.0)) -> dict:
    """A convex polygon (counter-clockwise (u, v) corners in the local x-y plane) extruded by
    ``half_thickness`` along local z, edges rounded by ``rounding``; wings, fins, tapered
    panels."""
    return {"kind": "prism", "centre": list(map(float, centre)),
            "polygon": [[float(u), float(v)] for u, v in polygon],
            "half": float(half_thickness), "round": float(rounding),
            "rot": list(map(float, rot))}


def _length(q: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", q, q))


def _box_field(part, p):
    r = part["round"]
    q = np.abs((p - part["centre"]) @ _rotation(part["rot"])) - (np.asarray(part["half"]) - r)
    return _length(np.maximum(q, 0.0)) + np.minimum(q.max(axis=1), 0.0) - r


def _capsule_field(part, p):
    a, b = np.asarray(part["a"]), np.asarray(part["b"])
    ab = b - a
    t = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return _length(p - a - t[:, None] * ab) - part["radius"]


def _cylinder_field(part, p):
    a, b = np.asarray(part["a"]), np.asarray(part["b"])
    length = float(np.linalg.norm(b - a))
    axis = (b - a) / length
    r = part["round"]
    pa = p - a
    along = pa @ axis
    radial = _length(pa - along[:, None] * axis)
    dx = radial - (part["radius"] - r)
    dy = np.abs(along - 0.5 * length) - (0.5 * length - r)
    return (np.minimum(np.maximum(dx, dy), 0.0)
            + np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0)) - r)


def _ellipsoid_field(part, p):
    # a bound, not the exact distance (the exact one needs a quartic): right sign, and within
    # a few per cent of the distance near the surface, which is all marching cubes uses
    radii = np.asarray(part["radii"])
    q = (p - part["centre"]) @ _rotation(part["rot"])
    k0 = _length(q / radii)
    k1 = _length(q / (radii * radii))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = k0 * (k0 - 1.0) / k1
    return np.where(k1 > 0, d, -radii.min())


def _cone_field(part, p):
    # Inigo Quilez's exact round cone
    a, b = np.asarray(part["a"]), np.asarray(part["b"])
    r1, r2 = part["ra"], part["rb"]
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    xv = pa * l2 - y[:, None] * ba
    x2 = np.einsum("ij,ij->i", xv, xv)
    y2 = y * y * l2
    z2 = z * z * l2
    k = math.copysign(1.0, rr) * rr * rr * x2
    out = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - r1
    tip = np.sign(z) * a2 * z2 > k
    out = np.where(tip, np.sqrt(x2 + z2) * il2 - r2, out)
    base = np.sign(y) * a2 * y2 < k
    return np.where(base, np.sqrt(x2 + y2) * il2 - r1, out)


def _polygon_field(polygon: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exact signed distance to a convex counter-clockwise polygon in 2D."""
    best = np.full(u.shape, np.inf)
    inside = np.ones(u.shape, dtype=bool)
    n = len(polygon)
    for i in range(n):
        (x0, y0), (x1, y1) = polygon[i], polygon[(i + 1) % n]
        ex, ey = x1 - x0, y1 - y0
        wx, wy = u - x0, v - y0
        t = np.clip((wx * ex + wy * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        best = np.minimum(best, np.hypot(wx - t * ex, wy - t * ey))
        inside &= ex * wy - ey * wx >= 0.0
    return np.where(inside, -best, best)


def _prism_field(part, p):
    r = part["round"]
    q = (p - part["centre"]) @ _rotation(part["rot"])
    d2 = _polygon_field(np.asarray(part["polygon"]), q[:, 0], q[:, 1]) + r
    dz = np.abs(q[:, 2]) - (part["half"] - r)
    return (np.minimum(np.maximum(d2, dz), 0.0)
            + np.hypot(np.maximum(d2, 0.0), np.maximum(dz, 0.0)) - r)


_FIELDS = {"box": _box_field, "capsule": _capsule_field, "cylinder": _cylinder_field,
           "ellipsoid": _ellipsoid_field, "cone": _cone_field, "prism": _prism_field}


def _bounds(part) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box that surely contains the part."""
    kind = part["kind"]
    if kind in ("box", "ellipsoid", "prism"):
        c = np.asarray(part["centre"])
        if kind == "prism":
            poly = np.asarray(part["polygon"])
            lo2, hi2 = poly.min(axis=0), poly.max(axis=0)
            mid = np.array([*(lo2 + hi2) / 2, 0.0])
            half = np.array([*(hi2 - lo2) / 2, part["half"]])
            rot = _rotation(part["rot"])
            c = c + rot @ mid
        else:
            half = np.asarray(part["half"] if kind == "box" else part["radii"])
            rot = _rotation(part["rot"])
        extent = np.abs(rot) @ half
        return c - extent, c + extent
    a, b = np.asarray(part["a"]), np.asarray(part["b"])
    r = max(part["ra"], part["rb"]) if kind == "cone" else part["radius"]
    return np.minimum(a, b) - r, np.maximum(a, b) + r


def _thicken(part, least: float) -> dict:
    """The part with every dimension at least ``least`` thick (rounding kept below half of the
    thinnest dimension)."""
    part = dict(part)
    half = least / 2.0
    kind = part["kind"]
    if kind == "box":
        part["half"] = [max(h, half) for h in part["half"]]
        part["round"] = min(part["round"], 0.45 * min(part["half"]))
    elif kind == "capsule":
        part["radius"] = max(part["radius"], half)
    elif kind == "cylinder":
        part["radius"] = max(part["radius"], half)
        length = float(np.linalg.norm(np.subtract(part["b"], part["a"])))
        if length < least:
            axis = np.subtract(part["b"], part["a"]) / max(length, 1e-12)
            mid = (np.asarray(part["a"]) + part["b"]) / 2
            part["a"] = list(mid - axis * half)
            part["b"] = list(mid + axis * half)
            length = least
        part["round"] = min(part["round"], 0.45 * min(part["radius"], length / 2))
    elif kind == "ellipsoid":
        part["radii"] = [max(r, half) for r in part["radii"]]
    elif kind == "cone":
        part["ra"], part["rb"] = max(part["ra"], half), max(part["rb"], half)
    elif kind == "prism":
        part["half"] = max(part["half"], half)
        part["round"] = min(part["round"], 0.45 * part["half"])
    return part


def union_field(parts: list[dict]) -> Field:
    """The union (minimum) of the parts' fields: design-frame points (N, 3) -> (N,)."""
    def field(p):
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(p), np.inf)
        for part in parts:
            np.minimum(out, _FIELDS[part["kind"]](part, p), out=out)
        return out
    return field


# --------------------------------------------------------------------------------------------
# the families: seed -> parameters (draw), parameters -> parts (build)


def _mirror(parts: list[dict], axis: int = 0) -> list[dict]:
    """The parts mirrored across the plane ``x[axis] = 0`` (left/right pieces). Only for parts
    symmetric in their own frame (not prisms, whose polygon would have to be mirrored too)."""
    out = []
    for part in parts:
        if part["kind"] == "prism":
            raise ValueError("mirror a prism by mirroring its polygon")
        m = dict(part)
        for key in ("centre", "a", "b"):
            if key in m:
                m[key] = list(m[key])
                m[key][axis] = -m[key][axis]
        if "rot" in m:  # a mirror flips the sense of rotations about the two other axes
            m["rot"] = [a if i == axis else -a for i, a in enumerate(m["rot"])]
        out.append(m)
    return out


def _draw_sofa(rng: np.random.Generator) -> dict:
    width = rng.uniform(1.5, 2.6)
    depth = rng.uniform(0.78, 1.05)
    base = str(rng.choice(["legs", "legs", "plinth"]))
    leg_height = rng.uniform(0.07, 0.2) if base == "legs" else rng.uniform(0.03, 0.07)
    seat_height = rng.uniform(0.4, 0.5)
    arm_style = str(rng.choice(["box", "roll", "open", "slim"]))
    arm_width = rng.uniform(0.05, 0.08) if arm_style == "slim" else rng.uniform(0.12, 0.26)
    seats = int(rng.choice([1, 2, 3] if width > 1.9 else [1, 2]))
    return {
        "width": width, "depth": depth, "base": base, "leg_height": leg_height,
        "leg_shape": str(rng.choice(["cylinder", "box", "taper"])),
        "leg_radius": rng.uniform(0.02, 0.04), "leg_inset": rng.uniform(0.03, 0.1),
        "middle_legs": bool(width > 2.1 and rng.random() < 0.6),
        "seat_height": seat_height, "cushion_thickness": rng.uniform(0.1, 0.17),
        "arm_style": arm_style, "arm_width": arm_width,
        "arm_height": seat_height + rng.uniform(0.12, 0.3),
        "back_height": rng.uniform(0.72, 1.0), "back_thickness": rng.uniform(0.14, 0.26),
        "back_tilt": rng.uniform(0.0, 12.0), "seat_cushions": seats,
        "back_cushions": bool(rng.random() < 0.6),
        "back_cushion_thickness": rng.uniform(0.1, 0.18),
        "roundness": rng.uniform(0.01, 0.05),
    }


def _build_sofa(p: dict) -> list[dict]:
    w, d = p["width"], p["depth"]
    aw, rnd = p["arm_width"], p["roundness"]
    lh = p["leg_height"]
    open_arms = p["arm_style"] == "open"
    base_top = max(p["seat_height"] - p["cushion_thickness"], lh + 0.1)
    inner = w / 2 - aw  # half of the width between the arms
    parts = []
    base_half_x = inner if open_arms else w / 2
    floor = lh  # the underside of the base: on legs, or on a recessed plinth
    parts.append(box((0, 0, (floor + base_top) / 2),
                     (base_half_x, d / 2, (base_top - floor) / 2), rnd))
    if p["base"] == "plinth":
        parts.append(box((0, 0, (lh + 0.01) / 2), (base_half_x - 0.05, d / 2 - 0.05,
                                                   (lh + 0.01) / 2), 0.005))
    # back: a slab leaning backwards by back_tilt, its foot on the base
    bt, bh = p["back_thickness"], p["back_height"]
    tilt = p["back_tilt"]
    lean = math.tan(math.radians(tilt)) * (bh - floor) / 2
    parts.append(box((0, d / 2 - bt / 2 + lean, (floor + bh) / 2),
                     (w / 2, bt / 2, (bh - floor) / 2), rnd, rot=(-tilt, 0, 0)))
    # arms
    ah = p["arm_height"]
    arm = []
    x_mid = w / 2 - aw / 2
    if p["arm_style"] in ("box", "slim"):
        arm.append(box((x_mid, 0, (floor + ah) / 2), (aw / 2, d / 2, (ah - floor) / 2), rnd))
    elif p["arm_style"] == "roll":
        roll = 0.6 * aw
        arm.append(box((x_mid, 0, (floor + ah - roll) / 2),
                       (aw / 2, d / 2, (ah - roll - floor) / 2), rnd))
        arm.append(capsule((x_mid + 0.1 * aw, -d / 2 + roll, ah - roll),
                           (x_mid + 0.1 * aw, d / 2 - roll, ah - roll), roll))
    else:  # open: a rail on a front and a back post, an opening under it
        post = min(0.12, d / 5)
        rail = 0.08
        for y in (-d / 2 + post / 2, d / 2 - post / 2):
            arm.append(box((x_mid, y, ah / 2), (aw / 2, post / 2, ah / 2), rnd))
        arm.append(box((x_mid, 0, ah - rail / 2), (aw / 2, d / 2, rail / 2), rnd))
    parts += arm + _mirror(arm)
    # seat and back cushions between the arms
    n = p["seat_cushions"]
    cw = 2 * inner / n
    ct = p["seat_height"] - base_top + 0.01
    bct = p["back_cushion_thickness"]
    for i in range(n):
        x = -inner + (i + 0.5) * cw
        front, back = -d / 2 + 0.02, d / 2 - bt
        parts.append(box((x, (front + back) / 2, base_top - 0.01 + ct / 2),
                         (cw / 2, (back - front) / 2, ct / 2), min(0.35 * ct, 0.05)))
        if p["back_cushions"]:
            top = min(bh - 0.05, p["seat_height"] + 0.5)
            hgt = top - p["seat_height"]
            z = p["seat_height"] + hgt / 2
            y = d / 2 - bt - bct / 2 + 0.03 + math.tan(math.radians(tilt)) * (z - floor)
            parts.append(box((x, y, z), (cw / 2, bct / 2, hgt / 2), min(0.35 * bct, 0.05),
                             rot=(-tilt, 0, 0)))
    # legs
    if p["base"] == "legs":
        r = p["leg_radius"]
        xs = [base_half_x - p["leg_inset"]]
        if p["middle_legs"]:
            xs.append(0.0)
        if open_arms:  # the posts carry the outer corners; legs under the inner base
            xs = [inner - p["leg_inset"]] + ([0.0] if p["middle_legs"] else [])
        for x in xs:
            for sx in ((-1, 1) if x else (1,)):
                for y in (-d / 2 + p["leg_inset"], d / 2 - p["leg_inset"]):
                    top = (sx * x, y, lh + 0.02)
                    foot = (sx * x, y, 0.0)
                    if p["leg_shape"] == "cylinder":
                        parts.append(cylinder(foot, top, r, 0.3 * r))
                    elif p["leg_shape"] == "box":
                        parts.append(box((sx * x, y, (lh + 0.02) / 2), (r, r, (lh + 0.02) / 2),
                                         0.3 * r))
                    else:
                        parts.append(cone((sx * x, y, 0.6 * r), top, 0.6 * r, r))
    return parts


def _draw_chair(rng: np.random.Generator) -> dict:
    legs = str(rng.choice(["four", "four", "four", "pedestal", "sled"]))
    return {
        "seat_width": rng.uniform(0.4, 0.6), "seat_depth": rng.uniform(0.38, 0.55),
        "seat_thickness": rng.uniform(0.025, 0.07), "seat_height": rng.uniform(0.4, 0.5),
        "seat_shape": str(rng.choice(["square", "square", "round"])),
        "legs": legs, "leg_shape": str(rng.choice(["cylinder", "box"])),
        "leg_radius": rng.uniform(0.015, 0.03), "leg_splay": rng.uniform(0.0, 0.06),
        "stretchers": bool(legs == "four" and rng.random() < 0.5),
        "stretcher_height": rng.uniform(0.1, 0.22),
        "back": str(rng.choice(["panel", "slats", "spindles", "frame"])),
        "back_height": rng.uniform(0.3, 0.55), "back_thickness": rng.uniform(0.02, 0.05),
        "back_tilt": rng.uniform(0.0, 15.0), "back_bars": int(rng.integers(2, 6)),
        "arms": bool(rng.random() < 0.35), "arm_height": rng.uniform(0.18, 0.26),
        "roundness": rng.uniform(0.003, 0.015),
    }


def _build_chair(p: dict) -> list[dict]:
    sw, sd, st, sh = p["seat_width"], p["seat_depth"], p["seat_thickness"], p["seat_height"]
    r, rnd = p["leg_radius"], p["roundness"]
    parts = []
    if p["seat_shape"] == "round":
        parts.append(cylinder((0, 0, sh - st), (0, 0, sh), max(sw, sd) / 2, 0.4 * st))
    else:
        parts.append(box((0, 0, sh - st / 2), (sw / 2, sd / 2, st / 2), max(rnd, 0.3 * st)))
    if p["seat_shape"] == "round":
        corner_x, corner_y = 0.7 * sw / 2, 0.7 * sd / 2
    else:
        corner_x, corner_y = sw / 2 - r - 0.01, sd / 2 - r - 0.01
    leg = []
    if p["legs"] == "four":
        splay = p["leg_splay"]
        for y in (-corner_y, corner_y):
            top = (corner_x, y, sh - st / 2)
            foot = (corner_x + splay, y + math.copysign(splay, y), 0.0)
            if p["leg_shape"] == "cylinder":
                leg.append(cylinder(foot, top, r, 0.3 * r))
            else:
                leg.append(capsule((foot[0], foot[1], r), top, r))
        if p["stretchers"]:
            z = p["stretcher_height"]
            f = z / (sh - st / 2)  # where along the splayed leg the stretcher meets it
            x = corner_x + splay * (1 - f)
            yy = corner_y + splay * (1 - f)
            leg.append(capsule((x, -yy, z), (x, yy, z), 0.6 * r))
            parts.append(capsule((-x, 0, z), (x, 0, z), 0.6 * r))
    elif p["legs"] == "pedestal":
        column = max(0.025, 1.5 * r)
        parts.append(cylinder((0, 0, 0.06), (0, 0, sh - st / 2), column, 0.2 * column))
        for i in range(5):
            a = 2 * math.pi * i / 5 + math.pi / 2
            end = (0.3 * math.cos(a), 0.3 * math.sin(a), 0.04)
            parts.append(capsule((0, 0, 0.07), end, 0.025))
            parts.append(ellipsoid((end[0], end[1], 0.03), (0.03, 0.03, 0.03)))
    else:  # sled: a floor runner and two uprights per side
        for y in (-corner_y, corner_y):
            leg.append(capsule((corner_x, y, r), (corner_x, y, sh - st / 2), r))
        leg.append(capsule((corner_x, -corner_y - 0.04, r), (corner_x, corner_y + 0.02, r), r))
    parts += leg + _mirror(leg)
    # back, leaning backwards by back_tilt about its foot at the rear of the seat
    tilt = math.radians(p["back_tilt"])
    bh, bt = p["back_height"], p["back_thickness"]
    y0 = sd / 2 - bt / 2

    def up(z):  # the point at height z above the seat on the leaning back plane
        return (y0 + math.sin(tilt) * z, sh + math.cos(tilt) * z)

    back_half_w = (0.7 if p["seat_shape"] == "round" else 1.0) * sw / 2
    post_x = back_half_w - r
    if p["back"] == "panel":
        y, z = up(bh / 2 - st / 2)
        parts.append(box((0, y, z), (back_half_w, bt / 2, (bh + st) / 2), max(rnd, 0.3 * bt),
                         rot=(-p["back_tilt"], 0, 0)))
    else:
        foot, head = up(-st), up(bh)
        for x in (-post_x, post_x):
            parts.append(capsule((x, foot[0], foot[1]), (x, head[0], head[1]), r))
        n = p["back_bars"]
        if p["back"] in ("slats", "frame"):
            heights = np.linspace(0.35, 1.0, n if p["back"] == "slats" else 2) * bh
            slat = max(0.025, 0.2 * bh / n)
            for zz in heights:
                y, z = up(float(zz) - slat / 2)
                parts.append(box((0, y, z), (post_x, bt / 2, slat / 2), 0.3 * bt,
                                 rot=(-p["back_tilt"], 0, 0)))
        else:  # spindles under a top rail
            y, z = up(bh - 0.03)
            parts.append(box((0, y, z), (post_x, bt / 2, 0.03), 0.3 * bt,
                             rot=(-p["back_tilt"], 0, 0)))
            low, high = up(0.0), up(bh - 0.03)
            for x in np.linspace(-post_x, post_x, n + 2)[1:-1]:
                parts.append(capsule((x, low[0], low[1]), (x, high[0], high[1]), 0.6 * r))
    if p["arms"]:
        az = sh + p["arm_height"]
        ay, _ = up(p["arm_height"])
        arm = [capsule((post_x, -sd / 2 + 0.04, sh - st / 2), (post_x, -sd / 2 + 0.04, az), r),
               capsule((post_x, -sd / 2 + 0.02, az), (post_x, ay, az), 1.3 * r)]
        parts += arm + _mirror(arm)
    return parts


def _draw_table(rng: np.random.Generator) -> dict:
    top = str(rng.choice(["rect", "rect", "round"]))
    kind = str(rng.choice(["dining", "dining", "coffee"]))
    length = rng.uniform(0.8, 2.0)
    legs = str(rng.choice(["four", "four", "pedestal", "trestle"] if top == "rect"
                          else ["four", "pedestal", "pedestal"]))
    return {
        "top": top, "kind": kind, "length": length,
        "width": rng.uniform(0.5, min(1.0, length)), "radius": rng.uniform(0.35, 0.7),
        "top_thickness": rng.uniform(0.02, 0.06),
        "height": rng.uniform(0.7, 0.78) if kind == "dining" else rng.uniform(0.35, 0.5),
        "legs": legs, "leg_shape": str(rng.choice(["cylinder", "box"])),
        "leg_radius": rng.uniform(0.02, 0.045), "leg_inset": rng.uniform(0.03, 0.12),
        "apron": bool(rng.random() < 0.5), "apron_height": rng.uniform(0.05, 0.11),
        "shelf": bool(legs == "four" and rng.random() < 0.3),
        "shelf_height": rng.uniform(0.1, 0.25),
        "column_radius": rng.uniform(0.04, 0.09), "foot": str(rng.choice(["disk", "cross"])),
        "roundness": rng.uniform(0.003, 0.02),
    }


def _build_table(p: dict) -> list[dict]:
    h, tt, r, rnd = p["height"], p["top_thickness"], p["leg_radius"], p["roundness"]
    under = h - tt
    parts = []
    if p["top"] == "round":
        half_x = half_y = p["radius"]
        parts.append(cylinder((0, 0, under), (0, 0, h), p["radius"], min(rnd, 0.4 * tt)))
        corner = (p["radius"] - p["leg_inset"] - r) / math.sqrt(2)
        cx, cy = corner, corner
    else:
        half_x, half_y = p["length"] / 2, p["width"] / 2
        parts.append(box((0, 0, h - tt / 2), (half_x, half_y, tt / 2), min(rnd, 0.4 * tt)))
        cx, cy = half_x - p["leg_inset"] - r, half_y - p["leg_inset"] - r
    legs = p["legs"]
    if legs == "four":
        for sx in (-1, 1):
            for sy in (-1, 1):
                if p["leg_shape"] == "cylinder":
                    parts.append(cylinder((sx * cx, sy * cy, 0), (sx * cx, sy * cy, under + 0.01),
                                          r, 0.2 * r))
                else:
                    parts.append(box((sx * cx, sy * cy, under / 2 + 0.005),
                                     (r, r, under / 2 + 0.005), 0.2 * r))
        if p["apron"]:
            ah = min(p["apron_height"], 0.4 * under)
            z = under - ah / 2 + 0.005
            if p["top"] == "round":
                for sx in (-1, 1):
                    parts.append(box((sx * cx, 0, z), (0.6 * r, cy, ah / 2), 0.005))
                    parts.append(box((0, sx * cy, z), (cx, 0.6 * r, ah / 2), 0.005))
            else:
                for s in (-1, 1):
                    parts.append(box((0, s * cy, z), (cx, 0.6 * r, ah / 2), 0.005))
                    parts.append(box((s * cx, 0, z), (0.6 * r, cy, ah / 2), 0.005))
        if p["shelf"]:
            z = min(p["shelf_height"], 0.5 * under)
            parts.append(box((0, 0, z), (cx + r, cy + r, 0.012), 0.004))
    elif legs == "pedestal":
        column = p["column_radius"]
        xs = [0.0] if p["top"] == "round" or p["length"] < 1.4 else [-0.6 * cx, 0.6 * cx]
        foot = 0.8 * half_y
        for x in xs:
            parts.append(cylinder((x, 0, 0.02), (x, 0, under + 0.01), column, 0.2 * column))
            if p["foot"] == "disk":
                parts.append(cylinder((x, 0, 0), (x, 0, 0.03), foot, 0.01))
            else:
                for a in (45, 135):
                    d = np.array([math.cos(math.radians(a)), math.sin(math.radians(a)), 0])
                    parts.append(capsule(np.array([x, 0, 0.03]) - foot * d,
                                         np.array([x, 0, 0.03]) + foot * d, 0.03))
    else:  # trestle: a panel at each end on a foot, joined by a stretcher
        panel_half_y = 0.6 * half_y
        for sx in (-1, 1):
            parts.append(box((sx * cx, 0, under / 2 + 0.005), (0.025, panel_half_y,
                                                                under / 2 + 0.005), 0.006))
            parts.append(box((sx * cx, 0, 0.025), (0.05, half_y - p["leg_inset"], 0.025), 0.01))
        parts.append(box((0, 0, 0.35 * under), (cx, 0.025, 0.04), 0.008))
    return parts


def _draw_airplane(rng: np.random.Generator) -> dict:
    return {
        "fuselage_radius": rng.uniform(0.045, 0.08), "nose_length": rng.uniform(0.08, 0.16),
        "tail_length": rng.uniform(0.25, 0.4), "tail_rise": rng.uniform(0.0, 0.5),
        "wing_x": rng.uniform(-0.12, 0.1), "wing_z": float(rng.choice([-0.6, 0.0, 0.6])),
        "root_chord": rng.uniform(0.15, 0.28), "taper": rng.uniform(0.25, 0.6),
        "semi_span": rng.uniform(0.35, 0.65), "sweep": rng.uniform(0.0, 38.0),
        "dihedral": rng.uniform(-3.0, 8.0), "wing_thickness": rng.uniform(0.012, 0.025),
        "tail_chord": rng.uniform(0.08, 0.14), "tail_span": rng.uniform(0.12, 0.22),
        "tail_sweep": rng.uniform(10.0, 40.0), "t_tail": bool(rng.random() < 0.25),
        "fin_chord": rng.uniform(0.1, 0.18), "fin_height": rng.uniform(0.12, 0.22),
        "fin_sweep": rng.uniform(25.0, 50.0), "engines": int(rng.choice([0, 2, 2, 4])),
        "engine_radius": rng.uniform(0.025, 0.045), "engine_length": rng.uniform(0.1, 0.18),
    }


def _wing_polygon(root_chord, tip_chord, span, sweep_deg, root_overlap):
    """Counter-clockwise (x, y) corners of a right-hand wing whose root leading edge is at the
    origin, nose at +x, span along +y."""
    back = span * math.tan(math.radians(sweep_deg))
    return [(0.0, -root_overlap), (-root_chord, -root_overlap), (-back - tip_chord, span),
            (-back, span)][::-1]


def _build_airplane(p: dict) -> list[dict]:
    fr = p["fuselage_radius"]
    half_len = 0.5
    nose, tail = p["nose_length"], p["tail_length"]
    rise = p["tail_rise"] * fr
    body_front, body_back = half_len - nose, -half_len + tail
    parts = [
        capsule((body_back, 0, 0), (body_front, 0, 0), fr),
        ellipsoid((body_front, 0, 0), (nose + 0.5 * fr, fr, fr)),
        cone((body_back, 0, 0), (-half_len + 0.3 * fr, 0, rise), fr, 0.3 * fr),
    ]
    t = p["wing_thickness"] / 2
    # main wings
    root_z = p["wing_z"] * fr
    wing = _wing_polygon(p["root_chord"], p["taper"] * p["root_chord"], p["semi_span"],
                         p["sweep"], 0.5 * fr)
    right = prism((p["wing_x"] + p["root_chord"] / 2, 0, root_z), wing, t, 0.6 * t,
                  rot=(p["dihedral"], 0, 0))
    left = dict(right, polygon=[[u, -v] for u, v in wing][::-1], rot=[-p["dihedral"], 0, 0])
    parts += [right, left]
    # vertical fin in the x-z plane
    fin_x = -half_len + 0.3 * fr + p["fin_chord"] + 0.02
    fin = _wing_polygon(p["fin_chord"], 0.45 * p["fin_chord"], p["fin_height"], p["fin_sweep"],
                        0.5 * fr)
    parts.append(prism((fin_x, 0, rise), fin, 0.7 * t, 0.5 * t, rot=(90, 0, 0)))
    # horizontal tail, on the fuselage or on top of the fin
    tail_poly = _wing_polygon(p["tail_chord"], 0.5 * p["tail_chord"], p["tail_span"],
                              p["tail_sweep"], 0.3 * fr)
    if p["t_tail"]:
        back = p["fin_height"] * math.tan(math.radians(p["fin_sweep"]))
        tx, tz = fin_x - back, rise + p["fin_height"] - 0.6 * t
    else:
        tx, tz = fin_x + 0.01, rise
    r_tail = prism((tx, 0, tz), tail_poly, 0.7 * t, 0.5 * t)
    parts += [r_tail, dict(r_tail, polygon=[[u, -v] for u, v in tail_poly][::-1])]
    # engines hung under the wings on pylons
    n = p["engines"]
    er, el = p["engine_radius"], p["engine_length"]
    dihedral = math.radians(p["dihedral"])
    sweep = math.tan(math.radians(p["sweep"]))
    for frac in ((0.35,) if n == 2 else (0.3, 0.6) if n == 4 else ()):
        y = frac * p["semi_span"]
        z_wing = root_z + y * math.tan(dihedral)
        x_le = p["wing_x"] + p["root_chord"] / 2 - y * sweep
        cz = z_wing - t - er - 0.01
        engine = [cylinder((x_le - 0.6 * el, y, cz), (x_le + 0.4 * el, y, cz), er, 0.3 * er),
                  box((x_le - 0.1 * el, y, (cz + z_wing) / 2), (0.25 * el, 0.3 * er,
                                                                 (z_wing - cz) / 2 + 0.5 * t),
                      0.2 * er)]
        parts += engine + _mirror(engine, axis=1)
    return parts


_DRAW = {"sofa": _draw_sofa, "chair": _draw_chair, "table": _draw_table,
         "airplane": _draw_airplane}
_BUILD = {"sofa": _build_sofa, "chair": _build_chair, "table": _build_table,
          "airplane": _build_airplane}


# --------------------------------------------------------------------------------------------
# public API


def check_family(family) -> str:
    if family not in FAMILIES:
        raise SDFReconError(f"unknown shape family {family!r}; choose one of "
                            f"{', '.join(FAMILIES)}.")
    return family


def check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not \
            0 <= int(seed) < 2**63:
        raise SDFReconError(f"the seed must be a whole number from 0 to 2**63 - 1, not {seed!r}.")
    return int(seed)


def check_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not \
            MIN_RESOLUTION <= int(resolution) <= MAX_RESOLUTION:
        raise SDFReconError(f"the shape resolution must be a whole number from {MIN_RESOLUTION} "
                            f"to {MAX_RESOLUTION} cells, not {resolution!r}.")
    return int(resolution)


def parameters(family: str, seed: int, resolution: int = DEFAULT_RESOLUTION) -> dict:
    """The design parameters a seed draws (metres, degrees), before meshing: no
    ``"normalisation"`` yet."""
    family = check_family(family)
    seed = check_seed(seed)
    resolution = check_resolution(resolution)
    # one stream per (family, seed): the family's name keeps sofas and chairs of one seed apart
    rng = np.random.default_rng(np.random.SeedSequence([zlib.crc32(family.encode()), seed]))
    drawn = _DRAW[family](rng)
    params = {"family": family, "seed": seed, "resolution": resolution,
              "generator": GENERATOR_VERSION}
    params.update({k: (float(v) if isinstance(v, float | np.floating) else v)
                   for k, v in drawn.items()})
    return params


def _parts_and_grid(family: str, params: dict):
    """Thickened parts (design frame) and the grid (origin, spacing, shape) they are meshed on."""
    parts = _BUILD[family](params)
    lo = np.min([_bounds(part)[0] for part in parts], axis=0)
    hi = np.max([_bounds(part)[1] for part in parts], axis=0)
    spacing = float((hi - lo).max()) / params["resolution"]
    parts = [_thicken(part, MIN_VOXELS * spacing) for part in parts]
    lo = np.min([_bounds(part)[0] for part in parts], axis=0) - _PAD_VOXELS * spacing
    hi = np.max([_bounds(part)[1] for part in parts], axis=0) + _PAD_VOXELS * spacing
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing).astype(int) + 1)
    return parts, lo, spacing, shape


def parts(family: str, params: dict) -> list[dict]:
    """The primitive solids of a shape (design frame, already thickened to the resolution)."""
    return _parts_and_grid(check_family(family), params)[0]


def sdf(family: str, params: dict) -> Field:
    """The analytic field of a shape in the normalised frame, negative inside. Its sign is
    right everywhere; its value is the exact distance outside the shape where the nearest part
    is a box, capsule, cylinder or round cone, and an estimate elsewhere (too small in
    magnitude inside the union, approximate near ellipsoids and rounded prisms). Needs the
    ``"normalisation"`` that :func:`make` adds to the parameters. Where touching parts leave
    creases narrower than a grid cell, or seal off hollows, the mesh (the ground truth) fills
    them and this field does not."""
    if "normalisation" not in params:
        raise SDFReconError("these shape parameters have no 'normalisation'; use the ones make() "
                            "returns.")
    field = union_field(parts(family, params))
    centre = np.asarray(params["normalisation"]["centre"], dtype=np.float64)
    scale = float(params["normalisation"]["scale"])
    return lambda p: scale * field(np.asarray(p, dtype=np.float64).reshape(-1, 3) / scale
                                   + centre)


def normalise(mesh: Mesh) -> tuple[Mesh, np.ndarray, float]:
    """The mesh moved and scaled into the unit sphere: (mesh, centre, scale) with
    ``x_n = (x - centre) * scale``, ``centre`` the centre of the vertices' bounding box and the
    farthest vertex at radius :data:`UNIT_RADIUS`."""
    centre, radius = unit_sphere(mesh.vertices, "box")
    if not radius > 0:
        raise SDFReconError("the mesh has no extent (all its vertices are at one point).")
    scale = UNIT_RADIUS / radius
    return Mesh((mesh.vertices - centre) * scale, mesh.faces.copy(), dict(mesh.info)), centre, \
        scale


def _fill_voids(volume: np.ndarray, inside: float) -> None:
    """Set to ``inside`` every outside grid point that the outside cannot reach through face
    neighbours: creases between touching parts can seal off hollows that would otherwise
    become small inner shells of the mesh (the shape is the solid as seen from outside)."""
    from scipy import ndimage

    labels, count = ndimage.label(volume > 0)
    if count <= 1:
        return
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0],
             labels[:, :, -1]]
    reached = np.zeros(count + 1, dtype=bool)
    reached[np.unique(np.concatenate([f.ravel() for f in faces]))] = True
    reached[0] = True  # label 0: the inside itself
    volume[~reached[labels]] = inside


def _mesh_parts(parts: list[dict], origin: np.ndarray, spacing: float, shape, progress) -> Mesh:
    from skimage.measure import marching_cubes

    band = _BAND_VOXELS * spacing
    # outside every part's box (+ band) the union is > band: no sign change, never evaluated
    volume = np.full(shape, band)
    axes = [origin[a] + spacing * np.arange(shape[a]) for a in range(3)]
    for i, part in enumerate(parts):
        progress.check()
        lo, hi = _bounds(part)
        first = np.clip(np.floor((lo - band - origin) / spacing).astype(int), 0, None)
        last = np.minimum(np.ceil((hi + band - origin) / spacing).astype(int) + 1, shape)
        # slabs along x of at most _CHUNK_POINTS points, so memory stays bounded
        plane = max(1, int((last[1] - first[1]) * (last[2] - first[2])))
        step = max(1, _CHUNK_POINTS // plane)
        ys, zs = axes[1][first[1]:last[1]], axes[2][first[2]:last[2]]
        for x0 in range(int(first[0]), int(last[0]), step):
            progress.check()
            sub = (slice(x0, min(x0 + step, int(last[0]))), slice(int(first[1]), int(last[1])),
                   slice(int(first[2]), int(last[2])))
            gx, gy, gz = np.meshgrid(axes[0][sub[0]], ys, zs, indexing="ij")
            pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
            values = _FIELDS[part["kind"]](part, pts).reshape(gx.shape)
            np.minimum(volume[sub], values, out=volume[sub])
        progress.update("meshing", (i + 1) / (len(parts) + 1))
    near = np.abs(volume) < _OFF_ZERO * spacing
    volume[near] = np.where(volume[near] < 0, -_OFF_ZERO * spacing, _OFF_ZERO * spacing)
    progress.check()
    _fill_voids(volume, -_OFF_ZERO * spacing)
    verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(spacing,) * 3,
                                        gradient_direction="descent")
    mesh = Mesh(verts.astype(np.float64) + origin, faces.astype(np.int64))
    if mesh.signed_volume() < 0:  # scikit-image's winding depends on the gradient direction
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
    return mesh


def make(family: str, seed: int, resolution: int = DEFAULT_RESOLUTION,
         max_faces: int | None = DEFAULT_MAX_FACES, progress=None) -> tuple[Mesh, dict]:
    """A closed, consistently oriented triangle mesh of one shape of ``family`` and the
    JSON-serialisable parameters that made it.

    The mesh is in the normalised frame (bounding-box centre at the origin, farthest vertex at
    radius :data:`UNIT_RADIUS`); ``params["normalisation"]`` holds the design-frame ``centre``
    and the ``scale`` of that map, ``params["voxel"]`` the marching-cubes cell in normalised
    units. ``resolution`` is the number of cells along the longest side of the bounding box;
    where the surface would need more than ``max_faces`` triangles there, it is meshed again
    on a coarser grid (``params["resolution"]`` is the one used, which :func:`sdf` needs, since
    parts are thickened to it).
    """
    from ..progress import CheckOnly

    progress = CheckOnly(progress)
    params = parameters(family, seed, resolution)
    while True:
        parts_, origin, spacing, shape = _parts_and_grid(family, params)
        design = _mesh_parts(parts_, origin, spacing, shape, progress)
        if max_faces is None or design.num_faces <= max_faces or \
                params["resolution"] <= MIN_RESOLUTION:
            break
        # the face count goes with the square of the resolution
        fewer = int(params["resolution"] * math.sqrt(max_faces / design.num_faces) * 0.98)
        params["resolution"] = max(MIN_RESOLUTION, min(fewer, params["resolution"] - 1))
    mesh, centre, scale = normalise(design)
    params["normalisation"] = {"centre": [float(c) for c in centre], "scale": float(scale)}
    params["voxel"] = spacing * scale
    mesh.info.update({"family": family, "seed": params["seed"], "grid": list(shape)})
    return mesh, params
