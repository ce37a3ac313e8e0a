"""3D skeletons (replay / service JSON lines) as the files biomechanics and analysis tools read.

- TRC (OpenSim, Pose2Sim): one file per person id, tab-separated, metres, uniformly sampled at the recording's
  frame rate, blank cells where a joint is absent. OpenSim's convention is Y up; the world frame here is Z up,
  so points are turned as Pose2Sim's `zup2yup` does ((x, y, z) -> (y, z, x), a rotation, not a mirror) unless
  `up="z"` keeps them.
- C3D (Vicon, Visual3D, OpenSim, ezc3d): one file per person id, written with ezc3d (the C3D reader/writer of
  the pyomeca biomechanics tools); metres, world frame as is (C3D is Z up), residual -1 for absent joints.
- CSV: one long table of every person: frame, time_s, person, joint, x_m, y_m, z_m (present joints only).

Marker names are Pose2Sim's COCO-17 names (Nose, LEye, ..., RAnkle).
"""
import csv
import os
from typing import Dict, List, NamedTuple

import numpy as np
from edgepose.proto.joints import NUM_JOINTS

from .evaluate import EvaluationError, read_frames_jsonl

MARKERS = ("Nose", "LEye", "REye", "LEar", "REar", "LShoulder", "RShoulder", "LElbow", "RElbow", "LWrist",
           "RWrist", "LHip", "RHip", "LKnee", "RKnee", "LAnkle", "RAnkle")
FORMATS = ("trc", "c3d", "csv")
assert len(MARKERS) == NUM_JOINTS


class ExportError(ValueError):
    """An export that cannot be written; the message names the input or output and the fix."""


class Tracks(NamedTuple):
    frames: np.ndarray               # (F,) consecutive frame numbers, first to last of the recording
    fps: float
    persons: Dict[int, np.ndarray]   # id -> (F, 17, 3) metres, NaN where absent


def tracks_from_jsonl(path: str, fps: float = 0.0) -> Tracks:
    """Per person id, its joints over every frame from the first to the last; `fps` 0 takes the rate from the
    objects' times ("t") per frame number."""
    try:
        records = read_frames_jsonl(path)
    except EvaluationError as exc:
        raise ExportError(str(exc)) from None
    numbers = np.array(sorted(records))
    if fps <= 0:
        times = np.array([np.nan if records[k].t is None else records[k].t for k in numbers])
        steps = np.diff(times) / np.diff(numbers) if len(numbers) > 1 else np.zeros(0)
        if len(steps) == 0 or not np.all(np.isfinite(steps)) or np.median(steps) <= 0:
            raise ExportError(f"{path}: cannot tell the frame rate from the times: pass --fps")
        fps = float(1.0 / np.median(steps))
    persons: Dict[int, np.ndarray] = {}
    try:
        frames = np.arange(numbers[0], numbers[-1] + 1)
        for number in numbers:
            record = records[number]
            if np.any(record.ids < 0):
                raise ExportError(f"{path}: frame {number} has a person without an 'id': export needs the track ids")
            for pid, joints in zip(record.ids.tolist(), record.joints):
                track = persons.setdefault(pid, np.full((len(frames), NUM_JOINTS, 3), np.nan))
                track[number - frames[0]] = joints
    except MemoryError:   # a frame number far from the others
        raise ExportError(f"{path}: frames {numbers[0]}..{numbers[-1]} for {len(numbers)} objects do not fit in "
                          "memory as one uniformly sampled track: fix the frame numbers") from None
    return Tracks(frames, fps, persons)


def _outputs(out: str, ids: List[int], ext: str) -> Dict[int, str]:
    """One path per person: `out` itself for one person, else `<stem>_person<ID><ext>` beside it."""
    if len(ids) == 1:
        return {ids[0]: out}
    stem = os.path.splitext(out)[0]
    return {pid: "%s_person%d%s" % (stem, pid, ext) for pid in ids}


def _yup(points: np.ndarray) -> np.ndarray:
    return points[..., [1, 2, 0]]


