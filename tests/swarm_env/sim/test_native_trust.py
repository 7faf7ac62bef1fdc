"""The native library is loaded only under the trust rule: a planted, damaged or linked file never runs.

Each case plants a shared library whose constructor writes a marker file the moment it is loaded,
with a matching digest beside it (whoever can write the folder can write that too), then starts a
fresh process that uses the simulator. The marker must never appear, and the simulator must run
(on a fresh build of the real kernel where one can be made, else on the torch kernel).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")

PLANT = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void planted(void) {
    const char *p = getenv("PLANT_MARKER");
    FILE *f = p ? fopen(p, "w") : NULL;
    if (f) { fputs("the planted library ran", f); fclose(f); }
}
int swarm_pairs_abi(void) { return 1; }
"""

USE = """
    import torch
    from swarm_env import Simulator, load_scenario
    from swarm_env.sim.kernels import native
    sim = Simulator(load_scenario("small_20v5", t_final=0.5), 2, seed=0)
    h = sim.rollout(reset=True)
    assert torch.isfinite(h.hvu_q).all()
    print(native.status())
"""


def _run(code: str, **env: str) -> subprocess.CompletedProcess:
    # the pair kernel's library only: the fused step's library goes through the same build and trust
    # functions (kernels/native.py: build, open_verified), and building it too doubles each case's time
    full = {**os.environ, "SWARM_NO_NATIVE_STEP": "1", **env}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full, capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def library_name() -> str:
    out = _run("from swarm_env.sim.kernels import native; print(native.library_name())")
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.fixture(scope="module")
def planted(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("plant")
    (d / "plant.c").write_text(PLANT)
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run([cc, "-shared", "-fPIC", "-o", str(d / "plant.so"), str(d / "plant.c")], check=True)
    return d / "plant.so"


def _plant(folder: Path, name: str, planted: Path, mode: int = 0o600, link: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lib = folder / name
    if link:
        lib.symlink_to(planted)
    else:
        shutil.copy(planted, lib)
        os.chmod(lib, mode)
    digest = folder / (name + ".sha256")
    digest.write_text(hashlib.sha256(planted.read_bytes()).hexdigest() + "\n")
    os.chmod(digest, 0o600)
    return lib


def _check(r: subprocess.CompletedProcess, marker: Path) -> None:
    assert r.returncode == 0, r.stderr
    assert not marker.exists(), "the planted library ran"


def test_a_world_writable_cache_folder_is_not_used(tmp_path, library_name, planted):
    cache, tmp = tmp_path / "shared-cache", tmp_path / "tmp"
    tmp.mkdir()
    _plant(cache, library_name, planted)
    os.chmod(cache, 0o1777)
    marker = tmp_path / "marker"
    r = _run(USE, SWARM_NATIVE_CACHE=str(cache), TMPDIR=str(tmp), PLANT_MARKER=str(marker))
    _check(r, marker)
    assert r.stdout.strip() == "in use"  # built in this user's private folder instead
    assert (tmp / f"swarm_env-native-{os.getuid()}" / library_name).exists()


def test_a_world_writable_library_is_rebuilt_not_loaded(tmp_path, library_name, planted):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    lib = _plant(cache, library_name, planted, mode=0o666)
    marker = tmp_path / "marker"
    r = _run(USE, SWARM_NATIVE_CACHE=str(cache), PLANT_MARKER=str(marker))
    _check(r, marker)
    assert r.stdout.strip() == "in use"
    assert lib.read_bytes() != planted.read_bytes() and not os.stat(lib).st_mode & 0o022  # replaced by a real build


def test_a_symlinked_library_is_replaced_not_followed(tmp_path, library_name, planted):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    lib = _plant(cache, library_name, planted, link=True)
    marker = tmp_path / "marker"
    r = _run(USE, SWARM_NATIVE_CACHE=str(cache), PLANT_MARKER=str(marker))
    _check(r, marker)
    assert r.stdout.strip() == "in use" and not lib.is_symlink()
    assert planted.exists()  # the link's target is left alone


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to make a folder owned by another user")
def test_a_fallback_folder_made_by_another_user_is_refused(tmp_path, library_name, planted):
    blocker = tmp_path / "a-file"
    blocker.write_text("the cache cannot be created below a file")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    theirs = tmp / f"swarm_env-native-{os.getuid()}"
    _plant(theirs, library_name, planted)
    for p in (theirs, *theirs.iterdir()):
        os.chown(p, 12345, 12345)  # another local user created it first
    os.chmod(theirs, 0o755)
    marker = tmp_path / "marker"
    r = _run(USE, SWARM_NATIVE_CACHE=str(blocker / "cache"), TMPDIR=str(tmp), PLANT_MARKER=str(marker))
    _check(r, marker)
    assert r.stdout.strip() == "in use"  # built in a fresh private folder of its own


def test_a_truncated_library_is_rebuilt(tmp_path):
    cache = tmp_path / "cache"
    r = _run("from swarm_env.sim.kernels import native; print(native.build())", SWARM_NATIVE_CACHE=str(cache))
    assert r.returncode == 0, r.stderr
    lib = Path(r.stdout.strip())
    good = lib.read_bytes()
    lib.write_bytes(good[: len(good) // 2])  # a full disk, a killed copy: what used to crash every later process
    r = _run(USE, SWARM_NATIVE_CACHE=str(cache))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "in use" and lib.read_bytes() == good


def test_a_failed_install_leaves_no_partial_file(tmp_path, monkeypatch):
    from swarm_env.sim.kernels import native

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    monkeypatch.setattr(native.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space"):
        native._install(b"library bytes", cache / "pairs-test.so")
    assert list(cache.iterdir()) == []
