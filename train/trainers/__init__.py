"""The trainers behind ``swarm train``: Stable-Baselines3 (:mod:`.sb3`: PPO, SAC, TD3) and the
project's own trainers of a feedback policy (:mod:`.apg`: analytic policy gradients through the
simulator; :mod:`.dagger`: distillation of a model-based teacher), the latter two on one shared loop
(:mod:`.feedback_loop`). Every trainer writes the same run folder (:mod:`train.runs`); :func:`train`
picks the trainer by the config's ``algo``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import TrainConfig, check_plans
from ..runs import lock_run_dir

__all__ = ["check_sizes", "train"]


def check_sizes(cfg: TrainConfig, overrides: list[str] | None = None) -> None:
    """Every size of ``cfg`` against its bound (:func:`train.limits.check_train_config`), without importing
    torch: a one-line :class:`~train.limits.SizeError` naming the ``--set`` that gave a refused size."""
    from swarm_env.sim.scenario import load_scenario

    from ..limits import check_train_config

    check_train_config(cfg, load_scenario(cfg.scenario, **cfg.scenario_overrides), overrides)


def train(cfg: TrainConfig, out: str | Path, *, resume: bool = False, argv: list[str] | None = None,
          progress: bool = True, overrides: list[str] | None = None) -> dict[str, Any]:
    """Train per ``cfg`` into the run folder ``out`` (or continue it with ``resume=True``).

    Every size of ``cfg`` is checked against its bound first (:func:`train.limits.check_train_config`:
    the networks, the environments' batch, the buffers, the evaluation batch), before an environment
    is built; ``overrides``: the ``--set`` items that gave ``cfg``, named by a refused size. A missing plan
    (:func:`train.config.check_plans`) is refused naming the command that builds it.

    The folder is locked for the whole call: a second training on it fails at once (ValueError).
    Returns the run summary (also written to ``RUN/results.json``); resuming a finished run returns
    its summary and changes nothing.
    """
    run = Path(out)
    if resume and not (run / "config.yaml").exists():
        raise FileNotFoundError(f"--resume {run}: not a training run folder (no config.yaml)")
    check_sizes(cfg, overrides)
    check_plans(cfg)
    with lock_run_dir(run, "training run", ".train.lock"):
        if cfg.algo == "apg":  # the project's own trainers, same run folder
            from .apg import train_apg

            return train_apg(cfg, run, resume, argv, progress)
        if cfg.algo == "dagger":
            from .dagger import train_dagger

            return train_dagger(cfg, run, resume, argv, progress)
        from .sb3 import train_sb3

        return train_sb3(cfg, run, resume, argv, progress)
