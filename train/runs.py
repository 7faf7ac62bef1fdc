"""Run folders: every command writes one, and a result is reproducible from it.

A run folder holds ``config.yaml`` (the resolved configuration), ``command.txt`` (the command
line), ``versions.json`` (Python, torch, numpy, gymnasium, pettingzoo, stable-baselines3, the
project, git commit when available) and the results (JSON, PNG, checkpoints).
"""

from __future__ import annotations

import contextlib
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

__all__ = ["atomic_write_bytes", "atomic_write_text", "clean_stale_tmp", "lock_run_dir", "make_run_dir", "run_name",
           "versions", "write_json"]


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


def make_run_dir(out: str | os.PathLike[str], config: dict[str, Any], argv: list[str] | None = None,
                 seed: int | None = None) -> Path:
    """Create ``out`` and write the resolved config, command line, versions and seed into it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    argv = sys.argv if argv is None else argv
    atomic_write_text(out / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    atomic_write_text(out / "command.txt", shlex.join(["swarm", *argv[1:]] if argv and argv[0].endswith("swarm") else argv) + "\n")
    write_json(out / "versions.json", {**versions(), "seed": seed})
    return out
