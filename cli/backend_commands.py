"""`edgepose backend run`, `edgepose replay` and `edgepose bench backend`."""
import json
import os
import sys

from .core_commands import bench_subparsers
from .errors import CliError

LAYOUTS = ("body25", "body25b", "coco17", "coco18")
READERS = ("process", "thread", "inline")   # edgepose.backend.read_ahead.KINDS, without numpy here


def register(subparsers) -> None:
    backend = subparsers.add_parser("backend", help="the fusion service")
    backend_sub = backend.add_subparsers(dest="backend_command", metavar="ACTION")
    backend_sub.required = True
    run = backend_sub.add_parser("run", help="receive Frame2D, fuse, publish Feedback2D and Skeletons3D")
    run.add_argument("--config", required=True, help="backend YAML config (see `edgepose config check`)")
    run.add_argument("--json", action="store_true", help="print the final counts as JSON when stopped")
    run.set_defaults(func=backend_run)

    replay = subparsers.add_parser("replay", help="the backend over recorded 2D detections, to JSON lines")
    replay.add_argument("--calibration", help="calibration file (TOML, JSON/YAML, Shelf/Campus); with --mcap the "
                        "recorded one by default")
    source = replay.add_mutually_exclusive_group(required=True)
    source.add_argument("--mcap", metavar="FILE", help="a session recorded by the backend (`output.mcap`): the "
                        "recorded frame sets, stepped again with the recorded config and calibration (or yours)")
    source.add_argument("--openpose", metavar="DIR", help="folder with one sub-folder of numbered *.json per camera "
                        "(NAME_000000000123_keypoints.json or cam01.0123.json), or a recording folder with pose/")
    source.add_argument("--voxelpose-pickle", metavar="FILE", help="Shelf/Campus detections pickle (VoxelPose)")
    source.add_argument("--videos", metavar="DIR", help="one video per camera (cam01.mp4 -> cam_01): the real "
                        "sensor pipelines with the real models on the CPU, frame by frame in media time")
    replay.add_argument("--layout", choices=LAYOUTS, help="OpenPose joint layout (with --openpose)")
    replay.add_argument("--fps", type=float, help="frame rate of the recording (detections; videos and MCAP "
                        "recordings have their own)")
    replay.add_argument("--out", required=True, help="output JSON lines file")
    replay.add_argument("--config", help="backend YAML for the thresholds (default: the built-in defaults)")
    replay.add_argument("--min-hits", type=int, help="frames a person must be seen before it is written "
                        "(default: the config's tracking.min_hits, 3; 1 writes persons from their first frame)")
    replay.add_argument("--no-feedback", action="store_true", help="ablation: do not fuse feedback")
    replay.add_argument("--no-skeleton-model", action="store_true", help="ablation: raw triangulation")
    replay.add_argument("--reader", choices=READERS, default="process", help="who reads the recording (--openpose, "
                        "--voxelpose-pickle, --mcap): a process ahead of the fusion step (default), a thread, or "
                        "inline (between steps)")
    add_video_options(replay)
    replay.set_defaults(func=replay_command)

    evaluate = subparsers.add_parser(
        "eval-video", help="3D reprojection error of replay --videos against a 2D reference, feedback on and off",
        description="Replays the videos with feedback and without (as `edgepose replay --videos`) and reports the "
                    "reprojection error in px of the 3D output in every view against an independent 2D reference "
                    "(OpenPose JSON, one folder per camera), mean and median per joint class, beside the "
                    "sensors' own 2D error against the same reference.")
    add_recording_arguments(evaluate)
    evaluate.add_argument("--reference", required=True, metavar="DIR",
                          help="OpenPose JSON, one sub-folder per camera (cam01_json/cam01.0000.json, ...)")
    evaluate.add_argument("--layout", choices=LAYOUTS, default="body25b", help="the reference's layout (body25b)")
    evaluate.add_argument("--reference-size", metavar="WxH", help="the size of the images the reference was made "
                          "on, when some videos are re-encodes of them to another size (scaled to fit, centred): "
                          "the reference is moved into those videos' pixels (the Pose2Sim demo's: 1088x1920)")
    evaluate.add_argument("--min-conf", type=float, default=0.3,
                          help="reference joints below this confidence are not scored (default 0.3)")
    evaluate.add_argument("--out-dir", metavar="DIR", help="keep the JSON lines here (replay_feedback.jsonl, "
                          "replay_no_feedback.jsonl, replay_reference.jsonl: the backend on the reference)")
    add_video_options(evaluate)
    evaluate.set_defaults(func=eval_video_command)
    fit = subparsers.add_parser(
        "fit-noise", help="fit the 2D noise model (noise_model.*) of a detector from a multi-view recording",
        description="Triangulates every joint seen in 3+ views (baseline association and depth-weighted DLT), "
                    "fits sigma_px = max(floor_px, size_px (size_fraction + conf_slope (1 - conf))) to the "
                    "reprojection residuals by restricted maximum likelihood, leaving out outlier views, and "
                    "prints the residual figures by confidence and person size and the config snippet.")
    fit.add_argument("--calibration", required=True, help="calibration file (TOML, JSON/YAML, Shelf/Campus)")
    fit_source = fit.add_mutually_exclusive_group(required=True)
    fit_source.add_argument("--openpose", metavar="DIR", help="OpenPose JSON folders, as for replay")
    fit_source.add_argument("--voxelpose-pickle", metavar="FILE", help="Shelf/Campus detections pickle (VoxelPose)")
    fit.add_argument("--layout", choices=LAYOUTS, help="OpenPose joint layout (with --openpose)")
    fit.add_argument("--config", help="backend YAML whose noise_model is the start and gives floor_px when the "
                     "data cannot tell it (default: the built-in defaults)")
    fit.add_argument("--camera-bias", action="store_true", help="estimate and remove a constant offset per camera "
                     "(a calibration or sync error) before fitting, so the constants describe the detector alone")
    fit.add_argument("--out", help="also write the noise_model YAML snippet to this file")
    fit.add_argument("--json", action="store_true", help="print the fit and its figures as JSON")
    fit.set_defaults(func=fit_noise_command)

    fit_cov = subparsers.add_parser(
        "fit-cov", help="measure heatmap.cov_scale of the sensors' pose net from a multi-camera video recording",
        description="Replays the videos through the real sensors without feedback (as `edgepose replay --videos`), "
                    "and per joint seen in 3+ views compares each view's 2D with the reprojection of the other "
                    "views' triangulation, normalised by the published covariances: the factor they are off by "
                    "gives heatmap.cov_scale, overall and per joint (backend/cov_fit.py).")
    add_recording_arguments(fit_cov)
    fit_cov.add_argument("--camera-bias", action="store_true", help="estimate and remove a constant offset per camera "
                         "(a calibration error) first, so the scale describes the net alone")
    fit_cov.add_argument("--calibration-out", metavar="FILE", help="with --camera-bias: write the calibration with "
                         "each camera's principal point moved by its offset (.toml, .json, .yaml)")
    add_video_options(fit_cov)
    fit_cov.set_defaults(func=fit_cov_command)

    bench_backend = bench_subparsers(subparsers).add_parser("backend", help="backend step time on synthetic frame sets")
    bench_backend.add_argument("--cameras", type=int, default=4, help="number of cameras (default 4)")
    bench_backend.add_argument("--persons", type=int, default=1, help="number of persons (default 1)")
    bench_backend.add_argument("--frames", type=int, default=100, help="frame sets timed (default 100)")
    bench_backend.add_argument("--site", choices=("auto", "ring", "hall"), default="auto",
                               help="cameras in a ring that all see everything, or along a long hall (a large "
                               "site); auto: ring up to 16 cameras, hall beyond")
    bench_backend.add_argument("--json", action="store_true", help="print JSON")
    bench_backend.set_defaults(func=bench_backend_command)


