"""Recorded 2D detections from files: OpenPose JSON folders and the VoxelPose Shelf/Campus pickles.

Both loaders return `Recording`: per frame, per calibration camera name, a `Persons2D` in COCO-17 with image
pixels. Recorded detections carry no covariance: `noise_model.NoiseModel` gives one from the confidence and
the person's size in the image (`default_cov`, sigma from the confidence alone, is the simulator demo's).

OpenPose folders: one sub-folder per camera of `*.json` files, each naming its frame number as the last run
of digits (OpenPose's `NAME_000000000123_keypoints.json`, Pose2Sim's `cam01.0123.json`); files are ordered by
that number, which must run without gaps, and the names of one folder must differ only in it; each camera's
numbers must share some with another camera's (one recording, numbered alike).

`OpenPoseFrames` and `VoxelPoseFrames` read one frame at a time (`read(k)`), all its cameras' keypoints turned
into detections in one vectorised pass, so that replay can read ahead in another process (`read_ahead`);
`load_openpose` and `load_voxelpose_pickle` read them all.
"""
import pickle
import re
from pathlib import Path
from typing import Collection, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import orjson
from edgepose.proto.joints import JOINT_SETS, NUM_JOINTS, remap_to_coco17
from edgepose.proto.wire import Persons2D

from .noise_model import NoiseModel, default_noise_model, person_size_px


class DetectionsError(ValueError):
    """A detections file or folder is malformed; the message names it and the fix."""


FPS_RANGE = (1e-3, 1e6)   # recording frame rates replay takes: a frame every 1000 s to every microsecond


def frame_period_ns(fps: float) -> int:
    """The clock step of a recording at `fps` frames per second, in ns; a ValueError naming the rate outside
    FPS_RANGE (NaN, inf and extreme rates gave a zero step, every frame at one time, or an overflow)."""
    if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise ValueError(f"--fps {fps!r}: give the recording's frame rate, from {FPS_RANGE[0]:g} to "
                         f"{FPS_RANGE[1]:g} frames per second")
    return int(round(1e9 / fps))


class Recording(NamedTuple):
    frames: Collection[Dict[str, Persons2D]]   # one dict per frame: camera name -> detections
    mapping: Dict[str, str]              # source name (folder, pickle camera index) -> camera name


def default_cov(conf: np.ndarray, *, sigma_px: float = 3.0, sigma_max_px: float = 30.0) -> np.ndarray:
    """Isotropic 2D covariance (xx, xy, yy) for detections without one: sigma = sigma_px / conf, capped.

    A confident HRNet/OpenPose joint is within a few pixels; the error grows as the confidence falls, and the
    cap keeps absent joints (conf 0) finite. Shape (..., J) -> (..., J, 3).
    """
    sigma = np.minimum(sigma_px / np.maximum(conf, 1e-6), sigma_max_px)
    cov = np.zeros(np.shape(conf) + (3,))
    cov[..., 0] = cov[..., 2] = sigma * sigma
    return cov


