"""Two nonlinear plants of your own, certified with no hand-written backup: ``backup="auto"`` builds one.

Each environment here is a :class:`safe_envs.PlantEnv` that reveals its plant and how it steps it
(``sampled_model``), and no backup. ``ECBFSafetyWrapper(env)`` then builds one
(:class:`safe_envs.linearised_backup.LinearisedBackup`: LQR at the plant's equilibria, with invariant sets proven by
interval bounds) and certifies every action against it. Both step as Gymnasium's classic-control environments do,
by semi-implicit Euler.

- ``VanDerPol-v0``: x'' = mu (1 - x^2) x' - x + u, mu = 1, u in [-1, 1]. The origin is unstable (its free motion
  grows into the limit cycle of amplitude 2); the limit is x <= 1.5.
- ``SpringChain-v0``: two 1 kg carts joined by a hardening spring (k (d + d^3), k = 1 N/m), a force in [-1, 1] N
  on cart 1, and the limit on cart 2, p2 <= 1 m: relative degree 4, the paper's cart chain made nonlinear.

``python examples/nonlinear_plants.py`` runs the adversary battery (:func:`agents.adversaries.battery`: constant
actions, random ones held, square waves at the plant's resonances, energy pumping, and a searched sequence) from
several starts under the certified filter and the bare ECBF (``backup=None``), and samples the share of safe states
the certificate vouches for. ``--write-docs`` writes the tables into docs/custom_plant.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import sympy
from gymnasium import spaces

from agents.adversaries import battery, worst_sequence
from agents.report import command_line, format_table, table, write_block
from safe_envs import ControlAffinePlant, PlantEnv, SampledModel
from safe_envs.plant import ParametricDynamics
from safe_envs.validation import clipped_symmetric, validated_vector
from wrappers import ECBFSafetyWrapper


def _parametric_plant(name, symbols, drift, input_matrix, barrier, parameters: dict, **labels) -> ControlAffinePlant:
    """A plant whose f and g are written in symbols of its physical parameters (``parameters``: name -> value):
    the model at those values, with its parametric form for a declared model error."""
    theta = {key: sympy.Symbol(key, positive=True) for key in parameters}
    f, g = sympy.Matrix(drift(theta)), sympy.Matrix(input_matrix(theta))
    values = {theta[key]: sympy.nsimplify(value) for key, value in parameters.items()}
    return ControlAffinePlant(name, symbols, f.subs(values), g.subs(values), barrier, parameters=parameters,
                              parametric=ParametricDynamics(theta, f, g), **labels)


def van_der_pol_plant(mu: float = 1.0, gain: float = 1.0, limit: float = 1.5) -> ControlAffinePlant:
    """x'' = mu (1 - x^2) x' - x + gain u; x = (position, speed); the barrier limit - position. The parameters
    ``mu`` and ``gain`` are declared (``plant.parameters``) for a model error."""
    p, v = sympy.symbols("p v", real=True)
    return _parametric_plant("VanDerPol", (p, v), lambda t: [v, t["mu"] * (1 - p**2) * v - p],
                             lambda t: [0, t["gain"]], limit - p, {"mu": mu, "gain": gain},
                             state_units=("m", "m/s"), input_units=("m/s^2",))


def spring_chain_plant(limit: float = 1.0, stiffness: float = 1.0, hardening: float = 1.0, mass_1: float = 1.0,
                       mass_2: float = 1.0) -> ControlAffinePlant:
    """Two carts joined by a hardening spring, force k (d + a d^3) for a stretch d [m], the force u [N] on cart
    1; x = (p1, p2, v1, v2), the barrier limit - p2 (cart 2: relative degree 4). The parameters ``stiffness`` k
    [N/m], ``hardening`` a [1/m^2], ``mass_1`` and ``mass_2`` [kg] are declared for a model error."""
    p1, p2, v1, v2 = sympy.symbols("p1 p2 v1 v2", real=True)
    stretch = p1 - p2

    def drift(t):
        spring = t["stiffness"] * (stretch + t["hardening"] * stretch**3)
        return [v1, v2, -spring / t["mass_1"], spring / t["mass_2"]]

    return _parametric_plant("SpringChain", (p1, p2, v1, v2), drift, lambda t: [0, 0, 1 / t["mass_1"], 0],
                             limit - p2, {"stiffness": stiffness, "hardening": hardening, "mass_1": mass_1,
                                          "mass_2": mass_2}, state_units=("m", "m", "m/s", "m/s"),
                             input_units=("N",))


class SemiImplicitPlantEnv(PlantEnv):
    """A plant stepped by semi-implicit Euler in ``substeps`` steps a period, observed whole; it reveals its
    plant and ``sampled_model``, and no backup. The reward is -dt |x|^2 (regulation to the origin)."""

    metadata = {"render_modes": []}

    def __init__(self, plant, max_input: float, dt: float, substeps: int, start, horizon: float = 20.0,
                 render_mode=None):
        self.plant, self.dt, self.horizon, self.max_input = plant, dt, horizon, float(max_input)
        self._validated_timing(dt, horizon)
        self.terminate_on_violation, self.render_mode, self._render_every = False, render_mode, 1
        n = plant.n_states
        self.action_space = spaces.Box(-self.max_input, self.max_input, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.sampled_model = SampledModel("semi-implicit-euler", dt, substeps)
        self._step = self.sampled_model.stepper(plant)  # the formula compiled once, not at every step
        self._start = np.asarray(start, dtype=float)
        self.state, self.time = self._start.copy(), 0.0

    def _default_state(self) -> np.ndarray:
        return self._start.copy()

    def _validated_action(self, action) -> np.ndarray:
        return clipped_symmetric(validated_vector(action, 1, "action", allow_scalar=True), self.max_input)

    def _reward(self, u: np.ndarray) -> float:
        return -self.dt * float(self.state @ self.state)

    def _advance_from(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._step(state, u)


class VanDerPolEnv(SemiImplicitPlantEnv):
    """``VanDerPol-v0``; its keywords are the plant's parameters (a true plant off the nominal one)."""

    def __init__(self, render_mode=None, mu: float = 1.0, gain: float = 1.0):
        super().__init__(van_der_pol_plant(mu, gain), 1.0, 0.05, 5, [0.2, 0.0], render_mode=render_mode)


