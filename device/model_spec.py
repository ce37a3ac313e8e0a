"""Model spec YAML: what a model's tensors mean, so one detector and one pose net class serve many models.

A spec says the model kind (`detector` or `pose`), its input (size, the real value range that pixels 0..255
map onto, colour order, how a frame is fitted), which outputs carry what, and the decoding. Detector specs
use one of two decoders: `postprocess` (SSD with the `TFLite_Detection_PostProcess` op, as Coral's SSD models)
or `anchors` (raw SSD box regressors and score logits, decoded with anchors generated as mediapipe's
SsdAnchorsCalculator does, as the BlazePose detector). Pose specs name the heatmap output, its activation and
a channel map onto COCO-17, and where heatmap cells sit on the input. `edgepose models fetch` writes the specs
of the mediapipe models; an example:

    kind: pose
    input: {height: 256, width: 256, range: [0.0, 1.0], colour: rgb}
    heatmap: {output: Identity_3, activation: sigmoid, layout: blazepose33, stride: 4, offset_px: -0.5}
    regression: {output: Identity, values_per_joint: 5, offset_px: -0.5}

Heatmap cell k (per axis) sits at input px `stride * k + offset_px`, in OpenCV's convention (input pixel i
covers [i - 0.5, i + 0.5]). The convention belongs to the model: without the keys, stride is the input size
over the heatmap size and offset_px (stride - 1) / 2 (cell k at the centre of input px stride k .. stride k +
stride - 1); BlazePose's heatmaps put cell k at the left edge of input px 4k, so 4k - 0.5, which
`edgepose models check` measures against the model's own regression output. `regression`, where a model has
one, names its joint coordinates output (values_per_joint values per heatmap channel, x and y first, in input
px + offset_px); only that check reads it.

`load_model_spec(path)` reads it with yaml.safe_load and validates every key; errors are `SpecError` naming
the file, the key, the value and the fix. Unknown keys are errors too (they are usually typos).
"""
from typing import Any, Dict, NamedTuple, Optional, Tuple, Union

import yaml
from edgepose.proto import yaml_text
from edgepose.proto.joints import NUM_JOINTS, TO_COCO17

_REQUIRED = object()


class SpecError(ValueError):
    """A model spec that cannot be used; the message names the file, the key and the fix."""


class InputSpec(NamedTuple):
    height: int
    width: int
    value_range: Tuple[float, float]  # real input values that pixel 0 and pixel 255 map to
    colour: str  # rgb | bgr: channel order the model expects (frames are BGR)
    resize: str  # letterbox (keep aspect, centred zero padding) | stretch


class AnchorSpec(NamedTuple):
    """mediapipe SsdAnchorsCalculatorOptions (strides variant), all sizes normalised to the input."""

    num_layers: int
    strides: Tuple[int, ...]
    aspect_ratios: Tuple[float, ...]
    min_scale: float
    max_scale: float
    offset_x: float
    offset_y: float
    fixed_anchor_size: bool
    interpolated_scale_aspect_ratio: float
    reduce_boxes_in_lowest_layer: bool


class BoxDecoding(NamedTuple):
    """mediapipe TensorsToDetectionsCalculatorOptions for one-class raw SSD outputs."""

    num_boxes: int
    num_coords: int
    box_coord_offset: int
    keypoint_coord_offset: int
    num_keypoints: int
    values_per_keypoint: int
    x_scale: float
    y_scale: float
    w_scale: float
    h_scale: float
    reverse_output_order: bool  # true: x, y, w, h; false: y, x, h, w
    apply_exponential_on_box_size: bool
    sigmoid_score: bool
    score_clipping_thresh: float


class PersonBox(NamedTuple):
    """Where the person box comes from: the decoded `box`, or two `keypoints` (centre and a scale point)."""

    source: str
    centre_keypoint: int
    scale_keypoint: int


class DetectorSpec(NamedTuple):
    name: str
    input: InputSpec
    decoder: str  # anchors | postprocess
    outputs: Dict[str, Union[str, int]]
    person_class: int  # postprocess: class id of person (0 in Coral's COCO label map)
    anchors: Optional[AnchorSpec]
    decoding: Optional[BoxDecoding]
    person_box: PersonBox


class RegressionSpec(NamedTuple):
    """A pose model's joint coordinate output: per heatmap channel `values_per_joint` values, x and y first."""

    output: Union[str, int]
    values_per_joint: int
    offset_px: float  # input px (OpenCV centres) = value + offset_px


