"""`edgepose backend run`: the live fusion service. Sockets, the receive -> sync -> pipeline loop, publishing,
periodic statistics and a clean stop; the fusion itself is `pipeline.Pipeline`, shared with replay and bench.
"""
import logging
import signal
import threading
import time
from typing import Any, Dict, Optional

import numpy as np
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.auth.subscriptions import GuardedPublisher, consumers_only, feedback_policy
from edgepose.proto import security
from edgepose.proto.calibration import load_calibration
from edgepose.proto.topics import RECEIPTS_TOPIC, SKELETONS_TOPIC, bind_endpoint, feedback_topic

from .jsonl import JsonlWriter
from .pipeline import Pipeline, pipeline_from_config, single_threaded_blas
from .receipts import RECEIPT_INTERVAL_S, ReceiptBook
from .receiver import Receiver, bind_socket
from .recording import McapRecorder, session_attachments
from .sync import FrameSync
from .warmup import warm_up

log = logging.getLogger(__name__)


class Stats:
    """Counters and per-stage times since the last log line."""

    def __init__(self):
        self.sets = 0
        self.times: Dict[str, list] = {}

    def add(self, timings_ms: Dict[str, float]) -> None:
        self.sets += 1
        for stage, ms in timings_ms.items():
            self.times.setdefault(stage, []).append(ms)

    def line(self, seconds: float) -> str:
        stages = " ".join(f"{k}={np.median(v):.2f}" for k, v in self.times.items())
        return f"{self.sets / seconds:.1f} sets/s; median ms: {stages or '-'}"