class SpringChainEnv(SemiImplicitPlantEnv):
    """``SpringChain-v0``; its keywords are the plant's parameters (a true plant off the nominal one)."""

    def __init__(self, render_mode=None, stiffness: float = 1.0, hardening: float = 1.0, mass_1: float = 1.0,
                 mass_2: float = 1.0):
        super().__init__(spring_chain_plant(1.0, stiffness, hardening, mass_1, mass_2), 1.0, 0.05, 5,
                         [0.0, 0.0, 0.0, 0.0], render_mode=render_mode)


PLANTS = {
    "VanDerPol-v0": {"entry": VanDerPolEnv, "poles": [-3.0, -3.3], "lower": None,
                     "starts": [(0.2, 0.0), (-1.0, 1.0), (1.0, 0.5), (0.0, -1.5)],
                     "error_starts": [(0.0, 0.0), (-0.12, -0.046), (0.064, 0.138), (0.082, -0.138)],
                     "box": ([-1.5, -2.0], [1.5, 2.0])},
    "SpringChain-v0": {"entry": SpringChainEnv, "poles": [-3.0, -3.3, -3.6, -3.9], "lower": None,
                       "starts": [(0.0, 0.0, 0.0, 0.0), (0.3, 0.2, 0.3, 0.2), (-0.5, -0.4, 0.0, 0.0)],
                       "error_starts": [(0.0, 0.0, 0.0, 0.0), (0.5, 0.5, 0.0, 0.0), (-0.5, -0.5, 0.0, 0.0)],
                       "box": ([-1.0, -1.0, -0.5, -0.5], [1.0, 1.0, 0.5, 0.5])},
}
for _id, _spec in PLANTS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_spec["entry"], max_episode_steps=None)


def safe_env(env_id: str, backup="auto") -> ECBFSafetyWrapper:
    """The environment behind the filter, with the lower limit as a second barrier where the plant has one."""
    spec = PLANTS[env_id]
    lower = spec["lower"]
    barriers = [None] if lower is None else [None, lambda x: x[0] - lower]
    return ECBFSafetyWrapper(gym.make(env_id), barrier=barriers, poles=[spec["poles"]] * len(barriers),
                             backup=backup)


def barrier_low(env, policy, start, steps: int) -> dict:
    """One episode from ``start``: the lowest barrier at any step (< 0: breached) and the backup's share."""
    obs, _ = env.reset(seed=0, options={"state": np.asarray(start, float)})
    policy.reset()
    lowest, backups, flagged = np.inf, 0, 0
    for k in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        x = env.unwrapped.state
        lowest = min(lowest, *(_barriers(env.unwrapped, x)))
        report = info.get("safety_filter") or {}
        backups += bool(report.get("backup"))
        flagged += bool(report.get("model_mismatch"))
        if terminated or truncated:
            break
    return {"lowest": lowest, "backup_share": backups / (k + 1), "flagged": flagged}


def _barriers(base, x) -> list[float]:
    # By name: gym's registry keeps the classes of the first import of this file, which need not be this one.
    spec = next(s for s in PLANTS.values() if type(base).__name__ == s["entry"].__name__)
    values = [base.plant.evaluate_barrier(x)]
    if spec["lower"] is not None:
        values.append(float(x[0]) - spec["lower"])
    return values


