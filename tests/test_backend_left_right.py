"""Left/right consistency per view (backend.left_right): mirrored views swapped back, correct views left alone;
the triangulation settings from the config to the pipeline."""
import numpy as np
import pytest
from edgepose.backend.left_right import PAIRS, SwapCheck, undo_swaps
from edgepose.backend.triangulation import Refinement, triangulate
from edgepose.proto.camera import CameraRig
from edgepose.proto.joints import FLIP
from helpers_geom import random_people, ring_rig


def scene(seed, cameras=5, persons=3, noise_px=2.0):
    """Noisy detections (joints, conf, cov) of random people in a ring rig with distortion, and the truth."""
    rng = np.random.RandomState(seed)
    rig = ring_rig(cameras, rng)
    people = random_people(persons, rng)
    joints = rig.project(people) + rng.normal(0, noise_px, (persons, 17, cameras, 2))
    conf = rng.uniform(0.5, 1.0, (persons, 17, cameras))
    cov = np.tile([noise_px ** 2, 0.0, noise_px ** 2], (persons, 17, cameras, 1))
    return rig, people, joints, conf, cov


def mirror(arrays, p, c, joints_of=slice(None)):
    """The detection arrays with person p's joints `joints_of` in view c replaced by their mirror images."""
    out = [a.copy() for a in arrays]
    index = np.arange(17)[joints_of]
    for a, b in zip(out, arrays):
        a[p, index, c] = b[p, np.array(FLIP)[index], c]
    return out


def test_pairs_are_the_coco17_mirror_pairs():
    assert PAIRS.tolist() == [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14], [15, 16]]


def separation(joints):
    """Pixel distance (P, C, pairs) between the left and right detection of each pair."""
    return np.linalg.norm(joints[:, PAIRS[:, 0]] - joints[:, PAIRS[:, 1]], axis=-1).transpose(0, 2, 1)


@pytest.mark.parametrize("cameras", [3, 5, 8])
def test_mirrored_view_is_swapped_back(cameras):
    rig, people, *detections = scene(cameras, cameras=cameras)
    bad = mirror(detections, 0, 1)                              # person 0 mirrored in view 1 (seen from behind)
    bad = mirror(bad, 2, cameras - 1, slice(11, 17))            # person 2's legs mirrored in the last view
    mirrored = np.zeros((3, cameras, len(PAIRS)), dtype=bool)
    mirrored[0, 1] = mirrored[2, cameras - 1, 5:] = True       # legs: pairs (11, 12), (13, 14), (15, 16)
    joints, conf, cov, swapped = undo_swaps(rig, *bad)
    # Every pair whose detections lie clearly apart is swapped back; closer ones (eyes at 5 m: a few pixels)
    # may stay; nothing else is touched.
    clear = separation(detections[0]) > 12.0
    assert (swapped <= mirrored).all() and (swapped >= mirrored & clear).all()
    assert (mirrored & clear).sum() >= 5
    undone = mirror([joints, conf, cov], 0, 1, np.where(np.repeat(mirrored[0, 1] & ~swapped[0, 1], 2))[0] + 1)
    undone = mirror(undone, 2, cameras - 1, np.where(np.repeat(mirrored[2, -1] & ~swapped[2, -1], 2))[0] + 1)
    for ours, original in zip(undone, detections):
        np.testing.assert_array_equal(ours, original)
    # and the joints swapped back triangulate closer to the truth
    paper = Refinement(method="paper")   # no gate: the refined method would drop the mirrored view instead
    errors = [np.linalg.norm(triangulate(rig, *d, outlier_px=1e9, refinement=paper).points - people, axis=-1)
              for d in (bad, (joints, conf, cov))]
    fixed = np.zeros((3, 17), dtype=bool)
    for p, _, q in np.argwhere(swapped):
        fixed[p, PAIRS[q]] = True
    assert errors[1][fixed].mean() < 0.5 * errors[0][fixed].mean()