def backend_run(args) -> int:
    from edgepose.backend.service import run_service
    from edgepose.proto.config import ConfigError, load_backend_config
    try:
        config = load_backend_config(args.config)
        counts = run_service(config)
    except (ConfigError, ValueError) as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(counts), flush=True)
    return 0


def add_recording_arguments(parser) -> None:
    """--videos, --calibration and --config of the commands that run a recorded rig (`eval-video`, `fit-cov`)."""
    parser.add_argument("--videos", required=True, metavar="DIR", help="one video per camera (cam01.mp4 -> cam_01)")
    parser.add_argument("--calibration", required=True, help="calibration file (TOML, JSON/YAML, Shelf/Campus)")
    parser.add_argument("--config", help="backend YAML for the thresholds (default: the built-in defaults)")


def add_video_options(parser) -> None:
    """The options of the real sensors on videos, shared by `replay --videos` and `eval-video`."""
    parser.add_argument("--sensor-config", metavar="FILE", help="sensor YAML for the sensors' settings (default: "
                        "the built-in defaults; its models, else those of --models; always on the CPU)")
    parser.add_argument("--models", metavar="DIR", help="the models of `edgepose models fetch` (default: its folder)")
    parser.add_argument("--frames", type=int, metavar="N", help="only the first N video frames")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def detection_frames(args, cameras, config):
    """The frame reader of --openpose/--layout or --voxelpose-pickle, covariances from the config's noise model."""
    from edgepose.backend.detections import OpenPoseFrames, VoxelPoseFrames
    from edgepose.backend.noise_model import noise_model_from_config
    names = [c.name for c in cameras]
    noise = noise_model_from_config(config)
    if args.openpose:
        if not args.layout:
            raise CliError(f"--openpose needs --layout (one of {', '.join(LAYOUTS)})")
        return OpenPoseFrames(args.openpose, args.layout, names, noise)
    return VoxelPoseFrames(args.voxelpose_pickle, names, noise)


