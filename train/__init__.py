"""The swarm command line: simulate, optimize, train, evaluate, compare, render, bench."""
