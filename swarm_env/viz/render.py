"""Rendering: RGB frames of an engagement, a human window, and animation files.

Frames are drawn with PIL (no matplotlib figure per frame). Two panels, both centred on the
fight: a top view (x-y) and a side view (x-z), each with a scale bar in the scenario's length
unit. Attackers are red and defenders cyan, both fading to black as their Q falls (destroyed or
dropped agents are black); the HVU is a gold star with a ring that darkens with Q_0. A header
gives the time, the mode and the survivors. The view is the scenario's start by default;
:meth:`Renderer.follow` gives an animation a view per frame that follows the fight (the agents
still in it), changing smoothly.

Example::

    >>> from swarm_env import Simulator, load_scenario
    >>> from swarm_env.viz.render import Renderer, write_animation
    >>> sim = Simulator(load_scenario("small_20v5"), 1, seed=0); st = sim.reset()
    >>> frame = Renderer(sim.scenario)(st)           # (H, W, 3) uint8
    >>> write_animation([frame, frame], "episode.gif", fps=10)
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..envs.episode import EngagementCore, make_config
from ..sim.scenario import Scenario
from ..sim.state import SimState

__all__ = ["ATTACKER_RGB", "DEFENDER_RGB", "EnvRendering", "HumanWindow", "Renderer", "fade", "mp4_available", "write_animation"]

ATTACKER_RGB = np.array([0.85, 0.1, 0.1])
DEFENDER_RGB = np.array([0.0, 0.8, 0.85])
HVU_RGB = np.array([1.0, 0.8, 0.0])
_BACKGROUND = (250, 250, 250)
_HEADER = 34


def fade(rgb: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Colour ``rgb`` (floats in [0, 1]) scaled towards black as survival ``q`` falls from 1 to 0."""
    q = np.clip(np.nan_to_num(np.asarray(q, dtype=np.float64)), 0.0, 1.0)
    return q[..., None] * rgb


