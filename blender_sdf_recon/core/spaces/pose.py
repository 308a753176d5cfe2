"""Where a cloud sits in a shape space: a similarity transform found together with its code.

A real scan is in no space's frame: its yaw about the up axis is unknown, and a partial scan's
bounding box is neither the shape's centre nor its size. The Prior method's ``pose`` frame
(:func:`search`) therefore fits, besides the code,

    u = scale * R_yaw @ A @ (x - centre) / radius + shift

from the cloud's *fit frame* (``centre``, ``radius``: its bounding box's centre and its
farthest point at the collection's radius, :func:`..methods.prior.fit_frame`) into the space's
frame: ``A`` turns the cloud's up axis (a setting) onto the space's +Z (the collections'
up: the families are designed z up), ``R_yaw`` turns about it. Robust to a missing part: it
starts from several yaws (and several scales, since a partial cloud's box is smaller than
its shape's), keeps the start whose fit residual is lowest, then refines. A model that can
differentiate its fit through the pose (DeepSDF: ``fit_pose``) refines code, yaw, shift and
scale jointly and runs all starts in one batch; the others (IM-NET, ONet, SAP) fit or encode
the cloud at every start's pose and keep the best, with no shift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import SDFReconError

#: the up axes a cloud can have (the space's up is +Z)
UP_AXES = {"+Z": (0.0, 0.0, 1.0), "-Z": (0.0, 0.0, -1.0), "+Y": (0.0, 1.0, 0.0),
           "-Y": (0.0, -1.0, 0.0), "+X": (1.0, 0.0, 0.0), "-X": (-1.0, 0.0, 0.0)}
#: starting scales of the search: a partial cloud's farthest point from its box's centre is
#: nearer than its whole shape's, so its fit frame shows it too large
START_SCALES = (1.0, 0.8, 0.65)
#: the scale a fit may reach, relative to the fit frame
SCALE_RANGE = (0.4, 1.5)
#: the weight of the code's mean square in the pose fit's objective: the search, the
#: refinement and the choice among refined poses (the Prior's pose_prior; chosen by
#: bench/pose_bench.py on validation sofas and chairs)
POSE_PRIOR = 0.3


def up_rotation(up) -> np.ndarray:
    """The rotation (3, 3) taking direction ``up`` (an UP_AXES name or a vector) onto +Z by
    the shortest turn."""
    v = np.asarray(UP_AXES[up] if isinstance(up, str) else up, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not (np.isfinite(v).all() and n > 0):
        raise SDFReconError(f"the up axis {up!r} is not a direction.")
    v = v / n
    z = np.array([0.0, 0.0, 1.0])
    c = float(v @ z)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])  # half a turn about x
    axis = np.cross(v, z)
    s = float(np.linalg.norm(axis))
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Pose:
    """``u = scale * rotation @ (x - centre) / radius + shift``: local coordinates ``x`` into
    the space's frame (``rotation`` = R_yaw @ A)."""

    centre: np.ndarray
    radius: float
    yaw: float = 0.0
    scale: float = 1.0
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    up: np.ndarray = field(default_factory=lambda: np.eye(3))  #: A

    @property
    def rotation(self) -> np.ndarray:
        return yaw_rotation(self.yaw) @ self.up

    @property
    def factor(self) -> float:
        """Space units per local unit."""
        return self.scale / self.radius

    @property
    def units(self) -> float:
        """Local units per space unit (a distance in the space times this is one in the
        input)."""
        return self.radius / self.scale

    def to_space(self, x: np.ndarray) -> np.ndarray:
        # (x - centre) / radius first: with no turn, shift or scale the same numbers as the
        # plain fit frame's
        u = (np.asarray(x, dtype=np.float64) - self.centre) / self.radius
        return (self.scale * u) @ self.rotation.T + self.shift

    def to_local(self, u: np.ndarray) -> np.ndarray:
        return (np.asarray(u, dtype=np.float64) - self.shift) @ self.rotation * self.units \
            + self.centre

    def directions_to_space(self, n: np.ndarray | None) -> np.ndarray | None:
        return None if n is None else np.asarray(n, dtype=np.float64) @ self.rotation.T

    def report(self, origin=None) -> dict:
        """The transform for the report: local -> space as a 4x4 matrix (``origin`` added
        back to the local coordinates first: the input's own frame), the yaw in degrees, the
        space units per input unit."""
        centre = self.centre + (0.0 if origin is None else np.asarray(origin))
        m = np.eye(4)
        m[:3, :3] = self.factor * self.rotation
        m[:3, 3] = self.shift - m[:3, :3] @ centre
        return {"yaw_degrees": math.degrees(self.yaw) % 360.0, "scale": self.factor,
                "shift": [float(v) for v in self.shift],
                "input_to_space": [[float(v) for v in row] for row in m]}


def starts(yaws: int, scales=START_SCALES) -> list[tuple[float, float]]:
    """(yaw, scale) of every start: ``yaws`` evenly spaced turns times each scale."""
    return [(2.0 * math.pi * i / yaws, float(s)) for i in range(yaws) for s in scales]


def search(model, space, points: np.ndarray, normals: np.ndarray | None, base: Pose,
           iterations: int, yaws: int, progress=None, seed: int = 0,
           code_weight: float | None = None):
    """The code and pose of ``points`` (local): ``(code, pose, info)``; ``info`` is the
    model's fit info with ``starts`` (each start's yaw, scale and residual) and ``chosen``.
    ``base`` carries the fit frame and the up rotation."""
    from ..progress import ensure

    progress = ensure(progress)
    if model.fit_pose is not None:  # joint, differentiable: all starts in one batch
        return model.fit_pose(space, points, normals, base, iterations=iterations, yaws=yaws,
                              progress=progress, seed=seed, code_weight=code_weight)
    tried = []
    best = None
    candidates = starts(yaws)
    for i, (yaw, scale) in enumerate(candidates):
        progress.update("fitting", i / (len(candidates) + 1),
                        detail=f"pose {i + 1} of {len(candidates)}")
        pose = Pose(base.centre, base.radius, yaw, scale, np.zeros(3), base.up)
        code, info = model.fit(space, pose.to_space(points), pose.directions_to_space(normals),
                               iterations=min(iterations, model.search_iterations),
                               progress=None, seed=seed)
        residual = float(info.get("residual", math.inf))
        tried.append({"yaw_degrees": math.degrees(yaw), "scale": scale, "residual": residual})
        progress.check()
        if best is None or residual < best[0]:
            best = (residual, pose, code, info, i)
    _, pose, code, info, chosen = best
    # the rest of the fit from the chosen pose (a model that only encodes, ONet or SAP, has
    # its whole fit already)
    if model.search_iterations and iterations > model.search_iterations:
        code, info = model.fit(space, pose.to_space(points), pose.directions_to_space(normals),
                               iterations=iterations, progress=progress, seed=seed)
    info = dict(info, starts=tried, chosen=chosen)
    return code, pose, info