class BackendService:
    """The backend process: bind PULL (frames), PUB (feedback) and PUB (skeletons), then `run` until stopped."""

    def __init__(self, config: Dict[str, Any], *, context: Optional[zmq.Context] = None):
        if not config.get("calibration"):
            raise ValueError("calibration: the backend needs a calibration file; set `calibration: PATH`")
        self.cameras = load_calibration(config["calibration"])
        self.pipeline: Pipeline = pipeline_from_config(self.cameras, config)
        warm_up(lambda rig: pipeline_from_config(rig, config), len(self.cameras))   # before any socket binds
        sync = config["sync"]
        self.sync = FrameSync([c.name for c in self.cameras], max_skew_ns=int(sync["max_skew_s"] * 1e9),
                              max_wait_ns=int(sync["max_wait_s"] * 1e9),
                              sensor_timeout_ns=int(sync["sensor_timeout_s"] * 1e9),
                              sizes={c.name: c.size for c in self.cameras})
        self.log_interval_s = float(config["logging"]["interval_s"])
        self.context = context or zmq.Context()
        plain = config["security"]["mode"] == security.PLAIN   # plain: wildcard defaults bind loopback only
        ep = {name: bind_endpoint(value, plain) for name, value in config["endpoints"].items()}
        # CURVE on all three sockets; one ZAP handler admits each socket's roles (edgepose.auth): frames from
        # sensors, each as its own id; feedback to its sensor and to consumers; skeletons to consumers.
        socket_security = security.backend_security(config)
        self.auth = start_authenticator(self.context, socket_security,
                                        config["security"]["allowed_keys_dir"], "backend",
                                        self.log_interval_s, config["security"]["allowed_keys_reload_s"])
        self.receiver = Receiver(ep["frames"], context=self.context, log_interval_s=self.log_interval_s,
                                 socket_security=socket_security, max_future_s=sync["max_future_s"],
                                 max_past_s=sync["max_past_s"], auth=self.auth)
        self.max_publish_age_ns = int(sync["max_publish_age_s"] * 1e9)
        self.stale_sets = 0
        self.feedback_pub = GuardedPublisher(bind_socket(self.context, zmq.XPUB, ep["feedback"], "feedback",
                                                         {zmq.XPUB_MANUAL: 1}, socket_security),
                                             self.auth, feedback_policy, "feedback")
        self.skeletons_pub = GuardedPublisher(bind_socket(self.context, zmq.XPUB, ep["skeletons"], "skeletons",
                                                          {zmq.XPUB_MANUAL: 1}, socket_security),
                                              self.auth, consumers_only, "skeletons")
        if self.auth is not None:
            self.auth.watch(self.receiver.socket, self.feedback_pub.socket, self.skeletons_pub.socket)
        self.jsonl = JsonlWriter(config["output"]["jsonl"]) if config["output"]["jsonl"] else None
        self.recorder = None
        if config["output"]["mcap"]:
            self.recorder = McapRecorder(config["output"]["mcap"], session_attachments(config))
        if self.recorder is not None:
            self.receiver.tap = self.recorder.frame
        self.stop_event = threading.Event()
        self.receipts = ReceiptBook()   # published each second for the fleet (its sender-health evidence)
        self._unknown_logged: Dict[str, int] = {}
        self._received: Dict[str, int] = {}
        self.failed_sets = 0
        self._last_failure_log = -float("inf")

    def _step(self, frame_set, now_ns: int):
        """The pipeline step; an exception in it (a fusion bug on some input) costs that frame set, not the
        service: counted in `failed_sets`, logged with its traceback at most once per log interval."""
        try:
            return self.pipeline.step(frame_set, now_ns=now_ns)
        except Exception:
            self.failed_sets += 1
            if time.monotonic() - self._last_failure_log >= self.log_interval_s:
                log.exception("backend: frame set at %d failed (%d so far); dropped", frame_set.time_ns,
                              self.failed_sets)
                self._last_failure_log = time.monotonic()
            return None

    def publish(self, result, step_now_ns: int) -> None:
        """Send the step's feedback and skeletons (and write them to the outputs); `step_now_ns` is the time
        the step ran with, which a recording keeps so that a replay can step with it again."""
        for sensor_id, payload in result.feedback_payloads.items():
            self.feedback_pub.send_multipart([feedback_topic(sensor_id), payload])
        self.skeletons_pub.send_multipart([SKELETONS_TOPIC, result.skeletons_payload])
        if self.jsonl is not None:
            self.jsonl.write(result.skeletons)
        if self.recorder is not None:
            sent = time.time_ns()
            for sensor_id, payload in result.feedback_payloads.items():
                self.recorder.feedback(sensor_id, payload, sent)
            self.recorder.skeletons(result.skeletons_payload, sent, step_now_ns)

    def _log_stats(self, stats: Stats, seconds: float) -> None:
        log.info("backend: %s; malformed %d, failed sets %d, stale sets %d, capture stamps out of window %s",
                 stats.line(seconds), self.receiver.malformed, self.failed_sets, self.stale_sets,
                 self.receiver.out_of_window or "none")
        if self.auth is not None:
            log.info("backend: refused: handshakes %d, frames under another sensor's id %s, frames of revoked keys "
                     "%d, subscriptions %d; revoked connections closed %d", self.auth.denied,
                     self.receiver.spoofed or "none", self.receiver.revoked,
                     self.feedback_pub.refused + self.skeletons_pub.refused, self.auth.revoked)
        active = self.sync.active()
        for sid, st in self.sync.stats().items():
            rate = (st.received - self._received.get(sid, 0)) / seconds
            self._received[sid] = st.received
            log.info("sensor %s: %.1f msg/s%s; used %d dropped %d (left_out %d superseded %d) late %d duplicate %d "
                     "out_of_order %d future %d wrong_size %d timeouts %d rejoins %d; mean skew %.1f ms, max %.1f ms; clock "
                     "offset %s", sid, rate, "" if sid in active else " (silent)", st.used, st.dropped, st.left_out,
                     st.superseded, st.late, st.duplicate, st.out_of_order, st.future, st.wrong_size, st.timeouts,
                     st.rejoins, st.mean_skew_ms, st.skew_max_ns / 1e6,
                     "?" if st.clock_offset_ms is None else "%+.1f ms" % st.clock_offset_ms)
        new = {sid: n for sid, n in self.sync.unknown.items() if n > self._unknown_logged.get(sid, 0)}
        if new:
            log.warning("dropped frames of unknown sensors %s (counts so far): add them to the calibration",
                        ", ".join(f"{sid!r} {n}" for sid, n in new.items()))
            self._unknown_logged.update(new)

    def run(self, poll_ms: int = 5) -> None:
        """Receive, sync, fuse and publish until `stop_event` is set."""
        stats, last_log = Stats(), time.monotonic()
        next_receipt = last_log
        log.info("backend: %d cameras %s; frames on %s", len(self.cameras), [c.name for c in self.cameras],
                 self.receiver.endpoint)
        while not self.stop_event.is_set():
            self.feedback_pub.drain()
            self.skeletons_pub.drain()
            frames = self.receiver.receive(poll_ms)
            self.receipts.count(frames, time.time_ns())
            for frame in frames:
                self.sync.push(frame, time.time_ns())
            if time.monotonic() >= next_receipt:
                next_receipt = time.monotonic() + RECEIPT_INTERVAL_S
                self.skeletons_pub.send_multipart([RECEIPTS_TOPIC, self.receipts.payload()])
            while True:
                now = time.time_ns()
                frame_set = self.sync.pop(now)
                if frame_set is None:
                    break
                if now - frame_set.time_ns > self.max_publish_age_ns:  # after a stall: news nobody wants
                    self.stale_sets += 1
                    continue
                result = self._step(frame_set, now)
                if result is not None:
                    self.publish(result, now)
                    stats.add(result.timings_ms)
            if time.monotonic() - last_log >= self.log_interval_s:
                self._log_stats(stats, time.monotonic() - last_log)
                stats, last_log = Stats(), time.monotonic()
        next_receipt = last_log
        self._log_stats(stats, max(time.monotonic() - last_log, 1e-3))

    def close(self) -> None:
        if self.auth is not None:
            self.auth.stop()
        self.receiver.close()
        self.feedback_pub.close(linger=0)
        self.skeletons_pub.close(linger=0)
        if self.jsonl is not None:
            self.jsonl.close()
        if self.recorder is not None:
            self.recorder.close()


def run_until_signalled(service, what: str) -> None:
    """`service.run()` until SIGINT or SIGTERM sets its `stop_event`, then `service.close()`; the previous
    signal handlers are restored after. `what` names the process in the log ("backend", "merger")."""
    def stop(signum, _frame):
        log.info("%s: %s, stopping", what, signal.Signals(signum).name)
        service.stop_event.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        service.run()
    finally:
        service.close()
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_service(config: Dict[str, Any]) -> Dict[str, int]:
    """Run until SIGINT or SIGTERM, then close the sockets and the output file; returns the final counts."""
    logging.getLogger("edgepose").setLevel(config["logging"]["level"])
    single_threaded_blas()
    service = BackendService(config)
    run_until_signalled(service, "backend")
    log.info("backend: stopped after %d frame sets", service.sync.sets)
    return {"frame_sets": service.sync.sets, "received": service.receiver.received,
            "malformed": service.receiver.malformed, "failed_sets": service.failed_sets,
            "stale_sets": service.stale_sets}
