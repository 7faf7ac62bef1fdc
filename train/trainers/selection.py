"""Model selection on validation draws (``select:`` of a training config), for every trainer.

The periodic evaluation of a run (``eval:``: e.g. 100 P0 runs on layout 0) is a progress log; as a
selector it is weak: rounds tie on it, and the first of a tie was kept, so a run folder could load
an early policy that is worse on unseen layouts than its final one. With ``select:`` set:

* every periodic evaluation also keeps the policy it evaluated as a *candidate*
  (``RUN/candidates/<n>_policy.pt``, with its normalisation statistics for SB3), the final one too;
* at the end every candidate is evaluated on the same validation draws: ``select.layouts`` attacker
  layouts from the training distribution (training layout seeds of their own offset, disjoint from
  the layouts the trainers draw and from the held-out ones) against the defenders the run trains
  with (``env.layout_seed``, else ``eval.layout_seed``), ``select.runs`` P0 realisations each, with
  one simulator seed: every candidate meets the same layouts and the same P0 draws (paired);
* the paired difference of each earlier candidate to the final one is the mean over layouts of the
  per-layout difference of HVU survival, with a t interval over the layouts (layouts the random
  effect);
* the run folder loads (``best_policy.pt``) the final policy unless an earlier candidate is better
  by that interval (its lower end above 0); among several such, the one with the highest validation
  mean. Ties therefore prefer the later policy. ``selection.json`` lists every candidate, its
  validation survival, its difference to the final with the interval, the choice and why;
  ``best.json`` says the same in one line.
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..runs import write_json

__all__ = ["CANDIDATES", "Candidates", "candidate_controller", "choose", "copy_candidate", "paired_difference",
           "select_policy", "validation_layout_seeds"]

CANDIDATES = "candidates"
_NAME = re.compile(r"^(\d{12})_(policy\.pt|vecnormalize\.npz|model\.zip)$")
#: offset (of :func:`swarm_env.sim.rng.training_layout_seeds`) of the validation layouts: far from the
#: trainers' own offsets (their config seed)
VALIDATION_OFFSET = 99


def validation_layout_seeds(n: int, train_seed: int) -> list[int]:
    """``n`` validation layout seeds from the training distribution, disjoint from the training pool
    of a run seeded ``train_seed`` (``training_layout_seeds(..., offset=train_seed)``) and from the
    held-out layouts."""
    from swarm_env.sim.rng import training_layout_seeds

    offset = VALIDATION_OFFSET if train_seed != VALIDATION_OFFSET else VALIDATION_OFFSET - 1
    return training_layout_seeds(n, offset=offset)


class Candidates:
    """The candidate policies of a run (``RUN/candidates``): ``<n>_policy.pt`` and its companions."""

    def __init__(self, run: Path) -> None:
        self.dir = run / CANDIDATES

    def path(self, n: int, kind: str = "policy.pt") -> Path:
        return self.dir / f"{int(n):012d}_{kind}"

    def save(self, n: int, writers: dict[str, Callable[[Path], None]]) -> None:
        """Write candidate ``n``: ``writers`` maps a kind (``policy.pt``, ``vecnormalize.npz``,
        ``model.zip``) to a function writing that file (atomically) at the path it is given."""
        self.dir.mkdir(parents=True, exist_ok=True)
        for kind, write in writers.items():
            write(self.path(n, kind))

    def steps(self) -> list[int]:
        """The timesteps (iterations, rounds) of the complete candidates, in order."""
        if not self.dir.exists():
            return []
        out = set()
        for p in self.dir.iterdir():
            m = _NAME.match(p.name)
            if m and m.group(2) == "policy.pt":
                out.add(int(m.group(1)))
        return sorted(out)

    def discard_after(self, n: int) -> None:
        """Drop the candidates of a killed session's discarded segment (after the resumed checkpoint)."""
        if not self.dir.exists():
            return
        for p in self.dir.iterdir():
            m = _NAME.match(p.name)
            if m and int(m.group(1)) > n:
                p.unlink(missing_ok=True)


def _t_quantile(level: float, dof: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.5 + level / 2, dof))


