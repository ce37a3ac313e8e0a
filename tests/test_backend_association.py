"""Cross-view association on synthetic scenes: people, 3-16 cameras, noise, misses, false detections."""
import os

import numpy as np
import pytest
from edgepose.backend.association import associate, gather
from edgepose.backend.epipolar import epipolar_costs
from edgepose.backend.triangulation import triangulate
from edgepose.proto.calibration import load_calibration
from edgepose.proto.camera import CameraRig
from edgepose.proto.wire import Persons2D
from helpers_geom import DATA, needs_data, random_people, ring_rig


def persons(joints, conf, noise_px=2.0):
    """Persons2D of detections (P, J, 2), (P, J) (boxes from the confident joints)."""
    P, J = conf.shape
    boxes = np.concatenate([joints.min(1), joints.max(1)], axis=-1) if P else np.zeros((0, 4))
    cov = np.tile([noise_px ** 2, 0.0, noise_px ** 2], (P, J, 1))
    return Persons2D(boxes, np.ones(P), np.arange(P), joints, conf, np.where(conf[..., None] > 0, cov, 0.0))


def detect(rig, people, rng, noise_px=2.0, miss_joint=0.15, miss_person=0.1, false_per_view=1):
    """Shuffled per-camera Persons2D and, for each detection, the true person index (-1 for a false one)."""
    pixels = rig.project(people)  # (P, J, C, 2)
    visible = rig.in_image(pixels) & (rig.world_to_camera(people)[..., 2] > 0)
    detections, truth = [], []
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
        detections.append(persons(np.array(j).reshape(-1, 17, 2)[order], np.array(k).reshape(-1, 17)[order],
                                  noise_px))
        truth.append(np.array(ids, dtype=int).reshape(-1)[order])
    return detections, truth


def true_groups(truth, min_views=2):
    """The (H, V) groups a perfect association returns, in associate()'s order."""
    people = sorted({p for ids in truth for p in ids if p >= 0})
    groups = np.array([[int(np.flatnonzero(ids == p)[0]) if p in ids else -1 for ids in truth] for p in people],
                      dtype=np.int64).reshape(-1, len(truth))
    groups = groups[(groups >= 0).sum(1) >= min_views]
    return groups[np.lexsort(np.where(groups >= 0, groups, np.iinfo(np.int64).max).T[::-1])]


def run(rig, detections, **kwargs):
    return associate(rig, list(range(len(rig))), detections, **kwargs)


@pytest.mark.parametrize("num_cameras, num_people, seed", [
    (3, 2, 0), (4, 3, 1), (5, 4, 2), (8, 5, 3), (12, 6, 4), (16, 6, 5), (16, 4, 6), (6, 6, 7)])
def test_association_recovers_people(num_cameras, num_people, seed):
    rng = np.random.RandomState(seed)
    rig = ring_rig(num_cameras, rng)
    people = random_people(num_people, rng)
    detections, truth = detect(rig, people, rng)
    groups = run(rig, detections, gate=0.05, min_conf=0.3, min_views=2)
    np.testing.assert_array_equal(groups, true_groups(truth))
    # The groups triangulate onto the people within the noise: 2 px at 4-6 m with f = 400-550 px is 1.5-3 cm
    # per view, so the median joint error stays below 5 cm even for joints seen in two views only.
    out = triangulate(rig, *gather(groups, list(range(num_cameras)), detections, num_cameras))
    for group, points, valid in zip(groups, out.points, out.valid):
        v = int(np.flatnonzero(group >= 0)[0])
        error = np.linalg.norm(points[valid] - people[truth[v][group[v]]][valid], axis=-1)
        assert valid.sum() >= 12 and np.median(error) < 0.05


def test_many_random_scenes():
    """60 random scenes (1-6 people, 3-16 cameras, 3 px noise, 2 false detections per view)."""
    wrong = 0
    for seed in range(60):
        rng = np.random.RandomState(1000 + seed)
        rig = ring_rig(rng.randint(3, 17), rng)
        detections, truth = detect(rig, random_people(rng.randint(1, 7), rng), rng, noise_px=3.0,
                                   false_per_view=2)
        groups = run(rig, detections)
        expected = true_groups(truth)
        wrong += groups.shape != expected.shape or not (groups == expected).all()
    assert wrong == 0


