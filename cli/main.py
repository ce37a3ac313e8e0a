"""The `edgepose` command: one argparse tree built from the command modules of each area.

Each module in COMMAND_MODULES has `register(subparsers)`, which adds its subcommands with
`set_defaults(func=handler)`; a handler returns the exit code. Modules keep heavy imports inside their
handlers, so a board without the backend's dependencies can still run `edgepose device run`.
"""
import argparse
import importlib
import logging
import os
import sys
from typing import List, Optional

from .errors import CliError

COMMAND_MODULES = [
    "edgepose.cli.core_commands",
    "edgepose.cli.device_commands",
    "edgepose.cli.fleet_commands",
    "edgepose.cli.models_commands",
    "edgepose.cli.skeleton_commands",
    "edgepose.cli.sim_commands",
    "edgepose.cli.backend_commands",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="edgepose", description="Multi-view 3D human pose estimation on smart edge sensors.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging level (default INFO)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args.func(args)
    except CliError as error:
        print("edgepose: error: %s" % error, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:   # output piped into `head` and the like: not an error
        sys.stdout = open(os.devnull, "w")
        return 0


if __name__ == "__main__":
    sys.exit(main())
