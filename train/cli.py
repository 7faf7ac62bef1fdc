"""The ``swarm`` command line.

Each subcommand is a module in :mod:`train.commands` defining ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``; the modules are discovered, so adding a
subcommand is adding a file. Subcommands are thin: parse, load config, call the library,
write results.

The command modules import torch, the simulator and the trainers inside ``run``, never at module
level: ``swarm --help``, ``swarm X --help`` and argument errors answer without them
(``tests/train/test_first_minutes.py`` checks it).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from . import commands
from .commands._args import HelpFormatter, Parser


def _discover() -> dict[str, object]:
    mods = {}
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{commands.__name__}.{info.name}")
        mods[mod.NAME] = mod
    return mods


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = Parser(
        prog="swarm",
        description="Adversarial swarm engagements with attrition: simulate, optimise, train, evaluate, compare.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    mods = _discover()
    for name, mod in mods.items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, formatter_class=HelpFormatter)
        mod.add_arguments(p)
    return parser, mods


def error_message(exc: BaseException) -> str | None:
    """The one-line (or, for a list of invalid fields, one-block) message of a user error, or None
    for an exception that is a bug and keeps its traceback.

    User errors: invalid values (ScenarioError, ConfigError and every ValueError), missing, unreadable
    or misplaced files and a full disk (OSError), invalid YAML, damaged archives.
    """
    import zipfile

    import yaml

    if isinstance(exc, ValueError):  # ScenarioError, ConfigError included
        return str(exc)
    if isinstance(exc, OSError):
        if exc.errno is None:  # raised by the project with its own message
            return str(exc)
        where = f"{exc.filename}: " if exc.filename else ""
        if exc.errno == errno.ENOSPC:
            return (f"{where}no space left on device: free some space and run the command again (files are written "
                    "atomically, so every finished file is intact; train, sweep and optimize runs resume)")
        if isinstance(exc, IsADirectoryError):
            return f"{where}is a directory, expected a file"
        return f"{where}{exc.strerror or exc}"
    if isinstance(exc, yaml.YAMLError):
        return "not valid YAML (a config file or a --set value): " + " ".join(str(exc).split())
    if isinstance(exc, (zipfile.BadZipFile, EOFError)):
        return f"a damaged or truncated file ({type(exc).__name__}: {exc})"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; returns its exit code: 0, 2 for a user error (one line, no traceback),
    130 after Ctrl-C (one line, plus what the command left behind: ``args.on_interrupt``, a text a
    command sets once it knows, e.g. ``resume with: swarm train --resume RUN``, or a function that
    returns it when the interrupt comes)."""
    from .runs import command_line

    parser, mods = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.on_interrupt = None
    try:
        with command_line(["swarm", *argv]):  # what every run folder's command.txt records
            return int(mods[args.command].run(args) or 0)
    except KeyboardInterrupt:
        note = args.on_interrupt() if callable(args.on_interrupt) else args.on_interrupt
        hint = f"; {note}" if note else ""
        print(f"\nswarm {args.command}: interrupted{hint}", file=sys.stderr)
        return 130
    except Exception as exc:
        msg = error_message(exc)
        if msg is None:
            raise
        print(f"swarm {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
