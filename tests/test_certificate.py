"""The backup certificate: its compiled pieces against the Python ones, the backups' invariant sets, and safety
against adversarial policies with the bare ECBF (backup=None) as the negative control on the same scenario."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import sympy

import safe_envs  # noqa: F401
from agents import ECBFCLFQP, rollout
from agents.adversaries import ConstantPolicy, SquareWavePolicy
from safe_envs.backup import CartSpringBackup, UnsupportedBarrierError, soft_saturation
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from safe_envs.plant import zoh_matrices
from wrappers import ECBFSafetyWrapper
from wrappers.certificate import BackupWarning

CART_POLES = list(CART_SPRING_POLES)
ARM_POLES = list(ELASTIC_TWO_LINK_POLES)


def certificate_of(env_id, **env_kwargs):
    env = gym.make(env_id, **env_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(env, poles=CART_POLES if env_id == "CartSpring-v0" else ARM_POLES)
    return safe, safe.backup_certificate


# -- the compiled pieces against their definitions -------------------------------------------------------------


def test_compiled_saturation_is_soft_saturation():
    _, certificate = certificate_of("ElasticTwoLink-v0")
    rng = np.random.default_rng(0)
    z = rng.uniform(-2000.0, 2000.0, (500, 2))
    expected = soft_saturation(z, certificate.u_min, certificate.u_max, certificate.backup.linear_fraction)
    got = z.copy()
    for row in got:
        certificate._kernel.saturate_into(row, certificate._centre, certificate._half, certificate._fraction)
    np.testing.assert_allclose(got, expected, rtol=1e-14, atol=1e-12)
    inner = np.abs(z) <= 300.0
    np.testing.assert_array_equal(got[inner], z[inner])  # the identity on the inner half of the box
    assert np.all(np.abs(got) < 600.0)  # never the bound itself


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
def test_compiled_step_is_the_environments_integrator(env_id):
    safe, certificate = certificate_of(env_id)
    base = safe.unwrapped
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = base.state + rng.normal(0.0, 1.0, base.state.size)
        u = rng.uniform(safe.action_space.low, safe.action_space.high)
        expected = base.transition(x, u)
        np.testing.assert_allclose(certificate._kernel.step(x, u), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
@pytest.mark.slow
def test_plan_barriers_follow_the_plan_through_the_environment(env_id):
    """plan_barriers against the plan stepped by hand: the action for one period, then the backup's sympy laws
    (its braking law while V > c, its law inside), softly saturated, through the environment's own transition."""
    safe, certificate = certificate_of(env_id)
    safe.reset(seed=0)
    base, backup = safe.unwrapped, certificate.backup
    x_sym, a_sym = base.plant.state_symbols, backup.anchor_symbols
    law, brake, lyapunov = (sympy.lambdify((x_sym, a_sym), e, "numpy")
                            for e in (backup.law(), backup.braking_law(), backup.lyapunov()))
    level = float(backup.level(certificate.barriers, certificate.margins.tolist()).subs(
        dict(zip(a_sym, certificate.anchor))))
    u = np.asarray(safe.action_space.high) * 0.7
    periods = 300
    got = certificate.plan_barriers(base.state, u, periods=periods)
    assert got.shape == (periods + 1, len(certificate.barriers))
    x, expected = base.transition(base.state, u), []
    for _ in range(periods + 1):
        expected.append(base.plant.evaluate_barrier(x))
        z = (law if lyapunov(x, certificate.anchor) <= level else brake)(x, certificate.anchor)
        x = base.transition(x, soft_saturation(np.ravel(z), certificate.u_min, certificate.u_max,
                                               backup.linear_fraction))
    np.testing.assert_allclose(got[:, 0], expected, rtol=1e-9, atol=1e-9)
    assert np.array_equal(certificate.plan_barriers(base.state, u, certificate.anchor, periods), got)
    with pytest.raises(ValueError, match="periods must be a non-negative integer"):
        certificate.plan_barriers(base.state, u, periods=-1)
    certificate.reset(np.full(base.state.shape, np.nan))  # no plan: the anchor must be given
    assert certificate.anchor is None
    with pytest.raises(ValueError, match="anchor is needed when no plan is stored"):
        certificate.plan_barriers(base.state, u)


