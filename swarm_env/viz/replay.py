"""Interactive 3-D replay of one engagement as a self-contained HTML file (plotly).

The page holds a rotatable, zoomable 3-D scene (attackers, defenders, the HVU and short trails),
a time slider with a play button, and the survival curves of the HVU, the attackers and the
defenders below it with a marker at the shown time. The plotly.js bundle is embedded, so the
file opens without a network connection. Colours are those of :mod:`swarm_env.viz.render`: attackers
red and defenders cyan, fading to black as their Q falls (in P0 Q is the alive flag, so
destroyed agents are black); agents removed from the engagement (P0 destroyed, P3 below the
survival threshold) are drawn as crosses. The HVU is a gold diamond darkening with Q_0.

Example::

    >>> from swarm_env import Simulator, load_scenario
    >>> from swarm_env.viz.replay import write_replay
    >>> sc = load_scenario("small_20v5", mode="P1", t_final=10)
    >>> hist = Simulator(sc, 1, seed=0).rollout(record_positions=True)
    >>> write_replay(hist, sc, "replay.html")                     # doctest: +SKIP

(``swarm render --format html`` does the same for any controller.)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.scenario import Scenario
from ..sim.state import Rollout
from .render import ATTACKER_RGB, DEFENDER_RGB, HVU_RGB

__all__ = ["replay_figure", "write_replay"]

_TRAIL_WHITE = 0.55  # trails: the agent colour mixed this far towards white


def _css(rgb: np.ndarray, white: float = 0.0) -> str:
    c = np.round(255 * ((1 - white) * np.asarray(rgb, dtype=np.float64) + white)).astype(int)
    return f"rgb({c[0]},{c[1]},{c[2]})"


def _fade_scale(rgb: np.ndarray) -> list[list[Any]]:
    """A colour scale from black (Q = 0) to ``rgb`` (Q = 1): the fade of :func:`swarm_env.viz.render.fade`."""
    return [[0.0, "rgb(0,0,0)"], [1.0, _css(rgb)]]


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().double().numpy() if hasattr(x, "detach") else np.asarray(x, dtype=np.float64)


def _rounded(x: np.ndarray, decimals: int) -> list:
    return np.round(np.nan_to_num(x), decimals).tolist()


def _trail_xyz(pos: np.ndarray, decimals: int) -> tuple[list, list, list]:
    """(L, K, 3) positions of K agents over L frames -> x, y, z lists, agents separated by None."""
    out: tuple[list, list, list] = ([], [], [])
    for k in range(pos.shape[1]):
        for d in range(3):
            out[d].extend(_rounded(pos[:, k, d], decimals))
            out[d].append(None)
    return out


@dataclass(frozen=True)
class _Engagement:
    """One engagement of a rollout as numpy arrays (time major)."""

    t: np.ndarray  # (T+1,)
    attacker_pos: np.ndarray  # (T+1, N, 3)
    defender_pos: np.ndarray  # (T+1, M, 3)
    attacker_q: np.ndarray  # (T+1, N)
    defender_q: np.ndarray  # (T+1, M)
    hvu_q: np.ndarray  # (T+1,)
    hvu_pos: np.ndarray  # (3,)
    removed_below: float | None  # Q under which an agent has left the engagement (P0, P3), None in P1, P2

    @classmethod
    def of(cls, rollout: Rollout, scenario: Scenario, index: int) -> _Engagement:
        if rollout.attacker_pos is None or rollout.defender_pos is None:
            raise ValueError("replay needs positions: record the rollout with sim.rollout(..., record_positions=True)")
        batch = rollout.hvu_q.shape[1]
        if not 0 <= index < batch:
            raise ValueError(f"index {index} out of range for a batch of {batch} engagements")
        return cls(_numpy(rollout.t), _numpy(rollout.attacker_pos[:, index]), _numpy(rollout.defender_pos[:, index]),
                   _numpy(rollout.attacker_q[:, index]), _numpy(rollout.defender_q[:, index]),
                   _numpy(rollout.hvu_q[:, index]), _numpy(rollout.final.hvu_pos[index]),
                   {"P0": 0.5, "P3": scenario.survival_threshold}.get(scenario.mode))

    def in_play(self, q: np.ndarray) -> int:
        return int(q.shape[0] if self.removed_below is None else (q >= self.removed_below).sum())

    def symbols(self, q: np.ndarray) -> list[str] | str:
        """Markers: a filled circle in play, a ring once removed."""
        if self.removed_below is None:
            return "circle"
        return ["circle-open" if v < self.removed_below else "circle" for v in q]

    def scene_box(self, frames_at: np.ndarray) -> tuple[list[list[float]], dict[str, float]]:
        """Axis ranges holding every shown position, and the aspect ratio of true proportions
        (no side shorter than 0.3 of the longest)."""
        shown = np.concatenate([self.attacker_pos[frames_at].reshape(-1, 3), self.defender_pos[frames_at].reshape(-1, 3),
                                self.hvu_pos[None]])
        shown = np.nan_to_num(shown)
        lo, hi = shown.min(0), shown.max(0)
        span = np.maximum(hi - lo, 1.0) * 1.08 + 2.0
        span = np.maximum(span, 0.3 * span.max())
        mid = 0.5 * (lo + hi)
        ranges = [[round(float(mid[d] - span[d] / 2), 1), round(float(mid[d] + span[d] / 2), 1)] for d in range(3)]
        return ranges, {k: round(float(r), 3) for k, r in zip("xyz", span / span.max())}


def _mean(q: np.ndarray) -> np.ndarray:
    return q.mean(-1) if q.shape[-1] else np.zeros(q.shape[0])


def replay_figure(
    rollout: Rollout,
    scenario: Scenario,
    *,
    index: int = 0,
    title: str | None = None,
    max_frames: int = 150,
    trail: int = 6,
    decimals: int = 1,
):
    """The replay of engagement ``index`` of ``rollout`` as a :class:`plotly.graph_objects.Figure`.

    Args:
        rollout: a rollout recorded with ``record_positions=True``.
        scenario: the scenario it ran (its mode, sizes and survival threshold); give the mode the
            simulator actually used (``load_scenario(..., mode=...)``).
        index: which engagement of the batch.
        title: heading (default the scenario's name and mode).
        max_frames: at most this many frames, evenly spaced over the rollout (first and last kept).
        trail: the trails reach back this many frames (0: none).
        decimals: positions are rounded to this many decimals (file size).

    Raises:
        ValueError: positions not recorded, ``index`` out of range, or bad ``max_frames`` / ``trail``.
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    if trail < 0:
        raise ValueError(f"trail must be >= 0, got {trail}")
    e = _Engagement.of(rollout, scenario, index)
    mode, t = scenario.mode, e.t
    n_att, n_def = e.attacker_pos.shape[1], e.defender_pos.shape[1]
    frames_at = np.unique(np.round(np.linspace(0, len(t) - 1, min(max_frames, len(t)))).astype(int))
    q_word = "alive" if mode == "P0" else "Q"
    ring = "black ring: destroyed" if mode == "P0" else "colour: Q" + (", ring: dropped" if mode == "P3" else "")
    agents = ((e.defender_pos, e.defender_q), (e.attacker_pos, e.attacker_q))

    def moving(j: int) -> list[dict[str, Any]]:
        """What changes over time in the six animated traces (attacker and defender trails,
        defenders, attackers, HVU, time marker) at time index j; the frames carry only this."""
        at = int(np.searchsorted(frames_at, j))
        past = frames_at[max(0, at - trail):at + 1]
        trails = [dict(zip("xyz", _trail_xyz(p[past], decimals) if trail else ([], [], [])))
                  for p in (e.attacker_pos, e.defender_pos)]
        markers = [{**dict(zip("xyz", (_rounded(p[j, :, d], decimals) for d in range(3)))),
                    "marker": {"color": _rounded(q[j], 3), "symbol": e.symbols(q[j])}} for p, q in agents]
        moved = [*trails, *markers, {"marker": {"color": [round(float(e.hvu_q[j]), 3)]}}]
        return [*({"type": "scatter3d", **m} for m in moved), {"type": "scatter", "x": [round(float(t[j]), 2)] * 2}]

    # the animated traces in full at the first frame (styles, names), then the static ones
    m = [{k: v for k, v in d.items() if k != "type"} for d in moving(int(frames_at[0]))]
    fade_marker = {"cmin": 0, "cmax": 1, "line": {"width": 0}}
    hover = {"mode": "markers", "hovertemplate": f"%{{text}}<br>{q_word} %{{marker.color}}<extra></extra>"}
    scene = [
        go.Scatter3d(**m[0], mode="lines", name="attacker trails", legendgroup="att", legendrank=2, hoverinfo="skip",
                     line={"color": _css(ATTACKER_RGB, _TRAIL_WHITE), "width": 2}),
        go.Scatter3d(**m[1], mode="lines", name="defender trails", legendgroup="def", legendrank=4, hoverinfo="skip",
                     line={"color": _css(DEFENDER_RGB, _TRAIL_WHITE), "width": 3}),
        go.Scatter3d(**m[2], **hover, name="defenders", legendgroup="def", showlegend=False,
                     text=[f"defender {k}" for k in range(n_def)]).update(
            marker={**fade_marker, "size": 6, "colorscale": _fade_scale(DEFENDER_RGB)}),
        go.Scatter3d(**m[3], **hover, name="attackers", legendgroup="att", showlegend=False,
                     text=[f"attacker {k}" for k in range(n_att)]).update(
            marker={**fade_marker, "size": 3.5, "colorscale": _fade_scale(ATTACKER_RGB), "showscale": mode != "P0",
                    "colorbar": {"title": {"text": "Q"}, "len": 0.45, "y": 0.78, "thickness": 12}}),
        go.Scatter3d(**m[4], x=[float(e.hvu_pos[0])], y=[float(e.hvu_pos[1])], z=[float(e.hvu_pos[2])], mode="markers",
                     name="HVU", legendrank=5, hovertemplate="HVU<br>Q_0 %{marker.color}<extra></extra>").update(
            marker={**fade_marker, "size": 9, "symbol": "diamond", "colorscale": _fade_scale(HVU_RGB),
                    "line": {"color": "rgb(60,60,60)", "width": 2}}),
        # legend entries of the agents (the animated traces' own icons would follow agent 0's colour)
        *(go.Scatter3d(x=[None], y=[None], z=[None], mode="markers", name=name, legendgroup=group, legendrank=rank,
                       marker={"color": _css(rgb), "size": 6}, hoverinfo="skip")
          for name, group, rgb, rank in ((f"attackers ({ring})", "att", ATTACKER_RGB, 1),
                                         (f"defenders ({ring})", "def", DEFENDER_RGB, 3))),
    ]
    every = max(1, (len(t) - 1) // 600 + 1)  # curves: at most ~600 points each
    of_agents = "fraction alive" if mode == "P0" else "mean Q"
    curves = [go.Scatter(x=np.round(t[::every], 3).tolist(), y=np.round(y[::every], 4).tolist(), mode="lines", name=name,
                         line={"color": _css(rgb), "width": 2})
              for name, y, rgb in ((f"HVU {'alive' if mode == 'P0' else 'Q_0'}", e.hvu_q, HVU_RGB),
                                   (f"attackers: {of_agents}", _mean(e.attacker_q), ATTACKER_RGB),
                                   (f"defenders: {of_agents}", _mean(e.defender_q), DEFENDER_RGB))]
    marker = go.Scatter(**m[5], y=[-0.02, 1.02], mode="lines", name="shown time", showlegend=False, hoverinfo="skip",
                        line={"color": "rgb(90,90,90)", "width": 1.5, "dash": "dot"})
    fig = make_subplots(rows=2, cols=1, specs=[[{"type": "scene"}], [{"type": "xy"}]], row_heights=[0.74, 0.26],
                        vertical_spacing=0.14)
    fig.add_traces(scene, rows=1, cols=1)
    fig.add_traces([*curves, marker], rows=2, cols=1)
    animated = [0, 1, 2, 3, 4, len(fig.data) - 1]

    head = title if title is not None else f"{scenario.name}  mode {mode}"

    def heading(j: int) -> str:
        hvu_now = f"HVU alive = {e.hvu_q[j]:.0f}" if mode == "P0" else f"HVU Q_0 = {e.hvu_q[j]:.3f}"
        return (f"{head}   t = {t[j]:.1f} s   {hvu_now}   attackers in play {e.in_play(e.attacker_q[j])}/{n_att} "
                f"(sum {q_word} {e.attacker_q[j].sum():.1f})   defenders in play {e.in_play(e.defender_q[j])}/{n_def} "
                f"(sum {q_word} {e.defender_q[j].sum():.1f})")

    fig.frames = [go.Frame(name=f"{k}", data=moving(int(j)), traces=animated, layout={"title": {"text": heading(int(j))}})
                  for k, j in enumerate(frames_at)]
    still = {"frame": {"duration": 0, "redraw": True}, "transition": {"duration": 0}, "mode": "immediate"}
    play = {**still, "frame": {"duration": 100, "redraw": True}, "fromcurrent": True}
    steps = [{"method": "animate", "label": f"{t[j]:.1f}", "args": [[f"{k}"], still]} for k, j in enumerate(frames_at)]
    ranges, aspect = e.scene_box(frames_at)
    axis = {"backgroundcolor": "rgb(246,246,246)", "gridcolor": "rgb(215,215,215)", "zerolinecolor": "rgb(190,190,190)",
            "nticks": 6}
    fig.update_layout(
        title={"text": heading(int(frames_at[0])), "x": 0.01, "font": {"size": 14}},
        height=900, margin={"l": 10, "r": 10, "t": 50, "b": 10}, template="plotly_white", uirevision="replay",
        scene={**{f"{d}axis": {**axis, "range": r, "title": {"text": d}} for d, r in zip("xyz", ranges)},
               "aspectmode": "manual", "aspectratio": aspect, "uirevision": "replay",
               "camera": {"eye": {"x": 0.15, "y": -0.8, "z": 0.45}, "center": {"x": 0, "y": 0, "z": 0}}},
        legend={"x": 0.0, "y": 0.98, "bgcolor": "rgba(255,255,255,0.75)", "itemsizing": "constant"},
        updatemenus=[{"type": "buttons", "direction": "left", "x": 0.0, "y": 0.335, "xanchor": "left", "yanchor": "top",
                      "pad": {"t": 0, "r": 8}, "showactive": False,
                      "buttons": [{"label": "play", "method": "animate", "args": [None, play]},
                                  {"label": "pause", "method": "animate", "args": [[None], {**still, "frame": {"duration": 0}}]}]}],
        sliders=[{"active": 0, "steps": steps, "x": 0.12, "len": 0.88, "y": 0.35, "yanchor": "top", "pad": {"t": 0},
                  "currentvalue": {"prefix": "t = ", "suffix": " s", "font": {"size": 13}}, "transition": {"duration": 0}}],
    )
    fig.update_xaxes(title_text="t [s]", range=[float(t[0]), float(t[-1])], row=2, col=1)
    fig.update_yaxes(title_text="P0: fraction alive" if mode == "P0" else "survival Q", range=[-0.03, 1.03], row=2, col=1)
    return fig


def write_replay(rollout: Rollout, scenario: Scenario, path: str | os.PathLike[str], **kwargs: Any) -> Path:
    """Write :func:`replay_figure` as one self-contained HTML file (plotly.js embedded, no network).

    The file is written beside its target and moved into place. Keyword arguments go to
    :func:`replay_figure`. Returns the path.
    """
    fig = replay_figure(rollout, scenario, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    html = fig.to_html(include_plotlyjs=True, full_html=True, auto_play=False,
                       config={"displaylogo": False, "responsive": True})
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        tmp.write_text(html, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
