"""`edgepose backend run`, `edgepose replay` and `edgepose bench backend`."""
import json
import os
import sys

from .core_commands import bench_subparsers
from .errors import CliError

LAYOUTS = ("body25", "body25b", "coco17", "coco18")


def register(subparsers) -> None:
    backend = subparsers.add_parser("backend", help="the fusion service")
    backend_sub = backend.add_subparsers(dest="backend_command", metavar="ACTION")
    backend_sub.required = True
    run = backend_sub.add_parser("run", help="receive Frame2D, fuse, publish Feedback2D and Skeletons3D")
    run.add_argument("--config", required=True, help="backend YAML config (see `edgepose config check`)")
    run.set_defaults(func=backend_run)

    replay = subparsers.add_parser("replay", help="the backend over recorded 2D detections, to JSON lines")
    replay.add_argument("--calibration", help="calibration file (TOML, JSON/YAML, Shelf/Campus); with --mcap the "
                        "recorded one by default")
    source = replay.add_mutually_exclusive_group(required=True)
    source.add_argument("--mcap", metavar="FILE", help="a session recorded by the backend (`output.mcap`): the "
                        "recorded frame sets, stepped again with the recorded config and calibration (or yours)")
    source.add_argument("--openpose", metavar="DIR", help="folder with one sub-folder of *_keypoints.json per camera")
    source.add_argument("--voxelpose-pickle", metavar="FILE", help="Shelf/Campus detections pickle (VoxelPose)")
    replay.add_argument("--layout", choices=LAYOUTS, help="OpenPose joint layout (with --openpose)")
    replay.add_argument("--fps", type=float, help="frame rate of the recording (detections; not with --mcap)")
    replay.add_argument("--json", action="store_true", help="print the summary as JSON")
    replay.add_argument("--out", required=True, help="output JSON lines file")
    replay.add_argument("--config", help="backend YAML for the thresholds (default: the built-in defaults)")
    replay.add_argument("--min-hits", type=int, help="frames a person must be seen before it is written "
                        "(default: the config's tracking.min_hits, 3; 1 writes persons from their first frame)")
    replay.add_argument("--no-feedback", action="store_true", help="ablation: do not fuse feedback")
    replay.add_argument("--no-skeleton-model", action="store_true", help="ablation: raw triangulation")
    replay.set_defaults(func=replay_command)

    bench_backend = bench_subparsers(subparsers).add_parser("backend", help="backend step time on synthetic frame sets")
    bench_backend.add_argument("--cameras", type=int, default=4, help="number of cameras (default 4)")
    bench_backend.add_argument("--persons", type=int, default=1, help="number of persons (default 1)")
    bench_backend.add_argument("--frames", type=int, default=100, help="frame sets timed (default 100)")
    bench_backend.add_argument("--json", action="store_true", help="print JSON")
    bench_backend.set_defaults(func=bench_backend_command)


def backend_run(args) -> int:
    from edgepose.backend.service import run_service
    from edgepose.proto.config import ConfigError, load_backend_config
    try:
        config = load_backend_config(args.config)
        return run_service(config)
    except (ConfigError, ValueError) as error:
        raise CliError(str(error)) from None


def _load_recording(args, cameras):
    from edgepose.backend.detections import load_openpose, load_voxelpose_pickle
    names = [c.name for c in cameras]
    if args.openpose:
        if not args.layout:
            raise CliError(f"--openpose needs --layout (one of {', '.join(LAYOUTS)})")
        return load_openpose(args.openpose, args.layout, names)
    return load_voxelpose_pickle(args.voxelpose_pickle, names)


