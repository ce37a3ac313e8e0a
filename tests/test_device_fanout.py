"""A sensor feeding several backends (a border camera of a zone split): the endpoint lists of the config, every
frame to each backend through its own PUSH socket and queue (real loopback sockets; one backend absent does not
cost the other a frame), and the feedback of several backends merged so that a person both predict is fused
once (the real pipeline with analytic heatmaps)."""
import time

import numpy as np
import pytest
import zmq
from edgepose.device.app import endpoints_of
from edgepose.device.config_agent import LIVE_KEYS, needs_process_restart
from edgepose.device.fanout import FanOutSender
from edgepose.device.feedback_merge import FeedbackSources, merge_feedback, same_persons
from edgepose.device.reconnect import HAS_HANDSHAKE_EVENTS
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import topics, wire
from edgepose.proto.config import ConfigError, parse_sensor_config
from test_device_app import IMAGE, NOSE, PERSON, GaussianPose, feedback_at, make_pipeline
from test_device_sockets import returns


@pytest.fixture
def context():
    ctx = ClosingContext()
    yield ctx
    ctx.close()


# ---- config -------------------------------------------------------------------------------------------------

def test_endpoint_lists_parse_and_the_single_endpoint_is_a_list_of_one():
    config = parse_sensor_config('sender: {endpoints: ["tcp://zoneA:5555", "tcp://zoneB:5555"]}\n'
                                 "feedback:\n  endpoints:\n  - tcp://zoneA:5556\n  - tcp://zoneB:5556\n")
    assert endpoints_of(config, "sender") == ["tcp://zoneA:5555", "tcp://zoneB:5555"]
    assert endpoints_of(config, "feedback") == ["tcp://zoneA:5556", "tcp://zoneB:5556"]
    single = parse_sensor_config("sender: {endpoint: 'tcp://backend:5555'}\n")
    assert endpoints_of(single, "sender") == ["tcp://backend:5555"]
    assert endpoints_of(single, "feedback") == ["tcp://localhost:5556"]
    both = parse_sensor_config("sender: {endpoint: 'tcp://a:5555', endpoints: ['tcp://a:5555', 'tcp://b:5555']}\n")
    assert endpoints_of(both, "sender") == ["tcp://a:5555", "tcp://b:5555"]


@pytest.mark.parametrize("value, message", [
    ("[]", r"sender.endpoints: expected a list of 1 to 8 distinct ZeroMQ endpoints .*, got \[\]"),
    ("'tcp://a:5555'", "sender.endpoints: expected a list of 1 to 8"),
    ("['tcp://a:5555', 'a:5556']", r'sender.endpoints: item 2 \("a:5556"\) is not a ZeroMQ endpoint'),
    ("['tcp://a:5555', 'tcp://a:5555']", "sender.endpoints: an endpoint is listed twice"),
    ("[%s]" % ", ".join("'tcp://h%d:5555'" % k for k in range(9)), "sender.endpoints: expected a list of 1 to 8"),
])
def test_a_bad_endpoint_list_is_named_with_the_fix(value, message):
    with pytest.raises(ConfigError, match=message):
        parse_sensor_config("sender: {endpoints: %s}\n" % value, "cam3.yaml")


def test_an_endpoint_outside_the_list_is_refused():
    with pytest.raises(ConfigError, match=r"feedback.endpoint tcp://c:5556 is not in feedback.endpoints .*give the "
                                          r"list alone \(feedback.endpoints\)"):
        parse_sensor_config("feedback: {endpoint: 'tcp://c:5556', endpoints: ['tcp://a:5556', 'tcp://b:5556']}\n")


def test_the_lists_need_a_new_process_and_the_duplicate_share_is_live():
    """Sockets open once: a changed list is applied by a restart (and proved by the new process's trial)."""
    assert needs_process_restart("sender.endpoints") and needs_process_restart("feedback.endpoints")
    assert "feedback.duplicate_share" in LIVE_KEYS and not needs_process_restart("feedback.duplicate_share")


# ---- frames to several backends -----------------------------------------------------------------------------

def _pull(context):
    pull = context.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    return pull, pull.bind_to_random_port("tcp://127.0.0.1")


def _send_until_up(sender, pulls, hang_guard_s=10.0):
    """Offer b'hello' until every backend got one (the connections are up); drain them."""
    deadline = time.monotonic() + hang_guard_s
    got = [False] * len(pulls)
    while not all(got):
        assert time.monotonic() < deadline, "a backend never connected: %s" % sender.per_endpoint()
        sender.send(b"hello")
        for index, pull in enumerate(pulls):
            while pull.poll(10):
                got[index] = pull.recv() == b"hello" or got[index]