# -- the backups' sets -----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cart_backup_set_is_invariant_unsaturated_and_inside_the_limit_between_samples():
    """On the boundary of S(p, c(p)): the LQR input within the linear part, V strictly lower one period later, and
    x3 below the limit (with the certificate's margin) on and between the samples. At 4 c(p) the set pokes out."""
    safe, certificate = certificate_of("CartSpring-v0")
    base, backup, kernel = safe.unwrapped, safe.unwrapped.backup, certificate._kernel
    a, b = base.plant.linear_matrices()
    rng = np.random.default_rng(2)
    chol = np.linalg.cholesky(np.linalg.inv(backup.riccati))
    poke_out = 0
    for p in (-1.0, 0.0, 2.0, 2.9):
        anchor = np.array([p])
        level = kernel.level(anchor)
        assert level > 0
        for _ in range(200):
            direction = chol @ rng.normal(size=6)
            direction /= np.sqrt(direction @ backup.riccati @ direction)
            x = p * backup.rest_direction + np.sqrt(level) * direction
            u = -backup.gain @ (x - p * backup.rest_direction)
            assert abs(u[0]) <= backup.linear_fraction * base.max_force + 1e-9
            after = base.transition(x, u)
            assert kernel.lyapunov(after, anchor) < kernel.lyapunov(x, anchor)
            for fraction in np.linspace(0.0, 1.0, 11):
                ad, bd = zoh_matrices(a, b, fraction * base.dt)
                assert base.plant.evaluate_barrier(ad @ x + bd @ u) >= certificate.margins[0] - 1e-12
            poke_out += base.plant.evaluate_barrier(p * backup.rest_direction + 2 * np.sqrt(level) * direction) < 0
    assert poke_out > 0  # the level is not trivially small: twice its radius reaches past the limit


def test_arm_backup_energy_decreases_along_the_unsaturated_loop():
    """dV/dt = grad V (f + g pi) = -xi |dtheta|^2 - K_d |dtheta_m|^2, the docstring's derivation, at random states
    and anchors (symbolic gradient, numeric evaluation)."""
    base = gym.make("ElasticTwoLink-v0").unwrapped
    backup, plant = base.backup, base.plant
    x, a = plant.state_symbols, backup.anchor_symbols
    v = backup.lyapunov()
    closed = plant.drift + plant.input_matrix * backup.law()
    v_dot = sympy.lambdify((x, a), (sympy.Matrix([v]).jacobian(x) * closed)[0, 0], "numpy")
    rng = np.random.default_rng(3)
    for _ in range(50):
        state, anchor = rng.normal(0.0, 1.5, 8), rng.normal(0.0, 1.5, 2)
        expected = -base.params.damping * state[4:6] @ state[4:6] - backup.damping_gain * state[6:8] @ state[6:8]
        assert v_dot(state, anchor) == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.slow