def persons_from_keypoints(kp: np.ndarray, noise: Optional[NoiseModel] = None) -> Persons2D:
    """Persons2D from COCO-17 keypoints (P, 17, 3) = u, v, confidence in px; box from the present joints,
    score their mean confidence, covariance from `noise` (default: the config's defaults); persons without a
    present joint are left out."""
    kp = np.asarray(kp, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    return _stacked_persons(kp, [len(kp)], noise)[0]


def _stacked_persons(kp: np.ndarray, counts: Sequence[int], noise: Optional[NoiseModel]) -> Tuple[Persons2D, np.ndarray]:
    """`persons_from_keypoints` of several views' COCO-17 keypoints stacked (P, 17, 3), counts[v] of them
    from view v, in one pass (a frame of 64 cameras costs one set of numpy calls, not 64), and the bounds
    (V + 1,) of each view's persons in the result; ids count from 0 in each view."""
    conf = np.clip(np.nan_to_num(kp[..., 2]), 0.0, 1.0)
    uv = np.where(conf[..., None] > 0, np.nan_to_num(kp[..., :2]), 0.0)
    present = conf > 0
    keep = present.any(axis=1)
    uv, conf, present = uv[keep], conf[keep], present[keep]
    boxes = np.concatenate([np.where(present[..., None], uv, np.inf).min(axis=1),
                            np.where(present[..., None], uv, -np.inf).max(axis=1)], axis=1)
    scores = conf.sum(axis=1) / np.maximum(present.sum(axis=1), 1)
    noise = default_noise_model() if noise is None else noise
    cov = noise.cov(conf, person_size_px(uv, present)[:, None]) * present[..., None]
    bounds = np.concatenate([[0], np.cumsum(keep)])[np.cumsum([0] + counts)]   # kept persons before view v
    ids = np.arange(len(uv), dtype=np.int64) - np.repeat(bounds[:-1], np.diff(bounds))
    return Persons2D(boxes=boxes, scores=scores, ids=ids, joints=uv, conf=conf, cov=cov), bounds


class ViewDetections(dict):
    """One frame's detections, camera name -> Persons2D (read-only), every view a slice of one stacked
    Persons2D: the frame pickles as those six arrays (the read-ahead process sends it so), not six per view."""

    def __init__(self, names: Sequence[str], stacked: Persons2D, bounds: np.ndarray):
        super().__init__((name, Persons2D(*(a[lo:hi] for a in stacked)))
                         for name, lo, hi in zip(names, bounds[:-1].tolist(), bounds[1:].tolist()))
        self._packed = (list(names), stacked, bounds)

    @classmethod
    def from_keypoints(cls, names: Sequence[str], keypoints: Sequence[np.ndarray],
                       noise: Optional[NoiseModel] = None) -> "ViewDetections":
        """The detections of each view's COCO-17 keypoints (`persons_from_keypoints`), in one pass."""
        stacked = np.concatenate([np.asarray(k, dtype=np.float64).reshape(-1, NUM_JOINTS, 3) for k in keypoints]
                                 + [np.zeros((0, NUM_JOINTS, 3))])
        return cls(names, *_stacked_persons(stacked, [len(k) for k in keypoints], noise))

    def __reduce__(self):
        return ViewDetections, self._packed


def normalise_name(name: str) -> str:
    """Camera name for matching: lower case, no `_json` suffix, no separators `_ - .`, no leading zeros."""
    name = name.lower()
    if name.endswith("_json"):
        name = name[: -len("_json")]
    name = re.sub(r"[_\-.]", "", name)
    return re.sub(r"\d+", lambda m: str(int(m.group())), name)


def match_cameras(sources: Sequence[str], cameras: Sequence[str]) -> Dict[str, str]:
    """Map source names onto camera names by normalised name, or else (any name unmatched) by sorted order."""
    sources = sorted(sources)
    by_name = {normalise_name(c): c for c in cameras}
    named = {s: by_name.get(normalise_name(s)) for s in sources}
    if all(named.values()) and len(set(named.values())) == len(sources):
        return named
    if len(sources) != len(cameras):
        raise DetectionsError(f"detections name {len(sources)} cameras {list(sources)}, the calibration has "
                              f"{len(cameras)} {list(cameras)}, and the names do not match: give one folder "
                              "per calibration camera, named like it")
    return dict(zip(sources, cameras))


def _openpose_file(path: Path, layout: str) -> np.ndarray:
    """The persons of one OpenPose file as COCO-17 keypoints (P, 17, 3)."""
    return remap_to_coco17(_openpose_people(path, layout), layout)


def _openpose_people(path: Path, layout: str) -> np.ndarray:
    """The persons of one OpenPose file in its layout (P, joints, 3); DetectionsError naming the file."""
    try:
        people = orjson.loads(path.read_bytes())["people"]
        size = len(JOINT_SETS[layout])
        # per person first: two persons' values in one list are not two persons
        kp = np.array([p["pose_keypoints_2d"] for p in people], dtype=np.float64).reshape(len(people), 3 * size)
        kp = kp.reshape(-1, size, 3)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DetectionsError(f"{path}: not an OpenPose {layout} keypoints file ({type(exc).__name__}: "
                              f'{exc}); expected {{"people": [{{"pose_keypoints_2d": [x, y, c] * '
                              f"{len(JOINT_SETS[layout])}}}]}}") from None
    return kp


def numbered_frames(folder: Path) -> List[Tuple[int, Path]]:
    """The `*.json` files of one camera folder as (frame number, path), in frame order; the number is the
    last run of digits in the name. DetectionsError for a name without a number, names that differ in more
    than it (mixed namings), a number given twice, or a gap."""
    entries, patterns = [], {}
    for path in folder.glob("*.json"):
        digits = list(re.finditer(r"\d+", path.name))
        if not digits:
            raise DetectionsError(f"{path}: the file name has no frame number; name the files like OpenPose "
                                  "(NAME_000000000123_keypoints.json) or Pose2Sim (cam01.0123.json)")
        last = digits[-1]
        patterns.setdefault(path.name[:last.start()] + "#" + path.name[last.end():], path.name)
        entries.append((int(last.group()), path))
    if len(patterns) > 1:
        examples = ", ".join(sorted(patterns.values())[:3])
        raise DetectionsError(f"{folder}: mixed file namings ({examples}): keep one detector run's files per "
                              "camera folder, named alike but for the frame number")
    entries.sort()
    numbers = [n for n, _ in entries]
    for (a, first), (b, second) in zip(entries, entries[1:]):
        if b == a:
            raise DetectionsError(f"{folder}: frame {a} twice ({first.name}, {second.name}): remove one")
        if b != a + 1:
            raise DetectionsError(f"{folder}: frames {a + 1}..{b - 1} are missing (between {first.name} and "
                                  f"{second.name}); frames {numbers[0]}..{numbers[-1]} must all be there (write "
                                  'an empty {"people": []} file where the detector found nobody)')
    return entries


def _camera_folders(root: Path) -> Dict[str, List[Tuple[int, Path]]]:
    """Camera sub-folder name -> its numbered frames, of `root` or else of `root`/pose (a recording folder
    laid out as Pose2Sim's and the simulator's: calibration, pose/<camera>_json/)."""
    for base in (root, root / "pose"):
        subs = sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        files = {p.name: numbered_frames(p) for p in subs if any(p.glob("*.json"))}
        if files:
            return files
    return {}


def _check_overlap(folder: str, spans: Dict[str, Tuple[int, int]]) -> None:
    """DetectionsError if a camera's frames (first, last) share no number with any other camera's: the replay
    runs from the first to the last number of all, so a camera numbered from 9000000 and the others from 0
    meant millions of frames, each seen by one camera."""
    for name, (first, last) in spans.items():
        others = {other: span for other, span in spans.items() if other != name}
        if others and not any(a <= last and first <= b for a, b in others.values()):
            shown = ", ".join(f"{other} {a}..{b}" for other, (a, b) in sorted(others.items()))
            raise DetectionsError(f"{folder}: camera folder {name} holds frames {first}..{last}, which no other "
                                  f"camera's cover ({shown}): number every camera's files of one recording alike")


class OpenPoseFrames:
    """An OpenPose recording (see the module docstring), read a frame at a time. Frame k is frame number (the
    smallest first number of all cameras) + k; a camera whose files do not cover it has no detections there.
    Covariances from `noise` (default: the config's)."""

    def __init__(self, folder: str, layout: str, cameras: Sequence[str], noise: Optional[NoiseModel] = None):
        if layout not in JOINT_SETS:
            raise DetectionsError(f"layout {layout!r} is unknown: use one of {', '.join(sorted(JOINT_SETS))}")
        files = _camera_folders(Path(folder))
        if not files:
            raise DetectionsError(f"{folder}: no camera sub-folders with *.json files; pass the folder that holds "
                                  "one sub-folder per camera (or a recording folder with pose/)")
        self.mapping = match_cameras(list(files), cameras)
        _check_overlap(folder, {src: (entries[0][0], entries[-1][0]) for src, entries in files.items()})
        self.layout, self.noise = layout, noise
        self.start = min(entries[0][0] for entries in files.values())
        self.end = max(entries[-1][0] for entries in files.values()) + 1
        self._files = {self.mapping[src]: dict(entries) for src, entries in files.items()}

    def __len__(self) -> int:
        return self.end - self.start

    def __iter__(self) -> Iterator[Dict[str, Persons2D]]:
        return (self.read(k) for k in range(len(self)))

    def read(self, k: int) -> Dict[str, Persons2D]:
        """Frame k: camera name -> its detections (empty where the camera has no file for it)."""
        number = self.start + k
        empty = np.zeros((0, len(JOINT_SETS[self.layout]), 3))
        people = [_openpose_people(paths[number], self.layout) if number in paths else empty
                  for paths in self._files.values()]
        keypoints = remap_to_coco17(np.concatenate(people), self.layout)   # all views at once
        return ViewDetections(list(self._files), *_stacked_persons(keypoints, [len(p) for p in people], self.noise))


def load_openpose(folder: str, layout: str, cameras: Sequence[str],
                  noise: Optional[NoiseModel] = None) -> Recording:
    """All frames of an OpenPose recording (`OpenPoseFrames`)."""
    source = OpenPoseFrames(folder, layout, cameras, noise)
    return Recording(frames=list(source), mapping=source.mapping)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickler that can rebuild numpy arrays and nothing else (a pickle can run any code it names)."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "defaultdict"),
        ("builtins", "list"), ("builtins", "dict"),
    }

    def find_class(self, module, name):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a detections pickle")
        return super().find_class(module, name)


