"""The filter's options, defined once (wrappers/filter_options.py): the objects, the shorthand built into them, the
errors, and every filter taking them alike."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401 - registers the environments
from agents import ECBFCLFQP
from safe_envs.paper import CART_SPRING_POLES
from wrappers import (BarrierOptions, BatchSafetyFilter, CertificateOptions, ECBFSafetyVectorWrapper,
                      ECBFSafetyWrapper, FilterOptions)
from wrappers.filter_options import SHORTHAND

POLES = tuple(CART_SPRING_POLES)


def test_the_shorthand_builds_the_same_options_as_the_objects():
    built = FilterOptions.build(poles=list(POLES), margin=0.01, backup_horizon=20.0, backup_blend_steps=3,
                                certificate_between_samples=True, certificate_margin=2e-4,
                                on_corollary2_failure="ignore")
    assert built == FilterOptions(barriers=(BarrierOptions(poles=POLES, margin=0.01),),
                                  certificate=CertificateOptions(horizon=20.0, blend_steps=3, between_samples=True,
                                                                 margin=2e-4),
                                  on_corollary2_failure="ignore")
    assert FilterOptions.build(backup=None).certificate is None
    assert FilterOptions.build(backup=None, backup_blend_steps=3).certificate is None  # nothing to blend toward
    barrier = lambda x: 1.0 - x[0]  # noqa: E731
    two = FilterOptions.build(barrier=[None, barrier], poles=[list(POLES), [-2.0, -2.5]], margin=[0.0, 0.1])
    assert two.barriers == (BarrierOptions(None, POLES, 0.0), BarrierOptions(barrier, (-2.0, -2.5), 0.1))
    assert set(SHORTHAND) >= {"poles", "barrier", "margin", "backup", "backup_horizon", "sampled_model"}


def test_shorthand_applies_over_the_options_given():
    options = FilterOptions(barriers=(BarrierOptions(poles=POLES),), certificate=CertificateOptions(blend_steps=4))
    assert FilterOptions.build(options) is options
    bare = FilterOptions.build(options, backup=None)
    assert bare.certificate is None and bare.barriers == options.barriers
    assert FilterOptions.build(options, backup_horizon=5.0).certificate == CertificateOptions(blend_steps=4,
                                                                                           horizon=5.0)


@pytest.mark.parametrize("call, error, message", [
    (lambda: FilterOptions.build(pole=[-1.0]), TypeError, "unexpected keyword arguments \\['pole'\\]"),
    (lambda: FilterOptions.build("poles"), TypeError, "options must be a wrappers.FilterOptions"),
    (lambda: FilterOptions.build(barrier=[None, None], poles=list(POLES)), ValueError, "one list per barrier"),
    (lambda: FilterOptions.build(margin=[0.0, 0.1]), ValueError, "margin must be one number or one per barrier"),
    (lambda: FilterOptions(metric="outputs"), ValueError, "metric must be 'input' or 'output'"),
    (lambda: FilterOptions(on_corollary2_failure="silent"), ValueError, "on_corollary2_failure must be"),
    (lambda: FilterOptions(barriers=()), TypeError, "barriers must be a non-empty sequence of BarrierOptions"),
    (lambda: FilterOptions(certificate="auto"), TypeError, "certificate must be a CertificateOptions or None"),
    (lambda: BarrierOptions(barrier="x0 <= 1"), TypeError, "barrier must be a callable"),
    (lambda: CertificateOptions(backup="manual"), ValueError,
     r"backup must be one of \(.auto., .linearised.\), None or a BackupController"),
])
def test_bad_options_are_refused_by_name(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_every_filter_refuses_positional_options_after_the_environment_and_unknown_keywords():
    env = gym.make("CartSpring-v0")
    with pytest.raises(TypeError):
        ECBFSafetyWrapper(env, FilterOptions(), None)  # plant= is keyword-only
    with pytest.raises(TypeError, match="unexpected keyword arguments \\['backup_horizn'\\]"):
        ECBFSafetyWrapper(env, poles=list(POLES), backup_horizn=3.0)
    with pytest.raises(ValueError, match="ECBFCLFQP has no nominal action"):
        ECBFCLFQP(env, poles=list(POLES), metric="output")


def run(env, steps=1500):
    env.reset(seed=0)
    actions = [np.array([5.0 if (t // 400) % 2 == 0 else -5.0]) for t in range(steps)]
    return np.array([env.step(a)[4]["safety_filter"]["u_safe"] for a in actions])


def test_options_and_shorthand_give_the_same_closed_loop_in_every_filter():
    options = FilterOptions(barriers=(BarrierOptions(poles=POLES),), certificate=CertificateOptions(blend_steps=2))
    by_options = run(ECBFSafetyWrapper(gym.make("CartSpring-v0"), options))
    by_shorthand = run(ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=list(POLES), backup_blend_steps=2))
    np.testing.assert_array_equal(by_options, by_shorthand)
    assert (by_options != 5.0).any()  # the filter acted
    vector = ECBFSafetyVectorWrapper(gym.make_vec("CartSpring-v0", 2, vectorization_mode="sync"), options)
    assert vector.batch_filter.options == options
    single = ECBFSafetyWrapper(gym.make("CartSpring-v0"), options)
    batch = BatchSafetyFilter(single.plant, single.action_space, options, env=single.unwrapped)
    assert batch.options == single.options == options


def test_a_wrapper_built_from_options_with_a_lambda_barrier_pickles_and_filters_alike():
    options = FilterOptions(barriers=(BarrierOptions(poles=POLES),
                                      BarrierOptions(lambda x: 3.1 - x[1], poles=(-1.0, -1.1, -1.2, -1.3))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), options)
        loaded = pickle.loads(pickle.dumps(safe))
        np.testing.assert_array_equal(run(safe, 600), run(loaded, 600))