@pytest.mark.parametrize("seed", [1001, 1010, 1012])
def test_refinement_undoes_greedy_mistakes(seed):
    rng = np.random.RandomState(seed)  # scenes of the sweep above where the greedy pass alone errs
    rig = ring_rig(rng.randint(3, 17), rng)
    detections, truth = detect(rig, random_people(rng.randint(1, 7), rng), rng)
    expected = true_groups(truth)
    greedy = run(rig, detections, refine=False)
    assert greedy.shape != expected.shape or not (greedy == expected).all()
    np.testing.assert_array_equal(run(rig, detections), expected)


def test_subset_of_views_in_any_order():
    rng = np.random.RandomState(13)
    rig = ring_rig(6, rng)
    detections, truth = detect(rig, random_people(4, rng), rng)
    views = [4, 1, 5, 2]
    groups = associate(rig, views, [detections[c] for c in views])
    np.testing.assert_array_equal(groups, true_groups([truth[c] for c in views]))
    joints, conf, cov = gather(groups, views, [detections[c] for c in views], len(rig))
    assert joints.shape == (len(groups), 17, 6, 2) and not conf[:, :, [0, 3]].any()
    g, v = 0, int(np.flatnonzero(groups[0] >= 0)[0])
    np.testing.assert_array_equal(joints[g, :, views[v]], detections[views[v]].joints[groups[g, v]])
    np.testing.assert_array_equal(cov[g, :, views[v]], detections[views[v]].cov[groups[g, v]])


def test_gate_vetoes_and_min_views():
    rng = np.random.RandomState(10)
    rig = ring_rig(4, rng)
    detections, truth = detect(rig, random_people(3, rng), rng, miss_person=0.0, false_per_view=0)
    assert run(rig, detections, gate=1e-6).shape == (0, 4)  # every pair vetoed: nobody in two views
    np.testing.assert_array_equal(run(rig, detections, min_views=4), true_groups(truth, min_views=4))
    groups = run(rig, detections, min_views=1)
    np.testing.assert_array_equal(groups, true_groups(truth, min_views=1))
    assert len(groups) == 3


def test_missing_views_and_empty_input():
    rng = np.random.RandomState(11)
    rig = ring_rig(4, rng)
    detections, truth = detect(rig, random_people(2, rng), rng, miss_person=0.0, false_per_view=0)
    detections[0], truth[0] = Persons2D.empty(), truth[0][:0]  # the seed view sees nobody
    detections[2] = detections[2]._replace(conf=np.zeros_like(detections[2].conf))  # comparable with nothing
    truth[2] = -np.ones_like(truth[2])
    np.testing.assert_array_equal(run(rig, detections), true_groups(truth))
    empty = [Persons2D.empty()] * 4
    assert run(rig, empty).shape == (0, 4)
    out = gather(np.zeros((0, 4), dtype=np.int64), list(range(4)), empty, 4)
    assert [a.shape for a in out] == [(0, 17, 4, 2), (0, 17, 4), (0, 17, 4, 3)]


def reference_costs(rig, cams, x, mask, min_common=3):
    """epipolar_costs pair by pair from the essential matrices: the mean over joints confident in both of
    the two point-to-epipolar-line distances' mean."""
    E = rig.essential_matrices()
    out = np.full((len(cams), len(cams)), np.nan)
    for a in range(len(cams)):
        for b in range(len(cams)):
            common = mask[a] & mask[b]
            if cams[a] != cams[b] and common.sum() >= min_common:
                in_b, in_a = x[a, common].dot(E[cams[a], cams[b]].T), x[b, common].dot(E[cams[a], cams[b]])
                d_b = np.abs(np.sum(in_b * x[b, common], -1)) / np.linalg.norm(in_b[:, :2], axis=-1)
                d_a = np.abs(np.sum(in_a * x[a, common], -1)) / np.linalg.norm(in_a[:, :2], axis=-1)
                out[a, b] = np.mean((d_a + d_b) / 2)
    return out