def paired_difference(a: np.ndarray, b: np.ndarray, level: float = 0.95) -> dict[str, float]:
    """Mean of ``a - b`` over paired units (layouts) with a ``level`` t interval over them."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    n = d.size
    mean = float(d.mean())
    if n < 2:
        return {"mean": mean, "lo": -math.inf, "hi": math.inf}
    half = _t_quantile(level, n - 1) * float(d.std(ddof=1)) / math.sqrt(n)
    return {"mean": mean, "lo": mean - half, "hi": mean + half}


def choose(by: dict[int, np.ndarray], level: float = 0.95, unit: str = "layouts") -> tuple[int, str, dict[int, dict[str, float]]]:
    """The rule of the module docstring on per-layout validation survivals ``by`` (step -> (L,) array,
    the same layouts and draws for every step): ``(chosen step, reason, step -> difference to the final)``."""
    steps = sorted(by)
    final = steps[-1]
    diffs = {n: paired_difference(by[n], by[final], level) for n in steps}
    better = [n for n in steps[:-1] if diffs[n]["lo"] > 0]
    n_layouts = len(by[final])
    if better:
        pick = max(better, key=lambda n: (float(np.mean(by[n])), n))
        d = diffs[pick]
        return pick, (f"step {pick} beats the final policy (step {final}) on the validation draws by "
                      f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] (the {level:.0%} paired interval over "
                      f"{n_layouts} {unit} excludes 0)"), diffs
    return final, (f"the final policy (step {final}): no earlier candidate is better by the {level:.0%} paired "
                   f"interval over {n_layouts} validation {unit} (ties prefer the later policy)"), diffs


def select_policy(run: Path, cfg: Any, scenario: Any, controller: Callable[[int], Any],
                  install: Callable[[int], None], per_unit: Callable[[Any], Any] | None = None) -> dict[str, Any]:
    """Evaluate the run's candidates on the validation draws and install the chosen one.

    Args:
        run: the run folder; cfg: its TrainConfig (``cfg.select`` set); scenario: its scenario.
        controller: candidate step -> the controller of that candidate.
        install: candidate step -> copies its files to the run's ``best_*`` files.
        per_unit: the trainer's own validation (a task's validation draws, :mod:`train.trainers.dagger`):
            controller -> ``(per-draw survivals, info with "draws", "hvu_survival", "wall_s")``, the same
            draws and P0 numbers for every candidate; None, or a call returning None: the layouts above.

    Returns:
        The content of ``selection.json`` (also written, with ``best.json``).
    """
    from ..evaluation import evaluate_controller

    sel = cfg.select
    steps = Candidates(run).steps()
    if not steps:
        raise RuntimeError(f"{run}: no candidate policies to select from ({CANDIDATES}/ is empty)")
    layouts = validation_layout_seeds(sel.layouts, cfg.seed)
    defenders = cfg.env.layout_seed if cfg.env.layout_seed is not None else (cfg.eval.layout_seed or 0)
    rows: list[dict[str, Any]] = []
    by: dict[int, np.ndarray] = {}
    own = None
    for n in steps:
        ctrl = controller(n)
        got = per_unit(ctrl) if per_unit is not None else None
        if got is not None:
            by[n], own = np.asarray(got[0], dtype=np.float64), got[1]
            rows.append({"step": n, "hvu_survival": own["hvu_survival"], "wall_s": own["wall_s"]})
            continue
        res = evaluate_controller(ctrl, scenario, mode="P0", runs=sel.runs, seed=sel.seed,
                                  layout_seed=defenders, attacker_layouts=layouts)
        by[n] = np.asarray(res["hvu_survival_by_layout"], dtype=np.float64)
        rows.append({"step": n, "hvu_survival": res["hvu_survival_layout_mean"], "wall_s": res["wall_s"]})
    final = steps[-1]
    pick, reason, diffs = choose(by, sel.level, "layouts" if own is None else "draws")
    for row in rows:
        row["minus_final"] = diffs[row["step"]]
    chosen = next(r for r in rows if r["step"] == pick)
    install(pick)
    validation = {"layouts": layouts, "runs_per_layout": sel.runs, "seed": sel.seed, "defenders_layout_seed":
                  defenders, "mode": "P0", "level": sel.level,
                  "note": "training-distribution layouts (training_layout_seeds offset "
                          f"{VALIDATION_OFFSET}), disjoint from the training pool and the held-out layouts; "
                          "every candidate on the same layouts and P0 draws"}
    if own is not None:
        validation = {"draws": own["draws"], "runs_per_draw": sel.runs, "seed": sel.seed, "mode": "P0", "level": sel.level,
                      "note": "the task's validation draws (training distribution, their own seed stream, disjoint "
                              "from the training pool and the held-out draws); per-draw Rao-Blackwellised survival; "
                              "every candidate on the same draws and P0 draws"}
    out = {
        "loads": "best_policy.pt", "selected_step": chosen["step"], "final_step": final, "reason": reason,
        "validation": validation, "candidates": rows,
    }
    write_json(run / "selection.json", out)
    write_json(run / "best.json", {"timesteps": chosen["step"], "hvu_survival": chosen["hvu_survival"]["mean"],
                                   "selected_by": "validation (selection.json)", "reason": reason})
    print(f"model selection: {reason}")
    return out


def candidate_controller(run: Path, cfg: Any, n: int) -> Any:
    """The controller of candidate ``n`` of ``run`` (trained per ``cfg``, its TrainConfig): an
    :class:`~agents.feedback.APGController` for ``algo: apg`` / ``dagger``, else a
    :class:`~agents.policy.PolicyController` with the candidate's normalisation statistics.
    Weights only (``torch.load(weights_only=True)``)."""
    c = Candidates(run)
    path = c.path(n)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no candidate {n} in {run} (it has {c.steps()})")
    if cfg.algo in ("apg", "dagger"):
        from agents.feedback import APGController, load_apg_policy

        return APGController.from_config(cfg, load_apg_policy(path, cfg), name=f"{cfg.algo} {n}")
    from agents.policy import PolicyController

    norm = c.path(n, "vecnormalize.npz")
    return PolicyController.from_files(cfg, path, norm if norm.exists() else None, name=f"step {n}")


def copy_candidate(run: Path, n: int, kinds: tuple[str, ...]) -> None:
    """Copy candidate ``n``'s files to ``RUN/best_<kind>`` (the files a run folder loads)."""
    c = Candidates(run)
    for kind in kinds:
        src = c.path(n, kind)
        if src.exists():
            tmp = run / f".best_{kind}.tmp"
            shutil.copy(src, tmp)
            tmp.replace(run / f"best_{kind}")
