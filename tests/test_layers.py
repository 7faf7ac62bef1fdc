"""The layout keeps its design: imports only downward, no module circles, back-ends behind one face.

Read from the source with ``ast`` (imports inside functions and under ``TYPE_CHECKING`` count too):

* the floors swarm_env <- agents <- train: nothing of ``agents`` or ``train`` is imported by
  ``swarm_env``, nothing of ``train`` by ``agents``;
* no circle between modules (strongly connected components of the module graph);
* no module imports a private name (``_x``) from another module of the project;
* no two modules share a name unless they are the same concept (a command and what it runs);
* ``import swarm_env`` does not import torch (the environment ids register, the CLI answers fast).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = {"swarm_env": 0, "agents": 1, "train": 2}
# a command module and the library module it runs share a name: the same concept
SAME_CONCEPT = {"compare.py", "sweep.py", "render.py", "benchmark.py"}


def _modname(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> tuple[dict[str, Path], dict[str, set[str]], list[tuple[str, str, str]]]:
    """(modules, edges between them, private imports as (importer, module, name))."""
    mods = {_modname(p): p for pkg in FLOORS for p in (ROOT / pkg).rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private: list[tuple[str, str, str]] = []
    for m, p in mods.items():
        package = m.split(".") if p.name == "__init__.py" else m.split(".")[:-1]
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - (node.level - 1)] + ([base] if base else []))
                targets = [(f"{base}.{a.name}", None) if f"{base}.{a.name}" in mods else (base, a.name) for a in node.names]
            else:
                continue
            for target, name in targets:
                while target and target not in mods:
                    target = target.rpartition(".")[0]
                if not target or target == m or m.startswith(target + "."):  # a child naming its own package
                    continue
                edges[m].add(target)
                if name is not None and name.startswith("_") and not name.startswith("__"):
                    private.append((m, target, name))
    return mods, edges, private


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return out


def test_imports_only_go_down_the_floors():
    _, edges, _ = _graph()
    upward = sorted(f"{a} -> {b}" for a, bs in edges.items() for b in bs
                    if FLOORS[b.split(".")[0]] > FLOORS[a.split(".")[0]])
    assert upward == [], f"upward imports (swarm_env <- agents <- train): {upward}"


def test_no_module_circles():
    _, edges, _ = _graph()
    assert _circles(edges) == []


def test_the_circle_check_finds_a_circle():
    """The check itself: a planted two-module circle is found."""
    edges = {"a": {"b"}, "b": {"a", "c"}, "c": set()}
    assert _circles(edges) == [["a", "b"]]


def test_no_private_name_is_imported_across_modules():
    _, _, private = _graph()
    assert private == [], f"private names imported from another module: {private}"


def test_no_two_modules_share_a_name_unless_the_same_concept():
    mods, _, _ = _graph()
    names: dict[str, list[str]] = {}
    for m, p in mods.items():
        if p.name != "__init__.py":
            names.setdefault(p.name, []).append(m)
    shared = {n: ms for n, ms in names.items() if len(ms) > 1 and n not in SAME_CONCEPT}
    assert shared == {}


def test_every_room_has_a_docstring():
    mods, _, _ = _graph()
    missing = [m for m, p in mods.items() if p.name == "__init__.py" and ast.get_docstring(ast.parse(p.read_text())) is None]
    assert missing == []


def test_import_swarm_env_registers_the_ids_without_torch():
    code = "import sys, swarm_env, gymnasium; assert swarm_env.ENV_ID in gymnasium.registry; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(("old", "new", "name"), [
    ("swarm_env.physics", "swarm_env.sim.model", "Params"),
    ("swarm_env.physics", "swarm_env.sim.kernels", "evaluate"),
    ("swarm_env.simulator", "swarm_env.sim.simulator", "Simulator"),
    ("swarm_env.vec_env", "swarm_env.envs.vec_env", "make_vec_env"),
    ("swarm_env.replay", "swarm_env.viz.replay", "write_replay"),
    ("agents.apg", "agents.feedback", "APGController"),
    ("train.training", "train.trainers", "train"),
])
def test_old_module_paths_warn_and_forward(old, new, name):
    import importlib

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} has moved"):
        mod = importlib.import_module(old)
    assert getattr(mod, name) is getattr(importlib.import_module(new), name)
    with pytest.raises(AttributeError, match="has no attribute"):
        mod.no_such_name  # noqa: B018


def test_the_public_env_module_path_is_the_module_itself():
    import swarm_env.envs.hvu_defense_v0 as real

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a public path: no deprecation
        import swarm_env.hvu_defense_v0 as alias

        from swarm_env import hvu_defense_v0
    assert alias is real and hvu_defense_v0 is real
    assert real.__spec__.name == "swarm_env.envs.hvu_defense_v0"
