"""`edgepose eval`: metrics of replay or demo outputs against a ground truth (the simulator's or actorsGT.mat);
`edgepose bench sim`: the simulated pose net's raw 2D accuracy (paper Table II's JDR); `edgepose demo`: the
closed loop on simulated sensors with a report; `edgepose tune-feedback`: the feedback gain search;
`edgepose sim detections`: a simulated recording (calibration, OpenPose JSON, ground truth) for replay and eval."""
import json
import math
import os
import signal
import sys

from .backend_commands import LAYOUTS, load_recording
from .core_commands import bench_subparsers, positive, seed
from .errors import CliError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="metrics of replay/demo 3D poses against a ground truth",
        description="MPJPE per joint class, recall and PCP against a simulator ground truth (.npz), or the "
                    "Campus/Shelf PCP protocol against actorsGT.mat.")
    parser.add_argument("poses", help="JSON lines from replay or demo: one object per frame")
    truth = parser.add_mutually_exclusive_group(required=True)
    truth.add_argument("--sim-gt", metavar="NPZ", help="simulator ground truth written by the demo")
    truth.add_argument("--actors-gt", metavar="MAT", help="Campus/Shelf actorsGT.mat")
    parser.add_argument("--dataset", choices=["shelf", "campus"], default="shelf",
                        help="COCO-17 -> 14-joint head rule for --actors-gt (default shelf)")
    parser.add_argument("--frames", action="append", metavar="FIRST:LAST",
                        help="ground-truth frames to evaluate, inclusive, repeatable (Shelf 300:600; Campus "
                             "350:470 and 650:750); default: every frame with an actor")
    parser.add_argument("--by-time", action="store_true",
                        help="take each pose's frame from its time: round(t x the ground truth's fps) "
                             "(for outputs whose 'frame' counts frame sets; --sim-gt only)")
    parser.add_argument("--frame-offset", type=int, default=0,
                        help="pose frame f is ground-truth frame f + OFFSET (default 0)")
    parser.add_argument("--actors", default="1,2,3", help="actors (1-based) the PCP average is over (default 1,2,3)")
    parser.add_argument("--match-m", type=positive(float, "--match-m"), default=0.5,
                        help="gate for matching poses to simulated persons, metres (default 0.5)")
    parser.add_argument("--baseline", action="store_true",
                        help="also the plain per-frame baseline (greedy epipolar association + depth-weighted DLT, "
                             "no tracking) on the same detections, beside the poses' figures, and their ratio "
                             "(needs --calibration and --openpose or --voxelpose-pickle)")
    parser.add_argument("--calibration", help="calibration of the detections (with --baseline)")
    detections = parser.add_mutually_exclusive_group()
    detections.add_argument("--openpose", metavar="DIR", help="the detections as OpenPose JSON folders (as replay)")
    detections.add_argument("--voxelpose-pickle", metavar="FILE", help="the detections as a VoxelPose pickle")
    parser.add_argument("--layout", choices=LAYOUTS, help="OpenPose joint layout (with --openpose)")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    parser.set_defaults(func=evaluate)

    sim = bench_subparsers(subparsers).add_parser(
        "sim", help="raw JDR and pixel error of the simulated pose net on ground-truth crops",
        description="Runs the simulated pose net on ground-truth crops of every camera of a rig, decodes the "
                    "heatmaps with the device's post-processing and prints JDR (half head size) and mean "
                    "pixel error per joint class.")
    sim.add_argument("--rig", choices=["h36m", "shelf", "lab16"], default="h36m", help="camera rig (default h36m)")
    sim.add_argument("--persons", type=int, default=1, help="persons in the scene (default 1)")
    sim.add_argument("--seconds", type=float, default=20.0, help="scene length (default 20)")
    sim.add_argument("--seed", type=seed, default=0, help="scene seed (default 0)")
    sim.add_argument("--json", action="store_true", help="print JSON")
    sim.set_defaults(func=bench_sim)
    register_demo(subparsers)
    register_sim(subparsers)


