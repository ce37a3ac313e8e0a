"""Simulated camera rigs: the paper's three settings with realistic intrinsics, image sizes and placements.

World frame: metres, z up, floor at z = 0 (the frame of ``edgepose.sim.scene``). Cameras are named
``cam1``, ``cam2``, ... so a camera's name is also its sensor id.

- ``h36m``: 4 cameras at the corners of a Human3.6M-like capture room (centres and intrinsics close to the
  dataset's: f ~ 1145 px, 1000x1000 px, k1 ~ -0.2) around a 4x4 m area.
- ``shelf``: 5 cameras at the optical centres of the Shelf dataset's calibration (1032x776 px,
  f ~ 1060-1130 px), all looking at the point nearest to the dataset's optical axes.
- ``lab16``: 16 ceiling cameras, 3 m high along the walls of a 12x16 m lab, tilted down toward the centre,
  640x480 px with a wide-ish lens (f = 330 px, 88 degrees horizontal field of view).
- ``large_room``: the same 12x16 m room with 16 full-HD cameras (1920x1080, f = 1100 px) at 3 m along the
  walls; persons walk 2.5 m or more from the walls (hip centres 3.3 m), so they are 3 to 15 m from the cameras.
- ``site64``: a 24x32 m hall with 64 such cameras at 3.5 m along the walls, for 12 persons (3 to 30 m).
- ``corridor``: a long 8x48 m site with 24 such cameras at 3 m, 12 along each long wall (every 4 m, the two
  walls offset by 2 m), each looking across and ahead along the corridor; persons walk 1.5 m or more from the
  long walls (1.5 to 12 m from the cameras): the site `edgepose zones split` cuts into zones.
"""
from typing import NamedTuple, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import Camera, CameraRig

from .scene import Area


