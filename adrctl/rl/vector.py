"""Safety for vector environments: one batched `SafetyLayer` correction per step for all envs.

`VectorSafety` is the engine behind `ADRVectorSafetyWrapper` (gymnasium vector envs) and
`adrctl.rl.sb3.ADRVecEnvWrapper` (Stable-Baselines3 `VecEnv`s). Per env it keeps the layer the
single-env `ADRSafetyWrapper` would keep (built at reset from the remaining constraints,
`t0 = t`, rebuilt when `constraints_version` changes) and per step it

1. reads every env's `state`, `t` and `constraints_version`;
2. groups the envs by (plan matrices, t): envs whose dynamics, constraints and `t0` are equal
   in value share one layer (so KeepStraight's 64 envs are one group); envs whose constraints
   differ only in their offsets `g1`, `g1T` (the station's goal) get layers of their own whose
   plans are retargeted from one another (`ADRPlan.retarget`: only the offsets are planned at
   reset) and so share the matrices, and one group;
3. calls `SafetyLayer.correct_rows` once per group: one `ADRPlan.correct_batch` (with per-row
   offsets where the layers differ) for the rows ADR answers alone, `SafetyLayer.correct` of
   the row's own layer for the rows that need a QP (and for every row of a group of fewer
   than 4 envs, where one batch costs more than their `correct` calls).

Each env's statuses, violations and QP calls are those of the single wrapper; the batched
exact actions equal its mat-vec results up to round-off (BLAS sums a matrix product in
another order), so the two agree to about 1e-15 relative, not bit for bit.

Reading the model data. In-process vector envs (`SyncVectorEnv`, SB3 `DummyVecEnv`) are
read directly on the sub-envs' `unwrapped` objects, as the single wrapper reads its own: one
list per attribute and one `np.concatenate` of the states (every state checked to have nx
entries). With warm caches that is about 7 µs for the three attributes of 64 envs plus 8 µs
to stack them; inside a training loop, where the policy and the 64 env steps run between two
reads, the same reads miss the caches and cost 40-100 µs (they touch each env's object, its
state array and its data). Envs that pushed their state into a shared array at every step
would save that read, but pay for the copy in their own step, for every env, so that is not
done. An env without `constraints_version` keeps its layer for the episode (as with the single
wrapper); the others are still tracked. Envs in other processes (`AsyncVectorEnv`,
`SubprocVecEnv`) are read with `get_attr`: three round trips to every worker per step, and
`constraints`/`dynamics` when a version changes. That is correct without any help from the
env, but it costs about as much as the step itself (measured by `adrctl bench --only vector`);
the alternative, states published in `info`, would need every env to publish them and would
miss changes made between steps (a `call("post_constraints", ...)`), so it is not used.
`get_attr` returns the first attribute of a name in the wrapper chain, so there a wrapper that
defines one of the read names is refused.

When all envs are corrected, share one plan's matrices and one `t` (the common case), the
step is one `SafetyLayer.correct_rows` for all rows, whose `ADRPlan.correct_batch` checks
every action and state (a non-finite action is then reported under the name `actions`).
Reset values (`violation_to_go`) are batched the same way (`violation_to_go_rows`).

Autoreset. gymnasium's default `NEXT_STEP` mode ignores the action sent right after an
episode ended (the env resets instead): that row is not corrected, its action is sent
unchanged and its `info` is the single wrapper's reset info (status "reset", zero actions,
`violation_to_go` from the new state). `DISABLED` mode resets through
`reset(options={"reset_mask": ...})`. In `SAME_STEP` mode the envs that ended were reset
inside the step: their layers are planned from the new state right after it, the final step's
keys go to `info["final_info"]` (masked to those envs) and the top level holds their reset
info, as with an `ADRSafetyWrapper` inside each sub-env. SB3 resets inside `step_wait`: the
step's info is the terminal step's, the reset info goes to `reset_infos`.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from operator import attrgetter, is_not
from time import perf_counter
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from adrctl._validation import FloatArray, check_array
from adrctl.errors import (
    ConfigError,
    ConstraintMissWarning,
    DimensionError,
    ModelError,
    ResetNeededError,
    SolverError,
    WrapperOrderError,
)
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.models.timeline import constraints_tail
from adrctl.rl.wrappers import (
    QP_STATUS,
    check_action_size,
    check_no_action_wrapper_below,
    dynamics_probe,
    safety_settings,
    safety_wrapper_in_chain,
)
from adrctl.solvers.action_sets import Box
from adrctl.solvers.safety import BatchCorrection, Correction, SafetyLayer

_REQUIRED = ("dynamics", "constraints", "state", "t")
#: Every attribute the wrappers read on a sub-env's `unwrapped` env.
READ_NAMES = (*_REQUIRED, "constraints_version")
_F64 = np.dtype(np.float64)
_SMALL = 4  # groups of fewer rows run `SafetyLayer.correct` per row (cheaper than a batch)

#: Reads attribute `name` of the envs `indices` (None: all), in order. A reader may also have
#: `present(name) -> list[bool]` (per env, whether it has the attribute) and `partial` (whether
#: it can read some envs of a name that others lack); without them, a name is read from all
#: envs or none.
Reader = Callable[[str, Sequence[int] | None], list[Any]]


@dataclass(frozen=True, slots=True)
class VectorCorrection:
    """What `VectorSafety.correct` did to the N envs at one step.

    Attributes:
        policy_action: the actions received, float64, shape (N, nu) (zeros where `active` is
            False, as the single wrapper's reset info).
        corrected_action: the actions to send, float64, shape (N, nu); where `active` is
            False, the received action (the env ignores it) but reported as zeros in `info`.
        violation: per env, `Correction.violation` (0 where inactive).
        violation_to_go: per env, `Correction.violation_to_go`.
        status: per env, `Correction.status` ("reset" where inactive), an object array.
        qp_status: per env, the single wrapper's deprecated `qp_status`, an object array.
        active: which envs were corrected (False: the env resets instead of stepping).
    """

    policy_action: FloatArray
    corrected_action: FloatArray
    violation: FloatArray
    violation_to_go: FloatArray
    status: NDArray[np.object_]
    qp_status: NDArray[np.object_]
    active: NDArray[np.bool_]


def _digest(dynamics: Any, constraints: LinearConstraints, t: int) -> tuple[bytes, bytes]:
    """Content keys of (dynamics, remaining constraints, t): equal for equal values.

    Returns the key of the matrices (dynamics, `Gs`, `Ga`, `GsT`, t) and the key of all
    (the matrices and the offsets `g1`, `g1T`).
    """
    h = hashlib.blake2b(digest_size=20)
    h.update(repr((t, constraints.horizon, constraints.nx, constraints.nu)).encode())
    arrays: list[Any] = [*constraints.Gs, *constraints.Ga, constraints.GsT]
    steps = [dynamics] if isinstance(dynamics, LinearDynamics) else list(dynamics)
    h.update(repr(isinstance(dynamics, LinearDynamics)).encode())
    for d in steps:
        arrays += [d.Fs, d.Fa, d.f1]
    _update(h, arrays)
    matrices = h.digest()
    _update(h, [*constraints.g1, constraints.g1T])
    return matrices, h.digest()


#: Times beyond this are clipped to it: outside every plan, where actions pass.
_T_LIMIT = 2**62


def _checked_times(times: list[Any]) -> list[int]:
    """The envs' times as ints (numpy integers converted, huge ones clipped to `_T_LIMIT`).

    Raises:
        DimensionError: a time that is not an integer, naming the sub-env.
    """
    out = []
    for i, v in enumerate(times):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise DimensionError(f"env: sub-env {i}: t: expected an integer time step, got {v!r}")
        out.append(min(max(int(v), -_T_LIMIT), _T_LIMIT))
    return out


def _check_states(X: FloatArray) -> None:
    """Raise the `DimensionError` naming the sub-env whose state is not finite."""
    bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise DimensionError(
            f"env: sub-env {i}: state: expected finite values, got {X[i].tolist()!r}"
        )


def _check_actions(A: FloatArray) -> None:
    """Raise the `DimensionError` naming `actions` if an action is not finite."""
    flat = A.ravel()
    if not math.isfinite(flat.dot(flat)):  # NaN, inf (or squares that overflow)
        check_array("actions", A, A.shape)


def _state_matrix(states: list[Any], n: int, nx: int) -> FloatArray:
    """The states as a float64 (n, nx) array, or a `DimensionError` naming the sub-env.

    The message names the first sub-env whose state is not a real array of shape (nx,), as
    the single wrapper names `env.unwrapped.state`.
    """
    for i, state in enumerate(states):
        try:
            x = np.asarray(state)
        except (TypeError, ValueError, RuntimeError):
            x = None
        real = x is not None and x.dtype.kind in "fiu"
        if x is None or not real or x.shape != (nx,):
            if x is not None and real:
                found = f"shape {x.shape}"
            elif isinstance(state, np.ndarray):
                found = f"dtype {state.dtype}"
            else:
                found = type(state).__name__
            raise DimensionError(
                f"env: sub-env {i}: state: expected a real array of shape ({nx},), got {found}"
            )
    X = np.array(states, dtype=_F64)
    if X.shape != (n, nx):
        raise DimensionError(
            f"env: expected the states of {n} envs, shape ({n}, {nx}), got shape {X.shape}"
        )
    return X


def _update(h: Any, arrays: list[Any]) -> None:
    for arr in arrays:
        arr = np.ascontiguousarray(arr, dtype=_F64)
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())


class VectorSafety:
    """Per-env safety layers of a vector env and one batched correction per step.

    Args:
        num_envs: number of envs N.
        action_space: the sub-envs' (single) action space, a 1-D `Box`.
        read: reads an attribute of the sub-envs' `unwrapped` objects (see `Reader`).
        lookahead, spread, solver, on_failure, bounded, rtol, tol, fallback, solver_options,
            warn_on_miss: as `ADRSafetyWrapper` (every option is checked here).

    Attributes:
        layers: the current `SafetyLayer` per env (None before the first reset); equal
            constraints share one object.
        safety_seconds: cumulative wall time inside `begin`, `correct`, `after_reset` [s].
        read_seconds: the part spent reading the envs' model data [s].
        build_seconds: the part spent building layers [s].
        steps: calls of `correct`.
        env_steps: env steps corrected (the action after an episode end does not count).
    """

    def __init__(
        self,
        num_envs: int,
        action_space: gym.spaces.Space[Any],
        read: Reader,
        *,
        lookahead: bool = True,
        spread: float | None = None,
        solver: str = "daqp",
        on_failure: Literal["raise", "unbounded"] = "raise",
        bounded: bool | None = None,
        rtol: float | None = None,
        tol: float = 1e-9,
        fallback: Sequence[str] | None = None,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        warn_on_miss: bool = True,
    ) -> None:
        if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
            raise ModelError(f"env: expected a 1-D Box action space per env, got {action_space}")
        settings = safety_settings(
            action_space, lookahead=lookahead, spread=spread, solver=solver,
            on_failure=on_failure, bounded=bounded, rtol=rtol, tol=tol, fallback=fallback,
            solver_options=solver_options, warn_on_miss=warn_on_miss,
        )  # fmt: skip
        self.warn_on_miss = settings.warn_on_miss
        self.num_envs = int(num_envs)
        self.read = read
        self.on_failure = settings.on_failure
        self.nu = int(action_space.shape[0])
        self.bounded = settings.bounded
        self.action_set: Box | None = settings.action_set
        self._options: dict[str, Any] = dict(settings.layer_options)
        try:
            names = [n for n in _REQUIRED if not all(v is not None for v in read(n, None))]
        except AttributeError as exc:
            raise ModelError(
                f"env: expected every sub-env's unwrapped env to provide {', '.join(_REQUIRED)} "
                f"(the model-based safety layer reads them; the vector wrappers take linear "
                f"models, for `model`/`schedule` envs put an ADRSafetyWrapper in each env): {exc}"
            ) from exc
        if "dynamics" in names or "constraints" in names:
            missing = [n for n in names if n in ("dynamics", "constraints")]
            raise ModelError(
                f"env: expected every sub-env's unwrapped env to provide {', '.join(_REQUIRED)};"
                f" {', '.join(missing)} missing or None (the vector wrappers take linear "
                "models; for `model`/`schedule` envs put an ADRSafetyWrapper in each env)"
            )
        self._vrows = self._versioned_rows(read)
        probe = read("dynamics", [0])[0]
        probe = probe if isinstance(probe, LinearDynamics) else next(iter(probe))
        if not isinstance(probe, LinearDynamics):
            raise ModelError(f"env: expected dynamics to be LinearDynamics, got {type(probe)}")
        check_action_size(action_space, probe.nu, "the sub-envs' dynamics'")
        none = LinearConstraints([], [], [], nx=probe.nx, nu=probe.nu)
        SafetyLayer(probe, none, self.action_set, **self._options)  # checks every option
        self.nx = probe.nx
        n = self.num_envs
        self.layers: list[SafetyLayer | None] = [None] * n
        self._planned: list[tuple[Any, Any, int] | None] = [None] * n
        self._planned_lc: list[Any] = [None] * n  # the planned objects, for `_replaced`
        self._planned_dyn: list[Any] = [None] * n
        self._keys: list[bytes | None] = [None] * n
        self._cache: dict[bytes, SafetyLayer] = {}
        self._families: dict[bytes, SafetyLayer] = {}  # by matrices key: a layer to retarget
        self._fams = np.zeros(n, dtype=np.int64)  # a small integer per plan matrices token
        self._one_family = False
        self._same: dict[bytes, LinearDynamics] = {}  # one object per dynamics value
        self._codes = np.zeros(n, dtype=np.int64)  # a small integer per layer, for grouping
        self._versions: list[Any] = [None] * n
        self._warned = [False] * n
        self.X = np.zeros((n, self.nx))
        self._times: list[Any] = [0] * n
        self._T: NDArray[np.int64] | None = None
        self.safety_seconds = 0.0
        self.read_seconds = 0.0
        self.build_seconds = 0.0
        self.steps = 0
        self.env_steps = 0
        self._ready = False
        self._one_layer = self._one_time = False
        self._all = np.ones(n, dtype=bool)
        self._all.flags.writeable = False
        self._rows = np.arange(n)
        self._rows.flags.writeable = False
        self._unbounded = np.array(["unbounded"] * n, dtype=object)  # copied per step
        self._same_status: dict[str, NDArray[np.object_]] = {}  # all-equal statuses, copied

    def _versioned_rows(self, read: Reader) -> list[int] | None:
        """The envs that have `constraints_version` (None: all), as the single wrapper's.

        An env without it keeps its layer for the episode (rebuilt at resets only), the others
        are rebuilt when their version changes.

        Raises:
            ModelError: some envs have it and others not, with a reader that reads all envs.
        """
        present = getattr(read, "present", None)
        if present is None:
            try:
                read("constraints_version", None)
            except AttributeError:
                return []
            return None
        have = [bool(v) for v in present("constraints_version")]
        if all(have):
            return None
        rows = [i for i, h in enumerate(have) if h]
        if rows and not getattr(read, "partial", False):
            raise ModelError(
                f"env: sub-envs {rows} have `constraints_version` and sub-envs "
                f"{[i for i, h in enumerate(have) if not h]} do not; read through get_attr, "
                "either all or none must have it"
            )
        return rows

    def _read_versions(self, indices: Sequence[int] | None) -> list[Any] | None:
        """`constraints_version` of the envs `indices` (None: all), None for envs without it."""
        vrows = self._vrows
        if vrows is None:
            return self.read("constraints_version", indices)
        if not vrows:
            return None
        idx = range(self.num_envs) if indices is None else indices
        have = set(vrows)
        rows = [i for i in idx if i in have]
        got = dict(zip(rows, self.read("constraints_version", rows) if rows else [], strict=True))
        return [got.get(i) for i in idx]

    # -- model data ----------------------------------------------------------------------------

    def _read_state(self) -> None:
        """Read every env's state, time and constraints version; rebuild the stale layers."""
        start = perf_counter()
        read = self.read
        versions: list[Any] | None
        if isinstance(read, LocalReader) and self._vrows is None:  # one list per attribute
            bases = read.bases
            states = [b.state for b in bases]
            times = [b.t for b in bases]
            versions = [b.constraints_version for b in bases]
        else:
            versions = self._read_versions(None)
            states, times = read("state", None), read("t", None)
        self._store_state(states, times)
        stale: list[int] = []
        if versions is not None and versions != self._versions:
            stale = [i for i, (v, w) in enumerate(zip(versions, self._versions, strict=True))
                     if v != w]  # fmt: skip
        if isinstance(read, LocalReader):
            stale += self._replaced(read)
        self.read_seconds += perf_counter() - start
        if stale:
            self._build(sorted(set(stale)))

    def _replaced(self, read: LocalReader) -> list[int]:
        """In-process envs whose `constraints` or `dynamics` object was replaced since planned.

        As `ADRSafetyWrapper` checks, with or without `constraints_version` (a new object
        re-plans even when the version was not incremented). Two C-level passes over the envs
        when nothing was replaced.
        """
        bases = read.bases
        lcs, dyns = [b.constraints for b in bases], [b.dynamics for b in bases]
        if not (
            any(map(is_not, lcs, self._planned_lc)) or any(map(is_not, dyns, self._planned_dyn))
        ):
            return []
        return [
            i
            for i, (lc, dyn, planned) in enumerate(zip(lcs, dyns, self._planned, strict=True))
            if planned is not None and (lc is not planned[0] or dyn is not planned[1])
        ]

    def _store_state(self, states: list[Any], times: list[Any]) -> None:
        """`X` (N, nx) float64 and the times (`T`) from the envs' `state` and `t`."""
        n, nx = self.num_envs, self.nx
        X: Any = None
        if len(states) == n:
            try:  # one call for N arrays; every state (nx,) is checked by its length
                X = np.concatenate(states)
            except (TypeError, ValueError):
                X = None
        if X is None or X.shape != (n * nx,) or max(map(len, states)) != nx:
            X = _state_matrix(states, n, nx)
        elif X.dtype is not _F64:
            # Not real: `_state_matrix` names the sub-env.
            X = X.astype(_F64) if X.dtype.kind in "fiu" else _state_matrix(states, n, nx)
        self.X = X.reshape(n, nx)
        if len(times) != n:
            raise ModelError(f"env: expected {n} times t, got {len(times)}")
        first = times[0] if times else 0
        self._one_time = times.count(first) == n
        if not (self._one_time and type(first) is int):
            times = _checked_times(times)
        self._times = times
        self._T = None

    @property
    def T(self) -> NDArray[np.int64]:
        """Every env's current time step `t`, int64 (N,) (as last read)."""
        if self._T is None:
            self._T = np.fromiter(self._times, dtype=np.int64, count=self.num_envs)
        return self._T

    def _canonical(self, dynamics: Any) -> Any:
        """The same dynamics object for equal values (layers then share lookahead matrices).

        The table is emptied when it outgrows the envs (`_regroup`), so that dynamics drawn
        anew every episode do not accumulate; only the sharing with older layers is lost.
        """
        if isinstance(dynamics, LinearDynamics):
            arrays = (dynamics.Fs, dynamics.Fa, dynamics.f1)
            key = b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)
            key += repr(tuple(a.shape for a in arrays)).encode()
            return self._same.setdefault(key, dynamics)
        return [self._canonical(d) for d in dynamics]

    def _build(self, indices: Sequence[int]) -> None:
        """Plan env i's remaining constraints from its current t, as `ADRSafetyWrapper` does."""
        if not indices:
            return
        start = perf_counter()
        read, idx = self.read, list(indices)
        constraints = read("constraints", idx)
        dynamics = read("dynamics", idx)
        versions = self._read_versions(idx) or [None] * len(idx)
        self.read_seconds += perf_counter() - start
        changed = False
        for i, lc, dyn, version in zip(idx, constraints, dynamics, versions, strict=True):
            t = int(self.T[i])
            previous, self._versions[i] = self._versions[i], version
            planned = self._planned[i]
            if (
                planned is not None
                and planned[0] is lc
                and planned[1] is dyn
                and planned[2] == t
                and version == previous  # a new version: changed in place, re-plan
            ):
                continue  # the same constraints from the same step (a new episode of a fixed task)
            self._planned[i] = (lc, dyn, t)
            self._planned_lc[i], self._planned_dyn[i] = lc, dyn
            changed = True
            if not isinstance(lc, LinearConstraints):
                raise ModelError(
                    f"env: sub-env {i}: constraints: expected LinearConstraints, got "
                    f"{type(lc).__name__}"
                )
            if not isinstance(dyn, LinearDynamics):
                dynamics_probe(f"env: sub-env {i}: dynamics", dyn)
            steps = self._canonical(dyn if isinstance(dyn, LinearDynamics) else list(dyn)[t:])
            tail = constraints_tail(lc, t)
            matrices, key = _digest(steps, tail, t)
            layer = self._cache.get(key)
            if layer is None:
                # A layer of the same matrices: only the offsets are planned (`ADRPlan.retarget`).
                reuse = self._families.get(matrices, self.layers[i])
                layer = SafetyLayer(
                    steps, tail, self.action_set, t0=t, reuse=reuse, **self._options
                )
                self._cache[key] = layer
            self._families[matrices] = layer
            self.layers[i], self._keys[i] = layer, key
        if changed:
            self._regroup()
        self.build_seconds += perf_counter() - start

    def _regroup(self) -> None:
        """Drop the unused layers; the layer codes and plan-matrices tokens used for grouping."""
        used = set(self._keys)
        self._cache = {k: v for k, v in self._cache.items() if k in used}
        if len(self._same) > 2 * self.num_envs + 16:  # dynamics of earlier episodes
            self._same.clear()  # (new values per episode: domain randomisation)
        alive = {id(layer) for layer in self.layers}
        self._families = {k: v for k, v in self._families.items() if id(v) in alive}
        codes = {id(layer): c for c, layer in enumerate(self._cache.values())}
        self._codes = np.array([codes.get(id(layer), -1) for layer in self.layers], np.int64)
        self._one_layer = bool((self._codes == self._codes[0]).all())
        tokens: dict[int, int] = {}
        self._fams = np.array(
            [
                -1 if layer is None else tokens.setdefault(id(layer.plan.matrices), len(tokens))
                for layer in self.layers
            ],
            np.int64,
        )
        self._one_family = bool((self._fams == self._fams[0]).all())

    def after_reset(self, indices: Sequence[int]) -> tuple[FloatArray, list[float]]:
        """Envs `indices` were reset: read them, rebuild their layers, and their reset values.

        Returns:
            The states of all envs (N, nx) and, per env in `indices`, `violation_to_go`.
        """
        start = t0 = perf_counter()
        self._store_state(self.read("state", None), self.read("t", None))
        self.read_seconds += perf_counter() - t0
        for i in indices:
            self._warned[i] = False
        self._build(list(indices))
        self._ready = all(layer is not None for layer in self.layers)
        togo = self._reset_togo(list(indices))
        self.safety_seconds += perf_counter() - start
        return self.X, togo

    def _reset_togo(self, indices: list[int]) -> list[float]:
        """`violation_to_go` of the envs `indices`: one batch per layer and t.

        `SafetyLayer.violation_to_go_rows` per group; per row for groups of fewer than `_SMALL`.
        """
        groups: dict[tuple[int, Any], list[int]] = {}
        for j, i in enumerate(indices):
            groups.setdefault((id(self.layers[i]), self._times[i]), []).append(j)
        togo = [0.0] * len(indices)
        for rows in groups.values():
            i0 = indices[rows[0]]
            layer, t = self.layers[i0], int(self._times[i0])
            if layer is None:
                continue
            if len(rows) < _SMALL:
                for j in rows:
                    togo[j] = layer.violation_to_go(t, self.X[indices[j]])
                continue
            values = layer.violation_to_go_rows(t, self.X[[indices[j] for j in rows]]).tolist()
            for j, value in zip(rows, values, strict=True):
                togo[j] = value
        return togo

    # -- one step ------------------------------------------------------------------------------

    def correct(self, actions: Any, active: NDArray[np.bool_] | None = None) -> VectorCorrection:
        """Correct the N actions (never modified) of the envs `active` (default: all).

        Raises:
            ResetNeededError: before the first reset.
            DimensionError: actions of the wrong shape or non-finite.
            SolverError: no QP backend could give an action in the bounds (`on_failure`
                "raise").
        """
        start = perf_counter()
        n, nu = self.num_envs, self.nu
        if not self._ready:
            raise ResetNeededError("vector safety wrapper: call reset() before step()")
        everyone = active is None or bool(np.all(active))
        if type(actions) is np.ndarray and actions.dtype.kind in "fiu" and actions.shape == (n, nu):
            A = actions.astype(_F64)  # always a copy; finiteness checked on the corrected rows
        else:
            A = check_array("actions", actions, (n, nu), finite=everyone, copy=True)
        self._read_state()
        act = self._all if everyone else np.asarray(active, dtype=bool)
        rows = self._rows if everyone else np.flatnonzero(act)
        groups: list[NDArray[np.intp]] = []
        if everyone and self._one_family and self._one_time:  # one group of all envs
            layer, t = self.layers[0], int(self._times[0])
            if layer is None:  # pragma: no cover - checked by _ready
                raise ResetNeededError("no layer")
            try:  # every row of A and X is checked there (finite, real)
                batch = self._correct_group(layer, t, rows, A)
            except DimensionError:
                _check_actions(A)  # a non-finite action: the error names `actions`
                _check_states(self.X)  # a non-finite state: the error names the sub-env
                raise
            executed, violation, togo = batch.actions, batch.violation, batch.violation_to_go
            status = self._status_array(batch.status)
            qp = self._unbounded.copy()
            if self.bounded:
                self._qp_status(batch, rows, qp)
            self._check_missed(batch, rows, layer, t)
        else:
            executed = A.copy()
            violation, togo = np.zeros(n), np.zeros(n)
            status = np.array(["reset"] * n, dtype=object)
            qp = np.array(["inside"] * n, dtype=object)  # the single wrapper's reset value
            if rows.size:  # groups of equal (plan matrices, t), sorted by both (no packed key)
                fams, times = self._fams[rows], self.T[rows]
                order = np.lexsort((times, fams))
                fams, times = fams[order], times[order]
                cuts = np.flatnonzero((np.diff(fams) != 0) | (np.diff(times) != 0)) + 1
                groups = np.split(rows[order], cuts)
        for group in groups:
            i0 = int(group[0])
            layer, t = self.layers[i0], int(self.T[i0])
            if layer is None:  # pragma: no cover - checked by _ready
                raise ResetNeededError("no layer")
            try:
                batch = self._correct_group(layer, t, group, A)
            except DimensionError:
                _check_actions(np.where(act[:, None], A, 0.0))  # the rows env i executes
                _check_states(self.X)
                raise
            executed[group] = batch.actions
            violation[group] = batch.violation
            togo[group] = batch.violation_to_go
            status[group] = batch.status
            self._qp_status(batch, group, qp)
            self._check_missed(batch, group, layer, t)
        policy = A if everyone else np.where(act[:, None], A, 0.0)
        self.steps += 1
        self.env_steps += int(rows.size)
        self.safety_seconds += perf_counter() - start
        return VectorCorrection(policy, executed, violation, togo, status, qp, act)

    def _status_array(self, status: tuple[str, ...]) -> NDArray[np.object_]:
        """`status` as a new (N,) object array (a copy of a cached one when all are equal)."""
        first = status[0]
        if status.count(first) == self.num_envs:
            same = self._same_status.get(first)
            if same is None:
                same = self._same_status[first] = np.array([first] * self.num_envs, dtype=object)
            return same.copy()
        out = np.empty(self.num_envs, dtype=object)
        out[:] = status
        return out

    def _qp_status(
        self, batch: BatchCorrection, group: NDArray[np.intp], qp: NDArray[np.object_]
    ) -> NDArray[np.object_]:
        """Write the single wrapper's `qp_status` of the rows `group` into `qp`."""
        if not self.bounded:
            qp[group] = "unbounded"
            return qp
        qp[group] = [QP_STATUS[s] for s in batch.status]
        for j, c in batch.corrections.items():
            if qp[group[j]] == "optimal" and c.fell_back and c.solver is not None:
                qp[group[j]] = f"fallback:{c.solver}"
        return qp

    def _check_missed(
        self, batch: BatchCorrection, group: NDArray[np.intp], layer: SafetyLayer, t: int
    ) -> None:
        """Warn for the rows of `group` whose constraints will be missed (once per episode)."""
        if self.warn_on_miss and ("infeasible" in batch.status or "failed" in batch.status):
            for j, s in enumerate(batch.status):
                i = int(group[j])
                if s in ("infeasible", "failed") and not self._warned[i]:
                    own = self.layers[i] or layer  # env i's own offsets
                    self._warn(i, own, t, float(batch.violation_to_go[j]), s)

    def _correct_group(
        self, layer: SafetyLayer, t: int, group: NDArray[np.intp], A: FloatArray
    ) -> BatchCorrection:
        """`layer.correct_rows` of one group (`layer.correct` per row below `_SMALL` rows).

        A group of fewer than `_SMALL` rows (an env with constraints of its own) runs
        `SafetyLayer.correct` row by row: about 3 µs a row against 10 µs for a batch. With
        `on_failure="unbounded"`, on a `SolverError` the group runs row by row and the rows
        that fail execute ADR's unbounded action (status "failed"), as the single wrapper.
        """
        whole = group.size == self.num_envs  # then group is 0..N-1, in order
        X = self.X if whole else self.X[group]
        A = A if whole else A[group]
        layers: list[SafetyLayer] | None = None
        codes = None if self._one_layer else self._codes[group]
        if codes is not None and not bool((codes == codes[0]).all()):  # other offsets
            layers = [own for i in group.tolist() if (own := self.layers[i]) is not None]
        if group.size >= _SMALL:
            try:
                return layer.correct_rows(t, X, A, layers)
            except SolverError:
                if self.on_failure == "raise":
                    raise
        actions = np.empty((group.size, self.nu))
        status: list[str] = []
        viol, togo = np.empty(group.size), np.empty(group.size)
        singles: dict[int, Correction] = {}
        for j in range(group.size):
            own = layer if layers is None else layers[j]
            try:
                c = own.correct(t, X[j], A[j])
            except SolverError:
                if self.on_failure == "raise":
                    raise
                v = own.plan.residual_to_go(t, X[j])
                c = Correction(own.plan.correct(t, X[j], A[j]), "failed", v, v, None, True)
            actions[j], viol[j], togo[j], singles[j] = c.action, c.violation, c.violation_to_go, c
            status.append(c.status)
        return BatchCorrection(actions, tuple(status), viol, togo, singles)

    def _warn(self, i: int, layer: SafetyLayer, t: int, togo: float, status: str) -> None:
        """Warn once per episode of env i that its constraints will be missed, and by how much."""
        self._warned[i] = True
        x = self.X[i]
        free = layer.plan.residual_to_go(t, x)
        if status == "failed":
            cause = "a QP failed on every backend (see Correction.attempts)"
        elif self.bounded and free <= layer.threshold(t, x):
            cause = "the action bounds force it (reachable without them)"
        else:
            cause = "it cannot be met even without action bounds"
        warnings.warn(
            f"vector safety wrapper: env {i}: the constraints will be missed from t={t}: "
            f"smallest reachable violation {togo:.3g} (without bounds {free:.3g}); {cause}. "
            "Warned once per episode and env",
            ConstraintMissWarning,
            stacklevel=4,
        )


