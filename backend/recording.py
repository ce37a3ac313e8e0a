"""Sessions recorded as MCAP (protobuf schemas embedded: Foxglove and the `mcap` tools open them) and the backend
run again on a recording, so that a field problem can be reproduced at a desk.

Topics (one channel each, `mcap-protobuf-support` embeds the `edgepose.v1` file descriptor):
- ``/edgepose/frame2d/<sensor>``: every Frame2D the backend received, log time = its receipt;
- ``/edgepose/feedback2d/<sensor>``: every Feedback2D it published;
- ``/edgepose/skeletons3d``: every Skeletons3D it published, publish time = the `now_ns` its step ran with.

A Skeletons3D names the capture time of every frame that went into it, so a replay rebuilds each frame set
exactly from the recorded frames and steps a fresh pipeline with the recorded `now_ns`: the same input (the
pipeline orders a set's frames by the calibration), hence the same output when the config is the same.
"""
import contextlib
import os
import time
from typing import Collection, Dict, Iterator, List, NamedTuple, Optional, Tuple

from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import yaml_text
from edgepose.proto.wire import Frame2D, Skeletons3D, WireError, decode_frame2d_many, decode_skeletons3d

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
    sets: Collection[RecordedSet]     # in publishing order
    unused_frames: int                # recorded Frame2D messages that no published set used
    attachments: Dict[str, bytes]     # the files the recorder was given (calibration, config)


@contextlib.contextmanager
def _reading(path: str) -> Iterator[None]:
    """`RecordingError` for what goes wrong while reading `path` (the message names the file)."""
    from mcap.exceptions import McapError
    try:
        yield
    except RecordingError:
        raise
    except OSError as exc:
        raise RecordingError(f"recording {path}: cannot read it ({exc.strerror})") from None
    except (McapError, WireError, ValueError) as exc:
        raise RecordingError(f"recording {path}: not a readable edgepose MCAP "
                             f"({str(exc) or 'it ends before its records do'})") from None   # EndOfFile says nothing


class RecordedSets:
    """The frame sets of a recording, rebuilt one at a time as its messages stream by in log-time order (a
    set's Skeletons3D comes after the frames it names), so that a reader can run ahead of the replay; frames
    are decoded in one batch per set. `len` and `frame_messages` come from the file's summary."""

    def __init__(self, path: str):
        from mcap.reader import make_reader
        self.path = path
        with _reading(path), open(path, "rb") as handle:
            reader = make_reader(handle)
            counts: Dict[str, int] = {}
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                for channel_id, count in summary.statistics.channel_message_counts.items():
                    topic = summary.channels[channel_id].topic
                    counts[topic] = counts.get(topic, 0) + count
            else:   # an unfinished file: count by reading it
                for _schema, channel, _message in reader.iter_messages():
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
        self.sets = counts.get(SKELETONS, 0)
        self.frame_messages = sum(n for topic, n in counts.items() if topic.startswith(FRAMES_PREFIX))

    def __len__(self) -> int:
        return self.sets

    def __iter__(self) -> Iterator[RecordedSet]:
        from mcap.reader import make_reader
        frames: Dict[Tuple[str, int], Frame2D] = {}
        pending: List[bytes] = []
        with _reading(self.path), open(self.path, "rb") as handle:
            for _schema, channel, message in make_reader(handle).iter_messages(log_time_order=True):
                if channel.topic.startswith(FRAMES_PREFIX):
                    pending.append(bytes(message.data))
                elif channel.topic == SKELETONS:
                    for frame in decode_frame2d_many(pending):
                        if isinstance(frame, WireError):
                            raise frame
                        frames[(frame.sensor_id, frame.capture_ns)] = frame
                    pending = []
                    yield self._rebuilt(decode_skeletons3d(message.data), bytes(message.data), message.publish_time,
                                        frames)

    def _rebuilt(self, skeletons: Skeletons3D, payload: bytes, now_ns: int,
                 frames: Dict[Tuple[str, int], Frame2D]) -> RecordedSet:
        """The set `skeletons` names, its frames taken out of `frames` (sync uses a frame once)."""
        keys = list(skeletons.capture_ns.items())
        missing = [key for key in keys if key not in frames]
        if missing:
            raise RecordingError(f"recording {self.path}: the set at {skeletons.time_ns} names frames that are not in "
                                 f"it ({missing[0][0]} at {missing[0][1]}): was it cut?")
        frame_set = FrameSet(skeletons.time_ns, {sid: frames.pop((sid, t)) for sid, t in keys})
        return RecordedSet(skeletons, payload, now_ns, frame_set)


def read_attachments(path: str) -> Dict[str, bytes]:
    """The files attached to a recording (calibration, config), by name."""
    from mcap.reader import make_reader
    with _reading(path), open(path, "rb") as handle:
        return {a.name: bytes(a.data) for a in make_reader(handle).iter_attachments()}


def read_recording(path: str) -> Recording:
    """All recorded frame sets, rebuilt, and the attached files."""
    sets = RecordedSets(path)
    rebuilt = list(sets)
    used = sum(len(recorded.frame_set.frames) for recorded in rebuilt)
    return Recording(rebuilt, sets.frame_messages - used, read_attachments(path))

