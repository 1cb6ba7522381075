"""The headless commands (cli.py lists them): each is the module or package
``commands/<name>`` with ``add_arguments(parser)`` and ``run(args) -> int``.

Here is the dispatch that both levels share, the commands (cli.COMMANDS) and the
experiments (experiment.EXPERIMENTS): a registry of name → one-line help, a module
of the same name per entry, and "not built yet" for an entry whose module is missing.
"""
from __future__ import annotations

import importlib


def load(package: str, name: str):
    """The module ``package.name``; None when it does not exist (yet)."""
    try:
        return importlib.import_module(f"{package}.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"{package}.{name}":
            return None
        raise


def add_subcommands(parser, registry: dict, package: str, dest: str, metavar: str) -> None:
    """One sub-parser per registry entry, its options added by its module (if built)."""
    sub = parser.add_subparsers(dest=dest, metavar=metavar)
    for name, helptext in registry.items():
        sp = sub.add_parser(name, help=helptext, description=helptext)
        mod = load(package, name)
        if mod is not None:
            mod.add_arguments(sp)
