"""3D skeletons as JSON lines: one object per frame set, the format `edgepose replay --out` and the service's
`output.jsonl` write and `edgepose eval` reads (`evaluate.read_poses_jsonl`):

    {"frame": int, "t": seconds, "persons": [{"id": int, "joints": [[x, y, z] or null] * 17,
                                              "cov": [[xx, xy, xz, yy, yz, zz] or null] * 17}]}

COCO-17 order, metres and m^2 in the calibration's world frame; null where a joint is absent (confidence 0).
"""
import json
import multiprocessing
import queue
import signal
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



def _write_all(writer: JsonlWriter, items, errors) -> None:
    """The background writer's loop: (skeletons, frame, t) until None; an error goes to `errors`, and it stops."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the caller's to handle
    try:
        for item in iter(items.get, None):
            writer.write(*item)
        writer.close()
    except (OSError, ValueError) as exc:
        errors.put(f"{type(exc).__name__}: {exc}")


class BackgroundJsonlWriter:
    """`JsonlWriter` in a forked process: `write` only queues the skeletons (a pickle of a few arrays), the JSON
    is formatted and written behind the caller's back, in order, the same bytes. The file is opened here (an
    unwritable path fails at once); an error while writing is raised at the next `write` or at `close`, which
    waits for every line to be written."""

    def __init__(self, path: str, depth: int = 64):
        self.path = path
        writer = JsonlWriter(path)
        context = multiprocessing.get_context("fork")
        self._items, self._errors = context.Queue(depth), context.Queue()
        self._process = context.Process(target=_write_all, args=(writer, self._items, self._errors),
                                        name="edgepose-writer", daemon=True)
        self._process.start()
        writer.close()   # this process's copy of the file; the writer's own stays open
        self.frames = 0

    def _check(self) -> None:
        try:
            message = self._errors.get_nowait()
        except queue.Empty:
            if self._process.exitcode not in (None, 0):
                raise ValueError(f"output file {self.path!r}: the writer process ended (exit code "
                                 f"{self._process.exitcode})") from None
            return
        raise ValueError(f"output file {self.path!r}: cannot write it ({message})")

    def write(self, skeletons: Skeletons3D, frame: Optional[int] = None, t: Optional[float] = None) -> None:
        self._check()
        while True:
            try:
                self._items.put((skeletons, frame, t), timeout=0.5)
                break
            except queue.Full:   # the writer is behind, or gone
                self._check()
        self.frames += 1

    def close(self) -> None:
        if self._process.is_alive():
            self._items.put(None)
        self._process.join()
        self._items.close()
        self._check()
