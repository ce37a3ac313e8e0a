"""`edgepose zones split / merge / play` and `edgepose bench zones`: a site past one machine, one backend per
zone and a merger (docs/zones.md)."""
import json
import os
import sys

from .backend_commands import LAYOUTS
from .core_commands import bench_subparsers, seed
from .errors import CliError
from .sim_commands import output_folder
from .view_commands import connect_endpoint


def register(subparsers) -> None:
    zones = subparsers.add_parser("zones", help="a site split into zones: one backend per zone and a merger")
    commands = zones.add_subparsers(dest="zones_command", metavar="ACTION")
    commands.required = True
    split = commands.add_parser(
        "split", help="split a calibration into zones by camera overlap; write one backend config per zone",
        description="Groups the cameras into connected zones of overlapping views (recursive spectral bisection "
                    "of the overlap graph, backend/zones.py), shares the border cameras between neighbouring "
                    "zones, and writes OUT/zone<k>/{calibration.toml,backend.yaml}, OUT/merger.yaml, the "
                    "sensors' endpoints OUT/sensors.yaml and the manifest OUT/zones.yaml.")
    split.add_argument("--calibration", required=True, help="the site's calibration (TOML, JSON/YAML, Shelf/Campus)")
    split.add_argument("--zones", type=int, required=True, help="number of zones (backends)")
    split.add_argument("--out", required=True, help="folder to write the split into (must not hold one)")
    split.add_argument("--config", help="base backend YAML every zone config starts from (its association depth "
                       "range and volume_m also bound the overlap test; default: the built-in defaults)")
    split.add_argument("--share-ratio", type=float, default=0.5, help="a camera is shared with a neighbouring "
                       "zone when it overlaps that zone at least this much relative to its own (default 0.5)")
    split.add_argument("--min-shared", type=int, default=2, help="border cameras shared each way between two "
                       "neighbouring zones at least (default 2)")
    split.add_argument("--balance-slack", type=float, default=0.0, help="a cut may move this fraction of the "
                       "cameras off the balanced split for a smaller normalised cut (default 0: balanced)")
    split.add_argument("--base-port", type=int, default=5600, help="zone k binds frames/feedback/skeletons on "
                       "BASE+10(k-1)+0/1/2 (default 5600)")
    split.add_argument("--merger-port", type=int, default=5557, help="the merger's Skeletons3D port (default 5557, "
                       "the backend's: consumers connect as to one backend)")
    split.add_argument("--hosts", default="127.0.0.1", help="zone backend hosts the merger connects to: one for all "
                       "or one per zone, comma-separated (default 127.0.0.1)")
    split.add_argument("--json", action="store_true", help="print the manifest as JSON")
    split.set_defaults(func=split_command)

    merge = commands.add_parser(
        "merge", help="the merger: the zones' Skeletons3D -> one Skeletons3D of the site with global ids",
        description="Subscribes to every zone backend's Skeletons3D, pairs the persons the zones see in their "
                    "overlap, hands persons over at the borders with one global id and publishes the site's "
                    "Skeletons3D (each person once) until SIGINT/SIGTERM.")
    merge.add_argument("--config", required=True, help="merger YAML (OUT/merger.yaml of `edgepose zones split`)")
    merge.add_argument("--recorded", nargs="+", metavar="JSONL", help="merge the zones' recorded outputs instead "
                       "(`edgepose replay --out` or output.jsonl of each zone, in the config's zone order); with --out")
    merge.add_argument("--out", help="with --recorded: the merged JSON lines file")
    merge.add_argument("--json", action="store_true", help="print the final counts and latencies as JSON")
    merge.set_defaults(func=merge_command)

    play = commands.add_parser(
        "play", help="a recording's cameras as live sensors of a zone split (border cameras to both zones)",
        description="Pushes each camera's recorded detections as Frame2D at the recording's frame rate, stamped "
                    "with the wall clock, to every zone backend whose calibration holds the camera.")
    play.add_argument("--split", required=True, metavar="DIR", help="the folder of `edgepose zones split`")
    play.add_argument("--openpose", required=True, metavar="DIR", help="OpenPose JSON folders, as for replay")
    play.add_argument("--layout", choices=LAYOUTS, required=True, help="OpenPose joint layout")
    play.add_argument("--fps", type=float, required=True, help="frame rate of the recording")
    play.add_argument("--secret-key", help="the sensors' NAME.key_secret (curve mode; in the zones' allow-lists)")
    play.add_argument("--server-key", help="the zone backends' public NAME.key (curve mode)")
    play.add_argument("--json", action="store_true", help="print the run's clock and counts as JSON")
    play.set_defaults(func=play_command)

    bench = bench_subparsers(subparsers).add_parser(
        "zones", help="hand-over across zones end to end: sim -> split -> one backend per zone -> merger",
        description="Simulates persons in the 8 x 48 m corridor rig and splits it into zones; then (replayed) "
                    "one `edgepose replay` per zone and `edgepose zones merge --recorded`, and (live) one "
                    "`edgepose backend run` per zone and `edgepose zones merge` as processes on loopback with the "
                    "detections played to them in real time. Reports duplicate persons, identity changes per "
                    "border crossing and (live) the merger's added latency, beside the zones' own outputs "
                    "taken together without a merger.")
    bench.add_argument("--zones", type=int, default=3, help="zones (default 3)")
    bench.add_argument("--persons", type=int, default=10, help="persons (default 10)")
    bench.add_argument("--seconds", type=float, default=60.0, help="length, played in real time (default 60)")
    bench.add_argument("--fps", type=float, default=15.0, help="frame rate (default 15)")
    bench.add_argument("--seed", type=seed, default=0, help="scene and detection seed (default 0)")
    bench.add_argument("--out", help="keep the recording, split, logs and outputs here (default: a temporary folder)")
    bench.add_argument("--no-live", action="store_true", help="only the replayed run (`edgepose replay` per zone, "
                       "`edgepose zones merge --recorded`), not the live processes")
    bench.add_argument("--json", action="store_true", help="print JSON")
    bench.set_defaults(func=bench_zones_command)


