"""The paper's controllers: the CLF-QP (eq. 13) and the ECBF-CLF-QP (eq. 42), over the shared certificates and QP."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from agents.reference import ReferencePlanningError, limit_aware_reference, serial_chain_paths
from safe_envs.validation import validated_vector
from wrappers.certificate import BackupDecision
from wrappers.clf import RESCLF
from wrappers.ecbf import ExponentialCBF
from wrappers.filter_core import SafetyFilter
from wrappers.filter_options import SHORTHAND, FilterOptions
from wrappers.qp import QPResult, SafetyQP

__all__ = ["CLFQP", "ECBFCLFQP", "PAPER_CLF_SETTINGS", "REFERENCE_CLF_SETTINGS", "REFERENCE_PATHS",
           "REFERENCE_PLAN_SETTINGS"]

# The CLF settings of each example (shared/REPRODUCTION.md). The paper does not publish them: the cart-spring rate
# 0.206 is tuned so that the CLF-QP overshoot matches the paper's 3.27 m. On the elastic arm the slack weight is 100,
# not REPRODUCTION.md's 1e6: where L_G V A(x) passes through zero the CLF row can only be met with huge torques, and
# with p = 1e6 the QP takes them (one-step spikes to the 600 N m bound) and kicks the arm out of its swing; in a sweep
# of nine limits from -1.0 to -0.5 m the ECBF-CLF-QP diverged at some levels with p = 1e6 and at none with p = 100.
PAPER_CLF_SETTINGS = {
    "CartSpring": {"state_cost": 1.0, "epsilon": 1.0, "decay_rate": 0.206, "slack_weight": 1e6},
    "ElasticTwoLink": {"state_cost": 1000.0, "epsilon": 1.0, "decay_rate": 1.0, "slack_weight": 100.0},
}
# Where the CLF tracks a limit-aware reference (agents.reference) instead of the constant target, over the paper's
# settings: on the arm the rate 3, not 1. Measured with 4 s moves at p2y_min = -0.3 m (bare QP, one start): the
# largest tracking error along the moves 0.20 rad at rate 3, 0.45 rad at rate 1, and theta_d (within 0.1 rad) reached
# at 8.0 s and 11.4 s; both reach it on every run of docs/results.md's candidates.
REFERENCE_CLF_SETTINGS = {
    "ElasticTwoLink": {"decay_rate": 3.0},
}
# The candidate paths of a limit-aware reference, per plant: paths(start, target) in the output's coordinates.
REFERENCE_PATHS: dict[str, Callable] = {
    "ElasticTwoLink": serial_chain_paths,
}
# The planner's keywords per plant (agents.reference.limit_aware_reference). On the arm the links move at most
# 4.5 rad/s: with poles twice the paper's the ECBF admits a link's full turn in 2 s where the limit leaves room
# (p2y_min = -1), and the CLF, at rate 3, then lags the 7.7 rad/s reference by 0.7 rad and loses the link held
# upright on a perturbed start; at 3.5 s a turn (4.4 rad/s) it lags about 0.2 rad.
REFERENCE_PLAN_SETTINGS = {
    "ElasticTwoLink": {"max_speed": 4.5},
}


class CLFQP:
    """The CLF-QP of eq. (13): min mu'mu + p d^2 s.t. the RES-CLF condition relaxed by d, and the action bounds.

    Parameters
    ----------
    env : gymnasium.Env
        An environment that reveals its plant (``env.unwrapped.plant``) with a tracking output.
    state_cost, epsilon, decay_rate : optional
        Q, eps and lambda of the RES-CLF (:class:`wrappers.RESCLF`); defaults from :data:`PAPER_CLF_SETTINGS`
        for the paper's examples.
    slack_weight : float, optional
        p, the weight of the squared CLF slack; default from :data:`PAPER_CLF_SETTINGS`, else 1e6.
    certificates : sequence of wrappers.ExponentialCBF, optional
        Hard ECBF rows added to the QP (this is how :class:`ECBFCLFQP` is built); none for the plain CLF-QP.
    on_corollary2_failure : {"warn", "raise", "ignore"}
        For the certificates: checked at the first call after construction or :meth:`reset`.
    reference : None, "limit-aware", "auto" or callable
        What the output tracks. None (default): the constant target, y -> 0 (the paper's eq. 13). ``"limit-aware"``:
        a reference planned at the first call of each episode from the state then (:func:`agents.reference.
        limit_aware_reference`), along which the barriers of ``plan_against`` are ECBF-admissible; it needs the
        plant's candidate paths (:data:`REFERENCE_PATHS`). A callable: ``reference(t)`` -> (p, r + 1) array of
        y_r and its derivatives at t [s] from the episode's start (:class:`agents.reference.RestToRestReference`).
        ``"auto"``: limit-aware where the plant has candidate paths and there are barriers to plan against, and
        the constant target (with a warning) where no path fits; else None. The controller counts time in the
        environment's periods (``env.unwrapped.dt``). Tracking a reference, the CLF's settings default to
        :data:`REFERENCE_CLF_SETTINGS` over :data:`PAPER_CLF_SETTINGS`.
    plan_against : sequence of wrappers.ExponentialCBF, optional
        The barriers a ``"limit-aware"`` reference is planned against: default this QP's own ``certificates``.
        Give them when the ECBF is elsewhere (the CLF-QP under :class:`wrappers.ECBFSafetyWrapper`).

    Notes
    -----
    The QP is solved in the physical input u, with mu = L_f^r y + A(x) u (eq. 4) so that the cost is exactly
    mu'mu; the bounds of ``env.action_space`` are the constraints A_c mu <= b_c of eq. (13).
    ``last_result`` holds the :class:`wrappers.QPResult` of the latest call and ``last_value`` the CLF value V.
    """

    def __init__(
        self,
        env: gym.Env,
        *,
        state_cost=None,
        epsilon: float | None = None,
        decay_rate: float | None = None,
        slack_weight: float | None = None,
        certificates: Sequence[ExponentialCBF] = (),
        on_corollary2_failure: str = "warn",
        reference: str | Callable | None = None,
        plan_against: Sequence[ExponentialCBF] | None = None,
    ):
        base = env.unwrapped
        if not hasattr(base, "plant"):
            raise TypeError(f"env must reveal its plant: {type(base).__name__} has no 'plant' attribute")
        self.plant = base.plant
        if not (reference is None or reference in ("limit-aware", "auto") or callable(reference)):
            raise ValueError(f"reference must be None, 'limit-aware', 'auto' or a callable reference(t); got "
                             f"{reference!r}")
        if reference == "auto":
            plannable = self.plant.name in REFERENCE_PATHS and (plan_against or certificates)
            reference = "limit-aware" if plannable else None
            self._fall_back = True  # a plan that fails warns and tracks the constant target
        else:
            self._fall_back = False
        if reference == "limit-aware" and self.plant.name not in REFERENCE_PATHS:
            raise ValueError(f"reference='limit-aware' needs the plant's candidate paths (agents.clf_qp."
                             f"REFERENCE_PATHS), which plant {self.plant.name!r} has none of: pass reference=None "
                             "or a callable reference(t)")
        self.reference = reference
        self._plan_against = None if plan_against is None else list(plan_against)
        self._period = float(getattr(base, "dt", 0.0))
        if reference is not None and not self._period > 0:
            raise ValueError(f"reference= needs the environment's control period: {type(base).__name__} has no "
                             "positive dt")
        settings = {"slack_weight": 1e6, **PAPER_CLF_SETTINGS.get(self.plant.name, {})}
        if reference is not None:
            settings.update(REFERENCE_CLF_SETTINGS.get(self.plant.name, {}))
        given = {"state_cost": state_cost, "epsilon": epsilon, "decay_rate": decay_rate, "slack_weight": slack_weight}
        settings.update({key: value for key, value in given.items() if value is not None})
        slack_weight = settings.pop("slack_weight")
        if not (np.isfinite(slack_weight) and slack_weight > 0):
            raise ValueError(f"slack_weight must be positive and finite; got {slack_weight!r}")
        self.slack_weight = float(slack_weight)
        self.clf = RESCLF(self.plant, **settings)
        self.certificates = list(certificates)
        if on_corollary2_failure not in ("warn", "raise", "ignore"):
            raise ValueError("on_corollary2_failure must be 'warn', 'raise' or 'ignore'; got "
                             f"{on_corollary2_failure!r}")
        self.on_corollary2_failure = on_corollary2_failure
        space = env.action_space
        self._qp = SafetyQP(
            self.plant.n_inputs,
            n_hard=len(self.certificates),
            n_soft=1,
            u_min=np.asarray(space.low, dtype=float),
            u_max=np.asarray(space.high, dtype=float),
            soft_weights=[self.slack_weight],
        )
        self._dtype = space.dtype
        self.last_result: QPResult | None = None
        self.last_value: float | None = None
        self.backup_certificate = None  # ECBFCLFQP certifies its answers
        self.last_decision: BackupDecision | None = None
        self.tracked: Callable | None = None  # the reference of this episode (planned at its first call)
        self._steps = 0

    def reset(self) -> None:
        """Forget the previous episode (the next call is treated as an initial state)."""
        self.last_result = None
        self.last_value = None
        self.last_decision = None
        self.tracked = None
        self._steps = 0

    def __call__(self, obs) -> np.ndarray:
        """The control input for the full-state observation ``obs``."""
        x = validated_vector(obs, self.plant.n_states, "obs")
        if self.last_result is None:
            self._start(x)
            self.tracked = self._planned(x)
            self._steps = 0
        reference = None if self.tracked is None else self.tracked(self._steps * self._period)
        self._steps += 1
        clf_row = self.clf.row(x, reference)
        rows = [certificate.row(x) for certificate in self.certificates]
        result = self._qp.solve(
            clf_row.decoupling,
            -clf_row.lie_f_r,
            hard_a=np.array([row.a for row in rows]).reshape(len(rows), self.plant.n_inputs),
            hard_b=np.array([row.b for row in rows]),
            soft_a=clf_row.a[None, :],
            soft_b=np.array([clf_row.b]),
        )
        self.last_result = result
        self.last_value = clf_row.value
        return self._decided(x, result.u).astype(self._dtype)

    def _planned(self, x: np.ndarray) -> Callable | None:
        """The reference of an episode starting at ``x``."""
        if self.reference != "limit-aware":
            return self.reference
        barriers = self.certificates if self._plan_against is None else self._plan_against
        try:
            return limit_aware_reference(self.plant, x, barriers, REFERENCE_PATHS[self.plant.name],
                                         **REFERENCE_PLAN_SETTINGS.get(self.plant.name, {}))
        except ReferencePlanningError as error:
            if not self._fall_back:
                raise
            warnings.warn(f"{error}; tracking the constant target instead (reference='auto')", UserWarning,
                          stacklevel=3)
            return None

    def _start(self, x: np.ndarray) -> None:
        """At the first call of an episode: Corollary 2 at the start, for each certificate."""
        for certificate in self.certificates:
            certificate.check_initial_state(x, on_failure=self.on_corollary2_failure)

    def _decided(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The input applied for the QP's answer ``u``: the answer itself (no certificate behind this QP)."""
        return u


class ECBFCLFQP(CLFQP):
    """The ECBF-CLF-QP of eq. (42): the CLF-QP plus one hard exponential-CBF row per barrier.

    Parameters
    ----------
    env : gymnasium.Env
        As for :class:`CLFQP`.
    options : wrappers.FilterOptions, optional
        The barriers (each with its poles and margin), the certificate behind the QP and what to do when a start
        fails Corollary 2 (checked at the first call after construction or :meth:`reset`), as for
        :class:`wrappers.ECBFSafetyWrapper`; its metric must be ``"input"`` (this QP has no nominal action to stay
        close to). The QP's answer is applied only when the trajectory after it is certified, else the backup
        action (``last_decision`` says which); ``backup=None`` is the paper's bare ECBF-CLF-QP. The certificate
        predicts from the observation, which must be the full state.
    **settings
        The filter's flat keywords (:data:`wrappers.filter_options.SHORTHAND`: ``poles``, ``barrier``, ``margin``,
        ``backup``, ...), applied over ``options``; the rest are passed to :class:`CLFQP`. ``reference`` defaults to
        ``"auto"`` here: on the elastic arm the CLF tracks a reference planned against this QP's barriers, which
        ends the CBF-CLF deadlock (docs/results.md, "Fig. 4"); ``reference=None`` is the paper's eq. (42).
    """

    def __init__(self, env: gym.Env, options: FilterOptions | None = None, **settings):
        shorthand = {name: settings.pop(name) for name in list(settings) if name in SHORTHAND}
        built = FilterOptions.build(options, **shorthand)
        if built.metric != "input":
            raise ValueError(f"ECBFCLFQP has no nominal action, so no metric to stay close to it in: metric must be "
                             f"'input'; got {built.metric!r}")
        base = env.unwrapped
        if not hasattr(base, "plant"):
            raise TypeError(f"env must reveal its plant: {type(base).__name__} has no 'plant' attribute")
        initial_state = np.asarray(base.state, dtype=float) if hasattr(base, "state") else None
        # The barriers, the certificate and the checks of the starts are the filters' core; the QP is this one's.
        self.core = SafetyFilter(base.plant, env.action_space, built, x0=initial_state, env=env,
                                 owner="the controller")
        self.options = self.core.options
        settings.setdefault("reference", "auto")
        super().__init__(env, certificates=self.core.certificates,
                         on_corollary2_failure=self.options.on_corollary2_failure, **settings)
        self.backup_certificate = self.core.backup_certificate

    def _start(self, x: np.ndarray) -> None:
        """Corollary 2 at the start and the certificate's plan from it (:meth:`wrappers.SafetyFilter.reset`)."""
        self.core.reset(x)

    def _decided(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The QP's answer if the trajectory after it is certified, else the backup action (``last_decision``)."""
        self.last_decision = self.core.decide_one(x, u)
        return u if self.last_decision is None else self.last_decision.u
