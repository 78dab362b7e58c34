"""The adrctl exception tree: every error is an `AdrctlError` and the matching builtin."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any


class AdrctlError(Exception):
    """Base class of every error raised by adrctl."""


class DimensionError(AdrctlError, ValueError):
    """An array has the wrong shape, size or non-finite entries."""


class ModelError(AdrctlError, ValueError):
    """A symbolic model or constraint is ill-formed (free symbols, wrong arguments)."""


class InfeasibleError(AdrctlError, ValueError):
    """The equality constraints cannot be met; `residual` holds the smallest reachable violation."""

    def __init__(self, message: str, residual: float = float("nan")) -> None:
        super().__init__(message)
        self.residual = float(residual)


class ConfigError(AdrctlError, ValueError):
    """An option or configuration value is unknown or out of range."""


class SolverError(AdrctlError, ValueError):
    """A numerical backend is unknown, missing or failed."""


class CheckpointError(AdrctlError, ValueError):
    """A run's checkpoint or progress log is damaged, truncated, foreign or of another format."""


class RenderModeError(ModelError, TypeError):
    """A render mode the environment does not offer.

    Also a `TypeError`, which callers that try a mode and fall back without one expect of an
    unsupported keyword (SB3's `make_vec_env` asks for "rgb_array" first).
    """


class WrapperOrderError(ModelError):
    """An action-transforming wrapper sits between `ADRSafetyWrapper` and the base environment."""


class ConstraintMissWarning(UserWarning):
    """The safety layer cannot meet the constraints (the violation it reports is reachable)."""


def _reset_needed_error() -> type[Exception]:
    """`ResetNeededError`, built on first use so that `import adrctl` stays free of gymnasium.

    It subclasses gymnasium's `ResetNeeded` (so gymnasium code catching it still works) when
    gymnasium is installed, and `RuntimeError` in any case.
    """
    global _RESET_NEEDED
    if _RESET_NEEDED is None:
        bases: tuple[type[Exception], ...] = (AdrctlError, RuntimeError)
        try:
            from gymnasium.error import ResetNeeded
        except ImportError:  # pragma: no cover - gymnasium is a dependency
            pass
        else:
            bases = (AdrctlError, RuntimeError, ResetNeeded)
        _RESET_NEEDED = type(
            "ResetNeededError",
            bases,
            {
                "__doc__": "`step` was called before `reset` or after the episode's last step.",
                "__module__": __name__,
            },
        )
    return _RESET_NEEDED


_RESET_NEEDED: type[Exception] | None = None

if TYPE_CHECKING:

    class ResetNeededError(AdrctlError, RuntimeError):
        """`step` was called before `reset` or after the episode's last step."""


def __getattr__(name: str) -> Any:
    if name == "ResetNeededError":
        return _reset_needed_error()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AdrctlError",
    "CheckpointError",
    "ConfigError",
    "ConstraintMissWarning",
    "DimensionError",
    "InfeasibleError",
    "ModelError",
    "RenderModeError",
    "ResetNeededError",
    "SolverError",
    "WrapperOrderError",
]
