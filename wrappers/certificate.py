"""The backup certificate: the ECBF QP proposes, a verified backup trajectory decides (gatekeeper / model predictive
shielding: Agrawal, Chen and Panagou 2022; backup CBFs: Gurriet et al. 2018-2020, Chen et al. 2021).

At state x_k the QP's answer u_k is applied only if the trajectory that follows it is certified: the next state
x_{k+1} = Phi(x_k, u_k) by the environment's own integrator (exact zero-order hold on CartSpring-v0, its RK4 on
ElasticTwoLink-v0), then the backup law u = pi(x, a) applied every control period, for at most ``horizon``
seconds, keeps every barrier >= ``margin`` at every sample and enters the backup set S(a) = {V(x, a) <= c(a)},
which is invariant under the backup and lies inside every barrier's safe set (:mod:`safe_envs.backup`). If it is
not certified, the backup action of the plan certified at the step before, pi(x_k, a_{k-1}), is applied instead: on
the model that plan's trajectory continues from x_k, so it stays certified by induction and no new rollout is
needed. With ``blend_steps`` > 0 the certificate first searches, by bisection, the segment from that backup action
to the QP's answer for the action nearest the answer whose trajectory is certified, and applies it: where the
backup alone alternates between braking and the answer, one steady override (docs/safety.md measures it), for one
rollout per bisection step on the periods where the answer is rejected. From a certified start, whatever the
nominal actions, every sample stays in the safe set with ``margin`` to spare (on the model); ``margin`` also covers
the motion between samples (see :class:`BackupCertificate`), or ``check_between_samples`` certifies it.

The rollout is the hot path (up to horizon / dt closed-loop steps per control period), so it is compiled: the
plant's dynamics, the backup law, V, c(a), the anchor and the barriers are printed from sympy into one Python
module of numba functions, written to a cache directory keyed by the hash of its source, so that numba's own cache
makes later processes skip the compilation (``ECBF_CACHE_DIR`` sets the directory; default
``~/.cache/ecbf-safe-control``). The rollout stops as soon as it enters the backup set.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy
from sympy.printing.pycode import PythonCodePrinter

from safe_envs.backup import BackupController
from safe_envs.base import SampledModel
from safe_envs.plant import ControlAffinePlant, zoh_matrices
from wrappers.lie_derivatives import lie_derivatives

__all__ = ["BackupCertificate", "BackupDecision", "BackupWarning", "CERTIFIED", "BREACHED", "HORIZON_EXCEEDED"]

CERTIFIED, HORIZON_EXCEEDED, BREACHED = 1, 0, -1  # rollout outcomes of the compiled kernel
# numpy's error model: a division by zero gives inf or nan, which every check of the kernel counts as unsafe, rather
# than raising from inside a rollout; without Python's checks the arm's rollout step is about twice as fast
# (benchmarks/rollout_compilers.py). Not fastmath: it would let the compiler assume no nan and drop those checks.
_JIT = "@njit(cache=True, nogil=True, error_model='numpy')"


class BackupWarning(UserWarning):
    """A state has no certified backup trajectory, or the backup misbehaved: safety is no longer guaranteed."""


@dataclass(frozen=True)
class BackupDecision:
    """What the certificate decided at one control period.

    Attributes
    ----------
    u : ndarray, shape (m,)
        The action to apply: the proposal when certified, else the backup action (always finite).
    backup : bool
        The backup action replaced the proposal.
    certified : bool
        The applied action has a certified backup trajectory behind it (False only from uncertified states).
    backup_invalid : bool
        The backup action was not finite; the proposal was applied instead.
    rollout_steps : int
        Closed-loop steps the rollout of the proposal took (0: the next state was already in the backup set).
    proposal_share : float
        Where ``u`` lies on the segment from the backup action (0) to the proposal (1): 1 when the proposal was
        applied, 0 when the backup action was, in between for a certified blend (``blend_steps`` > 0).
    """

    u: np.ndarray
    backup: bool
    certified: bool
    backup_invalid: bool
    rollout_steps: int
    proposal_share: float = 1.0


class _Printer(PythonCodePrinter):
    """Scalar code for numba: math functions, builtin min/max."""

    def _print_Max(self, expr):
        return self._nested("max", expr.args)

    def _print_Min(self, expr):
        return self._nested("min", expr.args)

    def _nested(self, name, args):
        printed = [self._print(a) for a in args]
        out = printed[0]
        for other in printed[1:]:
            out = f"{name}({out}, {other})"
        return out

    def _print_Infinity(self, expr):
        return "math.inf"

    def _print_NegativeInfinity(self, expr):
        return "-math.inf"


def _function(name: str, arguments: Sequence[tuple[str, Sequence[sympy.Symbol]]], outputs: Sequence, scalar: bool):
    """The source of numba functions of array arguments: ``name`` returning a float when ``scalar``; else
    ``name_into(..., out)`` writing the outputs into ``out`` and ``name(...)`` returning a new array."""
    printer = _Printer({"fully_qualified_modules": True, "inline": True})
    lines = [_JIT, f"def {name}({', '.join(a for a, _ in arguments)}):"]
    renames = {}
    for array, symbols in arguments:
        for index, symbol in enumerate(symbols):
            local = f"{array}_{index}"
            renames[symbol] = sympy.Symbol(local, real=True)
            lines.append(f"    {local} = {array}[{index}]")
    expressions = [sympy.sympify(e).xreplace(renames) for e in outputs]
    replacements, reduced = sympy.cse(expressions, symbols=sympy.numbered_symbols("t_"))
    for symbol, value in replacements:
        lines.append(f"    {symbol} = {printer.doprint(value)}")
    if scalar:
        lines.append(f"    return float({printer.doprint(reduced[0])})")
    else:
        for index, value in enumerate(reduced):
            lines.append(f"    out[{index}] = {printer.doprint(value)}")
    source = "\n".join(lines)
    if scalar:
        return source
    # f_into(..., out) writes its result in place (no allocation in the rollout loop); f(...) allocates.
    header = f"def {name}({', '.join(a for a, _ in arguments)}):"
    into = source.replace(header, f"def {name}_into({', '.join(a for a, _ in arguments)}, out):")
    wrapper = "\n".join([
        _JIT, header, f"    out = np.empty({len(reduced)})",
        f"    {name}_into({', '.join(a for a, _ in arguments)}, out)", "    return out"])
    return into + "\n\n" + wrapper


_KERNEL = '''

@njit(cache=True, nogil=True, error_model='numpy')
def saturate_into(z, centre, half, fraction):
    """safe_envs.backup.soft_saturation, in place."""
    for i in range(z.shape[0]):
        if math.isfinite(half[i]):
            e = z[i] - centre[i]
            knee = fraction * half[i]
            if abs(e) > knee:
                outer = knee + (half[i] - knee) * math.tanh((abs(e) - knee) / (half[i] - knee))
                e = outer if e > 0 else -outer
            z[i] = centre[i] + e


@njit(cache=True, nogil=True, error_model='numpy')
def backup_law_into(x, a, c, out):
    """The backup's law on its set S(a, c) = {V <= c}, its braking law outside."""
    if lyapunov(x, a) <= c:
        law_into(x, a, out)
    else:
        brake_into(x, a, out)


