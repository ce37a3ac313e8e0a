"""Commands of the sensor app: `edgepose device run`, `edgepose bench device`."""
import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from typing import Optional

from .core_commands import bench_subparsers
from .errors import CliError

log = logging.getLogger(__name__)
# Exit code after a config change that needs a fresh process (systemd's Restart=on-failure starts it again).
RESTART_EXIT = 3
NOTHING_DELIVERED_EXIT = 4   # with --json: the run processed frames but the backend got none


def register(subparsers) -> None:
    device = subparsers.add_parser("device", help="the smart edge sensor app")
    commands = device.add_subparsers(dest="device_command", metavar="COMMAND")
    commands.required = True
    run = commands.add_parser(
        "run", help="run the sensor: camera or video -> 2D skeletons pushed to the backend",
        description="Run the sensor app until the source ends, --max-frames frames, or SIGINT/SIGTERM.")
    run.add_argument("--config", required=True, help="sensor config YAML (see `edgepose config check`)")
    run.add_argument("--source", help="override camera.source: V4L2 device, video file or image folder")
    run.add_argument("--runtime", help="override runtime.device: auto, cpu, pci:0, usb, :0")
    run.add_argument("--max-frames", type=int, help="stop after this many frames")
    run.add_argument("--unpaced", action="store_true",
                     help="process every frame of a file as fast as possible (default: its frame rate)")
    run.add_argument("--clock", choices=("wall", "media"), default="wall",
                     help="how a file's or folder's frames are stamped: wall (when released, default) or media "
                          "(--start-ns + the frame's media time; every frame in order, never paced or dropped)")
    run.add_argument("--start-ns", type=int, metavar="T",
                     help="with --clock media: the capture time of media time 0, integer ns UTC; give every sensor "
                          "of one recording the same T (default: the clock at start, logged)")
    run.add_argument("--json", action="store_true", help="print the final counters as one JSON line")
    run.set_defaults(func=run_device)

    device_bench = bench_subparsers(subparsers).add_parser(
        "device", help="per-crop preprocess, postprocess and feedback ms; CPU-fallback fps with the fetched models",
        description="Per-crop medians of the sensor's CPU stages (17 joints, 64x48 heatmaps, 256x192 input, "
                    "640x480 frame) for 1 and 3 crops per frame; with the models from `edgepose models fetch` "
                    "and the video from tools/fetch-test-media.sh also the CPU-fallback frames per second.")
    device_bench.add_argument("--runs", type=int, default=300, help="repetitions per stage (default 300)")
    _models_and_video(device_bench, "video for the fps figure")
    device_bench.set_defaults(func=bench_device_command)

    rebuild_bench = bench_subparsers(subparsers).add_parser(
        "rebuild", help="resident memory and threads across in-process pipeline rebuilds (live config apply)",
        description="Builds the default sensor pipeline with the fetched models on the CPU, then rebuilds it "
                    "COUNT times as a live config apply does, each pipeline running one real frame; prints "
                    "the resident memory, threads and live stage objects after 1, 10 and 50 rebuilds.")
    rebuild_bench.add_argument("--count", type=int, default=50, help="rebuilds (default 50)")
    _models_and_video(rebuild_bench, "video a frame is taken from")
    rebuild_bench.set_defaults(func=bench_rebuild_command)


def _models_and_video(parser: argparse.ArgumentParser, video_use: str) -> None:
    """The options of the benchmarks that run the fetched models on the test video: --models, --video, --json."""
    parser.add_argument("--models", help="models folder (default: as `models fetch`)")
    parser.add_argument("--video", default=os.path.join(".cache", "media", "vtest.avi"),
                        help="%s (default .cache/media/vtest.avi)" % video_use)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")


def bench_rebuild_command(args: argparse.Namespace) -> int:
    from edgepose.device.model_spec import SpecError
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.rebuild_bench import bench_rebuild
    from edgepose.device.runtime import ModelError

    if args.count < 1:
        raise CliError("--count %d: give a positive number of rebuilds" % args.count)
    try:
        figures = bench_rebuild(args.models or default_models_dir(), args.video, count=args.count)
    except (ModelError, SpecError, OSError) as exc:
        raise CliError("%s (run `edgepose models fetch` and tools/fetch-test-media.sh)" % exc) from exc
    if args.json:
        print(json.dumps(figures, sort_keys=True))
        return 0
    for rebuilds, stage in sorted(figures["after"].items(), key=lambda item: int(item[0])):
        print("after %s rebuild(s): %.0f MB resident, %d threads, %d models alive"
              % (rebuilds, stage["rss_mb"], stage["threads"], stage["Model"]))
    print("resident growth from 1 to %d rebuilds: %+.1f %%" % (figures["count"], 100 * figures["rss_growth_from_1"]))
    return 0