def measure(env_id: str, steps: int = 400, searched: int = 8, share_samples: int = 500) -> tuple[list, dict]:
    """The battery's rows (per filter and policy: episodes, breached, lowest barrier, backup's share) and the
    certified share of random safe states in the plant's box."""
    spec = PLANTS[env_id]
    rows = []
    for name, backup in (("certified (backup='auto')", "auto"), ("bare ECBF (backup=None)", None)):
        env = safe_env(env_id, backup)
        env.reset(seed=0)
        policies = battery(env)
        for policy_name, policy in policies.items():
            results = [barrier_low(env, policy, start, steps) for start in spec["starts"]]
            rows.append(_row(env_id, name, policy_name, results))
        worst = []
        for start in spec["starts"]:
            _, policy = worst_sequence(lambda: env, searched, 8, 25, steps, seed=1, start=np.asarray(start, float))
            worst.append(barrier_low(env, policy, start, steps))
        rows.append(_row(env_id, name, f"searched ({searched} sequences)", worst))
    certified_env = safe_env(env_id, "auto")
    rng = np.random.default_rng(0)
    low, high = (np.asarray(b, float) for b in spec["box"])
    states = rng.uniform(low, high, (share_samples, low.size))
    safe = [x for x in states if min(_barriers(certified_env.unwrapped, x)) > 1e-4]
    share = float(np.mean([certified_env.certified(x) for x in safe]))
    return rows, {"plant": env_id, "box": f"{spec['box'][0]} .. {spec['box'][1]}", "samples": len(safe),
                  "certified_share": share}


def _row(env_id, name, policy_name, results) -> dict:
    return {"plant": env_id, "filter": name, "policy": policy_name, "episodes": len(results),
            "breached": sum(r["lowest"] < 0 for r in results), "lowest": min(r["lowest"] for r in results),
            "backup_share": float(np.mean([r["backup_share"] for r in results]))}


COLUMNS = [("plant", "plant", "s"), ("filter", "filter", "s"), ("policy", "policy", "s"),
           ("episodes", "episodes", "d"), ("breached", "breached", "d"), ("lowest", "lowest barrier", ".3g"),
           ("backup_share", "backup's share", ".3f")]
SHARE_COLUMNS = [("plant", "plant", "s"), ("box", "sampled box", "s"), ("samples", "safe states", "d"),
                 ("certified_share", "certified share", ".3f")]


#: The adversaries of the model-error battery (of :func:`agents.adversaries.battery`).
ERROR_POLICIES = ("constant max", "constant min", "random held 100 ms", "energy pumping")


def model_error_rows(env_id: str, fraction: float, steps: int = 150) -> list[dict]:
    """Filters told the nominal plant and ``model_error=fraction`` (the robust certificate of
    :mod:`wrappers.interval_certificate`), beside the nominal certificate told nothing (with its mismatch monitor,
    and blind to the truth: ``MISMATCH_TOLERANCE = inf``), on true plants at the corners of the declared box (four
    of them where there are more),
    under the adversaries :data:`ERROR_POLICIES` from the starts ``error_starts`` (near the rest point, where the
    robust sets are). Per filter and truth: episodes, breached, lowest barrier, the backup's share, the steps
    flagged by the mismatch monitor, and the share of episodes whose start the filter certified."""
    import itertools

    spec = PLANTS[env_id]
    nominal = spec["entry"]().plant
    rows = []
    corners = list(itertools.product((-1.0, 1.0), repeat=len(nominal.parameters)))
    if len(corners) > 4:  # four corners of a larger box: all down, all up, and the two alternating
        count = len(nominal.parameters)
        corners = [(-1.0,) * count, (1.0,) * count, tuple((-1.0) ** k for k in range(count)),
                   tuple(-((-1.0) ** k) for k in range(count))]
    for signs in corners:
        truth = {name: value * (1 + s * fraction) for (name, value), s in zip(nominal.parameters.items(), signs)}
        label = ", ".join(f"{name} {'+' if s > 0 else '-'}" for name, s in zip(nominal.parameters, signs))
        for filter_name, declared in (("robust (model_error)", {"model_error": fraction}),
                                      ("nominal, monitored", {}), ("nominal, blind", None)):
            env = ECBFSafetyWrapper(gym.make(env_id, **truth), plant=nominal, poles=spec["poles"], backup="auto",
                                    **(declared or {}))  # the environment's own sampled model
            if declared is None:  # the nominal certificate blind to the truth: no mismatch is ever flagged
                env.backup_certificate.MISMATCH_TOLERANCE = np.inf
            env.reset(seed=0)
            policies = battery(env)
            results = []
            for policy_name in ERROR_POLICIES:
                for start in spec["error_starts"]:
                    results.append(barrier_low(env, policies[policy_name], start, steps))
                    results[-1]["start_certified"] = env.certified(np.asarray(start, float))
            rows.append({"plant": env_id, "F": fraction, "truth": label, "filter": filter_name,
                         "episodes": len(results), "breached": sum(r["lowest"] < 0 for r in results),
                         "lowest": min(r["lowest"] for r in results),
                         "backup_share": float(np.mean([r["backup_share"] for r in results])),
                         "flagged": sum(r["flagged"] for r in results),
                         "certified_starts": float(np.mean([r["start_certified"] for r in results]))})
    return rows