def _frame_ranges(values):
    ranges = []
    for value in values or []:
        try:
            first, last = (int(v) for v in value.split(":"))
        except ValueError:
            raise CliError("--frames %r: use FIRST:LAST, e.g. 300:600" % value)
        if last < first:
            raise CliError("--frames %r: LAST must not be before FIRST" % value)
        ranges.append((first, last))
    return ranges


def _actors(value):
    try:
        actors = [int(a) - 1 for a in value.split(",")]
    except ValueError:
        actors = [-1]
    if min(actors) < 0:
        raise CliError("--actors %r: use 1-based actor numbers separated by commas, e.g. 1,2,3" % value)
    return actors


def _number(value, scale=1.0) -> str:
    return "-" if value is None else "%.1f" % (scale * value)


def _table(result) -> str:
    lines = ["frames: %d" % result["frames"]]
    if "mpjpe_mm" in result:
        lines.append("recall: %.1f %%" % (100.0 * result["recall"]))
        lines.append("false positives per frame: %.3f" % result["false_positives_per_frame"])
        if "identity_switches" in result:
            lines.append("identity switches: %d" % result["identity_switches"])
        if "nees" in result:
            lines.append("NEES (per degree of freedom, 1 = honest): %s over %d joints"
                         % ("-" if result["nees"] is None else "%.2f" % result["nees"], result["nees_joints"]))
        lines.append("MPJPE (mm)  " + "  ".join("%s %s" % (k, _number(v)) for k, v in result["mpjpe_mm"].items()))
    pcp = result["pcp"]
    lines.append("PCP (%)     " + "  ".join("actor%d %s" % (i + 1, _number(v, 100.0))
                                            for i, v in enumerate(pcp["per_actor"]))
                 + "  average %s" % _number(pcp["average"], 100.0))
    lines.append("PCP parts   " + "  ".join("%s %s" % (k, "/".join(_number(x, 100.0) for x in v))
                                            for k, v in pcp["per_group"].items()))
    if result.get("frames_without_poses"):
        lines.append("frames without poses (counted wrong): %d" % result["frames_without_poses"])
    return "\n".join(lines)


def _comparison(ours, baseline) -> str:
    """Our figures beside the baseline's and their ratio."""
    rows = []
    if "mpjpe_mm" in ours:
        rows += [("MPJPE average (mm)", ours["mpjpe_mm"]["average"], baseline["mpjpe_mm"]["average"], "%.1f"),
                 ("recall (%)", 100.0 * ours["recall"], 100.0 * baseline["recall"], "%.1f"),
                 ("false positives per frame", ours["false_positives_per_frame"],
                  baseline["false_positives_per_frame"], "%.3f")]
    average = [None if r["pcp"]["average"] is None else 100.0 * r["pcp"]["average"] for r in (ours, baseline)]
    rows.append(("PCP average (%)", average[0], average[1], "%.1f"))
    lines = ["%-28s %10s %10s %8s" % ("", "poses", "baseline", "ratio")]
    for name, a, b, fmt in rows:
        ratio = "%.2f" % (a / b) if a is not None and b else "-"
        lines.append("%-28s %10s %10s %8s" % (name, "-" if a is None else fmt % a, "-" if b is None else fmt % b,
                                              ratio))
    return "\n".join(lines)


def _baseline_poses(args):
    """The baseline's poses per frame on the detections of --openpose/--voxelpose-pickle."""
    from edgepose.backend.baseline import baseline_poses
    from edgepose.proto.calibration import load_calibration
    from edgepose.proto.config import parse_backend_config

    if not args.calibration or not (args.openpose or args.voxelpose_pickle):
        raise CliError("--baseline needs --calibration and the detections: --openpose DIR --layout L or "
                       "--voxelpose-pickle FILE")
    cameras = load_calibration(args.calibration)
    return baseline_poses(cameras, load_recording(args, cameras, parse_backend_config("{}")))


def _ratio(ours, theirs):
    return ours / theirs if ours is not None and theirs else None


