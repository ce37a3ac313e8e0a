"""Calibration files -> ``Camera`` lists, and back.

Four formats, chosen by ``load_calibration`` from the extension and, for JSON, the content:

- **aniposelib / Pose2Sim TOML** (``.toml``): one table per camera (``[cam_0]``, ``[cam_01]``, ...) with
  ``name``, ``size = [w, h]``, ``matrix`` (3x3 K), ``distortions`` (k1, k2, p1, p2[, k3]), ``rotation``
  (Rodrigues vector, world->camera) and ``translation``; a ``[metadata]`` table is ignored. Translations are
  in metres (Pose2Sim); aniposelib boards measured in millimetres need ``translation_scale=0.001``.
- **edgepose / OpenCV-style JSON or YAML** (``.json``, ``.yaml``, ``.yml``)::

      cameras:
        - name: cam1                 # unique, non-empty
          size: [640, 480]           # width, height in pixels
          K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
          dist: [k1, k2, p1, p2, k3] # optional (zeros); OpenCV order, 4 or 5 values
          R: [[...], [...], [...]]   # world->camera rotation; or `rvec: [rx, ry, rz]` (Rodrigues)
          t: [tx, ty, tz]            # world->camera translation in metres (x_cam = R x_world + t)

- **Shelf / Campus JSON** (VoxelPose's ``calibration_shelf.json``): keys "0", "1", ... with ``fx``, ``fy``,
  ``cx``, ``cy``, ``k`` (k1, k2, k3), ``p`` (p1, p2), ``R`` (world->camera) and ``T``: the camera *centre*
  in world millimetres (VoxelPose projects with ``R (x - T)``), so ``t = -R T / 1000``. The file has no
  image size: it comes from ``size`` or, when the file name says shelf or campus, ``DATASET_IMAGE_SIZES``.
  R is rounded in the files: the loader takes the nearest rotation (SVD). Camera names are the keys.

- **Qualisys** (``.qca.txt``, read only): QTM's XML export, converted by ``edgepose.proto.qualisys``.

``fitted_to_frame`` gives a camera as seen in a video re-encoded to another size (scaled to fit, centred).

Every error is a ``CalibrationError`` naming the file, the camera and the key.
"""
import json
import numbers
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import yaml

from . import yaml_text
from .camera import Camera, CameraError, matrix_to_rodrigues, rodrigues_to_matrix

# Image sizes of the public datasets whose calibration files do not carry them.
DATASET_IMAGE_SIZES = {"shelf": (1032, 776), "campus": (360, 288)}
SHELF_ROUNDING = 1e-4   # how far from orthonormal a Shelf/Campus R may be (the files' are off by ~1e-6)


class CalibrationError(ValueError):
    """A calibration file cannot be read; the message names the file, the camera and the key."""


def _field(path: str, camera: str, entry: dict, key: str, shapes: Sequence[Tuple[int, ...]]) -> np.ndarray:
    """entry[key] as a float array of one of `shapes`, or a CalibrationError naming file, camera and key."""
    if key not in entry:
        raise CalibrationError(f"{path}: camera {camera!r}: missing key {key!r} "
                               f"(keys present: {sorted(entry)})")
    try:
        value = np.array(entry[key], dtype=np.float64) if _numbers_only(entry[key]) else None
    except (TypeError, ValueError):
        value = None
    if value is None or value.shape not in shapes or not np.all(np.isfinite(value)):
        want = " or ".join(str(s) for s in shapes)
        raise CalibrationError(f"{path}: camera {camera!r}: {key!r} must be finite numbers of shape {want}, "
                               f"got {entry[key]!r}")
    return value


def _numbers_only(value) -> bool:
    """Numbers or nested lists of them: numpy would also take "1.5" and true (as 1) without a word."""
    if isinstance(value, (list, tuple)):
        return all(_numbers_only(item) for item in value)
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _camera(path: str, name: str, size, K, dist, R, t) -> Camera:
    if dist.shape == (4,):
        dist = np.append(dist, 0.0)
    try:
        return Camera(name, size, K, dist, R, t)
    except CameraError as err:
        raise CalibrationError(f"{path}: {err}") from None


