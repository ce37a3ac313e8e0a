"""The zones' merger: `edgepose zones merge` as a subprocess between two zone publishers (real PUB sockets that
send Skeletons3D as zone backends do) and a consumer, on loopback, in plain and curve mode: a person walking
from zone 1 into zone 2 keeps one global id through the overlap and after zone 1 loses it, and no person is
published twice; plus the hysteresis and the set sync of the merger's own classes."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.backend.evaluate import read_frames_jsonl
from edgepose.backend.jsonl import JsonlWriter
from edgepose.backend.merger import MatchParams, Merger, ZoneMessage, ZoneSync
from edgepose.proto import keys, security
from edgepose.proto.joints import NUM_JOINTS
from edgepose.proto.topics import SKELETONS_TOPIC
from edgepose.proto.wire import Skeletons3D, decode_skeletons3d, encode_skeletons3d
from helpers_devapp import free_port

PERIOD_NS = 33_333_333
RNG = np.random.RandomState(3)
BODY = RNG.normal(0.0, 0.25, (NUM_JOINTS, 3)) + [0.0, 0.0, 1.0]   # one rigid body shape, metres


def skeletons(time_ns, persons, noise_m=0.02):
    """Skeletons3D of persons [(zone track id, x position, offset (3,))] with noisy joints and honest cov."""
    ids = np.array([p[0] for p in persons], dtype=np.int64)
    joints = np.array([BODY + [x, 0.0, 0.0] + offset + RNG.normal(0, noise_m, (NUM_JOINTS, 3))
                       for _, x, offset in persons]).reshape(len(persons), NUM_JOINTS, 3)
    cov = np.zeros((len(persons), NUM_JOINTS, 6))
    cov[..., [0, 3, 5]] = noise_m ** 2
    return Skeletons3D(time_ns, {}, ids, joints, cov, np.ones((len(persons), NUM_JOINTS)))


def walk_scene(k):
    """Zone 1 sees x < 1, zone 2 x > -1 (the overlap: -1 < x < 1); the walker crosses from -3 to 3, a person
    stands at -4 (zone 1 only) and one at 4 (zone 2 only). Zone 2's estimates are 0.1 m off zone 1's (another
    calibration). Returns the true x of the walker and each zone's persons."""
    x = -3.0 + 6.0 * k / 120
    bias = np.array([0.1, -0.05, 0.0])
    zone1 = [(4, -4.0, 0.0)] + ([(5, x, 0.0)] if x < 1.0 else [])
    zone2 = [(3, 4.0, bias)] + ([(9, x, bias)] if x > -1.0 else [])
    return x, zone1, zone2


