"""`edgepose models fetch`: real trained models (mediapipe's BlazePose detector and landmark model) + specs;
`edgepose models check`: the pose spec's heatmap convention against the model's own output on real frames;
`edgepose models quantize`: int8 copies for the Edge TPU and their 2D error; `edgepose models ops`: which ops
the Edge TPU runs; `edgepose bench models`: their speed on this machine's runtime."""
import argparse
import json
import os

from .core_commands import bench_subparsers, positive
from .errors import CliError


def register(subparsers) -> None:
    models = subparsers.add_parser("models", help="trained models for the sensor")
    commands = models.add_subparsers(dest="models_command", metavar="COMMAND")
    commands.required = True
    fetch = commands.add_parser(
        "fetch", help="download the mediapipe wheel with pip, extract its two pose models, write their specs",
        description="Fetch pose_detection.tflite and pose_landmark_full.tflite from the mediapipe wheel on the "
                    "package index (pip download --no-deps), check their sha256 and write a model spec for "
                    "each. Files already there with the right hash are kept.")
    fetch.add_argument("--models", "--dir", dest="dir", metavar="DIR",
                       help="where to put them (default: $EDGEPOSE_MODELS, else models/ at the repository root)")
    fetch.add_argument("--json", action="store_true", help="print what is there as JSON")
    fetch.set_defaults(func=fetch_command)
    check = commands.add_parser(
        "check", help="measure the pose spec's heatmap -> input px map against the model's regression output",
        description="Run the fetched detector and pose net on real frames and report the median offset between "
                    "the heatmap decoding (through the spec's heatmap.stride and offset_px) and the model's own "
                    "regression output, and the mirror-image test; fails when they disagree by more than "
                    "--tolerance-cells.")
    check.add_argument("--models", "--dir", dest="dir", metavar="DIR", help="models folder (default: as `models fetch`)")
    check.add_argument("--media", nargs="+", default=None,
                       help="images or videos (default: .cache/media/astronaut.png, vtest.avi and the "
                            ".cache/pose2sim videos that are there)")
    check.add_argument("--tolerance-cells", type=positive(float, "--tolerance-cells"), default=0.25,
                       help="largest median offset accepted")
    check.add_argument("--json", action="store_true", help="print the figures as JSON")
    check.set_defaults(func=check_command)

    quantize = commands.add_parser(
        "quantize", help="write full-integer (int8) copies of both models, calibrated on real crops, and their "
                         "2D error against the float models",
        description="Quantise pose_detection.tflite and pose_landmark_full.tflite to int8 (weights and "
                    "activations) with ai-edge-quantizer (pip install -e '.[quantize]'), calibrated on real "
                    "frames as the sensor feeds each net; writes *_int8.tflite and *_int8.spec.yaml beside them "
                    "(nothing else is changed), then measures the int8 pose net's 2D error against the float one "
                    "and against the Pose2Sim demo's OpenPose reference. Next step: tools/compile-edgetpu.sh.")
    quantize.add_argument("--models", "--dir", dest="dir", metavar="DIR", help="models folder (default: as `models fetch`)")
    quantize.add_argument("--frames", type=int, default=24,
                          help="calibration frames per media file, every 10th (default 24: vtest.avi frames 500-730 and all 10 "
                               "Pose2Sim frames 5, 15, ..., 95 per camera; media as `models check`)")
    quantize.add_argument("--algorithm", default="min_max", choices=("min_max", "mse", "octav"),
                          help="how weight ranges are chosen (ai-edge-quantizer; default min_max)")
    quantize.add_argument("--no-equalize", dest="equalize", action="store_false",
                          help="skip the activation equalisation before calibrating (the unequalised baseline)")
    quantize.add_argument("--json", action="store_true", help="print the figures as JSON")
    quantize.set_defaults(func=quantize_command)
    ops = commands.add_parser(
        "ops", help="which ops of a model the Edge TPU runs and which fall back to the CPU",
        description="List each operator type of a TFLite model with its count, whether the Edge TPU supports it "
                    "(Coral's documented list, edgepose/device/edgetpu_ops.py) and whether its tensors are 8-bit, "
                    "and the first op at which edgetpu_compiler stops mapping (all later ops run on the CPU).")
    ops.add_argument("model", help="a .tflite file")
    ops.add_argument("--json", action="store_true", help="print the report as JSON")
    ops.set_defaults(func=ops_command)

    models_bench = bench_subparsers(subparsers).add_parser(
        "models", help="detector and pose net speed of the fetched models on a real video (CPU fallback fps)")
    models_bench.add_argument("--models", "--dir", dest="dir", metavar="DIR", help="models folder (default: as `models fetch`)")
    models_bench.add_argument("--video", default=os.path.join(".cache", "media", "vtest.avi"),
                              help="video to run on (default .cache/media/vtest.avi, from tools/fetch-test-media.sh)")
    models_bench.add_argument("--frames", type=int, default=90, help="frames to process (default 90)")
    models_bench.add_argument("--runtime", default="cpu", help="runtime device (default cpu)")
    models_bench.add_argument("--json", action="store_true", help="print the figures as JSON")
    models_bench.set_defaults(func=bench_models_command)


