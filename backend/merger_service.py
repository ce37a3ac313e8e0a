"""`edgepose zones merge`: the merger process. SUB to every zone backend's Skeletons3D, sync, merge, PUB the
site's Skeletons3D (with global ids) on one socket, as a single backend would; statistics and a clean stop.

Security as the backend's: in curve mode the merger is a CURVE client of every zone backend (its public key in
their allow-lists, theirs in its config) and a CURVE server to its consumers (an allow-list folder).
"""
import logging
import threading
import time
from collections import deque
from typing import Any, Deque, Dict, Iterator, List, Optional, Sequence

import numpy as np
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.proto import keys, security
from edgepose.proto.topics import MAX_MESSAGE_BYTES, SKELETONS_TOPIC, bind_endpoint
from edgepose.proto.wire import Skeletons3D, WireError, decode_skeletons3d, encode_skeletons3d

from .evaluate import read_frames_jsonl
from .jsonl import JsonlWriter
from .merger import MatchParams, Merger, ZoneMessage, ZoneSync
from .receiver import bind_socket
from .service import run_until_signalled

log = logging.getLogger(__name__)
KEPT_TIMES = 100_000   # latency samples kept for the final summary (about an hour of sets at 30 Hz)


def _percentiles(values) -> Dict[str, Optional[float]]:
    if not len(values):
        return {"median": None, "p90": None}
    return {"median": round(float(np.median(values)), 3), "p90": round(float(np.percentile(values, 90)), 3)}


class MergerService:
    """Subscribe to the zones, bind the merged PUB socket; `run` until `stop_event` is set."""

    def __init__(self, config: Dict[str, Any], *, context: Optional[zmq.Context] = None):
        self.config = config
        self.zones = [zone["name"] for zone in config["zones"]]
        self.context = context or zmq.Context()
        self.log_interval_s = float(config["logging"]["interval_s"])
        section = config["security"]
        self.security = security.load_security(section["mode"], section["secret_key"], "merger")
        self.auth = start_authenticator(self.context, self.security, section["allowed_keys_dir"],
                                        "merger", self.log_interval_s)
        self.subs: List[zmq.Socket] = [self._subscribe(zone) for zone in config["zones"]]
        self.pub = bind_socket(self.context, zmq.PUB, bind_endpoint(config["endpoints"]["skeletons"],
                                                                    not self.security.curve),
                               "skeletons", socket_security=self.security)
        if self.auth is not None:
            self.auth.watch(self.pub)
        sync = config["sync"]
        self.sync = ZoneSync(len(self.zones), max_skew_ns=int(sync["max_skew_s"] * 1e9),
                             max_wait_ns=int(sync["max_wait_s"] * 1e9),
                             zone_timeout_ns=int(sync["zone_timeout_s"] * 1e9))
        self.merger = Merger(MatchParams(**config["association"]), **config["ids"])
        self.jsonl = JsonlWriter(config["output"]["jsonl"]) if config["output"]["jsonl"] else None
        self.received = [0] * len(self.zones)
        self.malformed = [0] * len(self.zones)
        self.published = 0
        self.unsendable = 0
        self.added_ms: Deque[float] = deque(maxlen=KEPT_TIMES)   # a zone message's arrival -> its set published
        self.merge_ms: Deque[float] = deque(maxlen=KEPT_TIMES)   # the merge step's own time
        self.stop_event = threading.Event()

    def _subscribe(self, zone: Dict[str, Any]) -> zmq.Socket:
        server_key = keys.load_public_key(zone["server_key"]) if self.security.curve else None
        sub = self.context.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        sub.setsockopt(zmq.RCVHWM, 1000)
        sub.setsockopt(zmq.SUBSCRIBE, SKELETONS_TOPIC)
        security.secure_client(sub, self.security, server_key)
        try:
            sub.connect(zone["skeletons"])
        except zmq.ZMQError as error:
            sub.close()
            raise ValueError(f"zones[{zone['name']}].skeletons {zone['skeletons']!r}: cannot connect ({error}); "
                             "use tcp://HOST:PORT of the zone backend's endpoints.skeletons") from None
        return sub

    def _receive(self, poller: zmq.Poller, poll_ms: int) -> None:
        for sub, _ in poller.poll(poll_ms):
            zone = self.subs.index(sub)
            while True:
                try:
                    parts = sub.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                now = time.time_ns()
                self.received[zone] += 1
                try:
                    if len(parts) != 2 or parts[0] != SKELETONS_TOPIC:
                        raise WireError(f"expected [{SKELETONS_TOPIC!r}, payload], got {len(parts)} parts")
                    self.sync.push(ZoneMessage(zone, decode_skeletons3d(parts[1]), now))
                except WireError as error:
                    self.malformed[zone] += 1
                    log.debug("merger: dropped a message of zone %s: %s", self.zones[zone], error)

    def _publish(self, messages: List[ZoneMessage]) -> None:
        start = time.perf_counter()
        merged = self.merger.merge(messages)
        try:
            payload = encode_skeletons3d(merged)
        except WireError as error:
            self.unsendable += 1
            log.warning("merger: cannot send the set at %d: %s", merged.time_ns, error)
            return
        self.pub.send_multipart([SKELETONS_TOPIC, payload])
        sent = time.time_ns()
        self.merge_ms.append((time.perf_counter() - start) * 1e3)
        self.added_ms.extend((sent - m.received_ns) / 1e6 for m in messages)
        self.published += 1
        if self.jsonl is not None:
            self.jsonl.write(merged)

    def summary(self) -> Dict[str, Any]:
        return {"zones": self.zones, "received": list(self.received), "malformed": list(self.malformed),
                "published": self.published, "unsendable": self.unsendable, "late": self.sync.late,
                "overflow": self.sync.overflow, "incomplete_sets": self.sync.incomplete,
                "pairs": self.merger.pairs, "relinked": self.merger.relinked, "reacquired": self.merger.reacquired,
                "absorbed": self.merger.absorbed,
                "global_ids": self.merger.next_gid - 1,
                "added_latency_ms": _percentiles(self.added_ms), "merge_ms": _percentiles(self.merge_ms)}

    def _log_stats(self) -> None:
        s = self.summary()
        log.info("merger: received %s, published %d; late %d, incomplete sets %d, malformed %s; added latency "
                 "median %s ms (p90 %s), merge %s ms; global ids so far %d",
                 dict(zip(self.zones, s["received"])), s["published"], s["late"], s["incomplete_sets"],
                 dict(zip(self.zones, s["malformed"])), s["added_latency_ms"]["median"],
                 s["added_latency_ms"]["p90"], s["merge_ms"]["median"], s["global_ids"])

    def run(self, poll_ms: int = 2) -> None:
        poller = zmq.Poller()
        for sub in self.subs:
            poller.register(sub, zmq.POLLIN)
        log.info("merger: zones %s; merged skeletons on %s", self.zones,
                 self.pub.getsockopt_string(zmq.LAST_ENDPOINT))
        last_log = time.monotonic()
        while not self.stop_event.is_set():
            self._receive(poller, poll_ms)
            while True:
                messages = self.sync.pop(time.time_ns())
                if messages is None:
                    break
                self._publish(messages)
            if time.monotonic() - last_log >= self.log_interval_s:
                self._log_stats()
                last_log = time.monotonic()
        self._log_stats()

    def close(self) -> None:
        if self.auth is not None:
            self.auth.stop()
        for sub in self.subs:
            sub.close(linger=0)
        self.pub.close(linger=0)
        if self.jsonl is not None:
            self.jsonl.close()


