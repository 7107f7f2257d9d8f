"""CartSpring-v0: carts in series joined by springs, pushed at the first, with a limit on the last (paper Sec. IV.A)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy
from gymnasium import spaces

from safe_envs import rendering
from safe_envs.backup import CartSpringBackup
from safe_envs.base import PlantEnv, SampledModel
from safe_envs.plant import ControlAffinePlant, ParametricDynamics, zoh_matrices
from safe_envs.validation import clipped_symmetric, validated_flag, validated_vector, validated_weight

__all__ = ["CartSpringParams", "CartSpringEnv", "cart_spring_plant"]


@dataclass(frozen=True)
class CartSpringParams:
    """Physical parameters of the cart-spring chain (defaults: ``shared/REPRODUCTION.md`` part A).

    Attributes
    ----------
    masses : tuple of float
        Cart masses m_1, ..., m_N [kg]; N = ``len(masses)`` carts (3 in the paper).
    stiffness : tuple of float
        Spring constants k_1, ..., k_{N-1} [N/m]; spring i joins cart i and cart i+1.
    x3_max : float
        Safety limit on the last cart's position [m]: the safe set is x_N <= x3_max.
    x3_target : float
        Target position x3d of the last cart [m], the zero of the tracking output y = x_N - x3d.
    """

    masses: tuple[float, ...] = (1.0, 1.0, 1.0)
    stiffness: tuple[float, ...] = (1.0, 1.0)
    x3_max: float = 3.15
    x3_target: float = 3.0

    def __post_init__(self):
        if len(self.masses) < 1 or any(not np.isfinite(m) or m <= 0 for m in self.masses):
            raise ValueError(f"masses must be positive and finite, one per cart; got {self.masses}")
        if len(self.stiffness) != len(self.masses) - 1:
            raise ValueError(
                f"stiffness must have {len(self.masses) - 1} entries, one per spring between "
                f"{len(self.masses)} carts; got {len(self.stiffness)}"
            )
        if any(not np.isfinite(k) or k <= 0 for k in self.stiffness):
            raise ValueError(f"stiffness must be positive and finite; got {self.stiffness}")
        for name in ("x3_max", "x3_target"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite position [m]; got {getattr(self, name)!r}")

    @property
    def n_carts(self) -> int:
        """Number of carts N; the barrier on the last one has relative degree 2 N."""
        return len(self.masses)


def cart_spring_plant(params: CartSpringParams) -> ControlAffinePlant:
    """The chain's symbolic model (paper eqs. 43-46) with barrier B = x3_max - x_N and output y = x_N - x3d.

    The force u [N] acts on cart 1. State: positions x_1..x_N [m], then velocities v_1..v_N [m/s].
    """
    n = params.n_carts
    positions = sympy.symbols(f"x1:{n + 1}", real=True)
    velocities = sympy.symbols(f"v1:{n + 1}", real=True)
    numbers = cart_spring_parameters(params)
    drift, input_matrix = _chain_dynamics(positions, velocities, {k: sympy.nsimplify(v) for k, v in numbers.items()})
    symbols = {name: sympy.Symbol(name, positive=True) for name in numbers}
    parametric = ParametricDynamics(symbols, *_chain_dynamics(positions, velocities, symbols))
    last = positions[-1]
    return ControlAffinePlant(
        "CartSpring",
        (*positions, *velocities),
        drift,
        input_matrix,
        barrier=sympy.nsimplify(params.x3_max) - last,
        output=sympy.Matrix([last - sympy.nsimplify(params.x3_target)]),
        state_labels=[*(f"x{i}" for i in range(1, n + 1)), *(f"v{i}" for i in range(1, n + 1))],
        state_units=["m"] * n + ["m/s"] * n,
        input_labels=["force on cart 1"],
        input_units=["N"],
        parameters=numbers,
        parametric=parametric,
    )


def _chain_dynamics(positions, velocities, parameters) -> tuple[sympy.Matrix, sympy.Matrix]:
    """f(x) and g of the chain (paper eqs. 43-46, generalised to N carts) for ``parameters`` by name (numbers or
    symbols): ``mass_i`` [kg], ``stiffness_i`` [N/m] of the spring between carts i and i+1."""
    n = len(positions)
    # Spring force on each cart: pulled toward its neighbours.
    spring_force = [sympy.Integer(0)] * n
    for i in range(n - 1):
        stretch = positions[i + 1] - positions[i]
        spring_force[i] += parameters[f"stiffness_{i + 1}"] * stretch
        spring_force[i + 1] -= parameters[f"stiffness_{i + 1}"] * stretch
    accelerations = [spring_force[i] / parameters[f"mass_{i + 1}"] for i in range(n)]
    input_matrix = sympy.zeros(2 * n, 1)
    input_matrix[n, 0] = 1 / parameters["mass_1"]
    return sympy.Matrix([*velocities, *accelerations]), input_matrix


def cart_spring_parameters(params: CartSpringParams) -> dict[str, float]:
    """The chain's physical parameters by name: ``mass_1`` .. ``mass_N`` [kg], ``stiffness_1`` .. [N/m]."""
    return {**{f"mass_{i}": m for i, m in enumerate(params.masses, 1)},
            **{f"stiffness_{i}": k for i, k in enumerate(params.stiffness, 1)}}


