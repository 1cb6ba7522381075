"""Headless command line (SPEC §7): ``python -m cloud_inverse COMMAND ...``.

Each command lives in ``commands/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; they are imported only when called, so ``--help`` is instant
and the core commands work without bpy.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .core.errors import CloudInverseError

COMMANDS = {
    "demo": "the main job on a procedural cloud: estimate, apply, render in Cycles, contact sheet",
    "analyze": "photograph analysis: cloud mask, sky behind the clouds, c_in",
    "estimate": "estimate parameters for a .blend scene from a photograph",
    "bench": "measure precompute, GA and Cycles timings (one JSON line)",
    "experiment": "the paper's experiments (optimizer comparison)",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cloud_inverse", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, helptext in COMMANDS.items():
        sp = sub.add_parser(name, help=helptext, description=helptext)
        mod = _load(name)
        if mod is not None:
            mod.add_arguments(sp)
        sp.set_defaults(_module=name)
    return p


def _load(name):
    try:
        return importlib.import_module(f".commands.{name}", __package__)
    except ModuleNotFoundError as e:
        if e.name and e.name.endswith(f"commands.{name}"):
            return None
        raise


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    mod = _load(args._module)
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
