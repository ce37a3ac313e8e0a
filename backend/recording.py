"""Sessions recorded as MCAP (protobuf schemas embedded: Foxglove and the `mcap` tools open them) and the backend
run again on a recording, so that a field problem can be reproduced at a desk.

Topics (one channel each, `mcap-protobuf-support` embeds the `edgepose.v1` file descriptor):
- ``/edgepose/frame2d/<sensor>``: every Frame2D the backend received, log time = its receipt;
- ``/edgepose/feedback2d/<sensor>``: every Feedback2D it published;
- ``/edgepose/skeletons3d``: every Skeletons3D it published, publish time = the `now_ns` its step ran with.

A Skeletons3D names the capture time of every frame that went into it, so a replay rebuilds each frame set
exactly from the recorded frames and steps a fresh pipeline with the recorded `now_ns`: the same input in the
same order, hence the same output when the config is the same (`replay_recording`).
"""
import os
import time
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple

from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import yaml_text
from edgepose.proto.wire import Frame2D, Skeletons3D, WireError, decode_frame2d, decode_skeletons3d

from .pipeline import Pipeline, StepResult
from .sync import FrameSet

FRAMES_PREFIX = "/edgepose/frame2d/"
FEEDBACK_PREFIX = "/edgepose/feedback2d/"
SKELETONS = "/edgepose/skeletons3d"


class RecordingError(ValueError):
    """A recording that cannot be written or replayed; the message names the file and the fix."""


class McapRecorder:
    """Write a session to `path` as it happens (the service calls it from its loop). The payloads go in as
    received or sent, unparsed; `attachments` (name -> bytes: the calibration and config files) go in once,
    so that the recording replays on its own."""

    def __init__(self, path: str, attachments: Optional[Dict[str, bytes]] = None):
        from mcap.well_known import MessageEncoding
        from mcap.writer import Writer
        from mcap_protobuf.schema import register_schema
        try:
            self._file = open(path, "wb")
        except OSError as exc:
            raise RecordingError(f"recording {path}: cannot write it ({exc.strerror}); pick a writable path") from None
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="edgepose")
        self._schemas = {kind: register_schema(self._writer, kind) for kind in (pb.Frame2D, pb.Feedback2D, pb.Skeletons3D)}
        self._encoding = MessageEncoding.Protobuf
        self._channels: Dict[str, int] = {}
        now = time.time_ns()
        for name, data in (attachments or {}).items():
            self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                        media_type="application/octet-stream", data=data)
        self.path = path
        self.messages = 0

    def _write(self, topic: str, kind, payload: bytes, log_ns: int, publish_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=self._encoding, schema_id=self._schemas[kind])
        self._writer.add_message(channel_id=channel, log_time=log_ns, publish_time=publish_ns, data=payload,
                                 sequence=self.messages)
        self.messages += 1

    def frame(self, sensor_id: str, payload: bytes, received_ns: int) -> None:
        self._write(FRAMES_PREFIX + sensor_id, pb.Frame2D, payload, received_ns, received_ns)

    def feedback(self, sensor_id: str, payload: bytes, sent_ns: int) -> None:
        self._write(FEEDBACK_PREFIX + sensor_id, pb.Feedback2D, payload, sent_ns, sent_ns)

    def skeletons(self, payload: bytes, sent_ns: int, step_now_ns: int) -> None:
        self._write(SKELETONS, pb.Skeletons3D, payload, sent_ns, step_now_ns)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


CALIBRATION_ATTACHMENT = "calibration"      # + the calibration file's extension
CONFIG_ATTACHMENT = "backend.yaml"


def session_attachments(config: Dict) -> Dict[str, bytes]:
    """The files a replay needs: the calibration as it is on disk and the effective backend config."""
    path = config["calibration"]
    try:
        with open(path, "rb") as handle:
            calibration = handle.read()
    except OSError as exc:
        raise RecordingError(f"calibration {path}: cannot read it for the recording ({exc.strerror})") from None
    return {CALIBRATION_ATTACHMENT + os.path.splitext(path)[1].lower(): calibration,
            CONFIG_ATTACHMENT: yaml_text.dump(config, default_flow_style=False).encode("utf-8")}


class RecordedSet(NamedTuple):
    skeletons: Skeletons3D     # what the backend published
    payload: bytes             # ... as it went out
    now_ns: int                # the time its step ran with
    frame_set: FrameSet        # the frames that went into it, rebuilt from the recorded Frame2D


class Recording(NamedTuple):
    sets: List[RecordedSet]           # in publishing order
    unused_frames: int                # recorded frames that no published set used
    attachments: Dict[str, bytes]     # the files the recorder was given (calibration, config)


def read_recording(path: str) -> Recording:
    """The recorded frame sets, rebuilt, and the attached files."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    frames: Dict[Tuple[str, int], Frame2D] = {}
    published: List[Tuple[Skeletons3D, bytes, int]] = []
    attachments: Dict[str, bytes] = {}
    try:
        with open(path, "rb") as handle:
            reader = make_reader(handle)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                if channel.topic.startswith(FRAMES_PREFIX):
                    frame = decode_frame2d(message.data)
                    frames[(frame.sensor_id, frame.capture_ns)] = frame
                elif channel.topic == SKELETONS:
                    published.append((decode_skeletons3d(message.data), bytes(message.data), message.publish_time))
            attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
    except OSError as exc:
        raise RecordingError(f"recording {path}: cannot read it ({exc.strerror})") from None
    except (McapError, WireError, ValueError) as exc:
        raise RecordingError(f"recording {path}: not a readable edgepose MCAP ({exc})") from None
    sets, used = [], set()
    for skeletons, payload, now_ns in published:
        keys = list(skeletons.capture_ns.items())
        missing = [key for key in keys if key not in frames]
        if missing:
            raise RecordingError(f"recording {path}: the set at {skeletons.time_ns} names frames that are not in it "
                                 f"({missing[0][0]} at {missing[0][1]}): was it cut?")
        used.update(keys)
        frame_set = FrameSet(skeletons.time_ns, {sid: frames[(sid, t)] for sid, t in keys})
        sets.append(RecordedSet(skeletons, payload, now_ns, frame_set))
    return Recording(sets, len(frames) - len(used), attachments)


def replay_recording(sets: List[RecordedSet], pipeline: Pipeline) -> Iterator[Tuple[RecordedSet, StepResult]]:
    """Step `pipeline` over the recorded sets with their recorded times; yields each with the new result."""
    for recorded in sets:
        yield recorded, pipeline.step(recorded.frame_set, now_ns=recorded.now_ns)
