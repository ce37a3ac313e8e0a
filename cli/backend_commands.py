"""`edgepose backend run`, `edgepose replay` and `edgepose bench backend`."""
import json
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
    replay.add_argument("--calibration", required=True, help="calibration file (TOML, JSON/YAML, Shelf/Campus)")
    source = replay.add_mutually_exclusive_group(required=True)
    source.add_argument("--openpose", metavar="DIR", help="folder with one sub-folder of *_keypoints.json per camera")
    source.add_argument("--voxelpose-pickle", metavar="FILE", help="Shelf/Campus detections pickle (VoxelPose)")
    replay.add_argument("--layout", choices=LAYOUTS, help="OpenPose joint layout (with --openpose)")
    replay.add_argument("--fps", type=float, required=True, help="frame rate of the recording")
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


def replay_command(args) -> int:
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