def replay_mcap_command(args) -> int:
    """The backend again over a recorded session; says how many sets came out byte-identical to the recording."""
    import tempfile

    from edgepose.backend.jsonl import JsonlWriter
    from edgepose.backend.pipeline import pipeline_from_config, single_threaded_blas
    from edgepose.backend.recording import (
        CALIBRATION_ATTACHMENT,
        CONFIG_ATTACHMENT,
        RecordingError,
        read_recording,
        replay_recording,
    )
    from edgepose.backend.replay import progress_bar
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        recording = read_recording(args.mcap)
        if args.config:
            config = load_backend_config(args.config)
        elif CONFIG_ATTACHMENT in recording.attachments:
            config = parse_backend_config(recording.attachments[CONFIG_ATTACHMENT].decode("utf-8"), args.mcap)
        else:
            raise CliError(f"{args.mcap} has no recorded config: pass --config")
        calibration = [name for name in recording.attachments if name.startswith(CALIBRATION_ATTACHMENT)]
        with tempfile.TemporaryDirectory() as folder:
            path = args.calibration
            if path is None:
                if not calibration:
                    raise CliError(f"{args.mcap} has no recorded calibration: pass --calibration")
                path = os.path.join(folder, calibration[0])
                with open(path, "wb") as handle:
                    handle.write(recording.attachments[calibration[0]])
            cameras = load_calibration(path)
        single_threaded_blas()
        overrides = {} if args.min_hits is None else {"min_hits": args.min_hits}
        if args.no_feedback:
            overrides["feedback"] = False
        if args.no_skeleton_model:
            overrides["skeleton_model"] = False
        pipeline = pipeline_from_config(cameras, config, **overrides)
        writer = JsonlWriter(args.out)
    except (ConfigError, RecordingError, ValueError) as error:
        raise CliError(str(error)) from None
    identical = 0
    try:
        for k, (recorded, result) in enumerate(replay_recording(recording.sets, pipeline)):
            writer.write(result.skeletons, frame=k)
            identical += result.skeletons_payload == recorded.payload
            progress_bar(k + 1, len(recording.sets))
    finally:
        writer.close()
    summary = {"sets": len(recording.sets), "identical": identical, "unused_frames": recording.unused_frames,
               "out": args.out}
    if args.json:
        print(json.dumps(summary))
    else:
        print("replay: %(sets)d recorded frame sets, %(identical)d identical to the recording "
              "(%(unused_frames)d recorded frames in no set) -> %(out)s" % summary, file=sys.stderr)
    return 0


def replay_command(args) -> int:
    if args.mcap:
        return replay_mcap_command(args)
    if args.fps is None or args.fps <= 0:
        raise CliError("--fps: the recording's frame rate (> 0) is needed with --openpose and --voxelpose-pickle")
    if args.calibration is None:
        raise CliError("--calibration is needed with --openpose and --voxelpose-pickle")
    from edgepose.backend.jsonl import JsonlWriter
    from edgepose.backend.pipeline import pipeline_from_config, single_threaded_blas
    from edgepose.backend.replay import progress_bar, replay
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        config = load_backend_config(args.config) if args.config else parse_backend_config("{}")
        cameras = load_calibration(args.calibration)
        recording = _load_recording(args, cameras)
        for source, camera in recording.mapping.items():
            print(f"camera {camera} <- {source}", file=sys.stderr)
        overrides = {} if args.min_hits is None else {"min_hits": args.min_hits}
        single_threaded_blas()
        pipeline = pipeline_from_config(cameras, config, feedback=not args.no_feedback,
                                        skeleton_model=not args.no_skeleton_model, default_delay_s=1.0 / args.fps,
                                        **overrides)
        writer = JsonlWriter(args.out)
    except (ConfigError, ValueError) as error:
        raise CliError(str(error)) from None
    persons = 0
    try:
        for k, result in replay(recording, pipeline, fps=args.fps, feedback=not args.no_feedback,
                                progress=progress_bar):
            writer.write(result.skeletons, frame=k, t=k / args.fps)
            persons += len(result.skeletons.ids)
    finally:
        writer.close()
    print(f"replay: {len(recording.frames)} frames, {persons} persons in total -> {args.out}", file=sys.stderr)
    return 0


def bench_backend_command(args) -> int:
    from edgepose.backend import bench
    try:
        result = bench.run(args.cameras, args.persons, frames=args.frames)
    except ValueError as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    median, p90 = result["median_ms"], result["p90_ms"]
    print(f"backend step, {result['cameras']} cameras / {result['persons']} persons, {result['frames']} frame "
          f"sets: median CPU {median['total']:.2f} ms (p90 {p90['total']:.2f}), wall {median['wall_total']:.2f} ms "
          f"at load {result['load_average_1min']}; max RSS {result['max_rss_mb']:.0f} MB")
    for stage, ms in median.items():
        print(f"  {stage:<15s} {ms:7.3f} ms")
    return 0