def test_epipolar_costs_are_zero_on_truth_and_symmetric():
    rng = np.random.RandomState(12)
    rig = ring_rig(3, rng)
    people = random_people(2, rng)
    xn = rig.undistort_points(rig.project(people))  # (P, J, C, 2)
    homog = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
    x = np.concatenate([homog[:, :, 0], homog[:, :, 1]])  # two detections of camera 0, then two of camera 1
    cams = np.array([0, 0, 1, 1])
    mask = np.ones((4, 17), dtype=bool)
    cost = epipolar_costs(rig, cams, x, mask)
    np.testing.assert_allclose(np.diag(cost[:2, 2:]), 0.0, atol=1e-12)
    np.testing.assert_array_equal(cost, cost.T)
    assert cost[0, 3] > 0.01 and cost[1, 2] > 0.01
    assert np.isnan(cost[:2, :2]).all() and np.isnan(cost[2:, 2:]).all()  # within a camera
    many = random_people(12, rng)  # 36 detections in a random camera order, random confident joints
    xm = rig.undistort_points(rig.project(many) + rng.normal(0, 3.0, (12, 17, 3, 2)))
    xm = np.concatenate([xm, np.ones(xm.shape[:-1] + (1,))], axis=-1).transpose(2, 0, 1, 3).reshape(36, 17, 3)
    order = rng.permutation(36)
    cm, mm = np.repeat(np.arange(3), 12)[order], rng.uniform(size=(36, 17)) > 0.3
    xm = xm[order] * mm[..., None]
    np.testing.assert_allclose(epipolar_costs(rig, cm, xm, mm), reference_costs(rig, cm, xm, mm),
                               rtol=1e-12, atol=1e-15, equal_nan=True)
    few = mask.copy()
    few[:2, 2:] = False
    assert np.isnan(epipolar_costs(rig, cams, x * few[..., None], few)[:2]).all()


def test_bad_input():
    rig = ring_rig(2, np.random.RandomState(0))
    one = persons(np.zeros((1, 17, 2)), np.ones((1, 17)))
    with pytest.raises(ValueError, match="2 views but 1 detection sets"):
        associate(rig, [0, 1], [one])
    with pytest.raises(ValueError, match="distinct rig indices"):
        associate(rig, [0, 0], [one, one])
    with pytest.raises(ValueError, match="distinct rig indices"):
        associate(rig, [0, 2], [one, one])
    with pytest.raises(ValueError, match="view 1: expected joints"):
        associate(rig, [0, 1], [one, one._replace(conf=np.ones((1, 16)))])


@needs_data
def test_shelf_rig_ground_truth_people():
    """The real Shelf rig and poses: GT actors projected (2 px noise), associated and triangulated back."""
    scipy_io = pytest.importorskip("scipy.io", reason="the MATLAB fixture reader: pip install scipy (device extra)")
    rig = CameraRig(load_calibration(os.path.join(DATA, "shelf", "calibration_shelf.json")))
    actors = scipy_io.loadmat(os.path.join(DATA, "shelf", "actorsGT.mat"))["actor3D"][0]
    rng = np.random.RandomState(0)
    for frame in range(actors[0].shape[0]):
        people = np.array([a[frame][0] for a in actors if a[frame][0].size])  # (P, 14, 3)
        pixels = rig.project(people) + rng.normal(0, 2.0, people.shape[:2] + (len(rig), 2))
        visible = rig.in_image(pixels)
        detections, truth = [], []
        for c in range(len(rig)):
            seen = rng.permutation(np.flatnonzero(visible[:, :, c].mean(1) > 0.7))
            detections.append(persons(pixels[seen, :, c], np.where(visible[seen, :, c], 0.9, 0.0)))
            truth.append(seen)
        groups = associate(rig, list(range(len(rig))), detections)
        np.testing.assert_array_equal(groups, true_groups(truth))
        out = triangulate(rig, *gather(groups, list(range(len(rig))), detections, len(rig)))
        for group, points, valid in zip(groups, out.points, out.valid):
            v = int(np.flatnonzero(group >= 0)[0])
            error = np.linalg.norm(points[valid] - people[truth[v][group[v]]][valid], axis=-1)
            assert valid.mean() > 0.9 and error.max() < 0.05