# ------------------------------------------------------------------------------------------------
# gymnasium
# ------------------------------------------------------------------------------------------------


class LocalReader:
    """A `Reader` of in-process envs: their `unwrapped` objects' attributes, read directly.

    Args:
        bases: the sub-envs' `unwrapped` objects, in order.
    """

    partial = True
    """Reads of some envs only are possible (`indices`), also of a name other envs lack."""

    def __init__(self, bases: Sequence[Any]) -> None:
        self.bases = list(bases)

    def present(self, name: str) -> list[bool]:
        """Per env, whether its `unwrapped` object has attribute `name`."""
        return [hasattr(b, name) for b in self.bases]

    def __call__(self, name: str, indices: Sequence[int] | None) -> list[Any]:
        """Attribute `name` of the envs `indices` (None: all)."""
        envs = self.bases if indices is None else [self.bases[i] for i in indices]
        return [getattr(b, name) for b in envs]

    def rows(self, *names: str) -> list[Any]:
        """Per env, the tuple of attributes `names`, in one pass over the envs."""
        return list(map(attrgetter(*names), self.bases))


def local_reader(bases: Sequence[Any]) -> LocalReader:
    """A `LocalReader` of the in-process envs `bases` (their `unwrapped` objects)."""
    return LocalReader(bases)


