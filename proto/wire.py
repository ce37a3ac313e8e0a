"""numpy arrays <-> the edgepose.v1 wire messages, with validation on decode.

Whole arrays (persons x joints x ...) go in and out; nothing loops over joints in Python. Every decode_*
raises only WireError, whose message names the message and the field, so a receiver can count and drop.
The bit layout of 2D persons is documented in edgepose.proto (message Persons2D).

Several messages at once: `decode_frame2d_many` (the backend's receiver, per poll) and
`encode_feedback2d_many` (one Feedback2D per sensor per frame set) run one pass of array operations over all
the messages' persons, so the cost grows far slower than the number of sensors. `edgepose bench backend`
(thread CPU ms, load 1.8 to 3.6): decode of 4 / 16 sensors' frames 0.26 / 0.78 (one by one: 0.76 / 3.1);
encoding of their feedback and the skeletons 0.50 / 1.10 (before: 0.84 / 2.9).
"""
import itertools
import math
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
from google.protobuf.message import DecodeError

from . import bitpack
from . import edgepose_pb2 as pb
from .joints import NUM_JOINTS

# Sensor stages timed in Frame2D; their sum plus waiting is the send delay, which is carried on its own.
STAGES = ("capture", "detect", "pose", "post", "feedback")
_NO_STAGES = [0.0] * len(STAGES)
MAX_PERSONS = 64
MAX_SENSOR_ID_CHARS = 64
MAX_IMAGE_SIDE = 16384
MAX_SOURCE_INDEX = 2 ** 63      # Frame2D.source_index fits an int64

_UNIT_BITS = 8                  # confidences and scores: round(x * 255)
_ORIGIN_BITS = 18               # box corner: round((x + 4096) * 16)
_ORIGIN_OFFSET_PX = 4096.0
_STEPS_PER_PX = 16.0
_MAX_COORD_BITS = 17
_SIGMA_BITS = 14
_SIGMA_MIN = 2.0 ** -6
_SIGMA_MAX = 2.0 ** 11
_LOG_SIGMA_STEP = math.log(_SIGMA_MAX / _SIGMA_MIN) / (2 ** _SIGMA_BITS - 2)
_RHO_BITS = 11
_RHO_MAX_CODE = 2 ** _RHO_BITS - 1
_JOINT_FIELDS = 6               # du, dv, confidence, sigma_x, sigma_y, rho
_PERSON_FIELDS = 5              # x0, y0, width, height, score
_OFFSET_AND_EXTENT = np.array([_ORIGIN_OFFSET_PX, _ORIGIN_OFFSET_PX, 0.0, 0.0])


class WireError(ValueError):
    """A message that cannot be encoded or decoded; the text names the message and the field."""


class Persons2D(NamedTuple):
    """P persons with J joints in one image. conf 0 marks an absent joint (its other values are 0)."""

    boxes: np.ndarray      # (P, 4) x0, y0, x1, y1 px
    scores: np.ndarray     # (P,) in [0, 1]
    ids: np.ndarray        # (P,) local track id (Frame2D) or global person id (Feedback2D)
    joints: np.ndarray     # (P, J, 2) u, v px
    conf: np.ndarray       # (P, J) in [0, 1]
    cov: np.ndarray        # (P, J, 3) xx, xy, yy px^2

    @staticmethod
    def empty(num_joints: int = NUM_JOINTS) -> "Persons2D":
        return Persons2D(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64),
                         np.zeros((0, num_joints, 2)), np.zeros((0, num_joints)), np.zeros((0, num_joints, 3)))


class Frame2D(NamedTuple):
    """One sensor frame: what the sensor saw, when, with which models and how long each stage took."""

    sensor_id: str
    seq: int
    capture_ns: int
    send_ns: int
    width: int
    height: int
    config_version: int
    model_set_id: int
    stage_ms: Dict[str, float]
    feedback_age_ns: Optional[int]
    persons: Persons2D
    source_index: Optional[int] = None   # the frame's number in a recorded source (file, folder); None: a camera


class Feedback2D(NamedTuple):
    """The backend's predicted persons for one sensor, reprojected into its image."""

    sensor_id: str
    target_ns: int
    send_ns: int
    delay_ns: int
    persons: Persons2D


