"""`edgepose export`: replay-style JSON lines to TRC, C3D and CSV, read back (C3D with ezc3d itself)."""
import csv
import json
import subprocess
import sys

import ezc3d
import numpy as np
import pytest
from edgepose.backend.export import MARKERS, ExportError, export
from edgepose.backend.jsonl import JsonlWriter
from edgepose.proto.wire import Skeletons3D

FPS = 30.0


def _write_poses(path, frames=12, gap=(4, 6)):
    """Two persons walking; person 7 leaves for frames `gap`, person 3's left wrist is absent in frame 2."""
    rng = np.random.RandomState(0)
    base = {3: rng.uniform(-1, 1, (17, 3)) + [0, 0, 1], 7: rng.uniform(-1, 1, (17, 3)) + [2, 0, 1]}
    truth = {3: np.full((frames, 17, 3), np.nan), 7: np.full((frames, 17, 3), np.nan)}
    writer = JsonlWriter(str(path))
    for k in range(frames):
        ids = [3] if gap[0] <= k < gap[1] else [3, 7]
        joints = np.stack([base[i] + [0.01 * k, 0.02 * k, 0.0] for i in ids])
        conf = np.ones((len(ids), 17))
        if k == 2:
            conf[0, 9] = 0.0
        for p, i in enumerate(ids):
            truth[i][k] = np.where(conf[p, :, None] > 0, joints[p], np.nan)
        writer.write(Skeletons3D(time_ns=int(1e9 + k * 1e9 / FPS), capture_ns={}, ids=np.array(ids),
                                 joints=joints, cov=np.zeros((len(ids), 17, 6)), conf=conf), frame=100 + k)
    writer.close()
    return truth


def _read_trc(path):
    lines = open(path).read().splitlines()
    assert lines[0].startswith("PathFileType\t4\t(X/Y/Z)")
    rate, camera_rate, frames, markers, units = lines[2].split("\t")[:5]
    names = [n for n in lines[3].split("\t")[2:] if n]
    rows = [line.split("\t") for line in lines[5:]]
    assert all(len(r) == 2 + 3 * int(markers) for r in rows)
    values = np.array([[float(c) if c else np.nan for c in r[2:]] for r in rows]).reshape(len(rows), -1, 3)
    return float(rate), int(frames), units, names, [float(r[1]) for r in rows], values


def test_trc_per_person_in_metres_y_up_with_gaps_blank(tmp_path):
    truth = _write_poses(tmp_path / "poses.jsonl")
    written = export(str(tmp_path / "poses.jsonl"), str(tmp_path / "run.trc"), "trc")
    assert sorted(written) == [str(tmp_path / "run_person3.trc"), str(tmp_path / "run_person7.trc")]
    rate, frames, units, names, times, values = _read_trc(tmp_path / "run_person7.trc")
    assert (rate, frames, units, tuple(names)) == (FPS, 12, "m", MARKERS)
    assert times[:3] == pytest.approx([0.0, 1 / FPS, 2 / FPS])
    np.testing.assert_allclose(values, truth[7][..., [1, 2, 0]], atol=1e-5)   # Pose2Sim's zup2yup
    assert np.isnan(values[4:6]).all() and not np.isnan(values[6]).any()
    _, _, _, _, _, kept = _read_trc(export(str(tmp_path / "poses.jsonl"), str(tmp_path / "z.trc"), "trc",
                                           person=3, up="z")[0])
    np.testing.assert_allclose(kept, truth[3], atol=1e-5)
    assert np.isnan(kept[2, 9]).all()


def test_c3d_reads_back_with_ezc3d(tmp_path):
    truth = _write_poses(tmp_path / "poses.jsonl")
    path = export(str(tmp_path / "poses.jsonl"), str(tmp_path / "p.c3d"), "c3d", person=7)[0]
    c3d = ezc3d.c3d(path)
    assert c3d["parameters"]["POINT"]["LABELS"]["value"] == list(MARKERS)
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(FPS)
    assert c3d["parameters"]["POINT"]["UNITS"]["value"] == ["m"]
    points = c3d["data"]["points"][:3].transpose(2, 1, 0)          # (frames, markers, 3)
    residuals = c3d["data"]["meta_points"]["residuals"][0].T
    present = ~np.isnan(truth[7][..., 0])
    np.testing.assert_allclose(points[present], truth[7][present], atol=1e-5)
    assert np.all(residuals[~present] < 0) and np.all(residuals[present] >= 0)


