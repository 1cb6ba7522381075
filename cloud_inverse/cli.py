"""Headless command line: ``python -m cloud_inverse COMMAND ...``.

Each command is the module (or package) ``commands/<name>`` with
``add_arguments(parser)`` and ``run(args) -> int``; a command module imports its
heavy dependencies inside ``run``, so ``--help`` is instant and the core commands
work without bpy. A listed command whose module does not exist yet answers "not
built yet". A command reports bad input by raising CloudInverseError: one line on
stderr, ``error: …``, and exit status 2.
"""
from __future__ import annotations

import argparse
import sys

from .commands import add_subcommands, load
from .core.errors import CloudInverseError

COMMANDS = {
    "demo": "the main job on a procedural cloud: estimate, apply, render in Cycles, contact sheet",
    "analyze": "photograph analysis: cloud mask, sky behind the clouds, c_in",
    "estimate": "estimate parameters for a .blend scene from a photograph",
    "bench": "measure precompute, GA and Cycles timings (one JSON line)",
    "experiment": "the paper's experiments and the checks against Cycles (optimizers, objectives, cycles)",
}


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error convention: bad options are one line on stderr,
    ``error: …`` naming the command's --help, and exit status 2 (argparse's own
    usage block is left to --help). Subcommand parsers inherit the class."""

    def error(self, message):
        self.exit(2, f"error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m cloud_inverse",
                                description="Cloud Inverse without Blender's UI: estimate cloud rendering "
                                            "parameters from a photograph (Dobashi et al. 2012)")
    add_subcommands(p, COMMANDS, f"{__package__}.commands", dest="command", metavar="COMMAND")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    mod = load(f"{__package__}.commands", args.command)
    if mod is None:
        print(f"error: '{args.command}' is not built yet", file=sys.stderr)
        return 2
    try:
        return int(mod.run(args) or 0)
    except CloudInverseError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
