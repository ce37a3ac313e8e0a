"""`edgepose export`: 3D skeletons (JSON lines) as TRC, C3D or CSV for OpenSim, Pose2Sim and analysis tools."""
import json
import math


def register(subparsers) -> None:
    export = subparsers.add_parser(
        "export", help="3D skeletons as TRC (OpenSim), C3D or CSV",
        description="Write the 3D skeletons of a replay or service JSONL as TRC (OpenSim / Pose2Sim: metres, Y up, "
                    "one file per person), C3D (metres, Z up, one file per person) or CSV (one long table).")
    export.add_argument("poses", help="JSON lines from `edgepose replay --out` or the service's output.jsonl")
    export.add_argument("--format", required=True, choices=("trc", "c3d", "csv"), help="file format")
    export.add_argument("--out", required=True,
                        help="output file; with several persons TRC and C3D write OUT_person<ID>.<ext> beside it")
    export.add_argument("--fps", type=float, default=0.0, help="frame rate (default: from the frames' times)")
    export.add_argument("--person", type=int, default=-1, help="only this person id (default: every person)")
    export.add_argument("--up", choices=("y", "z"), default="y",
                        help="TRC vertical axis: y as OpenSim expects (default), or z as the world frame")
    export.add_argument("--json", action="store_true", help="print the files written as JSON")
    export.set_defaults(func=run_export)


def run_export(args) -> int:
    from edgepose.backend.export import ExportError, export

    from .errors import CliError
    if not (args.fps == 0 or 0 < args.fps < math.inf):
        raise CliError("--fps must be a finite frame rate > 0 (or 0: from the frames' times), got %g" % args.fps)
    if args.person < -1:
        raise CliError("--person %d: give a person id >= 0 (or -1, the default: every person)" % args.person)
    try:
        written = export(args.poses, args.out, args.format, fps=args.fps, person=args.person, up=args.up)
    except ExportError as error:
        raise CliError(str(error))
    if args.json:
        print(json.dumps({"files": written}))
    else:
        for path in written:
            print(path)
    return 0
