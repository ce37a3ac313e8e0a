"""Synthetic scenes with known 3D truth for the backend benchmark and tests: a ring of cameras or a long hall
(a large site), walking persons in a standing pose, and their noisy 2D observations as `Frame2D` messages.

Deliberately simple (rigid template, straight walks): `edgepose.sim` has the realistic simulator; this one
only has to give the backend plausible work and exact ground truth.
"""
from typing import Dict, List, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import Camera
from edgepose.proto.joints import NUM_JOINTS
from edgepose.proto.wire import Frame2D, Persons2D

from .detections import persons_from_keypoints

# A standing person, COCO-17, metres, z up, facing +x, feet on the floor at the origin.
TEMPLATE = np.array([
    [0.10, 0.00, 1.62], [0.08, 0.04, 1.66], [0.08, -0.04, 1.66], [0.02, 0.08, 1.64], [0.02, -0.08, 1.64],
    [0.00, 0.18, 1.42], [0.00, -0.18, 1.42], [0.02, 0.22, 1.14], [0.02, -0.22, 1.14],
    [0.08, 0.24, 0.90], [0.08, -0.24, 0.90], [0.00, 0.11, 0.94], [0.00, -0.11, 0.94],
    [0.03, 0.11, 0.50], [0.03, -0.11, 0.50], [0.00, 0.11, 0.07], [0.00, -0.11, 0.07],
])


def look_at(name: str, position: Sequence[float], target: Sequence[float], *,
            size: Tuple[int, int] = (640, 480), focal_px: float = 500.0) -> Camera:
    """A distortion-free camera at `position` looking at `target` (world z up, image y down)."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    K = [[focal_px, 0.0, (size[0] - 1) / 2.0], [0.0, focal_px, (size[1] - 1) / 2.0], [0.0, 0.0, 1.0]]
    return Camera(name, size, K, None, R, -R.dot(position))


def ring_rig(cameras: int, *, radius_m: float = 5.0, height_m: float = 2.5,
             size: Tuple[int, int] = (640, 480), focal_px: float = 400.0) -> List[Camera]:
    """`cameras` cameras evenly on a circle around the origin, looking at the centre at 1 m height."""
    angles = 2 * np.pi * np.arange(cameras) / cameras
    return [look_at(f"cam{i + 1}", (radius_m * np.cos(a), radius_m * np.sin(a), height_m), (0, 0, 1.0),
                    size=size, focal_px=focal_px) for i, a in enumerate(angles)]


def hall_rig(cameras: int, *, spacing_m: float = 2.5, width_m: float = 8.0, height_m: float = 3.0,
             size: Tuple[int, int] = (640, 480), focal_px: float = 400.0) -> List[Camera]:
    """A long hall (a large site): `cameras` cameras at `height_m` on its two long walls, every `spacing_m`
    along each (staggered between the walls), each looking straight across at the hall's centre line at 1 m
    height. Each sees about 13 m of the hall's length at the far wall, so most camera pairs of a long hall
    see nothing in common. The hall spans x in [0, hall_length_m(cameras)], y in [0, width_m]."""
    along = spacing_m * (np.arange(cameras) // 2 + np.where(np.arange(cameras) % 2, 0.75, 0.25))
    wall = np.where(np.arange(cameras) % 2, width_m, 0.0)
    return [look_at(f"cam{i + 1}", (x, y, height_m), (x, width_m / 2.0, 1.0), size=size, focal_px=focal_px)
            for i, (x, y) in enumerate(zip(along, wall))]


def hall_length_m(cameras: int, spacing_m: float = 2.5) -> float:
    """The length of ``hall_rig``'s hall for that many cameras."""
    return spacing_m * ((cameras + 1) // 2)


def walking_persons(persons: int, frames: int, *, fps: float = 30.0, area_m: float = 3.0,
                    speed_mps: float = 1.0, seed: int = 0) -> np.ndarray:
    """Ground truth (frames, persons, 17, 3): persons on a grid, each walking straight at `speed_mps`."""
    rng = np.random.RandomState(seed)
    side = int(np.ceil(np.sqrt(persons)))
    grid = (np.arange(side) - (side - 1) / 2.0) * (area_m / max(side, 1))
    start = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)[:persons]
    return _walk(start, rng.uniform(-np.pi, np.pi, persons), frames, fps, speed_mps)


def hall_persons(persons: int, frames: int, *, length_m: float, width_m: float = 8.0, fps: float = 30.0,
                 speed_mps: float = 1.0, seed: int = 0) -> np.ndarray:
    """Ground truth (frames, persons, 17, 3) in ``hall_rig``'s hall: persons spread evenly along its length,
    at random across it (2 m from the walls), each walking along the hall at `speed_mps`, either way."""
    rng = np.random.RandomState(seed)
    along = (np.arange(persons) + 0.5) * length_m / persons + rng.uniform(-0.5, 0.5, persons)
    start = np.stack([along, rng.uniform(2.0, width_m - 2.0, persons)], axis=-1)
    yaw = np.where(rng.uniform(size=persons) < 0.5, 0.0, np.pi) + rng.uniform(-0.1, 0.1, persons)
    return _walk(start, yaw, frames, fps, speed_mps)


def _walk(start: np.ndarray, yaw: np.ndarray, frames: int, fps: float, speed_mps: float) -> np.ndarray:
    """(frames, P, 17, 3): the template turned by yaw (P,), from start (P, 2), walking straight ahead."""
    persons = len(start)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((persons, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    body = np.einsum("pab,jb->pja", rot, TEMPLATE)
    t = np.arange(frames) / fps
    walk = speed_mps * t[:, None, None] * np.stack([c, s, np.zeros(persons)], axis=-1)[None]
    offset = np.concatenate([start, np.zeros((persons, 1))], axis=1)
    return body[None] + (offset[None] + walk)[:, :, None, :]


def observe(camera: Camera, joints: np.ndarray, *, noise_px: float = 1.0, conf: float = 0.9,
            rng: np.random.RandomState) -> Persons2D:
    """Noisy detections of persons (P, 17, 3) in `camera`, covariance noise_px^2 (at least 0.25 px^2);
    joints off the image or behind the camera are absent, persons with fewer than 3 joints left out."""
    uv = camera.project(joints) + rng.normal(0.0, noise_px, joints.shape[:-1] + (2,))
    present = camera.in_front(joints) & camera.in_image(uv)
    present &= present.sum(axis=1, keepdims=True) >= 3
    persons = persons_from_keypoints(np.concatenate([uv, np.where(present, conf, 0.0)[..., None]], axis=-1))
    variance = max(noise_px, 0.5) ** 2 * np.array([1.0, 0.0, 1.0])
    return persons._replace(cov=np.where(persons.conf[..., None] > 0, variance, 0.0))


def frame_set(cameras: Sequence[Camera], joints: np.ndarray, capture_ns: int, seq: int, *,
              noise_px: float = 1.0, rng: np.random.RandomState) -> Dict[str, Frame2D]:
    """One Frame2D per camera observing persons (P, 17, 3) at `capture_ns`."""
    assert joints.shape[1:] == (NUM_JOINTS, 3)
    return {cam.name: Frame2D(sensor_id=cam.name, seq=seq, capture_ns=capture_ns, send_ns=capture_ns,
                              width=cam.size[0], height=cam.size[1], config_version=1, model_set_id=0,
                              stage_ms={}, feedback_age_ns=None,
                              persons=observe(cam, joints, noise_px=noise_px, rng=rng))
            for cam in cameras}