def evaluate(args) -> int:
    from edgepose.backend import evaluate as ev
    from edgepose.backend.actors_gt import ActorsGTError, load_actors_gt
    from edgepose.sim.scene import Scene

    actors = _actors(args.actors)
    frame_ranges = _frame_ranges(args.frames)
    baseline = None
    try:
        if args.sim_gt:
            if args.frames or args.frame_offset:
                raise CliError("--frames and --frame-offset apply to --actors-gt only")
            scene = Scene.load(args.sim_gt)
            frames = ev.read_frames_jsonl(args.poses, fps=scene.fps if args.by_time else None)
            poses = {f: p.joints for f, p in frames.items()}
            ids = {f: p.ids for f, p in frames.items()}
            known_ids = all((p.ids >= 0).all() for p in frames.values())
            result = ev.evaluate_scene(poses, scene.joints, match_m=args.match_m, actors=actors,
                                       ids=ids if known_ids else None, cov={f: p.cov for f, p in frames.items()})
            if args.baseline:
                baseline = ev.evaluate_scene(_baseline_poses(args), scene.joints, match_m=args.match_m,
                                             actors=actors)
                result = dict(result, baseline=baseline, mpjpe_ratio_to_baseline=_ratio(
                    result["mpjpe_mm"]["average"], baseline["mpjpe_mm"]["average"]))
        else:
            if args.by_time:
                raise CliError("--by-time applies to --sim-gt only (actorsGT.mat has no frame rate)")
            actors_gt = load_actors_gt(args.actors_gt)
            options = dict(dataset=args.dataset, frame_ranges=frame_ranges, frame_offset=args.frame_offset,
                           actors=actors)
            result = ev.evaluate_actors(ev.read_poses_jsonl(args.poses), actors_gt, **options)
            if args.baseline:
                baseline = ev.evaluate_actors(_baseline_poses(args), actors_gt, **options)
                result = dict(result, baseline=baseline, pcp_ratio_to_baseline=_ratio(
                    result["pcp"]["average"], baseline["pcp"]["average"]))
    except (ev.EvaluationError, ActorsGTError, ValueError) as error:
        raise CliError(str(error))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(_table(result))
        if baseline is not None:
            print("\nbaseline (per-frame greedy association + depth-weighted DLT, no tracking):")
            print(_table(baseline))
            print()
            print(_comparison(result, baseline))
    return 0


def bench_sim(args) -> int:
    from edgepose.sim.sensor_bench import raw_accuracy

    if args.persons < 1:
        raise CliError("--persons must be >= 1")
    try:
        result = raw_accuracy(args.rig, persons=args.persons, seconds=args.seconds, seed=args.seed)
    except ValueError as error:   # a --seconds that makes no frame, or is not finite
        raise CliError("--seconds: %s" % error)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print("rig %(rig)s, %(persons)d persons: %(crops)d crops, %(ms_per_crop).1f ms per crop, "
          "%(occluded)0.1f %% of joints occluded" % dict(result, occluded=100.0 * result["occluded_fraction"]))
    print("JDR (%)          " + "  ".join("%s %s" % (k, _number(v, 100.0)) for k, v in result["jdr"].items()))
    print("mean error (px)  " + "  ".join("%s %s" % (k, _number(v)) for k, v in result["mean_error_px"].items()))
    return 0


def _add_scene_options(parser, seconds: float) -> None:
    parser.add_argument("--rig", choices=["h36m", "shelf", "lab16"], default="h36m", help="camera rig (default h36m)")
    parser.add_argument("--persons", type=positive(int, "--persons"), default=1,
                        help="persons in the scene (default 1, as in H3.6M)")
    parser.add_argument("--seconds", type=positive(float, "--seconds"), default=seconds,
                        help="scene length of each run (default %g)" % seconds)
    parser.add_argument("--fps", type=positive(float, "--fps"), default=15.0, help="camera frame rate (default 15)")
    parser.add_argument("--seed", type=seed, default=0, help="scene seed (default 0)")
    parser.add_argument("--sim-time", action="store_true",
                        help="run the closed loop in simulated time in one process (the same sensor pipelines, "
                             "backend and messages, delays modelled): deterministic, and it never falls behind "
                             "real time however busy the machine")


