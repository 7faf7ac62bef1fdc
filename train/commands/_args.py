"""Argument types and options shared by the subcommands: a bad value is a parse-time usage error
naming the option, and the common options (``--set``, ``--threads``, ``--no-progress``) read the same
in every ``--help``."""

from __future__ import annotations

import argparse
import math
from typing import Any

SET_HELP = ("override a {what}: KEY=VALUE, the value read as YAML (e.g. 30, 1e-3, [1, 2], {{a: 1}}); "
            "repeatable")
THREADS_HELP = "torch threads (on a busy or shared machine more threads stall: parallel regions wait for descheduled threads)"


class HelpFormatter(argparse.HelpFormatter):
    """Every option's default in ``--help``: appended as ``(default: X)`` unless the help text
    already says it, or there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or any(action.default is v for v in (None, False, argparse.SUPPRESS))
                or not action.option_strings):
            return text
        default = " ".join(map(str, action.default)) if isinstance(action.default, list) else "%(default)s"
        return f"{text} (default: {default})"


def positive_int(text: str) -> int:
    """An int >= 1 (``--threads``, ``--runs``)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def finite_float(text: str) -> float:
    """A finite float (no nan / inf)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def add_set(p: argparse.ArgumentParser, what: str = "scenario field", dest: str = "overrides") -> None:
    """``--set KEY=VALUE`` (repeatable), described one way everywhere; ``what`` names what it overrides."""
    p.add_argument("--set", dest=dest, action="append", metavar="KEY=VALUE", help=SET_HELP.format(what=what))


def add_threads(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=positive_int, default=1, help=THREADS_HELP)


def add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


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
