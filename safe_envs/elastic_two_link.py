"""ElasticTwoLink-v0: a two-link pendulum driven through series-elastic actuators (paper Sec. IV.B, eqs. 47-48)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from gymnasium import spaces

from safe_envs import rendering
from safe_envs.backup import ElasticTwoLinkBackup
from safe_envs.base import PlantEnv, SampledModel
from safe_envs.elastic_two_link_model import ElasticTwoLinkParams, arm_terms, elastic_two_link_plant  # re-exported
from safe_envs.validation import clipped_symmetric, rk4_stable_step, validated_flag, validated_vector, validated_weight

__all__ = ["ElasticTwoLinkEnv", "ElasticTwoLinkParams", "arm_terms", "elastic_two_link_plant"]


class ElasticTwoLinkEnv(PlantEnv):
    """Swing a two-link arm through a full revolution while its end effector stays above ``p2y_min``.

    ## Description
    The two-link pendulum with series-elastic actuators of Nguyen & Sreenath (2016), Sec. IV.B, Fig. 2: the motors
    drive the joints through springs (eqs. 47-48), so the end-effector height p2y has relative degree 4 in the
    motor torques. The arm starts upright at theta = [-pi, 0] and must reach theta_d = [pi, 0], a full turn through
    the bottom, without the end effector going below ``p2y_min``. Integrated with classical RK4 under zero-order
    hold, ``substeps`` steps per control period.

    ## Action Space
    ``Box(-max_torque, max_torque, (2,), float64)``: the motor torques tau1, tau2 [N m]. Actions outside the box
    are clipped. A wrong-shaped or non-finite action raises ``ValueError`` and leaves the state unchanged.

    ## Observation Space
    The full state, ``Box(-inf, inf, (8,), float64)``:

    | Num | Observation                          | Unit  |
    |-----|--------------------------------------|-------|
    | 0-1 | link angles theta1, theta2           | rad   |
    | 2-3 | motor angles theta_m1, theta_m2      | rad   |
    | 4-5 | link velocities                      | rad/s |
    | 6-7 | motor velocities                     | rad/s |

    theta1 is measured from the downward vertical, theta2 relative to link 1; angles are not wrapped.

    ## Rewards
    ``-dt * (|theta - theta_target|^2 + action_cost * |tau|^2)`` per step [rad^2 s].

    ## Starting State
    ``theta_initial`` (default [-pi, 0]) with the motors at the link angles, all at rest; or exactly
    ``options["state"]`` in :meth:`reset`.

    ## Episode End
    Truncation at ``horizon`` seconds. Leaving the safe set is a cost, not an end: ``info["cost"]`` is 1.0 for a
    step that ends with p2y < p2y_min; ``terminate_on_violation=True`` also terminates the episode there.

    ## Info
    ``barrier``: B = p2y - p2y_min [m]; ``cost``; ``time`` [s]; ``end_effector``: [p2x, p2y] [m].

    ## Arguments
    Every field of :class:`ElasticTwoLinkParams` (``link_length_1``, ..., ``p2y_min``, ``theta_target``), plus
    ``theta_initial`` [rad], ``dt`` (control period, 0.5 ms) [s], ``substeps`` (RK4 steps per period, 1),
    ``horizon`` (15 s), ``max_torque`` (600 N m, above the paper's controllers' peaks), ``action_cost``
    (1e-4), ``terminate_on_violation``, ``render_mode`` (None, ``"human"``: a pygame window drawn every
    ``round(1 / (render_fps * dt))`` steps, or ``"rgb_array"``; both need the ``render`` extra, pygame).

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        link_length_1: float = 1.0,
        link_length_2: float = 1.0,
        link_mass_1: float = 1.0,
        link_mass_2: float = 1.0,
        link_com_1: float | None = None,
        link_com_2: float | None = None,
        link_inertia_1: float | None = None,
        link_inertia_2: float | None = None,
        motor_inertia: float = 0.1,
        stiffness: float = 100.0,
        damping: float = 1.0,
        gravity: float = 9.81,
        p2y_min: float = -1.0,
        theta_target: tuple[float, float] = (float(np.pi), 0.0),
        theta_initial: tuple[float, float] = (-float(np.pi), 0.0),
        dt: float = 0.0005,
        substeps: int = 1,
        horizon: float = 15.0,
        max_torque: float = 600.0,
        action_cost: float = 1e-4,
        terminate_on_violation: bool = False,
        render_mode: str | None = None,
    ):
        self.params = ElasticTwoLinkParams(
            link_length_1=link_length_1, link_length_2=link_length_2, link_mass_1=link_mass_1,
            link_mass_2=link_mass_2, link_com_1=link_com_1, link_com_2=link_com_2, link_inertia_1=link_inertia_1,
            link_inertia_2=link_inertia_2, motor_inertia=motor_inertia, stiffness=stiffness, damping=damping,
            gravity=gravity, p2y_min=float(p2y_min), theta_target=tuple(float(t) for t in theta_target),
        )
        for name, value in (("dt", dt), ("horizon", horizon), ("max_torque", max_torque)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer; got {substeps!r}")
        self._validated_timing(dt, horizon)
        self.render_mode = rendering.validated_render_mode(render_mode, self.metadata["render_modes"])
        self.theta_initial = validated_vector(theta_initial, 2, "theta_initial")
        self.dt, self.substeps, self.horizon = float(dt), int(substeps), float(horizon)
        self.max_torque = float(max_torque)
        self.action_cost = validated_weight(action_cost, "action_cost")
        self.terminate_on_violation = validated_flag(terminate_on_violation, "terminate_on_violation")
        # Human mode draws every `_render_every` steps, so that frames come at render_fps of simulated time.
        self._render_every = rendering.steps_per_frame(self.metadata["render_fps"], self.dt)
        self._use_params(self.params)  # the plant, its integration step checked, the drawing's layout
        self._canvas = None if self.render_mode is None else rendering.PygameCanvas(
            self.render_mode, (self._render_layout.size,) * 2, self.metadata["render_fps"], "ElasticTwoLink-v0"
        )
        self.action_space = spaces.Box(-self.max_torque, self.max_torque, shape=(2,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float64)
        self.state = self.initial_state
        self.time = 0.0

    def _use_params(self, params: ElasticTwoLinkParams) -> None:
        """Build the plant of ``params`` and check RK4's step on it (raising before anything changes), then take
        both, with the drawing's layout; the backup is built again on first use."""
        plant = elastic_two_link_plant(params)
        self._validated_integration_step(plant)
        self.params, self.plant, self._backup = params, plant, None
        self._render_layout = rendering.ElasticTwoLinkLayout(params.link_length_1, params.link_length_2,
                                                             params.p2y_min)

    def _with_parameters(self, values: dict) -> None:
        self._use_params(dataclasses.replace(self.params, **values))  # validates: each error names its parameter

    def _validated_integration_step(self, plant) -> None:
        """RK4 at dt / substeps must not blow up the arm's fastest modes (the springs': 50 rad/s with the default
        parameters). Their linearisation at the hanging rest, where every input leaves them, gives a bound beyond
        which the integrator diverges for certain: refused. Fast links add velocity-dependent terms that shrink it
        further; beyond a tenth of it, saturated torques were seen to diverge (0.01 s: within 267 steps of random
        600 N m torques with the default parameters, 0.005 s not in 15 s): warned."""
        rest = np.zeros(plant.n_states)
        jacobian = np.empty((rest.size, rest.size))
        for i in range(rest.size):  # central differences of the drift: the linearisation, to about 1e-8
            offset = np.zeros(rest.size)
            offset[i] = 1e-6
            jacobian[:, i] = (plant.f(rest + offset) - plant.f(rest - offset)) / 2e-6
        bound = rk4_stable_step(np.linalg.eigvals(jacobian))
        step = self.dt / self.substeps
        if step > bound:
            raise ValueError(f"dt / substeps = {step!r} s is beyond RK4's stability bound for this arm, {bound:.4g} s "
                             "(its spring modes at rest): lower dt or raise substeps")
        if step > bound / 10:
            warnings.warn(f"dt / substeps = {step!r} s is above a tenth of RK4's stability bound at rest "
                          f"({bound:.4g} s): saturated torques spin the links up until RK4 diverges (at 0.01 s with "
                          "the default parameters); lower dt or raise substeps", UserWarning, stacklevel=4)

    @property
    def initial_state(self) -> np.ndarray:
        """The default start: links at ``theta_initial``, motors at the same angles, all at rest."""
        return np.concatenate([self.theta_initial, self.theta_initial, np.zeros(4)])

    def end_effector(self, state: np.ndarray | None = None) -> np.ndarray:
        """[p2x, p2y] [m] at ``state`` (default the current state)."""
        th1, th2 = (self.state if state is None else state)[:2]
        l1, l2 = self.params.link_length_1, self.params.link_length_2
        return np.array([l1 * np.sin(th1) + l2 * np.sin(th1 + th2), -l1 * np.cos(th1) - l2 * np.cos(th1 + th2)])

    def _default_state(self) -> np.ndarray:
        return self.initial_state

    def _validated_action(self, action) -> np.ndarray:
        return clipped_symmetric(validated_vector(action, 2, "action"), self.max_torque)

    def _reward(self, tau: np.ndarray) -> float:
        error = self.state[:2] - np.asarray(self.params.theta_target)
        return -self.dt * (float(error @ error) + self.action_cost * float(tau @ tau))

    def _advance_from(self, state: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return self.plant.rk4_step(state, tau, self.dt, self.substeps)

    @property
    def sampled_model(self) -> SampledModel:
        """Classical RK4, ``substeps`` steps per control period, the torques held."""
        return SampledModel("rk4", self.dt, self.substeps)

    @property
    def backup(self):
        """The backup a certificate falls back on: brake the links and hold a pose, PD on the motors with gravity
        compensation through the springs (:class:`safe_envs.backup.ElasticTwoLinkBackup`, built on first use)."""
        if self._backup is None:
            self._backup = ElasticTwoLinkBackup(self.plant, self.params, self.max_torque)
        return self._backup

    def render(self):
        """The current state as an (H, W, 3) uint8 image ("rgb_array"), or drawn in a window ("human", None).

        Acrobot-style: the links from the pivot at the centre, y up; the forbidden region y < p2y_min shaded
        light red below a red line; magenta needles at the joints for the motor angles (theta_m2 relative to
        link 1), with an arc from the link to the needle showing the spring twist; the end effector as a dot (red
        when it is in the forbidden region).
        """
        if self.render_mode is None:
            rendering.warn_no_render_mode("ElasticTwoLink-v0")
            return None
        return self._canvas.draw(
            lambda surface: rendering.draw_elastic_two_link(surface, self._render_layout, self.state)
        )

    def close(self):
        if self._canvas is not None:
            self._canvas.close()

    def _extra_info(self) -> dict:
        return {"end_effector": self.end_effector()}
