"""Run folders: every command writes one, and a result is reproducible from it.

A run folder holds ``config.yaml`` (the resolved configuration), ``command.txt`` (the command
line), ``versions.json`` (Python, torch, numpy, gymnasium, pettingzoo, stable-baselines3, the
project, git commit when available) and the results (JSON, PNG, CSV, checkpoints). While a
command that cannot resume is writing it, the folder holds ``INCOMPLETE`` (:func:`incomplete`).
Every file is written with the usual permissions (0666 less the umask, 0644 by default).
"""

from __future__ import annotations

import contextlib
import contextvars
import csv
import io
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

__all__ = ["atomic_write_bytes", "atomic_write_text", "clean_stale_tmp", "command_line", "incomplete", "lock_run_dir",
           "make_run_dir", "run_name", "versions", "write_curves_csv", "write_json"]

INCOMPLETE = "INCOMPLETE"
_ARGV: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("swarm_argv", default=None)


def _file_mode() -> int:
    """0666 less the process umask: the mode ``open()`` gives a new file (0644 with the usual umask)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


@contextlib.contextmanager
def command_line(argv: list[str]):
    """The command line that :func:`make_run_dir` records in ``command.txt`` inside the block
    (``swarm demo`` runs each stage under that stage's own command)."""
    token = _ARGV.set(list(argv))
    try:
        yield
    finally:
        _ARGV.reset(token)


def run_name(scenario: str, experiment: str, seed: int | None) -> str:
    """CleanRL-style run name ``{scenario}__{experiment}__{seed}__{unix time}``."""
    return f"{scenario}__{experiment}__{seed}__{int(time.time())}"


def versions() -> dict[str, Any]:
    out: dict[str, Any] = {"python": sys.version.split()[0], "platform": platform.platform()}
    for mod in ("torch", "numpy", "gymnasium", "pettingzoo", "stable_baselines3", "scipy", "swarm_env"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # a missing optional package is recorded as absent
            out[mod] = None
    try:
        here = Path(__file__).resolve().parent.parent
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=False
        ).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write via a temporary file in the same folder and ``os.replace``: never a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp's 0600 would make results unreadable to others
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def clean_stale_tmp(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files (``.NAME.*.tmp``) that a killed :func:`atomic_write_bytes` left in
    ``folder`` and its subfolders; returns them. Call it only while holding :func:`lock_run_dir`
    (a running writer's temporary file would go too)."""
    stale = [p for p in Path(folder).rglob(".*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


@contextlib.contextmanager
def lock_run_dir(out: str | os.PathLike[str], what: str, lock_name: str = ".lock"):
    """Hold an exclusive lock on the run folder ``out`` (created if missing) for the block.

    The lock is an ``flock`` on ``out/lock_name``: the operating system releases it when the
    holder exits, ``kill -9`` included, so a stale lock file never blocks a later run. A second
    holder fails at once with a ValueError naming the folder (``what``: "sweep", "training run").
    """
    import fcntl

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fh = open(out / lock_name, "w")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{out}: another {what} is writing to this folder (wait for it to finish, or use "
                             "another --out)") from None
        yield out
    finally:
        fh.close()


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_jsonable) + "\n")


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_curves_csv(path: str | os.PathLike[str], curves: dict[str, Any]) -> None:
    """Survival curves beside a run's JSON: one row per (label, time), the columns of
    :class:`swarm_env.stats.SurvivalCurves` (``t``, ``hvu``, ``hvu_lo``, ``hvu_hi``, ...) after ``label``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    header = None
    for label, c in curves.items():
        cols = c.to_dict()
        if header is None:
            header = list(cols)
            w.writerow(["label", *header])
        for row in zip(*(cols[k] for k in header)):
            w.writerow([label, *(f"{v:.6g}" for v in row)])
    atomic_write_text(path, buf.getvalue())


@contextlib.contextmanager
def incomplete(out: str | os.PathLike[str]):
    """Mark the run folder ``out`` as unfinished for the block: ``out/INCOMPLETE`` exists until the
    block ends normally (after an interrupt, an error or a kill it stays, saying so)."""
    marker = Path(out) / INCOMPLETE
    atomic_write_text(marker, "this run did not finish (interrupted, failed or killed): its results are missing or "
                              "partial; run the command in command.txt again\n")
    yield
    marker.unlink(missing_ok=True)


def make_run_dir(out: str | os.PathLike[str], config: dict[str, Any], argv: list[str] | None = None,
                 seed: int | None = None) -> Path:
    """Create ``out`` and write the resolved config, command line, versions and seed into it.

    The command line is ``argv``, else the one of the running ``swarm`` subcommand
    (:func:`command_line`), else ``sys.argv``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    argv = argv if argv is not None else (_ARGV.get() or sys.argv)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    atomic_write_text(out / "command.txt", shlex.join(["swarm", *argv[1:]] if argv and argv[0].endswith("swarm") else argv) + "\n")
    write_json(out / "versions.json", {**versions(), "seed": seed})
    return out