def fetch_command(args: argparse.Namespace) -> int:
    import logging

    from edgepose.device.models_fetch import FetchError, default_models_dir, fetch_models

    log = logging.getLogger("edgepose.models")
    try:
        fetched = fetch_models(args.dir or default_models_dir(), log=log.info)
    except (FetchError, OSError) as exc:
        raise CliError(str(exc)) from exc
    if args.json:
        print(json.dumps({m.role: m._asdict() for m in fetched}, sort_keys=True))
        return 0
    print("# models (paste under `models:` in the sensor config)")
    for m in fetched:
        state = "downloaded" if m.downloaded else "cached"
        print("%s: {spec: %s, cpu: %s, edgetpu: null}  # %s, sha256 %s" % (m.role, m.spec, m.path, state, m.sha256))
    print("# edgetpu: null runs both nets on the CPU; for the Edge TPU: `edgepose models quantize`, then "
          "tools/compile-edgetpu.sh (images/DEPLOY.md section 9)")
    return 0


def bench_models_command(args: argparse.Namespace) -> int:
    from edgepose.device.model_spec import SpecError
    from edgepose.device.models_bench import bench_models
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.runtime import ModelError

    if args.frames < 1:
        raise CliError("--frames %d: give a positive number of frames" % args.frames)
    try:
        figures = bench_models(args.dir or default_models_dir(), args.video, frames=args.frames, device=args.runtime)
    except (ModelError, SpecError) as exc:
        raise CliError(str(exc)) from exc
    if args.json:
        print(json.dumps(figures, sort_keys=True))
    else:
        for key in sorted(figures):
            print("%s: %s" % (key, figures[key]))
    return 0


def _default_media():
    import glob

    found = [os.path.join(".cache", "media", name) for name in ("astronaut.png", "vtest.avi")]
    found += sorted(glob.glob(os.path.join(".cache", "pose2sim", "videos", "*.mp4")))
    return [path for path in found if os.path.isfile(path)]


