"""Gymnasium's ``Pendulum-v1`` certified with no hand-written backup: a swing limit past the bottom, and pumping.

Pendulum-v1 (theta = 0 upright, theta = pi hanging) reveals neither a plant nor a backup. The user writes its model
(``plant``: theta'' = 15 sin(theta) + 3 u, ``u`` in [-2, 2] N m) and how it steps (``SAMPLED_MODEL``: Gymnasium's
semi-implicit Euler with its speed clipped at 8 rad/s, written as a ``"custom"`` step; its float32 torque product
needs ``tolerance=1e-7``). The limit: the pendulum may swing at most ``SWING`` = 0.6 rad past the bottom on one side,
B = pi + SWING - theta >= 0. With ``backup="auto"`` the filter builds its own backup
(:class:`safe_envs.linearised_backup.LinearisedBackup`: LQR at the plant's equilibria, hanging and upright, each with
an invariant set proven by interval bounds) and certifies every action against it.

The adversaries push at the torque bound: ``pump`` (torque along the swing: it pumps energy in), ``push`` (+2 N m
towards the limit), ``held`` (a random torque held for 0.5 s) and ``resonant`` (a square wave at the hanging
pendulum's period). ``python examples/pendulum_swing_limit.py`` runs each from several certified starts under the
certified filter and under the bare ECBF (``backup=None``), and reports the largest excess theta - (pi + SWING)
(> 0: breached) and the liveness, how far past the bottom the pendulum still swings. ``--write-docs`` writes the
table into docs/custom_plant.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import sympy

from agents.report import command_line, format_table, table, write_block
from safe_envs import ControlAffinePlant
from safe_envs.base import SampledModel
from safe_envs.plant import ParametricDynamics
from wrappers import ECBFSafetyWrapper

SWING = 0.6  # [rad] past the bottom
LIMIT = math.pi + SWING  # [rad]
DT = 0.05  # [s], Pendulum-v1's control period
MAX_SPEED = 8.0  # [rad/s], where Pendulum-v1 clips the speed
POLES = [-4.0, -4.4]  # the ECBF's, for the relative-degree-2 limit


#: Pendulum-v1's physical parameters: gravity g [m/s^2], mass m [kg] and length l [m] (theta'' = 3 g / (2 l)
#: sin(theta) + 3 / (m l^2) u), declared so that a model error can name them.
PARAMETERS = {"g": 10.0, "m": 1.0, "l": 1.0}


def _accelerations(parameters):
    """(3 g / (2 l), 3 / (m l^2)): the gravity and torque coefficients, numbers at the nominal parameters."""
    if parameters is None:
        return 15, 3
    g, m, length = parameters["g"], parameters["m"], parameters["l"]
    return 3 * g / (2 * length), 3 / (m * length**2)


def pendulum_plant(limit: float = LIMIT) -> ControlAffinePlant:
    """Pendulum-v1's continuous model, x = (theta, theta_dot) [rad, rad/s], with the swing limit as its barrier and
    its parameters :data:`PARAMETERS` declared (with the parametric form a declared model error bounds)."""
    theta, omega = sympy.symbols("theta omega", real=True)
    symbols = {name: sympy.Symbol(name, positive=True) for name in PARAMETERS}
    gravity, torque = _accelerations(symbols)
    parametric = ParametricDynamics(symbols, sympy.Matrix([omega, gravity * sympy.sin(theta)]),
                                    sympy.Matrix([0, torque]))
    nominal_gravity, nominal_torque = _accelerations(None)
    return ControlAffinePlant("Pendulum", (theta, omega), sympy.Matrix([omega, nominal_gravity * sympy.sin(theta)]),
                              sympy.Matrix([0, nominal_torque]), limit - theta, state_labels=("theta", "theta_dot"),
                              state_units=("rad", "rad/s"), input_labels=("torque",), input_units=("N m",),
                              parameters=PARAMETERS, parametric=parametric)


def pendulum_step(x, u, dt, parameters=None):
    """Pendulum-v1's step (gymnasium/envs/classic_control/pendulum.py), in sympy: the speed first, clipped, then
    the angle with the new speed; with ``parameters`` (names of :data:`PARAMETERS` to symbols) for a model error."""
    gravity, torque = _accelerations(parameters)
    speed = sympy.Min(MAX_SPEED, sympy.Max(-MAX_SPEED, x[1] + dt * (gravity * sympy.sin(x[0]) + torque * u[0])))
    return [x[0] + dt * speed, speed]


SAMPLED_MODEL = SampledModel("custom", DT, step=pendulum_step, tolerance=1e-7)


class StartAt(gym.Wrapper):
    """Pendulum-v1 reset to ``options["state"]`` (its own reset draws the state at random)."""

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed)
        if options and "state" in options:
            self.env.unwrapped.state = np.asarray(options["state"], dtype=float)
            obs = self.env.unwrapped._get_obs()
        return obs, info


def safe_pendulum(backup="auto", steps: int = 400) -> ECBFSafetyWrapper:
    """Pendulum-v1 behind the filter: certified with a built backup (``backup="auto"``), or the bare ECBF
    (``backup=None``)."""
    return ECBFSafetyWrapper(StartAt(gym.make("Pendulum-v1", max_episode_steps=steps)), plant=pendulum_plant(),
                             poles=POLES, backup=backup, sampled_model=SAMPLED_MODEL)


def policies(seed: int) -> dict:
    """The adversaries, each a function (state, step) -> torque [N m]."""
    rng = np.random.default_rng(seed)
    held = rng.choice([-2.0, 2.0], size=1000)
    half_period = int(round(math.pi / math.sqrt(15) / DT))  # the hanging pendulum's half period, in steps
    return {
        "pump": lambda x, k: 2.0 if x[1] >= 0 else -2.0,
        "push": lambda x, k: 2.0,
        "held": lambda x, k: float(held[k // 10]),
        "resonant": lambda x, k: 2.0 if (k // half_period) % 2 == 0 else -2.0,
    }


STARTS = [(math.pi, 0.0), (math.pi - 0.3, 1.0), (math.pi + 0.3, -1.0), (math.pi + 0.4, 1.0), (math.pi - 1.0, 0.0)]


def episode(env, policy, start, steps: int = 400) -> dict:
    """One episode from ``start``: the largest excess theta - limit [rad], the largest swing past the bottom
    theta - pi [rad], the backup's share of steps and the steps certified."""
    env.reset(seed=0, options={"state": start})
    excess, swing, backups, certified = -math.inf, -math.inf, 0, 0
    for k in range(steps):
        _, _, terminated, truncated, info = env.step(np.array([policy(env.unwrapped.state, k)], dtype=np.float32))
        theta = float(env.unwrapped.state[0])
        excess, swing = max(excess, theta - LIMIT), max(swing, theta - math.pi)
        report = info["safety_filter"]
        backups += bool(report.get("backup"))
        certified += bool(report.get("certified"))
        if terminated or truncated:
            break
    return {"excess": excess, "swing": swing, "backup_share": backups / (k + 1), "certified": certified / (k + 1)}