def _pickle_keys(data: dict, path: str) -> Dict[Tuple[int, int], list]:
    out = {}
    for key, value in data.items():
        m = re.fullmatch(r"(\d+)_(\d+)", str(key))
        if not m or not isinstance(value, list):
            raise DetectionsError(f'{path}: key {key!r} must be "CAMERA_FRAME" holding a list of '
                                  '{"pred": 17x3}')
        out[int(m.group(1)), int(m.group(2))] = value
    return out


class VoxelPoseFrames:
    """VoxelPose's Shelf/Campus 2D detections, {"CAMERA_FRAME": [{"pred": (17, 3) u, v, conf}, ...]}, read a
    frame at a time (the pickle itself at once: it is one object).

    The key is camera index, then frame index, as VoxelPose writes it (`'{}_{}'.format(k, i)`, k the view);
    camera k is the calibration camera named str(k), else the k-th. Covariances from `noise` (default: the
    config's).
    """

    def __init__(self, path: str, cameras: Sequence[str], noise: Optional[NoiseModel] = None):
        try:
            with open(path, "rb") as f:
                data = _NumpyOnlyUnpickler(f).load()
        except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
            raise DetectionsError(f"{path}: cannot read the detections pickle ({exc})") from None
        if not isinstance(data, dict):
            raise DetectionsError(f'{path}: expected a dict keyed "CAMERA_FRAME", got {type(data).__name__}')
        entries = _pickle_keys(data, path)
        if not entries:
            raise DetectionsError(f"{path}: the pickle holds no detections (the Campus fixture's is empty)")
        views = sorted({k for k, _ in entries})
        mapping = {str(k): (str(k) if str(k) in cameras else None) for k in views}
        if not all(mapping.values()):
            if views[-1] >= len(cameras):
                raise DetectionsError(f"{path}: camera index {views[-1]} but the calibration has {len(cameras)} "
                                      f"cameras {list(cameras)}")
            mapping = {str(k): cameras[k] for k in views}
        self.mapping, self.path, self.noise, self._entries = mapping, path, noise, entries
        self._frames = max(i for _, i in entries) + 1

    def __len__(self) -> int:
        return self._frames

    def __iter__(self) -> Iterator[Dict[str, Persons2D]]:
        return (self.read(i) for i in range(len(self)))

    def read(self, i: int) -> Dict[str, Persons2D]:
        """Frame i: camera name -> its detections."""
        keypoints = []
        for src in self.mapping:
            dets = self._entries.get((int(src), i), [])
            try:
                keypoints.append(np.array([d["pred"] for d in dets], dtype=np.float64).reshape(len(dets), NUM_JOINTS, 3))
            except (KeyError, TypeError, ValueError) as exc:
                raise DetectionsError(f'{self.path}: entry {src}_{i} must be a list of {{"pred": 17x3 array}} '
                                      f"({exc})") from None
        return ViewDetections.from_keypoints(list(self.mapping.values()), keypoints, self.noise)


def load_voxelpose_pickle(path: str, cameras: Sequence[str], noise: Optional[NoiseModel] = None) -> Recording:
    """All frames of a VoxelPose detections pickle (`VoxelPoseFrames`)."""
    source = VoxelPoseFrames(path, cameras, noise)
    return Recording(frames=list(source), mapping=source.mapping)
