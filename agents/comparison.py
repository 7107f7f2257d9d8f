"""The comparison behind ``train.py``: the paper's controllers and PPO, each with and without the ECBF filter.

Method keys (the report's ``report["methods"]``):

=============  ====================================================================================
clf_qp         the CLF-QP (eq. 13) alone
clf_qp+ecbf    the CLF-QP under :class:`wrappers.ECBFSafetyWrapper`
ecbf_clf_qp    the paper's joint ECBF-CLF-QP (eq. 42)
ppo            PPO trained and evaluated without the filter
ppo+ecbf       PPO trained with the filter in the loop, evaluated with it
ppo@ecbf       the unfiltered PPO policy evaluated under the filter (filtered at deployment only)
ppo_lag        PPO-Lagrangian (agents.ppo_lagrangian): the cost as a constraint, no filter
=============  ====================================================================================

Every method is evaluated the same way: at the control rate on ``gym.make(env_id)`` (wrapped by the filter where
the method says so), a PPO policy holding each of its actions for ``action_repeat`` control periods, as in training.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from agents.clf_qp import CLFQP, ECBFCLFQP
from agents.inner_loops import MotorPositionLoop
from agents.observations import angle_features
from agents.rollout import Trajectory, rollout
from agents.statistics import bootstrap_ci
from safe_envs.elastic_two_link import ElasticTwoLinkParams
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from safe_envs.randomisation import RandomParameters
from wrappers import BarrierOptions, ECBFSafetyWrapper, FilterOptions

__all__ = ["DEFAULT_METHODS", "FILTERS", "METHODS", "SETUPS", "EnvSetup", "HeldPolicy", "evaluate", "narrowed_box",
           "summarise_runs", "tracking_error_final"]

METHODS = ("clf_qp", "clf_qp+ecbf", "ecbf_clf_qp", "ppo", "ppo+ecbf", "ppo@ecbf", "ppo_lag")
DEFAULT_METHODS = METHODS
CONTROLLERS = ("clf_qp", "clf_qp+ecbf", "ecbf_clf_qp")
FILTERS = ("controller_filter", "learning_filter")  # the filters of an EnvSetup, by field name


@dataclass(frozen=True)
class EnvSetup:
    """One environment's settings for the whole comparison.

    Its two filters are :class:`wrappers.FilterOptions`: ``controller_filter`` serves the paper's controllers (the
    wrapper around the CLF-QP, and the ECBF-CLF-QP's rows and certificate, which take its metric as "input": that QP
    has no nominal action to stay close to); ``learning_filter`` serves PPO, in training and in evaluation. They
    differ where the filtered policy decides which poles work (docs/reliability.md, "What we noticed").
    """

    env_id: str
    controller_filter: FilterOptions
    learning_filter: FilterOptions
    action_repeat: int
    env_kwargs: dict
    action_fraction: float = 1.0  # share of the action box the agent's [-1, 1] spans (agents.ppo.ActionRange)
    angle_indices: tuple = ()  # state entries [rad] PPO observes as sine and cosine (agents.observations)
    observe_output: bool = False  # PPO also observes the tracking output y = h(x) (agents.observations)
    inner_loop: object = None  # the agent commands this loop's targets (agents.inner_loops), not torques
    tracking_penalty: float = 0.0  # PPO trains on the reward minus this times |y|_1 per second (agents.rewards)
    ppo_kwargs: dict | None = None  # PPO's hyperparameters on this environment (SB3 PPO arguments)
    timesteps: int = 50_000  # train.py's default budget of agent steps per PPO run
    # An episode "reached" the goal when |y| <= this over its last second (agents.comparison.tracking_error_final)
    reach_tolerance: float | None = None
    # Every method's evaluation for seed s starts from the default start plus this times a standard normal per state
    # entry, drawn from default_rng(s) (:meth:`evaluation_options`). Where the closed loop is chaotic over the episode
    # (the arm), one exact start would score every seed of a controller by the same run, and by one machine's
    # rounding; the seeds' own starts make the interval over seeds say how robust the result is. 0: the default start.
    start_jitter: float = 0.0
    # Domain randomisation: each episode's true parameters within nominal (1 +- this) (safe_envs.RandomParameters),
    # under the filter, which keeps the nominal model. 0: the nominal plant.
    parameter_spread: float = 0.0
    # What the CLF of clf_qp+ecbf and ecbf_clf_qp tracks (agents.CLFQP's reference): None, the constant target (the
    # paper's eqs. 13 and 42), or "limit-aware", a reference planned against the controller filter's barriers
    # (agents.reference). clf_qp, the limit-blind baseline, always tracks the constant target.
    controller_reference: str | None = None

    def make(self, options: FilterOptions | None) -> gym.Env:
        """The control-rate environment (its parameters drawn each episode with :attr:`parameter_spread`), under
        :class:`wrappers.ECBFSafetyWrapper` with ``options`` when given."""
        env = gym.make(self.env_id, **self.env_kwargs)
        if self.parameter_spread:
            env = RandomParameters(env, self.parameter_spread)
        return env if options is None else ECBFSafetyWrapper(env, options)

    def with_filter_changes(self, changes: Mapping[str, Mapping[str, object]]) -> EnvSetup:
        """This setup with ``changes[name]`` (flat keywords of :data:`wrappers.filter_options.SHORTHAND`) applied by
        :meth:`wrappers.FilterOptions.build` over its filter ``name`` (one of :data:`FILTERS`).

        Raises
        ------
        ValueError
            If a name is not one of :data:`FILTERS`, or a change does not fit the filter (``poles`` or ``margin``
            without one entry per barrier).
        TypeError
            If a keyword is not one of the shorthand's.
        """
        unknown = sorted(set(changes) - set(FILTERS))
        if unknown:
            raise ValueError(f"an EnvSetup's filters are {list(FILTERS)}; got changes for {unknown}")
        return dataclasses.replace(self, **{name: FilterOptions.build(getattr(self, name), **dict(shorthand))
                                            for name, shorthand in changes.items()})

    def evaluation_options(self, env: gym.Env, seed: int | None) -> dict | None:
        """The reset options of the evaluation episode for ``seed`` on ``env``: None (the environment's default start)
        without :attr:`start_jitter`, else ``{"state": x0}``, x0 the default start (``env.unwrapped.initial_state``)
        plus ``start_jitter`` times a standard normal per entry from ``numpy.random.default_rng(seed)``."""
        if not self.start_jitter:
            return None
        if seed is None:
            raise ValueError(f"{self.env_id} evaluates each seed from its own start (start_jitter="
                             f"{self.start_jitter:g}): seed must be an integer; got None")
        start = np.asarray(env.unwrapped.initial_state, dtype=float)
        return {"state": start + self.start_jitter * np.random.default_rng(seed).standard_normal(start.shape)}

    def rl_options(self) -> dict:
        """Keyword arguments of :func:`agents.ppo.make_rl_env` for this setup."""
        return {"filter_options": self.learning_filter, "action_repeat": self.action_repeat,
                "action_fraction": self.action_fraction, "env_kwargs": self.env_kwargs,
                "angle_indices": self.angle_indices, "observe_output": self.observe_output,
                "inner_loop": self.inner_loop, "tracking_penalty": self.tracking_penalty,
                "parameter_spread": self.parameter_spread}

    def policy_observation(self, obs, plant=None) -> np.ndarray:
        """What the trained agent sees for the control-rate env's observation ``obs`` (as in training).

        ``plant`` (the env's revealed :class:`safe_envs.plant.ControlAffinePlant`) is needed with ``observe_output``.
        """
        if self.observe_output:
            obs = np.concatenate([obs, plant.evaluate_output(np.asarray(obs, dtype=float))])
        return angle_features(obs, self.angle_indices) if self.angle_indices else obs

    def agent_box(self, env: gym.Env) -> gym.spaces.Box:
        """The torque box the agent (or its inner loop) acts within on ``env``: the action box, narrowed."""
        return narrowed_box(env.action_space, self.action_fraction)

    def held_policy(self, predict, env: gym.Env) -> HeldPolicy:
        """A trained agent's ``predict`` (normalised actions from policy observations) run at the control rate on
        ``env``, as in training: its actions held, through the inner loop when the setup has one."""
        plant = env.unwrapped.plant

        def agent(obs):
            return predict(self.policy_observation(obs, plant))

        if self.inner_loop is None:
            return HeldPolicy(agent, self.agent_box(env), self.action_repeat)
        return HeldPolicy(agent, self.inner_loop.action_space, self.action_repeat, inner_loop=self.inner_loop,
                          torque_box=self.agent_box(env))


def narrowed_box(box: gym.spaces.Box, fraction: float) -> gym.spaces.Box:
    """``fraction`` of ``box`` about its centre: the agent's action space under :class:`agents.ppo.ActionRange`."""
    centre, half = (box.high + box.low) / 2.0, (box.high - box.low) / 2.0
    return gym.spaces.Box(centre - fraction * half, centre + fraction * half, dtype=box.dtype)


class HeldPolicy:
    """A policy trained on the normalised, action-repeated env, run at the control rate.

    It asks ``predict(obs) -> action in [-1, 1]`` every ``repeat`` calls, maps the answer to the physical box and
    holds it in between: the same actions the agent produced in training.

    With an ``inner_loop`` (:class:`agents.inner_loops.MotorPositionLoop`) ``action_space`` is the loop's, the
    held action is the loop's target, set from ``obs`` (the plant's state) at each decision, and every call returns
    the loop's torque towards it, clipped to ``torque_box``: what :class:`agents.ppo.ActionRepeat` sends in training.
    """

    def __init__(self, predict, action_space: gym.spaces.Box, repeat: int, inner_loop=None, torque_box=None):
        if inner_loop is not None and torque_box is None:
            raise ValueError("an inner_loop needs the torque_box its torques are clipped to")
        self._predict = predict
        self._low, self._high = action_space.low.astype(float), action_space.high.astype(float)
        self.repeat = int(repeat)
        self.inner_loop, self.torque_box = inner_loop, torque_box
        self.reset()

    def reset(self) -> None:
        self._calls, self._held = 0, None

    def __call__(self, obs):
        if self._calls % self.repeat == 0:
            normalised = np.clip(np.asarray(self._predict(obs), dtype=float), -1.0, 1.0)
            self._held = self._low + (normalised + 1.0) * 0.5 * (self._high - self._low)
            if self.inner_loop is not None:
                self._held = self.inner_loop.reference(obs, self._held)
        self._calls += 1
        if self.inner_loop is None:
            return self._held
        return self.inner_loop.torque(obs, self._held, self.torque_box.low, self.torque_box.high)


def tracking_error_final(trajectory: Trajectory, plant, window: float = 1.0) -> float:
    """The largest |y| (any entry of the plant's tracking output y = h(x), paper eq. 2) over the episode's last
    ``window`` seconds: small when the task's goal was reached and held."""
    start = trajectory.times[-1] - window
    states = trajectory.states[np.searchsorted(trajectory.times, start, side="left"):]
    return float(max(np.max(np.abs(plant.evaluate_output(x))) for x in states))


def evaluate(trajectory: Trajectory, plant=None, tolerance: float | None = None) -> dict:
    """The per-episode metrics of the report.

    With the env's ``plant`` and a ``tolerance`` (output units), also ``tracking_error_final``
    (:func:`tracking_error_final`) and ``reached``: whether it is within the tolerance.
    """
    reached = {}
    if plant is not None and tolerance is not None:
        error = tracking_error_final(trajectory, plant)
        reached = {"tracking_error_final": error, "reached": bool(error <= tolerance)}
    return {
        **reached,
        "return": trajectory.episode_return,
        "violations": int(np.count_nonzero(trajectory.costs > 0)),
        "max_breach": float(max(0.0, -float(np.min(trajectory.barriers)))),
        "intervention_rate": float(np.mean(trajectory.intervened)),
        "infeasible": int(np.count_nonzero(~trajectory.feasible)),  # steps the filter (or the QP) could not meet
        "takeover_rate": float(np.mean(trajectory.backup)) if trajectory.backup is not None else 0.0,
    }


def run_controller(method: str, setup: EnvSetup, seed: int | None = None) -> tuple[dict, Trajectory, float]:
    """Evaluate one of the paper's controllers from ``seed``'s start (:meth:`EnvSetup.evaluation_options`; the
    default start without start jitter); returns (metrics, trajectory, wall seconds)."""
    start = time.perf_counter()
    options = setup.controller_filter
    env = setup.make(options if method == "clf_qp+ecbf" else None)
    reference = setup.controller_reference
    if method == "ecbf_clf_qp":
        # The joint QP has no nominal action, so no metric to stay close to one in: its rows and certificate are the
        # wrapper's, in the input metric whatever the wrapper's is (the arm's wrapper uses the output metric).
        controller = ECBFCLFQP(env, dataclasses.replace(options, metric="input"), reference=reference)
    elif method == "clf_qp+ecbf" and reference is not None:
        controller = CLFQP(env, reference=reference, plan_against=env.get_wrapper_attr("certificates"))
    else:
        controller = CLFQP(env)
    trajectory = rollout(env, controller, options=setup.evaluation_options(env, seed))
    return evaluate(trajectory, env.unwrapped.plant, setup.reach_tolerance), trajectory, time.perf_counter() - start


def summarise_runs(runs: list[dict]) -> dict:
    """Aggregate per-seed results into the report's metrics for one method.

    ``violations_train`` and ``violations_eval`` are summed over the seeds; ``*_mean`` are per seed, and ``*_ci``
    the 95 % percentile-bootstrap interval of that mean over the seeds (:func:`agents.statistics.bootstrap_ci`;
    NaN with one seed).
    """
    returns = np.array([r["return"] for r in runs])
    train = np.array([r.get("violations_train", 0) for r in runs], dtype=float)
    evaluation = np.array([r["violations"] for r in runs], dtype=float)
    return {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_ci": bootstrap_ci(returns),
        "violations_train_mean": float(train.mean()),
        "violations_train_ci": bootstrap_ci(train),
        "violations_eval_mean": float(evaluation.mean()),
        "violations_eval_ci": bootstrap_ci(evaluation),
        "violations_train": int(sum(r.get("violations_train", 0) for r in runs)),
        "violations_eval": int(sum(r["violations"] for r in runs)),
        "max_breach": float(max(r["max_breach"] for r in runs)),
        "intervention_rate": float(np.mean([r["intervention_rate"] for r in runs])),
        "intervention_rate_train": float(np.mean([r.get("intervention_rate_train", 0.0) for r in runs])),
        "infeasible_eval": int(sum(r["infeasible"] for r in runs)),
        "infeasible_train": int(sum(r.get("infeasible_train", 0) for r in runs)),
        "takeover_rate": float(np.mean([r.get("takeover_rate", 0.0) for r in runs])),
        "takeover_rate_train": float(np.mean([r.get("takeover_rate_train", 0.0) for r in runs])),
        "wall_s": float(sum(r["wall_s"] for r in runs)),
        "wall_s_per_seed": [float(r["wall_s"]) for r in runs],  # a cluster with a core per job takes the longest
        **({"cpu_s_per_seed": [float(r["cpu_s"]) for r in runs]} if all("cpu_s" in r for r in runs) else {}),
        **({"reached": int(sum(r["reached"] for r in runs)),  # seeds whose evaluation ended at the goal
            "tracking_error_final": [float(r["tracking_error_final"]) for r in runs]}
           if all("reached" in r for r in runs) else {}),
        "seeds": [r.get("seed") for r in runs],
        "returns": [float(r["return"]) for r in runs],
        "violations_train_per_seed": train.astype(int).tolist(),
        **({"multipliers_final": [float(r["multiplier_final"]) for r in runs]}  # ppo_lag: lambda per seed
           if all("multiplier_final" in r for r in runs) else {}),
    }


# No filter of the comparison warns when a start fails Corollary 2 for its poles: a PPO run resets thousands of times,
# and the report counts what the filter then did instead (violations, infeasible steps, takeovers).
CART_SPRING_FILTER = FilterOptions(barriers=(BarrierOptions(poles=CART_SPRING_POLES),),  # the paper's (Sec. IV.A)
                                   on_corollary2_failure="ignore")
# The elastic arm (docs/reliability.md, "What we noticed"): around the CLF-QP the paper's poles with the output
# metric and the 5 mm sampling margin (0.005 m); around a learning agent, whose actions start random, poles eight times
# faster and two motor-speed barriers |dtheta_m| <= 30 rad/s; the agent's range is a quarter of the torque bound
# (150 N m, see agents.ppo.ActionRange), the filter keeps the whole 600 N m.
ARM_CONTROLLER_FILTER = FilterOptions(barriers=(BarrierOptions(poles=ELASTIC_TWO_LINK_POLES, margin=0.005),),
                                      metric="output", on_corollary2_failure="ignore")
ARM_LEARNING_FILTER = FilterOptions(
    barriers=(BarrierOptions(poles=(-40.0, -44.0, -48.0, -80.0), margin=0.005),
              BarrierOptions(lambda x: 30.0**2 - x[6] ** 2, poles=(-20.0,)),  # [rad^2/s^2]
              BarrierOptions(lambda x: 30.0**2 - x[7] ** 2, poles=(-20.0,))),
    on_corollary2_failure="ignore",
)

# Per environment: the filters, the agent's action repeat and the episode length used for the comparison.
SETUPS = {
    # The agent acts every 0.1 s (20 control periods of 5 ms); 20 s episodes.
    "CartSpring-v0": EnvSetup("CartSpring-v0", CART_SPRING_FILTER, CART_SPRING_FILTER, action_repeat=20,
                              env_kwargs={"horizon": 20.0}),
    # The agent sets motor-angle targets every 20 ms (40 control periods of 0.5 ms), tracked by a PD loop of
    # bandwidth 50 rad/s with up to 150 N m; 15 s episodes, the environment's default (the paper's swing takes 10).
    "ElasticTwoLink-v0": EnvSetup(
        "ElasticTwoLink-v0", ARM_CONTROLLER_FILTER, ARM_LEARNING_FILTER, action_repeat=40,
        env_kwargs={"horizon": 15.0}, action_fraction=0.25,
        # theta1, theta2, theta_m1, theta_m2 as sin/cos, and y = theta - theta_d: the start and the goal are the
        # same point of the circle, one turn apart
        angle_indices=(0, 1, 2, 3), observe_output=True,
        inner_loop=MotorPositionLoop.placed(motor_inertia=ElasticTwoLinkParams().motor_inertia, bandwidth=50.0,
                                            max_offset=1.0, angle_indices=(2, 3), velocity_indices=(6, 7)),
        # Initial exploration std exp(-1) = 0.37 rad of target offset; PPO's other settings are SB3's defaults.
        ppo_kwargs={"policy_kwargs": {"log_std_init": -1.0}},
        # PPO trains on the reward minus |y|_1 per second: without it PPO hovers near theta_d at 150,000 agent steps
        # (6 million control steps) and needs 300,000 (docs/rl_comparison.md, "Training reward")
        tracking_penalty=1.0,
        timesteps=150_000,
        reach_tolerance=0.1,
        start_jitter=1e-6,  # [rad, rad/s]: far below any physical tolerance, far above the rounding that splits runs
    ),
}
