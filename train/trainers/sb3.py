"""Training defenders with Stable-Baselines3 on the batched environments (``algo: ppo | sac | td3``).

:func:`train` builds the environment (shared-policy layout: the batched
:class:`~swarm_env.envs.vec_env.HVUDefenseVecEnv`, one slot per engagement x defender; centralised:
one slot per engagement), wraps it in ``VecMonitor`` and ``VecNormalize``, and runs PPO, SAC
or TD3 with

* a tqdm progress bar,
* TensorBoard logs in ``RUN/tb``,
* a periodic evaluation in P0 (by default) through :func:`train.evaluation.evaluate_controller`,
  the same batched Monte Carlo every other controller is judged by; the best model is kept
  (``best_policy.pt`` + ``best_vecnormalize.npz``, ``best.json`` says from which timestep),
* checkpoints every ``checkpoint.freq`` timesteps, written atomically (temporary file +
  ``os.replace``) together with the VecNormalize statistics and a ``checkpoint.json`` naming the
  newest complete one, so a run killed at any instant (``kill -9`` included) resumes from its
  last complete checkpoint with :func:`train` ``(resume=True)``: the timestep count and the
  TensorBoard run continue.

Files: everything the project reads back is its own format, which cannot run code when read:
``policy.pt`` (the policy's tensors and spaces) and ``ckpt_*_state.pt`` (weights, optimiser
state, timestep count), read with ``torch.load(weights_only=True)``; ``vecnormalize.npz`` (the
statistics as arrays, read with ``allow_pickle=False``); JSON. ``model.zip`` /
``best_model.zip`` are written for SB3 users (``PPO.load``, rl-zoo3) and never read back: an
SB3 zip is a third-party format whose cloudpickle payload runs code when loaded.

A run folder is locked while a training writes to it (a second ``train`` on it fails at once).
Resuming restores the weights, optimiser state, timestep count and normalisation statistics,
drops what the killed session did after that checkpoint (later evaluations from
``eval_history.json``, a best model found there, later checkpoints, TensorBoard steps: the
event log is purged from the checkpoint's step on) and the temporary files of a write the kill
interrupted. Resuming a finished run does nothing (or only the final evaluation, when the kill
came during it). The environments restart their episodes, so a resumed run is not bit-identical
to an uninterrupted one (an uninterrupted run with the same seed is).
"""

from __future__ import annotations

import io
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecNormalize
from tqdm.auto import tqdm

from agents.policy import (
    NORM_FORMAT,
    POLICY_FORMAT,
    PolicyController,
    load_normalization,
    sb3_policy_class,
    sb3_policy_kwargs,
)
from agents.spec import algo_class
from swarm_env import load_scenario
from swarm_env.envs.vec_env import make_vec_env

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
from .selection import Candidates, candidate_controller, copy_candidate, select_policy

__all__ = ["AnchorPenalty", "AtEachStep", "ResidualVecEnv", "TeacherLabels", "ValueNormUpdate", "build_model", "observed_state", "pretrain", "train_sb3", "zero_action_layer"]


# -- the run's files (atomic; the ones read back cannot run code) ------------------------------------
STATE_FORMAT = "swarm-engage training state v1"


def _algo_name(model) -> str:
    return type(model).__name__.lower()


def _save_policy(model, path: Path) -> None:
    """The policy's weights and spaces (tensors only: ``agents.policy.load_policy_file`` reads them)."""
    obs, act = model.observation_space, model.action_space
    atomic_write_bytes(path, torch_bytes({
        "format": POLICY_FORMAT, "algo": _algo_name(model), "state_dict": model.policy.state_dict(),
        "observation_low": torch.as_tensor(obs.low), "observation_high": torch.as_tensor(obs.high),
        "action_low": torch.as_tensor(act.low), "action_high": torch.as_tensor(act.high),
    }))


