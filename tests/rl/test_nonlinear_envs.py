"""Nonlinear envs (quadrotor, cart-pole) and ADRSafetyWrapper picking the nonlinear layer."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import adrctl.rl
from adrctl.errors import ConfigError, DimensionError
from adrctl.models import cartpole, cartpole_upright, hover_thrust
from adrctl.rl import ADRSafetyWrapper
from adrctl.rl.envs.nonlinear import CartPoleUprightEnv, NonlinearTaskEnv
from adrctl.rl.envs.particle_world import ResetNeededError
from adrctl.solvers.nonlinear import NonlinearSafetyLayer

IDS = list(adrctl.rl.NONLINEAR_ENV_IDS)
EXPECTED_WARNINGS = ("infinity", "symmetric and normalized")


@pytest.mark.parametrize("env_id", IDS)
def test_env_passes_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    unexpected = [
        str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)
    ]
    assert unexpected == []
    assert env.spec.max_episode_steps == env.unwrapped.horizon


@pytest.mark.parametrize("env_id", IDS)
def test_env_steps_the_symbolic_model_and_exposes_its_task(env_id):
    env = gym.make(env_id).unwrapped
    obs, _ = env.reset(seed=1)
    x0 = env.state.copy()
    a = env.action_space.sample().astype(np.float64)
    obs, _, _, _, _ = env.step(a)
    np.testing.assert_array_equal(env.state, env.model.step(x0, a))
    np.testing.assert_allclose(obs[:-1], env.state.astype(np.float32))
    assert env.t == 1 and obs[-1] == pytest.approx(1 / env.horizon)
    assert env.schedule.model is env.model


def test_quadrotor_violation_is_reported_on_the_constrained_steps():
    env = gym.make("adrctl/PlanarQuadrotor-v0").unwrapped
    env.reset(options={"state": np.zeros(6)})
    h = hover_thrust()
    infos = [env.step(np.array([h, h]))[4] for _ in range(20)]
    constrained = [i for i, info in enumerate(infos) if info["constrained"]]
    assert constrained == [4, 5, 6, 7, 8, 9, 19]  # steps reaching x_5..x_10 and x_20
    assert infos[19]["constraint_violation"] == pytest.approx(1.0)  # hovering at 0, not 1 m
    assert max(info["constraint_violation"] for info in infos[:19]) == pytest.approx(0.0)


def test_env_needs_a_reset_and_refuses_bad_actions():
    env = gym.make("adrctl/PlanarQuadrotor-v0").unwrapped
    with pytest.raises(ResetNeededError):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(DimensionError, match=r"action: expected shape \(2,\)"):
        env.step(np.zeros(3))


@pytest.mark.parametrize(
    ("env_id", "tol"), [("adrctl/PlanarQuadrotor-v0", 1e-9), ("adrctl/CartPoleUpright-v0", 1e-9)]
)
def test_wrapper_picks_the_nonlinear_layer_and_meets_the_constraints(env_id, tol):
    env = ADRSafetyWrapper(gym.make(env_id))
    assert isinstance(env.nonlinear, NonlinearSafetyLayer)
    assert env.nonlinear.action_set is not None  # the action space's bounds
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    for episode in range(2):
        env.reset(seed=episode)
        mid, half = (low + high) / 2, (high - low) / 2
        worst, done = 0.0, False
        while not done:
            a = (mid + 0.3 * half * rng.uniform(-1, 1, low.shape)).astype(np.float32)
            _, _, term, trunc, info = env.step(a)
            done = term or trunc
            worst = max(worst, info["constraint_violation"])
            assert np.all(info["corrected_action"] >= low - 1e-9)
            assert np.all(info["corrected_action"] <= high + 1e-9)
            assert info["safety_status"] == "exact"
        assert worst <= tol


def test_without_the_wrapper_random_thrusts_miss_the_altitude():
    env = gym.make("adrctl/PlanarQuadrotor-v0")
    env.reset(seed=0)
    h, rng = hover_thrust(), np.random.default_rng(0)
    for _ in range(20):
        _, _, _, _, info = env.step(h * rng.uniform(0.7, 1.3, 2))
    assert info["constraint_violation"] > 1e-2


@pytest.mark.parametrize("env_id", IDS)
def test_env_pickles_midway_and_continues_identically(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    a = env.action_space.sample()
    np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])
    assert clone.t == env.t == 2


def test_from_model_is_the_nonlinear_layer_and_the_wrapper_spreads_by_default():
    from adrctl.models import planar_quadrotor, quadrotor_altitude
    from adrctl.solvers import SafetyLayer
    from adrctl.solvers.nonlinear import DEFAULT_SPREAD

    m = planar_quadrotor()
    layer = SafetyLayer.from_model(m, quadrotor_altitude(m), spread=0.5, lookahead=True)
    assert isinstance(layer, NonlinearSafetyLayer) and layer.spread == 0.5
    wrapped = ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"))
    assert wrapped.nonlinear.spread == DEFAULT_SPREAD > 0
    assert ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"), spread=0.0).nonlinear.spread == 0


class _ShortCartPole(CartPoleUprightEnv):
    """The cart-pole task over 6 steps (its functions compile in seconds)."""

    def __init__(self) -> None:
        model = cartpole()
        NonlinearTaskEnv.__init__(self, model, cartpole_upright(model, horizon=6), -10.0, 10.0)


def test_wrapper_passes_nonlinear_options_to_the_layer_it_builds(tmp_path, monkeypatch):
    monkeypatch.setenv("ADRCTL_CACHE", str(tmp_path))
    env = ADRSafetyWrapper(
        _ShortCartPole(), bounded=False, nonlinear_options={"compile": True, "iterations": 30}
    )
    layer = env.nonlinear
    assert isinstance(layer, NonlinearSafetyLayer) and layer.compiled
    assert layer.iterations == 30
    assert len(list((tmp_path / "casadi").glob("*.so"))) == 1
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(6):
        _, _, _, _, info = env.step(rng.uniform(-1.0, 1.0, 1).astype(np.float32))
        assert info["safety_status"] in ("exact", "pass")
    assert np.abs(env.unwrapped.state[:2]).max() <= 1e-9  # upright, cart at 0, on the model


def test_bad_nonlinear_options_raise_config_errors():
    with pytest.raises(ConfigError, match="nonlinear_options: expected keys among"):
        ADRSafetyWrapper(_ShortCartPole(), nonlinear_options={"spred": 1.0})
    with pytest.raises(ConfigError, match="nonlinear_options: expected a mapping"):
        ADRSafetyWrapper(_ShortCartPole(), nonlinear_options=[("compile", True)])  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="compile: expected True or False"):
        ADRSafetyWrapper(_ShortCartPole(), nonlinear_options={"compile": "yes"})
    with pytest.raises(ConfigError, match="the environment's model is linear"):
        ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"), nonlinear_options={"compile": True})


def test_a_wrapper_with_the_nonlinear_layer_refuses_copies_with_a_typed_error():
    import copy
    import pickle

    from adrctl.errors import ModelError
    from adrctl.rl import ADRSafetyWrapper

    wrapper = ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"))
    wrapper.reset(seed=0)
    for copier in (copy.deepcopy, pickle.dumps):
        with pytest.raises(ModelError, match="nonlinear layer cannot be pickled or copied"):
            copier(wrapper)
    again = ADRSafetyWrapper(copy.deepcopy(wrapper.env))  # the advice of the message
    again.reset(seed=0)
    assert again.step(np.full(2, 2.0))[4]["safety_status"] in ("exact", "inside", "lookahead")


class _Altitude(NonlinearTaskEnv):
    """A user's task with constructor arguments (one required)."""

    def __init__(self, altitude, level=(5,)):
        from adrctl.models import planar_quadrotor, quadrotor_altitude

        m = planar_quadrotor()
        task = quadrotor_altitude(m, altitude, level=level)
        super().__init__(m, task, 0.0, 4 * hover_thrust())

    def _start(self):
        return np.zeros(6)

    def _reward(self, x, a, t_next):
        return 0.0


