"""`swarm train` with experiment patches (env var DRIFT_PATCH, comma-separated):
  terminate_tf  : an end at t_f is a termination for SB3 (TimeLimit.truncated False: no bootstrap)
"""
import os
import sys

import swarm_env.envs.vec_env as ve

patches = set(filter(None, os.environ.get("DRIFT_PATCH", "").split(",")))
if "terminate_tf" in patches:
    _orig = ve.HVUDefenseVecEnv.step_wait

    def step_wait(self):
        obs, r, d, infos = _orig(self)
        for i in infos:
            if i.get("TimeLimit.truncated"):
                i["TimeLimit.truncated"] = False
        return obs, r, d, infos

    ve.HVUDefenseVecEnv.step_wait = step_wait
print("patches:", sorted(patches), flush=True)
from train.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
