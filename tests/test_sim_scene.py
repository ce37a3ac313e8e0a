"""Scene simulator and camera rigs: bone lengths, area, determinism, plausibility, camera geometry."""
import numpy as np
import pytest
from edgepose.proto.joints import BONES, JOINT_INDEX, VIRTUAL_POINTS
from edgepose.sim.rigs import RIG_NAMES, look_at, make_rig
from edgepose.sim.scene import ANKLE_HEIGHT_M, Scene, simulate

AREA = (-2.0, -3.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def scene():
    return simulate(AREA, persons=4, seconds=40.0, fps=30.0, seed=11)


def _with_virtual(joints):
    extra = [joints[..., list(pair), :].mean(axis=-2) for _, pair in sorted(VIRTUAL_POINTS.items())]
    return np.concatenate([joints, np.stack(extra, axis=-2)], axis=-2)


def test_shapes_and_times(scene):
    assert scene.joints.shape == (1200, 4, 17, 3)
    assert scene.bone_lengths.shape == (4, len(BONES))
    assert scene.times[30] == pytest.approx(1.0)


def test_bone_lengths_match_the_drawn_ones_in_every_frame(scene):
    points = _with_virtual(scene.joints)
    for i, bone in enumerate(BONES):
        length = np.linalg.norm(points[:, :, bone.parent] - points[:, :, bone.child], axis=-1)
        np.testing.assert_allclose(length, np.broadcast_to(scene.bone_lengths[:, i], length.shape), atol=1e-9)


def test_bone_lengths_vary_around_the_priors():
    lengths = simulate(AREA, persons=60, seconds=0.2, seed=3).bone_lengths
    means = np.array([b.length_m for b in BONES])
    sigmas = np.array([b.sigma_m for b in BONES])
    assert np.all(np.abs(lengths.mean(axis=0) - means) < 0.6 * sigmas)
    assert np.all(lengths.std(axis=0) > 0.3 * sigmas)
    assert np.all(lengths.std(axis=0) < 1.3 * sigmas)


def test_persons_stay_inside_the_area_and_on_the_floor(scene):
    x, y, z = np.moveaxis(scene.joints, -1, 0)
    assert x.min() >= AREA[0] and x.max() <= AREA[2] and y.min() >= AREA[1] and y.max() <= AREA[3]
    ankles = scene.joints[:, :, [JOINT_INDEX["left_ankle"], JOINT_INDEX["right_ankle"]], 2]
    np.testing.assert_allclose(ankles.min(axis=-1), ANKLE_HEIGHT_M, atol=1e-9)
    assert z.max() < 2.3


def test_persons_walk_turn_keep_apart_and_sometimes_crouch(scene):
    hips = scene.joints[:, :, [11, 12]].mean(axis=2)
    speed = np.linalg.norm(np.diff(hips[..., :2], axis=0), axis=-1) * scene.fps
    assert speed.max() < 2.0 and np.mean(speed > 0.4) > 0.3
    travelled = speed.sum(axis=0) / scene.fps
    assert np.all(travelled > 5.0)
    shoulders = scene.joints[:, :, 6] - scene.joints[:, :, 5]
    heading = np.unwrap(np.arctan2(shoulders[..., 1], shoulders[..., 0]), axis=0)
    assert np.all(heading.max(axis=0) - heading.min(axis=0) > np.pi / 2)
    gaps = np.linalg.norm(hips[:, :, None, :2] - hips[:, None, :, :2], axis=-1) + np.eye(4) * 10
    assert gaps.min() > 0.4
    hip_height = hips[..., 2] / hips[..., 2].max(axis=0)
    assert hip_height.min() < 0.75  # a crouch


def test_same_seed_same_scene_and_other_seed_other_scene(scene):
    again = simulate(AREA, persons=4, seconds=40.0, fps=30.0, seed=11)
    np.testing.assert_array_equal(again.joints, scene.joints)
    other = simulate(AREA, persons=4, seconds=40.0, fps=30.0, seed=12)
    assert np.abs(other.joints - scene.joints).max() > 0.5


def test_save_and_load_round_trip(tmp_path, scene):
    path = str(tmp_path / "gt.npz")
    scene.save(path)
    loaded = Scene.load(path)
    np.testing.assert_array_equal(loaded.joints, scene.joints)
    assert loaded.fps == scene.fps and loaded.area == scene.area and loaded.seed == scene.seed


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(str(path), something=np.zeros(3))
    with pytest.raises(ValueError, match="not a simulator ground truth"):
        Scene.load(str(path))


def test_simulate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="too small"):
        simulate((0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="persons >= 1"):
        simulate(AREA, persons=0)


def test_look_at_points_the_optical_axis_at_the_target():
    R, t = look_at((4.0, 0.0, 1.5), (0.0, 0.0, 1.5))
    target_cam = R.dot([0.0, 0.0, 1.5]) + t
    np.testing.assert_allclose(target_cam, [0.0, 0.0, 4.0], atol=1e-12)
    above = R.dot([0.0, 0.0, 2.5]) + t
    left_of_view = R.dot([4.0 - 1.0, -1.0, 1.5]) + t  # world -y is the image's left seen from +x
    assert above[1] < 0 and left_of_view[0] < 0
    with pytest.raises(ValueError, match="parallel"):
        look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", RIG_NAMES)
def test_rigs_see_the_persons_of_their_area(name):
    rig = make_rig(name)
    expected = {"h36m": (4, (1000, 1000)), "shelf": (5, (1032, 776)), "lab16": (16, (640, 480)),
                "large_room": (16, (1920, 1080)), "site64": (64, (1920, 1080)),
                "corridor": (24, (1920, 1080))}[name]
    assert len(rig.cameras) == expected[0]
    assert all(c.size == expected[1] for c in rig.cameras)
    scene = simulate(rig.area, persons=3, seconds=5.0, seed=1)
    seen = np.stack([c.in_front(scene.joints) & c.in_image(c.project(scene.joints)) for c in rig.cameras])
    if name == "corridor":   # a long site: each camera watches its stretch, a few persons are not everywhere
        x0, y0, x1, y1 = rig.area
        grid = np.stack(np.meshgrid(np.linspace(x0, x1, 97), np.linspace(y0, y1, 9), [1.0]), -1).reshape(-1, 3)
        stretch = np.stack([c.in_front(grid) & c.in_image(c.project(grid)) for c in rig.cameras])
        assert np.all(stretch.mean(axis=1) > 0.02)   # the two end cameras look at the end walls: 5 %
    else:
        assert np.all(seen.mean(axis=(1, 2, 3)) > 0.3)  # every camera watches the area
    assert np.mean(seen.sum(axis=0) >= 2) > 0.97  # and nearly every joint is in two views or more
    assert make_rig(name).cameras[0].K.tolist() == rig.cameras[0].K.tolist()


def test_make_rig_names_the_choices():
    with pytest.raises(ValueError, match="h36m, shelf, lab16"):
        make_rig("nope")