def _drain(pull):
    out = []
    while pull.poll(300):
        out.append(pull.recv())
    return out


def test_every_frame_reaches_each_backend_not_dealt_out_in_turn(context):
    (pull_a, port_a), (pull_b, port_b) = _pull(context), _pull(context)
    sender = FanOutSender(["tcp://127.0.0.1:%d" % port_a, "tcp://127.0.0.1:%d" % port_b], sndhwm=100,
                          context=context)
    _send_until_up(sender, [pull_a, pull_b])
    frames = [b"frame %d" % k for k in range(50)]
    for frame in frames:
        assert sender.send(frame)
    assert _drain(pull_a) == frames and _drain(pull_b) == frames
    counts = sender.per_endpoint()
    assert [counts[e]["peer"] for e in counts] == ["up", "up"]
    sender.close()


def test_an_absent_backend_neither_blocks_nor_costs_the_other_a_frame(context):
    pull, port = _pull(context)
    live, dead = "tcp://127.0.0.1:%d" % port, "tcp://127.0.0.1:1"   # port 1: nothing listens
    sender = FanOutSender([dead, live], sndhwm=4, linger_ms=100, context=context)
    _send_until_up(sender, [pull])
    before = sender.per_endpoint()
    frames = [b"frame %d" % k for k in range(200)]
    received = []
    for frame in frames:   # each taken before the next: the live backend keeps up, its queue never fills
        time.sleep(0.005)   # paced like a camera: libzmq reads the queue's credit back at most every ~1 ms
        assert returns(lambda: sender.send(frame)), sender.per_endpoint()  # noqa: B023 (called at once)
        assert pull.poll(10000), "the live backend did not get %r" % frame
        received.append(pull.recv())
    assert received == frames
    after = sender.per_endpoint()
    assert after[live]["sent"] - before[live]["sent"] == 200 and after[live]["dropped"] == before[live]["dropped"]
    assert after[dead]["dropped"] - before[dead]["dropped"] == 200 and after[dead]["sent"] == 0
    assert sender.dropped == after[dead]["dropped"] + after[live]["dropped"]
    assert sender.flowing(0.0)   # nothing listens at the dead one: down, not refusing
    returns(sender.close)


def test_a_refusing_backend_costs_the_other_nothing_and_restarts_the_sensor_only_when_alone(context):
    """Something else on one zone's port (a ZeroMQ PUSH: it answers, the handshake fails, it takes nothing): its
    socket rebuilds itself while the other zone takes the frames, and the watchdog is fed; alone, it is the
    watchdog's cue."""
    pull, port = _pull(context)
    live = "tcp://127.0.0.1:%d" % port
    foreign = context.socket(zmq.PUSH)   # a PUSH meets a PUSH: socket types that cannot talk
    refused = "tcp://127.0.0.1:%d" % foreign.bind_to_random_port("tcp://127.0.0.1")
    sender, alone = (FanOutSender(endpoints, sndhwm=4, linger_ms=0, context=context)
                     for endpoints in ([refused, live], [refused]))
    try:
        deadline = time.monotonic() + 30
        received = 0
        while sender.senders[0].link.rebuilds < 2 or alone.senders[0].link.rebuilds < 2:
            assert time.monotonic() < deadline, (sender.per_endpoint(), alone.per_endpoint())
            time.sleep(0.02)   # paced like a camera
            sender.send(b"frame")
            alone.send(b"frame")
            while pull.poll(0):
                received += pull.recv() == b"frame"
        assert received > 0 and sender.flowing(0.0)
        if HAS_HANDSHAKE_EVENTS:   # libzmq below 4.3 cannot tell a refusal from a dropped connection
            assert sender.senders[0].link.refusals >= 2 and not alone.flowing(0.0)
    finally:
        sender.close()
        alone.close()


# ---- feedback of several backends ---------------------------------------------------------------------------

def _persons(joints, conf=None):
    joints = np.asarray(joints, dtype=float)
    count = len(joints)
    conf = np.ones(joints.shape[:2]) if conf is None else conf
    return wire.Persons2D(np.concatenate([joints.min(1), joints.max(1)], axis=1), np.ones(count),
                          np.arange(count), joints, conf, np.full(joints.shape[:2] + (3,), [4.0, 0.0, 4.0]))