def check_command(args: argparse.Namespace) -> int:
    import itertools

    from edgepose.device.detector import Detector
    from edgepose.device.model_check import check_convention, video_frames
    from edgepose.device.model_spec import SpecError, load_model_spec
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.posenet import PoseNet
    from edgepose.device.runtime import ModelError, ModelFiles, open_model

    directory = args.dir or default_models_dir()
    media = args.media or _default_media()
    if not media:
        raise CliError("no media to check on: run tools/fetch-test-media.sh or give --media FILE ...")
    try:
        detector = Detector(open_model(ModelFiles(os.path.join(directory, "pose_detection.tflite")), "cpu"),
                            load_model_spec(os.path.join(directory, "pose_detection.spec.yaml")))
        posenet = PoseNet(open_model(ModelFiles(os.path.join(directory, "pose_landmark_full.tflite")), "cpu"),
                          load_model_spec(os.path.join(directory, "pose_landmark_full.spec.yaml")))
        # vtest.avi's pedestrians come close to the camera from frame 500 on.
        frames = itertools.chain.from_iterable(
            video_frames(path, every=10, limit=16, start=500 if path.endswith("vtest.avi") else 0) for path in media)
        result = check_convention(detector, posenet, frames)
    except (ModelError, SpecError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    figures = dict(result._asdict(), suggested_offset_px=result.suggested_offset_px, media=media)
    agree = max(abs(v) for v in result.median_cells) <= args.tolerance_cells
    if args.json:
        print(json.dumps(dict(figures, agree=agree), sort_keys=True))
    else:
        print("heatmap - regression, median over %d joints of %d frames: x %+.2f y %+.2f input px (%+.3f %+.3f cells;"
              " median |residual| %.2f cells)" % (result.joints, result.frames, result.median_px[0],
                                                  result.median_px[1], result.median_cells[0],
                                                  result.median_cells[1], result.median_abs_cells))
        print("mirror test: x offset error %s input px" % (
            "n/a" if result.flip_error_px is None else "%+.2f" % result.flip_error_px))
        print("spec: stride %s offset_px %s; offset_px that zeroes the median: x %+.2f y %+.2f -> %s"
              % (result.stride, result.offset_px, result.suggested_offset_px[0], result.suggested_offset_px[1],
                 "agree" if agree else "DISAGREE (fix heatmap.offset_px in the spec)"))
    return 0 if agree else 1


def quantize_command(args: argparse.Namespace) -> int:
    import logging
    import time

    from edgepose.device.model_spec import SpecError
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.quantize import QuantizeError, calibration_frames, quantize_models
    from edgepose.device.runtime import ModelError

    if args.frames < 1:
        raise CliError("--frames %d: give a positive number of calibration frames per media file" % args.frames)
    directory = args.dir or default_models_dir()
    media = _default_media()
    if not media:
        raise CliError("no calibration media: run tools/fetch-test-media.sh (and tools/fetch-pose2sim-demo.sh)")
    start = time.time()
    try:
        made = quantize_models(directory, lambda: calibration_frames(media, args.frames), args.algorithm,
                               log=logging.getLogger("edgepose.models").info, equalize=args.equalize)
        error, pipeline, boxes = _int8_error(directory)
    except (QuantizeError, ModelError, SpecError, ValueError, OSError) as exc:
        raise CliError(str(exc)) from exc
    figures = {"models": {m.role: m._asdict() for m in made}, "media": media, "seconds": round(time.time() - start, 1),
               "int8_error": dict(error._asdict(), reference_increase=error.reference_increase),
               "int8_pipeline_error": pipeline._asdict(),
               "detector_agreement": dict(boxes._asdict(), recall=boxes.recall, precision=boxes.precision)}
    if args.json:
        print(json.dumps(figures, sort_keys=True))
        return 0
    for m in made:
        print("%s: %s (%d calibration inputs, %d conv pairs equalised, %.1f s)"
              % (m.role, m.path, m.calibration_inputs, m.equalized_pairs, m.seconds))
    _print_int8_error(error, pipeline, boxes)
    print("next: tools/compile-edgetpu.sh %s (needs edgetpu_compiler)" % directory)
    return 0


def _int8_error(directory: str):
    """The int8 models' 2D error against the float ones on the even Pose2Sim demo frames (calibration takes
    odd ones) with their reference, the same with the crops from the int8 detector, and the int8 detector's
    boxes against the float one's on those frames and vtest.avi's frames between the calibration ones (505,
    515, ...)."""
    import itertools

    from edgepose.device.detector import Detector
    from edgepose.device.model_check import video_frames
    from edgepose.device.model_spec import load_model_spec
    from edgepose.device.posenet import PoseNet
    from edgepose.device.quantize_error import measure_detector_agreement, measure_int8_error, pose2sim_frames
    from edgepose.device.runtime import ModelFiles, open_model

    def load(kind, stem: str):
        return kind(open_model(ModelFiles(os.path.join(directory, stem + ".tflite")), "cpu"),
                    load_model_spec(os.path.join(directory, stem + ".spec.yaml")))

    root = os.path.join(".cache", "pose2sim")
    if not os.path.isdir(os.path.join(root, "videos")):
        raise ValueError("the int8 error is measured on the Pose2Sim demo: run tools/fetch-pose2sim-demo.sh")
    detector, int8_detector = load(Detector, "pose_detection"), load(Detector, "pose_detection_int8")
    float_pose, int8_pose = load(PoseNet, "pose_landmark_full"), load(PoseNet, "pose_landmark_full_int8")
    pose = measure_int8_error(detector, float_pose, int8_pose, pose2sim_frames(root, every=2, limit=50))
    # The Edge TPU pipeline: both nets int8, the crops from the int8 detector's boxes.
    pipeline = measure_int8_error(int8_detector, float_pose, int8_pose, pose2sim_frames(root, every=2, limit=50))
    vtest = os.path.join(".cache", "media", "vtest.avi")
    frames = itertools.chain((frame for frame, _ in pose2sim_frames(root, every=2, limit=50)),
                             video_frames(vtest, every=10, limit=30, start=505) if os.path.isfile(vtest) else ())
    return pose, pipeline, measure_detector_agreement(detector, int8_detector, frames)


def _print_int8_error(error, pipeline, boxes) -> None:
    print("pose net int8 vs float, %d joints of %d frames: median %.1f mean %.1f image px"
          % ((error.joints, error.frames) + tuple(error.int8_vs_float_px)))
    if error.float_vs_reference_px is not None:
        increase = error.reference_increase
        print("against the OpenPose reference (%d joints): float median %.1f mean %.1f px; int8 median %.1f mean "
              "%.1f px; increase median %+.1f %% mean %+.1f %%"
              % ((error.reference_joints,) + tuple(error.float_vs_reference_px) + tuple(error.int8_vs_reference_px)
                 + (100 * increase[0], 100 * increase[1])))
    if pipeline.int8_vs_reference_px is not None and error.float_vs_reference_px is not None:
        print("both nets int8, crops from the int8 detector (%d joints): int8 pose net median %.1f mean %.1f px against "
              "the OpenPose reference (float pose net on those crops %.1f / %.1f); against both float: %+.1f %% / %+.1f %%"
              % ((pipeline.reference_joints,) + tuple(pipeline.int8_vs_reference_px) + tuple(pipeline.float_vs_reference_px)
                 + tuple(100 * (p / f - 1) for p, f in zip(pipeline.int8_vs_reference_px, error.float_vs_reference_px))))
    print("detector int8 vs float on %d frames: %d float boxes, %d int8 boxes, %d matched (IoU >= %.2f): recall %s, "
          "precision %s, IoU of the matched %s"
          % (boxes.frames, boxes.float_boxes, boxes.int8_boxes, boxes.matched, boxes.min_iou, _share(boxes.recall),
             _share(boxes.precision), "median %.3f min %.3f" % boxes.iou if boxes.iou else "n/a"))


def _share(value) -> str:
    return "n/a" if value is None else "%.1f %%" % (100 * value)


def ops_command(args: argparse.Namespace) -> int:
    from edgepose.device.edgetpu_ops import SOURCE, op_report

    try:
        report = op_report(args.model)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from exc
    if args.json:
        print(json.dumps(dict(report._asdict(), ops=[dict(o._asdict(), edgetpu=o.edgetpu) for o in report.ops],
                              mapped_prefix=report.mapped_prefix, source=SOURCE), sort_keys=True))
        return 0
    print("%s: %d ops%s (supported ops from %s)" % (report.path, report.total,
                                                   ", compiled for the Edge TPU" if report.compiled else "", SOURCE))
    print("%-26s %5s  %-8s %s" % ("op", "count", "edgetpu", "note"))
    for o in report.ops:
        state = "yes" if o.edgetpu else ("float" if o.supported else "no")
        note = o.limitation if o.quantised == o.count or not o.supported else \
            "%d of %d not 8-bit: quantise first (edgepose models quantize)" % (o.count - o.quantised, o.count)
        print("%-26s %5d  %-8s %s" % (o.op, o.count, state, note))
    if report.first_cpu_op is None:
        print("edgetpu_compiler can map all %d ops (shape limits are checked only by the compiler)" % report.total)
    else:
        print("edgetpu_compiler stops at op %d (%s): ops %d..%d run on the CPU" % (
            report.first_cpu_op, report.first_cpu_op_name, report.first_cpu_op, report.total - 1))
    return 0
