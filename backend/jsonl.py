"""3D skeletons as JSON lines: one object per frame set, the format `edgepose replay --out` and the service's
`output.jsonl` write and `edgepose eval` reads (`evaluate.read_poses_jsonl`):

    {"frame": int, "t": seconds, "persons": [{"id": int, "joints": [[x, y, z] or null] * 17,
                                              "cov": [[xx, xy, xz, yy, yz, zz] or null] * 17}]}

COCO-17 order, metres and m^2 in the calibration's world frame; null where a joint is absent (confidence 0).
"""
import json
from typing import IO, Any, Dict, Optional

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