def load_recording(args, cameras, config):
    """All detections of --openpose/--layout or --voxelpose-pickle (`detection_frames`)."""
    from edgepose.backend.detections import Recording
    source = detection_frames(args, cameras, config)
    return Recording(frames=list(source), mapping=source.mapping)


def replay_costs_json(costs, reader, wall_s: float, cpu_s: float) -> dict:
    """What a replayed frame cost, in ms: the wall time and the main thread's CPU time of the loop, each
    stage's wall time (the fusion step and the replay's own), and the reader's time (hidden when it runs
    ahead in a process)."""
    frames = max(costs.frames, 1)
    return {"wall_ms_per_frame": round(1e3 * wall_s / frames, 2), "cpu_ms_per_frame": round(1e3 * cpu_s / frames, 2),
            "stage_ms_per_frame": costs.per_frame_ms(), "reading_ms_per_frame": round(1e3 * reader.reading_s / frames, 2),
            "reader": reader.kind}


def replay_costs_line(figures: dict) -> str:
    """`replay_costs_json` in words."""
    ms = figures["stage_ms_per_frame"]
    own = ", ".join(f"{stage} {value:.1f}" for stage, value in ms.items() if stage not in ("fusion", "total"))
    return (f"per frame {figures['wall_ms_per_frame']:.1f} ms wall ({figures['cpu_ms_per_frame']:.1f} ms CPU): fusion "
            f"step {ms.get('fusion', 0.0):.1f} ms, the replay's own {ms['total'] - ms.get('fusion', 0.0):.1f} ms "
            f"({own}); reading {figures['reading_ms_per_frame']:.1f} ms per frame ({figures['reader']})")