@njit(cache=True, nogil=True, error_model='numpy')
def saturated_law(x, a, centre, half, fraction):
    """The backup action at x for anchor a, through safe_envs.backup.soft_saturation."""
    z = np.empty(centre.shape[0])
    backup_law_into(x, a, level(a), z)
    saturate_into(z, centre, half, fraction)
    return z


@njit(cache=True, nogil=True, error_model='numpy')
def hermite_minimum(b0, r0, b1, r1):
    """The least value over one control period of the cubic Hermite interpolant of a barrier through its values b0,
    b1 and rates r0, r1 [per s] at the period's ends (nan if any is not finite)."""
    if not (math.isfinite(b0) and math.isfinite(b1) and math.isfinite(r0) and math.isfinite(r1)):
        return math.nan
    d0, d1 = DT * r0, DT * r1
    # H(s) = b0 + d0 s + c2 s^2 + c3 s^3 on s in [0, 1]
    c2 = 3.0 * (b1 - b0) - 2.0 * d0 - d1
    c3 = 2.0 * (b0 - b1) + d0 + d1
    lowest = min(b0, b1)
    qa, qb, qc = 3.0 * c3, 2.0 * c2, d0  # H'(s) = qa s^2 + qb s + qc
    if qa == 0.0:
        roots = (-qc / qb if qb != 0.0 else -1.0, -1.0)
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            roots = (-1.0, -1.0)
        else:
            root = math.sqrt(disc)
            roots = ((-qb - root) / (2.0 * qa), (-qb + root) / (2.0 * qa))
    for s in roots:
        if 0.0 < s < 1.0:
            lowest = min(lowest, b0 + s * (d0 + s * (c2 + s * c3)))
    return lowest