def check_sub_env(
    env: gym.Env[Any, Any],
    index: int = 0,
    wrapper: str = "ADRVectorSafetyWrapper",
    arg: str = "env",
) -> None:
    """Raise if sub-env `index` cannot sit below the vector safety wrapper `wrapper`.

    `arg` is the vector env's argument name in the messages ("venv" for SB3's wrapper).

    Raises:
        WrapperOrderError: an action wrapper in its chain (it would re-break the constraints).
        ConfigError: an `ADRSafetyWrapper` in its chain (every action would be corrected twice).
    """
    check_no_action_wrapper_below(env, wrapper, f"{arg}: sub-env {index}")
    if safety_wrapper_in_chain(env):
        raise ConfigError(
            f"{arg}: sub-env {index}: expected no ADRSafetyWrapper in its chain (the vector "
            "wrapper corrects every action itself); wrap the vector env or its sub-envs, not "
            "both"
        )


def shadowing_wrapper(env: gym.Env[Any, Any]) -> tuple[str, str] | None:
    """The first wrapper of `env`'s chain that defines an attribute of `READ_NAMES`, and it.

    `get_attr` (the only way to read envs in other processes) returns the first attribute of
    that name in the chain, so such a wrapper would hide the base env's value.
    """
    current: Any = env
    while isinstance(current, gym.Wrapper):
        for name in READ_NAMES:
            if hasattr(current, name):
                return type(current).__name__, name
        current = current.env
    return None