def replay_mcap_command(args) -> int:
    """The backend again over a recorded session; says how many sets came out byte-identical to the recording."""
    import tempfile
    import time

    from edgepose.backend.jsonl import BackgroundJsonlWriter
    from edgepose.backend.pipeline import pipeline_from_config, single_threaded_blas
    from edgepose.backend.progress import Progress
    from edgepose.backend.read_ahead import ReadAhead
    from edgepose.backend.recording import (
        CALIBRATION_ATTACHMENT,
        CONFIG_ATTACHMENT,
        RecordedSets,
        RecordingError,
        read_attachments,
    )
    from edgepose.backend.replay import ReplayCosts
    from edgepose.backend.warmup import warmed
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        attachments = read_attachments(args.mcap)
        sets = RecordedSets(args.mcap)
        if args.config:
            config = load_backend_config(args.config)
        elif CONFIG_ATTACHMENT in attachments:
            config = parse_backend_config(attachments[CONFIG_ATTACHMENT].decode("utf-8"), args.mcap)
        else:
            raise CliError(f"{args.mcap} has no recorded config: pass --config")
        calibration = [name for name in attachments if name.startswith(CALIBRATION_ATTACHMENT)]
        with tempfile.TemporaryDirectory() as folder:
            path = args.calibration
            if path is None:
                if not calibration:
                    raise CliError(f"{args.mcap} has no recorded calibration: pass --calibration")
                path = os.path.join(folder, calibration[0])
                with open(path, "wb") as handle:
                    handle.write(attachments[calibration[0]])
            cameras = load_calibration(path)
        reader = ReadAhead(sets, len(sets), kind=args.reader)   # reads while the pipeline is made
        single_threaded_blas()
        overrides = {} if args.min_hits is None else {"min_hits": args.min_hits}
        if args.no_feedback:
            overrides["feedback"] = False
        if args.no_skeleton_model:
            overrides["skeleton_model"] = False
        pipeline = warmed(lambda rig: pipeline_from_config(rig, config, **overrides), cameras)
        writer = BackgroundJsonlWriter(args.out)
    except (ConfigError, RecordingError, ValueError) as error:
        raise CliError(str(error)) from None
    identical, used = 0, 0
    progress, costs = Progress("replay"), ReplayCosts()
    start, start_cpu = time.perf_counter(), time.thread_time()
    try:
        try:
            with reader:
                t = time.perf_counter()
                for k, recorded in enumerate(reader):
                    t = costs.lap("read", t)
                    result = pipeline.step(recorded.frame_set, now_ns=recorded.now_ns)
                    t = costs.lap("fusion", t)
                    writer.write(result.skeletons, frame=k)
                    identical += result.skeletons_payload == recorded.payload
                    used += len(recorded.frame_set.frames)
                    costs.frames += 1
                    progress(k + 1, len(sets))
                    t = costs.lap("write", t)
        finally:
            writer.close()
    except ValueError as error:   # RecordingError naming the file, or a full disk
        raise CliError(str(error)) from None
    figures = replay_costs_json(costs, reader, time.perf_counter() - start, time.thread_time() - start_cpu)
    summary = dict(figures, sets=len(sets), identical=identical, unused_frames=sets.frame_messages - used, out=args.out)
    if args.json:
        print(json.dumps(summary))
    else:
        print("replay: %(sets)d recorded frame sets, %(identical)d identical to the recording "
              "(%(unused_frames)d recorded frames in no set) -> %(out)s" % summary + "; " + replay_costs_line(figures),
              file=sys.stderr)
    return 0


def _video_setup(args):
    """(cameras, videos, sensor config, backend config) of the video options; errors as CliError."""
    from edgepose.backend.video_replay import VideoReplayError, find_videos, models_section, size_warnings
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import (
        ConfigError,
        load_backend_config,
        load_sensor_config,
        parse_backend_config,
        parse_sensor_config,
    )
    if args.frames is not None and args.frames < 1:
        raise CliError(f"--frames {args.frames}: give a positive number of frames")
    try:
        config = load_backend_config(args.config) if args.config else parse_backend_config("{}")
        cameras = load_calibration(args.calibration)
        videos = find_videos(args.videos, [c.name for c in cameras])
        sensor = load_sensor_config(args.sensor_config) if args.sensor_config else parse_sensor_config("{}")
        if not args.sensor_config or args.models:
            sensor["models"] = models_section(args.models or default_models_dir())
    except (ConfigError, ValueError, OSError, VideoReplayError) as error:
        raise CliError(str(error)) from None
    for name, video in videos.items():
        print(f"camera {name} <- {video.path} ({video.frames} frames at {video.fps:g} fps)", file=sys.stderr)
    for line in size_warnings(videos, {c.name: c.size for c in cameras}):
        print(f"warning: {line}", file=sys.stderr)
    return cameras, videos, sensor, config


