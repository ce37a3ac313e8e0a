"""3D skeletons as JSON lines: one object per frame set, the format `edgepose replay --out` and the service's
`output.jsonl` write and `edgepose eval` reads:

    {"frame": int, "t": seconds, "persons": [{"id": int, "joints": [[x, y, z] or null] * 17,
                                              "cov": [[xx, xy, xz, yy, yz, zz] or null] * 17}]}

COCO-17 order, metres and m^2 in the calibration's world frame; null where a joint is absent (confidence 0).
"""
import json
from typing import IO, Any, Dict, Iterator, List, Optional

import numpy as np
from edgepose.proto.wire import Skeletons3D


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
    """Append frame sets to a JSON lines file; `t` defaults to the set's time in seconds (UTC)."""

    def __init__(self, path: str):
        try:
            self._file: IO[str] = open(path, "w")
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


def read_jsonl(path: str) -> Iterator[Dict[str, Any]]:
    """The frame objects of a JSON lines file, in order."""
    with open(path) as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def joints_array(frame: Dict[str, Any], num_joints: int = 17) -> List[np.ndarray]:
    """Per person of a frame object, its joints (17, 3) with NaN where absent."""
    return [np.array([j if j is not None else [np.nan] * 3 for j in p["joints"]], dtype=float).reshape(num_joints, 3)
            for p in frame["persons"]]