def _size(path: str, camera: str, entry: dict, key: str) -> Tuple[float, float]:
    """(width, height) as read; ``Camera`` checks they are positive integers."""
    return tuple(_field(path, camera, entry, key, [(2,)]).tolist())


def _check_unique(path: str, cameras: List[Camera]) -> List[Camera]:
    names = [c.name for c in cameras]
    if not cameras:
        raise CalibrationError(f"{path}: no cameras found")
    if len(set(names)) != len(names):
        raise CalibrationError(f"{path}: camera names must be unique, got {names}")
    return cameras


def _read_toml(path: str) -> dict:
    try:
        import tomllib as toml_reader  # novermin (Python 3.11+; tomli or toml below on 3.7)
    except ImportError:
        try:
            import tomli as toml_reader
        except ImportError:
            toml_reader = None
    with open(path, "rb") as f:
        data = f.read()
    if toml_reader is not None:
        try:
            return toml_reader.loads(data.decode("utf-8"))
        except (toml_reader.TOMLDecodeError, UnicodeDecodeError) as err:
            raise CalibrationError(f"{path}: not valid TOML: {err}") from None
    try:
        import toml
    except ImportError:
        raise CalibrationError(f"{path}: reading TOML needs Python 3.11 or the package tomli "
                               "(pip install tomli)") from None
    try:
        return toml.loads(data.decode("utf-8"))
    except (toml.TomlDecodeError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: not valid TOML: {err}") from None


def load_toml(path: str, translation_scale: float = 1.0) -> List[Camera]:
    """aniposelib / Pose2Sim TOML; translations times `translation_scale` give metres."""
    cameras = []
    for section, entry in _read_toml(path).items():
        if section == "metadata":
            continue
        if not isinstance(entry, dict):
            raise CalibrationError(f"{path}: top-level key {section!r} must be a camera table like [cam_0]")
        if entry.get("fisheye", False):
            raise CalibrationError(f"{path}: camera {section!r}: fisheye cameras are not supported "
                                   "(recalibrate with the pinhole model)")
        name = entry.get("name", section)
        if not isinstance(name, str):
            raise CalibrationError(f"{path}: camera {section!r}: 'name' must be a string, got {name!r}")
        R = rodrigues_to_matrix(_field(path, section, entry, "rotation", [(3,)]))
        t = _field(path, section, entry, "translation", [(3,)]) * translation_scale
        cameras.append(_camera(path, name, _size(path, section, entry, "size"),
                               _field(path, section, entry, "matrix", [(3, 3)]),
                               _field(path, section, entry, "distortions", [(4,), (5,)]), R, t))
    return _check_unique(path, cameras)


def _toml_value(value) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value))