def _fade(rgb: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(K, 3) uint8 colours of :func:`fade`."""
    return np.round(255 * fade(rgb, q)).astype(np.uint8)


class Renderer:
    """Draws one engagement of a :class:`SimState` as an (H, W, 3) uint8 frame.

    Args:
        scenario: fixes the view (centred between the HVU and the swarm's start).
        size: (height, width) in pixels; the width holds two square panels.
        half_width: half the side of each panel in world units (default ``0.6 * (attacker_distance
            + attacker_spread)``, at least ``1.5 * defender_radius``).
    """

    def __init__(self, scenario: Scenario, size: tuple[int, int] = (360, 680), half_width: float | None = None) -> None:
        self.scenario = scenario
        h, w = int(size[0]), int(size[1])
        if h < _HEADER + 40 or w < 80:
            raise ValueError(f"size {size} too small: need height >= {_HEADER + 40} and width >= 80")
        self.height, self.width = h, w
        axis = np.asarray(scenario.attacker_direction, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        hvu = np.asarray(scenario.hvu_pos, dtype=np.float64)
        self.centre = hvu + 0.5 * scenario.attacker_distance * axis
        self.half = float(half_width if half_width is not None else
                          max(0.6 * (scenario.attacker_distance + scenario.attacker_spread), 1.5 * scenario.defender_radius, 1.0))
        self.panel = min(h - _HEADER, w // 2)
        try:
            self.font = ImageFont.load_default(size=13)
        except TypeError:  # Pillow < 10.1
            self.font = ImageFont.load_default()

    def follow(self, states: Sequence[SimState], index: int = 0, window: int = 9) -> list[tuple[np.ndarray, float]]:
        """Views ``(centre, half_width)``, one per state, that follow the fight: each frame's box
        around the HVU and the agents still in it (Q > 0.05), with a margin, smoothed over
        ``window`` frames so that the camera glides; never smaller than 1.5 defender radii."""
        boxes = []
        for st in states:
            pts = [st.hvu_pos[index].detach().cpu().double().numpy()[None]]
            for pos, q in ((st.attacker_pos, st.attacker_q), (st.defender_pos, st.defender_q)):
                keep = q[index].detach().cpu().double().numpy() > 0.05
                pts.append(pos[index].detach().cpu().double().numpy()[keep])
            pts = np.concatenate(pts)
            lo, hi = pts.min(0), pts.max(0)
            boxes.append(np.concatenate([(lo + hi) / 2, [(hi - lo).max() / 2]]))
        boxes = np.array(boxes)
        k = max(1, min(window, len(boxes)))
        pad = np.pad(boxes, ((k // 2, k - 1 - k // 2), (0, 0)), mode="edge")
        smooth = np.stack([np.convolve(pad[:, j], np.ones(k) / k, mode="valid") for j in range(4)], 1)
        floor = 1.5 * self.scenario.defender_radius
        return [(row[:3], max(1.15 * row[3] + 1.0, floor)) for row in smooth]

    def _to_px(self, pos: np.ndarray, dims: tuple[int, int], x0: int, inside: bool = False):
        """World (K, 3) -> pixel (K, 2) in the panel starting at x0, clamped to its border; with
        ``inside`` also the mask of the points that lie in the panel (unclamped)."""
        s = self.panel / (2 * self.half)
        px = x0 + (pos[:, dims[0]] - self.centre[dims[0]] + self.half) * s
        py = _HEADER + (self.half - (pos[:, dims[1]] - self.centre[dims[1]])) * s
        xy = np.nan_to_num(np.stack([px, py], axis=-1))
        lo = np.array([x0 + 2, _HEADER + 2])
        hi = np.array([x0 + self.panel - 3, _HEADER + self.panel - 3])
        clamped = np.clip(xy, lo, hi)
        return (clamped, (clamped == xy).all(-1)) if inside else clamped

    def _scale_bar(self, draw: ImageDraw.ImageDraw, x0: int) -> None:
        """A bar of a round length (1, 2 or 5 x 10^k, about a quarter of the panel) at the panel's foot."""
        world = 0.5 * self.half
        mag = 10.0 ** np.floor(np.log10(world))
        length = max(m * mag for m in (1, 2, 5) if m * mag <= world)
        px = length * self.panel / (2 * self.half)
        x, y = x0 + 8, _HEADER + self.panel - 10
        draw.line([(x, y), (x + px, y)], fill=(60, 60, 60), width=2)
        for xe in (x, x + px):
            draw.line([(xe, y - 4), (xe, y + 4)], fill=(60, 60, 60), width=1)
        draw.text((x, y - 18), f"{length:g} (length unit)", fill=(60, 60, 60), font=self.font)

    def __call__(self, state: SimState, index: int = 0, title: str | None = None,
                 view: tuple[np.ndarray, float] | None = None) -> np.ndarray:
        """The frame of engagement ``index``; ``view``: ``(centre, half_width)`` for this frame only
        (e.g. from :meth:`follow`), else the renderer's own."""
        if view is not None:
            saved = self.centre, self.half
            self.centre, self.half = np.asarray(view[0], dtype=np.float64), float(view[1])
            try:
                return self(state, index, title)
            finally:
                self.centre, self.half = saved
        sc = self.scenario
        ap = state.attacker_pos[index].detach().cpu().double().numpy()
        aq = state.attacker_q[index].detach().cpu().double().numpy()
        dp = state.defender_pos[index].detach().cpu().double().numpy()
        dq = state.defender_q[index].detach().cpu().double().numpy()
        hp = state.hvu_pos[index].detach().cpu().double().numpy()[None]
        hq = float(state.hvu_q[index])
        img = Image.new("RGB", (self.width, self.height), _BACKGROUND)
        draw = ImageDraw.Draw(img)
        a_col, d_col = _fade(ATTACKER_RGB, aq), _fade(DEFENDER_RGB, dq)
        h_col = tuple(int(c) for c in _fade(HVU_RGB, np.array([hq]))[0])
        for p, (dims, label) in enumerate((((0, 1), "top view (x, y)"), ((0, 2), "side view (x, z)"))):
            x0 = p * self.panel
            draw.rectangle([x0, _HEADER, x0 + self.panel - 1, _HEADER + self.panel - 1], outline=(180, 180, 180))
            draw.text((x0 + 4, _HEADER + 2), label, fill=(110, 110, 110), font=self.font)
            # HVU: gold star under the agents, ring (darkening with Q_0) over them
            hx, hy = self._to_px(hp, dims, x0)[0]
            star = [(hx + (7 if k % 2 == 0 else 3) * np.sin(k * np.pi / 5), hy - (7 if k % 2 == 0 else 3) * np.cos(k * np.pi / 5))
                    for k in range(10)]
            draw.polygon(star, fill=(255, 200, 0), outline=(60, 60, 60))
            # defenders (drawn under attackers), then attackers
            for pos, col, rad, q in ((dp, d_col, 4, dq), (ap, a_col, 2, aq)):
                xy, ok = self._to_px(pos, dims, x0, inside=True)
                ok |= q > 0.05  # an agent still in the fight stays visible at the border; the dead outside do not
                for (x, y), c in zip(xy[ok], col[ok]):
                    draw.ellipse([x - rad, y - rad, x + rad, y + rad], fill=tuple(int(v) for v in c))
            r = 10
            draw.ellipse([hx - r, hy - r, hx + r, hy + r], outline=h_col, width=2)
            self._scale_bar(draw, x0)
        t = float(state.t[index])
        n_a = int(state.attacker_alive[index].sum())
        n_d = int(state.defender_alive[index].sum())
        head = title if title is not None else f"{sc.name}  mode {sc.mode}"
        line1 = f"{head}   t = {t:5.1f} / {sc.t_final:g} s   HVU Q = {hq:.3f}"
        line2 = (f"attackers alive {n_a}/{sc.n_attackers} (sum Q {aq.sum():.1f})   "
                 f"defenders alive {n_d}/{sc.n_defenders} (sum Q {dq.sum():.1f})")
        draw.text((4, 2), line1, fill=(20, 20, 20), font=self.font)
        draw.text((4, 17), line2, fill=(20, 20, 20), font=self.font)
        return np.asarray(img, dtype=np.uint8).copy()


def _display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and importlib.util.find_spec("tkinter") is not None


class HumanWindow:
    """A tkinter window that shows frames (``render_mode="human"``).

    Where no display exists (no ``DISPLAY`` / ``WAYLAND_DISPLAY``, or no tkinter) it warns once
    and shows nothing.
    """

    def __init__(self, title: str = "HVU defense") -> None:
        self.title = title
        self._root = None
        self._label = None
        self._photo = None
        self.available = _display_available()
        if not self.available:
            warnings.warn("render_mode='human': no display available; frames are not shown", stacklevel=3)

    def show(self, frame: np.ndarray) -> None:
        if not self.available:
            return
        import tkinter as tk

        from PIL import ImageTk

        try:
            if self._root is None:
                self._root = tk.Tk()
                self._root.title(self.title)
                self._label = tk.Label(self._root)
                self._label.pack()
            self._photo = ImageTk.PhotoImage(Image.fromarray(frame))
            self._label.configure(image=self._photo)
            self._root.update_idletasks()
            self._root.update()
        except tk.TclError as exc:  # display went away or cannot be opened
            warnings.warn(f"render_mode='human': cannot show the window ({exc})", stacklevel=2)
            self.available = False
            self._root = None

    def close(self) -> None:
        if self._root is not None:
            try:
                self._root.destroy()
            except Exception:  # already gone
                pass
            self._root = None


class EnvRendering:
    """The common set-up, ``render()`` and ``close()`` of the B = 1 environments (ParallelEnv,
    Gymnasium env).

    The environment calls :meth:`_init_single` first in its ``__init__`` (it sets ``config``,
    ``scenario``, ``render_mode``, the ``render_fps`` of ``metadata`` and ``_core``, one
    EngagementCore); ``_warn`` is how it reports a call without a render mode.
    """

    _renderer: Renderer | None = None
    _window: HumanWindow | None = None

    def _init_single(self, render_mode: str | None, kwargs: dict) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.config = make_config(**kwargs)
        self.scenario = self.config.scenario
        self.render_mode = render_mode
        # one frame per decision
        fps = max(1, round(1.0 / (self.config.action_repeat * self.scenario.dt)))
        self.metadata = {**self.metadata, "render_fps": fps}
        self._core = EngagementCore(self.config, batch_size=1)
        self._renderer = None
        self._window = None

    def _warn(self, msg: str) -> None:
        warnings.warn(msg, stacklevel=3)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            self._warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if not self._core.started:
            raise RuntimeError("render() before reset(): call reset() first")
        if self._renderer is None:
            self._renderer = Renderer(self.scenario)
        frame = self._renderer(self._core.state)
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = HumanWindow("swarm_env/HVUDefense-v0")
        self._window.show(frame)
        return None

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None


def mp4_available() -> bool:
    """Whether an mp4 writer is installed (``imageio-ffmpeg`` or ``av``)."""
    return any(importlib.util.find_spec(m) is not None for m in ("imageio_ffmpeg", "av"))


def write_animation(frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: float = 10.0) -> Path:
    """Write frames (each (H, W, 3) uint8) as ``.gif`` (always) or ``.mp4`` (with an mp4 writer).

    The file is written beside its target and moved into place, so a reader never sees half a file.

    Raises:
        ValueError: no frames, mixed frame shapes, or an unsupported suffix.
        RuntimeError: ``.mp4`` without an mp4 writer installed (the message says what to install).
    """
    import imageio.v3 as iio

    path = Path(path)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("write_animation: no frames")
    if any(f.shape != frames[0].shape or f.ndim != 3 or f.shape[2] != 3 for f in frames):
        raise ValueError("write_animation: every frame must be (H, W, 3) of one shape")
    if not (fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        if suffix == ".gif":
            iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
        elif suffix == ".mp4":
            if not mp4_available():
                raise RuntimeError("writing .mp4 needs an mp4 writer: pip install imageio-ffmpeg (or av); or write a .gif")
            h, w = frames[0].shape[:2]  # codecs want multiples of 16: pad with the background, not resize
            ph, pw = -h % 16, -w % 16
            if ph or pw:
                frames = [np.pad(f, ((0, ph), (0, pw), (0, 0)), constant_values=_BACKGROUND[0]) for f in frames]
            if importlib.util.find_spec("imageio_ffmpeg") is not None:
                iio.imwrite(tmp, np.stack(frames), extension=".mp4", plugin="FFMPEG", fps=fps)
            else:
                iio.imwrite(tmp, np.stack(frames), extension=".mp4", plugin="pyav", fps=fps, codec="libx264")
        else:
            raise ValueError(f"unsupported animation format {path.suffix!r}: use .gif or .mp4")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
