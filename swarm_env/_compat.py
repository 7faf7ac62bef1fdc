"""Old module paths, kept for one release: importing one warns (DeprecationWarning) and forwards.

The package was split into rooms (``swarm_env.sim``, ``swarm_env.sim.kernels``, ``swarm_env.envs``,
``swarm_env.viz``; ``agents.feedback``, ``agents.optimizer``; ``train.trainers``). An old path such
as ``swarm_env.physics`` or ``train.training`` is served by a proxy module whose attributes are
looked up in the modules that now hold them, in order; nothing is copied, and the proxy never
replaces the real modules. One import hook for the whole project (:func:`alias`), registered by
each package's ``__init__`` for its own old paths.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import types
import warnings

__all__ = ["alias", "attribute", "lazy", "message", "moved"]

_MOVED: dict[str, tuple[str, ...]] = {}
_QUIET: set[str] = set()  # public aliases (no warning): swarm_env.hvu_defense_v0


def lazy(package: str, names: dict[str, str], namespace: dict):
    """``__getattr__`` and ``__dir__`` for a package whose public names are imported on first use.

    ``names`` maps each public name to the module that defines it (``import swarm_env`` then costs
    no torch import: the command line's ``--help`` and the environment registration stay fast).
    A resolved name is stored in the package's ``namespace``, so each is looked up once.
    """

    def __getattr__(attr: str):
        where = names.get(attr)
        if where is not None:
            mod = importlib.import_module(where)
            value = mod if where == f"{package}.{attr}" else getattr(mod, attr)
            namespace[attr] = value
            return value
        if f"{package}.{attr}" in _MOVED:
            return attribute(package, attr)
        raise AttributeError(f"module {package!r} has no attribute {attr!r}")

    def __dir__():
        return sorted(set(namespace) | set(names))

    return __getattr__, __dir__


def alias(mapping: dict[str, tuple[str, ...]], quiet: bool = False) -> None:
    """Serve each old module path of ``mapping`` from its new modules (searched in order); ``quiet``:
    a public alias, imported without a DeprecationWarning."""
    _MOVED.update(mapping)
    if quiet:
        _QUIET.update(mapping)
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())


def moved(name: str) -> tuple[str, ...] | None:
    """The new modules of the old path ``name`` (None: not an old path)."""
    return _MOVED.get(name)


def message(name: str) -> str:
    return (f"{name} has moved to {' / '.join(_MOVED[name])}; the old path is deprecated and will be removed in "
            "the next release")


def attribute(package: str, attr: str, stacklevel: int = 3):
    """The old module ``package.attr`` for a package's ``__getattr__`` (warned at its user's line)."""
    name = f"{package}.{attr}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        mod = importlib.import_module(name)
    if name not in _QUIET:
        warnings.warn(message(name), DeprecationWarning, stacklevel=stacklevel)
    return mod


class _Proxy(types.ModuleType):
    """An old module path: attribute lookups go to the new modules."""

    def __init__(self, name: str, targets: tuple[str, ...]) -> None:
        super().__init__(name, f"Moved: {name} is now {', '.join(targets)} (this path is deprecated).")
        self.__targets = targets
        self.__all__ = sorted({n for t in targets for n in getattr(importlib.import_module(t), "__all__", ())})

    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        for t in self.__targets:
            mod = importlib.import_module(t)
            if hasattr(mod, attr):
                return getattr(mod, attr)
        raise AttributeError(f"module {self.__name__!r} (moved to {', '.join(self.__targets)}) has no attribute {attr!r}")

    def __dir__(self):
        return sorted(set(super().__dir__()) | set(self.__all__))


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self) -> None:
        self._specs: dict[int, object] = {}

    def find_spec(self, fullname, path, target=None):
        if fullname in _MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        if spec.name in _QUIET:  # a public alias: the module itself (exec_module gives its own spec back)
            module = importlib.import_module(_MOVED[spec.name][0])
            self._specs[id(module)] = module.__spec__
            return module
        warnings.warn(message(spec.name), DeprecationWarning, stacklevel=2)  # warnings skips importlib's frames
        return _Proxy(spec.name, _MOVED[spec.name])

    def exec_module(self, module) -> None:
        if not isinstance(module, _Proxy):  # importlib set the alias's spec on the real module: undo it
            module.__spec__ = self._specs.pop(id(module))
