"""Rendering: rgb_array frames, colours, human mode without display, animations, ``swarm render``."""

from __future__ import annotations

import warnings
from dataclasses import replace

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.envs.hvu_defense_v0 import env as aec_env
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.viz.render import Renderer, mp4_available, write_animation
from train.cli import main as swarm


def _count(frame, rgb, tol=12):
    return int((np.abs(frame.astype(int) - np.array(rgb)).max(-1) <= tol).sum())


def test_parallel_rgb_array_frame():
    e = parallel_env(t_final=2.0, render_mode="rgb_array")
    e.reset(seed=0)
    f = e.render()
    assert isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.ndim == 3 and f.shape[2] == 3
    assert _count(f, (217, 26, 26)) > 20  # attackers red (Q = 1)
    assert _count(f, (0, 204, 217)) > 20  # defenders cyan
    assert _count(f, (255, 200, 0)) > 5  # HVU star
    e.step({a: np.zeros(3) for a in e.agents})
    assert not np.array_equal(f, e.render())  # time annotation (and attackers) changed
    e.close()


def test_aec_render():
    e = aec_env(t_final=2.0, render_mode="rgb_array")
    e.reset(seed=0)
    assert e.render().shape[2] == 3
    e.close()


def test_fading_to_black():
    sc = load_scenario("small_20v5", mode="P0")
    sim = Simulator(sc, 1, seed=0)
    st = sim.reset()
    r = Renderer(sc)
    alive = torch.zeros_like(st.attacker_alive)
    dead = replace(st, attacker_q=alive.float(), attacker_alive=alive)
    f = r(dead)
    assert _count(f, (217, 26, 26)) == 0
    assert _count(f, (0, 0, 0), tol=8) > 20
    half = replace(st, defender_q=torch.full_like(st.defender_q, 0.5))
    assert _count(r(half), (0, 102, 108), tol=3) > 20


def test_human_mode_without_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    e = parallel_env(t_final=1.0, render_mode="human")
    with pytest.warns(UserWarning, match="no display"):
        e.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert e.render() is None
    e.close()


def test_render_without_mode_warns():
    e = parallel_env(t_final=1.0)
    e.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert e.render() is None


def test_write_gif(tmp_path):
    frames = [np.full((40, 60, 3), i * 20, np.uint8) for i in range(5)]
    path = write_animation(frames, tmp_path / "a.gif", fps=5)
    back = iio.imread(path)
    assert back.shape[0] == 5 and back.shape[1:3] == (40, 60)
    with pytest.raises(ValueError, match="format"):
        write_animation(frames, tmp_path / "a.avi")
    with pytest.raises(ValueError, match="no frames"):
        write_animation([], tmp_path / "b.gif")
    if not mp4_available():
        with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
            write_animation(frames, tmp_path / "a.mp4")
        assert not (tmp_path / "a.mp4").exists()


def test_swarm_render_cli(tmp_path, capsys):
    out = tmp_path / "episode.gif"
    rc = swarm(["render", "--scenario", "small_20v5", "--mode", "P0", "--controller", "stationary",
                "--t-final", "3", "--out", str(out)])
    assert rc == 0 and out.exists()
    frames = iio.imread(out)
    assert frames.shape[0] == 7  # t = 0, 0.5, ..., 3
    assert "wrote" in capsys.readouterr().out
    rc = swarm(["render", "--controller", "random", "--t-final", "1", "--frame-every", "5", "--out", str(tmp_path / "r.gif")])
    assert rc == 0 and iio.imread(tmp_path / "r.gif").shape[0] == 5
    assert swarm(["render", "--controller", "nope", "--t-final", "1", "--out", str(tmp_path / "x.gif")]) == 2
