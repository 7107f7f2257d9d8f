"""Which compiler for the certificate's rollout: numba (the one :mod:`wrappers.certificate` uses) against sympy's C
code generation and casadi, with the numpy/lambdify path as the baseline.

The task is the certificate's hot path on ElasticTwoLink-v0, written four times from the same sympy expressions:
a backup rollout of ``steps`` closed-loop steps, each evaluating the barrier and V (the checks), the braking law
through the soft saturation, and one RK4 step of the plant (four evaluations of f(x) + g(x) u), from a state where
the arm swings. Checks that never stop the rollout (margin -inf, level -inf) make every version take all the steps.
Every version's final state is compared with numba's, so they compute the same thing.

- numpy: the plant's own RK4 (``ControlAffinePlant.rk4_step``), ``soft_saturation`` and the backup's lambdified
  law in a Python loop;
- numba: the certificate's own generated kernel, ``rollout_with``;
- C: ``sympy.ccode`` of the same expressions (common subexpressions eliminated), a C loop, ``cc -O2``, ctypes;
- casadi: SX expressions from the same sympy, one closed-loop step as a casadi Function, ``mapaccum`` over the
  steps (casadi's virtual machine; no early stop, which the rollout needs, is possible inside it).

Reported: the time per closed-loop step inside one rollout call (the median of repeated calls) and the time of
first use (code generation and compilation), each also as a ratio to numba's.

    python -m benchmarks.rollout_compilers                       # prints the table
    python -m benchmarks.rollout_compilers --out results --write-docs docs/safety.md
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import sympy

import safe_envs  # noqa: F401
from agents.report import command_line, format_table, table, write_block
from safe_envs.backup import soft_saturation
from wrappers import ECBFSafetyWrapper

__all__ = ["rollout_compilers"]

START = np.array([-2.5, 0.6, -2.4, 0.7, 3.0, -2.0, 3.5, -2.5])  # links and motors swinging [rad, rad/s]


def _problem():
    """The arm's certificate and the expressions every version compiles."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the default poles' notice: the poles play no part here
        safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"))
    certificate = safe.backup_certificate
    plant, backup = certificate.plant, certificate.backup
    inputs = sympy.symbols(f"_u0:{plant.n_inputs}", real=True)
    expressions = {
        "dynamics": list(plant.drift + plant.input_matrix * sympy.Matrix(inputs)),
        "brake": list(backup.braking_law()),
        "lyapunov": [backup.lyapunov()],
        "barriers": [sympy.sympify(b) for b in certificate.barriers],
    }
    anchor = np.array(START[:2])  # hold the links where they are
    return certificate, plant.state_symbols, inputs, backup.anchor_symbols, expressions, anchor


def _numpy_version(certificate, x_symbols, a_symbols, expressions):
    """The uncompiled path: the plant's own RK4 (``ControlAffinePlant.rk4_step``) and ``soft_saturation``, with the
    backup's law, V and the barriers lambdified."""
    law = {name: sympy.lambdify([list(x_symbols), list(a_symbols)], expressions[name], modules="numpy", cse=True)
           for name in ("brake", "lyapunov")}
    barriers = sympy.lambdify([list(x_symbols)], expressions["barriers"], modules="numpy", cse=True)
    plant, sampled = certificate.plant, certificate.sampled_model
    low, high = certificate._centre - certificate._half, certificate._centre + certificate._half

    def rollout(x0, a, steps):
        x = np.array(x0, dtype=float)
        for _ in range(steps):
            barriers(x)
            law["lyapunov"](x, a)
            u = soft_saturation(np.array(law["brake"](x, a), dtype=float), low, high, certificate._fraction)
            x = plant.rk4_step(x, u, sampled.dt, sampled.substeps)
        return x

    return rollout


def _numba_version(certificate):
    kernel = certificate._kernel
    n, m = certificate.plant.n_states, certificate.plant.n_inputs
    never = np.full(len(certificate.margins), -np.inf)
    scratch = (np.empty(n), np.empty(n), np.empty((5, n)), np.empty(m), np.empty((4, len(never))))

    def rollout(x0, a, steps):
        x, nxt = scratch[0], scratch[1]
        kernel.rollout_with(x0, a, -np.inf, never, steps, certificate._centre, certificate._half,
                            certificate._fraction, False, x, nxt, *scratch[2:])
        # rollout_with swaps its two state buffers every step: the last state is in x after an even count
        return (x if steps % 2 == 0 else nxt).copy()

    return rollout


