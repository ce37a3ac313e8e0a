"""Weak views in the pipeline: a joint below association.min_conf joins the refinement of a joint the confident
views triangulate, unless its view fused feedback (then the joint is our own prediction echoed)."""
import numpy as np
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.sync import FrameSet
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.joints import JOINT_INDEX

WRIST = JOINT_INDEX["left_wrist"]


def _wrist(cameras, frames, truth_ns):
    pipeline = Pipeline(cameras, min_hits=1, feedback=False, encode=False)
    result = pipeline.step(FrameSet(time_ns=truth_ns, frames=frames), now_ns=truth_ns)
    assert len(result.skeletons.ids) == 1
    return result.skeletons.joints[0, WRIST]


def test_a_weak_view_refines_unless_it_echoes_feedback():
    rng = np.random.RandomState(3)
    cameras = ring_rig(6)
    truth = walking_persons(1, 1)[0]
    frames = frame_set(cameras, truth, 10**9, 0, noise_px=3.0, rng=rng)
    # Camera 0 sees the wrist weakly but exactly (its covariance says 1 px): genuine evidence.
    name = cameras[0].name
    p = frames[name].persons
    joints, conf, cov = p.joints.copy(), p.conf.copy(), p.cov.copy()
    joints[0, WRIST] = cameras[0].project(truth[0, WRIST])
    conf[0, WRIST], cov[0, WRIST] = 0.2, [1.0, 0.0, 1.0]
    weak = dict(frames, **{name: frames[name]._replace(persons=p._replace(joints=joints, conf=conf, cov=cov))})
    absent = dict(frames, **{name: frames[name]._replace(persons=p._replace(conf=np.where(
        np.arange(conf.shape[1]) == WRIST, 0.0, conf)))})
    echo = dict(weak, **{name: weak[name]._replace(feedback_age_ns=10**7)})
    with_weak, without, echoed = (_wrist(cameras, f, 10**9) for f in (weak, absent, echo))
    error = {k: np.linalg.norm(v - truth[0, WRIST]) for k, v in
             (("weak", with_weak), ("without", without), ("echoed", echoed))}
    assert error["weak"] < 0.8 * error["without"]
    np.testing.assert_allclose(echoed, without, atol=1e-9)
