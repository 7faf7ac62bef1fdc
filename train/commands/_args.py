"""Argument types and options shared by the subcommands: a bad value is a parse-time usage error
naming the option and its bound, and the common options (``--set``, ``--threads``, ``--no-progress``)
read the same in every ``--help``.

Nothing here imports torch or the simulator: ``swarm --help``, ``swarm X --help`` and argument errors
answer without them (the constants below that mirror the library's are checked against it by the tests).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from ..limits import FIXED, SEED_MAX, max_threads

SET_HELP = ("override a {what}: KEY=VALUE, the value read as YAML (e.g. 30, 1e-3, [1, 2], {{a: 1}}); "
            "repeatable")
#: one default for every command's --threads
DEFAULT_THREADS = 1
THREADS_HELP = (f"torch threads, 1 to 4 x the cores ({max_threads()} here); more threads stall on a busy or shared "
                "machine (parallel regions wait for descheduled threads)")
#: mirrors of library constants (tests/train/test_first_minutes.py checks they agree)
MODES = ("P0", "P1", "P2", "P3")  # swarm_env.MODES
OBJECTIVES = ("log_hazard", "hazard")  # agents.optimizer.OBJECTIVES
SB3_ZIP_NOTE = ("a `swarm train` run folder is loaded from its own policy.pt and vecnormalize.npz; an SB3 model.zip "
                "is a third-party format whose pickled payload can run code, and is never opened")  # agents.policy


class Parser(argparse.ArgumentParser):
    """An argument error is one line (``swarm simulate: error: argument --runs: ...; see swarm simulate --help``),
    not the usage block and then the line."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Every option's default in ``--help``: appended as ``(default: X)`` unless the help text
    already says it, or there is none to show (None, a flag's False)."""

    def add_argument(self, action: argparse.Action) -> None:
        if action.help is None and action.option_strings and not any(
                action.default is v for v in (None, False, argparse.SUPPRESS)):  # an option with no help text
            default = " ".join(map(str, action.default)) if isinstance(action.default, list) else "%(default)s"
            action.help = f"(default: {default})"
        super().add_argument(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or any(action.default is v for v in (None, False, argparse.SUPPRESS))
                or not action.option_strings):
            return text
        default = " ".join(map(str, action.default)) if isinstance(action.default, list) else "%(default)s"
        return f"{text} (default: {default})"


class RawHelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """:class:`HelpFormatter` that keeps a description's line breaks (the benchmark scripts' docstrings)."""


def _whole(text: str, lo: int, hi: int | None) -> int:
    what = f"a whole number >= {lo:,}" if hi is None else f"a whole number from {lo:,} to {hi:,}"
    try:
        value = int(text.strip().replace("_", ""), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < lo:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
    if hi is not None and value > hi:
        raise argparse.ArgumentTypeError(f"{value}: at most {hi:,}")
    return value


def int_range(lo: int, hi: int | None = None, name: str = "int"):
    """An argument type: a whole number in ``[lo, hi]`` (a float or a word is refused with the range)."""
    def parse(text: str) -> int:
        return _whole(text, lo, hi)

    parse.__name__ = name  # argparse names the type in its messages
    return parse


def positive_int(text: str) -> int:
    """An int >= 1 (``--runs``: its upper bound is the machine's memory, checked once the scenario is known)."""
    return _whole(text, 1, None)


def seed(text: str) -> int:
    """A seed: a whole number from 0 to 2**63 - 1 (``1.5`` and ``"12"``-like words are refused, not read as digits)."""
    return _whole(text, 0, SEED_MAX)


def threads(text: str) -> int:
    """``--threads``: 1 to 4 x the cores."""
    return _whole(text, 1, max_threads())


def iterations(text: str) -> int:
    """An iteration count: 0 to 10,000,000."""
    return _whole(text, 0, FIXED["iters"])


def finite_float(text: str) -> float:
    """A finite float (no nan / inf)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite float > 0 (``--lr``, ``--time-limit``)."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    """A finite float >= 0 (weights)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def add_set(p: argparse.ArgumentParser, what: str = "scenario field", dest: str = "overrides") -> None:
    """``--set KEY=VALUE`` (repeatable), described one way everywhere; ``what`` names what it overrides."""
    p.add_argument("--set", dest=dest, action="append", metavar="KEY=VALUE", help=SET_HELP.format(what=what))


def add_threads(p: argparse.ArgumentParser, default: int | None = DEFAULT_THREADS, help: str | None = None) -> None:
    """``--threads`` (default :data:`DEFAULT_THREADS` everywhere; ``default=None`` with a ``help`` that says
    what decides instead, e.g. a training config's ``torch_threads``)."""
    p.add_argument("--threads", type=threads, default=default, help=help or THREADS_HELP)


def add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bar (one status line per stage instead)")


def set_threads(n: int | None) -> None:
    """``torch.set_num_threads(n or DEFAULT_THREADS)``."""
    import torch

    torch.set_num_threads(int(n or DEFAULT_THREADS))


def check_writable_file(path: Any, option: str = "--out") -> None:
    """Refuse an output file whose folder cannot be created or written, before anything is computed
    (one line naming the option, instead of a traceback at the end)."""
    import os
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{option} {path}: is a directory, expected a file name")
    parent = p.parent
    probe = parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{option} {path}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK) or not _can_create_in(probe):
        raise ValueError(f"{option} {path}: cannot write into {probe} (permission denied or a read-only file "
                         f"system); choose another {option}")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{option} {path}: the file exists and cannot be overwritten (permission denied)")


def _can_create_in(folder: Any) -> bool:
    """Whether a file can be created in ``folder`` (tried: os.access says yes to root on /proc or on a read-only
    mount); the probe is removed at once."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".swarm-probe-"):
            return True
    except OSError:
        return False


def stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``["t_final=30", "lambda_d=1e-1"]`` -> ``{"t_final": 30, "lambda_d": "1e-1"}`` (values read as YAML;
    the scenario schema reads ``1e-1`` as a number)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. --set t_final=30")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def load_scenario_set(spec: Any, items: list[str] | None, **fixed: Any):
    """The scenario ``spec`` (with ``fixed`` fields, e.g. the mode) and then its ``--set`` overrides.

    An error of the file itself names the file; an error that a ``--set`` brings in names the
    ``--set`` (an unknown field with its did-you-mean, a bad value). Returns ``(scenario, overrides)``.
    """
    from swarm_env import ScenarioError, load_scenario

    overrides = parse_set(items)
    sc = load_scenario(spec, **fixed)
    if not overrides:
        return sc, overrides
    try:
        return sc.replace(**overrides), overrides
    except ScenarioError as exc:
        detail = str(exc).partition(":\n")[2] or str(exc)
        given = " ".join(f"--set {i}" for i in items or [])
        raise ScenarioError(f"invalid {given} (on scenario {sc.name!r}):\n{detail}") from None
