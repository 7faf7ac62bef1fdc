"""Subcommands of ``swarm`` (one module each; see :mod:`train.cli`)."""