def check_remote_sub_env(env: gym.Env[Any, Any], index: int) -> None:
    """`check_sub_env`, and no wrapper that hides a read attribute (see `shadowing_wrapper`).

    For sub-envs read through `get_attr`, checked on a copy made in this process.

    Raises:
        WrapperOrderError, ConfigError: as `check_sub_env`.
        ModelError: a wrapper defines `state`, `t`, `dynamics`, `constraints` or
            `constraints_version`.
    """
    check_sub_env(env, index)
    found = shadowing_wrapper(env)
    if found is not None:
        raise ModelError(shadow_message(index, f"its wrapper {found[0]} defines `{found[1]}`"))


def shadow_message(index: int, what: str) -> str:
    """The error for a sub-env read through `get_attr` whose chain hides a read attribute."""
    return (
        f"env: sub-env {index} is read through get_attr, and {what}, which hides the base "
        "env's own (the safety layer needs the base env's `state`, `t`, `dynamics`, "
        "`constraints`, `constraints_version`); rename the wrapper's attribute, or use an "
        "in-process vector env (SyncVectorEnv, DummyVecEnv), which is read on `unwrapped`"
    )


class RemoteReader:
    """A `Reader` of sub-envs in other processes through their vector env's `get_attr`.

    Each name is first looked for per env (a failed `get_attr` would end the workers).

    Args:
        has: per env, whether the chain has attribute `name` (`has_wrapper_attr`).
        get: attribute `name` of the envs `indices` (None: all).
        partial: whether `get` can read some envs of a name that others lack.
    """

    def __init__(
        self,
        has: Callable[[str], Sequence[Any]],
        get: Callable[[str, Sequence[int] | None], list[Any]],
        *,
        partial: bool,
    ) -> None:
        self._has, self._get, self.partial = has, get, partial
        self._present: dict[str, list[bool]] = {}

    def present(self, name: str) -> list[bool]:
        """Per env, whether its chain has attribute `name`."""
        if name not in self._present:
            self._present[name] = [bool(v) for v in self._has(name)]
        return self._present[name]

    def __call__(self, name: str, indices: Sequence[int] | None) -> list[Any]:
        """Attribute `name` of the envs `indices` (None: all)."""
        have = self.present(name)
        wanted = range(len(have)) if indices is None or not self.partial else indices
        if not all(have[i] for i in wanted):
            raise AttributeError(f"a sub-env has no attribute {name!r}")
        return self._get(name, indices)


