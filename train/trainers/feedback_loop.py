"""The loop every trainer of a feedback policy shares (``algo: apg`` and ``algo: dagger``).

A :class:`FeedbackTrainer` says what one iteration does (an APG gradient step, a DAgger round);
:func:`train_feedback` runs the rest: the run folder (:func:`train.runs.open_run`), the progress
bar, TensorBoard (``tb/run_1``), the checkpoint series (:class:`train.runs.Checkpoints`: the policy,
the trainer's own state, counters; ``--resume`` after a kill), the periodic P0 evaluation with the
best policy kept (:class:`train.runs.EvalLog`), ``policy.pt`` and ``results.json``.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

from agents.feedback import APGController, load_apg_policy, save_apg_policy
from swarm_env import load_scenario

from ..config import TrainConfig
from ..evaluation import evaluate_training
from ..runs import (
    Checkpoints,
    EvalLog,
    StopRequest,
    atomic_write_bytes,
    open_run,
    purge_tensorboard,
    read_state_file,
    torch_bytes,
    write_json,
)
from .selection import Candidates, copy_candidate, select_policy

__all__ = ["FeedbackTrainer", "layout_cycle", "train_feedback"]


def layout_cycle(nominal: int, pool: list[int], size: int, include_nominal: bool, iteration: int) -> list[int]:
    """The ``size`` attacker-layout seeds of ``iteration``: ``nominal`` first (``include_nominal``), then
    the next ones of ``pool``, cycled through in order (a pure function of the iteration: resumable)."""
    k = size - 1 if include_nominal else size
    drawn = [pool[(iteration * k + j) % len(pool)] for j in range(k)]
    return [nominal, *drawn] if include_nominal else drawn


class FeedbackTrainer:
    """What differs between the trainers of a feedback policy (APG, DAgger); :func:`train_feedback`
    runs the rest (run folder, progress bar, TensorBoard, checkpoints, ``--resume``, the periodic P0
    evaluation with the best kept, ``results.json``).

    Subclasses set ``algo``, ``state_format``, ``ctrl`` (the :class:`APGController` trained) and
    implement :meth:`step`, :meth:`state` and :meth:`load`; the run's length is the config's
    (``apg.iterations``, ``dagger.rounds``).
    """

    algo: str
    state_format: str
    ctrl: APGController

    def step(self, it: int) -> tuple[dict[str, float], dict[str, str], float]:
        """Iteration ``it``: (TensorBoard scalars, progress-bar postfix, engagement-seconds simulated)."""
        raise NotImplementedError

    def state(self) -> dict[str, Any]:
        """The trainer's own checkpoint content beyond the policy (tensors and plain values)."""
        raise NotImplementedError

    def load(self, data: dict[str, Any]) -> None:
        raise NotImplementedError

    def evaluate(self) -> dict[str, Any] | None:
        """The periodic evaluation of the policy, when the trainer has its own (a task's validation draws);
        None: :func:`train.evaluation.evaluate_training` on the config's scenario."""
        return None

    def validation_units(self, ctrl: APGController) -> Any:
        """``(per-unit validation survivals, info)`` of ``ctrl`` for ``select:`` when the trainer has its own
        validation draws; None: :func:`train.trainers.selection.select_policy`'s layouts."""
        return None


