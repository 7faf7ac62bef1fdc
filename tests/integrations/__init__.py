"""Integration tests with the real client libraries (the ``integrations`` extra).

Each module is marked ``integrations`` and skips when its library is missing; ``make test``
installs the extra, so CI runs them. Deselect the group with ``-m "not integrations"``.
"""

# a close fight in which the attackers kill defenders within a few decisions (P0 deaths mid-episode)
LETHAL = dict(mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)