def _replay_videos_to(path: str, *args, **kwargs):
    """`video_replay.replay_to_jsonl` with its errors as CliError."""
    from edgepose.backend.video_replay import replay_to_jsonl
    from edgepose.device.runtime import ModelError
    try:
        return replay_to_jsonl(path, *args, **kwargs)
    except (ValueError, ModelError) as error:
        raise CliError(str(error)) from None


def replay_command(args) -> int:
    if args.mcap:
        return replay_mcap_command(args)
    if args.videos:
        return replay_videos_command(args)
    given = [flag for flag, value in (("--sensor-config", args.sensor_config), ("--models", args.models),
                                      ("--frames", args.frames)) if value]
    if given:
        raise CliError(f"{', '.join(given)}: only with --videos or --mcap (recorded detections have no sensors to run)")
    if args.fps is None:
        raise CliError("--fps: the recording's frame rate is needed with --openpose and --voxelpose-pickle")
    if args.calibration is None:
        raise CliError("--calibration is needed with --openpose and --voxelpose-pickle")
    import time

    from edgepose.backend.detections import Recording, frame_period_ns
    try:
        frame_period_ns(args.fps)
    except ValueError as error:
        raise CliError(str(error)) from None
    from edgepose.backend.jsonl import BackgroundJsonlWriter
    from edgepose.backend.pipeline import pipeline_from_config, single_threaded_blas
    from edgepose.backend.progress import Progress
    from edgepose.backend.read_ahead import ReadAhead
    from edgepose.backend.replay import ReplayCosts, replay
    from edgepose.backend.warmup import warmed
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        config = load_backend_config(args.config) if args.config else parse_backend_config("{}")
        cameras = load_calibration(args.calibration)
        source = detection_frames(args, cameras, config)
        for source_name, camera in source.mapping.items():
            print(f"camera {camera} <- {source_name}", file=sys.stderr)
        overrides = {} if args.min_hits is None else {"min_hits": args.min_hits}
        if args.no_skeleton_model:   # the ablation switch; otherwise the config's skeleton_model.enabled
            overrides["skeleton_model"] = False
        reader = ReadAhead(source, len(source), kind=args.reader)   # reads while the pipeline is made
        single_threaded_blas()
        pipeline = warmed(lambda rig: pipeline_from_config(rig, config, feedback=not args.no_feedback,
                                                           default_delay_s=1.0 / args.fps, encode=False,
                                                           **overrides), cameras)
        writer = BackgroundJsonlWriter(args.out)
    except (ConfigError, ValueError) as error:
        raise CliError(str(error)) from None
    persons, costs = 0, ReplayCosts()
    start, start_cpu = time.perf_counter(), time.thread_time()
    try:
        try:
            with reader:
                for k, result in replay(Recording(reader, source.mapping), pipeline, fps=args.fps,
                                        feedback=not args.no_feedback, progress=Progress("replay"), costs=costs):
                    written = time.perf_counter()
                    writer.write(result.skeletons, frame=k, t=k / args.fps)
                    persons += len(result.skeletons.ids)
                    costs.lap("write", written)
        finally:
            writer.close()   # every line before an error is written
    except ValueError as error:   # a malformed file met on the way (the reader names it), or a full disk
        raise CliError(str(error)) from None
    figures = replay_costs_json(costs, reader, time.perf_counter() - start, time.thread_time() - start_cpu)
    if args.json:
        print(json.dumps(dict(figures, frames=costs.frames, persons=persons, out=args.out), sort_keys=True))
    print(f"replay: {costs.frames} frames, {persons} persons in total -> {args.out}; {replay_costs_line(figures)}",
          file=sys.stderr)
    return 0