def _save_norm(venv: VecNormalize, path: Path) -> None:
    """VecNormalize's statistics and settings as plain arrays (``agents.policy.load_normalization``)."""
    empty = np.zeros(0)
    obs = venv.obs_rms if venv.norm_obs else None
    buf = io.BytesIO()
    np.savez(buf, format=np.array(NORM_FORMAT), obs_mean=obs.mean if obs else empty, obs_var=obs.var if obs else empty,
             obs_count=np.array(obs.count if obs else 0.0), ret_mean=np.asarray(venv.ret_rms.mean),
             ret_var=np.asarray(venv.ret_rms.var), ret_count=np.array(venv.ret_rms.count),
             clip_obs=np.array(venv.clip_obs), clip_reward=np.array(venv.clip_reward), gamma=np.array(venv.gamma),
             epsilon=np.array(venv.epsilon), norm_obs=np.array(venv.norm_obs), norm_reward=np.array(venv.norm_reward))
    atomic_write_bytes(path, buf.getvalue())


def _save_pair(model, venv: VecNormalize | None, folder: Path, prefix: str) -> None:
    """``{prefix}policy.pt`` and ``{prefix}vecnormalize.npz`` (ours), and ``{prefix}model.zip`` for SB3 users."""
    _save_policy(model, folder / f"{prefix}policy.pt")
    if venv is not None:
        _save_norm(venv, folder / f"{prefix}vecnormalize.npz")
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(folder / f"{prefix}model.zip", buf.getvalue())


def save_candidate(model, venv: VecNormalize | None, run: Path, n: int) -> None:
    """The policy at step ``n`` as a candidate of :mod:`train.trainers.selection` (policy.pt, statistics, zip)."""
    writers = {"policy.pt": lambda p: _save_policy(model, p)}
    if venv is not None:
        writers["vecnormalize.npz"] = lambda p: _save_norm(venv, p)

    def zip_(path: Path) -> None:
        buf = io.BytesIO()
        model.save(buf)
        atomic_write_bytes(path, buf.getvalue())

    writers["model.zip"] = zip_
    Candidates(run).save(n, writers)


def _select(cfg: TrainConfig, run: Path) -> dict[str, Any]:
    """:func:`train.trainers.selection.select_policy` over the run's SB3 candidates."""
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    return select_policy(run, cfg, scenario, lambda n: candidate_controller(run, cfg, n),
                         lambda n: copy_candidate(run, n, ("policy.pt", "vecnormalize.npz", "model.zip")))


def _save_state(model, path: Path) -> None:
    """Everything a resumed run needs of the algorithm: state dicts, torch variables, counters."""
    from stable_baselines3.common.save_util import recursive_getattr

    _, variables = model._get_torch_save_params()
    atomic_write_bytes(path, torch_bytes({
        "format": STATE_FORMAT, "algo": _algo_name(model), "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)), "params": model.get_parameters(),
        "variables": {n: recursive_getattr(model, n).detach().cpu().clone() for n in variables},
    }))


