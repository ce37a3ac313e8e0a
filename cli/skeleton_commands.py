"""`edgepose bench skeleton`: the skeleton model's time per person."""
import json

from .core_commands import bench_subparsers


def register(subparsers) -> None:
    skeleton = bench_subparsers(subparsers).add_parser("skeleton", help="skeleton model time per person")
    skeleton.add_argument("--persons", type=int, default=6, help="persons per frame (default 6)")
    skeleton.add_argument("--frames", type=int, default=60, help="frames timed (default 60)")
    skeleton.add_argument("--iterations", type=int, default=5, help="LM iterations at most (default 5)")
    skeleton.add_argument("--solver", choices=("numpy", "gtsam"), default="numpy",
                          help="compiled Gauss-Newton (numba; the default, as the backend) or gtsam (the reference)")
    skeleton.add_argument("--json", action="store_true", help="print JSON")
    skeleton.set_defaults(func=bench_skeleton)


def bench_skeleton(args) -> int:
    from .errors import CliError
    if args.persons < 1 or args.frames < 1 or args.iterations < 1:
        raise CliError("--persons, --frames and --iterations must be >= 1")
    try:
        from edgepose.backend import skeleton_bench
        result = skeleton_bench.run(persons=args.persons, frames=args.frames, iterations=args.iterations,
                                     solver=args.solver)
    except ImportError as error:
        raise CliError(str(error))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("skeleton model: %(ms_per_person).3f ms per person (CPU %(cpu_ms_per_person).3f ms), "
              "%(ms_per_frame).3f ms per frame of %(persons)d persons (median of %(frames)d frames); "
              "MPJPE %(mpjpe_input_mm).1f -> %(mpjpe_fit_mm).1f mm" % result)
    return 0
