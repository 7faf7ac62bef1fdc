"""BenchMARL 1.5.2 MAPPO on swarm_env's PettingZoo ParallelEnv in P0 (defenders die mid-episode).

Run in its own venv (BenchMARL pins torchrl < 0.12; see docs/integrations.md), not by the tests::

    OMP_NUM_THREADS=1 .venv-benchmarl/bin/python benchmarks/clients/benchmarl_mappo.py --frames 6000

A custom BenchMARL task (BenchMARL's "creating a new task" recipe: a ``TaskClass`` that builds
the TorchRL env, and a ``Task`` enum naming it) wraps ``swarm_env.parallel_env(...)`` in TorchRL's
``PettingZooWrapper(use_mask=True, done_on_any=False)``: one group ``defender`` of five agents,
a per-agent ``mask`` that goes False when a defender is destroyed, the global ``state`` for
MAPPO's centralised critic. First one episode with deaths is rolled out through the task's env,
then MAPPO runs for ``--frames`` frames on CPU with no loggers and no checkpoints.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
import warnings
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch
from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper

import swarm_env

# small_20v5 in P0 with a close, lethal fight (tests/integrations' LETHAL): defenders die mid-episode
LETHAL = dict(scenario="small_20v5", mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)
DECISION_S = 0.5  # the default decision period (action_repeat * dt)


class SwarmTaskClass(TaskClass):
    """BenchMARL task: ``config`` is passed to ``swarm_env.parallel_env``."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device) -> Callable[[], EnvBase]:
        config = dict(self.config)

        def make() -> EnvBase:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TorchRL: "tested with PettingZoo 1.24.3"
                return PettingZooWrapper(swarm_env.parallel_env(**config), use_mask=True, done_on_any=False,
                                         return_state=True, categorical_actions=False, seed=seed, device=device)

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return math.ceil(self.config.get("t_final", 60.0) / DECISION_S)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map  # {"defender": ["defender_0", ..., "defender_4"]}

    def _group_keys(self, env: EnvBase, keep: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != keep:
                    del spec[group][key]
            if spec[group].is_empty():
                del spec[group]
        if "state" in spec.keys():
            del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_keys(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None  # our infos are team-level summaries; BenchMARL does not need them

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None  # continuous actions: no action mask (the agent mask is ("defender", "mask"))

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "swarm_env"


class SwarmTask(Task):
    HVU_DEFENSE = None

    @staticmethod
    def associated_class():
        return SwarmTaskClass


def episode(task: SwarmTaskClass) -> dict:
    """One episode through the task's TorchRL env, random actions, to its end."""
    env = task.get_env_fun(num_envs=1, continuous_actions=True, seed=1, device="cpu")()
    t0 = time.perf_counter()
    td = env.rollout(200, break_when_any_done=False, break_when_all_done=True)
    alive = td["next", "defender", "mask"].sum(-1).tolist()
    return {"part": "episode", "decisions": len(td), "defenders_alive_per_step": alive,
            "ended": bool(td["next", "done"][-1]), "wall_s": round(time.perf_counter() - t0, 2)}


def train(task: SwarmTaskClass, frames: int, batch: int, seed: int, folder: str) -> dict:
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.max_n_frames = frames
    cfg.on_policy_collected_frames_per_batch = batch
    cfg.on_policy_n_envs_per_worker = 2
    cfg.on_policy_n_minibatch_iters = 4
    cfg.on_policy_minibatch_size = 200
    cfg.lr = 3e-4
    cfg.evaluation = True
    cfg.evaluation_interval = frames  # one evaluation at the end (must be a multiple of the batch)
    cfg.evaluation_episodes = 2
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = True
    cfg.save_folder = folder
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    model = MlpConfig.get_from_yaml()
    exp = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=model,
                     critic_model_config=MlpConfig.get_from_yaml(), seed=seed, config=cfg)
    policy = exp.policy
    before = torch.cat([p.detach().flatten().clone() for p in policy.parameters()])
    t0 = time.perf_counter()
    exp.run()
    wall = time.perf_counter() - t0
    after = torch.cat([p.detach().flatten() for p in policy.parameters()])
    return {"part": "train", "frames": int(exp.total_frames), "iterations": int(exp.n_iters_performed),
            "wall_s": round(wall, 1), "weights_finite": bool(torch.isfinite(after).all()),
            "weights_moved": float((after - before).abs().max()), "folder": str(exp.folder_name)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=6000, help="MAPPO frames (decisions x environments)")
    p.add_argument("--batch", type=int, default=2000, help="frames collected per iteration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="folder for BenchMARL's csv/json output (default: a temp dir)")
    args = p.parse_args()
    torch.set_num_threads(1)
    task = SwarmTask.HVU_DEFENSE.get_task(config=dict(LETHAL))
    ep = episode(task)
    print(json.dumps(ep), flush=True)
    assert ep["ended"] and min(ep["defenders_alive_per_step"][:-1]) < 5, ep
    folder = args.out or tempfile.mkdtemp(prefix="benchmarl_swarm_")
    res = train(task, args.frames, args.batch, args.seed, folder)
    print(json.dumps(res), flush=True)
    assert res["weights_finite"] and res["weights_moved"] > 0, res


if __name__ == "__main__":
    main()
