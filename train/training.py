"""Training defenders with Stable-Baselines3 on the batched environments.

:func:`train` builds the environment (shared-policy layout: the batched
:class:`~swarm_env.vec_env.HVUDefenseVecEnv`, one slot per engagement x defender; centralised:
one slot per engagement), wraps it in ``VecMonitor`` and ``VecNormalize``, and runs PPO, SAC
or TD3 with

* a tqdm progress bar,
* TensorBoard logs in ``RUN/tb``,
* a periodic evaluation in P0 (by default) through :func:`train.evaluation.evaluate_controller`,
  the same batched Monte Carlo every other controller is judged by; the best model is kept
  (``best_model.zip`` + ``best_vecnormalize.pkl``),
* checkpoints every ``checkpoint.freq`` timesteps, written atomically (temporary file +
  ``os.replace``) together with the VecNormalize statistics and a ``checkpoint.json`` naming the
  newest complete one, so a run killed at any instant (``kill -9`` included) resumes from its
  last complete checkpoint with :func:`train` ``(resume=True)``: the timestep count and the
  TensorBoard run continue.

Resuming restores the weights, optimiser state, timestep count and normalisation statistics;
the environments restart their episodes, so a resumed run is not bit-identical to an
uninterrupted one (an uninterrupted run with the same seed is).
"""

from __future__ import annotations

import io
import json
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecNormalize
from tqdm.auto import tqdm

from agents.policy import PolicyController
from swarm_env import load_scenario
from swarm_env.vec_env import make_vec_env

from .config import TrainConfig, algo_class
from .evaluation import evaluate_controller, summary
from .runs import atomic_write_bytes, make_run_dir, write_json

__all__ = ["build_model", "latest_checkpoint", "train"]


# -- atomic model files -----------------------------------------------------------------------------
def _atomic_save_model(model, path: Path) -> None:
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(path, buf.getvalue())


def _atomic_save_norm(venv: VecNormalize, path: Path) -> None:
    # VecNormalize pickles without its venv (what VecNormalize.save writes)
    atomic_write_bytes(path, pickle.dumps(venv))


def _save_pair(model, venv: VecNormalize | None, folder: Path, prefix: str) -> None:
    _atomic_save_model(model, folder / f"{prefix}model.zip")
    if venv is not None:
        _atomic_save_norm(venv, folder / f"{prefix}vecnormalize.pkl")


def latest_checkpoint(run: Path) -> dict[str, Any] | None:
    """The newest complete checkpoint of a run (from ``checkpoint.json``), or None."""
    meta = run / "checkpoints" / "checkpoint.json"
    if not meta.exists():
        return None
    try:
        info = json.loads(meta.read_text())
    except json.JSONDecodeError as exc:  # cannot happen with atomic writes, but say so clearly
        raise ValueError(f"{meta}: corrupt checkpoint index ({exc}); delete it to restart from scratch") from exc
    if not (run / "checkpoints" / info["model"]).exists():
        raise ValueError(f"{meta} names {info['model']}, which is missing")
    return info


# -- callbacks --------------------------------------------------------------------------------------
class _Progress(BaseCallback):
    def __init__(self, total: int, start: int) -> None:
        super().__init__()
        self.bar = tqdm(total=total, initial=start, desc="train", unit="step", mininterval=1.0, dynamic_ncols=True)
        self._last = start

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self._last)
        self._last = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class _Checkpoint(BaseCallback):
    def __init__(self, run: Path, freq: int, keep: int, cfg: TrainConfig) -> None:
        super().__init__()
        self.dir = run / "checkpoints"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.freq, self.keep, self.cfg = freq, keep, cfg
        self._next = None

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.freq + 1) * self.freq if self.freq else None

    def save(self) -> None:
        n = self.num_timesteps
        venv = self.model.get_vec_normalize_env()
        _save_pair(self.model, venv, self.dir, f"ckpt_{n:012d}_")
        write_json(self.dir / "checkpoint.json", {"timesteps": n, "model": f"ckpt_{n:012d}_model.zip",
                                                  "vecnormalize": f"ckpt_{n:012d}_vecnormalize.pkl" if venv else None,
                                                  "time": time.time()})
        ckpts = sorted(self.dir.glob("ckpt_*_model.zip"))
        for old in ckpts[: -self.keep]:
            old.unlink(missing_ok=True)
            (self.dir / old.name.replace("_model.zip", "_vecnormalize.pkl")).unlink(missing_ok=True)

    def _on_step(self) -> bool:
        if self._next is not None and self.num_timesteps >= self._next:
            self.save()
            self._next += self.freq
        return True


