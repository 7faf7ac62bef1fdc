"""Counter-based random numbers: every draw is a pure function of (key, episode, stream, step, index).

Why not a ``torch.Generator``: a batched simulator must give engagement ``b`` the same
realisation whatever the batch size and whichever other engagements reset, so that a batch of B
equals B single runs, a vectorised environment equals B separate environments with the same
seeds, and controllers are compared on paired draws. A stateless hash of counters gives exactly
that, costs a few integer operations per draw, runs on any device, and never touches the global
torch or numpy generators.

The mixer is Chris Wellons' ``lowbias32`` (an invertible 32-bit integer hash). 32-bit words are
held in int64 tensors; products are reduced modulo 2**32 (the wrap of the int64 product keeps
the low 32 bits exact).
"""

from __future__ import annotations

import secrets

import torch

MASK32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9
_C1 = 0x7FEB352D
_C2 = 0x846CA68B

# streams (domain separation)
STREAM_ATTACKER_LAYOUT = 1
STREAM_DEFENDER_LAYOUT = 2
STREAM_P0 = 3


def mix32(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 on int64 tensors holding values in [0, 2**32)."""
    x = x ^ (x >> 16)
    x = (x * _C1) & MASK32
    x = x ^ (x >> 15)
    x = (x * _C2) & MASK32
    return x ^ (x >> 16)


def mix32_int(x: int) -> int:
    """The same hash on a Python int (reference for tests, and for building keys)."""
    x &= MASK32
    x ^= x >> 16
    x = (x * _C1) & MASK32
    x ^= x >> 15
    x = (x * _C2) & MASK32
    return x ^ (x >> 16)


def engagement_key(seed: int, index: int = 0) -> int:
    """A 32-bit key for engagement ``index`` of a batch seeded with ``seed`` (any Python int)."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__} {seed!r}")
    h = mix32_int(index * _GOLDEN + 0x632BE5AB)
    s = seed
    while True:  # fold every 32-bit word of an arbitrary-size seed (negative seeds included)
        h = mix32_int(h ^ mix32_int((s & MASK32) + _GOLDEN))
        s >>= 32
        if s in (0, -1):
            return mix32_int(h ^ (0x5BD1E995 if s == -1 else 0))


def fresh_seed() -> int:
    """Entropy from the OS, for ``seed=None`` (never from the global generators)."""
    return secrets.randbits(63)


def uniform(
    keys: torch.Tensor,
    episode: torch.Tensor,
    stream: int,
    step: torch.Tensor | int,
    n: int,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Uniform draws in [0, 1) of shape (B, n); draw (b, j) depends only on its own counters.

    Args:
        keys: (B,) int64 engagement keys (:func:`engagement_key`).
        episode: (B,) int64 episode counters.
        stream: domain-separation constant.
        step: physics step of each engagement, (B,) int64 or an int.
        n: draws per engagement.
        dtype: float32 uses 24 bits (exactly representable), float64 all 32 bits.
    """
    base = mix32(keys ^ mix32((episode * _GOLDEN + stream) & MASK32))
    base = mix32(base ^ mix32((torch.as_tensor(step, device=keys.device) * 0x85EBCA6B + 0x27D4EB2F) & MASK32))
    idx = mix32((torch.arange(n, device=keys.device, dtype=torch.int64) * 0xC2B2AE35 + 0x165667B1) & MASK32)
    bits = mix32(base[:, None] ^ idx[None, :])
    if dtype == torch.float64:
        return bits.to(torch.float64) * (1.0 / 4294967296.0)
    return (bits >> 8).to(dtype) * (1.0 / 16777216.0)


# -- layout seed sets ---------------------------------------------------------------------------
# Seeds of initial layouts fall in disjoint ranges by purpose, so that a held-out evaluation never
# sees a layout that a robust plan or a learned policy was fitted on: optimisation and training
# draw from [TRAINING_LAYOUT_BASE, HELDOUT_LAYOUT_BASE), held-out evaluations from
# [HELDOUT_LAYOUT_BASE, ...). The paper's fixed-layout setting uses small seeds (layout seed 0).
TRAINING_LAYOUT_BASE = 1_000
HELDOUT_LAYOUT_BASE = 1_000_000


def training_layout_seeds(n: int, offset: int = 0) -> list[int]:
    """``n`` layout seeds for fitting (robust plans, training), disjoint from the held-out ones."""
    if n < 0 or offset < 0:
        raise ValueError(f"n and offset must be >= 0, got n={n}, offset={offset}")
    first = TRAINING_LAYOUT_BASE + offset * 10_000
    if first + n > HELDOUT_LAYOUT_BASE:
        raise ValueError(f"training layout seeds would reach the held-out range (n={n}, offset={offset})")
    return list(range(first, first + n))


def heldout_layout_seeds(n: int) -> list[int]:
    """The first ``n`` held-out layout seeds (never used for fitting anything)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    return list(range(HELDOUT_LAYOUT_BASE, HELDOUT_LAYOUT_BASE + n))


def is_heldout_layout(seed: int) -> bool:
    return seed >= HELDOUT_LAYOUT_BASE
