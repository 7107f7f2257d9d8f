"""Parameters that make no sense are refused where they enter, each error naming the argument and what was expected;
and the bounds behind the refusals are checked another way."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import sympy

import safe_envs  # noqa: F401 - registers the environments
from safe_envs import ElasticTwoLinkParams, SampledModel
from safe_envs.elastic_two_link_model import arm_terms
from safe_envs.validation import rk4_stable_step


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
@pytest.mark.parametrize("cost", [float("nan"), float("inf"), -0.1, "a lot"])
def test_a_cost_that_would_make_the_rewards_meaningless_is_refused(env_id, cost):
    with pytest.raises(ValueError, match="action_cost must be a finite non-negative number"):
        gym.make(env_id, action_cost=cost)


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
@pytest.mark.parametrize("flag", ["no", 0, 1.0, None])
def test_flags_must_be_bools(env_id, flag):
    with pytest.raises(TypeError, match="terminate_on_violation must be a bool"):
        gym.make(env_id, terminate_on_violation=flag)
    assert gym.make(env_id, terminate_on_violation=np.bool_(True)).unwrapped.terminate_on_violation is True


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="rk4", dt=0), "dt must be a positive finite control period"),
    (dict(kind="rk4", dt=-0.01), "dt must be a positive finite control period"),
    (dict(kind="rk4", dt=float("nan")), "dt must be a positive finite control period"),
    (dict(kind="rk4", dt="0.01"), "dt must be a positive finite control period"),
    (dict(kind="rk4", dt=0.01, substeps=0), "substeps must be a positive integer"),
    (dict(kind="rk4", dt=0.01, substeps=1.5), "substeps must be a positive integer"),
    (dict(kind="zoh-linear", dt=0.01, substeps=2), "substeps must be 1 for kind 'zoh-linear'"),
    (dict(kind="semi-implicit", dt=0.01), "kind must be one of"),
    (dict(kind="RK4", dt=0.01), "kind must be one of"),
])
def test_sampled_models_that_predict_nothing_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SampledModel(**kwargs)
    assert SampledModel("rk4", 0.01, 4).substeps == 4


@pytest.mark.parametrize("params", [dict(link_com_2=0.0, link_inertia_2=0.0),
                                    dict(link_com_1=0.0, link_inertia_1=0.0, link_inertia_2=0.0)],
                         ids=["link 2 without inertia", "two point masses"])
def test_a_singular_inertia_matrix_is_refused(params):
    with pytest.raises(ValueError, match="inertia matrix D\\(theta\\) singular"):
        gym.make("ElasticTwoLink-v0", **params)


def test_the_least_inertia_determinant_is_the_symbolic_one_at_a_straight_arm():
    """The refusal's closed form against sympy's determinant of D(theta) over theta2, on random parameters."""
    rng = np.random.default_rng(0)
    th1, th2 = sympy.symbols("th1 th2", real=True)
    for _ in range(5):
        values = dict(link_length_1=rng.uniform(0.5, 2), link_mass_1=rng.uniform(0.5, 2),
                      link_mass_2=rng.uniform(0.5, 2), link_com_1=rng.uniform(0, 1), link_com_2=rng.uniform(0, 1),
                      link_inertia_1=rng.uniform(0, 0.2), link_inertia_2=rng.uniform(0, 0.2))
        params = ElasticTwoLinkParams(**values)
        (d11, d12, d22), _, _ = arm_terms(params, th1, th2)
        det = sympy.lambdify(th2, d11 * d22 - d12**2)
        grid = np.linspace(0, 2 * np.pi, 721)
        least = min(float(det(t)) for t in grid)
        closed = ((values["link_mass_1"] * values["link_com_1"]**2 + values["link_inertia_1"])
                  * (values["link_mass_2"] * values["link_com_2"]**2 + values["link_inertia_2"])
                  + values["link_mass_2"] * values["link_length_1"]**2 * values["link_inertia_2"])
        assert least == pytest.approx(closed, rel=1e-9)
        assert float(det(0.0)) == pytest.approx(closed, rel=1e-12)


def test_rk4_stable_step_matches_the_known_bounds():
    """RK4's stability region reaches 2 sqrt(2) along the imaginary axis and 2.785293563 along the negative real."""
    assert rk4_stable_step([40j, -40j]) == pytest.approx(2 * np.sqrt(2) / 40, rel=1e-3)
    assert rk4_stable_step([-10.0]) == pytest.approx(2.785293563 / 10, rel=1e-3)
    assert rk4_stable_step([-1.0, 30j, -30j]) == pytest.approx(2 * np.sqrt(2) / 30, rel=1e-3)  # the fastest rules
    assert rk4_stable_step([0.0]) == float("inf")


def test_an_arm_step_beyond_rk4s_bound_is_refused_and_one_near_it_warns_and_diverges():
    with pytest.raises(ValueError, match="dt / substeps = 0.07 s is beyond RK4's stability bound"):
        gym.make("ElasticTwoLink-v0", dt=0.07)
    gym.make("ElasticTwoLink-v0", dt=0.07, substeps=14)  # the same period, integrated finely: accepted
    with pytest.warns(UserWarning, match="above a tenth of RK4's stability bound"):
        warned = gym.make("ElasticTwoLink-v0", dt=0.01).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = gym.make("ElasticTwoLink-v0", dt=0.005).unwrapped
    # What the warning is for: saturated random torques diverge at the warned step, not at the quiet one.
    for env, diverges in ((warned, True), (quiet, False)):
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                for _ in range(int(5.0 / env.dt)):
                    env.step(rng.uniform(-600, 600, 2))
                diverged = False
            except FloatingPointError:
                diverged = True
        assert diverged is diverges
