"""The adrctl exception tree: every error is an `AdrctlError` and the matching builtin."""

from __future__ import annotations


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


__all__ = [
    "AdrctlError",
    "CheckpointError",
    "ConfigError",
    "DimensionError",
    "InfeasibleError",
    "ModelError",
    "SolverError",
]