def gym_remote_reader(venv: gym.vector.VectorEnv[Any, Any, Any]) -> RemoteReader:
    """A `RemoteReader` of a gymnasium vector env (`get_attr` reads every env)."""

    def get(name: str, indices: Sequence[int] | None) -> list[Any]:
        values = list(venv.get_attr(name))  # type: ignore[attr-defined]
        return values if indices is None else [values[i] for i in indices]

    return RemoteReader(
        lambda name: venv.call("has_wrapper_attr", name),  # type: ignore[attr-defined]
        get,
        partial=False,
    )


def _gym_sub_env_makers(venv: gym.vector.VectorEnv[Any, Any, Any]) -> list[Any] | None:
    """The env constructors of an `AsyncVectorEnv` (`env_fns`), None for other vector envs."""
    fns = getattr(venv, "env_fns", None)
    if isinstance(venv, gym.vector.AsyncVectorEnv) and isinstance(fns, Sequence):
        return list(fns)
    return None


def check_gym_remote_sub_envs(venv: gym.vector.VectorEnv[Any, Any, Any]) -> None:
    """Check the sub-envs of an `AsyncVectorEnv` on copies made here, one per constructor.

    Each distinct `env_fns` entry is called once in this process (as `AsyncVectorEnv` does
    with its first one), its chain checked (`check_remote_sub_env`), and the copy closed.
    """
    fns = _gym_sub_env_makers(venv)
    if fns is None:
        return
    seen: set[int] = set()
    for i, fn in enumerate(fns):
        if id(fn) in seen:
            continue
        seen.add(id(fn))
        env = fn()
        try:
            check_remote_sub_env(env, i)
        finally:
            env.close()


