"""Tracking: persistent ids over synthetic sequences of walking persons."""
import numpy as np
import pytest
from edgepose.backend.tracking import Tracker, match, mean_joint_distance
from edgepose.proto.joints import NUM_JOINTS
from helpers_backend_skel import walkers

FPS = 30.0


def _run(tracker, sequence, times_s, rs, noise_m=0.02, visible=None):
    """Feed a (T, P, J, 3) sequence in shuffled order; returns (T, P) ids per true person (-1 unpublished)."""
    out = np.full(sequence.shape[:2], -2, dtype=np.int64)
    for k, (frame, t) in enumerate(zip(sequence, times_s)):
        persons = np.flatnonzero(visible[k]) if visible is not None else np.arange(len(frame))
        order = rs.permutation(persons)
        joints = frame[order] + rs.randn(len(order), NUM_JOINTS, 3) * noise_m
        cov = np.tile([noise_m ** 2, 0, 0, noise_m ** 2, 0, noise_m ** 2], (len(order), NUM_JOINTS, 1))
        ids = tracker.update(int(t * 1e9) + 1, joints, cov, np.ones((len(order), NUM_JOINTS)))
        out[k, order] = ids
    return out


def _assert_stable(ids, warmup):
    """Each person keeps one id after `warmup` frames, and no two persons share one."""
    settled = ids[warmup:]
    per_person = [set(column[column >= 0]) for column in settled.T]
    assert all(len(s) == 1 for s in per_person), per_person
    assert len(set().union(*per_person)) == ids.shape[1]
    assert (settled >= 0).all()


def test_ids_stay_stable_for_several_walking_persons():
    times = np.arange(90) / FPS
    starts = [(0.0, 0.0), (2.0, 1.0), (-1.5, 2.5), (1.0, -2.0)]
    velocities = [(1.2, 0.0), (0.0, -0.8), (0.6, 0.6), (-1.0, 0.3)]
    tracker = Tracker(min_hits=3)
    ids = _run(tracker, walkers(times, starts, velocities), times, np.random.RandomState(0))
    assert (ids[:2] == -1).all()                  # not published before min_hits observations
    _assert_stable(ids, warmup=2)


def test_crossing_persons_keep_their_ids():
    times = np.arange(120) / FPS
    # Head on along x, 0.25 m apart sideways, both unseen for 0.33 s around the crossing (frame 60): they
    # reappear nearer each other's last position than their own, only the velocity tells them apart.
    starts, velocities = [(-2.0, 0.0), (2.0, 0.25)], [(1.0, 0.0), (-1.0, 0.0)]
    visible = np.ones((120, 2), dtype=bool)
    visible[55:65] = False
    tracker = Tracker()
    ids = _run(tracker, walkers(times, starts, velocities), times, np.random.RandomState(1), visible=visible)
    _assert_stable(ids[visible.all(axis=1)], warmup=2)


def test_track_survives_short_gaps_and_dies_after_max_age():
    times = np.arange(150) / FPS
    sequence = walkers(times, [(0.0, 0.0)], [(0.8, 0.0)])
    visible = np.ones((150, 1), dtype=bool)
    visible[30:45] = False                        # 0.5 s unseen: coasts on its prediction
    visible[80:115] = False                       # 1.17 s unseen: longer than max_age_s
    tracker = Tracker(max_age_s=1.0)
    ids = _run(tracker, sequence, times, np.random.RandomState(2), visible=visible)
    first, after_gap, reborn = ids[29, 0], ids[47, 0], ids[125, 0]
    assert first >= 0 and after_gap == first
    assert ids[115:117, 0].tolist() == [-1, -1]   # a new tentative track
    assert reborn >= 0 and reborn != first        # a new id, never a reused one
    assert all(t.id != first for t in tracker.tracks)


def test_ids_are_never_reused():
    tracker = Tracker(min_hits=1, max_age_s=0.1)
    rs = np.random.RandomState(3)
    seen = []
    for k in range(6):
        joints = rs.randn(2, NUM_JOINTS, 3) * 0.1 + np.array([5.0 * k, 0.0, 1.0])
        ids = tracker.update(int(k * 1e9) + 1, joints, np.zeros((2, NUM_JOINTS, 6)), np.ones((2, NUM_JOINTS)))
        seen += ids.tolist()
    assert len(seen) == len(set(seen)) == 12


def test_a_jump_beyond_the_gate_starts_a_new_track():
    times = np.arange(20) / FPS
    sequence = walkers(times, [(0.0, 0.0)], [(0.5, 0.0)])
    sequence[10:] += np.array([1.5, 0.0, 0.0])
    tracker = Tracker(gate_m=0.5)
    ids = _run(tracker, sequence, times, np.random.RandomState(4), noise_m=0.01)
    assert ids[9, 0] >= 0 and ids[10, 0] == -1 and ids[19, 0] not in (-1, ids[9, 0])


