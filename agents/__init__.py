"""Decision makers: heuristic controllers, Bernstein trajectories and their optimiser, learned policies."""
