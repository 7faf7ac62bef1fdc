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
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from swarm_env.files import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:
    from .config import TrainConfig

__all__ = ["Checkpoints", "EvalLog", "atomic_write_bytes", "atomic_write_text", "clean_stale_tmp", "command_line",
           "incomplete", "latest_checkpoint", "lock_run_dir", "make_run_dir", "open_run", "purge_tensorboard",
           "read_json_dict", "read_state_file", "run_name", "torch_bytes", "versions", "write_curves_csv", "write_json"]

INCOMPLETE = "INCOMPLETE"
_ARGV: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("swarm_argv", default=None)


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


def clean_stale_tmp(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files (``.NAME.*.tmp``) that a killed :func:`atomic_write_bytes` left in
    ``folder`` and its subfolders; returns them. Call it only while holding :func:`lock_run_dir`
    (a running writer's temporary file would go too)."""
    stale = [p for p in Path(folder).rglob(".*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def refuse_symlinked_folders(out: str | os.PathLike[str]) -> None:
    """Refuse a run folder in which a folder the run writes into (``checkpoints/``, ``tb/``, ``jobs/...``) is a
    symbolic link: the writes, and the checkpoint rotation's deletions, would happen in its target, outside the
    run folder. (Files that are links are replaced, never followed: :func:`swarm_env.files.atomic_write_bytes`.)
    The run folder itself may be a link (a ``runs/`` on another disk)."""
    out = Path(out)
    if not out.is_dir():
        return
    for root, dirs, _files in os.walk(out, followlinks=False):
        for d in dirs:
            p = Path(root) / d
            if p.is_symlink():
                raise ValueError(f"{p}: a symbolic link to {os.readlink(p)}; a run folder's subfolders must be real "
                                 f"folders (its files would be written, and old checkpoints deleted, in the link's "
                                 f"target): remove the link, or copy its target in its place")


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
    refuse_symlinked_folders(out)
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
    :class:`swarm_env.sim.stats.SurvivalCurves` (``t``, ``hvu``, ``hvu_lo``, ``hvu_hi``, ...) after ``label``."""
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
    refuse_symlinked_folders(out)
    argv = argv if argv is not None else (_ARGV.get() or sys.argv)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    atomic_write_text(out / "command.txt", shlex.join(["swarm", *argv[1:]] if argv and argv[0].endswith("swarm") else argv) + "\n")
    write_json(out / "versions.json", {**versions(), "seed": seed})
    return out


class StopRequest:
    """Ctrl-C as a request to stop at the next iteration boundary, with a checkpoint first.

    Inside ``with StopRequest() as stop:`` the first SIGINT only sets ``stop.requested`` (and says so on
    stderr); the loop checks it at its next boundary, writes its checkpoint and raises
    KeyboardInterrupt (:meth:`check`). A second SIGINT raises KeyboardInterrupt at once. Outside the
    main thread (where no handler can be installed) Ctrl-C keeps its usual meaning.
    """

    def __init__(self, what: str = "training") -> None:
        self.what = what
        self.requested = False
        self._old: Any = None

    def _handler(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\nCtrl-C: the {self.what} stops at the next iteration boundary, after writing a checkpoint "
              "(Ctrl-C again to stop at once, losing what came after the last checkpoint)", file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        import signal

        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None

    def check(self, save: Any) -> None:
        """At an iteration boundary: when a stop was requested, ``save()`` (the checkpoint) and raise
        KeyboardInterrupt."""
        if self.requested:
            save()
            raise KeyboardInterrupt


# -- what a trainer keeps in its run folder (every trainer of train.trainers uses these) --------------
_CKPT = re.compile(r"ckpt_(\d+)_(state\.pt|vecnormalize\.npz)")


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)``'s bytes (write them with :func:`atomic_write_bytes`)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def read_state_file(path: Path, fmt: str, what: str = "a training state") -> dict[str, Any]:
    """A checkpoint's state file (``weights_only``: tensors and plain containers, no code runs)."""
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, or anything but tensors and plain containers
        raise ValueError(f"{path}: cannot load the checkpoint ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise ValueError(f"{path}: cannot load the checkpoint (not {what} written by `swarm train`)")
    return data


def _checkpoint_files(folder: Path) -> dict[int, list[Path]]:
    """The checkpoint files in ``folder`` by timestep (from their names, not their order)."""
    out: dict[int, list[Path]] = {}
    for f in folder.glob("ckpt_*"):
        m = _CKPT.fullmatch(f.name)
        if m:
            out.setdefault(int(m.group(1)), []).append(f)
    return out


def latest_checkpoint(run: Path) -> dict[str, Any] | None:
    """The newest complete checkpoint of a run (from ``checkpoint.json``), or None."""
    refuse_symlinked_folders(run)
    meta = Path(run) / "checkpoints" / "checkpoint.json"
    if not meta.exists():
        return None
    fix = "; delete checkpoints/ to restart the run from scratch"
    try:
        info = json.loads(meta.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # cannot happen with atomic writes, but say so clearly
        raise ValueError(f"{meta}: corrupt checkpoint index ({exc}){fix}") from None
    if isinstance(info, dict) and "model" in info and "state" not in info:
        raise ValueError(f"{meta}: a checkpoint of an older swarm-engage (SB3 zip and pickled VecNormalize), which is "
                         "not loaded because those formats run code when read; start a new run")
    ok = (isinstance(info, dict) and isinstance(info.get("timesteps"), int) and info["timesteps"] >= 0
          and all(isinstance(info.get(k), str) and Path(info[k]).name == info[k] and _CKPT.fullmatch(info[k])
                  for k in ("state",) + (("vecnormalize",) if info.get("vecnormalize") is not None else ())))
    if not ok:
        raise ValueError(f"{meta}: corrupt checkpoint index (expected timesteps, state and vecnormalize entries "
                         f"naming files in checkpoints/){fix}")
    for k in ("state", "vecnormalize"):
        if info.get(k) and not (meta.parent / info[k]).exists():
            raise ValueError(f"{meta} names {info[k]}, which is missing{fix}")
    return info


class Checkpoints:
    """A run folder's checkpoint series (``checkpoints/``): numbered state files, an index, rotation.

    ``write(n, save_state, save_norm)`` writes checkpoint ``n`` (timesteps, iterations or rounds,
    whatever the trainer counts): ``save_state(path)`` writes the state file and ``save_norm(path)``
    the normalisation statistics (if any), then ``checkpoint.json`` names them (written last and
    atomically, so the index always names a complete checkpoint), then all but the newest ``keep``
    are removed. Every trainer (:mod:`train.trainers`) checkpoints through one of these.
    """

    def __init__(self, run: Path, keep: int, saved_at: int | None = None) -> None:
        self.dir = run / "checkpoints"
        refuse_symlinked_folders(run)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keep = keep
        self.saved_at = saved_at  # the newest complete checkpoint

    def write(self, n: int, save_state: Any, save_norm: Any = None) -> None:
        """Checkpoint ``n`` (timesteps, or APG iterations): ``save_state(path)`` writes the state file,
        ``save_norm(path)`` the normalisation statistics (if any); then the index, then pruning."""
        save_state(self.dir / f"ckpt_{n:012d}_state.pt")
        if save_norm is not None:
            save_norm(self.dir / f"ckpt_{n:012d}_vecnormalize.npz")
        write_json(self.dir / "checkpoint.json", {"timesteps": n, "state": f"ckpt_{n:012d}_state.pt",
                                                  "vecnormalize": f"ckpt_{n:012d}_vecnormalize.npz" if save_norm else None,
                                                  "time": time.time()})
        self.saved_at = n
        files = _checkpoint_files(self.dir)
        keep = set(sorted(files)[-self.keep:]) | {n}  # the newest by timestep, and always the one just indexed
        for step, group in files.items():
            if step not in keep:
                for f in group:
                    f.unlink(missing_ok=True)

    def discard_after(self, n: int) -> None:
        """Remove checkpoints of a discarded segment (timesteps after ``n``, the one resumed from)."""
        for step, group in _checkpoint_files(self.dir).items():
            if step > n:
                for f in group:
                    f.unlink(missing_ok=True)


class EvalLog:
    """A run folder's evaluation history (``eval_history.json``) and best model (``best.json``).

    ``resumed_at``: the timestep a resumed run continues from; evaluations after it (and a best
    model found after it) belong to the discarded segment of the killed session and are dropped.
    Shared by every trainer (:mod:`train.trainers`).
    """

    def __init__(self, run: Path, resumed_at: int | None = None) -> None:
        self.run = run
        self.history: list[dict[str, Any]] = []
        self.best = -1.0
        hist_file, best_file = run / "eval_history.json", run / "best.json"
        if hist_file.exists():
            self.history = _read_json_list(hist_file)
        best = read_json_dict(best_file)
        if resumed_at is not None:
            kept = [h for h in self.history if h["timesteps"] <= resumed_at]
            if len(kept) != len(self.history):
                self.history = kept
                write_json(hist_file, self.history)
            if best is not None and best.get("timesteps", 0) > resumed_at:  # found in the discarded segment
                for f in ("best_policy.pt", "best_vecnormalize.npz", "best_model.zip", "best.json"):
                    (run / f).unlink(missing_ok=True)
                best = None
                self.best = -1.0
                return
        if best is not None:
            self.best = float(best.get("hvu_survival", -1.0))
        else:
            self.best = max((h["hvu_survival"]["mean"] for h in self.history), default=-1.0)

    def record(self, out: dict[str, Any], n: int, final: bool, save_best: Any, log: Any,
               **extra: Any) -> dict[str, Any]:
        """Append evaluation ``out`` at ``n``; ``log(tag, value)`` logs its means, ``save_best()``
        writes the best model's files when it is the best so far. ``extra``: more columns."""
        out["timesteps"] = n
        out.update(extra)
        if final:
            out["final"] = True
        self.history.append(out)
        write_json(self.run / "eval_history.json", self.history)
        hvu = out["hvu_survival"]["mean"]
        log("eval/hvu_survival", hvu)
        log("eval/attackers_destroyed", out["attackers_destroyed"]["mean"])
        log("eval/defenders_lost", out["defenders_lost"]["mean"])
        if hvu > self.best:
            self.best = hvu
            save_best()
            write_json(self.run / "best.json", {"timesteps": n, "hvu_survival": hvu})
        return out

    def final_at(self, n: int) -> dict[str, Any] | None:
        """The final evaluation already recorded at ``n`` (a kill came after it), or None."""
        last = self.history[-1] if self.history else None
        return last if last is not None and last.get("final") and last["timesteps"] == n else None


def _read_json_list(path: Path) -> list[dict[str, Any]]:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: corrupt ({exc}); delete it to start the evaluation history afresh") from None
    if not isinstance(data, list) or not all(isinstance(h, dict) and isinstance(h.get("timesteps"), int)
                                             and isinstance(h.get("hvu_survival"), dict) for h in data):
        raise ValueError(f"{path}: not an evaluation history (a list of evaluations); delete it to start afresh")
    return data


def read_json_dict(path: Path) -> dict[str, Any] | None:
    """A small JSON record of ours, or None when it is missing or unreadable (then it is rebuilt)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) else None


def purge_tensorboard(tb: Path, step: int) -> None:
    """Mark the TensorBoard run that a resumed session continues as restarting at ``step``:
    TensorBoard drops the discarded segment's events from that step on (a SessionLog START,
    ``SummaryWriter(purge_step=...)``)."""
    from stable_baselines3.common.utils import get_latest_run_id
    from torch.utils.tensorboard import SummaryWriter

    latest = get_latest_run_id(str(tb), "run")
    if latest:
        SummaryWriter(log_dir=str(tb / f"run_{latest}"), purge_step=step).close()


def open_run(cfg: TrainConfig, run: Path, resume: bool, argv: list[str] | None, total: int, unit: str = "timesteps",
             key: str = "total_timesteps") -> tuple[dict[str, Any] | None, int | None, dict[str, Any] | None]:
    """Start or reopen a run folder: ``(checkpoint, resumed_at, finished results or None)``.

    ``total``: the run's length in checkpoint units (``unit``, set by the config field ``key``).
    """
    import torch

    from swarm_env import load_scenario

    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    ckpt = latest_checkpoint(run) if resume else None
    if not resume:
        if (run / "checkpoints").exists():
            raise FileExistsError(f"{run} already holds a training run; use --resume {run} or a new --out")
        make_run_dir(run, {"train": cfg.to_dict()}, argv=argv, seed=cfg.seed)
        # the resolved scenario the run trains on, beside config.yaml (which stays a loadable training config)
        sc = load_scenario(cfg.scenario, **cfg.scenario_overrides).replace(mode=cfg.env.mode)
        atomic_write_text(run / "scenario.yaml", yaml.safe_dump(sc.to_dict(), sort_keys=False))
    else:
        stale = clean_stale_tmp(run)
        if stale:
            print(f"removed {len(stale)} temporary file(s) of a write the last session did not finish")
        if ckpt is None:
            print(f"{run} has no checkpoint (the last session stopped before its first): training starts from the "
                  f"beginning", file=sys.stderr, flush=True)
    resumed_at = (ckpt["timesteps"] if ckpt else 0) if resume else None
    if ckpt is not None and ckpt["timesteps"] >= total:
        done = read_json_dict(run / "results.json")
        if done is not None and done.get("timesteps") == ckpt["timesteps"]:
            print(f"{run} is finished ({ckpt['timesteps']} of {total} {unit}): nothing to do "
                  f"(to train on: --resume {run} --set {key}=N)")
            return ckpt, resumed_at, done
    return ckpt, resumed_at, None