class PoseSpec(NamedTuple):
    name: str
    input: InputSpec
    heatmap_output: Union[str, int]
    activation: str  # sigmoid (outputs are logits) | none (outputs are already in [0, 1])
    channels: Tuple[int, ...]  # source channel of each COCO-17 joint, -1 where the model has none
    heatmap_stride: Optional[float] = None  # input px per heatmap cell; None: input size / heatmap size
    heatmap_offset_px: Optional[float] = None  # input px of cell 0's centre; None: (stride - 1) / 2
    regression: Optional[RegressionSpec] = None


ModelSpec = Union[DetectorSpec, PoseSpec]
_OUTPUTS = {"anchors": ("boxes", "scores"), "postprocess": ("boxes", "classes", "scores", "count")}


class _Reader:
    """Typed, path-aware access to one mapping of the spec, recording which keys were read."""

    def __init__(self, data: Any, where: str, source: str):
        if not isinstance(data, dict):
            raise SpecError("model spec %s: %s must be a mapping, got %r" % (source, where or "the file", data))
        self.data, self.where, self.source, self.seen = data, where, source, set()

    def fail(self, key: str, value: Any, expected: str) -> SpecError:
        name = (self.where + "." + key) if self.where else key
        return SpecError(
            "model spec %s: %s must be %s, got %r; fix the spec or re-write it with `edgepose models fetch`"
            % (self.source, name, expected, value)
        )

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self.fail(key, None, "given (it is required)")
            return default
        return self.data[key]

    def integer(self, key: str, default: Any = _REQUIRED, minimum: int = 0) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.fail(key, value, "an integer >= %d" % minimum)
        return value

    def number(self, key: str, default: Any = _REQUIRED, positive: bool = False) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (positive and value <= 0):
            raise self.fail(key, value, "a positive number" if positive else "a number")
        return float(value)

    def flag(self, key: str, default: Any = _REQUIRED) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, value, "true or false")
        return value

    def choice(self, key: str, options: Tuple[str, ...], default: Any = _REQUIRED) -> str:
        value = self.raw(key, default)
        if value not in options:
            raise self.fail(key, value, "one of " + ", ".join(options))
        return value

    def numbers(self, key: str, length: Optional[int] = None, integer: bool = False, default: Any = _REQUIRED):
        value = self.raw(key, default)
        kinds = (int,) if integer else (int, float)
        ok = isinstance(value, (list, tuple)) and len(value) > 0 and all(
            isinstance(v, kinds) and not isinstance(v, bool) for v in value
        )
        if not ok or (length is not None and len(value) != length):
            what = "integers" if integer else "numbers"
            raise self.fail(key, value, "a list of %s %s" % (length, what) if length else "a list of " + what)
        return tuple(int(v) if integer else float(v) for v in value)

    def section(self, key: str, default: Any = _REQUIRED) -> "_Reader":
        return _Reader(self.raw(key, default), (self.where + "." + key) if self.where else key, self.source)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen, key=str)
        if unknown:
            raise self.fail(str(unknown[0]), self.data[unknown[0]], "absent (unknown key; known: %s)"
                            % ", ".join(sorted(self.seen)))


def _input(r: _Reader) -> InputSpec:
    value_range = r.numbers("range", length=2)
    if value_range[0] >= value_range[1]:
        raise r.fail("range", list(value_range), "[low, high] with low < high")
    spec = InputSpec(
        r.integer("height", minimum=1), r.integer("width", minimum=1), value_range,
        r.choice("colour", ("rgb", "bgr"), "rgb"), r.choice("resize", ("letterbox", "stretch"), "letterbox"),
    )
    r.done()
    return spec


def _anchors(r: _Reader) -> AnchorSpec:
    num_layers = r.integer("num_layers", minimum=1)
    strides = r.numbers("strides", length=num_layers, integer=True)
    if min(strides) < 1:
        raise r.fail("strides", list(strides), "positive integers")
    spec = AnchorSpec(
        num_layers, strides, r.numbers("aspect_ratios"), r.number("min_scale", positive=True),
        r.number("max_scale", positive=True), r.number("offset_x", 0.5), r.number("offset_y", 0.5),
        r.flag("fixed_anchor_size", False), r.number("interpolated_scale_aspect_ratio", 1.0),
        r.flag("reduce_boxes_in_lowest_layer", False),
    )
    r.done()
    return spec


def _decoding(r: _Reader) -> BoxDecoding:
    spec = BoxDecoding(
        r.integer("num_boxes", minimum=1), r.integer("num_coords", minimum=4), r.integer("box_coord_offset", 0),
        r.integer("keypoint_coord_offset", 4), r.integer("num_keypoints", 0), r.integer("values_per_keypoint", 2, 2),
        r.number("x_scale", positive=True), r.number("y_scale", positive=True), r.number("w_scale", positive=True),
        r.number("h_scale", positive=True), r.flag("reverse_output_order", True),
        r.flag("apply_exponential_on_box_size", False), r.flag("sigmoid_score", True),
        r.number("score_clipping_thresh", 100.0, positive=True),
    )
    last = max(spec.box_coord_offset + 4, spec.keypoint_coord_offset + spec.num_keypoints * spec.values_per_keypoint)
    if last > spec.num_coords:
        raise r.fail("num_coords", spec.num_coords, ">= %d (the box and keypoint coordinates it lists)" % last)
    r.done()
    return spec