def write_trc(path: str, points: np.ndarray, frames: np.ndarray, fps: float) -> None:
    """OpenSim's TRC (PathFileType 4): header, marker names, X/Y/Z columns, a row per frame."""
    count = len(frames)
    header = [
        "PathFileType\t4\t(X/Y/Z)\t%s" % os.path.basename(path),
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        "%g\t%g\t%d\t%d\tm\t%g\t%d\t%d" % (fps, fps, count, NUM_JOINTS, fps, 1, count),
        "Frame#\tTime\t" + "\t\t\t".join(MARKERS) + "\t\t",
        "\t\t" + "\t".join("X%d\tY%d\tZ%d" % (i, i, i) for i in range(1, NUM_JOINTS + 1)),
    ]
    cells = np.char.mod("%.6f", np.nan_to_num(points.reshape(count, -1)))
    cells[np.isnan(points.reshape(count, -1))] = ""
    rows = ["%d\t%.9f\t%s" % (i + 1, i / fps, "\t".join(row)) for i, row in enumerate(cells.tolist())]
    with open(path, "w", newline="\n") as handle:
        handle.write("\n".join(header + rows) + "\n")


def write_c3d(path: str, points: np.ndarray, fps: float) -> None:
    """C3D through ezc3d: points (4, markers, frames) in metres, residual -1 where a joint is absent."""
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(MARKERS)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    absent = np.isnan(points[..., 0])                                  # (F, J)
    data = np.ones((4, NUM_JOINTS, len(points)))
    data[:3] = np.nan_to_num(points).transpose(2, 1, 0)
    c3d["data"]["points"] = data
    c3d["data"]["meta_points"]["residuals"] = np.where(absent.T, -1.0, 0.0)[None]
    c3d["data"]["meta_points"]["camera_masks"] = np.zeros((7, NUM_JOINTS, len(points)), dtype=bool)
    c3d.write(path)


def write_csv(path: str, tracks: Tracks) -> int:
    """The long table of every present joint; returns the number of rows."""
    rows = 0
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "time_s", "person", "joint", "x_m", "y_m", "z_m"])
        for pid in sorted(tracks.persons):
            track = tracks.persons[pid]
            for f, j in zip(*np.nonzero(~np.isnan(track[..., 0]))):
                x, y, z = track[f, j]
                writer.writerow([int(tracks.frames[f]), "%.6f" % ((tracks.frames[f] - tracks.frames[0]) / tracks.fps),
                                 pid, MARKERS[j], "%.6f" % x, "%.6f" % y, "%.6f" % z])
                rows += 1
    return rows


def export(poses: str, out: str, fmt: str, *, fps: float = 0.0, person: int = -1, up: str = "y") -> List[str]:
    """Write `poses` (JSON lines) as `fmt` to `out`; returns the files written."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    if up not in ("y", "z"):
        raise ExportError(f"up axis {up!r}: use y (OpenSim) or z (the world frame)")
    if os.path.isdir(out):
        raise ExportError(f"output {out}: is a folder: give a file name, such as {os.path.join(out, 'poses.' + fmt)}")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise ExportError(f"output {out}: folder {folder} does not exist or is not writable")
    tracks = tracks_from_jsonl(poses, fps)
    if person >= 0:
        if person not in tracks.persons:
            raise ExportError(f"{poses}: no person {person}; ids there: {sorted(tracks.persons)}")
        tracks = tracks._replace(persons={person: tracks.persons[person]})
    if not tracks.persons:
        raise ExportError(f"{poses}: no person in any frame: nothing to export")
    if fmt == "csv":
        write_csv(out, tracks)
        return [out]
    paths = _outputs(out, sorted(tracks.persons), "." + fmt)
    for pid, path in paths.items():
        points = tracks.persons[pid]
        if fmt == "trc":
            write_trc(path, _yup(points) if up == "y" else points, tracks.frames, tracks.fps)
        else:
            write_c3d(path, points, tracks.fps)
    return list(paths.values())
