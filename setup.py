"""Package layout for setuptools (the metadata lives in pyproject.toml).

The repository's ``configs/`` (scenarios, training and experiment configs) stays the one source
of truth; it ships inside the wheel as the data folder ``swarm_env/configs`` (``package_dir``
maps it there), where :func:`swarm_env.sim.scenario.config_root` finds it through
``importlib.resources``. Its subfolders are listed as (namespace) packages of data only.
"""

from setuptools import find_namespace_packages, find_packages, setup

CONFIGS = ["swarm_env.configs", *(f"swarm_env.configs.{p}" for p in find_namespace_packages("configs"))]

setup(
    packages=[*find_packages(include=["swarm_env*", "agents*", "train*"]), *CONFIGS],
    package_dir={"swarm_env.configs": "configs"},
    package_data={"swarm_env": ["py.typed"], "swarm_env.sim.kernels": ["_pairs.c", "_pairs_impl.h", "_step.c", "_step_impl.h"], **{p: ["*.yaml"] for p in CONFIGS}},
)