@njit(cache=True, nogil=True, error_model='numpy')
def interval_clear(x, nxt, u, b0, b1, r0, r1):
    """Whether every barrier's Hermite interpolant over the period from x to nxt under u stays >= 0 (b0, b1: the
    barriers at x and nxt, given; r0, r1: scratch for their rates)."""
    rates_into(x, u, r0)
    rates_into(nxt, u, r1)
    for i in range(b0.shape[0]):
        if not (hermite_minimum(b0[i], r0[i], b1[i], r1[i]) >= 0.0):
            return False
    return True


@njit(cache=True, nogil=True, error_model='numpy')
def rollout_with(x0, a, c, margins, max_steps, centre, half, fraction, between, x, nxt, work, u, b):
    """(outcome, steps) of the backup from x0 for anchor a: CERTIFIED (1) once V <= c with every barrier >= its
    margin at every sample so far (and, with ``between``, every interpolant between samples >= 0), BREACHED (-1) at
    the first sample below a margin (nan counts) or period whose interpolant dips below 0, else HORIZON_EXCEEDED
    (0). x, nxt, work, u and b (shape (4, number of barriers)) are scratch arrays (reused across a batch)."""
    x[:] = x0
    here, there, r0, r1 = b[0], b[1], b[2], b[3]
    barriers_into(x, here)
    for j in range(max_steps + 1):
        for i in range(here.shape[0]):
            if not (here[i] >= margins[i]):
                return -1, j
        if lyapunov(x, a) <= c:
            return 1, j
        if j == max_steps:
            break
        brake_into(x, a, u)  # V > c here: the braking law
        saturate_into(u, centre, half, fraction)
        step_into(x, u, nxt, work)
        barriers_into(nxt, there)
        if between and not interval_clear(x, nxt, u, here, there, r0, r1):
            return -1, j + 1
        x, nxt = nxt, x
        here, there = there, here
    return 0, max_steps


@njit(cache=True, nogil=True, error_model='numpy')
def rollout(x0, a, c, margins, max_steps, centre, half, fraction, between):
    """rollout_with, with its own scratch arrays."""
    n = x0.shape[0]
    return rollout_with(x0, a, c, margins, max_steps, centre, half, fraction, between, np.empty(n), np.empty(n),
                        np.empty((5, n)), np.empty(centre.shape[0]), np.empty((4, margins.shape[0])))


@njit(cache=True, nogil=True, error_model='numpy')
def certify_state_with(x0, margins, max_steps, centre, half, fraction, between, candidates, a, x, nxt, work, u, b):
    """(outcome, steps) of a plan that starts at x0 itself, its anchor written into a: the first candidate anchor
    whose rollout is certified (steps summed over the candidates tried), else the first candidate."""
    anchors_into(x0, candidates)
    total = 0
    outcome = 0
    for k in range(N_CANDIDATES):
        for i in range(N_ANCHOR):
            a[i] = candidates[k * N_ANCHOR + i]
        outcome, steps = rollout_with(x0, a, level(a), margins, max_steps, centre, half, fraction, between, x, nxt,
                                      work, u, b)
        total += steps
        if outcome == 1:
            return outcome, total
    for i in range(N_ANCHOR):
        a[i] = candidates[i]
    return outcome, total


@njit(cache=True, nogil=True, error_model='numpy')
def certify_state(x, margins, max_steps, centre, half, fraction, between):
    """(outcome, steps, anchor) of a plan that starts at x itself."""
    n = x.shape[0]
    a = np.empty(N_ANCHOR)
    outcome, steps = certify_state_with(x, margins, max_steps, centre, half, fraction, between,
                                        np.empty(N_ANCHOR * N_CANDIDATES), a, np.empty(n), np.empty(n),
                                        np.empty((5, n)), np.empty(centre.shape[0]), np.empty((4, margins.shape[0])))
    return outcome, steps, a


@njit(cache=True, nogil=True, error_model='numpy')
def first_period_clear(x, u, start, b):
    """Whether the period from x to start = step(x, u) keeps every barrier's interpolant >= 0 (b: (4, nb) scratch)."""
    barriers_into(x, b[0])
    barriers_into(start, b[1])
    return interval_clear(x, start, u, b[0], b[1], b[2], b[3])