def register_demo(subparsers) -> None:
    demo = subparsers.add_parser(
        "demo", help="the closed loop on simulated sensors, with and without feedback, and a report",
        description="Starts the backend and one simulated sensor process per camera on loopback, runs the "
                    "closed loop, repeats without feedback on the same scene, and prints 2D JDR and 3D MPJPE per "
                    "joint class, latency and bytes on the wire; writes report.json, report.md and plots.")
    _add_scene_options(demo, 25.0)
    demo.add_argument("--alpha", type=float, default=0.056, help="additive feedback gain (default 0.056)")
    demo.add_argument("--beta", type=float, default=0.876, help="multiplicative feedback gain (default 0.876)")
    demo.add_argument("--out", default=os.path.join("out", "demo"), help="report folder (default out/demo)")
    demo.add_argument("--ablation", action="store_true",
                      help="also the paper's ablation (Table V): raw triangulation, isotropic covariances, "
                           "additive or multiplicative feedback only")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(func=demo_command)

    tune = subparsers.add_parser(
        "tune-feedback", help="search the feedback gains alpha, beta for the lowest MPJPE (hyperopt)",
        description="Runs short closed loops on the simulator with gains proposed by hyperopt's TPE and "
                    "prints the pair with the lowest average 3D MPJPE, and the MPJPE without feedback.")
    _add_scene_options(tune, 8.0)
    tune.add_argument("--trials", type=positive(int, "--trials"), default=12, help="closed-loop runs (default 12)")
    tune.add_argument("--json", action="store_true", help="print the trials and the best pair as JSON")
    tune.set_defaults(func=tune_command)


def _gains(alpha, beta):
    if not (alpha >= 0 and beta >= 0 and alpha + beta < 1):
        raise CliError("--alpha %r --beta %r: need alpha, beta >= 0 and alpha + beta < 1 (paper eq. 5)" % (alpha, beta))


def _scene_spec(args):
    """The SceneSpec of the scene options, or a CliError when --seconds at --fps makes no frame."""
    from edgepose.sim.demo import SceneSpec
    from edgepose.sim.scene import frame_count

    try:
        frame_count(args.seconds, args.fps)
    except ValueError as error:
        raise CliError("--seconds, --fps: %s" % error)
    return SceneSpec(args.rig, args.persons, args.seconds, args.fps, args.seed)


def _interrupt(signum, _frame) -> None:
    raise KeyboardInterrupt("signal %d" % signum)


def demo_command(args) -> int:
    from edgepose.sim.demo import DemoError, LoopOptions
    from edgepose.sim.demo_main import demo, table

    _gains(args.alpha, args.beta)
    spec = _scene_spec(args)
    command = "edgepose demo " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["demo"] else "edgepose demo"
    signal.signal(signal.SIGTERM, _interrupt)   # SIGTERM stops every child as SIGINT does
    try:
        report = demo(spec, LoopOptions(alpha=args.alpha, beta=args.beta), args.out, args.ablation, command,
                      sim_time=args.sim_time)
    except DemoError as error:
        raise CliError(str(error))
    for warning in report["verdict"]["warnings"]:
        print("edgepose demo: WARNING: %s" % warning, file=sys.stderr)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(table(report))
        print("report: %s" % ", ".join(report["files"]))
    return 0


def tune_command(args) -> int:
    from edgepose.sim.demo import DemoError
    from edgepose.sim.tune import tune_gains

    spec = _scene_spec(args)
    try:
        result = tune_gains(spec, trials=args.trials, sim_time=args.sim_time)
    except DemoError as error:
        raise CliError(str(error))
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for t in result["trials"]:
            print("alpha %.3f beta %.3f: MPJPE %s mm" % (t["alpha"], t["beta"], _number(t["mpjpe_mm"])))
        print("best: alpha %.3f beta %.3f (MPJPE %s mm; without feedback %s mm)"
              % (result["alpha"], result["beta"], _number(result["mpjpe_mm"]),
                 _number(result["without_feedback_mpjpe_mm"])))
    return 0


SIM_RIGS = ["h36m", "shelf", "lab16", "large_room", "site64", "corridor"]  # edgepose.sim.rigs.RIG_NAMES, without numpy here