def test_assignment_kernel_matches_scipy():
    """The compiled assignment of associate's matching loop finds scipy's optimum: the same pairs where the
    optimum is unique (continuous costs, with vetoed 1e6 entries), the same total where costs tie."""
    from edgepose.backend.assignment import assignment
    from scipy.optimize import linear_sum_assignment
    rng = np.random.RandomState(3)
    for trial in range(300):
        R = rng.randint(1, 8)
        cost = rng.uniform(0, 0.1, (R, R + rng.randint(0, 4)))
        if trial % 3 == 1:
            cost = np.where(rng.uniform(size=cost.shape) < 0.4, 1e6, cost)
        if trial % 3 == 2:
            cost = rng.randint(0, 3, cost.shape).astype(np.float64)
        rows, cols = linear_sum_assignment(cost)
        ours = assignment(cost)
        assert len(set(ours)) == R and ours.min() >= 0 and ours.max() < cost.shape[1]
        np.testing.assert_allclose(cost[np.arange(R), ours].sum(), cost[rows, cols].sum(), rtol=1e-14)
        if trial % 3 != 2:  # which vetoed pairs fill up the assignment is a tie: associate drops them
            kept = cost[rows, cols] < 1e6
            np.testing.assert_array_equal(np.where(cost[rows, ours] < 1e6, ours, -1), np.where(kept, cols, -1))


def test_gather_bad_input():
    rig = ring_rig(2, np.random.RandomState(0))
    one = persons(np.zeros((1, 17, 2)), np.ones((1, 17)))
    with pytest.raises(ValueError, match="camera indices in"):
        gather(np.zeros((1, 2), dtype=np.int64), [0, 2], [one, one], len(rig))
    with pytest.raises(ValueError, match="groups index each view"):
        gather(np.array([[0, 1]]), [0, 1], [one, one], len(rig))
    with pytest.raises(ValueError, match="expected groups"):
        gather(np.zeros((1, 3), dtype=np.int64), [0, 1], [one, one], len(rig))


def along_rays(rig, camera, people, scale):
    """People moved along the rays of `camera` to `scale` x their distance from it (their projection in that
    camera stays exactly where it was): the other half of an epipolar ghost."""
    centre = -rig.R[camera].T.dot(rig.t[camera])
    return centre + scale * (people - centre)


def exact(rig, people, views, rng, noise_px=1.0):
    """Persons2D per camera: `people` (P, J, 3) seen in views[p] (a set of cameras each), all joints at conf 0.9."""
    pixels = rig.project(people)
    out = []
    for c in range(len(rig)):
        seen = [p for p in range(len(people)) if c in views[p]]
        joints = pixels[seen, :, c] + rng.normal(0, noise_px, (len(seen), 17, 2))
        out.append(persons(joints.reshape(-1, 17, 2), np.full((len(seen), 17), 0.9)))
    return out


def ghost_scenes(views, scenes=12):
    """(rig, detections) of scenes on one 4-camera ring: A and B along the rays of cameras 0 and 1 through a
    point G (A0 and B1 both G's projections), seen in views[0] and views[1]."""
    rig = ring_rig(4, np.random.RandomState(20), distortion=False)
    for seed in range(scenes):
        rng = np.random.RandomState(seed)
        ghost = random_people(1, rng, area=0.8)
        people = np.concatenate([along_rays(rig, 0, ghost, 1.25), along_rays(rig, 1, ghost, 0.8)])
        yield rig, exact(rig, people, views, rng)


def test_epipolar_ghost_rejected():
    """Two people whose rays agree in two views: A seen in views 0 and 2, B in 1 and 2, A's view-0 and B's
    view-1 detections both the projections of one point G (A and B along those cameras' rays through G).
    The matching alone often takes (A0, B1) for a person at G; view 3 should see G and shows nobody while
    A0 agrees with A2 as well as with B1, so the ghost goes and its detections are re-matched into the true
    two-view groups."""
    ghosts = 0
    for rig, detections in ghost_scenes([{0, 2}, {1, 2}]):
        ghosts += any(g[0] == 0 and g[1] == 0 for g in run(rig, detections, two_view_support=False))
        np.testing.assert_array_equal(run(rig, detections), [[0, -1, 0, -1], [-1, 0, 1, -1]])
    assert ghosts >= 3   # the scenes do fool the matching alone


def test_one_exact_pair_does_not_carry_a_detection_into_a_group():
    """A seen in views 0, 2 and 3; B only in view 1, its detection the projection of A's view-0 rays' point
    G: B1 agrees exactly with A0 and not with A2 or A3. Gated on the mean alone (and without the two-view
    checks, whose re-matching sometimes undoes it) it often joins A's group; with each member's cost gated
    (member_gate) it stays alone and A keeps its three views."""
    intruded = 0
    for rig, detections in ghost_scenes([{0, 2, 3}, {1}]):
        intruded += any(g[1] == 0 for g in run(rig, detections, member_gate=1e6, two_view_support=False))
        np.testing.assert_array_equal(run(rig, detections), [[0, -1, 0, 0]])
    assert intruded >= 3