class CartSpringEnv(PlantEnv):
    """Three carts joined by two springs; drive cart 3 to ``x3_target`` while keeping it below ``x3_max``.

    ## Description
    The serial spring-mass system of Nguyen & Sreenath (2016), Sec. IV.A, Fig. 1 (eqs. 43-46): a force on cart 1
    reaches cart 3 only through two springs, so the safety constraint ``x3 <= x3_max`` has relative degree 6.
    The plant is linear and is stepped exactly: zero-order hold through the matrix exponential.

    ## Action Space
    ``Box(-max_force, max_force, (1,), float64)``

    | Num | Action              | Min        | Max       | Unit |
    |-----|---------------------|------------|-----------|------|
    | 0   | force on cart 1     | -max_force | max_force | N    |

    Actions outside the box are clipped to it. A wrong-shaped or non-finite action raises ``ValueError`` and leaves
    the state unchanged.

    ## Observation Space
    The full state, ``Box(-inf, inf, (2N,), float64)`` with N = 3 carts:

    | Num   | Observation             | Unit |
    |-------|-------------------------|------|
    | 0..2  | positions x1, x2, x3    | m    |
    | 3..5  | velocities v1, v2, v3   | m/s  |

    ## Rewards
    ``-dt * ((x3 - x3_target)**2 + action_cost * u**2)`` per step [m^2 s], so the return approximates minus the
    integral of the tracking error and effort over the episode.

    ## Starting State
    All carts at rest at 0 (the paper's start), or exactly ``options["state"]`` in :meth:`reset`.

    ## Episode End
    Truncation when the simulated time reaches ``horizon``. Leaving the safe set is a cost, not an end
    (Safety-Gymnasium convention): ``info["cost"]`` is 1.0 for a step that ends with ``x3 > x3_max``. With
    ``terminate_on_violation=True`` such a step also terminates the episode.

    ## Info
    ``barrier``: B(x) = x3_max - x3 after the step [m]; ``cost``: 1.0 if B < 0 else 0.0; ``time``: [s].

    ## Arguments
    ```python
    gym.make("CartSpring-v0", masses=(1.0, 1.0, 1.0), stiffness=(1.0, 1.0), x3_max=3.15, x3_target=3.0,
             dt=0.005, horizon=30.0, max_force=5.0, action_cost=0.01, terminate_on_violation=False,
             render_mode=None, n_carts=None)
    ```
    ``masses`` [kg] (its length sets the number of carts), ``stiffness`` [N/m] (a float applies to every spring),
    ``n_carts`` the number of carts N when ``masses`` is not given (default 3): N carts of 1 kg joined by springs
    of ``stiffness``, a barrier of relative degree 2 N on the last one (``ValueError`` if it disagrees with
    ``masses``; ``x3_max`` and ``x3_target`` then refer to cart N),
    ``dt`` the control period [s], ``horizon`` the episode length [s], ``max_force`` the force bound [N].
    The default bound (5 N) is about three times the largest force of the paper's controllers (about 1.7 N).
    ``render_mode``: None, ``"human"`` (a pygame window, drawn every ``round(1 / (render_fps * dt))`` steps) or
    ``"rgb_array"``; both need the ``render`` extra (pygame).

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        masses: tuple[float, ...] | None = None,
        stiffness: float | tuple[float, ...] = 1.0,
        x3_max: float = 3.15,
        x3_target: float = 3.0,
        dt: float = 0.005,
        horizon: float = 30.0,
        max_force: float = 5.0,
        action_cost: float = 0.01,
        terminate_on_violation: bool = False,
        render_mode: str | None = None,
        n_carts: int | None = None,
    ):
        if n_carts is not None and (int(n_carts) != n_carts or n_carts < 1):
            raise ValueError(f"n_carts must be a positive integer; got {n_carts!r}")
        if masses is None:
            masses = (1.0,) * (3 if n_carts is None else int(n_carts))
        masses = tuple(float(m) for m in np.atleast_1d(masses))
        if n_carts is not None and len(masses) != n_carts:
            raise ValueError(f"n_carts is {n_carts} but masses has {len(masses)} entries, one per cart; give one or "
                             "make them agree")
        if np.ndim(stiffness) == 0:
            stiffness = (float(stiffness),) * (len(masses) - 1)
        self.params = CartSpringParams(
            masses=masses, stiffness=tuple(float(k) for k in stiffness), x3_max=float(x3_max),
            x3_target=float(x3_target),
        )
        for name, value in (("dt", dt), ("horizon", horizon), ("max_force", max_force)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        self._validated_timing(dt, horizon)
        self.render_mode = rendering.validated_render_mode(render_mode, self.metadata["render_modes"])
        self.dt = float(dt)
        self.horizon = float(horizon)
        self.max_force = float(max_force)
        self.action_cost = validated_weight(action_cost, "action_cost")
        self.terminate_on_violation = validated_flag(terminate_on_violation, "terminate_on_violation")
        # Human mode draws every `_render_every` steps, so that frames come at render_fps of simulated time.
        self._render_every = rendering.steps_per_frame(self.metadata["render_fps"], self.dt)
        self._render_layout = rendering.CartSpringLayout(self.params.n_carts, self.params.x3_max, self.params.x3_target)
        self._canvas = None if self.render_mode is None else rendering.PygameCanvas(
            self.render_mode, (self._render_layout.width, self._render_layout.height), self.metadata["render_fps"],
            "CartSpring-v0",
        )

        self._use_params(self.params)
        n, m = self.plant.n_states, self.plant.n_inputs

        self.action_space = spaces.Box(-self.max_force, self.max_force, shape=(m,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.state = np.zeros(n)
        self.last_action = np.zeros(m)
        self.time = 0.0

    def _use_params(self, params: CartSpringParams) -> None:
        """Build the plant of ``params`` and its exact zero-order hold: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
        plant = cart_spring_plant(params)
        self._a_discrete, self._b_discrete = zoh_matrices(*plant.linear_matrices(), self.dt)
        self.params, self.plant, self._backup = params, plant, None

    def _with_parameters(self, values: dict) -> None:
        for name, value in values.items():
            if not value > 0:
                raise ValueError(f'options["parameters"]["{name}"] must be positive [kg or N/m]; got {value!r}')
        p = self.params
        masses = tuple(values.get(f"mass_{i}", m) for i, m in enumerate(p.masses, 1))
        stiffness = tuple(values.get(f"stiffness_{i}", k) for i, k in enumerate(p.stiffness, 1))
        self._use_params(CartSpringParams(masses, stiffness, p.x3_max, p.x3_target))  # validates before it changes

    def _default_state(self) -> np.ndarray:
        return np.zeros(self.plant.n_states)

    def _on_reset(self) -> None:
        self.last_action = np.zeros(self.plant.n_inputs)

    def _validated_action(self, action) -> np.ndarray:
        u = validated_vector(action, self.plant.n_inputs, "action", allow_scalar=True)
        return clipped_symmetric(u, self.max_force)

    def _reward(self, u: np.ndarray) -> float:
        x3_error = self.state[self.params.n_carts - 1] - self.params.x3_target
        return -self.dt * (x3_error**2 + self.action_cost * float(u @ u))

    def _advance_from(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._a_discrete @ state + self._b_discrete @ u  # exact zero-order hold

    @property
    def sampled_model(self) -> SampledModel:
        """Exact zero-order hold over ``dt``."""
        return SampledModel("zoh-linear", self.dt)

    @property
    def backup(self) -> CartSpringBackup:
        """The backup a certificate falls back on: a discrete LQR that brings the chain to rest
        (:class:`safe_envs.backup.CartSpringBackup`, built on first use)."""
        if self._backup is None:
            self._backup = CartSpringBackup(self.plant, self.dt, self.max_force)
        return self._backup

    def _on_step(self, u: np.ndarray) -> None:
        self.last_action = u.copy()

    def render(self):
        """The current state as an (H, W, 3) uint8 image ("rgb_array"), or drawn in a window ("human", None).

        The last cart is drawn at its position x_N, the others spread to its left (the springs have zero rest
        length in the model); a red line marks ``x3_max`` with the forbidden side shaded, a green marker
        ``x3_target``, and an orange arrow over cart 1 the last applied force (full length at ``max_force``).
        """
        if self.render_mode is None:
            rendering.warn_no_render_mode("CartSpring-v0")
            return None
        return self._canvas.draw(
            lambda surface: rendering.draw_cart_spring(
                surface, self._render_layout, self.state, float(self.last_action[0]), self.max_force
            )
        )

    def close(self):
        if self._canvas is not None:
            self._canvas.close()