def register_sim(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="simulated recordings to run replay and eval on",
                                description="Simulated recordings with a ground truth, in the formats of real ones.")
    commands = sim.add_subparsers(dest="sim_command", metavar="COMMAND")
    commands.required = True
    det = commands.add_parser(
        "detections", help="a simulated multi-camera recording of 2D detections with realistic errors",
        description="Simulates persons walking in a rig's area and writes what an OpenPose/HRNet-like detector "
                    "would report in every camera: OUT/calibration.toml, OUT/pose/<camera>_json/"
                    "<camera>_000000000123_keypoints.json (COCO-17: replay --layout coco17), OUT/gt.npz "
                    "(eval --sim-gt) and OUT/sim.json. The errors (noise growing with depth, occlusion, "
                    "left/right swaps, missing joints and persons, false positives) are those of "
                    "edgepose.sim.detection_model.DetectionErrors.")
    where = det.add_mutually_exclusive_group()
    where.add_argument("--rig", choices=SIM_RIGS, help="camera rig (default large_room)")
    where.add_argument("--calibration", metavar="FILE",
                       help="simulate your own cameras instead (TOML, JSON/YAML, Shelf/Campus; z up, floor z = 0)")
    det.add_argument("--area", metavar="X0,Y0,X1,Y1",
                     help="floor area the persons walk in, metres (with --calibration; default the rig's)")
    det.add_argument("--persons", type=positive(int, "--persons"), default=6, help="persons (default 6)")
    det.add_argument("--seconds", type=positive(float, "--seconds"), default=10.0, help="length (default 10)")
    det.add_argument("--fps", type=positive(float, "--fps"), default=30.0, help="frame rate (default 30)")
    det.add_argument("--seed", type=seed, default=0, help="seed of the scene and the errors (default 0)")
    det.add_argument("--out", required=True, help="folder to write the recording into (must not hold one)")
    errors = det.add_mutually_exclusive_group()
    errors.add_argument("--clean", action="store_true", help="no detection errors (exact projections, conf 1)")
    errors.add_argument("--errors", metavar="YAML",
                        help="a YAML file mapping DetectionErrors fields to override, e.g. a line 'swap_rate: 0.02'")
    det.add_argument("--stats", action="store_true",
                     help="also measure the written detections' error rates against the truth and print them")
    det.add_argument("--json", action="store_true", help="print the summary as JSON")
    det.set_defaults(func=sim_detections_command)


def check_floor(persons: int, floor: str, area) -> None:
    """demo.check_floor as a CliError: more persons than the floor holds make a NaN ground truth."""
    from edgepose.sim.demo import DemoError
    from edgepose.sim.demo import check_floor as check

    try:
        check(persons, floor, area)
    except DemoError as error:
        raise CliError(str(error))


def output_folder(out: str) -> None:
    """Make --out and prove it writable before simulating, or a CliError naming it (not a traceback after)."""
    from edgepose.sim.demo import DemoError
    from edgepose.sim.demo_main import check_output_folder

    try:
        check_output_folder(out)
    except DemoError as error:
        raise CliError(str(error))


def _detection_errors(args):
    from edgepose.sim.detection_model import DetectionErrors

    if args.clean:
        return DetectionErrors.clean()
    if not args.errors:
        return DetectionErrors()
    import yaml
    from edgepose.proto import yaml_text

    try:
        with open(args.errors) as f:
            values = yaml.safe_load(f) or {}
    except OSError as error:
        raise CliError("--errors %s: cannot read the file (%s); give a YAML file of DetectionErrors fields, "
                       "such as one with the line 'swap_rate: 0.02'" % (args.errors, error.strerror or error))
    except yaml.YAMLError as error:
        raise CliError("--errors %s: not valid YAML%s" % (args.errors, yaml_text.error_text(error)))
    if not isinstance(values, dict):
        raise CliError("--errors %s: must be a mapping of DetectionErrors fields to numbers, got %r"
                       % (args.errors, values))
    try:
        return DetectionErrors.from_dict(values, source=args.errors)
    except (TypeError, ValueError) as error:
        raise CliError(str(error))


