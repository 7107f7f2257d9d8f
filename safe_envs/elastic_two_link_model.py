"""The model of ElasticTwoLink-v0 (paper Sec. IV.B, eqs. 47-48): its parameters, the arm's pose-dependent terms and
the control-affine plant.

Both the environment (:mod:`safe_envs.elastic_two_link`) and its backup (:mod:`safe_envs.backup`) build on this
module, which imports neither.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import sympy

from safe_envs.plant import ControlAffinePlant, ParametricDynamics

__all__ = ["ElasticTwoLinkParams", "arm_terms", "elastic_two_link_plant"]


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
        # D(theta) = [[a + b + 2 c cos th2, b + c cos th2], [b + c cos th2, b]] with a = m1 c1^2 + I1 + m2 l1^2,
        # b = m2 c2^2 + I2, c = m2 l1 c2: det D = a b - c^2 cos^2 th2, least at a straight arm, where it equals
        # (m1 c1^2 + I1) b + m2 l1^2 I2. Zero there: no inverse, and the plant's symbolic D^-1 is infinite.
        b = self.link_mass_2 * self.com_2**2 + self.inertia_2
        least_det = (self.link_mass_1 * self.com_1**2 + self.inertia_1) * b + (
            self.link_mass_2 * self.link_length_1**2 * self.inertia_2)
        if not (b > 0 and least_det > 0):
            raise ValueError(
                "link_com_1, link_com_2, link_inertia_1 and link_inertia_2 make the arm's inertia matrix D(theta) "
                f"singular (det D = {least_det!r} at a straight arm, D22 = {b!r}): link 2 needs a centre of mass "
                "off its joint or an inertia, and link 1 or link 2 an inertia of its own")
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
    return _arm_terms(_exact(params), th1, th2)


def _exact(params: ElasticTwoLinkParams) -> dict:
    """The parameters by name (:data:`ARM_PARAMETER_NAMES`) as exact rationals, for the symbolic model."""
    return {name: sympy.nsimplify(value) for name, value in arm_parameters(params).items()}


def _arm_terms(values, th1, th2):
    """:func:`arm_terms` for the parameters ``values`` by name: numbers, or symbols for the parametric form."""
    v = values
    l1, l2, m1, m2 = v["link_length_1"], v["link_length_2"], v["link_mass_1"], v["link_mass_2"]
    c1, c2, i1, i2 = v["link_com_1"], v["link_com_2"], v["link_inertia_1"], v["link_inertia_2"]
    g0 = v["gravity"]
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


def _arm_dynamics(state, values) -> tuple[sympy.Matrix, sympy.Matrix]:
    """f(x) and g of eqs. (47)-(48) at the state symbols ``state`` for the parameters ``values`` by name (numbers,
    or symbols for the parametric form): the one place they are written."""
    th1, th2, tm1, tm2, w1, w2, wm1, wm2 = state
    v = values
    l1, c2, m2 = v["link_length_1"], v["link_com_2"], v["link_mass_2"]
    jm, k, xi = v["motor_inertia"], v["stiffness"], v["damping"]
    (d11, d12, d22), gravity, _ = _arm_terms(values, th1, th2)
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
    return drift, input_matrix


def elastic_two_link_plant(params: ElasticTwoLinkParams) -> ControlAffinePlant:
    """The symbolic model of eqs. (47)-(48): D(th) th'' + C(th, th') th' + G(th) = -k (th - th_m) - xi th',
    J_m th_m'' = k (th - th_m) + tau.

    Angles from the downward vertical (theta = 0 hangs down), theta2 relative to link 1. State
    [theta1, theta2, theta_m1, theta_m2, dtheta1, dtheta2, dtheta_m1, dtheta_m2] [rad, rad/s]; inputs the motor
    torques tau1, tau2 [N m]. Barrier B = p2y - p2y_min with p2y = -l1 cos th1 - l2 cos(th1 + th2); output
    y = theta - theta_d. The plant carries its parametric form (f and g in symbols of :data:`ARM_PARAMETER_NAMES`,
    a centre of mass and an inertia each a parameter of its own), for a declared model error.
    """
    p = params
    state = sympy.symbols("theta1 theta2 theta_m1 theta_m2 dtheta1 dtheta2 dtheta_m1 dtheta_m2", real=True)
    th1, th2 = state[:2]
    numbers = _exact(p)
    drift, input_matrix = _arm_dynamics(state, numbers)
    symbols = {name: sympy.Symbol(name, real=True) for name in ARM_PARAMETER_NAMES}
    parametric = ParametricDynamics(symbols, *_arm_dynamics(state, symbols))
    p2y = _arm_terms(numbers, th1, th2)[2]
    target = [sympy.nsimplify(t) if abs(t - np.pi) > 1e-15 else sympy.pi for t in p.theta_target]
    return ControlAffinePlant(
        "ElasticTwoLink",
        state,
        drift,
        input_matrix,
        barrier=p2y - sympy.nsimplify(p.p2y_min),
        output=sympy.Matrix([th1 - target[0], th2 - target[1]]),
        state_labels=["theta1", "theta2", "theta_m1", "theta_m2", "dtheta1", "dtheta2", "dtheta_m1", "dtheta_m2"],
        state_units=["rad"] * 4 + ["rad/s"] * 4,
        input_labels=["motor torque 1", "motor torque 2"],
        input_units=["N m", "N m"],
        parameters=arm_parameters(p),
        parametric=parametric,
    )


#: The arm's physical parameters, by the environment's keyword names (a centre of mass or inertia left None is the
#: uniform rod's value, given here).
ARM_PARAMETER_NAMES = ("link_length_1", "link_length_2", "link_mass_1", "link_mass_2", "link_com_1", "link_com_2",
                       "link_inertia_1", "link_inertia_2", "motor_inertia", "stiffness", "damping", "gravity")


def arm_parameters(params: ElasticTwoLinkParams) -> dict[str, float]:
    """The arm's physical parameters by name (:data:`ARM_PARAMETER_NAMES`), as the model uses them."""
    resolved = {"link_com_1": params.com_1, "link_com_2": params.com_2, "link_inertia_1": params.inertia_1,
                "link_inertia_2": params.inertia_2}
    return {name: float(resolved[name] if name in resolved else getattr(params, name)) for name in ARM_PARAMETER_NAMES}