def _load_state(model, path: Path) -> None:
    """Restore :func:`_save_state`'s file into a freshly built ``model`` (``weights_only``: no code runs)."""
    from stable_baselines3.common.save_util import recursive_getattr

    data = read_state_file(path, STATE_FORMAT)
    if data.get("algo") != _algo_name(model):
        raise ValueError(f"{path}: cannot load the checkpoint (a {data.get('algo')} state, the config says "
                         f"{_algo_name(model)})")
    try:
        model.set_parameters(data["params"], exact_match=True, device=model.device)
        with torch.no_grad():
            for name, value in data["variables"].items():
                recursive_getattr(model, name).copy_(value)
        model.num_timesteps = int(data["num_timesteps"])
        model._n_updates = int(data["n_updates"])
    except (KeyError, AttributeError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: cannot load the checkpoint (it does not match config.yaml: "
                         f"{str(exc).splitlines()[0]})") from None


# -- callbacks --------------------------------------------------------------------------------------
class _Progress(BaseCallback):
    def __init__(self, total: int, start: int) -> None:
        super().__init__()
        self.bar = tqdm(total=total, initial=start, desc="train", unit="step", mininterval=1.0, dynamic_ncols=True)
        self._last = start

    def _on_step(self) -> bool:
        # SB3 rounds the run up to whole rollouts (n_steps x envs): the bar stops at the config's total
        done = min(self.num_timesteps, self.bar.total)
        self.bar.update(done - self._last)
        self._last = done
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class _Checkpoint(BaseCallback):
    """Checkpoints every ``freq`` timesteps into the run's :class:`~train.runs.Checkpoints` series."""

    def __init__(self, series: Checkpoints, freq: int) -> None:
        super().__init__()
        self.series, self.freq = series, freq
        self._next = None

    @property
    def saved_at(self) -> int | None:
        return self.series.saved_at

    def _on_training_start(self) -> None:
        self._next = (self.model.num_timesteps // self.freq + 1) * self.freq if self.freq else None

    def save(self) -> None:
        n = int(self.model.num_timesteps)  # the model's count (the callback's is set only inside learn())
        venv = self.model.get_vec_normalize_env()
        self.series.write(n, lambda path: _save_state(self.model, path),
                          None if venv is None else (lambda path: _save_norm(venv, path)))

    def _on_step(self) -> bool:
        if self._next is not None and self.num_timesteps >= self._next:
            self.save()
            self._next += self.freq
        return True


class _Evaluate(BaseCallback):
    """Evaluates the current policy with the project's batched Monte Carlo; keeps the best (:class:`EvalLog`)."""

    def __init__(self, run: Path, cfg: TrainConfig, resumed_at: int | None = None) -> None:
        super().__init__()
        self.run, self.cfg = run, cfg
        self.scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
        self.freq = cfg.eval.freq
        self._next = None
        self.log = EvalLog(run, resumed_at)
        self._t0 = time.perf_counter()

    @property
    def best(self) -> float:
        return self.log.best

    def _on_training_start(self) -> None:
        self._next = (self.model.num_timesteps // self.freq + 1) * self.freq if self.freq else None
        initialised = self.cfg.policy.residual or self.cfg.pretrain is not None or self.cfg.anchor is not None
        if self.freq and initialised and self.model.num_timesteps == 0 and not self.log.history:
            # a residual policy starts as its base (near-zero correction), a cloned or anchored one as
            # its teacher: evaluated at timestep 0 the initial policy is in the log and enters the
            # best-model selection, so the kept best_policy.pt is never worse than it on this
            # evaluation (PPO fine-tuning can degrade it: docs/ppo_p2_drift.md)
            out = self.evaluate()
            self.logger.dump(0)
            h = out["hvu_survival"]
            what = (f"the residual's base {self.cfg.policy.residual!r}" if self.cfg.policy.residual
                    else "the initialised policy")
            tqdm.write(f"timestep 0 ({what}, before training): HVU survival "
                       f"{h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}] over {out['runs']} runs", file=sys.stderr)

    def evaluate(self, final: bool = False) -> dict[str, Any]:
        venv = self.model.get_vec_normalize_env()
        ctrl = PolicyController(self.model, layout=self.cfg.layout, k_attackers=self.cfg.env.k_attackers,
                                k_defenders=self.cfg.env.k_defenders, obs_clip=self.cfg.env.obs_clip,
                                action_repeat=self.cfg.env.action_repeat,
                                obs_rms=venv.obs_rms if venv is not None and venv.norm_obs else None,
                                clip_obs=self.cfg.normalize.clip_obs, residual=self.cfg.policy.residual,
                                critic_state=self.cfg.policy.critic_policy)
        res = evaluate_training(ctrl, self.cfg, self.scenario)
        n = int(self.model.num_timesteps)  # the model's count (the callback's is set only inside learn())
        sc = self.scenario
        per_step = sc.n_defenders if self.cfg.layout == "shared" else 1  # slots per engagement
        decision_s = (self.cfg.env.action_repeat or max(1, round(0.5 / sc.dt))) * sc.dt
        out = self.log.record(res, n, final, lambda: _save_pair(self.model, venv, self.run, "best_"),
                              self.logger.record, train_wall_s=time.perf_counter() - self._t0,
                              engagement_seconds=n / per_step * decision_s)
        if self.cfg.select is not None:  # the policy just evaluated is a candidate of the final selection
            save_candidate(self.model, venv, self.run, n)
        return out

    def final(self) -> dict[str, Any]:
        """The final evaluation; one already recorded at this timestep (a kill came after it) is reused."""
        return self.log.final_at(int(self.model.num_timesteps)) or self.evaluate(final=True)

    def _on_step(self) -> bool:
        if self._next is not None and self.num_timesteps >= self._next:
            self.evaluate()
            self._next += self.freq
        return True


class ValueNormUpdate(BaseCallback):
    """Folds each rollout's returns into the value normalisation of a
    :class:`agents.central_critic.CentralCriticPolicy` (after SB3 computed them, before the update)."""

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.model.policy.value_net.update(self.model.rollout_buffer.returns)


# -- what a controller beside the policy sees ---------------------------------------------------------
def observed_state(venv):
    """The simulator's state as the policy observes it (:func:`swarm_env.envs.episode.policy_view`):
    with a conditional P0 reward the simulator still draws the HVU's loss, but the engagement goes
    on as the world conditioned on its survival and the policy's observation shows the HVU alive.
    A controller acting or labelling beside the policy (the residual's base, a teacher) must see
    that same state: on the raw state it saw the HVU destroyed (``hvu_q = 0``, a state the DAgger
    student never met in its own P0 rollouts, which stop at the HVU's loss) and its actions there
    were labels for observations that show the HVU alive (issue 28)."""
    from swarm_env.envs.episode import policy_view

    while hasattr(venv, "venv"):
        venv = venv.venv
    return policy_view(venv.simulator.state, venv.config.hvu_conditional)


# -- controllers on a de-synchronised batch ---------------------------------------------------------
class AtEachStep:
    """Calls a controller on the VecEnv's batch whose engagements are at different steps.

    The VecEnv resets each engagement when it ends (in P0 at the HVU's loss), so its engagements
    drift apart in time; a time-indexed controller (a plan tracker, the DAgger student residual on a
    plan, whose plan features are at one time) is written for one evaluation batch at one step and
    refuses such a state (ValueError "...same step..."). Once it has refused, every call on a
    de-synchronised state is made once per distinct step, on the whole state with its ``step``
    replaced by that step (so the controller's shapes and per-engagement state stay the batch's),
    keeping the rows of the engagements at that step. A controller that does not depend on the
    step (greedy pursuit) is called once, as before.
    """

    def __init__(self, ctrl) -> None:
        self.ctrl = ctrl
        self.grouped = False

    def reset(self, sim) -> None:
        if hasattr(self.ctrl, "reset"):
            self.ctrl.reset(sim)

    def __call__(self, state) -> torch.Tensor:
        import dataclasses

        steps = state.step
        if not bool((steps != steps[0]).any()):
            return self.ctrl(state)
        if not self.grouped:
            try:
                return self.ctrl(state)
            except ValueError as exc:
                if "same step" not in str(exc):
                    raise
                self.grouped = True
        out = None
        for k in torch.unique(steps).tolist():
            rows = steps == k
            u = self.ctrl(dataclasses.replace(state, step=torch.full_like(steps, k)))
            out = torch.zeros_like(u) if out is None else out
            out[rows] = u[rows]
        return out


class TeacherLabels(VecEnvWrapper):
    """Records a teacher's action (in the policy's units: the residual base subtracted) for every slot
    at every decision, for :class:`AnchorPenalty`. Wraps the raw VecEnv (below the residual wrapper)."""

    def __init__(self, venv, teacher: str, residual: ResidualVecEnv | None = None) -> None:
        super().__init__(venv)
        from agents import resolve_controller

        self.sim = venv.simulator
        self.raw = venv
        self.teacher = AtEachStep(resolve_controller(teacher, self.sim.scenario))
        self.residual = residual
        self._u_max = self.sim.scenario.defender_max_accel
        self.labels: list[np.ndarray] = []

    def label(self) -> np.ndarray:
        with torch.no_grad():  # a trained teacher (the DAgger student) is a torch module
            a = (self.teacher(observed_state(self.raw)) / self._u_max).clamp(-1, 1).to(torch.float32)
        act = a.reshape(self.num_envs, -1).numpy()
        return act - self.residual.base_actions() if self.residual is not None else act

    def reset(self):
        obs = self.venv.reset()
        if hasattr(self.teacher, "reset"):
            self.teacher.reset(self.sim)
        return obs

    def step_async(self, actions):
        self.labels.append(self.label())
        self.venv.step_async(actions)

    def step_wait(self):
        return self.venv.step_wait()


class AnchorPenalty(BaseCallback):
    """The decaying BC penalty of ``anchor:`` (:class:`train.config.AnchorSection`): after each PPO
    update (at the start of the next rollout) ``epochs`` passes of Adam on ``MSE(actor mean, teacher
    label)`` over the last rollout's living slots, at the learning rate times ``coef(t)`` (Adam's step
    is invariant to the scale of the loss: a coefficient on the loss would change nothing, so it
    scales the step). Logs ``anchor/coef`` and ``anchor/mse``."""

    def __init__(self, cfg: TrainConfig, labels: TeacherLabels) -> None:
        super().__init__()
        self.cfg, self.labels = cfg, labels
        self._pending: tuple[torch.Tensor, torch.Tensor] | None = None
        self._opt = None

    def coef(self) -> float:
        a = self.cfg.anchor
        return a.coef * max(0.0, 1.0 - self.model.num_timesteps / a.decay_timesteps)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        n = buf.buffer_size
        lab = np.stack(self.labels.labels[-n:])  # (n_steps, n_envs, act)
        self.labels.labels.clear()
        obs = torch.as_tensor(buf.observations.reshape(n * buf.n_envs, -1), dtype=torch.float32)
        y = torch.as_tensor(lab.reshape(n * buf.n_envs, -1), dtype=torch.float32)
        d = getattr(self.model.policy, "actor_dim", obs.shape[1])  # a critic row keeps the state when dead
        keep = obs[:, :d].abs().sum(-1) > 0  # the absorbing dead observation: the defender's own columns zero
        self._pending = (obs[keep], y[keep])

    def _on_rollout_start(self) -> None:  # after the PPO update of the last rollout
        if self._pending is None:
            return
        x, y = self._pending
        self._pending = None
        c = self.coef()
        if c <= 0 or len(x) == 0:
            return
        pol = self.model.policy
        if self._opt is None:
            params = [p for p in pol.parameters() if p.requires_grad]
            self._opt = torch.optim.Adam(params, lr=float(self.model.lr_schedule(1.0)))
        # Adam's step does not depend on the scale of the loss (c * MSE moves the weights as MSE does),
        # so the coefficient scales the anchor's step size: lr * c(t), decaying with c
        for group in self._opt.param_groups:
            group["lr"] = float(self.model.lr_schedule(1.0)) * c
        g = torch.Generator().manual_seed(self.cfg.seed + int(self.model.num_timesteps))
        bs = self.cfg.anchor.batch_size
        for _ in range(self.cfg.anchor.epochs):
            perm = torch.randperm(len(x), generator=g)
            for i in range(0, len(x), bs):
                idx = perm[i : i + bs]
                loss = torch.nn.functional.mse_loss(_actor_actions(self.model, x[idx]), y[idx])
                self._opt.zero_grad()
                loss.backward()
                self._opt.step()
        with torch.no_grad():
            mse = float(torch.nn.functional.mse_loss(_actor_actions(self.model, x), y))
        self.logger.record("anchor/coef", c)
        self.logger.record("anchor/mse", mse)


class _Stop(BaseCallback):
    """Ctrl-C (:class:`~train.runs.StopRequest`): at the start of the next rollout (after the last update, so
    the weights and the timestep count agree) write a checkpoint, then stop."""

    def __init__(self, stop: StopRequest, checkpointer: _Checkpoint) -> None:
        super().__init__()
        self.stop, self.checkpointer = stop, checkpointer

    def _on_rollout_start(self) -> None:
        self.stop.check(lambda: self.checkpointer.saved_at == self.model.num_timesteps or self.checkpointer.save())

    def _on_step(self) -> bool:
        return True


# -- residual actions -------------------------------------------------------------------------------
class ResidualVecEnv(VecEnvWrapper):
    """Adds a heuristic's action to the policy's: ``a_env = clip(a_policy + u_base / u_max, -1, 1)``.

    Wraps the batched :class:`~swarm_env.envs.vec_env.HVUDefenseVecEnv` directly; the base
    controller sees the simulator's state at the decision as the policy observes it
    (:func:`observed_state`: with a conditional P0 reward the HVU alive), which is what
    :class:`agents.policy.PolicyController` gives it at evaluation while the HVU lives.
    """

    def __init__(self, venv, base: str) -> None:
        super().__init__(venv)
        from agents import resolve_controller

        self.raw = venv
        self.sim = venv.simulator
        self.base = AtEachStep(resolve_controller(base, self.sim.scenario))
        self._u_max = self.sim.scenario.defender_max_accel

    def base_actions(self):
        with torch.no_grad():
            u = self.base(observed_state(self.raw)) / self._u_max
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
def _find(venv, cls):
    """The wrapper of type ``cls`` in the chain of ``venv`` (or None)."""
    while venv is not None:
        if isinstance(venv, cls):
            return venv
        venv = getattr(venv, "venv", None)
    return None


def _make_env(cfg: TrainConfig, norm_from: Path | None = None):
    venv = make_vec_env(n_envs=cfg.n_envs, layout=cfg.layout, seed=cfg.seed, critic_state=cfg.policy.critic_policy,
                        **cfg.env_kwargs())
    residual = None
    if cfg.policy.residual:
        venv = residual = ResidualVecEnv(venv, cfg.policy.residual)
    if cfg.anchor is not None:  # the teacher labels each decision before the residual adds its base
        venv = TeacherLabels(venv, cfg.anchor.controller, residual)
    venv = VecMonitor(venv)
    gamma = cfg.algo_kwargs.get("gamma", 0.99)
    if norm_from is not None:
        st = load_normalization(norm_from)
        norm = VecNormalize(venv, norm_obs=st["norm_obs"], norm_reward=st["norm_reward"], clip_obs=st["clip_obs"],
                            clip_reward=st["clip_reward"], gamma=st["gamma"], epsilon=st["epsilon"])
        if st["norm_obs"]:
            if st["obs_mean"].shape != norm.obs_rms.mean.shape:
                raise ValueError(f"{norm_from}: statistics of observations of shape {st['obs_mean'].shape}, the "
                                 f"environment gives {norm.obs_rms.mean.shape}")
            norm.obs_rms.mean, norm.obs_rms.var, norm.obs_rms.count = st["obs_mean"], st["obs_var"], st["obs_count"]
        norm.ret_rms.mean, norm.ret_rms.var, norm.ret_rms.count = st["ret_mean"], st["ret_var"], st["ret_count"]
        return norm
    if cfg.normalize.obs or cfg.normalize.reward:
        return VecNormalize(venv, norm_obs=cfg.normalize.obs, norm_reward=cfg.normalize.reward,
                            clip_obs=cfg.normalize.clip_obs, gamma=gamma)
    return venv


def build_model(cfg: TrainConfig, venv, tensorboard_log: str | None):
    cls = algo_class(cfg.algo)
    policy = sb3_policy_class(cfg) if cfg.policy.critic_policy else "MlpPolicy"
    model = cls(policy, venv, seed=cfg.seed, verbose=0, tensorboard_log=tensorboard_log,
                policy_kwargs=sb3_policy_kwargs(cfg), device=cfg.device, **cfg.algo_kwargs)
    if cfg.policy.residual:
        zero_action_layer(model)
    return model


def zero_action_layer(model) -> None:
    """Start a residual policy at exactly zero correction: the last layer of the action (PPO's
    Gaussian mean, SAC's and TD3's actor) is zeroed, so the untrained policy's deterministic action
    is 0 and the residual controller is exactly its base (SB3 initialises that layer with a small
    non-zero gain, which made the "untrained" residual differ from its base)."""
    layers = []
    if hasattr(model, "actor"):  # SAC: actor.mu is the last Linear; TD3: actor.mu is the whole MLP ending in Tanh
        mu = model.actor.mu
        layers.append(mu if isinstance(mu, torch.nn.Linear) else [m for m in mu if isinstance(m, torch.nn.Linear)][-1])
    else:
        layers.append(model.policy.action_net)
    with torch.no_grad():
        for lin in layers:
            lin.weight.zero_()
            lin.bias.zero_()
    if getattr(model, "actor_target", None) is not None:
        model.actor_target.load_state_dict(model.actor.state_dict())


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
    expert = AtEachStep(resolve_controller(p.controller, sim.scenario))
    u_max = sim.scenario.defender_max_accel
    obs = venv.reset()
    if hasattr(expert, "reset"):
        expert.reset(sim)
    xs, ys = [], []
    for _ in range(p.decisions):
        st = sim.state
        with torch.no_grad():  # a trained expert (the DAgger student) is a torch module
            a = (expert(observed_state(raw)) / u_max).clamp(-1, 1).to(torch.float32)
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


def warm_critic(model, venv, cfg: TrainConfig) -> dict[str, Any]:
    """``pretrain.critic_timesteps`` of PPO with the actor (its network, action head and log_std)
    frozen: only the critic learns, on rollouts of the cloned policy. Returns the last update's
    explained variance and value loss; the timestep count is reset afterwards."""
    pol = model.policy
    actor = [*pol.mlp_extractor.policy_net.parameters(), *pol.action_net.parameters()]
    if isinstance(getattr(pol, "log_std", None), torch.nn.Parameter):
        actor.append(pol.log_std)
    before = [p.detach().clone() for p in actor]
    for p in actor:
        p.requires_grad_(False)
    try:
        cbs = [ValueNormUpdate()] if cfg.policy.value_norm else []
        model.learn(total_timesteps=cfg.pretrain.critic_timesteps, callback=CallbackList(cbs), tb_log_name="critic_warmup")
    finally:
        for p in actor:
            p.requires_grad_(True)
    if not all(torch.equal(a, b) for a, b in zip(before, actor)):
        raise RuntimeError("critic warm-up changed the actor")
    labels = _find(venv, TeacherLabels)
    if labels is not None:
        labels.labels.clear()
    vals = model.logger.name_to_value
    out = {"critic_timesteps": int(model.num_timesteps), "explained_variance": float(vals.get("train/explained_variance", float("nan"))),
           "value_loss": float(vals.get("train/value_loss", float("nan")))}
    model.num_timesteps, model._n_updates = 0, 0
    return out


def train_sb3(cfg: TrainConfig, run: Path, resume: bool, argv: list[str] | None, progress: bool) -> dict[str, Any]:
    """Train per ``cfg`` (an SB3 algorithm) into the (locked) run folder ``run``; see the module docstring."""
    ckpt, resumed_at, done = open_run(cfg, run, resume, argv, cfg.total_timesteps)
    if done is not None:
        return done
    tb = str(run / "tb")
    venv = None
    try:
        if ckpt is not None:
            cdir = run / "checkpoints"
            venv = _make_env(cfg, cdir / ckpt["vecnormalize"] if ckpt.get("vecnormalize") else None)
            model = build_model(cfg, venv, tb)
            _load_state(model, cdir / ckpt["state"])
            start = int(model.num_timesteps)
            print(f"resuming {run} from {ckpt['state']} at {start} timesteps")
        else:
            venv = _make_env(cfg)
            model = build_model(cfg, venv, tb)
            start = 0
            if cfg.pretrain is not None:
                info = pretrain(model, venv, cfg)
                if cfg.pretrain.critic_timesteps:
                    if cfg.algo != "ppo":
                        raise ValueError("pretrain.critic_timesteps: PPO only (set it to 0 for "
                                         f"algo: {cfg.algo})")
                    info["critic_warmup"] = warm_critic(model, venv, cfg)
                    print(f"critic warm-up: {info['critic_warmup']}")
                write_json(run / "pretrain.json", info)
                print(f"behaviour cloning from {cfg.pretrain.controller!r}: {info['samples']} samples, "
                      f"action MSE {info['initial_mse']:.4f} -> {info['final_mse']:.4f}")
        remaining = cfg.total_timesteps - start
        evaluator = _Evaluate(run, cfg, resumed_at)
        series = Checkpoints(run, cfg.checkpoint.keep, saved_at=ckpt["timesteps"] if ckpt else None)
        checkpointer = _Checkpoint(series, cfg.checkpoint.freq)
        if resume:
            series.discard_after(start)
            Candidates(run).discard_after(start)
            purge_tensorboard(run / "tb", start + 1)  # what was logged at the checkpoint's step stays
        stop = StopRequest("training")
        callbacks = [evaluator, checkpointer, _Stop(stop, checkpointer)]
        if cfg.policy.value_norm:
            callbacks.append(ValueNormUpdate())
        if cfg.anchor is not None:
            callbacks.append(AnchorPenalty(cfg, _find(venv, TeacherLabels)))
        if progress:
            callbacks.insert(0, _Progress(cfg.total_timesteps, start))
        t0 = time.perf_counter()
        if remaining > 0:
            with stop:  # Ctrl-C: a checkpoint at the next rollout's start, then KeyboardInterrupt
                model.learn(total_timesteps=remaining, callback=CallbackList(callbacks),
                            reset_num_timesteps=ckpt is None, tb_log_name="run")
        else:  # only the final evaluation is missing (the last session was killed during it)
            from stable_baselines3.common.utils import configure_logger

            model.set_logger(configure_logger(0, tb, "run", reset_num_timesteps=False))
        wall = time.perf_counter() - t0
        checkpointer.init_callback(model)
        if checkpointer.saved_at != model.num_timesteps:
            checkpointer.save()
        norm = model.get_vec_normalize_env()
        _save_pair(model, norm, run, "")
        evaluator.init_callback(model)
        final = evaluator.final()
        model.logger.dump(model.num_timesteps)
        if not (run / "best_policy.pt").exists():
            for name in ("policy.pt", "vecnormalize.npz", "model.zip"):
                if (run / name).exists():
                    shutil.copy(run / name, run / f"best_{name}")
        selection = _select(cfg, run) if cfg.select is not None else None
        result = {
            "name": cfg.name, "algo": cfg.algo, "layout": cfg.layout, "scenario": cfg.scenario,
            "timesteps": int(model.num_timesteps), "wall_s_this_session": wall,
            "final_eval": final, "best_eval_hvu_survival": evaluator.best,
            "resumed_from": ckpt["timesteps"] if ckpt else None,
        }
        if selection is not None:
            result["selected_step"], result["selection_reason"] = selection["selected_step"], selection["reason"]
        write_json(run / "results.json", result)
    finally:
        if venv is not None:
            venv.close()
    return result