_INFO_KEYS = (
    "policy_action",
    "corrected_action",
    "constraint_violation",
    "violation_to_go",
    "safety_status",
    "adr_residual",
    "qp_status",
)

_MASK_KEYS = {key: f"_{key}" for key in _INFO_KEYS}


def _autoreset_mode(env: gym.vector.VectorEnv[Any, Any, Any]) -> str:
    """The vector env's autoreset mode as "NextStep", "SameStep" or "Disabled".

    `metadata["autoreset_mode"]` is gymnasium's `AutoresetMode` or its value as a string; a
    vector env without the key autoresets on the next step (gymnasium's default).

    Raises:
        ConfigError: any other value, named.
    """
    raw = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
    try:
        return str(gym.vector.AutoresetMode(raw).value)
    except (ValueError, TypeError):
        modes = ", ".join(repr(m.value) for m in gym.vector.AutoresetMode)
        raise ConfigError(
            f"env.metadata['autoreset_mode']: expected a gymnasium AutoresetMode or one of "
            f"{modes}, got {raw!r}"
        ) from None


class ADRVectorSafetyWrapper(gym.vector.VectorWrapper):
    """`ADRSafetyWrapper` for a gymnasium vector env: one batched correction per step.

    Every sub-env must provide, on its `unwrapped` env, what the single wrapper reads
    (`dynamics`, `constraints`, `state`, `t`, optional `constraints_version`); the actions
    each env executes, its statuses and violations are the single wrapper's (see
    `adrctl.rl.vector` for the batching, the reading of the model data and autoreset).

    `info` holds the single wrapper's keys as vector-env arrays, each with its `_key` mask
    (all True): `policy_action` and `corrected_action` (N, nu) float64, `constraint_violation`
    (the env's own value where it reports one), `violation_to_go`, `adr_residual` (N,) float64,
    `safety_status` and `qp_status` (N,) object arrays of strings. The value arrays are new at
    every step (a replay buffer may keep them); the `_key` masks of `step` are rows of one
    read-only all-True array shared by every step (nothing can be written to them).

    Args:
        env: a gymnasium `VectorEnv` (`SyncVectorEnv`, `AsyncVectorEnv`, ...) in the
            `NEXT_STEP` (default), `SAME_STEP` or `DISABLED` autoreset mode, without an
            action wrapper below this one.
        lookahead, spread, solver, on_failure, bounded, rtol, tol, fallback, solver_options,
            warn_on_miss: as `ADRSafetyWrapper`.

    Attributes:
        safety: the `VectorSafety` engine (its `layers`, `safety_seconds`, ...).

    Sub-envs of an `AsyncVectorEnv` are checked on copies made in this process, one per
    distinct `env_fns` entry (as `AsyncVectorEnv` makes one itself); other vector env types
    that are not a `SyncVectorEnv` are read through `get_attr` without that check.

    Raises:
        WrapperOrderError: an action wrapper below this one (vector, or inside a sub-env of
            a `SyncVectorEnv` or an `AsyncVectorEnv`).
        ModelError: the sub-envs provide no model data, their action space is not a Box, or
            (sub-envs in other processes, read through `get_attr`) a wrapper in a sub-env
            defines `state`, `t`, `dynamics`, `constraints` or `constraints_version`, which
            would hide the base env's; some sub-envs with `constraints_version` and some
            without, in other processes.
        ConfigError: a bad option value, or an `ADRSafetyWrapper` inside a sub-env.
        SolverError: an unknown backend name.
        DimensionError: at a step, a non-finite action or state, or a sub-env time `t` that
            is not an integer (naming the sub-env).
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv[Any, Any, Any],
        *,
        lookahead: bool = True,
        spread: float | None = None,
        solver: str = "daqp",
        on_failure: Literal["raise", "unbounded"] = "raise",
        bounded: bool | None = None,
        rtol: float | None = None,
        tol: float = 1e-9,
        fallback: Sequence[str] | None = None,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        warn_on_miss: bool = True,
    ) -> None:
        if not isinstance(env, gym.vector.VectorEnv):
            raise ModelError(f"env: expected a gymnasium VectorEnv, got {type(env).__name__}")
        super().__init__(env)
        current: Any = env
        while isinstance(current, gym.vector.VectorWrapper):
            if isinstance(current, gym.vector.VectorActionWrapper):
                raise WrapperOrderError(
                    f"env: expected no action wrapper between ADRVectorSafetyWrapper and the "
                    f"vector env, found {type(current).__name__}; it would change the corrected "
                    "actions. Apply it above ADRVectorSafetyWrapper instead"
                )
            current = current.env
        mode = _autoreset_mode(env)
        self._next_step = mode == "NextStep"
        self._same_step = mode == "SameStep"
        base = env.unwrapped
        if isinstance(base, gym.vector.SyncVectorEnv):
            for i, sub in enumerate(base.envs):
                check_sub_env(sub, i)
            read: Reader = local_reader([sub.unwrapped for sub in base.envs])
        else:
            check_gym_remote_sub_envs(base)
            read = gym_remote_reader(base)  # vector wrappers below have no get_attr/call
        self.safety = VectorSafety(
            env.num_envs, env.single_action_space, read, lookahead=lookahead, spread=spread,
            solver=solver, on_failure=on_failure, bounded=bounded, rtol=rtol, tol=tol,
            fallback=fallback, solver_options=solver_options, warn_on_miss=warn_on_miss,
        )  # fmt: skip
        self._autoreset = np.zeros(env.num_envs, dtype=bool)
        self._any_autoreset = False
        self._masks = np.ones((len(_INFO_KEYS), env.num_envs), dtype=bool)  # one row per key
        self._masks.flags.writeable = False

    @property
    def safety_seconds(self) -> float:
        """Cumulative wall time inside the wrapper's own work (reads, builds, corrections) [s]."""
        return self.safety.safety_seconds

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the envs (all, or `options["reset_mask"]`), build their layers, add reset info."""
        mask = None if options is None else options.get("reset_mask")
        obs, info = self.env.reset(seed=seed, options=options)  # type: ignore[arg-type]
        n = self.num_envs
        rows = np.arange(n) if mask is None else np.flatnonzero(np.asarray(mask, dtype=bool))
        self._autoreset[rows] = False
        self._any_autoreset = bool(self._autoreset.any())
        _, togo = self.safety.after_reset(rows.tolist())
        info = dict(info)
        fill = np.zeros(n, dtype=bool)
        fill[rows] = True
        zeros = np.zeros((n, self.safety.nu))
        values: dict[str, Any] = {
            "policy_action": zeros,
            "corrected_action": zeros.copy(),
            "violation_to_go": np.zeros(n),
            "safety_status": np.full(n, None, dtype=object),
            "adr_residual": np.zeros(n),
            "qp_status": np.full(n, None, dtype=object),
        }
        values["violation_to_go"][rows] = togo
        values["safety_status"][rows] = "reset"
        values["qp_status"][rows] = "inside"
        for key, value in values.items():
            info[key], info[f"_{key}"] = value, fill.copy()
        own_mask = np.asarray(info.get("_constraint_violation", np.zeros(n, bool)), dtype=bool)
        info["constraint_violation"] = _own_or(info, "constraint_violation", np.zeros(n), fill)
        info["_constraint_violation"] = fill | own_mask
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Correct `actions` (never modified) and step the vector env with the float64 result."""
        resetting = self._autoreset if self._next_step and self._any_autoreset else None
        c = self.safety.correct(actions, None if resetting is None else ~resetting)
        obs, reward, terminated, truncated, info = self.env.step(c.corrected_action)
        togo = c.violation_to_go
        if resetting is not None:  # they reset instead of stepping: the single wrapper's reset
            rows = np.flatnonzero(resetting)
            _, reset_togo = self.safety.after_reset(rows.tolist())
            togo = togo.copy()
            togo[rows] = reset_togo
        start = perf_counter()
        info = dict(info)
        masks = self._masks  # read-only, all True: the same rows every step
        values = {
            "policy_action": c.policy_action,
            "corrected_action": (
                c.corrected_action
                if resetting is None
                else np.where(c.active[:, None], c.corrected_action, 0.0)
            ),
            "constraint_violation": _own_or(info, "constraint_violation", c.violation, c.active),
            "violation_to_go": togo,
            "safety_status": c.status,
            "adr_residual": c.violation,  # a new array per step (constraint_violation is too)
            "qp_status": c.qp_status,
        }
        if self._same_step:
            ended = np.logical_or(terminated, truncated)
            if ended.any():
                values = self._same_step_reset(info, values, c, ended)
        for j, (key, value) in enumerate(values.items()):
            info[key], info[_MASK_KEYS[key]] = value, masks[j]
        self._autoreset = np.logical_or(terminated, truncated)
        self._any_autoreset = bool(self._autoreset.any())
        self.safety.safety_seconds += perf_counter() - start
        return obs, reward, terminated, truncated, info

    def _same_step_reset(
        self,
        info: dict[str, Any],
        values: dict[str, Any],
        c: VectorCorrection,
        ended: NDArray[np.bool_],
    ) -> dict[str, Any]:
        """SAME_STEP: the ended envs were reset inside `step`; plan them, move their step values.

        As `ADRSafetyWrapper`s inside the sub-envs give: the final step's keys go to
        `info["final_info"]` (masked to the ended envs), the top level holds the reset info of
        the ended envs (status "reset", zero actions, `violation_to_go` of the new state).
        """
        rows = np.flatnonzero(ended)
        _, reset_togo = self.safety.after_reset(rows.tolist())
        start = perf_counter()
        final = dict(info.get("final_info") or {})
        for key, value in values.items():
            final[key], final[_MASK_KEYS[key]] = value, ended.copy()
        final["constraint_violation"] = _own_or(
            dict(info.get("final_info") or {}), "constraint_violation", c.violation, ended
        )
        info["final_info"] = final
        running = ~ended
        togo = np.array(values["violation_to_go"], dtype=_F64)
        togo[rows] = reset_togo
        top = {
            "policy_action": np.where(running[:, None], c.policy_action, 0.0),
            "corrected_action": np.where(running[:, None], c.corrected_action, 0.0),
            "constraint_violation": _own_or(info, "constraint_violation", c.violation, running),
            "violation_to_go": togo,
            "safety_status": np.where(running, c.status, "reset").astype(object),
            "adr_residual": np.where(running, c.violation, 0.0),
            "qp_status": np.where(running, c.qp_status, "inside").astype(object),
        }
        self.safety.safety_seconds += perf_counter() - start
        return top


def _own_or(
    info: dict[str, Any], key: str, ours: FloatArray, active: NDArray[np.bool_]
) -> FloatArray:
    """The env's own `info[key]` where it reports one, else `ours` (0 where not `active`)."""
    own, mask = info.get(key), info.get(f"_{key}")
    if own is not None and mask is not None and bool(np.asarray(mask).all()):
        if type(own) is np.ndarray and own.dtype is _F64:
            return own
        return np.asarray(own, dtype=_F64)
    out = np.where(active, ours, 0.0)
    if own is not None and mask is not None:
        out = np.where(np.asarray(mask, dtype=bool), np.asarray(own, dtype=_F64), out)
    return out


__all__ = [
    "READ_NAMES",
    "ADRVectorSafetyWrapper",
    "LocalReader",
    "Reader",
    "RemoteReader",
    "VectorCorrection",
    "VectorSafety",
    "check_gym_remote_sub_envs",
    "check_remote_sub_env",
    "check_sub_env",
    "gym_remote_reader",
    "local_reader",
    "shadow_message",
    "shadowing_wrapper",
]