def skeletons_from_jsonl(path: str) -> List[Skeletons3D]:
    """A zone backend's JSON lines output (`output.jsonl`, `edgepose replay --out`) as its Skeletons3D, in
    time order (present joints get confidence 1: the format keeps the joints, not their confidences)."""
    frames = sorted(read_frames_jsonl(path).values(), key=lambda f: f.t if f.t is not None else -1.0)
    if any(f.t is None for f in frames):
        raise ValueError(f"{path}: frames without a time 't': merge needs the times of the zones' outputs")
    out = []
    for f in frames:
        present = np.all(np.isfinite(f.joints), axis=-1)
        out.append(Skeletons3D(int(round(f.t * 1e9)), {}, f.ids, np.where(present[..., None], f.joints, 0.0),
                               np.where(present[..., None], np.nan_to_num(f.cov), 0.0), present.astype(np.float64)))
    return out


def merge_recorded(config: Dict[str, Any], outputs: Sequence[Sequence[Skeletons3D]]) -> Iterator[Skeletons3D]:
    """The merger over the zones' recorded outputs (one sequence per zone of the config, in its order), each
    message received at its own time: the hand-over without the timing of live sockets."""
    if len(outputs) != len(config["zones"]):
        raise ValueError(f"{len(outputs)} recorded outputs for the {len(config['zones'])} zones of the merger "
                         "config: give one per zone, in the config's order")
    sync_section = config["sync"]
    sync = ZoneSync(len(outputs), max_skew_ns=int(sync_section["max_skew_s"] * 1e9),
                    max_wait_ns=int(sync_section["max_wait_s"] * 1e9),
                    zone_timeout_ns=int(sync_section["zone_timeout_s"] * 1e9))
    merger = Merger(MatchParams(**config["association"]), **config["ids"])
    by_time: Dict[int, List[ZoneMessage]] = {}
    for zone, output in enumerate(outputs):
        for skeletons in output:
            by_time.setdefault(skeletons.time_ns, []).append(ZoneMessage(zone, skeletons, skeletons.time_ns))
    times = sorted(by_time)
    for k, time_ns in enumerate(times):
        for message in by_time[time_ns]:
            sync.push(message)
        now = times[k + 1] if k + 1 < len(times) else 1 << 62   # the clock reaches the next message's time
        while True:
            ready = sync.pop(now)
            if ready is None:
                break
            yield merger.merge(ready)


def run_merger(config: Dict[str, Any]) -> Dict[str, Any]:
    """Run until SIGINT or SIGTERM; returns the summary (counts, added latency)."""
    logging.getLogger("edgepose").setLevel(config["logging"]["level"])
    service = MergerService(config)
    run_until_signalled(service, "merger")
    return service.summary()