class _Evaluate(BaseCallback):
    """Evaluates the current policy with the project's batched Monte Carlo; keeps the best."""

    def __init__(self, run: Path, cfg: TrainConfig) -> None:
        super().__init__()
        self.run, self.cfg = run, cfg
        self.scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
        self.freq = cfg.eval.freq
        self._next = None
        self.history: list[dict[str, Any]] = []
        self.best = -1.0
        hist_file = run / "eval_history.json"
        if hist_file.exists():
            self.history = json.loads(hist_file.read_text())
            self.best = max((h["hvu_survival"]["mean"] for h in self.history), default=-1.0)

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.freq + 1) * self.freq if self.freq else None

    def evaluate(self) -> dict[str, Any]:
        venv = self.model.get_vec_normalize_env()
        ctrl = PolicyController(self.model, layout=self.cfg.layout, k_attackers=self.cfg.env.k_attackers,
                                k_defenders=self.cfg.env.k_defenders, obs_clip=self.cfg.env.obs_clip,
                                action_repeat=self.cfg.env.action_repeat,
                                obs_rms=venv.obs_rms if venv is not None and venv.norm_obs else None,
                                clip_obs=self.cfg.normalize.clip_obs, residual=self.cfg.policy.residual)
        e = self.cfg.eval
        res = evaluate_controller(ctrl, self.scenario, mode=e.mode, runs=e.episodes, seed=e.seed, layout_seed=e.layout_seed)
        out = summary(res, curves=False)
        out["timesteps"] = int(self.num_timesteps)
        self.history.append(out)
        write_json(self.run / "eval_history.json", self.history)
        hvu = out["hvu_survival"]["mean"]
        self.logger.record("eval/hvu_survival", hvu)
        self.logger.record("eval/attackers_destroyed", out["attackers_destroyed"]["mean"])
        self.logger.record("eval/defenders_lost", out["defenders_lost"]["mean"])
        if hvu > self.best:
            self.best = hvu
            _save_pair(self.model, venv, self.run, "best_")
        return out

    def _on_step(self) -> bool:
        if self._next is not None and self.num_timesteps >= self._next:
            self.evaluate()
            self._next += self.freq
        return True


# -- residual actions -------------------------------------------------------------------------------
class ResidualVecEnv(VecEnvWrapper):
    """Adds a heuristic's action to the policy's: ``a_env = clip(a_policy + u_base / u_max, -1, 1)``.

    Wraps the batched :class:`~swarm_env.vec_env.HVUDefenseVecEnv` directly; the base
    controller sees the simulator's state at the decision (exactly as
    :class:`agents.policy.PolicyController` does at evaluation).
    """

    def __init__(self, venv, base: str) -> None:
        super().__init__(venv)
        from agents import resolve_controller

        self.raw = venv
        self.sim = venv.simulator
        self.base = resolve_controller(base, self.sim.scenario)
        self._u_max = self.sim.scenario.defender_max_accel

    def base_actions(self):
        u = self.base(self.sim.state) / self._u_max
        return u.reshape(self.num_envs, -1).to(torch.float32).numpy()

    def reset(self):
        obs = self.venv.reset()
        if hasattr(self.base, "reset"):
            self.base.reset(self.sim)
        return obs

    def step_async(self, actions):
        import numpy as np

        a = np.asarray(actions, dtype=np.float32)
        if not np.isfinite(a).all():  # let the environment name the slot
            self.venv.step_async(a)
            return
        self.venv.step_async(np.clip(a + self.base_actions(), -1.0, 1.0))

    def step_wait(self):
        return self.venv.step_wait()