def train_feedback(cfg: TrainConfig, run: Path, resume: bool, argv: list[str] | None, progress: bool,
                   make_trainer: Any) -> dict[str, Any]:
    """The loop every trainer of a feedback policy shares (:class:`FeedbackTrainer`): ``make_trainer()``
    builds the trainer once the run folder is open."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    algo = cfg.algo
    total = cfg.apg.iterations if algo == "apg" else cfg.dagger.rounds
    key = "apg.iterations" if algo == "apg" else "dagger.rounds"
    ckpt, resumed_at, done = open_run(cfg, run, resume, argv, total, "iterations" if algo == "apg" else "rounds", key)
    if done is not None:
        return done
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    tr: FeedbackTrainer = make_trainer()
    ctrl = tr.ctrl
    start, elapsed0, eng_s = 0, 0.0, 0.0
    if ckpt is not None:
        path = run / "checkpoints" / ckpt["state"]
        data = read_state_file(path, tr.state_format, f"an {algo} training state")
        try:
            ctrl.policy.load_state_dict(data["policy"])
            tr.load(data)
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: cannot load the checkpoint (it does not match config.yaml: "
                             f"{str(exc).splitlines()[0]})") from None
        start, elapsed0, eng_s = int(data["iteration"]), float(data["elapsed"]), float(data["engagement_seconds"])
        print(f"resuming {run} from {ckpt['state']} at iteration {start}")
    evals = EvalLog(run, resumed_at)
    candidates = Candidates(run)
    checkpointer = Checkpoints(run, cfg.checkpoint.keep, saved_at=ckpt["timesteps"] if ckpt else None)
    if resume:
        checkpointer.discard_after(start)
        candidates.discard_after(start)
        purge_tensorboard(run / "tb", start + 1)
    writer = SummaryWriter(log_dir=str(run / "tb" / "run_1"))
    t0 = time.perf_counter()

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t0

    def save_checkpoint(it: int) -> None:
        state = {"format": tr.state_format, "iteration": it, "policy": save_apg_policy(ctrl.policy)["state_dict"],
                 **tr.state(), "elapsed": elapsed(), "engagement_seconds": eng_s}
        checkpointer.write(it, lambda path: atomic_write_bytes(path, torch_bytes(state)))

    def evaluate(it: int, final: bool = False) -> dict[str, Any]:
        ctrl.policy.eval()
        out = tr.evaluate() or evaluate_training(ctrl, cfg, scenario)
        ctrl.policy.train()
        rec = evals.record(out, it, final, lambda: atomic_write_bytes(run / "best_policy.pt",
                                                                     torch_bytes(save_apg_policy(ctrl.policy))),
                           lambda tag, v: writer.add_scalar(tag, v, it), train_wall_s=elapsed(), engagement_seconds=eng_s)
        if cfg.select is not None:  # a candidate of the final selection (train.trainers.selection)
            data = torch_bytes(save_apg_policy(ctrl.policy))
            candidates.save(it, {"policy.pt": lambda p: atomic_write_bytes(p, data)})
        return rec

    unit = "it" if algo == "apg" else "round"
    bar = tqdm(total=total, initial=start, desc=f"train {algo}", unit=unit, disable=not progress, dynamic_ncols=True)
    try:
        with StopRequest(f"{algo} training") as stop:  # Ctrl-C: a checkpoint after the iteration, then stop
            for it in range(start, total):
                scalars, postfix, sim_s = tr.step(it)
                eng_s += sim_s
                n = it + 1
                scalars["train/engagement_seconds"] = eng_s
                for tag, v in scalars.items():
                    writer.add_scalar(tag, v, n)
                bar.set_postfix(**postfix)
                bar.update(1)
                if cfg.eval.freq and n % cfg.eval.freq == 0 and n < total and not stop.requested:
                    evaluate(n)
                if cfg.checkpoint.freq and n % cfg.checkpoint.freq == 0:
                    save_checkpoint(n)
                stop.check(lambda n=n: checkpointer.saved_at == n or save_checkpoint(n))
        bar.close()
        n = total
        if checkpointer.saved_at != n:
            save_checkpoint(n)
        atomic_write_bytes(run / "policy.pt", torch_bytes(save_apg_policy(ctrl.policy)))
        final = evals.final_at(n) or evaluate(n, final=True)
        if not (run / "best_policy.pt").exists():
            shutil.copy(run / "policy.pt", run / "best_policy.pt")
        selection = None
        if cfg.select is not None:
            if n not in candidates.steps():  # the final evaluation was recorded before a kill: keep its policy
                data = torch_bytes(save_apg_policy(ctrl.policy))
                candidates.save(n, {"policy.pt": lambda p: atomic_write_bytes(p, data)})
            selection = select_policy(
                run, cfg, scenario,
                lambda k: APGController.from_config(cfg, load_apg_policy(candidates.path(k), cfg), name=f"{algo} {k}"),
                lambda k: copy_candidate(run, k, ("policy.pt",)),
                per_unit=tr.validation_units)
        result = {"name": cfg.name, "algo": algo, "layout": cfg.layout, "scenario": cfg.scenario, "timesteps": n,
                  "iterations": n, "engagement_seconds": eng_s, "wall_s": elapsed(),
                  "wall_s_this_session": time.perf_counter() - t0, "final_eval": final,
                  "best_eval_hvu_survival": evals.best, "resumed_from": ckpt["timesteps"] if ckpt else None}
        if selection is not None:
            result["selected_step"], result["selection_reason"] = selection["selected_step"], selection["reason"]
        write_json(run / "results.json", result)
    finally:
        bar.close()
        writer.close()
    return result