@pytest.fixture(params=["plain", "curve"])
def merger(request, tmp_path):
    mode = request.param
    context = zmq.Context()
    ports = [free_port() for _ in range(3)]
    zone_security = consumer_security = security.SocketSecurity(security.PLAIN)
    auth, server_key, lines = None, None, []
    if mode == "curve":
        for name, folder in (("zone", "keys"), ("merger", "keys"), ("consumer", "keys")):
            keys.generate_keypair(name, str(tmp_path / folder))
        for name, folder in (("merger", "zone_allowed"), ("consumer", "merger_allowed")):   # both as consumers
            for role in ("sensors", "consumers"):
                os.makedirs(tmp_path / folder / role, exist_ok=True)
            (tmp_path / folder / "consumers" / f"{name}.key").write_text((tmp_path / "keys" / f"{name}.key").read_text())
        zone_security = security.load_security("curve", str(tmp_path / "keys" / "zone.key_secret"), "test zones")
        consumer_security = security.load_security("curve", str(tmp_path / "keys" / "consumer.key_secret"), "test")
        auth = start_authenticator(context, zone_security, str(tmp_path / "zone_allowed"), "test zones")
        server_key = keys.load_public_key(str(tmp_path / "keys" / "merger.key"))
        lines = [f"  secret_key: {tmp_path / 'keys' / 'merger.key_secret'}",
                 f"  allowed_keys_dir: {tmp_path / 'merger_allowed'}"]
    zones = []
    for port in ports[:2]:
        pub = context.socket(zmq.PUB)
        pub.setsockopt(zmq.LINGER, 0)
        security.secure_server(pub, zone_security, domain="skeletons")   # as a zone backend's skeletons
        pub.bind(f"tcp://127.0.0.1:{port}")
        zones.append(pub)
    zone_key = f", server_key: {tmp_path / 'keys' / 'zone.key'}" if mode == "curve" else ""
    (tmp_path / "merger.yaml").write_text(
        "zones:\n" + "".join(f"- {{name: zone{i + 1}, skeletons: 'tcp://127.0.0.1:{p}'{zone_key}}}\n"
                             for i, p in enumerate(ports[:2]))
        + f"endpoints: {{skeletons: 'tcp://127.0.0.1:{ports[2]}'}}\n"
        + f"output: {{jsonl: {tmp_path / 'merged.jsonl'}}}\nlogging: {{interval_s: 0.5}}\n"
        + "security:\n" + f"  mode: {mode}\n" + "".join(line + "\n" for line in lines))
    proc = subprocess.Popen([sys.executable, "-m", "edgepose.cli", "zones", "merge", "--config",
                             str(tmp_path / "merger.yaml"), "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    started = []
    for line in proc.stderr:
        started.append(line)
        if "merged skeletons on" in line:
            break
    assert proc.poll() is None, "".join(started)
    consumer = context.socket(zmq.SUB)
    consumer.setsockopt(zmq.LINGER, 0)
    consumer.setsockopt(zmq.SUBSCRIBE, SKELETONS_TOPIC)
    security.secure_client(consumer, consumer_security, server_key)
    consumer.connect(f"tcp://127.0.0.1:{ports[2]}")
    yield proc, zones, consumer
    for sock in zones + [consumer]:
        sock.close()
    if auth is not None:
        auth.stop()
    context.term()
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def send(zones, time_ns, per_zone):
    for pub, persons in zip(zones, per_zone):
        pub.send_multipart([SKELETONS_TOPIC, encode_skeletons3d(skeletons(time_ns, persons))])


def receive(consumer, time_ns, wait_s=5.0):
    """The merged set of `time_ns` (older ones skipped), or None."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if consumer.poll(100):
            merged = decode_skeletons3d(consumer.recv_multipart()[1])
            if merged.time_ns == time_ns:
                return merged
    return None


def test_a_person_handed_over_keeps_one_global_id_and_is_never_published_twice(merger):
    proc, zones, consumer = merger
    start = time.time_ns()
    k = 0
    while True:   # until the merger's subscriptions and the consumer's are up (a slow joiner loses messages)
        k += 1
        send(zones, start + k * PERIOD_NS, [[], []])
        if receive(consumer, start + k * PERIOD_NS, wait_s=0.2) is not None:
            break
        assert k < 200, "the merger published nothing for 40 s"
    walker_ids, standing = [], {}
    for step in range(121):
        t = start + (k + 1 + step) * PERIOD_NS
        x, zone1, zone2 = walk_scene(step)
        send(zones, t, [zone1, zone2])
        merged = receive(consumer, t)
        assert merged is not None, f"no merged set for step {step}"
        assert len(merged.ids) == 3, f"step {step} (walker at x = {x:.2f}): {len(merged.ids)} persons, not 3"
        assert len(set(merged.ids.tolist())) == 3
        centres = merged.joints.mean(axis=1)[:, 0] - BODY[:, 0].mean()
        walker = int(np.argmin(np.abs(centres - x)))
        walker_ids.append(int(merged.ids[walker]))
        for p in range(3):
            if p != walker:
                standing.setdefault(int(round(centres[p])), set()).add(int(merged.ids[p]))
    assert len(set(walker_ids)) == 1, f"the walker's global ids: {sorted(set(walker_ids))}"
    assert sorted(standing) == [-4, 4] and all(len(ids) == 1 for ids in standing.values()), standing
    assert walker_ids[0] not in standing[-4] | standing[4]
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    summary = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0
    assert summary["published"] >= 121 and summary["pairs"] > 0 and summary["malformed"] == [0, 0]


def _messages(time_ns, offset_m):
    """The same person seen by two zones, zone 2's estimate `offset_m` along x from zone 1's."""
    return [ZoneMessage(0, skeletons(time_ns, [(1, 0.0, 0.0)], noise_m=0.0), time_ns),
            ZoneMessage(1, skeletons(time_ns, [(2, 0.0, np.array([offset_m, 0.0, 0.0]))], noise_m=0.0), time_ns)]


def test_linked_zone_tracks_stay_one_person_until_they_drift_past_the_release_distance():
    params = MatchParams(max_distance_m=0.5, release_m=1.0)
    merger = Merger(params, max_age_s=1.0)
    t = 10 ** 9
    first = merger.merge(_messages(t, 0.05))
    assert len(first.ids) == 1
    t += PERIOD_NS
    apart = merger.merge(_messages(t, 0.7))    # beyond max_distance_m, within release_m: still linked
    assert apart.ids.tolist() == first.ids.tolist()
    fresh = Merger(params, max_age_s=1.0).merge(_messages(t, 0.7))   # not linked before: two persons
    assert len(fresh.ids) == 2
    t += PERIOD_NS
    released = merger.merge(_messages(t, 1.5))
    assert len(released.ids) == 2 and first.ids[0] in released.ids


def test_a_set_waits_for_a_zone_heard_lately_and_goes_out_without_it_after_max_wait():
    sync = ZoneSync(2, max_skew_ns=10_000_000, max_wait_ns=100_000_000, zone_timeout_ns=2_000_000_000)
    t = 10 ** 9
    sync.push(ZoneMessage(0, skeletons(t, []), t))
    sync.push(ZoneMessage(1, skeletons(t + 5_000_000, []), t))
    assert [m.zone for m in sync.pop(t)] == [0, 1]            # both within the skew: one set
    t += PERIOD_NS
    sync.push(ZoneMessage(0, skeletons(t, []), t))
    assert sync.pop(t + 50_000_000) is None                    # zone 2 was heard lately: wait for it
    assert [m.zone for m in sync.pop(t + 150_000_000)] == [0]  # ... but not past max_wait
    sync.push(ZoneMessage(1, skeletons(t, []), t + 160_000_000))
    assert sync.pop(t + 160_000_000) is None and sync.late == 1   # its message came after the set went out


def test_a_person_missing_from_its_zone_keeps_its_id_when_another_zone_track_takes_over_nearby():
    merger = Merger(MatchParams(max_distance_m=0.5), max_age_s=1.0, reacquire_s=1.0)
    t = 10 ** 9
    first = merger.merge([ZoneMessage(0, skeletons(t, [(1, 0.0, 0.0)], noise_m=0.0), t)])
    t += PERIOD_NS   # zone 1's message did not come; zone 2 starts its own track there, and sees a stranger
    later = merger.merge([ZoneMessage(1, skeletons(t, [(7, 0.05, 0.0), (8, 5.0, 0.0)], noise_m=0.0), t)])
    assert later.ids[0] == first.ids[0] and later.ids[1] != first.ids[0]
    assert merger.reacquired == 1


def test_merge_recorded_zone_outputs(tmp_path):
    """`edgepose zones merge --recorded`: the zones' JSON lines (as `edgepose replay` writes them) merged
    offline: three persons every frame, the walker under one id."""
    writers = [JsonlWriter(str(tmp_path / f"zone{z}.jsonl")) for z in (1, 2)]
    for step in range(121):
        _, zone1, zone2 = walk_scene(step)
        for writer, persons in zip(writers, (zone1, zone2)):
            writer.write(skeletons(10 ** 9 + step * PERIOD_NS, persons), frame=step)
    for writer in writers:
        writer.close()
    (tmp_path / "merger.yaml").write_text("zones:\n- {name: zone1, skeletons: 'tcp://127.0.0.1:1'}\n"
                                          "- {name: zone2, skeletons: 'tcp://127.0.0.1:2'}\nsecurity: {mode: plain}\n")
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "merge", "--config",
                          str(tmp_path / "merger.yaml"), "--recorded", str(tmp_path / "zone1.jsonl"),
                          str(tmp_path / "zone2.jsonl"), "--out", str(tmp_path / "merged.jsonl"), "--json"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    frames = sorted(read_frames_jsonl(str(tmp_path / "merged.jsonl")).values(), key=lambda f: f.t)
    assert len(frames) == 121 and all(len(f.ids) == 3 for f in frames)
    walker = set()
    for step, frame in enumerate(frames):
        x = walk_scene(step)[0]
        centres = np.nanmean(frame.joints, axis=1)[:, 0] - BODY[:, 0].mean()
        walker.add(int(frame.ids[np.argmin(np.abs(centres - x))]))
    assert len(walker) == 1 and json.loads(run.stdout)["global_ids"] == 3


def test_a_zone_publishing_one_body_twice_gives_one_person_but_two_close_bodies_stay_two():
    t = 10 ** 9
    twice = [ZoneMessage(0, skeletons(t, [(1, 0.0, 0.0), (2, 0.05, 0.0)], noise_m=0.0), t),
             ZoneMessage(1, skeletons(t, [(7, 0.02, 0.0)], noise_m=0.0), t)]
    assert len(Merger().merge(twice).ids) == 1
    close = [ZoneMessage(0, skeletons(t, [(1, 0.0, 0.0), (2, 0.45, 0.0)], noise_m=0.0), t),
             ZoneMessage(1, skeletons(t, [(7, 0.02, 0.0)], noise_m=0.0), t)]
    assert len(Merger().merge(close).ids) == 2
