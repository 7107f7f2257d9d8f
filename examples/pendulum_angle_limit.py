"""The ECBF filter on Gymnasium's own ``Pendulum-v1``, an environment that reveals no plant: an angle limit.

Pendulum-v1 keeps its state as ``env.unwrapped.state = [theta, theta_dot]`` [rad, rad/s], theta = 0 upright, and
observes (cos theta, sin theta, theta_dot). Its dynamics (gymnasium/envs/classic_control/pendulum.py) are

    theta'' = 3 g / (2 l) sin(theta) + 3 / (m l^2) u,    g = 10 m/s^2, m = l = 1,  u in [-2, 2] N m,

stepped every dt = 0.05 s by semi-implicit Euler with the speed clipped at 8 rad/s. The filter is given that
continuous model as ``plant=`` and keeps |theta| <= THETA_MAX (two barriers of relative degree 2: the model's own,
THETA_MAX - theta, and THETA_MAX + theta). Pendulum-v1 has no backup controller, so the filter is the bare ECBF
(``backup=None``): nothing is guaranteed once the torque bound binds. The torque can hold the pendulum against
gravity only for |theta| < asin(2 / 5) = 0.41 rad, hence THETA_MAX = 0.25 rad.

``python examples/pendulum_angle_limit.py`` measures what the mismatch between the continuous model and the
environment's integrator costs: the largest excess max |theta| - THETA_MAX over episodes that push at the torque
limit towards one side, for poles -s [1, 1.1], with the environment's own integrator and with the model itself
(RK4 in 20 substeps, the held torque) in its place. ``--write-docs`` writes the table into docs/custom_plant.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import sympy

from agents.report import command_line, format_table, table, write_block
from safe_envs import ControlAffinePlant
from wrappers import ECBFSafetyWrapper

THETA_MAX = 0.25  # [rad]
DT = 0.05  # [s], Pendulum-v1's control period
RESET = {"x_init": 0.1, "y_init": 0.5}  # Pendulum-v1's reset draws theta in [-0.1, 0.1], theta_dot in [-0.5, 0.5]


def pendulum_plant(theta_max: float = THETA_MAX, gravity: float = 10.0, mass: float = 1.0,
                   length: float = 1.0) -> ControlAffinePlant:
    """Pendulum-v1's continuous model, x = (theta, theta_dot), with the upper angle limit as its barrier."""
    theta, omega = sympy.symbols("theta omega", real=True)
    drift = sympy.Matrix([omega, 3 * gravity / (2 * length) * sympy.sin(theta)])
    return ControlAffinePlant("Pendulum", (theta, omega), drift, sympy.Matrix([0, 3 / (mass * length**2)]),
                              theta_max - theta, state_labels=("theta", "theta_dot"), state_units=("rad", "rad/s"),
                              input_labels=("torque",), input_units=("N m",))


def safe_pendulum(scale: float = 4.0, margin: float = 0.0, theta_max: float = THETA_MAX) -> ECBFSafetyWrapper:
    """Pendulum-v1 behind the filter: poles -scale [1, 1.1] for both sides of the limit, each barrier tightened by
    ``margin`` [rad]."""
    poles = [-scale, -1.1 * scale]
    return ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=pendulum_plant(theta_max),
                             barrier=[None, lambda x: theta_max + x[0]], poles=[poles, poles], margin=margin,
                             backup=None)  # Pendulum-v1 has no backup: the bare ECBF, said so


def pushing_episode(env, push: float, seed: int, steps: int = 200, integrator: str = "env",
                    theta_max: float = THETA_MAX) -> dict:
    """One episode of the constant torque ``push`` [N m]; the largest excess max |theta| - theta_max [rad] (> 0:
    breached) and the steps whose ECBF rows the torque bound could not meet.

    ``integrator="model"`` puts the model itself (RK4, 20 substeps, the applied torque held) in place of the
    environment's semi-implicit Euler after every step: what is left is the cost of sampling alone.
    """
    env.reset(seed=seed, options=RESET)
    plant = pendulum_plant(theta_max) if integrator == "model" else None
    excess, infeasible = -np.inf, 0
    for _ in range(steps):
        before = np.array(env.unwrapped.state, dtype=float)
        _, _, _, _, info = env.step(np.array([push], dtype=np.float32))
        report = info.get("safety_filter")
        if plant is not None:
            applied = np.array([push], dtype=np.float32) if report is None else report["u_safe"]
            torque = np.clip(applied.astype(np.float32), -2.0, 2.0)  # as Pendulum-v1 receives and clips it
            env.unwrapped.state = plant.rk4_step(before, torque, DT, substeps=20)
        excess = max(excess, abs(float(env.unwrapped.state[0])) - theta_max)
        infeasible += report is not None and not report["feasible"]
    return {"excess": excess, "infeasible": infeasible}


def measure(scales=(2.0, 4.0, 8.0, 10.0), margins=(0.0,), seeds=range(5), steps: int = 200) -> list[dict]:
    """Per poles scale, integrator and margin: the worst excess over seeds x pushes of +-2 N m, the episodes
    breached and the infeasible steps; plus the unfiltered environment (the negative control)."""
    rows = []
    episodes = [(seed, push) for seed in seeds for push in (2.0, -2.0)]
    unfiltered = [pushing_episode(gym.make("Pendulum-v1"), push, seed, steps) for seed, push in episodes]
    rows.append({"filter": "none", "poles": "-", "integrator": "env", "margin": 0.0,
                 **_summary(unfiltered, len(episodes))})
    for scale in scales:
        for margin in margins:
            env = safe_pendulum(scale, margin)
            for integrator in ("env", "model"):
                results = [pushing_episode(env, push, seed, steps, integrator) for seed, push in episodes]
                rows.append({"filter": "ECBF", "poles": f"-{scale:g} [1, 1.1]", "integrator": integrator,
                             "margin": margin, **_summary(results, len(episodes))})
    return rows


def _summary(results, n_episodes) -> dict:
    return {"episodes": n_episodes, "breached": sum(r["excess"] > 0 for r in results),
            "excess": max(r["excess"] for r in results), "infeasible": sum(r["infeasible"] for r in results)}


COLUMNS = [("filter", "filter", "s"), ("poles", "poles", "s"), ("integrator", "stepped by", "s"),
           ("margin", "margin [rad]", "g"), ("episodes", "episodes", "d"), ("breached", "breached", "d"),
           ("excess", "max |theta| - limit [rad]", ".3g"), ("infeasible", "infeasible steps", "d")]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="reset seeds per push direction")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (Pendulum-v1's limit: 200)")
    parser.add_argument("--scales", type=float, nargs="+", default=[2.0, 4.0, 8.0, 10.0, 12.0])
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, 1e-6, 0.01])
    parser.add_argument("--write-docs", type=Path, nargs="?", const=Path("docs/custom_plant.md"), default=None,
                        help="write the table into this page (default docs/custom_plant.md)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = measure(args.scales, args.margins, range(args.seeds), args.steps)
    wall = time.perf_counter() - start
    print(format_table(rows, COLUMNS))
    if args.write_docs is not None:
        command = command_line("python examples/pendulum_angle_limit.py", sys.argv[1:] if argv is None else argv)
        write_block(args.write_docs, "pendulum", [table("", rows, COLUMNS, style="text")], command, wall)
    return rows


if __name__ == "__main__":
    main()