# -- model ------------------------------------------------------------------------------------------
def _make_env(cfg: TrainConfig, norm_from: Path | None = None):
    venv = make_vec_env(n_envs=cfg.n_envs, layout=cfg.layout, seed=cfg.seed, **cfg.env_kwargs())
    if cfg.policy.residual:
        venv = ResidualVecEnv(venv, cfg.policy.residual)
    venv = VecMonitor(venv)
    gamma = cfg.algo_kwargs.get("gamma", 0.99)
    if norm_from is not None:
        with open(norm_from, "rb") as fh:
            try:
                norm = pickle.load(fh)
            except Exception as exc:
                raise ValueError(f"{norm_from}: corrupt VecNormalize statistics ({exc})") from exc
        norm.set_venv(venv)
        norm.training = True
        return norm
    if cfg.normalize.obs or cfg.normalize.reward:
        return VecNormalize(venv, norm_obs=cfg.normalize.obs, norm_reward=cfg.normalize.reward,
                            clip_obs=cfg.normalize.clip_obs, gamma=gamma)
    return venv


def build_model(cfg: TrainConfig, venv, tensorboard_log: str | None):
    cls = algo_class(cfg.algo)
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.policy.activation]
    pk: dict[str, Any] = {"net_arch": list(cfg.policy.net_arch), "activation_fn": act}
    if cfg.policy.log_std_init is not None and cfg.algo == "ppo":
        pk["log_std_init"] = cfg.policy.log_std_init
    return cls("MlpPolicy", venv, seed=cfg.seed, verbose=0, tensorboard_log=tensorboard_log, policy_kwargs=pk,
               device=cfg.device, **cfg.algo_kwargs)


def _actor_actions(model, obs: torch.Tensor) -> torch.Tensor:
    """The policy's deterministic action for ``obs``, differentiable (PPO: Gaussian mean)."""
    if hasattr(model, "actor"):  # SAC, TD3: tanh-squashed deterministic actor
        try:
            return model.actor(obs, deterministic=True)
        except TypeError:
            return model.actor(obs)
    return model.policy.get_distribution(obs).distribution.mean


