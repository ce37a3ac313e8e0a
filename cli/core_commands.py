"""`edgepose config check` and `edgepose bench wire`."""
import argparse
import json
import math


def register(subparsers) -> None:
    config = subparsers.add_parser("config", help="validate configs")
    config_sub = config.add_subparsers(dest="config_command", metavar="ACTION")
    config_sub.required = True
    check = config_sub.add_parser("check", help="validate a sensor or backend YAML and print the effective config")
    check.add_argument("file", help="YAML config file")
    check.add_argument("--kind", choices=["sensor", "backend"], help="which config (default: from its keys)")
    check.add_argument("--json", action="store_true", help="print the effective config as JSON")
    check.add_argument("--no-files", action="store_true",
                       help="do not check that the files it names exist (a board's config checked elsewhere)")
    check.set_defaults(func=config_check)
    keys = config_sub.add_parser("keys", help="list every config key with its default and what it does")
    keys.add_argument("--kind", choices=["sensor", "backend"], default="sensor", help="which config (default sensor)")
    keys.set_defaults(func=config_keys)

    wire = bench_subparsers(subparsers).add_parser("wire", help="Frame2D sizes, precision and codec speed")
    wire.add_argument("--json", action="store_true", help="print JSON")
    wire.set_defaults(func=bench_wire)


def bench_subparsers(subparsers):
    """The subparsers of the one `bench` command (made on first use), shared by every module with a benchmark."""
    bench = subparsers.choices.get("bench") or subparsers.add_parser("bench", help="performance figures")
    if not hasattr(bench, "edgepose_subparsers"):
        bench.edgepose_subparsers = bench.add_subparsers(dest="bench_command", metavar="TARGET")
        bench.edgepose_subparsers.required = True
    return bench.edgepose_subparsers


def positive(kind, what: str):
    """An argparse type: `kind` (int or float) of the text, refused unless finite and > 0."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or not 0 < value < math.inf:
            raise argparse.ArgumentTypeError("%s must be a finite positive number, got %r" % (what, text))
        return value
    return parse


def seed(text: str) -> int:
    """An argparse type: a random seed as numpy takes one, an integer from 0 to 2**32 - 1."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value < 2 ** 32:
        raise argparse.ArgumentTypeError("--seed must be an integer from 0 to %d, got %r" % (2 ** 32 - 1, text))
    return value


def endpoint_argument(what: str):
    """An argparse type: a ZeroMQ endpoint as configs take them (`config_schema.endpoint`: a tcp port 1-65535)."""
    from edgepose.proto.config_schema import endpoint

    def parse(text):
        problem = endpoint(text)
        if problem:
            raise argparse.ArgumentTypeError("%s %r: %s" % (what, text, problem))
        return text
    return parse


def config_check(args) -> int:
    from edgepose.proto import config

    from .errors import CliError
    try:
        kind = args.kind or config.detect_kind(args.file)
        loader = config.load_sensor_config if kind == "sensor" else config.load_backend_config
        effective = loader(args.file)
    except config.ConfigError as error:
        raise CliError(str(error))
    if not args.no_files:
        missing = missing_files(kind, effective)
        if missing:
            raise CliError("%s: %s (or pass --no-files to check a config for another machine)"
                           % (args.file, "; ".join("%s: %s does not exist" % pair for pair in missing)))
    print(json.dumps(effective, indent=2) if args.json else "# %s config %s: valid\n%s"
          % (kind, args.file, config.dump_config(effective)), end="" if not args.json else "\n")
    return 0


def missing_files(kind: str, effective: dict) -> list:
    """(key, path) of the input files an effective config names that are not there; key files only where the
    security mode uses them."""
    import os

    from edgepose.proto.config_backend import BACKEND_SCHEMA
    from edgepose.proto.config_schema import input_files
    from edgepose.proto.config_sensor import SENSOR_SCHEMA
    named = input_files(SENSOR_SCHEMA if kind == "sensor" else BACKEND_SCHEMA, effective)
    if effective["security"]["mode"] != "curve":
        named = [(key, path) for key, path in named if not key.startswith("security.")]
    return [(key, path) for key, path in named if not os.path.exists(path)]


def config_keys(args) -> int:
    from edgepose.proto.config_backend import BACKEND_SCHEMA
    from edgepose.proto.config_schema import describe
    from edgepose.proto.config_sensor import SENSOR_SCHEMA
    print("\n".join(describe(SENSOR_SCHEMA if args.kind == "sensor" else BACKEND_SCHEMA)))
    return 0


def bench_wire(args) -> int:
    from edgepose.proto import wire_bench
    result = wire_bench.run()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("Frame2D bytes: 1 person %(1)s, 6 persons %(6)s" % result["frame2d_bytes"])
        print("1080p tall person: %d bytes; %d B/s per person at 30 Hz"
              % (result["frame2d_bytes_1080p_tall_person"], result["bytes_per_person_per_s_at_30hz"]))
        for count, error in sorted(result["max_error"].items()):
            print("%s persons: coordinates within %.4f px, covariances within %.3f %%; encode %.0f us, decode %.0f us"
                  % (count, error["coord_px"], 100 * error["cov_rel"], result["codec_us"][count]["encode_us"],
                     result["codec_us"][count]["decode_us"]))
    return 0
