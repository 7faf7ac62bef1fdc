"""The HTML replay: the builder without a browser, ``swarm render --format html``, and the page in
a real headless Chromium (Debian's, driven by playwright; skipped when either is missing)."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.viz.replay import replay_figure, write_replay
from train.cli import main as swarm

needs_plotly = pytest.mark.skipif(importlib.util.find_spec("plotly") is None,
                                  reason="the HTML replay needs plotly (pip install 'plotly>=5')")

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _rollout(mode: str, t_final: float = 2.0, **overrides):
    sc = load_scenario("small_20v5", mode=mode, t_final=t_final, **overrides)
    sim = Simulator(sc, 1, seed=[0])
    with torch.no_grad():
        return sc, sim.rollout(lambda st: -torch.sign(st.defender_pos - st.attacker_pos.mean(1, keepdim=True)),
                               record_positions=True, reset=True, seed=[0])


def _frames_in_html(html: str) -> list[dict]:
    """The frames plotly's writer passes to ``Plotly.addFrames`` (a JSON array)."""
    start = html.index("[", html.index("Plotly.addFrames("))
    return json.JSONDecoder().raw_decode(html[start:])[0]


@pytest.fixture(scope="module")
def replay_p1(tmp_path_factory) -> Path:
    sc, hist = _rollout("P1")
    return write_replay(hist, sc, tmp_path_factory.mktemp("replay") / "replay.html", max_frames=12)


@needs_plotly
def test_html_is_self_contained(replay_p1):
    html = replay_p1.read_text(encoding="utf-8")
    assert not re.search(r"<script[^>]+src\s*=", html)  # the bundle is inline, nothing is fetched
    assert len(html) > 2_000_000 and "plotly.js v" in html  # the plotly.js bundle itself
    frames = _frames_in_html(html)
    assert len(frames) == 12
    assert [f["name"] for f in frames] == [str(k) for k in range(12)]
    for name in ("attackers (colour: Q)", "defenders (colour: Q)", "attacker trails", "defender trails", "HVU",
                 "HVU Q_0", "attackers: mean Q", "defenders: mean Q"):
        assert f'"name":"{name}"' in html, name
    assert replay_p1.stat().st_size < 6_000_000


@needs_plotly
def test_figure_frames_and_colours():
    sc, hist = _rollout("P0", attacker_distance=8.0, lambda_d=5.0)  # close and deadly: some attackers die
    fig = replay_figure(hist, sc, max_frames=500, trail=3)
    assert len(fig.frames) == sc.n_steps + 1  # fewer steps than max_frames: every step is a frame
    names = [tr.name for tr in fig.data if tr.showlegend is not False]
    assert "attackers (black ring: destroyed)" in names and "HVU alive" in names
    att = next(tr for tr in fig.data if tr.name == "attackers")
    assert att.marker.colorscale[0][1] == "rgb(0,0,0)" and att.marker.colorscale[-1][1] == "rgb(217,26,26)"
    last = fig.frames[-1].data[3]  # attackers at t_f: colour is the alive flag, destroyed ones are rings
    q = hist.attacker_q[-1, 0].numpy()
    assert list(last.marker.color) == q.tolist()
    assert 0 < q.sum() < sc.n_attackers
    assert [s == "circle-open" for s in last.marker.symbol] == (q < 0.5).tolist()
    assert len(replay_figure(hist, sc, max_frames=5).frames) == 5
    # the time marker on the curves follows the frame
    assert fig.frames[-1].data[5].x == (sc.t_final, sc.t_final)


@needs_plotly
def test_bad_input():
    sc, hist = _rollout("P1", t_final=0.5)
    with pytest.raises(ValueError, match="record_positions"):
        replay_figure(replace(hist, attacker_pos=None), sc)
    with pytest.raises(ValueError, match="index 1 out of range"):
        replay_figure(hist, sc, index=1)
    with pytest.raises(ValueError, match="max_frames"):
        replay_figure(hist, sc, max_frames=1)


@needs_plotly
def test_swarm_render_html(tmp_path, capsys):
    out = tmp_path / "r.html"
    assert swarm(["render", "--controller", "greedy", "--mode", "P3", "--t-final", "2", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    html = out.read_text(encoding="utf-8")
    assert len(_frames_in_html(html)) == 5  # t = 0, 0.5, ..., 2 (--frame-every 10)
    assert "small_20v5  P3  greedy" in html
    assert swarm(["render", "--format", "html", "--t-final", "1", "--out", str(tmp_path / "x.gif")]) == 2
    assert "does not match" in capsys.readouterr().err
    assert swarm(["render", "--t-final", "1", "--out", str(tmp_path / "x.avi")]) == 2
    assert "cannot tell the format" in capsys.readouterr().err


def test_missing_mp4_writer_fails_before_simulating(tmp_path, capsys, monkeypatch):
    import swarm_env.viz.render

    monkeypatch.setattr(swarm_env.viz.render, "mp4_available", lambda: False)
    # an unknown scenario would fail later: the format check comes first
    assert swarm(["render", "--scenario", "no_such_scenario", "--out", str(tmp_path / "x.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "imageio-ffmpeg" in err and "Traceback" not in err
    assert not (tmp_path / "x.mp4").exists()


# -- in a real browser ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    if not Path(CHROMIUM).exists():
        # the test suite never installs a browser (make test changes nothing outside the checkout)
        pytest.skip(f"no Chromium at {CHROMIUM}: install one (e.g. apt-get install chromium, or "
                    "`python -m playwright install chromium` and put it on PATH) to run the browser test")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@needs_plotly
def test_replay_in_headless_chromium(browser, replay_p1, tmp_path):
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    errors, requests = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.on("request", lambda r: requests.append(r.url))
    page.goto(replay_p1.as_uri())
    page.wait_for_selector(".slider-rail-rect", timeout=60_000)
    page.wait_for_function("document.querySelector('.js-plotly-plot')._fullLayout !== undefined", timeout=60_000)
    gd = "document.querySelector('.js-plotly-plot')"
    label = ".slider-group > text.slider-label"  # the slider's current value
    assert page.text_content(label) == "t = 0.0 s"
    before = page.evaluate(f"window.replayBefore = JSON.stringify({gd}.data[3].x)")
    shot = page.screenshot(path=str(tmp_path / "replay.png"))
    # move the slider: a click on its rail near the end; the label and then the scene follow
    box = page.locator(".slider-rail-rect").bounding_box()
    page.mouse.click(box["x"] + 0.9 * box["width"], box["y"] + box["height"] / 2)
    page.wait_for_function(f"JSON.stringify({gd}.data[3].x) !== window.replayBefore", timeout=30_000)
    assert page.evaluate(f"JSON.stringify({gd}.data[3].x)") != before  # the attackers moved in the 3-D scene
    assert page.text_content(label) not in ("", "t = 0.0 s")
    assert page.evaluate(f"{gd}.data[{gd}.data.length - 1].x[0]") > 1.0  # the time marker on the curves moved
    assert errors == []
    assert requests and all(u.startswith("file://") for u in requests), requests
    page.close()
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "replay.png").convert("RGB"), dtype=np.float64)
    assert shot and img.std() > 20  # not blank
    red = ((img[..., 0] > 180) & (img[..., 1] < 60) & (img[..., 2] < 60)).sum()
    assert red > 50  # attackers (and their curve) drawn in red
