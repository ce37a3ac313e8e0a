"""Qualisys calibration files (``.qca.txt``, QTM's XML export) -> ``Camera`` lists.

Per ``<camera>`` (video cameras only: ``model`` "Miqus Video", "Miqus Video UnderWater" or "none"; named by
``serial``, in natural order):

- ``<intrinsic>``: focal lengths and principal point in sensor units of 1/64 px (``sensorMaxU`` is 64 x the
  width), the principal point relative to the full sensor: minus ``<fov_video>``'s left and top for the
  image's own pixels. ``<fov_video>`` also gives the size (right - left + 1, bottom - top + 1).
- Distortion k1, k2 (radial) and p1, p2 (tangential) in OpenCV's normalised convention, as written. Pose2Sim's
  converter divides them by 64 like the pixel quantities, which all but removes them; fitting the distortion
  afresh from the checkerboard images that come with the Pose2Sim demo's calibration (OpenCV, focal length
  and principal point held at the file's) gives k1 -0.042 to -0.053 and k2 0.13 to 0.15 in three of its four
  cameras, the file's values as written (-0.046 to -0.048, 0.135 to 0.140), not a 64th of them.
- ``<transform>``: the camera's position x, y, z in world millimetres and rows r11..r33 whose camera y and z
  axes point the other way from OpenCV's: world -> camera R = diag(1, -1, -1) [r_ij], t = -R position.
"""
import re
import xml.etree.ElementTree as ElementTree
from typing import List

import numpy as np

from .calibration import CalibrationError
from .camera import Camera, CameraError

VIDEO_MODELS = ("Miqus Video", "Miqus Video UnderWater", "none")
SUBPIXELS = 64.0
# Qualisys' camera axes (y up, looking along -z) to OpenCV's (y down, looking along +z).
_AXES_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


class QualisysError(CalibrationError):
    """A Qualisys calibration file cannot be read; the message names the file, the camera and the attribute."""


def _numbers(path: str, camera: str, element, tag: str, keys) -> List[float]:
    """Float attributes `keys` of `element`'s child `tag`, or a QualisysError naming what is missing."""
    child = element.find(tag)
    if child is None:
        raise QualisysError(f"{path}: camera {camera!r}: no <{tag}> element (QTM writes one per camera)")
    values = []
    for key in keys:
        text = child.get(key)
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise QualisysError(f"{path}: camera {camera!r}: <{tag} {key}=...> must be a number, "
                                f"got {text!r}") from None
        if not np.isfinite(value):
            raise QualisysError(f"{path}: camera {camera!r}: <{tag} {key}=...> must be finite, got {text!r}")
        values.append(value)
    return values


def _natural_key(name: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def camera_from_element(path: str, element) -> Camera:
    """One ``<camera>`` element -> Camera (see the module docstring)."""
    name = element.get("serial") or ""
    left, top, right, bottom = _numbers(path, name, element, "fov_video", ("left", "top", "right", "bottom"))
    fu, fv, cu, cv, k1, k2, p1, p2 = _numbers(
        path, name, element, "intrinsic", ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV",
                                           "radialDistortion1", "radialDistortion2", "tangentalDistortion1",
                                           "tangentalDistortion2"))
    r = _numbers(path, name, element, "transform", [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)])
    position = np.array(_numbers(path, name, element, "transform", ("x", "y", "z"))) / 1000.0
    K = np.array([[fu / SUBPIXELS, 0.0, cu / SUBPIXELS - left], [0.0, fv / SUBPIXELS, cv / SUBPIXELS - top],
                  [0.0, 0.0, 1.0]])
    R = _AXES_TO_OPENCV.dot(np.array(r).reshape(3, 3))
    try:
        return Camera(name, (right - left + 1, bottom - top + 1), K, [k1, k2, p1, p2, 0.0], R, -R.dot(position))
    except CameraError as err:
        raise QualisysError(f"{path}: {err}") from None


def load_qca(path: str) -> List[Camera]:
    """The video cameras of a Qualisys ``.qca.txt`` file, in natural order of their serials."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as err:
        raise QualisysError(f"{path}: not valid XML ({err}); pass QTM's calibration export (.qca.txt)") from None
    elements = [e for e in root.findall("cameras/camera") if e.get("model") in VIDEO_MODELS]
    if not elements:
        raise QualisysError(f"{path}: no video camera (<cameras><camera model=...> one of {VIDEO_MODELS})")
    cameras = sorted((camera_from_element(path, e) for e in elements), key=lambda c: _natural_key(c.name))
    names = [c.name for c in cameras]
    if "" in names or len(set(names)) != len(names):
        raise QualisysError(f"{path}: every camera needs its own non-empty serial, got {names}")
    return cameras
