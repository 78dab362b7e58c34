"""Solvers on plain arrays: ADR, constrained LQR, KKT, lexicographic QP."""