_C_LOOP = r"""
static void saturate(double *z) {
    for (int i = 0; i < M; i++) {
        double e = z[i] - CENTRE[i], knee = FRACTION * HALF[i];
        if (fabs(e) > knee) {
            double outer = knee + (HALF[i] - knee) * tanh((fabs(e) - knee) / (HALF[i] - knee));
            e = e > 0 ? outer : -outer;
        }
        z[i] = CENTRE[i] + e;
    }
}

void rollout(const double *x0, const double *a, long steps, double *x) {
    double k[4][N], y[N], u[M], b[NB];
    for (int i = 0; i < N; i++) x[i] = x0[i];
    for (long s = 0; s < steps; s++) {
        barriers(x, b);
        volatile double v = lyapunov(x, a);
        (void)v;
        brake(x, a, u);
        saturate(u);
        dynamics(x, u, k[0]);
        for (int i = 0; i < N; i++) y[i] = x[i] + 0.5 * H * k[0][i];
        dynamics(y, u, k[1]);
        for (int i = 0; i < N; i++) y[i] = x[i] + 0.5 * H * k[1][i];
        dynamics(y, u, k[2]);
        for (int i = 0; i < N; i++) y[i] = x[i] + H * k[2][i];
        dynamics(y, u, k[3]);
        for (int i = 0; i < N; i++) x[i] += (H / 6.0) * (k[0][i] + 2.0 * k[1][i] + 2.0 * k[2][i] + k[3][i]);
    }
}
"""


def _c_function(name, arguments, outputs, scalar):
    """A C function of double arrays from sympy expressions, common subexpressions eliminated."""
    renames, lines = {}, []
    for array, symbols in arguments:
        for index, symbol in enumerate(symbols):
            renames[symbol] = sympy.Symbol(f"{array}[{index}]", real=True)
    replacements, reduced = sympy.cse([sympy.sympify(e).xreplace(renames) for e in outputs],
                                      symbols=sympy.numbered_symbols("t_"))
    signature = ", ".join(f"const double *{array}" for array, _ in arguments)
    header = f"static double {name}({signature})" if scalar else f"static void {name}({signature}, double *out)"
    lines.append(header + " {")
    lines += [f"    double {symbol} = {sympy.ccode(value)};" for symbol, value in replacements]
    if scalar:
        lines.append(f"    return {sympy.ccode(reduced[0])};")
    else:
        lines += [f"    out[{i}] = {sympy.ccode(value)};" for i, value in enumerate(reduced)]
    lines.append("}")
    return "\n".join(lines)


def _c_version(certificate, x_symbols, inputs, a_symbols, expressions, directory):
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return None
    n, m = certificate.plant.n_states, certificate.plant.n_inputs
    h = certificate.sampled_model.dt / certificate.sampled_model.substeps
    vector = lambda values: "{" + ", ".join(repr(float(v)) for v in values) + "}"  # noqa: E731
    source = "\n".join([
        "#include <math.h>", f"#define N {n}", f"#define M {m}", f"#define NB {len(expressions['barriers'])}",
        f"#define H {h!r}", f"static const double CENTRE[M] = {vector(certificate._centre)};",
        f"static const double HALF[M] = {vector(certificate._half)};", f"#define FRACTION {certificate._fraction!r}",
        _c_function("dynamics", [("x", x_symbols), ("u", inputs)], expressions["dynamics"], False),
        _c_function("brake", [("x", x_symbols), ("a", a_symbols)], expressions["brake"], False),
        _c_function("lyapunov", [("x", x_symbols), ("a", a_symbols)], expressions["lyapunov"], True),
        _c_function("barriers", [("x", x_symbols)], expressions["barriers"], False),
        _C_LOOP,
    ])
    path = Path(directory) / "rollout.c"
    path.write_text(source)
    library = Path(directory) / "rollout.so"
    subprocess.run([compiler, "-O2", "-shared", "-fPIC", str(path), "-o", str(library), "-lm"], check=True)
    loaded = ctypes.CDLL(str(library))
    pointer = ctypes.POINTER(ctypes.c_double)
    loaded.rollout.argtypes = [pointer, pointer, ctypes.c_long, pointer]
    out = np.empty(n)

    def rollout(x0, a, steps):
        x0, a = np.ascontiguousarray(x0, float), np.ascontiguousarray(a, float)
        loaded.rollout(x0.ctypes.data_as(pointer), a.ctypes.data_as(pointer), steps, out.ctypes.data_as(pointer))
        return out.copy()

    return rollout


