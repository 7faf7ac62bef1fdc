"""``swarm train --config configs/train/NAME.yaml [--set key=value ...] [--out DIR | --resume DIR]``.

Trains defenders with SB3 (PPO, SAC, TD3) on the batched environments, or with the project's own
trainers (``algo: apg``, ``algo: dagger``); see
:mod:`train.trainers` for the run folder, evaluation and checkpoint behaviour.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from ._args import DEFAULT_THREADS, add_no_progress, add_set, threads

NAME = "train"
HELP = ("Train defender policies from a YAML config (resumable): PPO, SAC or TD3 with Stable-Baselines3, or the "
        "project's own trainers, apg (analytic policy gradients through the simulator) and dagger (an MPC teacher "
        "distilled into a feedback policy).")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="training config: a name in configs/train/ or a YAML path")
    add_set(p, "config key, dotted for sections (e.g. algo_kwargs.learning_rate=1e-4)")
    p.add_argument("--out", help="run folder (default runs/{scenario}__{name}__{seed}__{time})")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its newest checkpoint (its own config; "
                   "not with --config)")
    add_no_progress(p)
    p.add_argument("--threads", type=threads, default=None,
                   help="torch threads, 1 to 4 x the cores (default: the config's torch_threads, else 1 like every "
                        "other command)")


def run(args: argparse.Namespace) -> int:
    from ..config import TrainConfig, check_plans, config_path, load_train_config
    from ..runs import run_name
    from ..trainers import check_sizes, train

    if args.resume:
        if args.config:
            raise ValueError("--config with --resume: a resumed run keeps its own config (RUN/config.yaml); give one "
                             "of them (change settings of the resumed session with --set)")
        folder = Path(args.resume)
        cfg_file = folder / "config.yaml"
        raw = yaml.safe_load(cfg_file.read_text()) if cfg_file.is_file() else None
        if not isinstance(raw, dict) or not isinstance(raw.get("train"), dict):
            raise ValueError(f"--resume {folder}: not a training run folder (no config.yaml with a 'train' section; "
                             "`swarm train` writes one)")
        cfg = load_train_config(raw["train"], args.overrides)
        if args.overrides:
            print("note: --set with --resume changes only this session's settings", file=sys.stderr)
        out = folder
    else:
        if not args.config:
            raise ValueError("give --config NAME_OR_PATH (or --resume DIR)")
        cfg = load_train_config(args.config, args.overrides)
        out = Path(args.out) if args.out else Path("runs") / run_name(cfg.scenario, cfg.name, cfg.seed)
    assert isinstance(cfg, TrainConfig)
    if args.threads is not None or cfg.torch_threads is None:  # one default for every command's --threads
        cfg = cfg.model_copy(update={"torch_threads": args.threads or DEFAULT_THREADS})
    check_sizes(cfg, args.overrides)  # before anything is written or imported
    check_plans(cfg, None if args.resume else config_path(args.config, "train"))
    print(f"run folder: {out}", flush=True)
    args.on_interrupt = f"resume with: swarm train --resume {out}"
    res = train(cfg, out, resume=bool(args.resume), progress=not args.no_progress, overrides=args.overrides)
    ev = res["final_eval"]
    h = ev["hvu_survival"]
    print(f"\n{cfg.name}: {res['timesteps']} timesteps; final {ev['mode']} evaluation over {ev['runs']} runs: "
          f"HVU survival {h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}], attackers destroyed "
          f"{ev['attackers_destroyed']['mean']:.2f}, defenders lost {ev['defenders_lost']['mean']:.2f}")
    print(f"run folder: {out}")
    return 0