def test_arm_backup_set_is_invariant_for_the_sampled_loop():
    """From states on the boundary of S(a, c(a)), the sampled RK4 loop under the backup's law stays in the set (V
    never above c beyond rounding), within the linear part of the saturation, and above the height limit."""
    safe, certificate = certificate_of("ElasticTwoLink-v0")
    base, backup, kernel = safe.unwrapped, safe.unwrapped.backup, certificate._kernel
    rng = np.random.default_rng(4)
    checked = 0
    while checked < 6:
        pose = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5)])
        anchor = pose
        level = kernel.level(anchor)
        if level < 1e-3:
            continue
        rest = np.concatenate([pose, backup.rest_motor_angles(pose), np.zeros(4)])
        direction = rng.normal(size=8) * backup.box_halfwidths
        scale_low, scale_high = 0.0, 1.0
        while kernel.lyapunov(rest + scale_high * direction, anchor) < level:
            scale_high *= 2
        for _ in range(60):  # bisect onto the boundary V = c
            mid = (scale_low + scale_high) / 2
            scale_low, scale_high = (mid, scale_high) if kernel.lyapunov(rest + mid * direction, anchor) < level else (
                scale_low, mid)
        state = rest + scale_low * direction
        for _ in range(2000):  # 1 s
            u = kernel.law(state, anchor)
            assert np.all(np.abs(u) <= backup.linear_fraction * base.max_torque + 1e-9)
            state = kernel.step(state, u)
            assert kernel.lyapunov(state, anchor) <= level * (1 + 1e-9)
            assert base.plant.evaluate_barrier(state) >= certificate.margins[0]
        checked += 1


# -- safety against adversaries, with the bare ECBF as the negative control --------------------------------------


def lowest_barrier_and_takeovers(safe, policy, steps, start=None):
    policy.reset()
    obs, _ = safe.reset(seed=0, options=None if start is None else {"state": start})
    lowest, takeovers = np.inf, 0
    for _ in range(steps):
        obs, _, _, _, info = safe.step(policy(obs))
        lowest = min(lowest, info["barrier"])
        takeovers += bool(info["safety_filter"].get("backup", False))
    return lowest, takeovers


@pytest.mark.parametrize("torque", [60.0, 600.0])
@pytest.mark.slow
def test_constant_torque_on_the_arm(torque):
    """The issue's case: a constant torque on both motors; the bare ECBF falls through the limit within 1.5 s."""
    steps = 3000
    certified = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=ARM_POLES)
    bare = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=ARM_POLES, backup=None)
    policy = ConstantPolicy(np.array([torque, torque]))
    lowest, takeovers = lowest_barrier_and_takeovers(certified, policy, steps)
    assert lowest >= certified.backup_certificate.margins[0] and takeovers > 0
    lowest_bare, _ = lowest_barrier_and_takeovers(bare, policy, steps)
    assert lowest_bare < -0.5


@pytest.mark.slow
def test_user_barrier_next_to_the_limit_on_the_cart():
    """The issue's case: x1 >= -0.5 with poles [-2, -2.5] beside the built-in barrier, full push backwards: the bare
    ECBF breaches by a fraction of a millimetre (sampling), the certified filter keeps its margin."""
    barriers, poles = [lambda x: x[0] + 0.5, None], [[-2.0, -2.5], CART_POLES]
    policy = ConstantPolicy(np.array([-5.0]))
    results = {}
    for backup in ("auto", None):
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=8.0), barrier=barriers, poles=poles, backup=backup)
        policy.reset()
        obs, _ = safe.reset(seed=0)
        lowest = np.inf
        for _ in range(1600):
            obs, *_ = safe.step(policy(obs))
            lowest = min(lowest, obs[0] + 0.5)
        results[backup] = lowest
    assert results["auto"] >= 1e-4 - 1e-12
    assert results[None] < 0


@pytest.mark.slow
def test_resonant_square_wave_on_the_cart_from_a_moving_start():
    """Bang-bang at the chain's first resonance from a certified start with the springs stretched (found by a search
    for starts where the bare ECBF breaches: it then overshoots by 0.22 m)."""
    start = np.array([2.43, -0.87, 1.92, -0.32, 0.36, 0.04])
    certified = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=20.0), poles=CART_POLES)
    assert certified.certified(start)
    bare = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=20.0), poles=CART_POLES, backup=None)
    policy = SquareWavePolicy(np.array([5.0]), 1.0 / (2 * np.pi), 0.005)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        lowest, takeovers = lowest_barrier_and_takeovers(certified, policy, 4000, start)
        lowest_bare, _ = lowest_barrier_and_takeovers(bare, policy, 4000, start)
    assert lowest >= 1e-4 - 1e-12 and takeovers > 0
    assert lowest_bare < 0