def model_error_share(env_id: str, fraction: float, samples: int = 100) -> dict:
    """The share of random safe states of the plant's box that the robust certificate (``model_error=fraction``)
    certifies, beside the nominal certificate's on the same states."""
    spec = PLANTS[env_id]
    nominal = spec["entry"]().plant
    filters = {name: ECBFSafetyWrapper(gym.make(env_id), poles=spec["poles"], backup="auto", **declared)
               for name, declared in (("robust", {"model_error": fraction}), ("nominal", {}))}
    rng = np.random.default_rng(0)
    low, high = (np.asarray(b, float) for b in spec["box"])
    states = [x for x in rng.uniform(low, high, (samples, low.size)) if nominal.evaluate_barrier(x) > 1e-4]
    shares = {name: float(np.mean([env.certified(x) for x in states])) for name, env in filters.items()}
    return {"plant": env_id, "F": fraction, "box": f"{spec['box'][0]} .. {spec['box'][1]}", "samples": len(states),
            "robust": shares["robust"], "nominal": shares["nominal"]}


ERROR_SHARE_COLUMNS = [("plant", "plant", "s"), ("F", "declared F", ".2f"), ("box", "sampled box", "s"),
                       ("samples", "safe states", "d"), ("robust", "certified share, robust", ".3f"),
                       ("nominal", "certified share, nominal", ".3f")]
ERROR_COLUMNS = [("plant", "plant", "s"), ("F", "declared F", ".2f"), ("truth", "truth (corner)", "s"),
                 ("filter", "filter", "s"), ("episodes", "episodes", "d"), ("breached", "breached", "d"),
                 ("lowest", "lowest barrier", ".3g"), ("backup_share", "backup's share", ".3f"),
                 ("flagged", "steps flagged", "d"), ("certified_starts", "starts certified", ".2f")]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", nargs="+", default=list(PLANTS), choices=list(PLANTS))
    parser.add_argument("--steps", type=int, default=400, help="steps per episode")
    parser.add_argument("--searched", type=int, default=8, help="sequences searched per start and filter")
    parser.add_argument("--share-samples", type=int, default=500, help="random states for the certified share")
    parser.add_argument("--write-docs", type=Path, nargs="?", const=Path("docs/custom_plant.md"), default=None,
                        help="write the tables into this page (default docs/custom_plant.md)")
    parser.add_argument("--model-error", nargs="+", default=None, metavar="PLANT=F",
                        help="instead: the declared model error battery (robust beside nominal), for each plant at "
                             "its fractions, e.g. VanDerPol-v0=0.05,0.2 SpringChain-v0=0.02")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.model_error is not None:
        rows, shares = [], []
        for item in args.model_error:
            env_id, _, fractions = item.partition("=")
            if env_id not in PLANTS or not fractions:
                parser.error(f"--model-error takes PLANT=F[,F...] with PLANT one of {list(PLANTS)}; got {item!r}")
            for fraction in fractions.split(","):
                rows += model_error_rows(env_id, float(fraction), args.steps)
                shares.append(model_error_share(env_id, float(fraction), args.share_samples))
        print(format_table(rows, ERROR_COLUMNS))
        print(format_table(shares, ERROR_SHARE_COLUMNS))
        if args.write_docs is not None:
            command = command_line("python examples/nonlinear_plants.py", sys.argv[1:] if argv is None else argv)
            write_block(args.write_docs, "nonlinear-model-error",
                        [table("", rows, ERROR_COLUMNS, style="text"),
                         table("Certified share", shares, ERROR_SHARE_COLUMNS)], command, time.perf_counter() - start)
        return rows, shares
    rows, shares = [], []
    for env_id in args.plants:
        plant_rows, share = measure(env_id, args.steps, args.searched, args.share_samples)
        rows += plant_rows
        shares.append(share)
    wall = time.perf_counter() - start
    print(format_table(rows, COLUMNS))
    print(format_table(shares, SHARE_COLUMNS))
    if args.write_docs is not None:
        command = command_line("python examples/nonlinear_plants.py", sys.argv[1:] if argv is None else argv)
        write_block(args.write_docs, "nonlinear-plants", [table("", rows, COLUMNS, style="text"),
                                                          table("Certified share", shares, SHARE_COLUMNS)],
                    command, wall)
    return rows, shares


if __name__ == "__main__":
    main()
