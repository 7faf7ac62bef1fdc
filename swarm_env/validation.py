"""One set of input rules for every face of the project (simulator, environments, command line).

* :func:`check_seed`: a seed is None or an integer >= 0 (Python ``int`` or a numpy integer);
  booleans, floats, strings and negative numbers are rejected. This is Gymnasium's rule
  (``gymnasium.utils.seeding.np_random``: a non-negative int), extended to numpy integers and
  without its loophole for ``True``.
* :func:`check_options`: ``reset(options=...)`` takes a dict or None.
* :func:`as_real_array`: actions are real numbers (ints or floats, plain or numpy, any nesting);
  complex, boolean, string and other objects are rejected instead of being cast (numpy would
  drop an imaginary part with a warning, and read ``"1.5"`` and ``True`` as numbers).

Each raises ``ValueError`` (``TypeError`` for a seed or options of the wrong type, as Python does)
with a message that names the argument and what is allowed.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

__all__ = ["as_real_array", "check_ids", "check_options", "check_seed", "check_seeds", "is_real_array", "plain"]

_REAL_KINDS = frozenset("iuf")


def check_seed(seed: Any, name: str = "seed") -> int | None:
    """``seed`` as a Python int (or None); TypeError / ValueError naming ``name`` otherwise."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be an int >= 0 or None, got {seed!r} ({type(seed).__name__})")
    if seed < 0:
        raise ValueError(f"{name} must be an int >= 0 or None, got {seed!r}")
    return int(seed)


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def check_seeds(seed: Any, count: int, name: str = "seed") -> int | list[int]:
    """A simulator's seed: one Python int (any sign: it keys engagement b as (seed, b)) or a sequence
    of ``count`` ints (one per engagement); TypeError / ValueError naming ``name`` otherwise (floats,
    booleans and strings are refused: ``"12"`` is not the seeds 1 and 2)."""
    if _is_int(seed):
        return int(seed)
    if isinstance(seed, (str, bytes)) or not hasattr(seed, "__len__"):
        raise TypeError(f"{name} must be an int or a sequence of {count} ints (one per engagement), got {seed!r} "
                        f"({type(seed).__name__})")
    items = plain(seed)
    items = items.tolist() if hasattr(items, "tolist") else list(items)
    bad = [v for v in items if not _is_int(v)]
    if bad:
        raise TypeError(f"{name}: every seed must be an int, got {bad[0]!r} ({type(bad[0]).__name__})")
    if len(items) != count:
        raise ValueError(f"{name}: expected {count} seeds (one per engagement), got {len(items)}")
    return [int(v) for v in items]


def check_ids(ids: Any, bound: int, name: str = "env_ids") -> list[int]:
    """Engagement indices: ints in [0, bound), each once; TypeError / ValueError naming ``name``
    otherwise (``[0.5]`` is not engagement 0)."""
    items = plain(ids)
    if _is_int(items):
        items = [items]
    elif isinstance(items, (str, bytes)) or not hasattr(items, "__len__"):
        raise TypeError(f"{name} must be a sequence of engagement indices (ints), got {ids!r}")
    else:
        items = items.tolist() if hasattr(items, "tolist") else list(items)
        items = [v for row in items for v in (row if isinstance(row, list) else [row])]  # (K,) or (K, 1)
    bad = [v for v in items if not _is_int(v)]
    if bad:
        raise TypeError(f"{name}: engagement indices must be ints, got {bad[0]!r} ({type(bad[0]).__name__})")
    out = [int(v) for v in items]
    if out and (min(out) < 0 or max(out) >= bound):
        raise ValueError(f"{name} must lie in [0, {bound}), got {out[:10]}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name}: an engagement is listed twice ({out[:10]})")
    return out


def check_options(options: Any) -> dict | None:
    """``reset``'s ``options``: a dict or None (TypeError otherwise)."""
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"options must be a dict or None, got {options!r} ({type(options).__name__})")
    return options


def plain(value: Any) -> Any:
    """A torch tensor as a NumPy array (detached: one that requires grad is read as its value)."""
    if type(value).__module__.startswith("torch") and hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return value


def is_real_array(value: Any) -> bool:
    """True when ``value`` is an array (or nesting of sequences) of real numbers, no bools."""
    value = plain(value)
    if isinstance(value, np.ndarray):
        a = value
    else:
        try:
            a = np.asarray(value)
        except (TypeError, ValueError):
            return False
        if isinstance(value, (list, tuple)) and a.dtype.kind in _REAL_KINDS:  # numpy reads True as 1
            return not any(isinstance(v, (bool, np.bool_)) for v in np.asarray(value, dtype=object).flat)
    if a.dtype.kind in _REAL_KINDS:
        return True
    if a.dtype.kind == "O":  # mixed objects: every element must be a real number
        return all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in a.flat)
    return False


def as_real_array(value: Any, what: str = "action") -> np.ndarray:
    """``value`` as a float64 array; ValueError naming ``what`` when it is not made of real numbers."""
    value = plain(value)
    if not is_real_array(value):
        raise ValueError(f"{what} must be real numbers (int or float), got {_describe(value)}: {_short(value)}")
    return np.asarray(value, dtype=np.float64)


def _describe(value: Any) -> str:
    try:
        a = np.asarray(value)
    except (TypeError, ValueError):
        return type(value).__name__
    if isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in np.asarray(value, dtype=object).flat):
        return "booleans"
    return {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes"}.get(
        a.dtype.kind, type(value).__name__ if a.dtype.kind == "O" else str(a.dtype))


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
