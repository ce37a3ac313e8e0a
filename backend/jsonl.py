"""3D skeletons as JSON lines: one object per frame set, the format `edgepose replay --out` and the service's
`output.jsonl` write and `edgepose eval` reads (`evaluate.read_poses_jsonl`):

    {"frame": int, "t": seconds, "persons": [{"id": int, "joints": [[x, y, z] or null] * 17,
                                              "cov": [[xx, xy, xz, yy, yz, zz] or null] * 17}]}

COCO-17 order, metres and m^2 in the calibration's world frame; null where a joint is absent (confidence 0).
"""
import json
from typing import IO, Any, Dict, List, NamedTuple, Optional

import numpy as np
from edgepose.proto.joints import NUM_JOINTS
from edgepose.proto.wire import Skeletons3D


class JsonlError(ValueError):
    """A poses file that cannot be read; the message names the file, the line and what was expected."""


class FrameRecord(NamedTuple):
    frame: int
    t: float
    ids: List[int]
    joints: np.ndarray      # (persons, 17, 3) metres, NaN where null


def skeletons_to_json(skeletons: Skeletons3D, frame: int, t: float) -> Dict[str, Any]:
    """The JSON object of one frame set."""
    present = skeletons.conf > 0
    joints = np.round(skeletons.joints, 5).tolist()
    cov = skeletons.cov.tolist()
    persons = [{"id": int(pid),
                "joints": [j if ok else None for j, ok in zip(joints[p], present[p])],
                "cov": [c if ok else None for c, ok in zip(cov[p], present[p])]}
               for p, pid in enumerate(skeletons.ids.tolist())]
    return {"frame": int(frame), "t": float(t), "persons": persons}


class JsonlWriter:
    """Write frame sets to a new JSON lines file, a line at a time (readable while the service runs); `t`
    defaults to the set's time in seconds (UTC), `frame` to the running count."""

    def __init__(self, path: str):
        try:
            self._file: IO[str] = open(path, "w", buffering=1)
        except OSError as exc:
            raise ValueError(f"output file {path!r}: cannot write it ({exc.strerror}); pick a writable path") from None
        self.frames = 0

    def write(self, skeletons: Skeletons3D, frame: Optional[int] = None, t: Optional[float] = None) -> None:
        frame = self.frames if frame is None else frame
        t = skeletons.time_ns / 1e9 if t is None else t
        self._file.write(json.dumps(skeletons_to_json(skeletons, frame, t), separators=(",", ":")) + "\n")
        self.frames += 1

    def close(self) -> None:
        self._file.close()


def _joints(person: Any, where: str) -> np.ndarray:
    if not isinstance(person, dict) or not isinstance(person.get("joints"), list) \
            or len(person["joints"]) != NUM_JOINTS:
        raise JsonlError(f"{where}: a person must be an object with 'joints', {NUM_JOINTS} entries (COCO-17)")
    rows = [[np.nan] * 3 if point is None else point for point in person["joints"]]
    try:
        joints = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError):
        joints = np.zeros(0)
    if joints.shape != (NUM_JOINTS, 3) or np.isinf(joints).any():
        raise JsonlError(f"{where}: every joint must be [x, y, z] (finite metres) or null")
    return joints


def read_frames(path: str) -> List[FrameRecord]:
    """Every frame object of a poses file, in file order, validated."""
    try:
        with open(path, encoding="utf-8") as handle:
            lines = handle.read().splitlines()
    except OSError as exc:
        raise JsonlError(f"cannot read poses {path}: {exc.strerror}: pass a replay or service JSONL") from None
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            raise JsonlError(f"{where}: not JSON") from None
        if not isinstance(record, dict) or not isinstance(record.get("frame"), int) \
                or not isinstance(record.get("t"), (int, float)) or not isinstance(record.get("persons"), list):
            raise JsonlError(f"{where}: expected an object with an integer 'frame', a number 't' and 'persons'")
        persons = record["persons"]
        ids = [p.get("id") if isinstance(p, dict) else None for p in persons]
        if not all(isinstance(i, int) and i >= 0 for i in ids):
            raise JsonlError(f"{where}: every person needs an integer 'id' >= 0")
        joints = np.stack([_joints(p, where) for p in persons]) if persons else np.zeros((0, NUM_JOINTS, 3))
        records.append(FrameRecord(record["frame"], float(record["t"]), ids, joints))
    return records
