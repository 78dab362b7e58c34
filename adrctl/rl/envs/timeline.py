"""Moved to `adrctl.models.timeline` (constraint slicing is not RL-specific); re-exported here."""

from adrctl.models.timeline import constraints_tail, empty_constraints, place_constraints

__all__ = ["constraints_tail", "empty_constraints", "place_constraints"]
