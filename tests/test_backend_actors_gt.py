"""actorsGT.mat loader on the real Shelf and Campus fixtures, and its errors on malformed files."""
import os

import numpy as np
import pytest
import scipy.io
from edgepose.backend.actors_gt import ActorsGTError, load_actors_gt
from edgepose.backend.metrics import SHELF14, pcp
from helpers_geom import DATA, needs_data


def _raw(path):
    """The actor3D cells as scipy reads them: [actor][frame] -> array."""
    cells = scipy.io.loadmat(path)["actor3D"]
    return [[cells[0, a][f, 0] for f in range(cells[0, a].shape[0])] for a in range(cells.shape[1])]


@needs_data
@pytest.mark.parametrize("dataset, actors", [("shelf", 4), ("campus", 3)])
def test_loads_both_fixtures_with_nan_for_absent_actors(dataset, actors):
    path = os.path.join(DATA, dataset, "actorsGT.mat")
    gt = load_actors_gt(path)
    raw = _raw(path)
    assert gt.shape == (actors, len(raw[0]), len(SHELF14), 3)
    for a, frames in enumerate(raw):
        for f, joints in enumerate(frames):
            if joints.size:
                np.testing.assert_array_equal(gt[a, f], joints)
            else:
                assert np.isnan(gt[a, f]).all()
    present = np.isfinite(gt).all(axis=(2, 3))
    assert present.any() and not present.all()  # both fixtures have absent actors
    heights = gt[..., 13, 2] - gt[..., [0, 5], 2].min(axis=-1)  # top head above the lower ankle, metres
    assert np.all((heights[present] > 1.4) & (heights[present] < 2.2))


@needs_data
def test_ground_truth_scores_full_pcp_against_itself():
    gt = load_actors_gt(os.path.join(DATA, "shelf", "actorsGT.mat"))
    predictions = [gt[np.isfinite(gt[:, f]).all(axis=(1, 2)), f] for f in range(gt.shape[1])]
    result = pcp(predictions, gt)
    present = result.frames > 0
    assert np.all(result.per_actor[present] == 1.0) and result.average == 1.0


def _write(path, actor3d):
    scipy.io.savemat(str(path), {"actor3D": actor3d})
    return str(path)


def test_rejects_files_that_are_not_matlab(tmp_path):
    path = tmp_path / "actorsGT.mat"
    path.write_bytes(b"not a mat file at all")
    with pytest.raises(ActorsGTError, match="cannot read as a MATLAB file"):
        load_actors_gt(str(path))
    with pytest.raises(ActorsGTError, match="cannot read"):
        load_actors_gt(str(tmp_path / "missing.mat"))


def test_rejects_a_file_without_actor3d(tmp_path):
    path = tmp_path / "other.mat"
    scipy.io.savemat(str(path), {"something": np.zeros(3)})
    with pytest.raises(ActorsGTError, match=r"no 'actor3D' variable \(found \['something'\]\)"):
        load_actors_gt(str(path))


def test_rejects_wrong_joint_arrays_and_uneven_actors(tmp_path):
    frames = np.empty((2, 1), dtype=object)
    frames[0, 0], frames[1, 0] = np.zeros((14, 3)), np.zeros((13, 3))
    cells = np.empty((1, 1), dtype=object)
    cells[0, 0] = frames
    with pytest.raises(ActorsGTError, match=r"actor 1, frame 1: expected a finite 14x3 array .* \(13, 3\)"):
        load_actors_gt(_write(tmp_path / "bad.mat", cells))
    short = np.empty((1, 1), dtype=object)
    short[0, 0] = np.zeros((14, 3))
    uneven = np.empty((1, 2), dtype=object)
    uneven[0, 0], uneven[0, 1] = frames[:1], np.concatenate([frames[:1], short])
    with pytest.raises(ActorsGTError, match="different frame counts"):
        load_actors_gt(_write(tmp_path / "uneven.mat", uneven))
