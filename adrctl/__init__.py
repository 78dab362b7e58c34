"""adrctl: Action Decomposition Regular, exact linear equality constraints for any RL policy.

`import adrctl` loads the models only (`import adrctl.solvers` for the solvers); `adrctl.rl`
brings gymnasium and torch.
"""

from __future__ import annotations

__version__ = "0.2.0"

from adrctl.errors import (
    AdrctlError,
    ConfigError,
    DimensionError,
    InfeasibleError,
    ModelError,
    SolverError,
)
from adrctl.models.linear import LinearConstraints, LinearDynamics

__all__ = [
    "AdrctlError",
    "ConfigError",
    "DimensionError",
    "InfeasibleError",
    "LinearConstraints",
    "LinearDynamics",
    "ModelError",
    "SolverError",
    "__version__",
]
