"""The envs' rendering: none. `render_mode=None` only, and `render()` returns None."""

from __future__ import annotations

from gymnasium import logger

from adrctl.errors import RenderModeError


def check_render_mode(render_mode: str | None) -> None:
    """Refuse every render mode but None (`RenderModeError`, a `ModelError` and `TypeError`)."""
    if render_mode is not None:
        raise RenderModeError(
            f"render_mode: expected None (these envs do not render), got {render_mode!r}"
        )


class NoRender:
    """`render()` of an env without rendering: gymnasium's warning, then None."""

    render_mode: str | None = None

    def render(self) -> None:
        """Nothing to draw: warns (as gymnasium's envs do without a render mode), returns None."""
        logger.warn(
            f"{type(self).__name__}.render(): this env does not render (render_mode is None); "
            "read its state, or plot runs with adrctl plot"
        )