class Rig(NamedTuple):
    """A named camera rig and the floor area (x0, y0, x1, y1) it watches."""

    name: str
    cameras: CameraRig
    area: Area


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)
            ) -> Tuple[np.ndarray, np.ndarray]:
    """World->camera rotation R and translation t (x_cam = R x + t, OpenCV axes: x right, y down, z forward)
    of a camera at `eye` looking at `target` with `up` pointing up in the image."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError(f"look_at: eye and target are the same point {eye.tolist()}: move one")
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        raise ValueError(f"look_at: viewing direction {forward.tolist()} is parallel to up {up.tolist()}: "
                         "pass another up")
    right = right / np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return R, -R.dot(eye)


def _camera(index: int, size: Tuple[int, int], focal: float, dist: Sequence[float], eye, target,
            rng: np.random.RandomState) -> Camera:
    """One camera with per-unit spread: focal length +-1 %, principal point +-1 % of the image size."""
    w, h = size
    f = focal * (1.0 + 0.01 * rng.uniform(-1.0, 1.0, 2))
    c = (np.array([w, h]) - 1.0) / 2.0 + 0.01 * np.array([w, h]) * rng.uniform(-1.0, 1.0, 2)
    K = np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])
    R, t = look_at(eye, target)
    return Camera(f"cam{index + 1}", size, K, dist, R, t)


def _h36m(rng: np.random.RandomState) -> Rig:
    eyes = [(1.84, 4.96, 1.56), (1.76, -5.08, 1.61), (-1.85, 5.22, 1.49), (-1.79, -4.72, 1.57)]
    dist = (-0.20, 0.24, 0.0005, -0.0005, -0.002)
    cams = [_camera(i, (1000, 1000), 1146.0, dist, eye, (0.0, 0.0, 0.9), rng) for i, eye in enumerate(eyes)]
    return Rig("h36m", CameraRig(cams), (-2.0, -2.0, 2.0, 2.0))


def _shelf(rng: np.random.RandomState) -> Rig:
    eyes = [(-1.59, -2.11, 1.10), (-3.51, 0.31, 0.96), (-1.42, 2.55, 2.69), (0.96, 3.41, 1.42),
            (3.83, 0.27, 1.44)]
    focals = [1063.5, 1097.7, 1130.1, 1056.2, 1089.7]
    dist = (-0.03, 0.01, 0.0, 0.0, 0.0)
    cams = [_camera(i, (1032, 776), f, dist, eye, (0.42, -0.09, 0.75), rng)
            for i, (eye, f) in enumerate(zip(eyes, focals))]
    return Rig("shelf", CameraRig(cams), (-1.4, -1.8, 2.2, 1.6))


def _wall_positions(width: float, depth: float, count: int) -> np.ndarray:
    """`count` floor points (count, 2) evenly spaced along the walls of a width x depth room centred on the
    origin, starting in the corner (-width / 2, -depth / 2) and going counter-clockwise."""
    x, y = width / 2, depth / 2
    corners = np.array([(-x, -y), (x, -y), (x, y), (-x, y), (-x, -y)])
    walls = np.diff(corners, axis=0)
    along = np.arange(count) * 2.0 * (width + depth) / count
    wall = np.searchsorted(np.cumsum(np.linalg.norm(walls, axis=1)), along, side="right")
    start = np.concatenate([[0.0], np.cumsum(np.linalg.norm(walls, axis=1))])[wall]
    direction = walls[wall] / np.linalg.norm(walls[wall], axis=1, keepdims=True)
    return corners[wall] + direction * (along - start)[:, None]


def _lab16(rng: np.random.RandomState) -> Rig:
    width, depth, height = 12.0, 16.0, 3.0
    cams = []
    for i, p in enumerate(_wall_positions(width, depth, 16)):
        eye = np.array([p[0], p[1], height])
        target = np.array([0.55 * p[0], 0.55 * p[1], 0.8])  # 45 % of the way to the centre, hip height
        cams.append(_camera(i, (640, 480), 330.0, (-0.08, 0.01, 0.0, 0.0, 0.0), eye, target, rng))
    return Rig("lab16", CameraRig(cams), (-width / 2, -depth / 2, width / 2, depth / 2))


def _wall_rig(name: str, room: Tuple[float, float], height: float, count: int, inset_m: float, aim_m: float,
              rng: np.random.RandomState) -> Rig:
    """`count` 1920x1080 cameras (f = 1100 px: 82 x 52 degrees) at `height` along the walls of a room, each
    looking at hip height `aim_m` toward the centre; persons walk `inset_m` or more from the walls."""
    width, depth = room
    cams = []
    for i, p in enumerate(_wall_positions(width, depth, count)):
        eye = np.array([p[0], p[1], height])
        target = np.append(p * (1.0 - aim_m / np.linalg.norm(p)), 0.9)
        cams.append(_camera(i, (1920, 1080), 1100.0, (-0.05, 0.01, 0.0, 0.0, 0.0), eye, target, rng))
    x, y = width / 2 - inset_m, depth / 2 - inset_m
    return Rig(name, CameraRig(cams), (-x, -y, x, y))


def _large_room(rng: np.random.RandomState) -> Rig:
    return _wall_rig("large_room", (12.0, 16.0), 3.0, 16, 2.5, 5.0, rng)


def _site64(rng: np.random.RandomState) -> Rig:
    return _wall_rig("site64", (24.0, 32.0), 3.5, 64, 2.5, 7.0, rng)


def _corridor(rng: np.random.RandomState) -> Rig:
    length, width, height, spacing = 48.0, 8.0, 3.0, 4.0
    cams = []
    for side, offset in ((-1.0, 0.0), (1.0, spacing / 2)):   # the two long walls, staggered
        for x in np.arange(-length / 2 + spacing / 2 + offset - spacing / 4, length / 2, spacing)[:12]:
            eye = np.array([x, side * width / 2, height])
            target = np.array([x + side * 2.0, -side * 1.0, 0.9])   # across, 1 m past the centre line
            cams.append(_camera(len(cams), (1920, 1080), 1100.0, (-0.05, 0.01, 0.0, 0.0, 0.0), eye, target, rng))
    inset = 1.5
    return Rig("corridor", CameraRig(cams), (-length / 2 + 0.5, -width / 2 + inset, length / 2 - 0.5, width / 2 - inset))


_BUILDERS = {"h36m": _h36m, "shelf": _shelf, "lab16": _lab16, "large_room": _large_room, "site64": _site64,
             "corridor": _corridor}
RIG_NAMES = tuple(_BUILDERS)


def make_rig(name: str) -> Rig:
    """The rig called `name` (one of RIG_NAMES); the same name always gives the same cameras."""
    if name not in _BUILDERS:
        raise ValueError(f"camera rig {name!r} is unknown: use one of {', '.join(RIG_NAMES)}")
    return _BUILDERS[name](np.random.RandomState(7))
