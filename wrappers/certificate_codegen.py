"""The certificate's code generation: the plant's dynamics, the backup law, V, c(a), the anchors and the barriers,
printed from sympy into numba functions ahead of the kernel's source (:mod:`wrappers.certificate_kernel`).

:func:`certificate_source` returns one module's source; :mod:`wrappers.kernel_cache` writes it to disk and
compiles it once per source.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sympy
from sympy.printing.pycode import PythonCodePrinter

from safe_envs.backup import BackupController
from safe_envs.base import SampledModel
from safe_envs.plant import ControlAffinePlant, zoh_matrices
from wrappers.lie_derivatives import lie_derivatives

__all__ = ["JIT", "KERNEL_SOURCE", "certificate_source"]

# The decorator of every generated function, as the kernel's functions have it (see wrappers/certificate_kernel.py).
JIT = "@njit(cache=True, nogil=True, error_model='numpy')"
#: The kernel, appended to every generated module: the file itself, as linters and coverage read it.
KERNEL_SOURCE = (Path(__file__).with_name("certificate_kernel.py")).read_text()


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
    lines = [JIT, f"def {name}({', '.join(a for a, _ in arguments)}):"]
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
        JIT, header, f"    out = np.empty({len(reduced)})",
        f"    {name}_into({', '.join(a for a, _ in arguments)}, out)", "    return out"])
    return into + "\n\n" + wrapper


def _step_source(plant: ControlAffinePlant, sampled: SampledModel) -> str:
    """``step_into(x, u, out, work)``: the environment's integrator over one control period, in numba (``work`` a
    (5, n) scratch array), and ``step(x, u)`` returning a new array."""
    n, m = plant.n_states, plant.n_inputs
    allocating = "\n".join([
        JIT,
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
            JIT,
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
            JIT,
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
    # The explicit kinds (euler, semi-implicit-euler, custom): their one-step formula, looped over the substeps.
    entries, inputs, _ = sampled.substep(plant)
    substep = _function("substep", [("x", plant.state_symbols), ("u", inputs)], entries, scalar=False)
    return substep + "\n\n" + "\n".join([
        JIT,
        "def step_into(x, u, out, work):",
        "    y = work[0]",
        f"    for i in range({n}):",
        "        out[i] = x[i]",
        f"    for _ in range({int(sampled.substeps)}):",
        f"        for i in range({n}):",
        "            y[i] = out[i]",
        "        substep_into(y, u, out)",
        "", allocating,
    ])


def _anchors_source(backup: BackupController, x, anchors, candidates) -> str:
    """``anchors_into(x, out)`` and ``anchors(x)``: the candidates as :meth:`BackupController.anchors` gives them,
    or, for a backup with ``nearest_first`` and constant anchors, that table ordered by V(x, a) / c(a) (a stable
    sort: ties keep the given order)."""
    if not backup.nearest_first:
        return _function("anchors", [("x", x)], candidates, scalar=False)
    try:
        table = np.array([[float(entry) for entry in anchor] for anchor in anchors])
    except TypeError as error:
        raise ValueError(f"{type(backup).__name__}.nearest_first needs constant anchors; got {anchors!r}") from error
    return "\n".join([
        f"_ANCHOR_TABLE = np.array({table.tolist()!r})",
        "",
        JIT,
        "def anchors_into(x, out):",
        "    count, width = _ANCHOR_TABLE.shape",
        "    distance = np.empty(count)",
        "    for j in range(count):",
        "        distance[j] = lyapunov(x, _ANCHOR_TABLE[j]) / level(_ANCHOR_TABLE[j])",
        "    order = np.argsort(distance, kind='mergesort')",
        "    for s in range(count):",
        "        for i in range(width):",
        "            out[s * width + i] = _ANCHOR_TABLE[order[s], i]",
        "",
        JIT,
        "def anchors(x):",
        f"    out = np.empty({table.size})",
        "    anchors_into(x, out)",
        "    return out",
    ])


def certificate_source(plant: ControlAffinePlant, sampled_model: SampledModel, backup: BackupController,
                       barriers: Sequence, margins: Sequence[float]) -> str:
    """The source of one certificate's module: the plant's and the backup's functions, then the kernel."""
    x, a = plant.state_symbols, backup.anchor_symbols
    margins = list(map(float, margins))
    anchors = backup.anchors(barriers, margins)
    candidates = [entry for anchor in anchors for entry in anchor]  # flattened, candidate after candidate
    # dB/dt = L_f B + L_g B u under a held input (L_g B = 0 from relative degree 2): the ends' slopes of the
    # interpolant between samples, from the barriers' Lie-derivative chains
    inputs = sympy.symbols(f"_u0:{plant.n_inputs}", real=True)
    rates = []
    for barrier in barriers:
        chain = lie_derivatives(plant, barrier)
        rate = chain.lie_f[1]
        if chain.relative_degree == 1:
            rate += sum(entry * u for entry, u in zip(chain.lie_g_lie_f, inputs))
        rates.append(rate)
    parts = [
        "import math", "import numpy as np", "from numba import njit", "",
        f"N_ANCHOR = {len(a)}", f"N_CANDIDATES = {len(anchors)}", "",
        _step_source(plant, sampled_model), "",
        _function("law", [("x", x), ("a", a)], list(backup.law()), scalar=False), "",
        _function("brake", [("x", x), ("a", a)], list(backup.braking_law()), scalar=False), "",
        _function("lyapunov", [("x", x), ("a", a)], [backup.lyapunov()], scalar=True), "",
        _function("level", [("a", a)], [backup.level(barriers, margins)], scalar=True), "",
        _anchors_source(backup, x, anchors, candidates), "",
        _function("barriers", [("x", x)], barriers, scalar=False), "",
        f"DT = {float(sampled_model.dt)!r}", "",
        _function("rates", [("x", x), ("u", inputs)], rates, scalar=False),
        KERNEL_SOURCE,
    ]
    return "\n".join(parts)