def _casadi_version(certificate, x_symbols, inputs, a_symbols, expressions, steps):
    try:
        import casadi
    except ImportError:
        return None
    n, m = certificate.plant.n_states, certificate.plant.n_inputs
    x, a = casadi.SX.sym("x", n), casadi.SX.sym("a", len(a_symbols))
    u_symbol = casadi.SX.sym("u", m)
    modules = [{"sin": casadi.sin, "cos": casadi.cos, "tanh": casadi.tanh, "sqrt": casadi.sqrt}, "math"]

    def to_sx(exprs, symbols, values):
        function = sympy.lambdify(symbols, exprs, modules=modules)
        return casadi.vertcat(*function(*[values[i] for i in range(len(symbols))]))

    dynamics = casadi.Function("f", [x, u_symbol], [to_sx(expressions["dynamics"], list(x_symbols) + list(inputs),
                                                          casadi.vertcat(x, u_symbol))])
    brake = to_sx(expressions["brake"], list(x_symbols) + list(a_symbols), casadi.vertcat(x, a))
    centre, half, fraction = certificate._centre, certificate._half, certificate._fraction
    e = brake - centre
    knee = fraction * half
    outer = knee + (half - knee) * casadi.tanh((casadi.fabs(e) - knee) / (half - knee))
    u = centre + casadi.if_else(casadi.fabs(e) > knee, casadi.sign(e) * outer, e)
    h = certificate.sampled_model.dt / certificate.sampled_model.substeps
    k1 = dynamics(x, u)
    k2 = dynamics(x + 0.5 * h * k1, u)
    k3 = dynamics(x + 0.5 * h * k2, u)
    k4 = dynamics(x + h * k3, u)
    checks = casadi.vertcat(to_sx(expressions["barriers"], list(x_symbols), x),
                            to_sx(expressions["lyapunov"], list(x_symbols) + list(a_symbols), casadi.vertcat(x, a)))
    step = casadi.Function("step", [x, a], [x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), checks])
    # mapaccum threads the first output into the next step; the checks are returned for every step
    rollout_function = step.mapaccum("rollout", steps, 1)

    def rollout(x0, a_value, count):
        if count != steps:
            raise ValueError(f"the casadi rollout is built for {steps} steps; got {count}")
        final = rollout_function(x0, a_value)[0]
        return np.array(final[:, -1]).ravel()

    return rollout


def _time_per_step(rollout, x0, anchor, steps, repeats):
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        rollout(x0, anchor, steps)
        samples.append((time.perf_counter() - start) / steps)
    return float(np.median(samples))


def rollout_compilers(steps: int = 2000, repeats: int = 7, numpy_steps: int = 200, cold: bool = True) -> dict:
    """Per version: first-use time [s], time per closed-loop step [us], ratio to numba, and the largest deviation
    of its final state from numba's (a check that all compute the same rollout). ``cold=False`` skips numba's
    compilation in an empty cache (about 10 s), leaving its first use unmeasured."""
    start = time.perf_counter()
    certificate, x_symbols, inputs, a_symbols, expressions, anchor = _problem()
    setup = time.perf_counter() - start
    results = {"steps": steps, "setup_s": setup, "versions": {}}
    numba_rollout = _numba_version(certificate)
    numba_rollout(START, anchor, 2)  # the kernel is already compiled (or loaded) by the certificate
    reference = numba_rollout(START, anchor, steps)
    reference_short = numba_rollout(START, anchor, numpy_steps)
    with tempfile.TemporaryDirectory() as directory:
        builders = {
            "numba (wrappers.certificate)": lambda: numba_rollout,
            "numpy (lambdify, Python loop)": lambda: _numpy_version(certificate, x_symbols, a_symbols, expressions),
            "C (sympy.ccode, cc -O2, ctypes)": lambda: _c_version(certificate, x_symbols, inputs, a_symbols,
                                                                   expressions, directory),
            "casadi (SX, mapaccum)": lambda: _casadi_version(certificate, x_symbols, inputs, a_symbols, expressions,
                                                             steps),
        }
        began = time.perf_counter()
        if cold:
            _numba_cold_version(certificate)
        numba_cold = time.perf_counter() - began if cold else None
        for name, build in builders.items():
            began = time.perf_counter()
            rollout = build()
            if rollout is None:
                results["versions"][name] = None
                continue
            count = numpy_steps if name.startswith("numpy") else steps
            final = rollout(START, anchor, count)  # first call: casadi and numba finish their set-up here
            first_use = time.perf_counter() - began
            expected = reference_short if count == numpy_steps else reference
            results["versions"][name] = {
                "first_use_s": first_use,
                "per_step_us": _time_per_step(rollout, START, anchor, count, repeats if count == steps else 3) * 1e6,
                "max_deviation": float(np.abs(final - expected).max()),
            }
    results["versions"]["numba (wrappers.certificate)"]["first_use_s"] = numba_cold
    base = results["versions"]["numba (wrappers.certificate)"]["per_step_us"]
    for entry in results["versions"].values():
        if entry is not None:
            entry["per_step_over_numba"] = entry["per_step_us"] / base
    return results