@njit(cache=True, nogil=True, error_model='numpy')
def certify_action(x, u, margins, max_steps, centre, half, fraction, between):
    """(outcome, steps, anchor) of the plan that applies u at x, then the backup from the next state."""
    start = step(x, u)
    if between and not first_period_clear(x, u, start, np.empty((4, margins.shape[0]))):
        return -1, 0, anchors(start)[:N_ANCHOR].copy()
    return certify_state(start, margins, max_steps, centre, half, fraction, between)


@njit(cache=True, nogil=True, error_model='numpy')
def certify_actions(states, actions, margins, max_steps, centre, half, fraction, between):
    """certify_action for each row of states and actions, with one set of scratch arrays."""
    count, n = states.shape
    outcomes = np.empty(count, dtype=np.int64)
    steps = np.empty(count, dtype=np.int64)
    anchors = np.empty((count, N_ANCHOR))
    candidates = np.empty(N_ANCHOR * N_CANDIDATES)
    start, x, nxt, work = np.empty(n), np.empty(n), np.empty(n), np.empty((5, n))
    u, b = np.empty(centre.shape[0]), np.empty((4, margins.shape[0]))
    for k in range(count):
        step_into(states[k], actions[k], start, work)
        if between and not first_period_clear(states[k], actions[k], start, b):
            outcomes[k], steps[k] = -1, 0
            anchors_into(start, candidates)
            anchors[k] = candidates[:N_ANCHOR]
            continue
        outcomes[k], steps[k] = certify_state_with(start, margins, max_steps, centre, half, fraction, between,
                                                   candidates, anchors[k], x, nxt, work, u, b)
    return outcomes, steps, anchors


@njit(cache=True, nogil=True, error_model='numpy')
def plan_barriers(x, u, a, centre, half, fraction, out):
    """The barriers at every sample of the plan that applies u at x, then the backup for anchor a (its braking law
    outside S(a), its law inside) every period: out, shape (periods + 1, number of barriers), row 0 after u."""
    n = x.shape[0]
    y, nxt, work, v = np.empty(n), np.empty(n), np.empty((5, n)), np.empty(centre.shape[0])
    step_into(x, u, y, work)
    c = level(a)
    barriers_into(y, out[0])
    for j in range(out.shape[0] - 1):
        backup_law_into(y, a, c, v)
        saturate_into(v, centre, half, fraction)
        step_into(y, v, nxt, work)
        barriers_into(nxt, out[j + 1])
        y, nxt = nxt, y


@njit(cache=True, nogil=True, error_model='numpy')
def backup_actions(states, anchors, centre, half, fraction):
    """The saturated backup action for each row of states and anchors."""
    out = np.empty((states.shape[0], centre.shape[0]))
    for k in range(states.shape[0]):
        out[k] = saturated_law(states[k], anchors[k], centre, half, fraction)
    return out
