"""`edgepose models fetch`: real trained models (mediapipe's BlazePose detector and landmark model) + specs;
`edgepose bench models`: their speed on this machine's runtime."""
import argparse
import json
import os

from .core_commands import bench_subparsers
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
    fetch.add_argument("--dir", help="where to put them (default: $EDGEPOSE_MODELS, else models/ at the repository "
                                     "root)")
    fetch.add_argument("--json", action="store_true", help="print what is there as JSON")
    fetch.set_defaults(func=fetch_command)

    models_bench = bench_subparsers(subparsers).add_parser(
        "models", help="detector and pose net speed of the fetched models on a real video (CPU fallback fps)")
    models_bench.add_argument("--dir", help="models folder (default: as `models fetch`)")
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