def _numba_cold_version(certificate):
    """The certificate's kernel generated and compiled anew, in an empty cache (numba's on-disk cache skips the
    compilation in later processes): what the first use costs, like the C and casadi versions' builds."""
    from wrappers import kernel_cache

    with tempfile.TemporaryDirectory() as cache:
        previous = os.environ.get("ECBF_CACHE_DIR")
        os.environ["ECBF_CACHE_DIR"] = cache
        saved = dict(kernel_cache._MODULES)
        kernel_cache._MODULES.clear()
        try:
            kernel = kernel_cache.compiled_module(certificate._source())
            n, m = certificate.plant.n_states, certificate.plant.n_inputs
            never = np.full(len(certificate.margins), -np.inf)
            kernel.rollout_with(START, START[:2], -np.inf, never, 2, certificate._centre, certificate._half,
                                certificate._fraction, False, np.empty(n), np.empty(n), np.empty((5, n)),
                                np.empty(m), np.empty((4, len(never))))
        finally:
            kernel_cache._MODULES.clear()
            kernel_cache._MODULES.update(saved)
            if previous is None:
                del os.environ["ECBF_CACHE_DIR"]
            else:
                os.environ["ECBF_CACHE_DIR"] = previous


COLUMNS = [("name", "compiler", "s"), ("per_step_us", "per step [us]", ".2f"),
           ("per_step_over_numba", "per step / numba", ".2f"), ("first_use_s", "first use [s]", ".2f"),
           ("max_deviation", "final state vs numba", ".1e")]


def rows(results: dict) -> list[dict]:
    """The table's rows: per compiler the time per step, its ratio to numba's, the first use and the check (a
    compiler missing here, or a first use not measured, says so in its cells)."""
    out = []
    for name, entry in results["versions"].items():
        if entry is None:
            out.append({"name": name, "per_step_us": "not available", "per_step_over_numba": "", "first_use_s": "",
                        "max_deviation": ""})
        else:
            out.append({"name": name, **entry,
                        "first_use_s": "not measured" if entry["first_use_s"] is None else entry["first_use_s"]})
    return out


TITLE = ("Per closed-loop step of the arm's backup rollout (the median of repeated calls of {steps} steps) and the "
         "first use (code generation and compilation of the rollout; numba's in an empty cache)")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--numpy-steps", type=int, default=200)
    parser.add_argument("--out", type=Path, default=None, help="write DIR/rollout_compilers.json")
    parser.add_argument("--write-docs", type=Path, default=None, help="write the table into this markdown page")
    args = parser.parse_args(argv)
    began = time.perf_counter()
    results = rollout_compilers(args.steps, args.repeats, args.numpy_steps)
    wall = time.perf_counter() - began
    print(format_table(rows(results), COLUMNS))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "rollout_compilers.json").write_text(json.dumps(results, indent=2))
    if args.write_docs:
        write_block(args.write_docs, "rollout-compilers", [table(TITLE.format(steps=results["steps"]), rows(results),
                                                                 COLUMNS)],
                    command_line("python -m benchmarks.rollout_compilers", argv if argv is not None else sys.argv[1:]),
                    wall)
    return results


if __name__ == "__main__":
    main()
