"""Cross-view association on synthetic scenes: people, 3-16 cameras, noise, misses, false detections."""
import numpy as np
import pytest
from edgepose.backend.association import associate, epipolar_costs, gather
from edgepose.backend.triangulation import triangulate
from helpers_geom import random_people, ring_rig


def detect(rig, people, rng, noise_px=2.0, miss_joint=0.15, miss_person=0.1, false_per_view=1):
    """Shuffled per-camera detections and, for each, the true person index (-1 for a false detection)."""
    pixels = rig.project(people)  # (P, J, C, 2)
    visible = rig.in_image(pixels) & (rig.world_to_camera(people)[..., 2] > 0)
    joints, conf, cov, truth = [], [], [], []
    for c, cam in enumerate(rig):
        seen = [p for p in range(len(people))
                if visible[p, :, c].mean() > 0.7 and rng.uniform() >= miss_person]
        j = [pixels[p, :, c] + rng.normal(0, noise_px, (17, 2)) for p in seen]
        k = [np.where(visible[p, :, c] & (rng.uniform(size=17) > miss_joint), rng.uniform(0.5, 1.0, 17), 0.0)
             for p in seen]
        ids = list(seen)
        for _ in range(false_per_view):  # a person-shaped false detection somewhere in the image
            centre = rng.uniform([100, 100], [cam.size[0] - 100, cam.size[1] - 100])
            j.append(centre + rng.normal(0, 40, (17, 2)))
            k.append(rng.uniform(0.4, 0.9, 17))
            ids.append(-1)
        order = rng.permutation(len(ids))
        joints.append(np.array(j).reshape(-1, 17, 2)[order])
        conf.append(np.array(k).reshape(-1, 17)[order])
        cov.append(np.tile([noise_px ** 2, 0.0, noise_px ** 2], (len(ids), 17, 1)))
        truth.append(np.array(ids, dtype=int).reshape(-1)[order])
    return joints, conf, cov, truth


def true_groups(truth, min_views=2):
    groups = {}
    for c, ids in enumerate(truth):
        for p, person in enumerate(ids):
            if person >= 0:
                groups.setdefault(person, []).append((c, p))
    return sorted(g for g in groups.values() if len(g) >= min_views)


@pytest.mark.parametrize("num_cameras, num_people, seed", [
    (3, 2, 0), (4, 3, 1), (5, 4, 2), (8, 5, 3), (12, 6, 4), (16, 6, 5), (16, 4, 6), (6, 6, 7)])
def test_association_recovers_people(num_cameras, num_people, seed):
    rng = np.random.RandomState(seed)
    rig = ring_rig(num_cameras, rng)
    people = random_people(num_people, rng)
    joints, conf, cov, truth = detect(rig, people, rng)
    groups = associate(rig, joints, conf, gate=0.05, min_conf=0.3, min_views=2)
    assert groups == true_groups(truth)
    # The groups triangulate onto the people within the noise: 2 px at 4-6 m with f = 400-550 px is 1.5-3 cm
    # per view, so the median joint error stays below 5 cm even for joints seen in two views only.
    out = triangulate(rig, *gather(groups, joints, conf, cov))
    for group, points, valid in zip(groups, out.points, out.valid):
        person = truth[group[0][0]][group[0][1]]
        error = np.linalg.norm(points[valid] - people[person][valid], axis=-1)
        assert valid.sum() >= 12 and np.median(error) < 0.05


def test_gate_vetoes_and_min_views():
    rng = np.random.RandomState(10)
    rig = ring_rig(4, rng)
    people = random_people(3, rng)
    joints, conf, cov, truth = detect(rig, people, rng, miss_person=0.0, false_per_view=0)
    assert associate(rig, joints, conf, gate=1e-6) == []  # every pair vetoed: nobody in two views
    assert associate(rig, joints, conf, min_views=4) == true_groups(truth, min_views=4)
    groups = associate(rig, joints, conf, min_views=1)
    assert groups == true_groups(truth, min_views=1) and len(groups) == 3


def test_missing_views_and_empty_input():
    rng = np.random.RandomState(11)
    rig = ring_rig(4, rng)
    people = random_people(2, rng)
    joints, conf, cov, truth = detect(rig, people, rng, miss_person=0.0, false_per_view=0)
    joints[0], conf[0], truth[0] = joints[0][:0], conf[0][:0], truth[0][:0]  # the seed view sees nobody
    conf[2][:] = 0.0  # view 2's detections have no confident joints: comparable with nothing
    groups = associate(rig, joints, conf)
    truth[2] = -np.ones_like(truth[2])
    assert groups == true_groups(truth)
    empty = [np.zeros((0, 17, 2))] * 4
    assert associate(rig, empty, [np.zeros((0, 17))] * 4) == []
    out = gather([], empty, [np.zeros((0, 17))] * 4, [np.zeros((0, 17, 3))] * 4)
    assert [a.shape for a in out] == [(0, 17, 4, 2), (0, 17, 4), (0, 17, 4, 3)]


def test_epipolar_costs_are_zero_on_truth_and_symmetric():
    rng = np.random.RandomState(12)
    rig = ring_rig(3, rng)
    people = random_people(2, rng)
    xn = rig.undistort_points(rig.project(people))  # (P, J, C, 2)
    homog = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
    E = rig.essential_matrices()
    mask = np.ones((2, 17), dtype=bool)
    ab = epipolar_costs(E[[0, 0], 1], homog[:, :, 0], mask, homog[:, :, 1], mask)
    ba = epipolar_costs(E[[1, 1], 0], homog[:, :, 1], mask, homog[:, :, 0], mask)
    np.testing.assert_allclose(np.diag(ab), 0.0, atol=1e-12)
    np.testing.assert_allclose(ab, ba.T, atol=1e-12)
    assert ab[0, 1] > 0.01 and ab[1, 0] > 0.01
    few = mask.copy()
    few[:, 2:] = False
    assert np.isnan(epipolar_costs(E[[0, 0], 1], homog[:, :, 0], few, homog[:, :, 1], mask)).all()


def test_bad_input_shapes():
    rig = ring_rig(2, np.random.RandomState(0))
    with pytest.raises(ValueError, match="one joints and one conf array per camera"):
        associate(rig, [np.zeros((1, 17, 2))], [np.zeros((1, 17))])
    with pytest.raises(ValueError, match="camera 1: expected joints"):
        associate(rig, [np.zeros((1, 17, 2)), np.zeros((1, 17, 3))], [np.zeros((1, 17))] * 2)
