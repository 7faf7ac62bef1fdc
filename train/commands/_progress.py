"""A progress bar over the physics steps of a rollout, for commands whose library call has none."""

from __future__ import annotations

from typing import Any


class Counted:
    """``controller`` with every call counted on ``bar`` (a tqdm bar, or None); every other
    attribute (``reset``, ``open_loop``, ``cost_summary`` ...) is the controller's own."""

    def __init__(self, controller: Any, bar: Any) -> None:
        self._controller = controller
        self._bar = bar

    def __call__(self, state: Any) -> Any:
        if self._bar is not None:
            self._bar.update(1)
        return self._controller(state)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._controller, name)


def step_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar of ``total`` physics steps (disabled: a bar that shows nothing)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step", mininterval=0.5, disable=not enabled)


def options(args: Any) -> dict[str, Any]:
    """The options of a call as written into its run folder's config.yaml (without the CLI's own)."""
    return {k: v for k, v in vars(args).items() if k not in ("func", "on_interrupt", "command")}
