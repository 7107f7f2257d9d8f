"""ElasticTwoLink-v0: a two-link pendulum driven through series-elastic actuators (paper Sec. IV.B, eqs. 47-48)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import sympy
from gymnasium import spaces

from safe_envs import rendering
from safe_envs.base import PlantEnv, SampledModel
from safe_envs.plant import ControlAffinePlant
from safe_envs.validation import clipped_symmetric, validated_vector

__all__ = ["ElasticTwoLinkEnv", "ElasticTwoLinkParams", "arm_terms", "elastic_two_link_plant"]


@dataclass(frozen=True)
class ElasticTwoLinkParams:
    """Physical parameters (defaults: ``shared/REPRODUCTION.md`` part B).

    Attributes
    ----------
    link_length_1, link_length_2 : float
        l1, l2 [m].
    link_mass_1, link_mass_2 : float
        [kg].
    link_com_1, link_com_2 : float or None
        Distance of each link's centre of mass from its joint [m]; None: a uniform rod, half the length.
    link_inertia_1, link_inertia_2 : float or None
        Inertia about the centre of mass [kg m^2]; None: a uniform rod, m l^2 / 12.
    motor_inertia : float
        J_m [kg m^2], both motors.
    stiffness : float
        k [N m/rad], both series springs.
    damping : float
        xi [N m s/rad], at both joints.
    gravity : float
        [m/s^2].
    p2y_min : float
        Lowest allowed end-effector height [m]: the safe set is p2y >= p2y_min.
    theta_target : tuple of float
        theta_d [rad], the zero of the tracking output y = theta - theta_d (not wrapped: from [-pi, 0] the target
        [pi, 0] is a full revolution through the bottom).
    """

    link_length_1: float = 1.0
    link_length_2: float = 1.0
    link_mass_1: float = 1.0
    link_mass_2: float = 1.0
    link_com_1: float | None = None
    link_com_2: float | None = None
    link_inertia_1: float | None = None
    link_inertia_2: float | None = None
    motor_inertia: float = 0.1
    stiffness: float = 100.0
    damping: float = 1.0
    gravity: float = 9.81
    p2y_min: float = -1.0
    theta_target: tuple[float, float] = (float(np.pi), 0.0)

    def __post_init__(self):
        positive = ("link_length_1", "link_length_2", "link_mass_1", "link_mass_2", "motor_inertia", "stiffness")
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite; got {value!r}")
        for name in ("damping", "gravity"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be non-negative and finite; got {value!r}")
        for name in ("link_com_1", "link_com_2", "link_inertia_1", "link_inertia_2"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be None or non-negative and finite; got {value!r}")
        if len(self.theta_target) != 2 or not np.all(np.isfinite(self.theta_target)):
            raise ValueError(f"theta_target must be two finite angles [rad]; got {self.theta_target!r}")
        reach = self.link_length_1 + self.link_length_2
        if not np.isfinite(self.p2y_min):
            raise ValueError(f"p2y_min must be a finite height [m]; got {self.p2y_min!r}")
        if self.p2y_min >= reach:
            raise ValueError(f"p2y_min must be below the arm's reach l1 + l2 = {reach} m, or no pose is safe; got "
                             f"{self.p2y_min!r}")
        if self.p2y_min <= -reach:
            warnings.warn(f"p2y_min = {self.p2y_min} m is below the arm's reach (-{reach} m): every pose is safe and "
                          "the height limit constrains nothing", UserWarning, stacklevel=4)

    @property
    def com_1(self) -> float:
        """Centre of mass of link 1 from joint 1 [m]."""
        return self.link_length_1 / 2 if self.link_com_1 is None else self.link_com_1

    @property
    def com_2(self) -> float:
        """Centre of mass of link 2 from joint 2 [m]."""
        return self.link_length_2 / 2 if self.link_com_2 is None else self.link_com_2

    @property
    def inertia_1(self) -> float:
        """Inertia of link 1 about its centre of mass [kg m^2]."""
        return self.link_mass_1 * self.link_length_1**2 / 12 if self.link_inertia_1 is None else self.link_inertia_1

    @property
    def inertia_2(self) -> float:
        """Inertia of link 2 about its centre of mass [kg m^2]."""
        return self.link_mass_2 * self.link_length_2**2 / 12 if self.link_inertia_2 is None else self.link_inertia_2


def arm_terms(params: ElasticTwoLinkParams, th1, th2):
    """The arm's pose-dependent terms at link angles (th1, th2) (sympy expressions or symbols), with the parameters
    as exact rationals: the entries (d11, d12, d22) of the inertia matrix D(theta) [kg m^2], the gravity torque
    G(theta) [N m] (a (2, 1) matrix) and the end-effector height p2y [m]. The one place these are written: the plant
    and its backup (:class:`safe_envs.backup.ElasticTwoLinkBackup`) both take them from here."""
    p = params
    num = sympy.nsimplify
    l1, l2, m1, m2 = num(p.link_length_1), num(p.link_length_2), num(p.link_mass_1), num(p.link_mass_2)
    c1, c2, i1, i2 = num(p.com_1), num(p.com_2), num(p.inertia_1), num(p.inertia_2)
    g0 = num(p.gravity)
    cos2 = sympy.cos(th2)
    d11 = m1 * c1**2 + i1 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * cos2) + i2
    d12 = m2 * (c2**2 + l1 * c2 * cos2) + i2
    d22 = m2 * c2**2 + i2
    gravity = sympy.Matrix([
        (m1 * c1 + m2 * l1) * g0 * sympy.sin(th1) + m2 * c2 * g0 * sympy.sin(th1 + th2),
        m2 * c2 * g0 * sympy.sin(th1 + th2),
    ])
    p2y = -l1 * sympy.cos(th1) - l2 * sympy.cos(th1 + th2)
    return (d11, d12, d22), gravity, p2y


def elastic_two_link_plant(params: ElasticTwoLinkParams) -> ControlAffinePlant:
    """The symbolic model of eqs. (47)-(48): D(th) th'' + C(th, th') th' + G(th) = -k (th - th_m) - xi th',
    J_m th_m'' = k (th - th_m) + tau.

    Angles from the downward vertical (theta = 0 hangs down), theta2 relative to link 1. State
    [theta1, theta2, theta_m1, theta_m2, dtheta1, dtheta2, dtheta_m1, dtheta_m2] [rad, rad/s]; inputs the motor
    torques tau1, tau2 [N m]. Barrier B = p2y - p2y_min with p2y = -l1 cos th1 - l2 cos(th1 + th2); output
    y = theta - theta_d.
    """
    p = params
    th1, th2, tm1, tm2 = sympy.symbols("theta1 theta2 theta_m1 theta_m2", real=True)
    w1, w2, wm1, wm2 = sympy.symbols("dtheta1 dtheta2 dtheta_m1 dtheta_m2", real=True)
    num = sympy.nsimplify
    l1, l2, m1, m2 = num(p.link_length_1), num(p.link_length_2), num(p.link_mass_1), num(p.link_mass_2)
    c1, c2, i1, i2 = num(p.com_1), num(p.com_2), num(p.inertia_1), num(p.inertia_2)
    jm, k, xi, g0 = num(p.motor_inertia), num(p.stiffness), num(p.damping), num(p.gravity)

    (d11, d12, d22), gravity, p2y = arm_terms(p, th1, th2)
    h = -m2 * l1 * c2 * sympy.sin(th2)
    coriolis = sympy.Matrix([[h * w2, h * (w1 + w2)], [-h * w1, 0]])
    theta, theta_m = sympy.Matrix([th1, th2]), sympy.Matrix([tm1, tm2])
    dtheta, dtheta_m = sympy.Matrix([w1, w2]), sympy.Matrix([wm1, wm2])
    joint_torque = -k * (theta - theta_m) - xi * dtheta  # eq. (48)
    # D^{-1} of the 2x2 inertia matrix written out: one division by det D instead of a symbolic LU.
    det = d11 * d22 - d12**2
    inertia_inverse = sympy.Matrix([[d22, -d12], [-d12, d11]]) / det
    link_acceleration = inertia_inverse * (joint_torque - coriolis * dtheta - gravity)
    motor_acceleration = k * (theta - theta_m) / jm  # eq. (47) without tau
    drift = sympy.Matrix([dtheta, dtheta_m, link_acceleration, motor_acceleration])
    input_matrix = sympy.zeros(8, 2)
    input_matrix[6, 0] = input_matrix[7, 1] = 1 / jm
    target = [num(t) if abs(t - np.pi) > 1e-15 else sympy.pi for t in p.theta_target]
    return ControlAffinePlant(
        "ElasticTwoLink",
        (th1, th2, tm1, tm2, w1, w2, wm1, wm2),
        drift,
        input_matrix,
        barrier=p2y - num(p.p2y_min),
        output=sympy.Matrix([th1 - target[0], th2 - target[1]]),
        state_labels=["theta1", "theta2", "theta_m1", "theta_m2", "dtheta1", "dtheta2", "dtheta_m1", "dtheta_m2"],
        state_units=["rad"] * 4 + ["rad/s"] * 4,
        input_labels=["motor torque 1", "motor torque 2"],
        input_units=["N m", "N m"],
    )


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
        self.max_torque, self.action_cost = float(max_torque), float(action_cost)
        self.terminate_on_violation = bool(terminate_on_violation)
        # Human mode draws every `_render_every` steps, so that frames come at render_fps of simulated time.
        self._render_every = rendering.steps_per_frame(self.metadata["render_fps"], self.dt)
        self._render_layout = rendering.ElasticTwoLinkLayout(
            self.params.link_length_1, self.params.link_length_2, self.params.p2y_min
        )
        self._canvas = None if self.render_mode is None else rendering.PygameCanvas(
            self.render_mode, (self._render_layout.size,) * 2, self.metadata["render_fps"], "ElasticTwoLink-v0"
        )
        self.plant = elastic_two_link_plant(self.params)
        self.action_space = spaces.Box(-self.max_torque, self.max_torque, shape=(2,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float64)
        self.state = self.initial_state
        self.time = 0.0
        self._backup = None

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
            from safe_envs.backup import ElasticTwoLinkBackup  # backup.py builds on this module's arm_terms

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