def replay_videos_command(args) -> int:
    if args.layout:
        raise CliError("--layout is for --openpose; videos are decoded by the sensors' own models")
    if args.calibration is None:
        raise CliError("--calibration is needed with --videos")
    cameras, videos, sensor, config = _video_setup(args)
    summary = _replay_videos_to(args.out, cameras, videos, sensor, config, feedback=not args.no_feedback,
                               skeleton_model=False if args.no_skeleton_model else None, min_hits=args.min_hits,
                               frames=args.frames)
    if args.json:
        print(json.dumps(dict(summary.as_dict(), out=args.out), sort_keys=True))
    print(f"replay: {summary.frames} video frames, {summary.persons} persons in total -> {args.out} "
          f"({summary.seconds:.1f} s)", file=sys.stderr)
    return 0


def _size_argument(flag: str, text: str):
    """"1088x1920" -> (1088, 1920), or a CliError naming the flag."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise CliError(f"{flag} {text!r}: give the width and height in pixels as WxH, e.g. 1088x1920")
    return int(parts[0]), int(parts[1])


def eval_video_command(args) -> int:
    import os
    import tempfile

    from edgepose.backend import video_eval
    if not 0 <= args.min_conf <= 1:
        raise CliError(f"--min-conf {args.min_conf}: give a confidence from 0 to 1 (OpenPose's scale)")
    cameras, videos, sensor, config = _video_setup(args)
    try:
        reference = video_eval.load_reference(args.reference, [c.name for c in cameras], args.layout)
        reference = {name: frames for name, frames in reference.items() if name in videos}
        if args.reference_size:
            reference = video_eval.in_video_pixels(reference, _size_argument("--reference-size", args.reference_size),
                                                   {name: video.size for name, video in videos.items()})
    except ValueError as error:
        raise CliError(str(error)) from None
    by_name = {c.name: c for c in cameras}
    results, scores = {}, {}
    with tempfile.TemporaryDirectory(prefix="edgepose-eval-video-") as scratch:
        folder = args.out_dir or scratch
        os.makedirs(folder, exist_ok=True)
        for label, feedback in (("feedback", True), ("no_feedback", False)):
            path = os.path.join(folder, f"replay_{label}.jsonl")
            sensed = video_eval.SensorDetections()
            summary = _replay_videos_to(path, cameras, videos, sensor, config, feedback=feedback,
                                        frames=args.frames, on_step=sensed.add)
            results[label], scores[label] = video_eval.run_report(path, sensed, reference, by_name, args.min_conf,
                                                                  summary)
        results["common"] = video_eval.on_common_joints(scores)
        results["reference_floor"] = video_eval.reference_floor(
            os.path.join(folder, "replay_reference.jsonl"), [by_name[name] for name in videos], config, reference,
            args.min_conf, summary.frames, next(iter(videos.values())).fps)
    if args.json:
        print(json.dumps(video_eval.json_ready(results), sort_keys=True))
        return 0
    print(video_eval.format_reports(results))
    return 0


def _fit_table(result) -> str:
    model = result["noise_model"]
    lines = [f"fitted on {result['joints']} joints seen in 3+ views ({result['views']} views, "
             f"{100 * result['outlier_share']:.2f} % left out as outliers); median person size "
             f"{result['median_person_size_px']:.0f} px; RMS residual length {result['rms_residual_px']:.2f} px",
             f"sigma_px = max({model['floor_px']:.3g}{'' if result['floor_fitted'] else ' (kept: no view under it)'}, "
             f"size_px x ({model['size_fraction']:.4g} + {model['conf_slope']:.4g} x (1 - conf)))",
             f"{'bin':>18s} {'views':>7s} {'sigma px':>9s} {'model px':>9s}"]
    for key, rows in (("confidence", result["by_confidence"]), ("size_px", result["by_size"])):
        for row in rows:
            lo, hi = row[key]
            lines.append(f"{key[:4]} {lo:6.4g}-{min(hi, 9999):<6.4g} {row['views']:7d} {row['sigma_px']:9.2f} "
                         f"{row['model_sigma_px']:9.2f}")
    removed = result["camera_bias_removed"]
    for row in result["by_camera"]:
        x, y = result["camera_bias_px"][row["camera"]] if removed else row["mean_residual_px"]
        lines.append(f"camera {row['camera']}: {row['views']} views, RMS residual {row['rms_residual_px']:.2f} px, "
                     f"{'offset removed' if removed else 'mean residual'} ({x:+.1f}, {y:+.1f}) px")
    return "\n".join(lines)


def fit_noise_command(args) -> int:
    from edgepose.backend.noise_fit import NoiseFitError, fit_noise, yaml_snippet
    from edgepose.backend.noise_model import noise_model_from_config
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        config = load_backend_config(args.config) if args.config else parse_backend_config("{}")
        cameras = load_calibration(args.calibration)
        recording = load_recording(args, cameras, config)
        result = fit_noise(cameras, recording, noise_model_from_config(config), camera_bias=args.camera_bias)
    except (ConfigError, NoiseFitError, ValueError) as error:
        raise CliError(str(error)) from None
    snippet = yaml_snippet(result["noise_model"], args.openpose or args.voxelpose_pickle)
    if args.out:
        try:
            with open(args.out, "w") as out:
                out.write(snippet)
        except OSError as error:
            raise CliError(f"--out {args.out}: cannot write it ({error.strerror}); pick a writable path") from None
    if args.json:
        print(json.dumps(dict(result, yaml=snippet), indent=2))
    else:
        print(_fit_table(result))
        print()
        print(snippet, end="")
    return 0


def fit_cov_command(args) -> int:
    from edgepose.backend.cov_fit import CovFitError, fit_cov_scale, format_fit, shifted_cameras
    from edgepose.backend.detections import Recording
    from edgepose.proto.calibration import CalibrationError, save_calibration
    if args.calibration_out and not args.camera_bias:
        raise CliError("--calibration-out writes the camera offsets --camera-bias estimates: pass --camera-bias too")
    cameras, videos, sensor, config = _video_setup(args)
    frames = []
    _replay_videos_to(os.devnull, cameras, videos, sensor, config, feedback=False, frames=args.frames,
                      on_step=lambda step: frames.append({name: f.persons for name, f in step.frames.items()}))
    try:
        result = fit_cov_scale([c for c in cameras if c.name in videos], Recording(frames, {n: n for n in videos}),
                               sensor["heatmap"]["cov_scale"], camera_bias=args.camera_bias)
    except CovFitError as error:
        raise CliError(str(error)) from None
    if args.calibration_out:
        try:
            save_calibration(args.calibration_out, shifted_cameras(cameras, result["camera_bias_px"]))
        except (CalibrationError, OSError) as error:
            raise CliError(f"--calibration-out {args.calibration_out}: {error}") from None
        print(f"wrote {args.calibration_out}: the calibration with each camera's principal point moved by its "
              "offset", file=sys.stderr)
    print(json.dumps(result, indent=2) if args.json else format_fit(result))
    return 0


def bench_backend_command(args) -> int:
    from edgepose.backend import bench
    try:
        result = bench.run(args.cameras, args.persons, frames=args.frames, site=args.site)
    except ValueError as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    median, p90 = result["median_ms"], result["p90_ms"]
    print(f"backend step, {result['cameras']} cameras ({result['site']}) / {result['persons']} persons, "
          f"{result['frames']} frame "
          f"sets: median CPU {median['total']:.2f} ms (p90 {p90['total']:.2f}), wall {median['wall_total']:.2f} ms "
          f"at load {result['load_average_1min']}; max RSS {result['max_rss_mb']:.0f} MB")
    for stage, ms in median.items():
        print(f"  {stage:<15s} {ms:7.3f} ms")
    return 0