def test_csv_long_table_through_the_command(tmp_path):
    truth = _write_poses(tmp_path / "poses.jsonl")
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "export", str(tmp_path / "poses.jsonl"),
                             "--format", "csv", "--out", str(tmp_path / "all.csv"), "--json"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == {"files": [str(tmp_path / "all.csv")]}
    rows = list(csv.DictReader(open(tmp_path / "all.csv")))
    assert len(rows) == sum(int((~np.isnan(t[..., 0])).sum()) for t in truth.values())
    row = next(r for r in rows if r["person"] == "7" and r["frame"] == "110" and r["joint"] == "RAnkle")
    np.testing.assert_allclose([float(row[k]) for k in ("x_m", "y_m", "z_m")], truth[7][10, 16], atol=1e-5)


def test_bad_inputs_name_the_problem(tmp_path):
    _write_poses(tmp_path / "poses.jsonl")
    with pytest.raises(ExportError, match="no person 5; ids there: \\[3, 7\\]"):
        export(str(tmp_path / "poses.jsonl"), str(tmp_path / "x.trc"), "trc", person=5)
    with pytest.raises(ExportError, match="does not exist"):
        export(str(tmp_path / "poses.jsonl"), str(tmp_path / "nope" / "x.trc"), "trc")
    (tmp_path / "bad.jsonl").write_text('{"frame": 1, "t": 0, "persons": [{"id": 1, "joints": [1]}]}\n')
    with pytest.raises(ExportError, match="bad.jsonl:1: .joints. has 1 entries, expected 17"):
        export(str(tmp_path / "bad.jsonl"), str(tmp_path / "x.csv"), "csv")
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "export", str(tmp_path / "missing.jsonl"),
                             "--format", "trc", "--out", str(tmp_path / "x.trc")], capture_output=True, text=True)
    assert result.returncode == 2 and "cannot read poses" in result.stderr


@pytest.mark.parametrize("options, message", [
    (["--fps", "nan"], "--fps must be a finite frame rate > 0 (or 0: from the frames' times), got nan"),
    (["--fps", "inf"], "--fps must be a finite frame rate > 0 (or 0: from the frames' times), got inf"),
    (["--person", "-5"], "--person -5: give a person id >= 0 (or -1, the default: every person)"),
    (["--out", "{tmp}"], "output {tmp}: is a folder: give a file name, such as {tmp}/poses.c3d"),
    (["--huge-frame"], "{tmp}/poses.jsonl: frames 100..1000000000000 for 12 objects do not fit in memory as one "
                       "uniformly sampled track: fix the frame numbers")])
def test_bad_options_and_frame_numbers_are_refused_in_one_line(tmp_path, options, message):
    """NaN and inf frame rates were written into the files, --person -5 exported every person, a folder as
    --out and a frame number far from the others gave tracebacks (IsADirectoryError, MemoryError)."""
    _write_poses(tmp_path / "poses.jsonl")
    if options == ["--huge-frame"]:
        lines = (tmp_path / "poses.jsonl").read_text().splitlines()
        last = dict(json.loads(lines[-1]), frame=10 ** 12)
        (tmp_path / "poses.jsonl").write_text("\n".join(lines[:-1] + [json.dumps(last)]) + "\n")
        options = []
    options = [o.format(tmp=tmp_path) for o in options]
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "export", str(tmp_path / "poses.jsonl"),
                             "--format", "c3d", "--out", str(tmp_path / "x.c3d"), *options],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["edgepose: error: " + message.format(tmp=tmp_path)]
    assert not (tmp_path / "x.c3d").exists()