def _person_box(r: _Reader, num_keypoints: int) -> PersonBox:
    spec = PersonBox(r.choice("source", ("box", "keypoints"), "box"), r.integer("centre_keypoint", 0),
                     r.integer("scale_keypoint", 1))
    if spec.source == "keypoints" and max(spec.centre_keypoint, spec.scale_keypoint) >= num_keypoints:
        raise r.fail("scale_keypoint", spec.scale_keypoint, "< num_keypoints (%d) of the decoding" % num_keypoints)
    r.done()
    return spec


def _outputs(r: _Reader, names: Tuple[str, ...]) -> Dict[str, Union[str, int]]:
    outputs = {}
    for name in names:
        value = r.raw(name)
        if isinstance(value, bool) or not isinstance(value, (str, int)):
            raise r.fail(name, value, "a tensor name or an output position")
        outputs[name] = value
    r.done()
    return outputs


def _detector(r: _Reader, name: str, spec_input: InputSpec) -> DetectorSpec:
    decoder = r.choice("decoder", tuple(sorted(_OUTPUTS)))
    outputs = _outputs(r.section("outputs"), _OUTPUTS[decoder])
    anchors = decoding = None
    person_class = 0
    num_keypoints = 0
    if decoder == "anchors":
        anchors = _anchors(r.section("anchors"))
        decoding = _decoding(r.section("decoding"))
        num_keypoints = decoding.num_keypoints
    else:
        person_class = r.integer("person_class", 0)
    person_box = _person_box(r.section("person_box", {}), num_keypoints)
    if decoder == "postprocess" and person_box.source != "box":
        raise r.fail("person_box.source", person_box.source, "box for the postprocess decoder (it has no keypoints)")
    return DetectorSpec(name, spec_input, decoder, outputs, person_class, anchors, decoding, person_box)


def _pose(r: _Reader, name: str, spec_input: InputSpec) -> PoseSpec:
    h = r.section("heatmap")
    output = h.raw("output")
    if isinstance(output, bool) or not isinstance(output, (str, int)):
        raise h.fail("output", output, "a tensor name or an output position")
    activation = h.choice("activation", ("sigmoid", "none"), "none")
    if ("layout" in h.data) == ("channels" in h.data):
        raise h.fail("layout", h.data.get("layout"), "given, or else `channels`, but not both")
    if "layout" in h.data:
        channels = TO_COCO17[h.choice("layout", tuple(sorted(TO_COCO17)))]
    else:
        channels = h.numbers("channels", length=NUM_JOINTS, integer=True)
        if min(channels) < -1:
            raise h.fail("channels", list(channels), "channel indices >= 0, or -1 for a joint the model lacks")
    stride = h.number("stride", None, positive=True) if "stride" in h.data else None
    offset = h.number("offset_px", None) if "offset_px" in h.data else None
    h.done()
    regression = _regression(r.section("regression")) if "regression" in r.data else None
    return PoseSpec(name, spec_input, output, activation, tuple(channels), stride, offset, regression)


def _regression(r: _Reader) -> RegressionSpec:
    output = r.raw("output")
    if isinstance(output, bool) or not isinstance(output, (str, int)):
        raise r.fail("output", output, "a tensor name or an output position")
    spec = RegressionSpec(output, r.integer("values_per_joint", 2, minimum=2), r.number("offset_px", 0.0))
    r.done()
    return spec


def parse_model_spec(data: Any, source: str = "<spec>") -> ModelSpec:
    """Validate a spec mapping (as yaml.safe_load gives it); `source` names it in errors."""
    r = _Reader(data, "", source)
    kind = r.choice("kind", ("detector", "pose"))
    name = r.raw("name", source)
    spec_input = _input(r.section("input"))
    spec = _detector(r, str(name), spec_input) if kind == "detector" else _pose(r, str(name), spec_input)
    r.done()
    return spec


def load_model_spec(path: str) -> ModelSpec:
    """Read and validate a model spec YAML file."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        raise SpecError("model spec %s cannot be read (%s): run `edgepose models fetch` or fix models.*.spec"
                        % (path, exc)) from exc
    except yaml.YAMLError as exc:
        raise SpecError("model spec %s is not valid YAML%s; fix or re-write it with `edgepose models fetch`"
                        % (path, yaml_text.error_text(exc))) from exc
    return parse_model_spec(data, path)
