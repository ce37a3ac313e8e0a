"""`edgepose zones play`: a recording's cameras as live sensors of a zone split. Each camera's detections go
out as Frame2D, paced at the recording's frame rate and stamped with the wall clock, to every zone backend whose
calibration holds the camera (a border camera to both of its zones), as the sensors of a zoned site send.

Detections are points, not heatmaps, so the sensors' feedback fusion is not run: the backends' feedback goes
unread (as with `edgepose replay --no-feedback`).
"""
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import zmq
from edgepose.proto import security
from edgepose.proto.topics import MAX_PAYLOAD_BYTES
from edgepose.proto.wire import Frame2D, encode_frame2d

from .detections import Recording, frame_period_ns

LEAD_S = 1.0   # the first frame's capture time lies this far ahead of the start: the connections form first


def play(recording: Recording, sizes: Dict[str, Tuple[int, int]], targets: Dict[str, List[int]],
         endpoints: Sequence[str], *, fps: float, socket_security: security.SocketSecurity,
         server_key: Optional[bytes] = None, stop: Callable[[], bool] = lambda: False,
         progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, int]:
    """Push every frame of `recording` to the zone backends (`targets`: camera -> indices into `endpoints`,
    the backends' frames endpoints to connect to); returns the clock of the run (start_ns, period_ns), frames
    sent and the frames the player fell behind on."""
    period_ns = frame_period_ns(fps)
    unknown = sorted(set(name for frame in recording.frames for name in frame) - set(targets))
    if unknown:
        raise ValueError(f"cameras {unknown} of the recording are in no zone: split the same calibration")
    context = zmq.Context()
    pushes = []
    for endpoint in endpoints:
        push = context.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 2000)
        push.setsockopt(zmq.SNDHWM, 1000)
        security.secure_client(push, socket_security, server_key)
        push.connect(endpoint)
        pushes.append(push)
    start_ns = time.time_ns() + int(LEAD_S * 1e9)
    sent = behind = dropped = 0
    try:
        for k, frame in enumerate(recording.frames):
            if stop():
                break
            capture_ns = start_ns + k * period_ns
            wait_s = (capture_ns - time.time_ns()) / 1e9
            if wait_s > 0:
                time.sleep(wait_s)
            elif -wait_s * 1e9 > period_ns:
                behind += 1
            for name, persons in frame.items():
                width, height = sizes[name]
                payload = encode_frame2d(Frame2D(name, k, capture_ns, time.time_ns(), width, height, 0, 0, {}, None,
                                                 persons))
                if len(payload) > MAX_PAYLOAD_BYTES:
                    dropped += 1
                    continue
                for zone in targets[name]:
                    try:
                        pushes[zone].send(payload, zmq.NOBLOCK)
                        sent += 1
                    except zmq.Again:
                        dropped += 1
            if progress is not None:
                progress(k + 1, len(recording.frames))
    finally:
        for push in pushes:
            push.close()
        context.term()
    return {"frames": len(recording.frames), "start_ns": start_ns, "period_ns": period_ns, "sent": sent,
            "dropped": dropped, "frames_behind": behind}