def run_device(args: argparse.Namespace) -> int:
    from edgepose.device.app import sensor_from_config
    from edgepose.device.config_agent import begin_boot, restore_last_good
    from edgepose.device.model_spec import SpecError
    from edgepose.device.runtime import ModelError
    from edgepose.device.sender import EndpointError
    from edgepose.device.sources import SourceError
    from edgepose.proto.config import ConfigError, load_sensor_config
    from edgepose.proto.keys import KeyFileError

    if args.max_frames is not None and args.max_frames < 1:
        raise CliError(f"--max-frames {args.max_frames}: give a positive number of frames")
    if begin_boot(args.config):  # a restart-class config on trial that did not prove itself in its starts
        log.error("%s: the config on trial did not run healthy; restored %s.good", args.config, args.config)
    media_start_ns = media_start(args.clock, args.start_ns)
    try:
        config = load_sensor_config(args.config)
    except (OSError, ConfigError) as exc:
        raise CliError(str(exc)) from exc
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        final = sensor_from_config(config, source=args.source, device=args.runtime,
                                   max_frames=args.max_frames, pace=not args.unpaced, stop=stop,
                                   config_path=args.config, media_start_ns=media_start_ns)
    except (SourceError, ModelError, SpecError, EndpointError, KeyFileError) as exc:
        if restore_last_good(args.config):  # a config the fleet pushed that fails at start-up
            log.error("%s; restored the last known good config %s.good: exiting for systemd to restart",
                      exc, args.config)
            return RESTART_EXIT
        raise CliError(str(exc)) from exc
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if args.json:
        print(json.dumps(final, sort_keys=True), flush=True)
    if final.get("restart"):
        log.warning("the applied config changes what the process opens once: exiting for systemd to restart")
        return RESTART_EXIT
    if final.get("frames", 0) > 0 and final.get("sent", 0) == 0:
        print("edgepose device run: WARNING: none of the %d frames was delivered: nothing took them at %s "
              "(is the backend running there? `sender.endpoint`, `sender.endpoints`)"
              % (final["frames"], ", ".join(final.get("endpoints") or [config["sender"]["endpoint"]])), file=sys.stderr)
        if args.json:
            return NOTHING_DELIVERED_EXIT
    return 0


def media_start(clock: str, start_ns: Optional[int]) -> Optional[int]:
    """The media clock's start (ns UTC) of `--clock` and `--start-ns`; None on the wall clock."""
    if clock == "wall":
        if start_ns is not None:
            raise CliError(f"--start-ns {start_ns}: only with --clock media (the wall clock stamps frames itself)")
        return None
    if start_ns is None:
        start_ns = time.time_ns()
        log.info("media clock starts at %d ns: pass --start-ns %d to the other sensors of this recording",
                 start_ns, start_ns)
    if start_ns <= 0:
        raise CliError(f"--start-ns {start_ns}: give a positive time in ns UTC (e.g. `date +%s%N`)")
    return start_ns


def bench_device_command(args: argparse.Namespace) -> int:
    from edgepose.device.bench import bench_device
    from edgepose.device.models_bench import bench_models
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.runtime import ModelError

    if args.runs < 1:
        raise CliError("--runs %d: give a positive number of repetitions" % args.runs)
    figures = {"per_crop": {str(crops): bench_device(runs=args.runs, num_crops=crops) for crops in (1, 3)}}
    models = args.models or default_models_dir()
    try:
        figures["cpu_fallback"] = bench_models(models, args.video, frames=60)
    except (ModelError, OSError) as exc:
        figures["cpu_fallback"] = {"skipped": "%s (run `edgepose models fetch` and tools/fetch-test-media.sh)" % exc}
    if args.json:
        print(json.dumps(figures, sort_keys=True))
        return 0
    for crops, stage in sorted(figures["per_crop"].items()):
        print("%s crop(s)/frame: preprocess %.2f ms, postprocess %.2f ms, feedback %.2f ms per crop"
              % (crops, stage["preprocess_ms"], stage["postprocess_ms"], stage["feedback_ms"]))
    for key, value in sorted(figures["cpu_fallback"].items()):
        print("cpu fallback %s: %s" % (key, value))
    return 0