@pytest.mark.parametrize("copier", ["deepcopy", "pickle"])
def test_a_copy_of_a_user_task_env_rebuilds_its_own_task_and_keeps_the_episode(copier):
    # the copy re-ran __init__ without arguments: the default task (altitude 1 m) silently,
    # or a TypeError for a required argument
    import copy

    env = _Altitude(2.0, level=(3, 4))
    env.reset(seed=0)
    env.step(np.full(2, hover_thrust()))
    twin = copy.deepcopy(env) if copier == "deepcopy" else pickle.loads(pickle.dumps(env))
    at_two = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    assert twin.violation(20, at_two) == env.violation(20, at_two) == 0.0
    assert twin.schedule.rows(3) == 1 and twin.schedule.rows(5) == 0
    assert twin.t == env.t == 1
    np.testing.assert_array_equal(twin.state, env.state)
    a = np.array([3.0, 2.0])
    np.testing.assert_array_equal(twin.step(a)[0], env.step(a)[0])


def test_a_base_task_env_built_from_casadi_objects_refuses_copies_with_a_typed_error():
    import copy

    from adrctl.errors import ModelError
    from adrctl.models import planar_quadrotor, quadrotor_altitude

    m = planar_quadrotor()
    env = NonlinearTaskEnv(m, quadrotor_altitude(m), 0.0, 10.0)
    for copier in (copy.deepcopy, pickle.dumps):
        with pytest.raises(ModelError, match=r"^NonlinearTaskEnv: cannot be pickled or copied"):
            copier(env)


def test_reset_options_that_are_not_a_mapping_are_named():
    from adrctl.errors import ModelError

    env = gym.make("adrctl/PlanarQuadrotor-v0").unwrapped
    with pytest.raises(ModelError, match=r"^options: expected a mapping .* got list$"):
        env.reset(options=[1, 2])