@pytest.mark.slow
def test_the_certified_ecbf_clf_qp_keeps_fig3():
    """Where the paper's ECBF is safe, the certificate changes nothing: Fig. 3's run within 1 mm (here: exactly)."""
    runs = {}
    for backup in ("auto", None):
        env = gym.make("CartSpring-v0")
        runs[backup] = rollout(env, ECBFCLFQP(env, poles=CART_POLES, backup=backup)).states[:, 2]
    assert np.max(np.abs(runs["auto"] - runs[None])) < 1e-3
    assert runs["auto"].max() == pytest.approx(3.008, abs=2e-3)


# -- the interface -----------------------------------------------------------------------------------------------


def test_certified_is_false_outside_the_safe_set_and_reset_warns():
    arm, _ = certificate_of("ElasticTwoLink-v0")
    assert arm.certified(arm.unwrapped.initial_state)  # the default starts are certified
    assert not arm.certified(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))  # hanging down: below -1 m
    safe, _ = certificate_of("CartSpring-v0")
    assert safe.certified(np.zeros(6))
    outside = np.array([3.2, 3.2, 3.2, 0.0, 0.0, 0.0])
    assert not safe.certified(outside)
    assert not safe.certified(np.full(6, np.nan))  # a barrier that is nan counts as unsafe
    with pytest.warns(BackupWarning, match="no certified backup trajectory"):
        safe.reset(options={"state": outside})
    _, _, _, _, info = safe.step(np.array([5.0]))
    # No plan stands and the push is not certified: the backup law from the state itself, reported uncertified.
    assert info["safety_filter"]["certified"] is False and info["safety_filter"]["backup"] is True
    assert info["safety_filter"]["plant_input"][0] < 5.0


def test_backup_none_is_the_bare_ecbf():
    certified = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES)
    bare = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES, backup=None)
    assert bare.backup_certificate is None
    certified.reset(seed=0)
    bare.reset(seed=0)
    u_bare, report = bare.filter(np.array([5.0]))
    assert "backup" not in report
    u_proposal, _ = certified.propose(np.array([5.0]))
    np.testing.assert_array_equal(u_bare, u_proposal)


class _BrokenBackup(CartSpringBackup):
    """A backup whose law is nan, or has the wrong number of inputs."""

    def __init__(self, env, mode):
        super().__init__(env.plant, env.dt, env.max_force)
        self.mode = mode

    def law(self):
        if self.mode == "nan":
            return sympy.Matrix([sympy.nan])
        return sympy.Matrix([0, 0])


@pytest.mark.parametrize("mode", ["nan", "shape"])
def test_broken_backup_is_refused_at_construction(mode):
    env = gym.make("CartSpring-v0")
    with pytest.raises(ValueError, match="backup law must give 1 finite inputs"):
        ECBFSafetyWrapper(env, poles=CART_POLES, backup=_BrokenBackup(env.unwrapped, mode))


def test_backup_must_be_a_backup_controller_and_must_bound_the_barriers():
    env = gym.make("CartSpring-v0")
    with pytest.raises(TypeError, match="backup must be a safe_envs.backup.BackupController"):
        ECBFSafetyWrapper(env, poles=CART_POLES, backup=lambda x: 0.0)
    with pytest.raises(ValueError, match=r"backup must be one of \(.auto., .linearised.\), None or a BackupController"):
        ECBFSafetyWrapper(env, poles=CART_POLES, backup="env")
    with pytest.raises(UnsupportedBarrierError, match="barrier 0"):
        ECBFSafetyWrapper(env, barrier=[lambda x: 1.0 - x[0] ** 4], poles=[[-1.0, -1.1]])


