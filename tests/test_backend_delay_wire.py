"""The delay estimate learns the loop's horizon from feedback ages as the wire carries them (10 us units), and a
sensor uses a prediction that lands a hair after its capture."""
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


def test_a_prediction_a_hair_after_the_capture_is_used_and_pairs_with_its_feedback():
    from edgepose.device.feedback import is_fresh

    capture = 1_765_000_000_066_666_666
    target = capture + 1                    # horizon learnt as 66 666 667 ns, the next period was 66 666 666
    assert not is_fresh(target, capture)    # the strict check would drop it
    assert is_fresh(target, capture, max_ahead_s=0.005) and not is_fresh(capture + 10 ** 7, capture, max_ahead_s=0.005)
    estimator = DelayEstimator(default_s=0.0667)
    target, delay = estimator.plan("cam1", capture - 66_666_667, capture)
    frame = wire.Frame2D("cam1", 0, capture, capture, 640, 480, 1, 0, {}, capture - target, wire.Persons2D.empty())
    sent = wire.decode_frame2d(wire.encode_frame2d(frame))
    assert sent.feedback_age_ns == 0
    estimator.observe_feedback_age("cam1", sent.capture_ns, sent.feedback_age_ns, capture)
    assert estimator.plan("cam1", capture, capture + 10 ** 7)[1] == delay   # the sample was learnt