def save_toml(path: str, cameras: Sequence[Camera]) -> None:
    """Write aniposelib / Pose2Sim TOML (translations in metres).

    Written by hand: the standard library reads TOML but does not write it, and this schema is a fixed set
    of strings, integers and float arrays."""
    lines = []
    for i, cam in enumerate(cameras):
        lines += [f"[cam_{i}]", f"name = {_toml_value(cam.name)}", f"size = {_toml_value(list(cam.size))}",
                  f"matrix = {_toml_value(cam.K)}", f"distortions = {_toml_value(cam.dist)}",
                  f"rotation = {_toml_value(matrix_to_rodrigues(cam.R))}",
                  f"translation = {_toml_value(cam.t)}", "fisheye = false", ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def cameras_from_dict(path: str, data) -> List[Camera]:
    """Cameras from the edgepose / OpenCV-style mapping (module docstring); `path` names the source."""
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise CalibrationError(f"{path}: expected a mapping with a list 'cameras' (see "
                               "edgepose.proto.calibration for the schema)")
    cameras = []
    for i, entry in enumerate(data["cameras"]):
        if not isinstance(entry, dict):
            raise CalibrationError(f"{path}: cameras[{i}] must be a mapping, got {entry!r}")
        name = entry.get("name")
        label = name if isinstance(name, str) else f"cameras[{i}]"
        if not isinstance(name, str):
            raise CalibrationError(f"{path}: {label}: 'name' must be a string, got {name!r}")
        if ("R" in entry) == ("rvec" in entry):
            raise CalibrationError(f"{path}: camera {label!r}: give exactly one of 'R' (3x3) or 'rvec' (3)")
        R = (_field(path, label, entry, "R", [(3, 3)]) if "R" in entry
             else rodrigues_to_matrix(_field(path, label, entry, "rvec", [(3,)])))
        dist = _field(path, label, entry, "dist", [(4,), (5,)]) if "dist" in entry else np.zeros(5)
        cameras.append(_camera(path, name, _size(path, label, entry, "size"),
                               _field(path, label, entry, "K", [(3, 3)]), dist, R,
                               _field(path, label, entry, "t", [(3,)])))
    return _check_unique(path, cameras)


def cameras_to_dict(cameras: Sequence[Camera]) -> Dict[str, list]:
    """The edgepose / OpenCV-style mapping of `cameras` (plain lists, ready for JSON or YAML)."""
    return {"cameras": [{"name": c.name, "size": list(c.size), "K": c.K.tolist(), "dist": c.dist.tolist(),
                         "R": c.R.tolist(), "t": c.t.tolist()} for c in cameras]}


def load_shelf_campus(path: str, size: Optional[Tuple[int, int]] = None, data=None) -> List[Camera]:
    """Shelf / Campus JSON (VoxelPose): T is the camera centre in mm; `size` (w, h) defaults by file name."""
    if data is None:
        data = _read_json(path)
    if size is None:
        base = os.path.basename(path).lower()
        matches = [s for key, s in DATASET_IMAGE_SIZES.items() if key in base]
        if len(matches) != 1:
            sizes = ", ".join(f"{key}: {w}x{h}" for key, (w, h) in DATASET_IMAGE_SIZES.items())
            raise CalibrationError(f"{path}: the Shelf/Campus format has no image size: name the file after its "
                                   f"dataset ({sizes}), or pass size=(width, height) to load_calibration")
        size = matches[0]
    cameras = []
    for key in sorted(data, key=lambda k: (len(k), k)):
        entry = data[key]
        if not isinstance(entry, dict):
            raise CalibrationError(f"{path}: camera {key!r} must be a mapping, got {entry!r}")
        fx, fy, cx, cy = (float(_field(path, key, entry, k, [()])) for k in ("fx", "fy", "cx", "cy"))
        k = _field(path, key, entry, "k", [(3,), (3, 1)]).reshape(3)
        p = _field(path, key, entry, "p", [(2,), (2, 1)]).reshape(2)
        # The files round R to 6 digits: take the nearest rotation, so that R and -R^T t stay exact; but only of
        # a rounded rotation (off by ~1e-6), not of any matrix (zeros, a scaled one), which SVD makes one too.
        rounded = _field(path, key, entry, "R", [(3, 3)])
        if not np.allclose(rounded.dot(rounded.T), np.eye(3), atol=SHELF_ROUNDING) or np.linalg.det(rounded) <= 0:
            raise CalibrationError(f"{path}: camera {key!r}: 'R' must be a rotation (orthonormal, det +1) to "
                                   f"{SHELF_ROUNDING:g}, got {entry['R']!r}")
        u, _, vt = np.linalg.svd(rounded)
        R = u.dot(vt)
        centre_m = _field(path, key, entry, "T", [(3,), (3, 1)]).reshape(3) / 1000.0
        K = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
        dist = np.array([k[0], k[1], p[0], p[1], k[2]])
        cameras.append(_camera(path, key, size, K, dist, R, -R.dot(centre_m)))
    return _check_unique(path, cameras)


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except ValueError as err:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise CalibrationError(f"{path}: not valid JSON: {err}") from None


def _is_shelf_campus(data) -> bool:
    """The Shelf/Campus layout: a mapping keyed by camera numbers "0", "1", ..."""
    return isinstance(data, dict) and bool(data) and all(str(k).isdigit() for k in data)


def load_calibration(path: str, size: Optional[Tuple[int, int]] = None,
                     translation_scale: float = 1.0) -> List[Camera]:
    """Cameras of a calibration file in any supported format (see the module docstring).

    `size` is only used by the Shelf/Campus format (which lacks it); `translation_scale` only by TOML."""
    if os.path.isdir(path):
        raise CalibrationError(f"{path}: a folder: give the calibration file itself (.toml, .json, .yaml, .yml, .qca.txt)")
    if not os.path.isfile(path):
        raise CalibrationError(f"{path}: no such calibration file")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".toml":
        return load_toml(path, translation_scale=translation_scale)
    if ext == ".json":
        data = _read_json(path)
        if _is_shelf_campus(data):
            return load_shelf_campus(path, size=size, data=data)
        return cameras_from_dict(path, data)
    if path.lower().endswith(".qca.txt"):
        from .qualisys import load_qca
        return load_qca(path)
    if ext in (".yaml", ".yml"):
        try:
            with open(path, encoding="utf-8") as f:
                data = yaml_text.load(f.read())
        except (yaml.YAMLError, yaml_text.YamlLimitError, UnicodeDecodeError) as err:
            raise CalibrationError(f"{path}: not valid YAML{yaml_text.error_text(err)}") from None
        return cameras_from_dict(path, data)
    raise CalibrationError(f"{path}: unknown calibration format {ext!r}: use .toml, .json, .yaml, .yml or .qca.txt")


def frame_fit(size: Tuple[int, int], video_size: Tuple[int, int]) -> Tuple[float, np.ndarray]:
    """(scale, pad (2,)) of images of `size` (width, height) re-encoded to `video_size`: scaled uniformly to fit
    and centred, padding the other side. Pixel centres are at integers, so u becomes scale (u + 0.5) - 0.5 + pad
    (`fitted_pixels`)."""
    width, height = (int(v) for v in video_size)
    if width <= 0 or height <= 0 or min(size) <= 0:
        raise CalibrationError(f"video size {video_size!r} and image size {size!r} must be positive (width, height)")
    scale = min(width / size[0], height / size[1])
    return scale, (np.array([width, height]) - scale * np.asarray(size, dtype=np.float64)) / 2.0


def fitted_pixels(px, size: Tuple[int, int], video_size: Tuple[int, int]) -> np.ndarray:
    """Pixels (..., 2) of images of `size` -> the same places in their re-encode to `video_size` (`frame_fit`)."""
    scale, pad = frame_fit(size, video_size)
    return scale * (np.asarray(px, dtype=np.float64) + 0.5) - 0.5 + pad


def fitted_to_frame(camera: Camera, video_size: Tuple[int, int]) -> Camera:
    """`camera` as seen in a video of `video_size` made from its images by `frame_fit` (what a re-encode to
    another size does); R, t and the distortion are unchanged."""
    scale, _ = frame_fit(camera.size, video_size)
    K = camera.K.copy()
    K[:2, :2] *= scale
    K[:2, 2] = fitted_pixels(K[:2, 2], camera.size, video_size)
    return Camera(camera.name, video_size, K, camera.dist, camera.R, camera.t)


def save_calibration(path: str, cameras: Sequence[Camera]) -> None:
    """Write `cameras` as TOML, JSON or YAML, by the extension of `path`."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".toml":
        save_toml(path, cameras)
    elif ext in (".json", ".yaml", ".yml"):
        with open(path, "w") as f:
            if ext == ".json":
                json.dump(cameras_to_dict(cameras), f, indent=1)
            else:
                yaml_text.dump(cameras_to_dict(cameras), f, default_flow_style=None)
    else:
        raise CalibrationError(f"{path}: cannot write format {ext!r}: use .toml, .json, .yaml or .yml")