def split_command(args) -> int:
    from edgepose.backend.overlap import camera_overlap
    from edgepose.backend.zone_configs import write_split
    from edgepose.backend.zones import severed_overlap, split_zones
    from edgepose.proto import yaml_text
    from edgepose.proto.calibration import CalibrationError, load_calibration
    from edgepose.proto.camera import CameraRig
    from edgepose.proto.config import ConfigError, load_backend_config, parse_backend_config
    try:
        cameras = load_calibration(args.calibration)
        if args.config:
            effective = load_backend_config(args.config)
            with open(args.config, encoding="utf-8") as handle:
                base = yaml_text.load(handle.read()) or {}
        else:
            effective, base = parse_backend_config("{}"), {}
        association = effective["association"]
        rig = CameraRig(cameras)
        zones = split_zones(rig, args.zones, min_depth_m=association["min_depth_m"],
                            max_depth_m=association["max_depth_m"], volume_m=association["volume_m"],
                            share_ratio=args.share_ratio, min_shared=args.min_shared,
                            balance_slack=args.balance_slack)
        overlap = camera_overlap(rig, association["min_depth_m"], association["max_depth_m"],
                                 association["volume_m"])
        manifest = write_split(args.out, cameras, zones, base, effective, base_port=args.base_port,
                               merger_port=args.merger_port, hosts=[h.strip() for h in args.hosts.split(",")],
                               severed_pairs=severed_overlap(zones, overlap))
    except (CalibrationError, ConfigError, ValueError, OSError) as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(manifest, indent=1))
        return 0
    for zone in manifest["zones"]:
        print("%s: %d cameras (%d own, shared %s) -> %s; frames on %s" % (
            zone["name"], len(zone["cameras"]), len(zone["own"]),
            ", ".join("%s of %s" % item for item in zone["shared"].items()) or "none",
            os.path.join(args.out, zone["config"]), zone["endpoints"]["frames"]))
    print("overlapping camera pairs in no zone: %d; merger: edgepose zones merge --config %s"
          % (manifest["severed_overlap_pairs"], os.path.join(args.out, "merger.yaml")))
    shared = {name for zone in manifest["zones"] for name in zone["shared"]}
    border = [camera.name for camera in cameras if camera.name in shared]
    print("sensor configs: sender.endpoints and feedback.endpoints of every camera in %s (border cameras, to "
          "each of their zones: %s)" % (os.path.join(args.out, manifest["sensors"]), ", ".join(border) or "none"))
    return 0