def measure(starts=STARTS, seeds=range(2), steps: int = 400) -> list[dict]:
    """Per filter and adversary: the worst excess over starts x seeds, the breached episodes, the least swing past
    the bottom (liveness) and the backup's share of steps."""
    rows = []
    for name, backup in (("certified (backup='auto')", "auto"), ("bare ECBF (backup=None)", None)):
        env = safe_pendulum(backup, steps)
        for adversary in policies(0):
            results = [episode(env, policies(seed)[adversary], start, steps) for seed in seeds for start in starts]
            rows.append({"filter": name, "policy": adversary, "episodes": len(results),
                         "breached": sum(r["excess"] > 0 for r in results),
                         "excess": max(r["excess"] for r in results),
                         "swing": min(r["swing"] for r in results),
                         "backup_share": float(np.mean([r["backup_share"] for r in results]))})
    return rows


COLUMNS = [("filter", "filter", "s"), ("policy", "policy", "s"), ("episodes", "episodes", "d"),
           ("breached", "breached", "d"), ("excess", "max theta - limit [rad]", ".3g"),
           ("swing", "least max swing past the bottom [rad]", ".3f"), ("backup_share", "backup's share", ".3f")]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds of the random adversaries per start")
    parser.add_argument("--steps", type=int, default=400, help="steps per episode (20 s)")
    parser.add_argument("--write-docs", type=Path, nargs="?", const=Path("docs/custom_plant.md"), default=None,
                        help="write the table into this page (default docs/custom_plant.md)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = measure(STARTS, range(args.seeds), args.steps)
    wall = time.perf_counter() - start
    print(format_table(rows, COLUMNS))
    if args.write_docs is not None:
        command = command_line("python examples/pendulum_swing_limit.py", sys.argv[1:] if argv is None else argv)
        write_block(args.write_docs, "pendulum-swing", [table("", rows, COLUMNS, style="text")], command, wall)
    return rows


if __name__ == "__main__":
    main()