class Skeletons3D(NamedTuple):
    """Fused 3D persons at one time, with the sensors' capture times that went into them."""

    time_ns: int
    capture_ns: Dict[str, int]
    ids: np.ndarray        # (P,)
    joints: np.ndarray     # (P, J, 3) metres
    cov: np.ndarray        # (P, J, 6) xx, xy, xz, yy, yz, zz m^2
    conf: np.ndarray       # (P, J)


def _fail(message: str, field: str, problem: str) -> WireError:
    return WireError("%s.%s: %s" % (message, field, problem))


def _check_sensor_id(message: str, sensor_id: str) -> None:
    if not 0 < len(sensor_id) <= MAX_SENSOR_ID_CHARS or not sensor_id.isprintable():
        raise _fail(message, "sensor_id", "%r is not 1 to %d printable characters" % (sensor_id[:80], MAX_SENSOR_ID_CHARS))


def _array(message: str, field: str, value, shape: Tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise _fail(message, field, "shape %s, expected %s" % (array.shape, shape))
    return array


# The encoder runs per frame on the board's A53 and per frame set for every sensor in the backend: its arrays
# are small, so every numpy call's fixed cost counts. The 8-bit codes come from sorted bounds by one
# np.searchsorted (the value at which code k turns into k + 1: the quantiser's rounding), where clamping and
# rounding took four ufuncs; a value exactly on a bound may round the other way. (Wider codes are arithmetic:
# a search of thousands of bounds costs a cache miss per level.)
_UNIT_BOUNDS = (np.arange(255) + 0.5) / 255.0                                  # round(x * 255), x in [0, 1]


def _sigma_codes(variances: np.ndarray) -> np.ndarray:
    """The 14-bit log-sigma codes of variances >= 0 (0 for zero variance), from ln(variance) / 2 with the
    variance clamped to [2^-12, 2^22] (sigma to [2^-6, 2^11])."""
    logs = np.log(np.fmin(np.fmax(variances, _SIGMA_MIN ** 2), _SIGMA_MAX ** 2))
    codes = np.rint(logs * (0.5 / _LOG_SIGMA_STEP) + (1.0 - math.log(_SIGMA_MIN) / _LOG_SIGMA_STEP))
    return codes * (variances > 0)


def _stacked(message: str, field: str, values: list, counts: List[int], shape: Tuple[int, ...]) -> np.ndarray:
    """One field of several messages' persons as one float64 array (sum(counts),) + shape; a message whose
    array does not hold its count of rows of that shape is refused with the field named."""
    try:
        stacked = np.asarray(np.concatenate(values), dtype=np.float64)
        rows = [len(value) for value in values]
    except (TypeError, ValueError):
        stacked, rows = None, None
    if rows != counts or stacked.shape[1:] != shape:
        for value, count in zip(values, counts):
            _array(message, field, value, (count,) + shape)
        raise _fail(message, field, "arrays that do not stack")
    return stacked


def _check_finite(message: str, boxes, scores, joints, cov, present) -> None:
    """What the encoder's one-sum check found not finite (or a negative variance), named; only called then."""
    for field, values in (("boxes", boxes), ("scores", scores), ("joints", joints[present]), ("cov", cov[present])):
        if not np.isfinite(values).all():
            raise _fail(message, "persons." + field, "not finite")
    if (cov[present][:, ::2] < 0).any():
        raise _fail(message, "persons.cov", "negative variance")


def _persons_to_pbs(message: str, batch: Sequence[Persons2D], targets: Sequence["pb.Persons2D"]) -> None:
    """Encode several Persons2D into their messages with one pass of array operations over all their persons
    (the backend sends one Feedback2D per sensor per frame set), and one bit packing per coordinate layout."""
    counts = [len(persons.ids) for persons in batch]
    for count in counts:
        if count > MAX_PERSONS:
            raise _fail(message, "persons", "%d persons, at most %d" % (count, MAX_PERSONS))
    total = sum(counts)
    if total == 0:
        for target in targets:
            target.coord_bits, target.packed = 33, b""
        return
    ids = np.concatenate([np.asarray(persons.ids) for persons in batch])
    if ids.min() < 0 or ids.max() >= 2 ** 32:
        raise _fail(message, "persons.ids", "ids must be 0 <= id < 2^32")
    boxes, scores, joints, conf, cov = (
        _stacked(message, "persons." + field, [getattr(persons, field) for persons in batch], counts, shape)
        for field, shape in (("boxes", (4,)), ("scores", ()), ("joints", (NUM_JOINTS, 2)), ("conf", (NUM_JOINTS,)),
                             ("cov", (NUM_JOINTS, 3))))
    conf_codes = np.searchsorted(_UNIT_BOUNDS, np.fmax(conf, 0.0))       # NaN counts as 0 (absent)
    present = conf_codes > 0
    present_3 = present[..., None]
    masked_cov = np.where(present_3, cov, 0.0)
    # In code units (1/16 px from -4096 px); absent joints stand at their box's corner, which changes nothing.
    box_units = (boxes + _ORIGIN_OFFSET_PX) * _STEPS_PER_PX
    joint_units = np.where(present_3, (joints + _ORIGIN_OFFSET_PX) * _STEPS_PER_PX, box_units[:, None, :2])
    check = float(box_units.sum()) + float(scores.sum()) + float(joint_units.sum()) + float(masked_cov.sum())
    if not math.isfinite(check) or masked_cov[..., ::2].min() < 0:
        _check_finite(message, boxes, scores, joints, cov, present)
    # Grow each box to hold its present joints, so every offset is >= 0; floor the corner for the same reason.
    # (Reduced as (P, 2, J): numpy's reduction over the middle axis of (P, J, 2) is 5x slower than the copy.)
    by_axis = np.ascontiguousarray(joint_units.transpose(0, 2, 1))
    corner_codes = np.floor(np.minimum(box_units[:, :2], by_axis.min(axis=2)))
    if corner_codes.min() < 0 or corner_codes.max() >= 2 ** _ORIGIN_BITS:
        raise _fail(message, "persons.boxes", "corner outside [-4096, 12288) px")
    extent_codes = np.rint(np.maximum(box_units[:, 2:], by_axis.max(axis=2)) - corner_codes)   # >= every offset
    # Per joint du, dv, then (confidence, sigma_x) and (sigma_y, rho) as one field each: the same bits, and a
    # third fewer fields to pack (packing costs per field).
    joint_codes = np.empty((total, NUM_JOINTS, 4))
    offsets = joint_codes[..., :2]
    np.rint(np.subtract(joint_units, corner_codes[:, None, :], out=offsets), out=offsets)
    offsets *= present_3
    sigma_codes = _sigma_codes(masked_cov[..., ::2])
    np.multiply(conf_codes, 2.0 ** _SIGMA_BITS, out=joint_codes[..., 2])
    joint_codes[..., 2] += sigma_codes[..., 0]
    sigma_product = np.sqrt(masked_cov[..., 0] * masked_cov[..., 2])
    rho = np.divide(masked_cov[..., 1], sigma_product, out=np.zeros_like(sigma_product), where=sigma_product > 0)
    rho_codes = np.rint(np.clip((rho + 1.0) * (_RHO_MAX_CODE / 2.0), 0.0, _RHO_MAX_CODE))
    np.add(sigma_codes[..., 1] * 2.0 ** _RHO_BITS, rho_codes * present, out=joint_codes[..., 3])
    codes = np.concatenate([corner_codes, extent_codes, np.searchsorted(_UNIT_BOUNDS, scores)[:, None],
                            joint_codes.reshape(total, NUM_JOINTS * 4)], axis=1)

    # Every message's rows laid end to end, each message from a 32-bit word boundary, packed in one pass.
    nonempty = [start for start, count in zip(itertools.accumulate([0] + counts[:-1]), counts) if count]
    widest = iter(np.maximum.reduceat(extent_codes, nonempty, axis=0).tolist())
    ids = ids.astype(np.int64).tolist()
    row_ends, row_keys, spans = [], [], []    # per row: its bit offset, its layout; per message: bytes
    start = word = 0
    for target, count in zip(targets, counts):
        u_code, v_code = next(widest) if count else (0, 0)
        u_bits, v_bits = max(1, int(u_code).bit_length()), max(1, int(v_code).bit_length())
        if max(u_bits, v_bits) > _MAX_COORD_BITS:
            raise _fail(message, "persons.boxes", "a person wider or taller than 8192 px")
        target.ids.extend(ids[start:start + count])
        target.coord_bits = u_bits * 32 + v_bits
        key = u_bits * (_MAX_COORD_BITS + 1) + v_bits
        bits = count * _ROW_BITS[key]
        row_ends.extend(range(32 * word, 32 * word + bits, _ROW_BITS[key]))
        row_keys.extend([key] * count)
        spans.append((4 * word, 4 * word + (bits + 7) // 8))
        start += count
        word += (bits + 31) // 32
    ends = _PAIRED_ENDS[row_keys] + np.array(row_ends)[:, None]
    stream = bitpack.write_fields(codes, ends, word)
    for target, (begin, end) in zip(targets, spans):
        target.packed = stream[begin:end]


def _person_widths(u_bits, v_bits, paired: bool = False) -> list:
    """Bit widths of a packed person's fields; u_bits, v_bits may be ints or arrays (then so are those widths).
    `paired`: each joint's (confidence, sigma_x) and (sigma_y, rho) as one field apiece, as the encoder writes."""
    if paired:
        joint = [u_bits, v_bits, _UNIT_BITS + _SIGMA_BITS, _SIGMA_BITS + _RHO_BITS]
    else:
        joint = [u_bits, v_bits, _UNIT_BITS, _SIGMA_BITS, _SIGMA_BITS, _RHO_BITS]
    return [_ORIGIN_BITS, _ORIGIN_BITS, u_bits, v_bits, _UNIT_BITS] + joint * NUM_JOINTS


def _layout_table(paired: bool = False) -> np.ndarray:
    """(18 * 18, 2, fields) uint32: [u_bits * 18 + v_bits] -> each field's bit offset within a packed person,
    and its width; a decoder looks up every person's layout at once (u_bits or v_bits 0 are unused)."""
    u_bits, v_bits = np.meshgrid(np.arange(_MAX_COORD_BITS + 1), np.arange(_MAX_COORD_BITS + 1), indexing="ij")
    widths = np.stack(np.broadcast_arrays(*_person_widths(u_bits.ravel(), v_bits.ravel(), paired)), axis=-1)
    return np.stack([np.cumsum(widths, axis=-1) - widths, widths], axis=-2).astype(np.uint32)


_LAYOUTS = _layout_table()
_PAIRED_ENDS = _layout_table(paired=True).sum(axis=1, dtype=np.int64)   # where the encoder's fields end
_ROW_BITS = _PAIRED_ENDS[:, -1].tolist()                              # [u_bits * 18 + v_bits] -> bits per person
# Code -> value tables of the decoder: a gather, and each value the same whichever message it comes from.
_SIGMAS = np.concatenate([[0.0], np.exp(math.log(_SIGMA_MIN) + np.arange(2 ** _SIGMA_BITS - 1) * _LOG_SIGMA_STEP)])
_RHOS = np.arange(_RHO_MAX_CODE + 1) * (2.0 / _RHO_MAX_CODE) - 1.0


class _Layout(NamedTuple):
    count: int
    key: int         # u_bits * 18 + v_bits: the row of _LAYOUTS
    row_bits: int


def _persons_layout(message: str, source: "pb.Persons2D") -> _Layout:
    """Validate a Persons2D message's counts and sizes (not yet its bits): its layout."""
    count = len(source.ids)
    if count == 0:
        return _Layout(0, 0, 0)
    if count > MAX_PERSONS:
        raise _fail(message, "persons.ids", "%d persons, at most %d" % (count, MAX_PERSONS))
    u_bits, v_bits = divmod(source.coord_bits, 32)
    if not (1 <= u_bits <= _MAX_COORD_BITS and 1 <= v_bits <= _MAX_COORD_BITS):
        raise _fail(message, "persons.coord_bits", "%d, expected u_bits * 32 + v_bits with each in 1..%d"
                    % (source.coord_bits, _MAX_COORD_BITS))
    key = u_bits * (_MAX_COORD_BITS + 1) + v_bits
    row_bits = _ROW_BITS[key]
    expected = (count * row_bits + 7) // 8
    if len(source.packed) != expected:
        raise _fail(message, "persons.packed", "%d bytes, expected %d for %d persons" % (len(source.packed), expected, count))
    return _Layout(count, key, row_bits)


def _persons_from_pbs(sources: Sequence["pb.Persons2D"], layouts: Sequence[_Layout]) -> List[Persons2D]:
    """Decode validated Persons2D messages with one pass of array operations over all their persons: their
    bitstreams laid end to end, every field read at its own offset (messages may differ in layout)."""
    row_start, row_key, ids, streams = [], [], [], []
    offset = 0
    for source, (count, key, row_bits) in zip(sources, layouts):
        if count:   # a message without persons may carry stray bytes: they are not read
            row_start.extend(range(offset, offset + count * row_bits, row_bits))
            row_key.extend([key] * count)
            ids.extend(source.ids)
            packed = source.packed
            streams.append(packed)
            offset += 8 * len(packed)
    if not ids:
        return [Persons2D.empty() for _ in sources]
    if offset >= 2 ** 32:   # bit offsets are uint32: a batch of over 512 MB of persons goes in halves
        half = len(sources) // 2
        return _persons_from_pbs(sources[:half], layouts[:half]) + _persons_from_pbs(sources[half:], layouts[half:])
    count = len(ids)
    fields = _LAYOUTS[row_key]                                            # (persons, 2, fields)
    starts = fields[:, 0] + np.array(row_start, dtype=np.uint32)[:, None]
    codes = bitpack.read_fields(b"".join(streams), starts, fields[:, 1])
    boxes = codes[:, :4] / _STEPS_PER_PX - _OFFSET_AND_EXTENT    # x0, y0, width, height
    corner = boxes[:, :2]
    boxes[:, 2:] += corner
    joint_codes = codes[:, _PERSON_FIELDS:].reshape(count, NUM_JOINTS, _JOINT_FIELDS)
    present = joint_codes[..., 2] > 0
    joints = np.where(present[..., None], corner[:, None, :] + joint_codes[..., :2] / _STEPS_PER_PX, 0.0)
    sigmas = _SIGMAS[joint_codes[..., 3:5] * present[..., None]]
    sx, sy = sigmas[..., 0], sigmas[..., 1]
    cov = np.empty((count, NUM_JOINTS, 3))
    np.multiply(sx, sx, out=cov[..., 0])
    np.multiply(sx * sy, _RHOS[joint_codes[..., 5]], out=cov[..., 1])
    np.multiply(sy, sy, out=cov[..., 2])
    scores, conf, ids = codes[:, 4] / 255.0, joint_codes[..., 2] / 255.0, np.array(ids, dtype=np.int64)
    persons, start = [], 0
    for layout in layouts:
        end = start + layout.count
        persons.append(Persons2D(boxes[start:end], scores[start:end], ids[start:end], joints[start:end],
                                 conf[start:end], cov[start:end]))
        start = end
    return persons


def _parse(message_type, data: bytes):
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("%s: expected bytes, got %s" % (message_type.__name__, type(data).__name__))
    try:
        message = pb.parse(message_type, bytes(data))
    except (DecodeError, RuntimeError, ValueError) as error:
        raise WireError("%s: not a valid %s message (%s)" % (message_type.__name__, message_type.__name__, error))
    return message


def _check_time(message: str, field: str, value: int) -> None:
    if not 0 < value < 2 ** 63:
        raise _fail(message, field, "%d is not a positive int64 nanosecond time" % value)


def _ten_micros(nanoseconds: int) -> int:
    """Nanoseconds -> the wire's 10 us units, clamped to uint32."""
    return min(max(int(nanoseconds) // 10000, 0), 2 ** 32 - 1)


def encode_frame2d(frame: Frame2D) -> bytes:
    """Frame2D -> bytes. Raises WireError on values the wire cannot carry."""
    _check_sensor_id("Frame2D", frame.sensor_id)
    _check_time("Frame2D", "capture_ns", frame.capture_ns)
    unknown = set(frame.stage_ms) - set(STAGES)
    if unknown:
        raise _fail("Frame2D", "stage_ms", "unknown stages %s, known: %s" % (sorted(unknown), ", ".join(STAGES)))
    stages = [min(max(int(round(frame.stage_ms.get(name, 0.0) * 100)), 0), 2 ** 32 - 1) for name in STAGES]
    while stages and stages[-1] == 0:
        stages.pop()
    message = pb.Frame2D(
        sensor_id=frame.sensor_id, seq=frame.seq % 2 ** 32, capture_ns=frame.capture_ns,
        send_delay_10us=_ten_micros(frame.send_ns - frame.capture_ns), width=frame.width, height=frame.height,
        config_version=frame.config_version, model_set_id=frame.model_set_id % 2 ** 32, stage_10us=stages,
    )
    if frame.feedback_age_ns is not None:
        message.feedback_age_10us = _ten_micros(frame.feedback_age_ns)
    if frame.source_index is not None:
        index = frame.source_index
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < MAX_SOURCE_INDEX:
            raise _fail("Frame2D", "source_index", "%r is not a frame number 0 <= index < 2^63" % (index,))
        message.source_index = int(index)
    _persons_to_pbs("Frame2D", [frame.persons], [message.persons])
    return message.SerializeToString()


def _check_frame2d(message: "pb.Frame2D") -> None:
    _check_sensor_id("Frame2D", message.sensor_id)
    _check_time("Frame2D", "capture_ns", message.capture_ns)
    for field in ("width", "height"):
        if not 0 < getattr(message, field) <= MAX_IMAGE_SIDE:
            raise _fail("Frame2D", field, "%d px, expected 1..%d" % (getattr(message, field), MAX_IMAGE_SIDE))
    if len(message.stage_10us) > len(STAGES):
        raise _fail("Frame2D", "stage_10us", "%d stages, at most %d" % (len(message.stage_10us), len(STAGES)))
    if message.HasField("source_index") and message.source_index >= MAX_SOURCE_INDEX:
        raise _fail("Frame2D", "source_index", "%d is not a frame number below 2^63" % message.source_index)


def _frame2d(message: "pb.Frame2D", persons: Persons2D) -> Frame2D:
    stages = [value / 100.0 for value in message.stage_10us]
    stage_ms = dict(zip(STAGES, stages + _NO_STAGES[len(stages):]))
    age = message.feedback_age_10us * 10000 if message.HasField("feedback_age_10us") else None
    source_index = message.source_index if message.HasField("source_index") else None
    capture_ns = message.capture_ns
    return Frame2D(
        message.sensor_id, message.seq, capture_ns, capture_ns + message.send_delay_10us * 10000,
        message.width, message.height, message.config_version, message.model_set_id, stage_ms, age, persons,
        source_index,
    )


def _decode_many(message_type, check: Callable, build: Callable, datas: Sequence[bytes]) -> list:
    """Parse and check each message alone (a bad one becomes its WireError), then decode the persons of all
    good ones in one pass, and build each result from its message and persons."""
    results = []     # type: list
    good = []        # (index in results, message, layout)
    name = message_type.__name__
    for data in datas:
        try:
            message = _parse(message_type, data)
            check(message)
            good.append((len(results), message, _persons_layout(name, message.persons)))
            results.append(None)
        except WireError as error:
            results.append(error)
    persons = _persons_from_pbs([m.persons for _, m, _ in good], [layout for _, _, layout in good])
    for (index, message, _), decoded in zip(good, persons):
        results[index] = build(message, decoded)
    return results


def _one(results: list):
    if isinstance(results[0], WireError):
        raise results[0]
    return results[0]


def decode_frame2d(data: bytes) -> Frame2D:
    """bytes -> Frame2D, validated. Raises only WireError."""
    return _one(decode_frame2d_many([data]))


def decode_frame2d_many(datas: Sequence[bytes]) -> List[Union[Frame2D, WireError]]:
    """Several messages' bytes -> for each, its Frame2D or the WireError that decode_frame2d would raise (a bad
    message is dropped alone), with one pass of array operations over all the good ones' persons: what the
    backend's receiver decodes per poll (every sensor's frame), at about the cost of one decode_frame2d."""
    return _decode_many(pb.Frame2D, _check_frame2d, _frame2d, datas)


def encode_feedback2d(feedback: Feedback2D) -> bytes:
    """Feedback2D -> bytes."""
    return encode_feedback2d_many([feedback])[0]


def encode_feedback2d_many(feedbacks: Sequence[Feedback2D]) -> List[bytes]:
    """Several Feedback2D -> their bytes, as encode_feedback2d each, in one pass over all their persons
    (what the backend sends every frame set: one per sensor)."""
    messages = []
    for feedback in feedbacks:
        _check_sensor_id("Feedback2D", feedback.sensor_id)
        _check_time("Feedback2D", "target_ns", feedback.target_ns)
        _check_time("Feedback2D", "send_ns", feedback.send_ns)
        messages.append(pb.Feedback2D(sensor_id=feedback.sensor_id, target_ns=feedback.target_ns,
                                      send_ns=feedback.send_ns,
                                      delay_us=min(max(int(feedback.delay_ns) // 1000, 0), 2 ** 32 - 1)))
    if messages:
        _persons_to_pbs("Feedback2D", [f.persons for f in feedbacks], [m.persons for m in messages])
    return [m.SerializeToString() for m in messages]


def _check_feedback2d(message: "pb.Feedback2D") -> None:
    _check_sensor_id("Feedback2D", message.sensor_id)
    _check_time("Feedback2D", "target_ns", message.target_ns)
    _check_time("Feedback2D", "send_ns", message.send_ns)


def _feedback2d(message: "pb.Feedback2D", persons: Persons2D) -> Feedback2D:
    return Feedback2D(message.sensor_id, message.target_ns, message.send_ns, message.delay_us * 1000, persons)


def decode_feedback2d(data: bytes) -> Feedback2D:
    """bytes -> Feedback2D, validated. Raises only WireError."""
    return _one(_decode_many(pb.Feedback2D, _check_feedback2d, _feedback2d, [data]))


def encode_skeletons3d(skeletons: Skeletons3D) -> bytes:
    """Skeletons3D -> bytes (float32 arrays)."""
    _check_time("Skeletons3D", "time_ns", skeletons.time_ns)
    ids = np.asarray(skeletons.ids)
    count = len(ids)
    if count > MAX_PERSONS:
        raise _fail("Skeletons3D", "ids", "%d persons, at most %d" % (count, MAX_PERSONS))
    arrays = (("joints", _array("Skeletons3D", "joints", skeletons.joints, (count, NUM_JOINTS, 3))),
              ("cov", _array("Skeletons3D", "cov", skeletons.cov, (count, NUM_JOINTS, 6))),
              ("conf", _array("Skeletons3D", "conf", skeletons.conf, (count, NUM_JOINTS))))
    if not math.isfinite(sum(float(values.sum()) for _, values in arrays)):   # the field named only then
        for field, values in arrays:
            if not np.isfinite(values).all():
                raise _fail("Skeletons3D", field, "not finite (absent joints have conf 0 and zeros)")
    message = pb.Skeletons3D(time_ns=skeletons.time_ns, ids=ids.astype(np.int64).tolist(),
                             **{field: values.astype("<f4").tobytes() for field, values in arrays})
    for sensor_id, capture_ns in sorted(skeletons.capture_ns.items()):
        _check_sensor_id("Skeletons3D", sensor_id)
        message.capture.add(sensor_id=sensor_id, capture_ns=capture_ns)
    return message.SerializeToString()


def decode_skeletons3d(data: bytes) -> Skeletons3D:
    """bytes -> Skeletons3D, validated. Raises only WireError."""
    message = _parse(pb.Skeletons3D, data)
    _check_time("Skeletons3D", "time_ns", message.time_ns)
    count = len(message.ids)
    if count > MAX_PERSONS:
        raise _fail("Skeletons3D", "ids", "%d persons, at most %d" % (count, MAX_PERSONS))
    arrays = {}
    for field, shape in (("joints", (count, NUM_JOINTS, 3)), ("cov", (count, NUM_JOINTS, 6)), ("conf", (count, NUM_JOINTS))):
        raw = getattr(message, field)
        if len(raw) != 4 * int(np.prod(shape)):
            raise _fail("Skeletons3D", field, "%d bytes, expected %d for %d persons" % (len(raw), 4 * np.prod(shape), count))
        values = np.frombuffer(raw, dtype="<f4").astype(np.float64).reshape(shape)
        if not np.all(np.isfinite(values)):
            raise _fail("Skeletons3D", field, "not finite")
        arrays[field] = values
    capture = {}
    for entry in message.capture:
        _check_sensor_id("Skeletons3D", entry.sensor_id)
        capture[entry.sensor_id] = entry.capture_ns
    return Skeletons3D(message.time_ns, capture, np.array(message.ids, dtype=np.int64), arrays["joints"],
                       arrays["cov"], arrays["conf"])
