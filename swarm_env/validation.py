"""One set of input rules for every face of the project (environments, files, command line).

* :func:`check_seed`: a seed is None or an integer >= 0 (Python ``int`` or a numpy integer);
  booleans, floats, strings and negative numbers are rejected. This is Gymnasium's rule
  (``gymnasium.utils.seeding.np_random``: a non-negative int), extended to numpy integers and
  without its loophole for ``True``.
* :func:`check_options`: ``reset(options=...)`` takes a dict or None.
* :func:`as_real_array`: actions are real numbers (ints or floats, plain or numpy, any nesting);
  complex, boolean, string and other objects are rejected instead of being cast (numpy would
  drop an imaginary part with a warning, and read ``"1.5"`` and ``True`` as numbers).
* :func:`read_npz`: an ``.npz`` archive read with ``allow_pickle=False`` whose failures say what
  the file is (truncated, not an archive, missing arrays) and never suggest enabling pickle.

Each raises ``ValueError`` (``TypeError`` for a seed or options of the wrong type, as Python does)
with a message that names the argument and what is allowed.
"""

from __future__ import annotations

import numbers
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["as_real_array", "check_options", "check_seed", "is_real_array", "read_npz"]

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


def check_options(options: Any) -> dict | None:
    """``reset``'s ``options``: a dict or None (TypeError otherwise)."""
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"options must be a dict or None, got {options!r} ({type(options).__name__})")
    return options


def is_real_array(value: Any) -> bool:
    """True when ``value`` is an array (or nesting of sequences) of real numbers, no bools."""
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


def read_npz(path: str | os.PathLike[str], required: tuple[str, ...] = (), what: str = "an .npz archive") -> dict[str, np.ndarray]:
    """All arrays of the ``.npz`` file ``path`` (``allow_pickle=False``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a directory, an empty or truncated file, not an ``.npz`` archive, an array
            stored as pickled objects, or one of ``required`` missing; the message names the
            file and ``what`` it should be.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: a directory, expected {what}")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: an empty file, expected {what}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not {what} (not a zip archive; truncated, or another kind of file)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError as exc:
        if "pickle" in str(exc):  # an object array: not written by this project, and not loaded
            raise ValueError(f"{path}: holds pickled Python objects, which are never loaded; expected {what}") from None
        raise ValueError(f"{path}: not {what} ({exc})") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path}: a damaged or truncated archive, expected {what} ({type(exc).__name__}: {exc})") from None
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: not {what}: missing the array(s) {missing} (it has {sorted(data)})")
    return data