def test_same_persons_pairs_copies_one_to_one_and_keeps_the_others():
    other_person = PERSON + [120.0, 0.0]          # beside the first, apart
    behind = PERSON * 0.8 + [30.0, 40.0]          # farther back, overlapping in the image
    kept = _persons([PERSON, other_person])
    copies = _persons([behind, other_person + 2.0, PERSON + [3.0, -2.0]])
    assert same_persons(kept, copies, 0.1).tolist() == [1, 2]
    assert same_persons(kept, copies, 0.0).tolist() == []
    alone = _persons([PERSON + 2.0, PERSON + 3.0])  # two close copies of one person: only one pairs with it
    assert same_persons(_persons([PERSON]), alone, 0.1).tolist() == [0]
    unseen = _persons([PERSON + 1.0], conf=np.zeros((1, 17)))
    assert same_persons(_persons([PERSON]), unseen, 0.1).tolist() == []


def test_merge_keeps_the_newest_copy_adds_the_rest_and_leaves_stale_out():
    capture = 10 ** 12
    zone1 = wire.Feedback2D("cam1", capture - 20_000_000, 0, 0, _persons([PERSON]))
    zone2 = wire.Feedback2D("cam1", capture - 10_000_000, 0, 0, _persons([PERSON + 1.5, PERSON + [150.0, 0.0]]))
    merged, dropped = merge_feedback([zone1, zone2], capture, max_age_s=1.0, max_ahead_s=0.005, duplicate_share=0.1)
    assert dropped == 1
    np.testing.assert_array_equal(merged.persons.joints, np.stack([PERSON + 1.5, PERSON + [150.0, 0.0]]))
    assert merged.target_ns == zone1.target_ns   # the oldest target: the age reported is the largest
    stale = zone2._replace(target_ns=capture - 5 * 10 ** 9)
    alone, dropped = merge_feedback([zone1, stale], capture, 1.0, 0.005, 0.1)
    assert alone == zone1 and dropped == 0


def test_a_person_both_backends_predict_is_fused_once():
    """The pipeline's output with both zones' feedback (the same person, a pixel apart) is its output with one
    zone's; both fix the net's wrong nose peak as one alone does."""
    capture = 10 ** 12
    one = make_pipeline(GaussianPose(wrong_nose=np.array([30.0, 0.0])))
    two = make_pipeline(GaussianPose(wrong_nose=np.array([30.0, 0.0])))
    for pipeline in (one, two):
        pipeline.process(IMAGE, capture - 40_000_000)   # the detection: a crop to fuse into
    zone1 = feedback_at(PERSON, capture - 10_000_000)
    zone2 = feedback_at(PERSON + 1.0, capture - 20_000_000)
    merged, dropped = merge_feedback([zone1, zone2], capture, 1.0, 0.005, 0.1)
    assert dropped == 1
    alone, use_alone = one.process(IMAGE, capture, zone1)
    both, use_both = two.process(IMAGE, capture, merged)
    assert use_alone.outcome == use_both.outcome == "used"
    np.testing.assert_array_equal(both.persons.joints, alone.persons.joints)
    np.testing.assert_array_equal(both.persons.conf, alone.persons.conf)
    np.testing.assert_allclose(both.persons.joints[0, NOSE], PERSON[NOSE], atol=2.5)


def test_feedback_sources_read_every_backend_and_merge_per_frame(context):
    pubs = [context.socket(zmq.PUB) for _ in range(2)]
    ports = [pub.bind_to_random_port("tcp://127.0.0.1") for pub in pubs]
    sources = FeedbackSources(["tcp://127.0.0.1:%d" % p for p in ports], "cam1", context=context)
    capture = time.time_ns()
    messages = [feedback_at(PERSON, capture - 10_000_000), feedback_at(PERSON + 1.0, capture - 20_000_000)]
    topic = topics.feedback_topic("cam1")
    deadline = time.monotonic() + 10
    while any(r.received == 0 for r in sources.receivers):   # until both subscriptions are through
        assert time.monotonic() < deadline, sources.per_endpoint()
        for pub, message in zip(pubs, messages):
            pub.send_multipart([topic, wire.encode_feedback2d(message)])
        time.sleep(0.02)
        sources.poll()
    merged = sources.for_capture(capture, max_age_s=1.0, max_ahead_s=0.005, duplicate_share=0.1)
    assert len(merged.persons.conf) == 1 and sources.duplicates == 1
    assert all(counts["received"] > 0 for counts in sources.per_endpoint().values())
    sources.close()