def merge_command(args) -> int:
    from edgepose.backend.merger_config import load_merger_config
    from edgepose.backend.merger_service import run_merger
    from edgepose.proto.config import ConfigError
    from edgepose.proto.keys import KeyFileError
    if bool(args.recorded) != bool(args.out):
        raise CliError("--recorded and --out go together: the zones' recorded outputs and the merged file")
    try:
        config = load_merger_config(args.config)
        summary = merge_recorded_command(config, args.recorded, args.out) if args.recorded else run_merger(config)
    except (ConfigError, KeyFileError, ValueError) as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(summary), flush=True)
    elif args.recorded:
        print("merge: %(sets)d sets, %(persons)d persons in total, %(global_ids)d global ids -> %(out)s" % summary,
              file=sys.stderr)
    return 0


def merge_recorded_command(config, paths, out):
    """The merger over recorded zone outputs, written to `out`; returns its counts."""
    from edgepose.backend.jsonl import JsonlWriter
    from edgepose.backend.merger_service import merge_recorded, skeletons_from_jsonl
    outputs = [skeletons_from_jsonl(path) for path in paths]
    writer = JsonlWriter(out)
    sets = persons = 0
    ids = set()
    try:
        for merged in merge_recorded(config, outputs):
            writer.write(merged)
            sets, persons = sets + 1, persons + len(merged.ids)
            ids.update(merged.ids.tolist())
    finally:
        writer.close()
    return {"sets": sets, "persons": persons, "global_ids": len(ids), "out": out}


def play_command(args) -> int:
    import yaml
    from edgepose.backend.detections import DetectionsError, load_openpose
    from edgepose.backend.noise_model import noise_model_from_config
    from edgepose.backend.progress import Progress
    from edgepose.backend.zone_player import play
    from edgepose.proto import keys, security, yaml_text
    from edgepose.proto.calibration import CalibrationError, load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config
    try:
        with open(os.path.join(args.split, "zones.yaml"), encoding="utf-8") as handle:
            manifest = yaml_text.load(handle.read())
        configs = [load_backend_config(os.path.join(args.split, zone["config"])) for zone in manifest["zones"]]
        cameras = {}
        targets = {}
        for index, config in enumerate(configs):
            for camera in load_calibration(config["calibration"]):
                cameras[camera.name] = camera
                targets.setdefault(camera.name, []).append(index)
        endpoints = [connect_endpoint(config["endpoints"]["frames"], zone["host"])
                     for config, zone in zip(configs, manifest["zones"])]
        recording = load_openpose(args.openpose, args.layout, list(cameras), noise_model_from_config(configs[0]))
        mode = configs[0]["security"]["mode"]
        socket_security = security.load_security(mode, args.secret_key, "zones play", "--secret-key")
        server_key = security.server_public_key(socket_security, args.server_key, "--server-key")
        summary = play(recording, {name: c.size for name, c in cameras.items()}, targets, endpoints, fps=args.fps,
                       socket_security=socket_security, server_key=server_key, progress=Progress("play"))
    except (OSError, KeyError, TypeError) as error:
        raise CliError("--split %s: not a zone split of `edgepose zones split` (%s)" % (args.split, error)) from None
    except (yaml.YAMLError, yaml_text.YamlLimitError) as error:
        raise CliError("--split %s: zones.yaml is not valid YAML%s" % (args.split, yaml_text.error_text(error))) from None
    except (CalibrationError, ConfigError, DetectionsError, keys.KeyFileError, ValueError) as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(summary))
    else:
        print("play: %(frames)d frames, %(sent)d Frame2D sent, %(dropped)d dropped, behind on %(frames_behind)d"
              % summary, file=sys.stderr)
    return 0


def bench_zones_command(args) -> int:
    from edgepose.sim import zones_bench
    for name, value in (("--zones", args.zones), ("--persons", args.persons)):
        if value < 1:
            raise CliError("%s %d: give a positive number" % (name, value))
    if not args.seconds > 0 or not args.fps > 0:
        raise CliError("--seconds and --fps must be positive, got %g and %g" % (args.seconds, args.fps))
    if args.out:
        output_folder(args.out)
    try:
        result = zones_bench.run(zones=args.zones, persons=args.persons, seconds=args.seconds, fps=args.fps,
                                 seed=args.seed, out=args.out, live=not args.no_live)
    except (ValueError, RuntimeError) as error:
        raise CliError(str(error)) from None
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(zones_bench.format_result(result))
    return 0
