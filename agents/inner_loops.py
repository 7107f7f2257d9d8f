"""What a learning agent's action means: a torque, or a motor-angle target tracked by a PD loop.

On a plant driven through series-elastic actuators, a torque held for the agent's period (20 ms on
ElasticTwoLink-v0) accelerates a motor with nothing to slow it but the spring: an exploring policy's random torques
add up to motor speeds of a hundred rad/s and more within seconds, the links whirl, and the quadratic tracking cost
of such episodes, growing with every turn, swamps the differences PPO must learn from. Commanding motor
*positions* through a stiff PD loop at the control rate is how learned policies drive elastic and legged robots
(e.g. Hwangbo et al. 2019, Sci. Robotics 4(26)): the loop brakes the motors, so a random policy holds the arm near
where it is, and a zero action holds the motors still.

:class:`MotorPositionLoop` is that loop. It is stateless: ``reference(state, offset)`` is the target for one agent
period (the motor angles at the decision plus the agent's offset), and ``torque(state, reference, low, high)`` the
control-rate torque towards it, clipped to the agent's torque box. :class:`agents.ppo.ActionRepeat` and
:class:`agents.comparison.HeldPolicy` call both; the ECBF filter below sees the loop's torque as the nominal action
and still reads the true state.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

__all__ = ["MotorPositionLoop"]


@dataclass(frozen=True)
class MotorPositionLoop:
    """PD loop on motor angles: tau = clip(kp (reference - theta_m) - kd dtheta_m, low, high) [N m].

    Parameters
    ----------
    kp : float
        Proportional gain [N m / rad].
    kd : float
        Derivative gain [N m s / rad].
    max_offset : float
        The agent's action is an offset of each motor's target from its angle at the decision, in
        [-max_offset, max_offset] [rad].
    angle_indices, velocity_indices : tuple of int
        Where the motor angles theta_m [rad] and velocities dtheta_m [rad/s] are in the plant's state, one per input.
    """

    kp: float
    kd: float
    max_offset: float
    angle_indices: tuple
    velocity_indices: tuple

    def __post_init__(self):
        for name in ("kp", "kd", "max_offset"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        if len(self.angle_indices) != len(self.velocity_indices) or not self.angle_indices:
            raise ValueError("angle_indices and velocity_indices must name one motor each, as many of both; got "
                             f"{self.angle_indices!r} and {self.velocity_indices!r}")

    @classmethod
    def placed(cls, motor_inertia: float, bandwidth: float, max_offset: float, angle_indices, velocity_indices):
        """The gains that put both poles of a free motor (J_m theta_m'' = tau) at ``-bandwidth`` [rad/s].

        Ackermann's formula (``control.acker``) on the motor's double integrator, x = [theta_m, dtheta_m]: a
        critically damped loop, kp = J_m bandwidth^2 and kd = 2 J_m bandwidth. The spring to the link adds to the
        stiffness the loop sees; the motor still settles within a few 1 / bandwidth.
        """
        import control  # here, not at the top: python-control is a heavy import (as in wrappers.ecbf)

        if not (np.isfinite(motor_inertia) and motor_inertia > 0):
            raise ValueError(f"motor_inertia must be a positive finite number; got {motor_inertia!r}")
        if not (np.isfinite(bandwidth) and bandwidth > 0):
            raise ValueError(f"bandwidth must be a positive finite number; got {bandwidth!r}")
        a = np.array([[0.0, 1.0], [0.0, 0.0]])
        b = np.array([[0.0], [1.0 / motor_inertia]])
        kp, kd = np.asarray(control.acker(a, b, [-bandwidth, -bandwidth])).ravel()
        return cls(float(kp), float(kd), float(max_offset), tuple(angle_indices), tuple(velocity_indices))

    @property
    def action_space(self) -> gym.spaces.Box:
        """The agent's physical action: one offset [rad] per motor."""
        n = len(self.angle_indices)
        return gym.spaces.Box(-self.max_offset, self.max_offset, shape=(n,), dtype=np.float64)

    def reference(self, state, offset) -> np.ndarray:
        """The motor-angle targets [rad] for one agent period: the motors' angles in ``state`` plus ``offset``."""
        offset = np.clip(np.asarray(offset, dtype=float), -self.max_offset, self.max_offset)
        return np.asarray(state, dtype=float)[list(self.angle_indices)] + offset

    def torque(self, state, reference, low, high) -> np.ndarray:
        """The PD torque [N m] towards ``reference`` at ``state``, clipped to [low, high]."""
        state = np.asarray(state, dtype=float)
        tau = self.kp * (reference - state[list(self.angle_indices)]) - self.kd * state[list(self.velocity_indices)]
        return np.clip(tau, low, high)