def test_a_failed_qp_of_the_nonlinear_layer_raises_unless_unbounded_is_asked_for():
    from adrctl.errors import SolverError

    def wrapped(on_failure):
        env = ADRSafetyWrapper(
            gym.make("adrctl/PlanarQuadrotor-v0"), fallback=(), on_failure=on_failure,
            solver_options={"daqp": {"iter_limit": 1}},
        )  # fmt: skip
        env.reset(seed=0)
        return env

    with pytest.raises(SolverError, match="nonlinear layer's QPs failed on every backend at t = 0"):
        wrapped("raise").step(np.array([1e6, 0.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = wrapped("unbounded").step(np.array([1e6, 0.0]))[4]
    assert info["safety_status"] == "failed"


def test_the_projection_metric_is_refused_for_the_nonlinear_layer():
    with pytest.raises(
        ConfigError, match=r"^projector_options: 'metric' is an option of the linear"
    ):
        ADRSafetyWrapper(
            gym.make("adrctl/PlanarQuadrotor-v0"), projector_options={"metric": "euclidean"}
        )


def test_a_preview_with_correct_changes_nothing_the_step_then_executes():
    """`ADRSafetyWrapper.correct` is "what step would do now": with the nonlinear layer it
    used to consume the warm start, so the step after a preview started cold (thrusts 9 N
    apart later on). The executed actions are now those of the same run without previews."""

    def run(preview: bool) -> np.ndarray:
        env = ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"))
        env.reset(seed=0)
        rng = np.random.default_rng(1)
        out = []
        for _ in range(12):
            a = rng.uniform(0.0, 9.81, 2)
            if preview:
                _, seen = env.correct(a)
            *_, info = env.step(a)
            if preview:
                np.testing.assert_array_equal(seen.action, info["corrected_action"])
            out.append(info["corrected_action"])
        env.close()
        return np.array(out)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        np.testing.assert_array_equal(run(True), run(False))


def test_constraints_added_to_the_schedule_after_the_env_was_built_are_measured():
    """`ConstraintSchedule.add` changes the schedule in place; the env kept the rows of its
    construction and reported a missed new constraint as met (violation 0, unconstrained)."""
    env = gym.make("adrctl/PlanarQuadrotor-v0").unwrapped
    env.schedule.add(env.model.x[0] - 100.0, at=3)  # px = 100 m at t = 3: far out of reach
    env.reset(seed=0)
    for _ in range(3):
        *_, info = env.step(np.full(2, hover_thrust()))
    assert info["constrained"]
    assert info["constraint_violation"] == pytest.approx(abs(env.state[0] - 100.0), rel=1e-12)


def test_bad_task_env_arguments_are_typed_errors_naming_them():
    from adrctl.errors import ModelError
    from adrctl.models import ConstraintSchedule

    model = cartpole()
    schedule = cartpole_upright(model, 10)
    with pytest.raises(ModelError, match="schedule: expected a ConstraintSchedule, got str"):
        NonlinearTaskEnv(model, "x", 0.0, 1.0)
    with pytest.raises(ModelError, match="schedule: built on another model object"):
        NonlinearTaskEnv(model, ConstraintSchedule(cartpole(), 10), 0.0, 1.0)
    with pytest.raises(DimensionError, match=r"low: expected a number or shape \(1,\), got \(3,\)"):
        NonlinearTaskEnv(model, schedule, np.zeros(3), 1.0)
    with pytest.raises(DimensionError, match="high: expected finite bounds within float32's"):
        NonlinearTaskEnv(model, schedule, 0.0, 1e40)
    with pytest.raises(DimensionError, match="low: expected numbers or infinities, found NaN"):
        NonlinearTaskEnv(model, schedule, np.nan, 1.0)
    env = NonlinearTaskEnv(model, schedule, -np.inf, np.inf)
    assert np.isinf(env.action_space.low).all() and np.isinf(env.action_space.high).all()


def test_the_nonlinear_wrapper_plans_constraints_added_to_the_schedule_mid_episode():
    # the layer kept the rows of its construction and every later step raised "build a new
    # layer", even after reset (the wrapper builds the layer itself)
    env = ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"))
    env.reset(seed=0)
    base = env.unwrapped
    for _ in range(2):
        env.step(np.full(2, hover_thrust()))
    first = env.layer
    base.schedule.add(base.model.x[0] - 0.05, at=15)  # px = 5 cm at t = 15
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while base.t < 15:
            *_, info = env.step(np.full(2, hover_thrust()))
    assert env.layer is not first and info["constrained"]
    assert abs(base.state[0] - 0.05) <= 1e-9
    env.reset(seed=1)
    *_, info = env.step(np.full(2, hover_thrust()))
    assert env.layer is env.nonlinear and info["safety_status"] != "failed"
