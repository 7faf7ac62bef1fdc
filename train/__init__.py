"""The swarm command line and everything behind it: simulate, optimize, train, evaluate, compare, render, bench.

Rooms: ``cli`` and ``commands/`` (the thin command line), ``config`` (training configs), ``runs``
(the run folder every command writes), ``trainers/`` (SB3, APG, DAgger), ``evaluation``,
``compare``, ``sweep``, ``findings`` and ``curves``.
"""

from swarm_env import _compat

# the old module paths, for one release (a DeprecationWarning on import)
_compat.alias({
    "train.training": ("train.trainers", "train.trainers.sb3", "train.runs", "train.evaluation"),
    "train.apg": ("train.trainers.apg", "train.trainers.feedback_loop", "train.curves"),
    "train.dagger": ("train.trainers.dagger",),
})