'''


def _step_source(plant: ControlAffinePlant, sampled: SampledModel) -> str:
    """``step_into(x, u, out, work)``: the environment's integrator over one control period, in numba (``work`` a
    (5, n) scratch array), and ``step(x, u)`` returning a new array."""
    n, m = plant.n_states, plant.n_inputs
    allocating = "\n".join([
        _JIT,
        "def step(x, u):",
        f"    out = np.empty({n})",
        f"    step_into(x, u, out, np.empty((5, {n})))",
        "    return out",
    ])
    if sampled.kind == "zoh-linear":
        a, b = zoh_matrices(*plant.linear_matrices(), sampled.dt)
        return "\n".join([
            f"_AD = np.array({np.asarray(a).tolist()!r})",
            f"_BD = np.array({np.asarray(b).tolist()!r})",
            "",
            _JIT,
            "def step_into(x, u, out, work):",
            f"    for i in range({n}):",
            "        acc = 0.0",
            f"        for j in range({n}):",
            "            acc += _AD[i, j] * x[j]",
            f"        for j in range({m}):",
            "            acc += _BD[i, j] * u[j]",
            "        out[i] = acc",
            "", allocating,
        ])
    if sampled.kind == "rk4":
        inputs = sympy.symbols(f"_u0:{m}", real=True)
        closed = plant.drift + plant.input_matrix * sympy.Matrix(inputs)
        h = float(sampled.dt) / int(sampled.substeps)
        dynamics = _function("dynamics", [("x", plant.state_symbols), ("u", inputs)], list(closed), scalar=False)
        # The same arithmetic, entry by entry, as ControlAffinePlant.rk4_step.
        return dynamics + "\n\n" + "\n".join([
            _JIT,
            "def step_into(x, u, out, work):",
            f"    h = {h!r}",
            "    k1, k2, k3, k4, y = work[0], work[1], work[2], work[3], work[4]",
            f"    for i in range({n}):",
            "        out[i] = x[i]",
            f"    for _ in range({int(sampled.substeps)}):",
            "        dynamics_into(out, u, k1)",
            f"        for i in range({n}):",
            "            y[i] = out[i] + 0.5 * h * k1[i]",
            "        dynamics_into(y, u, k2)",
            f"        for i in range({n}):",
            "            y[i] = out[i] + 0.5 * h * k2[i]",
            "        dynamics_into(y, u, k3)",
            f"        for i in range({n}):",
            "            y[i] = out[i] + h * k3[i]",
            "        dynamics_into(y, u, k4)",
            f"        for i in range({n}):",
            "            out[i] = out[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])",
            "", allocating,
        ])
    raise ValueError(f"sampled_model.kind must be 'zoh-linear' or 'rk4'; got {sampled.kind!r}")


def _cache_directory() -> str:
    """Where the generated modules (and numba's cache beside them) live; a temporary directory if unwritable."""
    directory = os.environ.get("ECBF_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache",
                                                                  "ecbf-safe-control")
    try:
        os.makedirs(directory, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=directory, delete=True)
        probe.close()
        return directory
    except OSError:
        return tempfile.mkdtemp(prefix="ecbf-safe-control-")


_MODULES: dict[str, object] = {}  # per process: generated source hash -> compiled module


def _compiled_module(source: str):
    """Import (compiling on first use, or loading numba's cache) the generated module of ``source``."""
    key = hashlib.sha256(source.encode()).hexdigest()[:20]
    if key in _MODULES:
        return _MODULES[key]
    path = os.path.join(_cache_directory(), f"certificate_{key}.py")
    if not os.path.exists(path):
        temporary = f"{path}.{os.getpid()}.tmp"
        with open(temporary, "w") as handle:
            handle.write(source)
        os.replace(temporary, path)  # atomic: concurrent processes never import a half-written file
    name = f"_ecbf_certificate_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _MODULES[key] = module
    return module


class BackupCertificate:
    """Decide each control period whether a proposed action may be applied: the gatekeeper of the safety filter.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model the certificate predicts with (the filter's model).
    sampled_model : safe_envs.SampledModel
        How the environment steps it (``env.unwrapped.sampled_model``).
    backup : safe_envs.backup.BackupController
        The backup law and its invariant sets (``env.unwrapped.backup`` by default in the wrapper).
    barriers : sequence of sympy.Expr
        Every barrier B_i(x) the trajectory must keep >= ``margin``.
    u_min, u_max : array_like, shape (m,)
        The action bounds; the backup law is saturated into them.
    horizon : float, optional
        Longest backup rollout [s] (default ``backup.horizon``). A proposal whose rollout has not entered the backup
        set by then is not certified.
    margin : float or sequence of float
        Each barrier must be at least this at every sample of a certified trajectory [barrier units], default
        1e-4. Between samples a barrier of relative degree >= 2 dips below the chord between two samples by at
        most |B''| dt^2 / 8, so the margin covers the motion between samples when |B''| <= 8 margin / dt^2 on the
        trajectory (CartSpring-v0: |x3''| <= 32 m/s^2; ElasticTwoLink-v0: |p2y''| <= 3200 m/s^2).
    blend_steps : int, optional
        When the proposal is not certified, the bisection steps searched on the segment from the backup action u_b
        to the proposal u_p (default 0: apply u_b). Step j tries u_b + s (u_p - u_b) at the midpoint s of the
        current bracket [lo, hi], starting from [0, 1]; a certified try raises lo, a rejected one lowers hi. The
        action at the last certified s is applied, u_b when none was. Every applied action has a certified
        trajectory of its own, so the guarantee is unchanged (the box of the bounds is convex, so every blend
        is within them). Each step costs one rollout, on the periods where the proposal was rejected.
    check_between_samples : bool, optional
        Also certify every control period of the trajectory between its samples (default False): the cubic
        Hermite interpolant of each barrier through its values and its rates dB/dt = grad B (f + g u) at the
        period's two ends must stay >= 0 over the period. B differs from that interpolant by at most
        max |B''''| dt^4 / 384 over a period of dt (1.6e-16 s^4 |p2y''''| on ElasticTwoLink-v0, 1.6e-12 s^4
        |x3''''| on CartSpring-v0), which replaces the margin's assumption on |B''|. It costs two rate
        evaluations per sample.

    Notes
    -----
    Guarantee (on the model, with the bounds as given): if the state after ``reset`` is certified, every state at
    a control instant keeps every B_i >= margin, whatever the proposals. It does not cover model error (the
    environment differing from ``plant``): that needs a robust rollout (reachable tubes, or a margin grown with
    the horizon by the error's Lipschitz bound).
    """

    def __init__(self, plant: ControlAffinePlant, sampled_model: SampledModel, backup: BackupController, barriers,
                 u_min, u_max, horizon: float | None = None, margin: float | Sequence[float] = 1e-4,
                 blend_steps: int = 0, check_between_samples: bool = False):
        if not isinstance(backup, BackupController):
            raise TypeError(f"backup must be a safe_envs.backup.BackupController (a law and its invariant sets) or "
                            f"None; got {type(backup).__name__}")
        self.plant, self.sampled_model, self.backup = plant, sampled_model, backup
        self.barriers = [sympy.sympify(b) for b in barriers]
        margins = list(margin) if isinstance(margin, (list, tuple, np.ndarray)) else [margin] * len(self.barriers)
        if len(margins) != len(self.barriers) or not all(np.isfinite(m) and m >= 0 for m in margins):
            raise ValueError(f"margin must be one non-negative number or one per barrier ({len(self.barriers)}); "
                             f"got {margin!r}")
        self.margins = np.array(margins, dtype=float)
        horizon = backup.horizon if horizon is None else horizon
        if not (np.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive finite time [s]; got {horizon!r}")
        self.horizon = float(horizon)
        if isinstance(blend_steps, bool) or not isinstance(blend_steps, (int, np.integer)) or blend_steps < 0:
            raise ValueError(f"blend_steps must be a non-negative integer (bisection steps); got {blend_steps!r}")
        self.blend_steps = int(blend_steps)
        if not isinstance(check_between_samples, (bool, np.bool_)):
            raise ValueError(f"check_between_samples must be True or False; got {check_between_samples!r}")
        self.check_between_samples = bool(check_between_samples)
        self.max_steps = max(1, int(round(self.horizon / sampled_model.dt)))
        u_min, u_max = (np.asarray(v, dtype=float).reshape(plant.n_inputs) for v in (u_min, u_max))
        self._centre = np.where(np.isfinite(u_min + u_max), (u_min + u_max) / 2, 0.0)
        self._half = (u_max - u_min) / 2
        self._fraction = float(backup.linear_fraction)
        self.u_min, self.u_max = u_min, u_max
        self._kernel = _compiled_module(self._source())
        self._validate_backup()
        self._anchor: np.ndarray | None = None  # the anchor of the plan certified last; None: no plan
        self._warned_invalid = False

    def __getstate__(self):
        # The compiled kernel is a module: pickle the definition and compile (or load numba's cache) on load.
        state = self.__dict__.copy()
        del state["_kernel"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._kernel = _compiled_module(self._source())

    def _source(self) -> str:
        x, a = self.plant.state_symbols, self.backup.anchor_symbols
        margins = self.margins.tolist()
        anchors = self.backup.anchors(self.barriers, margins)
        candidates = [entry for anchor in anchors for entry in anchor]  # flattened, candidate after candidate
        # dB/dt = L_f B + L_g B u under a held input (L_g B = 0 from relative degree 2): the ends' slopes of the
        # interpolant between samples, from the barriers' Lie-derivative chains
        inputs = sympy.symbols(f"_u0:{self.plant.n_inputs}", real=True)
        rates = []
        for barrier in self.barriers:
            chain = lie_derivatives(self.plant, barrier)
            rate = chain.lie_f[1]
            if chain.relative_degree == 1:
                rate += sum(entry * u for entry, u in zip(chain.lie_g_lie_f, inputs))
            rates.append(rate)
        parts = [
            "import math", "import numpy as np", "from numba import njit", "",
            f"N_ANCHOR = {len(a)}", f"N_CANDIDATES = {len(anchors)}", "",
            _step_source(self.plant, self.sampled_model), "",
            _function("law", [("x", x), ("a", a)], list(self.backup.law()), scalar=False), "",
            _function("brake", [("x", x), ("a", a)], list(self.backup.braking_law()), scalar=False), "",
            _function("lyapunov", [("x", x), ("a", a)], [self.backup.lyapunov()], scalar=True), "",
            _function("level", [("a", a)], [self.backup.level(self.barriers, margins)], scalar=True), "",
            _function("anchors", [("x", x)], candidates, scalar=False), "",
            _function("barriers", [("x", x)], self.barriers, scalar=False), "",
            f"DT = {float(self.sampled_model.dt)!r}", "",
            _function("rates", [("x", x), ("u", inputs)], rates, scalar=False),
            _KERNEL,
        ]
        return "\n".join(parts)

    def _validate_backup(self, n_probes: int = 8) -> None:
        """A backup whose law or V is not finite, or has the wrong shape, at probe states near its rest states."""
        rng = np.random.default_rng(0)
        for _ in range(n_probes):
            x = rng.normal(scale=0.3, size=self.plant.n_states)
            a = self._kernel.anchors(x)[: len(self.backup.anchor_symbols)].copy()
            u = self._kernel.law(x, a)
            if u.shape != (self.plant.n_inputs,) or not np.isfinite(u).all():
                raise ValueError(f"backup law must give {self.plant.n_inputs} finite inputs at every state; at probe "
                                 f"state {x} it gave {u}")
            if not (np.isfinite(self._kernel.lyapunov(x, a)) and np.isfinite(self._kernel.level(a))):
                raise ValueError(f"backup's V(x, a) and level c(a) must be finite; not at probe state {x}")

    @property
    def _settings(self) -> tuple:
        """The kernel's arguments after the state (and action): margins, steps, saturation, the between check."""
        return (self.margins, self.max_steps, self._centre, self._half, self._fraction, self.check_between_samples)

    # -- the public API ---------------------------------------------------------------------------------------------

    @property
    def has_plan(self) -> bool:
        """Whether a certified plan stands behind the current state."""
        return self._anchor is not None

    @property
    def anchor(self) -> np.ndarray | None:
        """The anchor a of the plan certified last (the pose its backup holds), or None without a plan."""
        return None if self._anchor is None else self._anchor.copy()

    def plan_barriers(self, state, action, anchor=None, periods: int | None = None) -> np.ndarray:
        """Every barrier at each control instant of the plan that applies ``action`` at ``state`` for one period
        and then the backup for ``anchor`` (default: the stored plan's), for ``periods`` periods after the first
        (default: the horizon's), without stopping at the backup set. Shape (periods + 1, number of barriers); row
        0 is the state after ``action``. For plots of a plan, and for its sensitivity to the action."""
        anchor = self._anchor if anchor is None else np.asarray(anchor, dtype=float)
        if anchor is None:
            raise ValueError("anchor is needed when no plan is stored (reset at an uncertified state, or no reset)")
        periods = self.max_steps if periods is None else int(periods)
        if periods < 0:
            raise ValueError(f"periods must be a non-negative integer; got {periods}")
        out = np.empty((periods + 1, len(self.barriers)))
        self._kernel.plan_barriers(np.asarray(state, dtype=float), np.asarray(action, dtype=float), anchor,
                                   self._centre, self._half, self._fraction, out)
        return out

    def certified(self, state) -> bool:
        """Whether ``state`` has a certified backup trajectory of its own (changes nothing)."""
        outcome, _, _ = self._kernel.certify_state(np.asarray(state, dtype=float), *self._settings)
        return outcome == CERTIFIED

    def plan(self, state) -> tuple[bool, np.ndarray]:
        """(certified, anchor) of the plan that starts at ``state`` itself (changes nothing)."""
        outcome, _, anchor = self._kernel.certify_state(np.asarray(state, dtype=float), *self._settings)
        return outcome == CERTIFIED, anchor

    def reset(self, state) -> bool:
        """Start over at ``state``: its own plan becomes the stored one when certified. Returns whether it is."""
        certified, anchor = self.plan(state)
        self._anchor = anchor if certified else None
        return certified

    def decide(self, state, proposal: np.ndarray) -> BackupDecision:
        """The action to apply at ``state``: ``proposal`` if the trajectory after it is certified, else the backup
        action of the plan certified before. With no plan (an uncertified start, before any proposal has been
        certified) the proposal is applied and reported uncertified."""
        x = np.asarray(state, dtype=float)
        outcome, steps, anchor = self._kernel.certify_action(x, proposal, *self._settings)
        if outcome == CERTIFIED:
            self._anchor = anchor
            return BackupDecision(proposal, False, True, False, int(steps))
        if self._anchor is None:
            # No plan stands behind this state (an uncertified start): nothing is guaranteed, and the QP's answer,
            # the bare ECBF's, is applied until a proposal is certified.
            return BackupDecision(proposal, False, False, False, int(steps))
        u = self._kernel.saturated_law(x, self._anchor, self._centre, self._half, self._fraction)
        if not np.isfinite(u).all():
            if not self._warned_invalid:
                warnings.warn(f"the backup action at state {x} is not finite; the proposal is applied instead "
                              "(info['safety_filter']['backup_invalid']; shown once)", BackupWarning, stacklevel=3)
                self._warned_invalid = True
            return BackupDecision(proposal, False, False, True, int(steps))
        if not self.blend_steps:
            return BackupDecision(u, True, True, False, int(steps), 0.0)
        share, blend = self._blend(x, u, np.asarray(proposal, dtype=float))
        return BackupDecision(blend, share == 0.0, True, False, int(steps), share)

    def _blend(self, x, backup_action, proposal) -> tuple[float, np.ndarray]:
        """(s, action) nearest ``proposal`` on the segment from ``backup_action`` found certified by
        ``blend_steps`` bisection steps (:meth:`_blend_batch` for one state); (0, ``backup_action``) when none was.
        Stores the plan of a certified blend."""
        shares, actions, anchors = self._blend_batch(x[None], backup_action[None], proposal[None],
                                                     self._anchor[None])
        if shares[0] > 0.0:
            self._anchor = anchors[0]
        return float(shares[0]), actions[0]

    def decide_batch(self, states, proposals, anchors, has_plan):
        """:meth:`decide` for N environments, with their stored plans passed in and returned.

        Returns (u, backup, certified, backup_invalid, anchors, has_plan, proposal_share), arrays over the
        environments.
        """
        states, proposals = np.asarray(states, dtype=float), np.asarray(proposals, dtype=float)
        outcomes, _, new_anchors = self._kernel.certify_actions(states, proposals, *self._settings)
        accepted = outcomes == CERTIFIED
        rejected = ~accepted & has_plan  # without a plan the proposal is applied, as in decide()
        u = proposals.copy()
        backup = np.zeros(len(states), dtype=bool)
        certified = accepted | has_plan
        invalid = np.zeros(len(states), dtype=bool)
        if rejected.any():
            fallback = self._kernel.backup_actions(states[rejected], anchors[rejected], self._centre, self._half,
                                                   self._fraction)
            finite = np.isfinite(fallback).all(axis=1)
            index = np.flatnonzero(rejected)
            u[index[finite]] = fallback[finite]
            backup[index[finite]] = True
            invalid[index[~finite]] = True
            certified[index[~finite]] = False
        anchors = np.where(accepted[:, None], new_anchors, anchors)
        share = np.where(backup, 0.0, 1.0)
        if self.blend_steps and backup.any():
            index = np.flatnonzero(backup)
            share[index], u[index], anchors[index] = self._blend_batch(states[index], u[index], proposals[index],
                                                                       anchors[index])
            backup[index] = share[index] == 0.0
        return u, backup, certified, invalid, anchors, has_plan | accepted, share

    def _blend_batch(self, states, backup_actions, proposals, anchors):
        """The bisection of ``blend_steps`` steps for N states at once: (shares, actions, anchors), the anchors
        updated where a blend was certified (the last certified try of each state)."""
        low, high = np.zeros(len(states)), np.ones(len(states))
        share, actions, anchors = np.zeros(len(states)), backup_actions.copy(), anchors.copy()
        for _ in range(self.blend_steps):
            middle = 0.5 * (low + high)
            trials = backup_actions + middle[:, None] * (proposals - backup_actions)
            outcomes, _, trial_anchors = self._kernel.certify_actions(states, trials, *self._settings)
            ok = outcomes == CERTIFIED
            low, high = np.where(ok, middle, low), np.where(ok, high, middle)
            share[ok], actions[ok], anchors[ok] = middle[ok], trials[ok], trial_anchors[ok]
        return share, actions, anchors