def pretrain(model, venv, cfg: TrainConfig) -> dict[str, float]:
    """Behaviour cloning of ``cfg.pretrain.controller`` into the policy (see PretrainSection).

    The heuristic drives the training VecEnv (its own batched simulator, so the demonstrations
    come from the training distribution of layouts); slots of dead defenders are left out.
    """
    from agents import resolve_controller

    p = cfg.pretrain
    assert p is not None
    raw = venv
    residual = None
    while hasattr(raw, "venv"):
        if isinstance(raw, ResidualVecEnv):
            residual = raw
        raw = raw.venv
    sim = raw.simulator
    expert = resolve_controller(p.controller, sim.scenario)
    u_max = sim.scenario.defender_max_accel
    obs = venv.reset()
    if hasattr(expert, "reset"):
        expert.reset(sim)
    xs, ys = [], []
    for _ in range(p.decisions):
        st = sim.state
        a = (expert(st) / u_max).clamp(-1, 1).to(torch.float32)
        act = a.reshape(venv.num_envs, -1).numpy()
        if residual is not None:  # the policy's part of the expert's action
            act = act - residual.base_actions()
        if raw.layout == "shared":
            keep = st.defender_alive.reshape(-1).numpy() if sim.mode in ("P0", "P3") else slice(None)
            xs.append(obs[keep])
            ys.append(act[keep])
        else:
            xs.append(obs)
            ys.append(act)
        obs, _, _, _ = venv.step(act)
    import numpy as np

    x = torch.as_tensor(np.concatenate(xs), dtype=torch.float32)
    y = torch.as_tensor(np.concatenate(ys), dtype=torch.float32)
    params = [q for q in model.policy.parameters() if q.requires_grad]
    opt = torch.optim.Adam(params, lr=p.lr)
    g = torch.Generator().manual_seed(cfg.seed)

    def mse() -> float:
        with torch.no_grad():
            return float(torch.nn.functional.mse_loss(_actor_actions(model, x), y))

    initial = mse()
    for _ in range(p.epochs):
        perm = torch.randperm(len(x), generator=g)
        for i in range(0, len(x), p.batch_size):
            idx = perm[i : i + p.batch_size]
            loss = torch.nn.functional.mse_loss(_actor_actions(model, x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    if hasattr(model, "actor_target"):  # keep the off-policy targets consistent with the clone
        model.actor_target.load_state_dict(model.actor.state_dict())
    venv.reset()
    return {"samples": len(x), "initial_mse": initial, "final_mse": mse()}


def train(cfg: TrainConfig, out: str | Path, *, resume: bool = False, argv: list[str] | None = None,
          progress: bool = True) -> dict[str, Any]:
    """Train per ``cfg`` into the run folder ``out`` (or continue it with ``resume=True``).

    Returns the run summary (also written to ``RUN/results.json``).
    """
    run = Path(out)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    ckpt = latest_checkpoint(run) if resume else None
    if resume and not (run / "config.yaml").exists():
        raise FileNotFoundError(f"--resume {run}: not a training run folder (no config.yaml)")
    if not resume:
        if (run / "checkpoints").exists():
            raise FileExistsError(f"{run} already holds a training run; use --resume {run} or a new --out")
        make_run_dir(run, {"train": cfg.to_dict()}, argv=argv, seed=cfg.seed)
    cls = algo_class(cfg.algo)
    tb = str(run / "tb")
    if ckpt is not None:
        cdir = run / "checkpoints"
        venv = _make_env(cfg, cdir / ckpt["vecnormalize"] if ckpt.get("vecnormalize") else None)
        try:
            model = cls.load(str(cdir / ckpt["model"]), env=venv, device=cfg.device, tensorboard_log=tb)
        except Exception as exc:
            raise ValueError(f"{cdir / ckpt['model']}: cannot load the checkpoint ({exc})") from exc
        start = int(model.num_timesteps)
        print(f"resuming {run} from {ckpt['model']} at {start} timesteps")
    else:
        venv = _make_env(cfg)
        model = build_model(cfg, venv, tb)
        start = 0
        if cfg.pretrain is not None:
            info = pretrain(model, venv, cfg)
            write_json(run / "pretrain.json", info)
            print(f"behaviour cloning from {cfg.pretrain.controller!r}: {info['samples']} samples, "
                  f"action MSE {info['initial_mse']:.4f} -> {info['final_mse']:.4f}")
    remaining = cfg.total_timesteps - start
    evaluator = _Evaluate(run, cfg)
    checkpointer = _Checkpoint(run, cfg.checkpoint.freq, cfg.checkpoint.keep, cfg)
    callbacks = [evaluator, checkpointer]
    if progress:
        callbacks.insert(0, _Progress(cfg.total_timesteps, start))
    t0 = time.perf_counter()
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=CallbackList(callbacks), reset_num_timesteps=ckpt is None,
                    tb_log_name="run")
    wall = time.perf_counter() - t0
    checkpointer.init_callback(model)
    checkpointer.save()
    norm = model.get_vec_normalize_env()
    _save_pair(model, norm, run, "")
    evaluator.init_callback(model)
    final = evaluator.evaluate()
    model.logger.dump(model.num_timesteps)
    if not (run / "best_model.zip").exists():
        shutil.copy(run / "model.zip", run / "best_model.zip")
    result = {
        "name": cfg.name, "algo": cfg.algo, "layout": cfg.layout, "scenario": cfg.scenario,
        "timesteps": int(model.num_timesteps), "wall_s_this_session": wall,
        "final_eval": final, "best_eval_hvu_survival": evaluator.best,
        "resumed_from": ckpt["timesteps"] if ckpt else None,
    }
    write_json(run / "results.json", result)
    venv.close()
    return result