def test_false_positive_in_one_view_creates_no_person():
    """A false detection in view 0 that agrees exactly with a real person's view-1 detection (a bigger
    person further along camera 1's rays), that person missed in view 0. The matching alone mostly makes a
    two-view person of the false detection and that view-1 detection (and splits the real person into
    views 2-3); the false group is an unseen point whose view-1 detection agrees with the views 2-3 group,
    so it goes, the person gets its three views and the false detection stays alone."""
    rig = ring_rig(4, np.random.RandomState(21), distortion=False)
    fooled = 0
    for seed in range(6):
        rng = np.random.RandomState(seed)
        people = random_people(2, rng)
        fake = along_rays(rig, 1, people[:1], 1.3)
        detections = exact(rig, np.concatenate([people, fake]), [{1, 2, 3}, {0, 1, 2, 3}, {0}], rng)
        # view 0 holds person 1 (index 0) and the false one (index 1), the other views persons 0 and 1
        fooled += len(run(rig, detections, two_view_support=False)) > 2
        np.testing.assert_array_equal(run(rig, detections), [[0, 1, 1, 1], [-1, 0, 0, 0]])
    assert fooled >= 3
    alone = [exact(rig, people[:1], [{0}], rng)[0]] + [Persons2D.empty()] * 3   # one view's detection only
    assert run(rig, alone).shape == (0, 4)


def test_two_view_group_needs_track_or_plausibility():
    """A person seen in two views only, outside the volume persons can be in (implausible by itself): kept
    when a track's prediction is near it, rejected when the prediction is 2 m away or there is none."""
    rig = ring_rig(4, np.random.RandomState(22), distortion=False)
    rng = np.random.RandomState(3)
    person = random_people(1, rng, area=0.1) + [0.8, 1.9, 0.0]
    pixels = rig.project(person)
    assert rig.in_image(pixels)[0, :, :2].all()   # cameras 0 and 1 see all of it
    detections = exact(rig, person, [{0, 1}], rng)
    room = [-1.5, -1.5, -0.5, 1.5, 1.5, 2.5]
    conf = np.ones((1, 17))
    near, far = (person + rng.normal(0, 0.05, person.shape), conf), (person + [2.0, 0.0, 0.0], conf)
    np.testing.assert_array_equal(run(rig, detections, volume_m=room, two_view_support=False), [[0, 0, -1, -1]])
    assert run(rig, detections, volume_m=room).shape == (0, 4)
    np.testing.assert_array_equal(run(rig, detections, volume_m=room, predicted=near), [[0, 0, -1, -1]])
    assert run(rig, detections, volume_m=room, predicted=far).shape == (0, 4)
    giant = exact(rig, along_rays(rig, 0, person, 1.0) * [1, 1, 2.5], [{0, 1}], rng)   # 4 m tall
    assert run(rig, giant).shape == (0, 4)


def test_track_predictions_claim_the_same_groups():
    """Predictions of every person (5 cm off) give the same groups as none, on the scenes of the sweep."""
    for seed in range(20):
        rng = np.random.RandomState(2000 + seed)
        rig = ring_rig(rng.randint(3, 17), rng)
        people = random_people(rng.randint(1, 7), rng)
        detections, truth = detect(rig, people, rng)
        predicted = (people + rng.normal(0, 0.05, people.shape), np.ones(people.shape[:2]))
        np.testing.assert_array_equal(run(rig, detections, predicted=predicted), true_groups(truth))


