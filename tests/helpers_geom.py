"""Test helpers of the geometry area: where the Shelf/Campus fixtures are."""
import os

import numpy as np
import pytest
from edgepose.proto.camera import Camera, CameraRig

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_FETCHED = os.path.join(_REPO, ".cache", "shelf-campus")
DATA = os.path.abspath(os.environ.get("EDGEPOSE_SHELF_CAMPUS", _FETCHED))
if not os.path.isdir(os.path.join(DATA, "shelf")):
    DATA = ""
FETCH_HINT = "Shelf/Campus fixtures not found: run tools/fetch-shelf-campus.sh (or set EDGEPOSE_SHELF_CAMPUS)"
needs_data = pytest.mark.skipif(not DATA, reason=FETCH_HINT)


def look_at(centre, target=(0.0, 0.0, 1.0)):
    """World->camera R, t of a camera at `centre` looking at `target` with the world z axis up."""
    centre = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R.dot(centre)


def ring_rig(num_cameras, rng, radius=5.0, size=(640, 480), distortion=True):
    """Cameras on a circle around the origin at 2-3 m height, looking at the centre of a 4 x 4 m floor."""
    cameras = []
    for i in range(num_cameras):
        angle = 2 * np.pi * i / num_cameras + rng.uniform(-0.1, 0.1)
        centre = [radius * np.cos(angle), radius * np.sin(angle), rng.uniform(2.0, 3.0)]
        R, t = look_at(centre, target=(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0))
        f = rng.uniform(400, 550)
        K = [[f, 0, size[0] / 2 - 0.5], [0, f, size[1] / 2 - 0.5], [0, 0, 1]]
        dist = [rng.uniform(-0.2, 0.0), rng.uniform(0.0, 0.05), 1e-3, -1e-3, 0.0] if distortion else None
        cameras.append(Camera(f"cam{i}", size, K, dist, R, t))
    return CameraRig(cameras)


# A standing COCO-17 person (metres, facing +x, feet at z = 0), used as a template for synthetic people.
_TEMPLATE = np.array([
    [0.08, 0.00, 1.62], [0.07, 0.03, 1.66], [0.07, -0.03, 1.66], [0.02, 0.07, 1.64], [0.02, -0.07, 1.64],
    [0.00, 0.18, 1.42], [0.00, -0.18, 1.42], [0.02, 0.22, 1.14], [0.02, -0.22, 1.14], [0.08, 0.22, 0.90],
    [0.08, -0.22, 0.90], [0.00, 0.11, 0.95], [0.00, -0.11, 0.95], [0.03, 0.11, 0.50], [0.03, -0.11, 0.50],
    [0.00, 0.11, 0.08], [0.00, -0.11, 0.08]])


def random_people(num_people, rng, spacing=0.8, area=1.8):
    """(P, 17, 3) people at random positions and headings, at least `spacing` metres apart."""
    positions = []
    while len(positions) < num_people:
        p = rng.uniform(-area, area, 2)
        if all(np.linalg.norm(p - q) >= spacing for q in positions):
            positions.append(p)
    people = []
    for p in positions:
        a = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        body = _TEMPLATE.dot(rot.T) * rng.uniform(0.9, 1.1) + rng.normal(0, 0.02, _TEMPLATE.shape)
        people.append(body + [p[0], p[1], 0.0])
    return np.array(people)
