"""The exception tree and the one shape/finiteness helper behind every public entry.

Error paths of the models, schedules and linear data are tested next to their behaviour in
tests/models/; this file checks the tree itself and the messages of `check_array`/`check_time`.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import adrctl
from adrctl._validation import check_array, check_array_fast, check_time, finite, norm
from adrctl.errors import AdrctlError, DimensionError, InfeasibleError, ModelError, SolverError

ERRORS = [DimensionError, ModelError, InfeasibleError, SolverError]


@pytest.mark.parametrize("error", ERRORS)
def test_every_error_is_an_adrctl_error_and_a_value_error(error: type[Exception]) -> None:
    assert issubclass(error, AdrctlError) and issubclass(error, ValueError)
    with pytest.raises(ValueError, match="boom"):
        raise error("boom")
    with pytest.raises(AdrctlError, match="boom"):
        raise error("boom")


def test_adrctl_error_is_an_exception_but_not_a_value_error() -> None:
    assert issubclass(AdrctlError, Exception) and not issubclass(AdrctlError, ValueError)


def test_errors_are_exported_by_the_package() -> None:
    for error in [AdrctlError, *ERRORS]:
        assert getattr(adrctl, error.__name__) is error


def test_infeasible_error_carries_the_residual_and_survives_pickling() -> None:
    err = InfeasibleError("constraints: cannot be met", residual=0.25)
    assert err.residual == 0.25 and str(err) == "constraints: cannot be met"
    assert np.isnan(InfeasibleError("no residual").residual)
    back = pickle.loads(pickle.dumps(err))
    assert isinstance(back, InfeasibleError) and back.residual == 0.25 and str(back) == str(err)


# --- check_array -----------------------------------------------------------------------------


def test_check_array_returns_float64_and_copies_on_request() -> None:
    ints = [[1, 2], [3, 4]]
    out = check_array("Q", ints, (2, 2))
    assert out.dtype == np.float64 and out.shape == (2, 2)
    mine = np.ones(3)
    assert check_array("x", mine) is mine  # no copy unless asked
    copied = check_array("x", mine, copy=True)
    assert copied is not mine and not np.shares_memory(copied, mine)
    np.testing.assert_array_equal(check_array("x", np.float32([1.5, 2.5])), [1.5, 2.5])


def test_check_array_accepts_wildcard_sizes_and_no_shape() -> None:
    assert check_array("Gs", np.zeros((0, 4)), (None, 4)).shape == (0, 4)
    assert check_array("v", 3.0).shape == ()
    assert check_array("v", np.ones((2, 3, 4))).shape == (2, 3, 4)


@pytest.mark.parametrize(
    ("value", "shape", "match"),
    [
        (np.ones((5, 4)), (4, 5), r"^Fa: expected shape \(4, 5\), got \(5, 4\)"),
        (np.ones(3), (4,), r"^Fa: expected shape \(4,\), got \(3,\)"),
        (np.ones((4, 1)), (4,), r"^Fa: expected shape \(4,\), got \(4, 1\)"),
        (np.ones((4, 2)), (None, 3), r"^Fa: expected shape \(any, 3\), got \(4, 2\)"),
        (1.0, (2,), r"^Fa: expected shape \(2,\), got \(\)"),
        ([1.0, np.nan], None, r"^Fa: expected finite values, found nan at index \(1,\)"),
        ([[0.0, 0.0], [np.inf, 0.0]], None, r"^Fa: expected finite values, found inf at index"),
        ([[1.0], [2.0, 3.0]], None, r"^Fa: expected a real array, got list"),
        ("1.0", None, r"^Fa: expected a real array, got str"),
        (None, (2,), r"^Fa: expected a real array, got None"),
        (np.array([1 + 2j]), None, r"^Fa: expected a real array, got dtype complex128"),
        ({"a": 1}, None, r"^Fa: expected a real array, got dict"),
    ],
)
def test_check_array_messages_name_the_argument_expected_and_found(
    value: object, shape: tuple[int | None, ...] | None, match: str
) -> None:
    with pytest.raises(DimensionError, match=match):
        check_array("Fa", value, shape)


def test_check_array_chains_the_numpy_error() -> None:
    with pytest.raises(DimensionError) as info:
        check_array("Q", [[1.0], [2.0, 3.0]])
    assert isinstance(info.value.__cause__, ValueError)


def test_check_array_can_allow_infinite_values() -> None:
    out = check_array("upper", [np.inf, 1.0], (2,), finite=False)
    assert np.isinf(out[0])


def test_check_array_leaves_the_caller_array_unchanged() -> None:
    x = np.array([1, 2, 3])
    out = check_array("x", x, (3,))
    out[0] = 99.0
    np.testing.assert_array_equal(x, [1, 2, 3])  # int input: converted, hence a new array


# --- check_time ------------------------------------------------------------------------------


def test_check_array_fast_returns_finite_float64_arrays_as_they_are() -> None:
    x = np.array([1.0, -2.0, 3.0])
    assert check_array_fast("x", x, (3,)) is x
    X = np.ones((2, 3))
    assert check_array_fast("X", X, (2, 3)) is X


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.array([1.0, np.nan, 3.0]), "x: expected finite values"),
        (np.array([1.0, np.inf, 3.0]), "x: expected finite values"),
        (np.zeros(4), r"x: expected shape \(3,\), got \(4,\)"),
        (np.zeros(3, dtype=complex), "x: expected a real array, got dtype complex128"),
        ("abc", "x: expected a real array, got str"),
    ],
)
def test_check_array_fast_misses_go_through_the_precise_messages(value, match) -> None:
    with pytest.raises(DimensionError, match=match):
        check_array_fast("x", value, (3,))


@pytest.mark.filterwarnings("error")  # no numpy RuntimeWarning for huge finite entries
@pytest.mark.parametrize("size", [1, 5, 16])
def test_short_arrays_up_to_the_float64_maximum_pass_without_a_warning(size) -> None:
    huge = np.full(size, np.finfo(np.float64).max)
    huge[::2] *= -1.0
    assert check_array_fast("x", huge, (size,)) is huge
    assert check_array_fast("x", np.full(size, 1e200), (size,)) is not None
    np.testing.assert_allclose(norm(np.full(size, 1e200)), np.sqrt(size) * 1e200, rtol=1e-15)


@pytest.mark.parametrize("size", [0, 1, 5, 16, 17, 1000])
def test_finite_and_norm_agree_with_numpy_on_ordinary_arrays(size) -> None:
    v = np.random.default_rng(size).standard_normal(size)
    assert finite(v)
    assert norm(v) == pytest.approx(float(np.linalg.norm(v)), rel=1e-14, abs=0.0)
    for bad in (np.nan, np.inf, -np.inf):
        if size:
            w = v.copy()
            w[size // 2] = bad
            assert not finite(w)
    # long arrays too: no overflow of the squares in the norm (BLAS nrm2 is scaled)
    assert norm(np.full(size, 1e200)) == pytest.approx(np.sqrt(size) * 1e200, rel=1e-14)


def test_check_array_fast_converts_what_is_not_a_float64_array() -> None:
    for value in ([1, 2, 3], np.array([1, 2, 3], dtype=np.float32), np.arange(1, 4)):
        out = check_array_fast("x", value, (3,))
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, [1.0, 2.0, 3.0])
    # Squares that overflow are finite entries: the precise check accepts them.
    big = np.array([1e200, -1e200, 0.0])
    np.testing.assert_array_equal(check_array_fast("x", big, (3,)), big)


def test_check_time_accepts_python_and_numpy_integers_in_range() -> None:
    assert check_time("t", 0, 0, 5) == 0
    assert check_time("t", np.int64(5), 0, 5) == 5
    assert type(check_time("t", np.int32(3), 0, 5)) is int


@pytest.mark.parametrize(
    ("t", "match"),
    [
        (6, r"^t: expected a time step in 0..5, got 6"),
        (-1, r"^t: expected a time step in 0..5, got -1"),
        (1.0, r"^t: expected an integer time step, got 1.0"),
        (True, r"^t: expected an integer time step, got True"),
        ("2", r"^t: expected an integer time step, got '2'"),
    ],
)
def test_check_time_messages(t: object, match: str) -> None:
    with pytest.raises(DimensionError, match=match):
        check_time("t", t, 0, 5)


def test_bad_rl_configuration_raises_config_error_naming_the_field():
    from adrctl.errors import ConfigError
    from adrctl.rl.ddpg import DDPGConfig
    from adrctl.rl.experiment import parse_seeds

    assert issubclass(ConfigError, AdrctlError) and issubclass(ConfigError, ValueError)
    with pytest.raises(ConfigError, match=r"DDPGConfig\.gamma: expected a value in \[0, 1\]"):
        DDPGConfig(gamma=2.0)
    with pytest.raises(ConfigError, match="seeds: expected"):
        parse_seeds("zero-four")


def test_ddpg_config_takes_integers_beyond_floats_range_without_overflow():
    """The finiteness check of the positive options must not convert ints: 10**400 raised
    Python's OverflowError (a traceback) instead of reaching the buffer's own check."""
    from adrctl.rl.ddpg import DDPGConfig

    assert DDPGConfig(buffer_size=10**400).buffer_size == 10**400


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("batch_size", 2.5, "batch_size: expected an integer"),
        ("buffer_size", 0, "buffer_size: expected a finite positive value"),
        ("gamma", "0.9", "gamma: expected a number"),
        ("hidden_sizes", 64, "hidden_sizes: expected a tuple"),
        ("hidden_sizes", (64.5,), "hidden_sizes: expected one or more positive integer widths"),
        ("hidden_sizes", (99_999_999,), "hidden_sizes: expected widths of at most 65,536"),
        ("hidden_sizes", (20_000, 20_000), "at most 67,108,864 weights between hidden layers"),
        ("actor_lr", float("inf"), r"actor_lr: expected a finite positive value, got inf"),
        ("critic_lr", float("nan"), r"critic_lr: expected a finite positive value, got nan"),
        ("action_scale", float("inf"), "action_scale: expected a finite positive value"),
        ("exploration_noise", float("inf"), r"exploration_noise: expected a finite value >= 0"),
        ("grad_clip", float("inf"), "grad_clip: expected a finite positive value or None"),
    ],
)
def test_ddpg_config_rejects_wrong_types_and_sizes(field, value, message):
    from adrctl.errors import ConfigError
    from adrctl.rl.ddpg import DDPGConfig

    with pytest.raises(ConfigError, match=message):
        DDPGConfig(**{field: value})