def test_camera_pairs_pruned_where_cameras_look_away():
    from edgepose.backend.overlap import camera_overlap
    from edgepose.backend.synthetic import hall_length_m, hall_persons, hall_rig, look_at
    outward = [look_at(f"out{i}", (0.1 * np.cos(a), 0.1 * np.sin(a), 1.5), (np.cos(a), np.sin(a), 1.5))
               for i, a in enumerate(np.arange(4) * np.pi / 2)]
    rig = CameraRig(outward + [look_at("facing", (10.0, 0.0, 1.5), (0.0, 0.0, 1.5))])
    overlap = camera_overlap(rig, 0.3, 30.0)
    assert not overlap[:4, :4].any() and overlap[0, 4] and (overlap == overlap.T).all()
    assert not camera_overlap(rig, 0.3, 4.0)[0, 4]   # 10 m apart, each sees only 4 m
    # a long hall: each camera overlaps only its neighbours along the hall; the groups are those without
    # pruning (pairs that cannot see one person veto a group: merely not comparing them chained people up)
    cams = 64
    rig = CameraRig(hall_rig(cams))
    box = [0.0, 0.0, -0.3, hall_length_m(cams), 8.0, 2.5]
    overlap = camera_overlap(rig, 0.3, 30.0, box)
    assert 4 < overlap.sum(1).mean() < cams / 2 and not overlap[0, -1]
    rng = np.random.RandomState(5)
    for frame in hall_persons(12, 3, length_m=hall_length_m(cams), seed=5)[::2]:
        detections, truth = detect(rig, frame, rng, false_per_view=0)
        groups = run(rig, detections, volume_m=box)
        np.testing.assert_array_equal(groups, run(rig, detections, volume_m=box, prune_pairs=False))
        np.testing.assert_array_equal(groups, true_groups(truth))


def test_identical_groups_with_and_without_pruning_where_all_overlap():
    from edgepose.backend.overlap import camera_overlap
    for seed in range(20):
        rng = np.random.RandomState(3000 + seed)
        rig = ring_rig(rng.randint(3, 17), rng)
        assert (camera_overlap(rig, 0.3, 30.0) == ~np.eye(len(rig), dtype=bool)).all()
        detections, truth = detect(rig, random_people(rng.randint(1, 7), rng), rng, false_per_view=2)
        np.testing.assert_array_equal(run(rig, detections), run(rig, detections, prune_pairs=False))


def test_association_config_reaches_the_pipeline():
    from edgepose.backend.association import CONFIG_KEYS
    from edgepose.backend.pipeline import pipeline_from_config
    from edgepose.backend.synthetic import ring_rig as synthetic_ring
    from edgepose.proto.config import ConfigError, parse_backend_config
    config = parse_backend_config("association: {volume_m: [-3, -3, -0.5, 3, 3, 2.5], max_depth_m: 20, "
                                  "track_proposals: false}")
    pipeline = pipeline_from_config(synthetic_ring(4), config)
    assert pipeline.association_options == {key: config["association"][key] for key in CONFIG_KEYS}
    assert pipeline.association_options["volume_m"] == [-3, -3, -0.5, 3, 3, 2.5] and not pipeline.track_proposals
    for text, message in [
            ("association: {volume_m: [0, 0, 0, 10, 8]}", r"association.volume_m: expected \[x_min"),
            ("association: {volume_m: [0, 0, 3, 10, 8, 2]}", "each minimum below its maximum"),
            ("association: {min_depth_m: 5, max_depth_m: 4}", r"association.min_depth_m \(5\) must be below"),
            ("association: {bone_ratio_min: 2}", r"association.bone_ratio_min \(2\) must be below")]:
        with pytest.raises(ConfigError, match=message):
            parse_backend_config(text)


def test_pipeline_with_track_proposals_follows_the_people():
    """The pipeline's tracks claim their detections from the second frame set on: the same persons and ids
    as with the epipolar matching alone, the joints within 1 mm of each other."""
    from edgepose.backend.pipeline import Pipeline
    from edgepose.backend.sync import FrameSet
    from edgepose.backend.synthetic import frame_set, walking_persons
    from edgepose.backend.synthetic import ring_rig as synthetic_ring
    cameras = synthetic_ring(8, radius_m=5.0)
    truth = walking_persons(4, 12, seed=4)
    sets = [FrameSet(10 ** 18 + k * 33_333_333, frame_set(cameras, truth[k], 10 ** 18 + k * 33_333_333, k,
                                                          rng=np.random.RandomState(k))) for k in range(12)]
    outputs = []
    for proposals in (True, False):
        pipeline = Pipeline(cameras, track_proposals=proposals)
        outputs.append([pipeline.step(s, now_ns=s.time_ns).skeletons for s in sets])
    for with_tracks, alone in zip(*outputs):
        np.testing.assert_array_equal(with_tracks.ids, alone.ids)
        np.testing.assert_allclose(with_tracks.joints, alone.joints, atol=1e-3)
    assert len(outputs[0][-1].ids) == 4