@pytest.mark.slow
def test_quadratic_user_barriers_on_the_arm_are_kept():
    """Motor-speed limits |dtheta_m| <= 30 rad/s beside the height limit (quadratic barriers, bounded over the
    set's box), with fast poles and a 5 mm margin, under a constant 60 N m: the bare ECBF with these rows falls
    through the height limit; certified, every barrier holds."""
    barriers = [None, lambda x: 30.0**2 - x[6] ** 2, lambda x: 30.0**2 - x[7] ** 2]
    poles = [[-40.0, -44.0, -48.0, -80.0], [-20.0], [-20.0]]
    lowest = {}
    for backup in ("auto", None):
        safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), barrier=barriers, poles=poles,
                                 margin=[0.005, 0.0, 0.0], backup=backup)
        obs, _ = safe.reset(seed=0)
        worst = np.inf
        for _ in range(3000):
            obs, _, _, _, info = safe.step(np.array([60.0, 60.0]))
            worst = min(worst, info["barrier"], 30.0**2 - obs[6] ** 2, 30.0**2 - obs[7] ** 2)
        lowest[backup] = worst
    assert lowest["auto"] >= 0
    assert lowest[None] < -0.1


@pytest.mark.parametrize("kwargs, match", [
    ({"x3_max": float("nan")}, "x3_max must be a finite position"),
    ({"horizon": 0.001}, "horizon must be at least one control period"),
])
def test_cart_parameters_that_make_the_task_meaningless(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("CartSpring-v0", **kwargs)


def test_arm_limit_outside_its_reach():
    with pytest.raises(ValueError, match="p2y_min must be below the arm's reach"):
        gym.make("ElasticTwoLink-v0", p2y_min=2.0)
    with pytest.raises(ValueError, match="p2y_min must be a finite height"):
        gym.make("ElasticTwoLink-v0", p2y_min=float("inf"))
    with pytest.warns(UserWarning, match="every pose is safe"):
        gym.make("ElasticTwoLink-v0", p2y_min=-2.5)


class _BackupNanFarOut(CartSpringBackup):
    """The cart's LQR backup, but nan where |x1| > 2 m (finite at the construction probes near rest)."""

    def __init__(self, env):
        super().__init__(env.plant, env.dt, env.max_force)

    def law(self):
        x1 = self.plant.state_symbols[0]
        # 0 where |x1| <= 2, nan beyond it in compiled code (the two roots differ only in 4 against 4.0: sympy
        # keeps them apart)
        return super().law() + sympy.Matrix([sympy.sqrt(4 - x1**2) - sympy.sqrt(sympy.Float(4.0) - x1**2)])


def test_a_backup_that_turns_nan_at_run_time_is_flagged_and_never_reaches_the_plant():
    env = gym.make("CartSpring-v0")
    safe = ECBFSafetyWrapper(env, poles=CART_POLES, backup=_BackupNanFarOut(env.unwrapped))
    with pytest.warns(BackupWarning, match="no certified backup trajectory"):  # the law is nan along every rollout
        safe.reset(options={"state": np.array([2.5, 2.5, 2.5, 1.0, 1.0, 1.0])})
    certificate = safe.backup_certificate
    certificate.anchors, certificate.has_plans = np.array([[2.5]]), np.array([True])  # a plan whose law is nan
    with pytest.warns(BackupWarning, match="not finite"):
        _, _, _, _, info = safe.step(np.array([5.0]))
    report = info["safety_filter"]
    assert report["backup_invalid"] and not report["backup"] and not report["certified"]
    assert np.isfinite(report["u_safe"]).all() and np.isfinite(safe.unwrapped.state).all()


# -- the bisection toward a refused proposal (blend_steps) ----------------------------------------------------------


def test_a_blend_is_on_the_segment_and_certified_on_its_own():
    """At a state where the full push is refused, the blended action lies on the segment from the backup action of
    the stored plan to the proposal, at the share reported, and its own rollout certifies it (the guarantee's
    induction needs nothing else); with ``blend_steps=0`` the backup action itself is applied."""
    edge = np.array([2.4, 2.6, 2.7, 0.372, 0.372, 0.372])  # moving toward the limit at 3.15 m
    proposal = np.array([5.0])
    decisions = {}
    for steps in (0, 5):
        certificate = certificate_of("CartSpring-v0")[1]
        certificate.blend_steps = steps
        assert certificate.reset(edge)
        old_anchor = certificate.anchor
        decisions[steps] = certificate.decide(edge, proposal)
        u_backup = certificate._kernel.saturated_law(edge, old_anchor, certificate._centre, certificate._half,
                                                     certificate._fraction)
    none, blend = decisions[0], decisions[5]
    assert none.backup and none.proposal_share == 0.0
    np.testing.assert_array_equal(none.u, u_backup)
    assert not blend.backup and blend.certified and 0.0 < blend.proposal_share < 1.0
    assert blend.proposal_share * 32 == int(blend.proposal_share * 32)  # a bisection point of 5 steps
    np.testing.assert_allclose(blend.u, u_backup + blend.proposal_share * (proposal - u_backup), rtol=0, atol=1e-12)
    outcome, _, _ = certificate._kernel.certify_action(edge, blend.u, *certificate._settings)
    assert outcome == 1  # CERTIFIED


def override_statistics(safe, policy, steps, start=None):
    """(lowest barrier, mean |u_safe - u_nominal|, share of steps the pure backup acted, mean |u_k - u_{k-1}|)."""
    policy.reset()
    obs, _ = safe.reset(seed=0, options=None if start is None else {"state": start})
    lowest, override, takeovers, variation, previous = np.inf, 0.0, 0, 0.0, None
    for _ in range(steps):
        obs, _, _, _, info = safe.step(policy(obs))
        report = info["safety_filter"]
        lowest = min(lowest, info["barrier"])
        override += float(np.abs(report["u_safe"] - report["u_nominal"]).sum())
        takeovers += bool(report.get("backup", False))
        if previous is not None:
            variation += float(np.abs(report["u_safe"] - previous).sum())
        previous = report["u_safe"]
    return lowest, override / steps, takeovers / steps, variation / (steps - 1)


@pytest.mark.parametrize("env_id, policy, steps, start", [
    # the resonant square wave from the moving start, where the bare ECBF breaches (above)
    ("CartSpring-v0", SquareWavePolicy(np.array([5.0]), 1.0 / (2 * np.pi), 0.005), 4000,
     np.array([2.43, -0.87, 1.92, -0.32, 0.36, 0.04])),
    ("CartSpring-v0", ConstantPolicy(np.array([-5.0])), 4000, None),  # away from the limit, ever faster
    ("ElasticTwoLink-v0", ConstantPolicy(np.array([600.0, 600.0])), 2000, None),
])
@pytest.mark.slow
def test_blending_keeps_the_limit(env_id, policy, steps, start):
    """Adversarial policies through the certified filter with 4 bisection steps keep the margin at every sample, as
    the backup action alone does; the bare ECBF breaches on the same scenarios (the negative control). On the cart
    the blend replaces the backup's bang-bang overrides by a smooth one: the plain certificate alternates between
    the proposal and the braking backup (a backup share of 0.2-0.4 and a large step-to-step change in the applied
    force), the blend keeps the same mean override (what the limit, or the speed the backup can still brake from
    within its horizon, demands) with the backup acting on under a tenth as many steps and a fifth of the change.
    On the arm it changes little (docs/safety.md)."""
    kwargs = dict(poles=CART_POLES if env_id == "CartSpring-v0" else ARM_POLES)
    horizon = dict(horizon=steps * (0.005 if env_id == "CartSpring-v0" else 0.0005))
    results = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for name, extra in (("plain", {}), ("blend", dict(backup_blend_steps=4)), ("bare", dict(backup=None))):
            safe = ECBFSafetyWrapper(gym.make(env_id, **horizon), **kwargs, **extra)
            results[name] = override_statistics(safe, policy, steps, start)
    margin = 1e-4 - 1e-12
    assert results["plain"][0] >= margin and results["blend"][0] >= margin
    if start is not None or env_id != "CartSpring-v0":
        assert results["bare"][0] < 0
    if env_id == "CartSpring-v0":
        (_, override, takeover, change), (_, plain_override, plain_takeover, plain_change) = (results["blend"],
                                                                                               results["plain"])
        assert plain_takeover > 0.1
        assert takeover < 0.1 * plain_takeover and change < 0.2 * plain_change
        assert override <= 1.05 * plain_override


@pytest.mark.parametrize("steps", [-1, 1.5, True, "2"])
def test_blend_steps_must_be_a_non_negative_integer(steps):
    with pytest.raises(ValueError, match="blend_steps must be a non-negative integer"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES, backup_blend_steps=steps)


# -- the check between samples (check_between_samples) -------------------------------------------------------------


def test_hermite_minimum_is_the_least_value_of_scipys_hermite_spline():
    """The kernel's least value of the cubic through a period's end values and rates, against scipy's
    CubicHermiteSpline sampled densely, on random periods with and without an interior minimum."""
    from scipy.interpolate import CubicHermiteSpline

    certificate = certificate_of("ElasticTwoLink-v0")[1]
    dt = certificate._kernel.DT
    rng = np.random.default_rng(0)
    grid = np.linspace(0.0, dt, 20001)
    interior = 0
    for _ in range(200):
        b0, b1 = rng.uniform(-1e-3, 1e-3, 2)
        r0, r1 = rng.normal(scale=4.0, size=2)
        spline = CubicHermiteSpline([0.0, dt], [b0, b1], [r0, r1])
        expected = spline(grid).min()
        got = certificate._kernel.hermite_minimum(b0, r0, b1, r1)
        assert got == pytest.approx(expected, abs=1e-11) and got <= expected + 1e-15  # the grid misses the bottom
        interior += expected < min(b0, b1) - 1e-9
    assert interior > 20  # the cases include minima inside the period
    assert np.isnan(certificate._kernel.hermite_minimum(0.0, np.nan, 1.0, 0.0))


def lowest_between_samples(plant, states, actions, dt, parts=20):
    """The least barrier at ``parts`` RK4 sub-steps of every period (the plant's own RK4, in Python)."""
    lowest = np.inf
    for x, u in zip(states[:-1], actions):
        for _ in range(parts):
            x = plant.rk4_step(x, u, dt / parts)
            lowest = min(lowest, plant.evaluate_barrier(x))
    return lowest


@pytest.mark.slow
def test_the_check_between_samples_closes_the_dip_that_blending_opens():
    """From a state of the battery's constant-torque episode on the arm (both motors at 600 N m, the certificate
    blending 4 times): without the check, the end effector dips 6.4e-6 m below the limit between two control
    instants, every sample keeping the margin (the negative control); with it, no dip, at or between samples."""
    start = np.array([23.604148793313126, 40.30761940892509, 35.76667396807887, 40.79961074702475,
                      29.49324909169195, 21.029691877607434, 190.66214716442371, 135.8888974386861])
    lowest = {}
    for check in (False, True):
        safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0", horizon=0.06), poles=[-1.0, -1.1, -1.2, -1.3],
                                 backup_blend_steps=4, certificate_between_samples=check)
        assert safe.certified(start)
        safe.reset(seed=0, options={"state": start})
        states, actions, samples = [start.copy()], [], np.inf
        for _ in range(120):
            _, _, _, _, info = safe.step(np.array([600.0, 600.0]))
            states.append(safe.unwrapped.state.copy())
            actions.append(info["safety_filter"]["u_safe"])
            samples = min(samples, info["barrier"])
        assert samples >= 1e-4 - 1e-12
        lowest[check] = lowest_between_samples(safe.unwrapped.plant, states, actions, safe.unwrapped.dt)
    assert lowest[False] < 0
    assert lowest[True] >= 0


def test_check_between_samples_must_be_a_bool():
    with pytest.raises(ValueError, match="check_between_samples must be True or False"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES, certificate_between_samples="yes")
