"""Registration of ``swarm_env/HVUDefense-v0`` with Gymnasium and PettingZoo (idempotent).

* ``gymnasium.make("swarm_env/HVUDefense-v0", **kw)``: the centralised :class:`~swarm_env.envs.gym_env.HVUDefenseGymEnv`.
* ``pettingzoo.make("parallel", "swarm_env/HVUDefense-v0", **kw)``: the ParallelEnv
  :func:`swarm_env.hvu_defense_v0.parallel_env`; ``pettingzoo.make("aec", ...)`` the AEC view
  :func:`swarm_env.hvu_defense_v0.env`. (``pettingzoo.register`` exists from PettingZoo 1.27 on;
  with an older PettingZoo only the Gymnasium id is registered.)

Importing :mod:`swarm_env` calls :func:`register_envs`.
"""

from __future__ import annotations

ENV_ID = "swarm_env/HVUDefense-v0"

__all__ = ["ENV_ID", "register_envs"]


def register_envs() -> None:
    """Register the ids (a second call changes nothing and warns nothing)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="swarm_env.envs.gym_env:HVUDefenseGymEnv")
    try:
        import pettingzoo
        from pettingzoo import aec_registry, parallel_registry
    except ImportError:  # PettingZoo < 1.27 has no registry
        return
    if not hasattr(pettingzoo, "register"):
        return
    if ENV_ID not in parallel_registry:
        pettingzoo.register("parallel", ENV_ID, entry_point="swarm_env.envs.hvu_defense_v0:parallel_env")
    if ENV_ID not in aec_registry:
        pettingzoo.register("aec", ENV_ID, entry_point="swarm_env.envs.hvu_defense_v0:env")
