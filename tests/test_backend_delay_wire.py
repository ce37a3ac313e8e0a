"""The delay estimate learns the loop's horizon from feedback ages as the wire carries them (10 us units)."""
from edgepose.backend.prediction import DelayEstimator
from edgepose.proto import wire


def test_ages_rounded_by_the_wire_still_pair_with_the_feedback_they_used():
    estimator = DelayEstimator(default_s=0.03)
    period, capture = 66_666_667, 1_765_000_000_123_456_789
    for _ in range(10):
        target, delay = estimator.plan("cam1", capture, capture + 35_000_000)
        used_on = capture + period                      # the next frame uses this feedback
        frame = wire.Frame2D("cam1", 0, used_on, used_on, 640, 480, 1, 0, {}, used_on - target,
                             wire.Persons2D.empty())
        sent = wire.decode_frame2d(wire.encode_frame2d(frame))
        assert sent.feedback_age_ns != used_on - target  # the wire floored it to 10 us
        estimator.observe_feedback_age("cam1", sent.capture_ns, sent.feedback_age_ns, used_on)
        capture = used_on
    assert abs(estimator.plan("cam1", capture, capture + 35_000_000)[1] - period) < 10_000