def _sim_rig(args):
    """The rig to simulate: a named one, or the cameras of --calibration with --area."""
    from edgepose.proto.calibration import CalibrationError, load_calibration
    from edgepose.proto.camera import CameraRig
    from edgepose.sim.rigs import Rig, make_rig

    if not args.calibration:
        if args.area:
            raise CliError("--area applies to --calibration only (a named rig has its own area)")
        return make_rig(args.rig or "large_room")
    if not args.area:
        raise CliError("--calibration needs --area X0,Y0,X1,Y1: the floor area (metres) the persons walk in")
    try:
        area = tuple(float(v) for v in args.area.split(","))
    except ValueError:
        area = ()
    if len(area) != 4 or not all(map(math.isfinite, area)) or not (area[0] < area[2] and area[1] < area[3]):
        raise CliError("--area %r: use X0,Y0,X1,Y1 in metres with X0 < X1 and Y0 < Y1, e.g. -2,-1,0.5,1"
                       % args.area)
    try:
        cameras = CameraRig(load_calibration(args.calibration))
    except (CalibrationError, ValueError) as error:
        raise CliError(str(error))
    return Rig(os.path.basename(args.calibration), cameras, area)


def sim_detections_command(args) -> int:
    from edgepose.sim.detection_model import simulate_detections
    from edgepose.sim.recording import LAYOUT, write_recording
    from edgepose.sim.scene import simulate

    if os.path.exists(os.path.join(args.out, "pose")):
        raise CliError("--out %s already holds a recording (%s): remove it or choose another folder"
                       % (args.out, os.path.join(args.out, "pose")))
    errors = _detection_errors(args)
    rig = _sim_rig(args)
    check_floor(args.persons, "--area" if args.calibration else "the %s rig's floor" % rig.name, rig.area)
    output_folder(args.out)
    try:
        scene = simulate(rig.area, persons=args.persons, seconds=args.seconds, fps=args.fps, seed=args.seed)
    except ValueError as error:
        raise CliError(str(error))
    detections = simulate_detections(rig.cameras, scene, errors, seed=args.seed)
    info = {"rig": rig.name, "area": list(rig.area), "persons": args.persons, "seconds": args.seconds,
            "fps": args.fps, "seed": args.seed, "layout": LAYOUT, "errors": errors.to_dict()}
    calibration, pose, truth = write_recording(args.out, rig.cameras, scene, detections, info)
    summary = dict(info, frames=len(scene.joints), cameras=len(rig.cameras), calibration=calibration, pose=pose,
                   ground_truth=truth)
    if args.stats:
        from edgepose.sim.detection_stats import measure

        frames = [{cam.name: d.frame(t) for cam, d in zip(rig.cameras, detections)} for t in range(len(scene.joints))]
        summary["measured"] = measure(frames, rig.cameras, scene)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print("%d cameras x %d frames of %d persons (rig %s, seed %d, %s errors) -> %s"
          % (len(rig.cameras), len(scene.joints), args.persons, rig.name, args.seed,
             "no" if args.clean else "realistic", args.out))
    print("replay: edgepose replay --calibration %s --openpose %s --layout %s --fps %g --out poses.jsonl"
          % (calibration, pose, LAYOUT, args.fps))
    print("eval:   edgepose eval poses.jsonl --sim-gt %s" % truth)
    if args.stats:
        m = summary["measured"]
        print("measured: %.3f false positives per view-frame, person miss %.3f, joint miss body %.3f face %.3f "
              "hidden %.3f, swaps %.4f, hidden joints %.2f, mean conf %.2f"
              % (m["false_positives_per_view_frame"], m["person_miss_rate"], m["joint_miss_rate"]["body"],
                 m["joint_miss_rate"]["face"], m["joint_miss_rate"]["hidden"], m["swap_rate"], m["hidden_share"],
                 m["conf_mean"]))
        print("sigma / size by confidence: " + "  ".join(
            "%.2f-%.2f %.4f (gross %.3f)" % (b["conf"][0], b["conf"][1], b["sigma_rel"], b["gross"])
            for b in m["by_conf"] if b["n"]))
        print("median error by depth: " + "  ".join(
            "%g-%g m %.0f mm" % (b["depth_m"][0], b["depth_m"][1], b["median_error_mm"]) for b in m["by_depth"]))
    return 0