def test_duplicate_persons_are_merged_into_the_older_track():
    times = np.arange(10) / FPS
    single = walkers(times, [(0.0, 0.0)], [(1.0, 0.0)])
    tracker = Tracker(merge_m=0.1)
    rs = np.random.RandomState(5)
    _run(tracker, single[:5], times[:5], rs, noise_m=0.005)
    doubled = np.concatenate([single[5:], single[5:] + 0.02], axis=1)   # association split the person
    ids = _run(tracker, doubled, times[5:], rs, noise_m=0.005)
    assert len(tracker.tracks) == 1
    assert set(ids.ravel()) == {tracker.tracks[0].id, -1}


def test_match_respects_the_gate_and_the_assignment():
    cost = np.array([[1.0, 0.2], [0.1, 5.0], [0.3, 0.4]])
    allowed = np.array([[True, True], [True, False], [True, True]])
    assert match(cost, allowed).tolist() == [1, 0]
    assert match(cost, np.zeros_like(allowed)).tolist() == [-1, -1]
    a = np.zeros((1, NUM_JOINTS, 3))
    b = np.ones((1, NUM_JOINTS, 3))
    conf = np.ones((1, NUM_JOINTS))
    assert mean_joint_distance(a, conf, b, conf)[0, 0] == pytest.approx(np.sqrt(3), rel=1e-14)
    assert mean_joint_distance(a, conf, b, np.zeros_like(conf))[0, 0] == np.inf


def test_malformed_inputs_are_rejected_with_the_expected_shapes():
    tracker = Tracker()
    with pytest.raises(ValueError, match=r"expected \(D, 17, 3\)"):
        tracker.update(1, np.zeros((2, 16, 3)), np.zeros((2, 16, 6)), np.zeros((2, 16)))
    with pytest.raises(ValueError, match="match"):
        tracker.update(1, np.zeros((2, 17, 3)), np.zeros((2, 17, 6)), np.ones((2, 17)), matches=np.array([-1]))
    with pytest.raises(ValueError, match="min_hits"):
        Tracker(min_hits=0)
    with pytest.raises(ValueError, match="floor_m=0"):
        Tracker(floor_m=0)
    with pytest.raises(ValueError, match=r"speed_sigma .* shape \(17,\)"):
        Tracker(speed_sigma=np.ones(16))
    with pytest.raises(ValueError, match=r"expected \(D, 17, 3\), \(D, 17\)"):
        tracker.match(1, np.zeros((2, 17, 3)), np.zeros((3, 17)))
    with pytest.raises(ValueError, match="all > 0"):
        mean_joint_distance(np.zeros((1, 17, 3)), np.ones((1, 17)), np.zeros((1, 17, 3)), np.ones((1, 17)),
                            np.zeros((1, 17)))


def _published_ids(persons_shown, truth, steps):
    """Per frame and true person (T, P) the published id of the step's person nearest the truth (-1: none
    within 0.3 m mean joint distance)."""
    ids = np.full(persons_shown.shape, -1, dtype=np.int64)
    for k, result in enumerate(steps):
        skeletons = result.skeletons
        for i, joints, conf in zip(skeletons.ids, skeletons.joints, skeletons.conf):
            seen = conf > 0
            error = np.linalg.norm(joints[None, seen] - truth[k][:, seen], axis=-1).mean(axis=-1)
            if error.min() < 0.3:
                ids[k, int(np.argmin(error))] = i
    return ids


def test_a_person_who_turned_while_unseen_keeps_the_track_and_is_published_at_once():
    # The shelf demo's scene (seed 0): person 0 left every view for frames 19-28 (0.73 s at 15 fps; its
    # crops were lost) and, having turned meanwhile, came back 0.63 m from its constant-velocity prediction,
    # beyond the 0.5 m gate: a new tentative track, unpublished for min_hits frames, and a new id.
    from edgepose.backend.pipeline import Pipeline
    from edgepose.backend.sync import FrameSet
    from edgepose.backend.synthetic import frame_set
    from edgepose.sim.rigs import make_rig
    from edgepose.sim.scene import simulate

    rig = make_rig("shelf")
    scene = simulate(rig.area, persons=3, seconds=10, fps=15, seed=0)
    truth = scene.joints[:34]
    shown = np.ones(truth.shape[:2], dtype=bool)
    shown[19:29, 0] = False
    pipeline, rs, steps = Pipeline(list(rig.cameras)), np.random.RandomState(0), []
    for k, frame in enumerate(truth):
        t = 10 ** 18 + int(round(k * 1e9 / scene.fps))
        frames = frame_set(list(rig.cameras), frame[shown[k]], t, k, noise_px=1.0, rng=rs)
        steps.append(pipeline.step(FrameSet(t, frames), now_ns=t))
    ids = _published_ids(shown, truth, steps)
    assert (ids[3:][shown[3:]] >= 0).all(), ids          # every person shown is published after min_hits
    assert (ids[19:29, 0] == -1).all()
    assert ids[29, 0] == ids[18, 0] and set(ids[29:, 0]) == {ids[18, 0]}
    assert [set(ids[3:, p]) for p in (1, 2)] == [{ids[3, 1]}, {ids[3, 2]}]
