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
from typing import List, NoReturn, Optional

from edgepose.proto import __version__

from .errors import CliError

COMMAND_MODULES = [
    "edgepose.cli.core_commands",
    "edgepose.cli.device_commands",
    "edgepose.cli.fleet_commands",
    "edgepose.cli.chaos_commands",
    "edgepose.cli.models_commands",
    "edgepose.cli.skeleton_commands",
    "edgepose.cli.sim_commands",
    "edgepose.cli.backend_commands",
    "edgepose.cli.export_commands",
    "edgepose.cli.view_commands",
    "edgepose.cli.zones_commands",
    "edgepose.cli.calibration_commands",
]


LOG_LEVELS = ["DEBUG", "INFO", "WARNING", "ERROR"]


def _add_global_options(parser: argparse.ArgumentParser, top: bool) -> None:
    """`--log-level` before or after the subcommand: every subparser takes it too, with SUPPRESS as its default
    so that a subcommand that does not see it keeps the value given before it."""
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="INFO" if top else argparse.SUPPRESS,
                        help="logging level (default INFO)")
    for action in parser._actions:   # argparse exposes subparsers only through this attribute
        if isinstance(action, argparse._SubParsersAction):
            for sub in set(action.choices.values()):
                _add_global_options(sub, top=False)


class OneLineParser(argparse.ArgumentParser):
    """argparse's parser with its errors as one line (what was wrong, and where the options are listed), not
    the usage block before them; subcommands' parsers are of this class too (argparse makes them with the
    parent's class)."""

    def error(self, message: str) -> "NoReturn":
        self.exit(2, "%s: error: %s (`%s --help` lists the options)\n" % (self.prog, message, self.prog))


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="edgepose", description="Multi-view 3D human pose estimation on smart edge sensors.")
    parser.add_argument("--version", action="version", version="edgepose " + __version__)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    _add_global_options(parser, top=True)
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