def test_correct_views_are_not_swapped():
    """60 noisy scenes each (people at 3-7 m, 3-8 views, some side-on): at 2 px nothing is swapped; at 3 px
    no limb, and the odd eye or ear pair whose detections noise has moved about as far as they are apart."""
    for noise_px in (2.0, 3.0):
        face = decisions = 0
        for seed in range(60):
            rig, _, *detections = scene(100 + seed, cameras=3 + seed % 6, noise_px=noise_px)
            joints, _, _, swapped = undo_swaps(rig, *detections)
            assert not swapped[..., 2:].any(), (noise_px, seed)
            face += swapped.sum()
            decisions += swapped.size
            assert (joints[:, 5:] == detections[0][:, 5:]).all()
        assert face == 0 if noise_px == 2.0 else face < 0.002 * decisions, (noise_px, face)


def test_two_views_and_missing_joints_are_left_alone():
    rig, _, *detections = scene(3, cameras=4)
    bad = mirror(detections, 0, 2)
    two = [a[:, :, :2].copy() for a in mirror(detections, 0, 1)]   # two views cannot outvote each other
    out = undo_swaps(CameraRig(list(rig)[:2]), *two)
    assert not out[3].any()
    bad[1][0, [5, 6], 0] = 0.0                              # person 0's shoulders unseen in views 0 and 1:
    bad[1][0, [5, 6], 1] = 0.1                              # two views left for that pair
    joints, _, _, swapped = undo_swaps(rig, *bad)
    assert not swapped[0, 2, 2] and swapped[0, 2, 3:].sum() >= 3 and swapped[0, 2].sum() == swapped.sum()
    assert (swapped[0, 2, 3:] >= (separation(detections[0])[0, 2, 3:] > 12.0)).all()
    assert (joints[0, [5, 6], 2] == bad[0][0, [5, 6], 2]).all()


def test_settings():
    rig, _, *detections = scene(4)
    bad = mirror(detections, 1, 0)
    joints, conf, cov, swapped = undo_swaps(rig, *bad, check=SwapCheck(enabled=False))
    assert not swapped.any() and all((a == b).all() for a, b in zip((joints, conf, cov), bad))
    # An impossible margin turns it off too; a ratio of 1 still swaps the clear case.
    assert not undo_swaps(rig, *bad, check=SwapCheck(margin_px=1e6))[3].any()
    assert undo_swaps(rig, *bad, check=SwapCheck(ratio=1.0))[3][1, 0, 2:].all()
    with pytest.raises(ValueError, match="ratio must be in"):
        undo_swaps(rig, *bad, check=SwapCheck(ratio=0.0))
    with pytest.raises(ValueError, match="expected joints"):
        undo_swaps(rig, bad[0][:, :, :2], bad[1], bad[2])


def test_pipeline_takes_the_settings_from_the_config(tmp_path):
    """The triangulation keys reach the pipeline (real YAML on disk); a bad value is refused by name."""
    from edgepose.backend.pipeline import pipeline_from_config
    from edgepose.proto.config import ConfigError, load_backend_config
    path = tmp_path / "backend.yaml"
    path.write_text("triangulation:\n  method: paper\n  robust_loss: cauchy\n  robust_scale: 3.0\n  gate: 6.0\n"
                    "  swap_check: false\n  swap_ratio: 0.4\n  swap_margin_px: 20.0\n")
    rig = ring_rig(3, np.random.RandomState(0))
    pipeline = pipeline_from_config(list(rig), load_backend_config(str(path)))
    assert pipeline.refinement == Refinement(method="paper", robust_loss="cauchy", robust_scale=3.0, gate=6.0)
    assert pipeline.swap_check == SwapCheck(enabled=False, ratio=0.4, margin_px=20.0)
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    defaults = pipeline_from_config(list(rig), load_backend_config(str(empty)))
    assert defaults.refinement == Refinement() and defaults.swap_check == SwapCheck()
    path.write_text("triangulation:\n  robust_loss: tukey\n")
    with pytest.raises(ConfigError, match="triangulation.robust_loss"):
        load_backend_config(str(path))
