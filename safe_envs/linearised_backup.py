"""A backup for any control-affine plant: LQR at its equilibria, with invariant sets proven by interval bounds.

:class:`LinearisedBackup` is what ``backup="auto"`` builds for a plant that brings no backup of its own
(:func:`auto_backup`). For each equilibrium (x*, u*) of the plant it designs a discrete LQR on the linearisation of
the sampled plant (python-control ``dlqr``), u = u* - K (x - x*), and proves, for the barriers and margins the
certificate asks about, the largest sublevel set S = {V <= c} of V = (x - x*)' P (x - x*) that is

1. unsaturated: |u*_i - centre_i| + sqrt(c K_i P^-1 K_i') <= linear_fraction * half-width_i for every input, so
   that the law applied (:func:`safe_envs.backup.soft_saturation`) is the affine one;
2. invariant under the *sampled nonlinear* closed loop x+ = F(x, u(x)), F the environment's integrator over one
   period (:class:`safe_envs.SampledModel`), for every x in S;
3. inside every barrier's safe set with its margin at the samples, and (for the kinds with a continuous-time truth
   between samples, ``"rk4"`` and ``"zoh-linear"``) >= 0 between them.

The proofs are bounds, not samples. Write e = x - x* and r_j = sqrt(c (P^-1)_jj), the half-widths of the box that
holds S. Interval arithmetic (:mod:`safe_envs.intervals`) over that box, carried through the integrator's substeps
by the chain rule, bounds the second derivatives of the period map, |d^2 F_i / de de'| <= H_i entrywise, its value
at e = 0 (F(x*, u*) - x* in [-delta, delta]: 0 up to rounding at a true equilibrium) and its Jacobian there
(A in [A_mid - A_rad, A_mid + A_rad]). Taylor's theorem with the Lagrange remainder gives
F(x* + e) - x* = A_mid e + w with |w_i| <= rho_i = delta_i + (A_rad r)_i + r' H_i r / 2 on the box, so on S

    ||F(x* + e) - x*||_P <= sigma sqrt(c) + sqrt(rho' |P| rho),    sigma = ||P^(1/2) A_mid P^(-1/2)||_2 < 1,

and S is invariant when the right side is at most sqrt(c) (sigma < 1 because P solves the closed loop's discrete
Riccati equation). A barrier B is at least B(x*) - sqrt(c g' P^-1 g) - g_rad' r - r' |H_B| r / 2 on S, with g its
gradient at x* and H_B bounded over the box. Between samples, an a-priori enclosure Y of the flow over one period
(Y contains the box plus [0, dt] (f + g u)(Y)) and B's interval bound over Y. Each level is the largest c passing
all three, found by bisection. The float computations of P, K, sigma and the eigenvalues are not interval-checked;
sigma is inflated by 1e-9 against their rounding.

An equilibrium whose level is 0 (no set proven, or the barrier's margin not met at it) is dropped. The anchors are
the remaining equilibria, nearest first in V / c; the certificate tries each in turn.

Declared error. With ``error`` (:class:`DeclaredError`: the parameters theta anywhere in a box about
``plant.parameters``, each reading within e of the state, entrywise) a set is proven for every plant and reading at
once. Write F(x, u, theta) for the period map with the parameters symbolic (:meth:`safe_envs.SampledModel.
parametric_substep`) and eta for the reading's error, so the law applied is u = u* - K (e + eta). Then

    F(x* + e, u, theta) - x* = (F(x*, u*, theta) - x*) + A(theta) e + R
                               + (F(x* + e, u, theta) - F(x* + e, u(e), theta)),

each term bounded over the box: the first entrywise over the parameters; A(theta), the closed loop's Jacobian at x*,
on each of up to 256 equal parts of the parameter box, ||P^(1/2) A P^(-1/2)|| <= ||P^(1/2) A_mid P^(-1/2)|| +
|| |P^(1/2)| A_rad |P^(-1/2)| || (the 2-norm of a non-negative matrix grows with its entries), sigma the worst
part's; |R_i| <= r' H_i r / 2 with the Hessian enclosed over S's box and every parameter; the last at most
|dF/du| |K| e entrywise. Condition 1 holds with |K| e added to the law's spread; condition 2 with that sigma and the
sum of the entrywise terms as rho. Splitting the parameter box is what makes sigma tight: over the whole box at
once, the spread term alone exceeded Van der Pol's contraction margin beyond 2 %.

Families. Where the period map commutes with a shift along a direction r, F(x + s r, u) = F(x, u) + s r for every s
(checked symbolically: a chain of carts moved as one, whose springs do not see it), every x* + s r is an
equilibrium with the same K, P and proven c (conditions 1 and 2 do not depend on s). For affine barriers
g' x + beta the shifts whose sets keep the margins form an interval, g' (x* + s r) + beta - sqrt(c g' P^-1 g) >=
margin; the anchor is the member nearest the state in the metric P, s = r' P (x - x*) / r' P r, clipped to it
(as :class:`safe_envs.backup.CartSpringBackup` chooses its rest position), so a plan holds the chain where it is
rather than at a fixed point.
"""

from __future__ import annotations

import copy
import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from safe_envs.backup import BackupController, UnsupportedBarrierError, _affine_parts
from safe_envs.base import SampledModel
from safe_envs.intervals import UnsupportedExpressionError, interval_function
from safe_envs.plant import ControlAffinePlant

__all__ = ["DeclaredError", "Equilibrium", "LinearisedBackup", "NoBackupError", "find_equilibria"]

#: Kinds whose truth between samples is a continuous-time flow (checked between samples); the others' states exist
#: at the samples only (Gymnasium's classic control, a user's own step).
_CONTINUOUS_KINDS = ("rk4", "zoh-linear")


class NoBackupError(ValueError):
    """No backup could be built: no equilibrium is stabilisable within the bounds with a proven safe set."""


@dataclass(frozen=True)
class Equilibrium:
    """A rest point of the sampled plant: F(state, input) = state [state units, input units]."""

    state: np.ndarray
    input: np.ndarray


@dataclass(frozen=True)
class _DesignTerms:
    """A design's (x*, u*, K, P) and the parts of its proof that do not depend on the level c (see
    :meth:`LinearisedBackup._design_terms`)."""

    point: Equilibrium
    gain: np.ndarray
    riccati: np.ndarray
    inverse: np.ndarray
    unsaturated_level: float  # condition 1's largest c
    delta: np.ndarray  # |F(x*, u*) - x*| <= delta
    a_rad: np.ndarray  # the Jacobian's enclosure radius at x*
    sigma: float  # ||P^(1/2) A_mid P^(-1/2)||_2, inflated; inf if the Jacobian is not bounded
    barriers_at_centre: list  # per barrier (B(x*) lower end, gradient mid, gradient radius)


class _PeriodMap:
    """One control period of the sampled plant, its float Jacobians and its interval bounds; ``entries``,
    ``inputs`` and ``theta`` keep the symbolic substep it was built from (the parameters' symbols, or none)."""

    def __init__(self, plant: ControlAffinePlant, sampled_model: SampledModel, parameter_box=None):
        # With parameter_box = (lo, hi), the parameters are symbols of the map held in that box in every bound
        # (every plant of a declared error at once); the float methods then use their nominal values.
        if parameter_box is None:
            entries, inputs, self.h = sampled_model.substep(plant)
            theta, drift, input_matrix = (), plant.drift, plant.input_matrix
            self.theta_lo = self.theta_hi = self._theta_nominal = np.zeros(0)
        else:
            entries, inputs, self.h, theta = sampled_model.parametric_substep(plant)
            drift, input_matrix = plant.parametric.drift, plant.parametric.input_matrix
            self.theta_lo, self.theta_hi = (np.asarray(v, dtype=float) for v in parameter_box)
            self._theta_nominal = np.array([plant.parameters[name] for name in plant.parameters])
        self.entries, self.inputs, self.theta = entries, tuple(inputs), tuple(theta)
        self.n, self.m, self.substeps = plant.n_states, plant.n_inputs, int(sampled_model.substeps)
        self.dt = float(sampled_model.dt)
        z = tuple(plant.state_symbols) + tuple(inputs)
        zt = z + tuple(theta)
        rate = drift + input_matrix * sympy.Matrix(inputs)
        if sampled_model.kind == "rk4":
            # Stage by stage from the rate's own derivatives: the RK4 step written out is four nested copies of
            # the dynamics (157,786 operations on the arm), whose second derivatives sympy would not finish.
            stages = _StagewiseRK4(rate, plant.state_symbols, inputs, theta, self.h)
            self._value, self._jacobian, self._hessian = stages.value, stages.jacobian, stages.hessian
            self._value_float, self._jacobian_float = stages.value_float, stages.jacobian_float
            try:
                self._rates = interval_function(list(rate), zt)
            except UnsupportedExpressionError as error:
                raise UnsupportedBarrierError(f"the plant's dynamics cannot be bounded: {error}") from error
            return
        jacobian = [sympy.diff(e, zj) for e in entries for zj in z]
        hessian = [sympy.diff(e, zj, zk) for e in entries for zj in z for zk in z]
        try:
            self._value = interval_function(entries, zt)
            self._jacobian = interval_function(jacobian, zt)
            self._hessian = interval_function(hessian, zt)
            self._rates = interval_function(list(rate), zt)
        except UnsupportedExpressionError as error:
            raise UnsupportedBarrierError(f"the plant's dynamics cannot be bounded: {error}") from error
        # Scalar code ("math"): numpy's printer is slow on the Heaviside terms that clipping brings.
        self._value_float = sympy.lambdify(zt, entries, modules="math", cse=True)
        self._jacobian_float = sympy.lambdify(zt, jacobian, modules="math", cse=True)

    # The interval bounds over (x, u), the parameters over their box.
    def value(self, z_lo, z_hi):
        return self._value(np.concatenate([z_lo, self.theta_lo]), np.concatenate([z_hi, self.theta_hi]))

    def jacobian(self, z_lo, z_hi):
        return self._jacobian(np.concatenate([z_lo, self.theta_lo]), np.concatenate([z_hi, self.theta_hi]))

    def hessian(self, z_lo, z_hi):
        return self._hessian(np.concatenate([z_lo, self.theta_lo]), np.concatenate([z_hi, self.theta_hi]))

    def rates(self, z_lo, z_hi):
        return self._rates(np.concatenate([z_lo, self.theta_lo]), np.concatenate([z_hi, self.theta_hi]))

    def over(self, theta_lo, theta_hi) -> _PeriodMap:
        """The same map with its parameters held in another box (a part of the declared one)."""
        part = copy.copy(self)
        part.theta_lo, part.theta_hi = np.asarray(theta_lo, dtype=float), np.asarray(theta_hi, dtype=float)
        return part

    def step(self, x, u) -> np.ndarray:
        for _ in range(self.substeps):
            x = np.array(self._value_float(*x, *u, *self._theta_nominal), dtype=float)
        return x

    def linearisation(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """(A_d, B_d): the period map's Jacobians in x and u at (x, u), by the chain rule over the substeps."""
        n, m = self.n, self.m
        a, b = np.eye(n), np.zeros((n, m))
        y = np.asarray(x, dtype=float)
        for _ in range(self.substeps):
            d = np.array(self._jacobian_float(*y, *u, *self._theta_nominal), dtype=float).reshape(n, n + m)
            a, b = d[:, :n] @ a, d[:, :n] @ b + d[:, n:]
            y = np.array(self._value_float(*y, *u, *self._theta_nominal), dtype=float)
        return a, b

    def at_centre(self, centre, u_centre, gain):
        """At the centre alone (degenerate boxes), with u = u_centre - gain (x - centre): (delta, (A_lo, A_hi)),
        F(centre) - centre in [-delta, delta] and the period map's Jacobian in x enclosed, as in the module's
        docstring. They do not depend on the set's size: computed once per design."""
        n, m = self.n, self.m
        dz = np.vstack([np.eye(n), -gain])  # d(y, u)/dx at the start
        point = np.asarray(centre, float)
        point_lo, point_hi, u_point = point, point, np.asarray(u_centre, float)
        jac_lo, jac_hi = dz.copy(), dz.copy()
        for _ in range(self.substeps):
            z_lo, z_hi = np.concatenate([point_lo, u_point]), np.concatenate([point_hi, u_point])
            d_lo, d_hi = (v.reshape(n, n + m) for v in self.jacobian(z_lo, z_hi))
            new_lo, new_hi = _interval_matmul(d_lo, d_hi, jac_lo, jac_hi)
            jac_lo, jac_hi = np.vstack([new_lo, -gain]), np.vstack([new_hi, -gain])
            point_lo, point_hi = self.value(z_lo, z_hi)
        delta = _up(np.maximum(np.abs(point_lo - point), np.abs(point_hi - point)))
        return delta, (jac_lo[:n], jac_hi[:n])

    def hessian_bound(self, centre, u_centre, gain, radius, input_spread=0.0) -> np.ndarray:
        """H, shape (n, n, n): |d^2 F_i / dx_j dx_k| <= H_ijk over the box |x - centre| <= radius with
        u = u_centre - gain (x - centre) (+- ``input_spread``: a reading's error), by the chain rule over the
        substeps on interval enclosures."""
        n, m = self.n, self.m
        spread = _up(np.abs(gain) @ radius + input_spread)
        y_lo, y_hi = _down(centre - radius), _up(centre + radius)
        u_lo, u_hi = _down(u_centre - spread), _up(u_centre + spread)
        jac_lo = np.vstack([np.eye(n), -gain])  # d(y_k, u)/dx over the box, as an interval matrix
        jac_hi = jac_lo.copy()
        hess = np.zeros((n, n, n))  # entrywise bound on d^2 y_k / dx dx
        for _ in range(self.substeps):
            z_lo, z_hi = np.concatenate([y_lo, u_lo]), np.concatenate([y_hi, u_hi])
            d_lo, d_hi = (v.reshape(n, n + m) for v in self.jacobian(z_lo, z_hi))
            h_lo, h_hi = (v.reshape(n, n + m, n + m) for v in self.hessian(z_lo, z_hi))
            d_abs, h_abs = np.maximum(np.abs(d_lo), np.abs(d_hi)), np.maximum(np.abs(h_lo), np.abs(h_hi))
            jac_abs = np.maximum(np.abs(jac_lo), np.abs(jac_hi))
            hess = (np.einsum("ipq,pj,qk->ijk", h_abs, jac_abs, jac_abs)
                    + np.einsum("ip,pjk->ijk", d_abs[:, :n], hess)) * (1 + 1e-12)
            new_lo, new_hi = _interval_matmul(d_lo, d_hi, jac_lo, jac_hi)
            jac_lo, jac_hi = np.vstack([new_lo, -gain]), np.vstack([new_hi, -gain])
            y_lo, y_hi = self.value(z_lo, z_hi)
        return hess


class DeclaredError:
    """A declared error set for the proofs: the parameters theta in [theta_lo, theta_hi] (``plant.parameters``
    times 1 -+ their fractions) and each reading within ``state_error`` of the state, entrywise (0: exact).

    Built by :meth:`LinearisedBackup.declared_error`. It carries the period map with the parameters held in their
    box (:meth:`safe_envs.SampledModel.parametric_substep`), and an enclosure of its value and its Jacobian in
    (x, u, theta) over boxes.
    """

    def __init__(self, plant: ControlAffinePlant, sampled_model: SampledModel, fractions: dict, state_error):
        self.n, self.m = plant.n_states, plant.n_inputs
        self.substeps = int(sampled_model.substeps)
        self.state_error = (np.zeros(self.n) if state_error is None
                            else np.broadcast_to(np.asarray(state_error, dtype=float), (self.n,)).copy())
        self.state_symbols = tuple(plant.state_symbols)
        if any(fractions.values()):
            nominal = np.array([plant.parameters[name] for name in plant.parameters])
            half = np.array([abs(plant.parameters[name]) * fractions.get(name, 0.0) for name in plant.parameters])
            self.theta_lo, self.theta_hi, self.half_widths = _down(nominal - half), _up(nominal + half), _up(half)
            self.map = _PeriodMap(plant, sampled_model, (self.theta_lo, self.theta_hi))
        else:  # the reading's error alone: the nominal step, with no parameter
            self.theta_lo = self.theta_hi = self.half_widths = np.zeros(0)
            self.map = _PeriodMap(plant, sampled_model)
        self.entries, inputs, theta = self.map.entries, self.map.inputs, self.map.theta
        self.p = len(theta)
        z = self.state_symbols + tuple(inputs) + tuple(theta)
        if sampled_model.kind == "rk4":  # stage by stage, as _PeriodMap does, now in (x, u, theta)
            drift, matrix = (plant.parametric.drift, plant.parametric.input_matrix) if self.p else (plant.drift,
                                                                                                    plant.input_matrix)
            stages = _StagewiseRK4(drift + matrix * sympy.Matrix(inputs), self.state_symbols, inputs, theta,
                                   self.map.h, parameters_too=True)
            self._jacobian = stages.jacobian
            return
        try:
            self._jacobian = interval_function([sympy.diff(e, zj) for e in self.entries for zj in z], z)
        except UnsupportedExpressionError as error:
            raise UnsupportedBarrierError(f"the plant's parametric dynamics cannot be bounded: {error}") from error

    def key(self) -> tuple:
        """What the proofs depend on, for caching them."""
        return (tuple(self.theta_lo), tuple(self.theta_hi), tuple(self.state_error))

    def parts(self, max_parts: int = 256) -> list[_PeriodMap]:
        """The period map over the parameter box split into k^p equal parts (k the most with k^p <= ``max_parts``):
        a bound taken over each part and then the worst of them holds over the box, and is tighter (an interval
        Jacobian's spread shrinks with its box, while its centre follows the parameters)."""
        if self.p == 0:
            return [self.map]
        k = max(1, int(math.floor(max_parts ** (1.0 / self.p) + 1e-9)))
        edges = [np.linspace(lo, hi, k + 1) for lo, hi in zip(self.theta_lo, self.theta_hi)]
        maps = []
        for index in itertools.product(range(k), repeat=self.p):
            lo = np.array([e[i] for e, i in zip(edges, index)])
            hi = np.array([e[i + 1] for e, i in zip(edges, index)])
            # The parts' edges are rounded outward, so that together they cover the box.
            maps.append(self.map.over(_down(lo), _up(hi)))
        return maps

    def commutes(self, direction) -> bool:
        """Whether every plant of the box commutes with shifts along ``direction``: F(x + s r, u, theta) =
        F(x, u, theta) + s r (checked symbolically, the parameters symbolic)."""
        return _commutes(self.entries, self.state_symbols, _exact_direction(direction))

    def enclosure(self, x_lo, x_hi, u_lo, u_hi):
        """(y_lo, y_hi, d_lo, d_hi): the period's end over the box of states, inputs and parameters, and its
        Jacobian in (x, u, theta) (shape (n, n + m + p)) enclosed, by the chain rule over the substeps."""
        n, m, p = self.n, self.m, self.p
        width = n + m + p
        tail = np.zeros((m + p, width))
        tail[:, n:] = np.eye(m + p)
        d_lo = np.vstack([np.eye(n, width), tail])
        d_hi = d_lo.copy()
        y_lo, y_hi = np.asarray(x_lo, float), np.asarray(x_hi, float)
        for _ in range(self.substeps):
            z_lo = np.concatenate([y_lo, u_lo, self.theta_lo])
            z_hi = np.concatenate([y_hi, u_hi, self.theta_hi])
            j_lo, j_hi = (v.reshape(n, width) for v in self._jacobian(z_lo, z_hi))
            new_lo, new_hi = _interval_matmul(j_lo, j_hi, d_lo, d_hi)
            d_lo, d_hi = np.vstack([new_lo, tail]), np.vstack([new_hi, tail])
            y_lo, y_hi = self.map.value(np.concatenate([y_lo, u_lo]), np.concatenate([y_hi, u_hi]))
        return y_lo, y_hi, d_lo[:n], d_hi[:n]

    def flow(self, x_lo, x_hi, u_lo, u_hi):
        """:func:`_flow_box` of every plant of the box (the parameters held in it)."""
        return _flow_box(self.map, x_lo, x_hi, u_lo, u_hi)


class _StagewiseRK4:
    """One classical RK4 step y = x + h/6 (k1 + 2 k2 + 2 k3 + k4) of x' = rate(x, u, theta), bounded over boxes stage
    by stage from the rate's own interval Jacobian and Hessian (the chain rule through the stages), with the float
    step and Jacobian beside. The functions take boxes over (x, u, theta) and return flattened enclosures, as
    :func:`safe_envs.intervals.interval_function` does: the value (n), the Jacobian in (x, u) (n (n + m)) or, with
    ``parameters_too``, in (x, u, theta), and the Hessian in (x, u) (n (n + m)^2). Products of intervals are taken in
    midpoint-radius form, each sum's rounding bounded."""

    _STAGES = ((0.0, 1.0), (0.5, 2.0), (0.5, 2.0), (1.0, 1.0))  # (the stage's step from x, its weight)

    def __init__(self, rate, state_symbols, inputs, theta, h: float, parameters_too: bool = False):
        self.n, self.m, self.p, self.h = len(state_symbols), len(inputs), len(theta), float(h)
        by = tuple(state_symbols) + tuple(inputs) + (tuple(theta) if parameters_too else ())
        zt = tuple(state_symbols) + tuple(inputs) + tuple(theta)
        self.width = len(by)
        try:
            self._rate = interval_function(list(rate), zt)
            self._rate_jacobian = interval_function([sympy.diff(e, v) for e in rate for v in by], zt)
            self._rate_hessian = None if parameters_too else interval_function(
                [sympy.diff(e, v, w) for e in rate for v in by for w in by], zt)
        except UnsupportedExpressionError as error:
            raise UnsupportedBarrierError(f"the plant's dynamics cannot be bounded: {error}") from error
        self._rate_float = sympy.lambdify(zt, list(rate), modules="math", cse=True)
        self._rate_jacobian_float = sympy.lambdify(zt, [sympy.diff(e, v) for e in rate for v in by], modules="math",
                                                   cse=True)
        self._last = None  # the last box's bounds: value, Jacobian and Hessian are asked for one box in turn

    def _bounds(self, z_lo, z_hi):
        key = (z_lo.tobytes(), z_hi.tobytes())
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        n, h, w = self.n, self.h, self.width
        rest_lo, rest_hi = z_lo[n:], z_hi[n:]
        x = _midpoint_radius(z_lo[:n], z_hi[:n])
        identity = (np.eye(n, w), np.zeros((n, w)))
        tail = np.zeros((w - n, w))
        tail[:, n:] = np.eye(w - n)
        tail = (tail, np.zeros_like(tail))
        second = self._rate_hessian is not None
        k = dk = hk = None
        total = None
        for step, weight in self._STAGES:
            if k is None:
                y, dy, hy = x, identity, (np.zeros((n, w, w)), np.zeros((n, w, w)))
            else:
                y, dy = _mr_add(x, k, step * h), _mr_add(identity, dk, step * h)
                hy = _mr_scale(hk, step * h) if second else None
            y_lo, y_hi = _from_midpoint_radius(*y)
            box = (np.concatenate([y_lo, rest_lo]), np.concatenate([y_hi, rest_hi]))
            k = _midpoint_radius(*self._rate(*box))
            jr = _midpoint_radius(*(v.reshape(n, w) for v in self._rate_jacobian(*box)))
            dp = (np.vstack([dy[0], tail[0]]), np.vstack([dy[1], tail[1]]))
            dk = _mr_product("ij,jk->ik", jr, dp)
            if second:
                hr = _midpoint_radius(*(v.reshape(n, w, w) for v in self._rate_hessian(*box)))
                curvature = _mr_product("ikl,lq->ikq", _mr_product("ijl,jk->ikl", hr, dp), dp)
                hk = _mr_add(curvature, _mr_product("ij,jkl->ikl", (jr[0][:, :n], jr[1][:, :n]), hy))
            if total is None:
                total = [_mr_scale(k, weight), _mr_scale(dk, weight), _mr_scale(hk, weight) if second else None]
            else:
                total = [_mr_add(total[0], k, weight), _mr_add(total[1], dk, weight),
                         _mr_add(total[2], hk, weight) if second else None]
        value = _from_midpoint_radius(*_mr_add(x, total[0], h / 6))
        jacobian = _from_midpoint_radius(*_mr_add(identity, total[1], h / 6))
        hessian = _from_midpoint_radius(*_mr_scale(total[2], h / 6)) if second else None
        self._last = (key, (value, jacobian, hessian))
        return self._last[1]

    def value(self, z_lo, z_hi):
        return self._bounds(np.asarray(z_lo, float), np.asarray(z_hi, float))[0]

    def jacobian(self, z_lo, z_hi):
        lo, hi = self._bounds(np.asarray(z_lo, float), np.asarray(z_hi, float))[1]
        return lo.ravel(), hi.ravel()

    def hessian(self, z_lo, z_hi):
        lo, hi = self._bounds(np.asarray(z_lo, float), np.asarray(z_hi, float))[2]
        return lo.ravel(), hi.ravel()

    def value_float(self, *z):
        """The RK4 step at z = (x, u, theta), as a list."""
        n, h = self.n, self.h
        x, rest = np.array(z[:n], dtype=float), z[n:]
        k1 = np.array(self._rate_float(*x, *rest))
        k2 = np.array(self._rate_float(*(x + 0.5 * h * k1), *rest))
        k3 = np.array(self._rate_float(*(x + 0.5 * h * k2), *rest))
        k4 = np.array(self._rate_float(*(x + h * k3), *rest))
        return list(x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4))

    def jacobian_float(self, *z):
        """The RK4 step's Jacobian in (x, u) at z, flattened, by the chain rule through the stages."""
        n, h, w = self.n, self.h, self.width
        x, rest = np.array(z[:n], dtype=float), z[n:]
        identity, tail = np.eye(n, w), np.eye(w)[n:]
        k = dk = None
        total_dk = np.zeros((n, w))
        for step, weight in self._STAGES:
            y, dy = (x, identity) if k is None else (x + step * h * k, identity + step * h * dk)
            k = np.array(self._rate_float(*y, *rest))
            dk = np.array(self._rate_jacobian_float(*y, *rest)).reshape(n, w) @ np.vstack([dy, tail])
            total_dk += weight * dk
        return list((identity + (h / 6.0) * total_dk).ravel())


def _midpoint_radius(lo, hi):
    """(m, r) with [lo, hi] inside [m - r, m + r]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    finite = np.isfinite(lo) & np.isfinite(hi)
    with np.errstate(invalid="ignore"):
        middle = np.where(finite, (lo + hi) / 2, 0.0)
        return middle, np.where(finite, _up(np.maximum(hi - middle, middle - lo)), np.inf)


def _from_midpoint_radius(middle, radius):
    return _down(middle - radius), _up(middle + radius)


_EPS = np.finfo(float).eps


def _mr_scale(a, factor: float):
    middle = factor * a[0]
    return middle, _up(abs(factor) * a[1] + _EPS * np.abs(middle))


def _mr_add(a, b, factor: float = 1.0):
    """a + factor b, with the rounding of the products and the sum bounded."""
    middle = a[0] + factor * b[0]
    spread = a[1] + abs(factor) * b[1]
    return middle, _up(spread + 4 * _EPS * (np.abs(a[0]) + abs(factor) * np.abs(b[0]) + spread))


def _mr_product(spec: str, a, b):
    """einsum(spec) of two midpoint-radius intervals: every product of their members lies within it (the products'
    and the sums' rounding bounded by a multiple of eps times the sum of magnitudes)."""
    middle = np.einsum(spec, a[0], b[0])
    spread = (np.einsum(spec, np.abs(a[0]), b[1]) + np.einsum(spec, a[1], np.abs(b[0]))
              + np.einsum(spec, a[1], b[1]))
    magnitude = np.einsum(spec, np.abs(a[0]) + a[1], np.abs(b[0]) + b[1])
    terms = max(a[0].shape[-1], b[0].shape[0], 1)
    return middle, _up(spread + 4 * (terms + 2) * _EPS * magnitude)


def _down(v):
    return np.nextafter(v, -np.inf)


def _up(v):
    return np.nextafter(v, np.inf)


def _interval_matmul(a_lo, a_hi, b_lo, b_hi):
    """An enclosure of {A B : A in [a_lo, a_hi], B in [b_lo, b_hi]}, with the sums' rounding bounded."""
    products = np.stack([a_lo[:, :, None] * b_lo[None], a_lo[:, :, None] * b_hi[None],
                         a_hi[:, :, None] * b_lo[None], a_hi[:, :, None] * b_hi[None]])
    lo, hi = products.min(axis=0), products.max(axis=0)
    slack = 4 * np.finfo(float).eps * a_lo.shape[1] * np.abs(products).max(axis=0).sum(axis=1)
    return lo.sum(axis=1) - slack, hi.sum(axis=1) + slack


def find_equilibria(plant: ControlAffinePlant, sampled_model: SampledModel, seeds=None, search_box: float = math.pi,
                    n_seeds: int = 64, seed: int = 0, tolerance: float = 1e-10, _period=None,
                    inputs: tuple | None = None) -> list[Equilibrium]:
    """The plant's unforced rest points, F(x, 0) = x, found by least squares (scipy) from ``seeds`` (default
    the origin and ``n_seeds`` points drawn uniformly in [-search_box, search_box]^n), without repeats (within
    1e-3 in every entry). With ``inputs = (u_lo, u_hi)``, forced ones, F(x, u) = x with the input held in that box
    (solved for x and u together; a seed's input is drawn in the box)."""
    from scipy.optimize import least_squares

    period = _PeriodMap(plant, sampled_model) if _period is None else _period
    n, m = plant.n_states, plant.n_inputs
    rng = np.random.default_rng(seed)
    if seeds is None:
        seeds = np.vstack([np.zeros(n), rng.uniform(-search_box, search_box, (n_seeds, n))])
    found: list[tuple[np.ndarray, np.ndarray]] = []
    for start in np.atleast_2d(np.asarray(seeds, dtype=float)):
        if inputs is None:
            u = np.zeros(m)
            x = least_squares(lambda y: (period.step(y, u) - y) / period.h, start, xtol=1e-15, ftol=1e-15,
                              gtol=1e-15).x
        else:
            u_lo, u_hi = (np.asarray(v, dtype=float) for v in inputs)
            guess = np.concatenate([start, rng.uniform(u_lo, u_hi)])
            solution = least_squares(lambda z: (period.step(z[:n], z[n:]) - z[:n]) / period.h, guess,
                                     bounds=(np.concatenate([np.full(n, -np.inf), u_lo]),
                                             np.concatenate([np.full(n, np.inf), u_hi])),
                                     method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
            x, u = solution[:n], solution[n:]
        # Repeats within 1e-3 are one (a continuum of rest points, a chain's position, gives one per seed).
        if np.max(np.abs(period.step(x, u) - x)) / period.h <= tolerance and all(
                np.max(np.abs(x - other)) > 1e-3 for other, _ in found):
            found.append((x, u.copy()))
    return [Equilibrium(x, u) for x, u in found]


class LinearisedBackup(BackupController):
    """LQR at the plant's equilibria, each with its proven invariant set (see the module's docstring).

    Parameters
    ----------
    plant : ControlAffinePlant
        The model (any control-affine plant).
    sampled_model : SampledModel
        How the environment steps it over one control period: the law is designed for, and its sets proven under,
        that integrator.
    u_min, u_max : array_like, shape (m,)
        The finite action bounds.
    equilibria : sequence of Equilibrium or of (state, input) pairs, optional
        The rest points to hold; default :func:`find_equilibria`, the unforced ones, or, where none of them is inside
        the plant's barrier, the forced ones inside it (held by an input within the saturation's linear part).
    state_weight, input_weight : float or array_like
        LQR weights: Q = diag(state_weight), R = diag(input_weight) (scalars: times the identity). By default each
        equilibrium gets two designs, R = I and Bryson's rule (1 / half-width^2 of each input's box, so that a full
        input costs what a unit state error does), and keeps the one whose proven set, before any barrier, is the
        larger in volume. Neither suits every plant: with R = I the arm's 600 N m LQR contracts by 1.8e-6 a 0.5 ms
        period, too little to prove any set against rounding (Bryson's: 1.2e-4, and its upright sets are proven);
        on the cart Bryson's rule certified 0.320 of the sampled states where R = I certifies 0.950
        (scripts/compare_backups.py).
    horizon : float
        Default rollout horizon [s] of a certificate.
    linear_fraction : float
        See :func:`safe_envs.backup.soft_saturation`.
    max_anchors : int
        At most this many equilibria are kept (nearest the origin first; forced ones, the most clearance first).
    braking : {"lqr", "damping"}
        The law outside the proven sets (see :meth:`braking_law`). Measured by the certified share of random safe
        states (200 draws; the pendulum's theta in [pi - 1.5, pi + 0.6] rad and its rate in [-3, 3] rad/s, the others in
        their boxes of examples/nonlinear_plants.py): the saturated LQR, 0.925 / 0.905 / 0.750 on the pendulum, Van der
        Pol and the spring chain; damping with d = 10, 0.945 / 0.16 / 0.0. Damping helps a pendulum a little and
        fails where the energy it removes is not what keeps the plant out of the sets, so the LQR is the default.
    damping : float
        The damping gain d of ``braking="damping"`` [input units per (rate units)^2 of g's rows].

    Raises
    ------
    ValueError
        For non-finite bounds or weights.
    """

    def __init__(self, plant: ControlAffinePlant, sampled_model: SampledModel, u_min, u_max, equilibria=None,
                 state_weight=1.0, input_weight=None, horizon: float = 10.0, linear_fraction: float = 0.5,
                 max_anchors: int = 8, braking: str = "lqr", damping: float = 10.0):
        import control  # python-control for the Riccati equation; a heavy import

        self.plant, self.sampled_model = plant, sampled_model
        n, m = plant.n_states, plant.n_inputs
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=float), (m,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (m,)).copy()
        if not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all() and np.all(self.u_min < self.u_max)):
            raise ValueError(f"u_min and u_max must be finite with u_min < u_max; got {self.u_min} and {self.u_max}")
        self.horizon, self.linear_fraction = float(horizon), float(linear_fraction)
        self._bounds_check()
        if braking not in ("lqr", "damping"):
            raise ValueError(f"braking must be 'lqr' or 'damping'; got {braking!r}")
        if braking == "damping" and n % 2:
            raise ValueError(f"braking='damping' needs a state of positions then their rates (even dimension); plant "
                             f"{plant.name!r} has {n} states")
        if not (np.isfinite(damping) and damping > 0):
            raise ValueError(f"damping must be a positive finite gain; got {damping!r}")
        self.braking, self.damping = braking, float(damping)
        q = np.diag(np.broadcast_to(np.asarray(state_weight, dtype=float), (n,)))
        if input_weight is None:  # the identity and Bryson's rule, each equilibrium keeping the better (below)
            candidates = [np.ones(m), 1.0 / ((self.u_max - self.u_min) / 2) ** 2]
            if np.allclose(candidates[0], candidates[1], rtol=1e-12):
                candidates = candidates[:1]
        else:
            candidates = [np.broadcast_to(np.asarray(input_weight, dtype=float), (m,))]
        input_weights = [np.diag(c) for c in candidates]
        weights = np.concatenate([np.diag(q), *[np.diag(r) for r in input_weights]])
        if not (np.all(np.isfinite(weights)) and np.all(weights > 0)):
            raise ValueError(f"state_weight and input_weight must be positive and finite; got {state_weight!r} and "
                             f"{input_weight!r}")
        self._map = _PeriodMap(plant, sampled_model)
        forced = False
        if equilibria is None:
            equilibria = find_equilibria(plant, sampled_model, _period=self._map)
            if not any(plant.evaluate_barrier(e.state) > 0 for e in equilibria):
                # No unforced rest point is safe (an arm hanging below its limit): rest points held by an input,
                # within the saturation's linear part less a tenth of it (room for the law), the safe ones first.
                centre, half = (self.u_max + self.u_min) / 2, (self.u_max - self.u_min) / 2
                room = 0.9 * self.linear_fraction * half
                held = find_equilibria(plant, sampled_model, _period=self._map, inputs=(centre - room, centre + room))
                equilibria = [e for e in held if plant.evaluate_barrier(e.state) > 0]
                forced = True  # ordered by clearance below
        points = [e if isinstance(e, Equilibrium) else Equilibrium(np.asarray(e[0], float), np.asarray(e[1], float))
                  for e in equilibria]
        if forced:
            points.sort(key=lambda e: -plant.evaluate_barrier(e.state))  # the most clearance first
        else:
            points.sort(key=lambda e: float(np.linalg.norm(e.state)))
        self.designs = []  # (equilibrium, K, P) of each stabilisable equilibrium
        for point in points[:max_anchors]:
            a, b = self._map.linearisation(point.state, point.input)
            options = []
            for r in input_weights:
                try:
                    gain, riccati, _ = control.dlqr(a, b, q, r)
                except (ValueError, np.linalg.LinAlgError, control.ControlArgument):
                    continue
                options.append((np.asarray(gain, float), np.asarray(riccati, float)))
            if len(options) > 1:
                # The design whose proven set (unsaturated and invariant, before any barrier) is the larger, by
                # log volume n/2 log c - 1/2 log det P: R = I suits a cart's few newtons, Bryson's rule the arm's
                # 600 N m, where R = I's LQR contracts too slowly to prove any set against rounding.
                options.sort(key=lambda option: -self._log_volume(point, *option))
            if options:
                self.designs.append((point, *options[0]))
        self.directions = self._families()
        if not self.designs:
            raise NoBackupError(f"no equilibrium of plant {plant.name!r} is stabilisable through its linearisation "
                                f"(tried {len(points)}): give backup= a safe_envs.backup.BackupController of your "
                                "own, or backup=None for the bare ECBF")
        self.anchor_symbols = tuple(sympy.symbols(f"anchor0:{n + m + m * n + n * n + 1}", real=True))
        self._levels: dict = {}
        self._ranges: dict = {}
        # Constant anchors are ordered by the certificate; a family's anchor follows the state, and comes first.
        self.nearest_first = not any(d is not None for d in self.directions)

    def _log_volume(self, point, gain, riccati) -> float:
        """log of the volume (up to a constant) of the design's largest proven set without barriers; -inf if none."""
        c = self._proven_level(point, gain, riccati, [], [])
        if c <= 0:
            return -math.inf
        sign, log_det = np.linalg.slogdet(riccati)
        return 0.5 * len(point.state) * math.log(c) - 0.5 * log_det if sign > 0 else -math.inf

    def _families(self) -> list:
        """For each design, the direction r along which it is one of a family of equilibria x* + s r with the same
        law (the period map commutes with the shift: F(x + s r, u) = F(x, u) + s r, checked symbolically), or
        None; designs on another's family line are dropped."""
        x = self.plant.state_symbols
        directions, kept = [], []
        for point, gain, riccati in self.designs:
            if any(d is not None and _on_line(point.state - p.state, d) for (p, _, _), d in zip(kept, directions)):
                continue
            a, _ = self._map.linearisation(point.state, point.input)
            _, singular, rows = np.linalg.svd(a - np.eye(len(x)))
            direction = None
            if np.sum(singular < 1e-9) == 1:
                r = rows[-1] / rows[-1][np.argmax(np.abs(rows[-1]))]
                exact = _exact_direction(r)
                if _commutes(self._map.entries, x, exact):
                    direction = np.array([float(v) for v in exact])
            kept.append((point, gain, riccati))
            directions.append(direction)
        self.designs = kept
        return directions

    # The anchor a = (x*, u*, K row by row, P row by row, c): one compiled law for every equilibrium.
    def _parts(self):
        n, m = self.plant.n_states, self.plant.n_inputs
        a = self.anchor_symbols
        x_star = sympy.Matrix(a[:n])
        u_star = sympy.Matrix(a[n:n + m])
        gain = sympy.Matrix(m, n, a[n + m:n + m + m * n])
        riccati = sympy.Matrix(n, n, a[n + m + m * n:-1])
        return x_star, u_star, gain, riccati, a[-1]

    def law(self) -> sympy.Matrix:
        x_star, u_star, gain, _, _ = self._parts()
        return u_star - gain * (self.plant.state_vector - x_star)

    def braking_law(self) -> sympy.Matrix:
        """Outside the proven set: the LQR law (``braking="lqr"``), or damping injection (``braking="damping"``,
        for plants whose state is positions then their rates): u = u* - d g_v(x)' v, the input along which it takes
        the rates' energy out fastest, with g_v the rows of g(x) that drive the rates and d = ``damping``; the
        saturation makes it bang-bang once d g_v' v leaves the box's linear part. Neither needs a proof: the
        certificate's rollouts check where it goes."""
        if self.braking == "lqr":
            return self.law()
        half = self.plant.n_states // 2
        rates = self.plant.state_vector[half:, :]
        _, u_star, _, _, _ = self._parts()
        return u_star - self.damping * self.plant.input_matrix[half:, :].T * rates

    def lyapunov(self) -> sympy.Expr:
        x_star, _, _, riccati, _ = self._parts()
        error = self.plant.state_vector - x_star
        return (error.T * riccati * error)[0, 0]

    def equilibrium(self) -> sympy.Matrix:
        return self._parts()[0]

    def level(self, barriers: Sequence, margin: Sequence[float]) -> sympy.Expr:
        """c, carried in the anchor: :meth:`anchors` proves it for these barriers and margins."""
        return self._parts()[-1]

    def declared_error(self, fractions: dict, state_error=None) -> DeclaredError:
        """The declared error set the robust proofs hold over (:class:`DeclaredError`): the parameters within
        ``fractions`` of ``plant.parameters`` (by name, 0 for those not named), each reading within
        ``state_error`` [state units]."""
        return DeclaredError(self.plant, self.sampled_model, fractions, state_error)

    def levels(self, barriers: Sequence, margin: Sequence[float], error: DeclaredError | None = None) -> list[float]:
        """The proven level c of each designed equilibrium for these barriers and margins (0: none proven); with
        ``error``, the sets are proven robustly invariant for every plant and reading error it declares."""
        key = (tuple(map(str, barriers)), tuple(map(float, margin)), None if error is None else error.key())
        if key not in self._levels:
            margins = list(map(float, margin))
            checks = [self._barrier_bounds(sympy.sympify(b)) for b in barriers]
            affine = [_affine_parts(b, self.plant.state_symbols) for b in barriers]
            levels, ranges = [], []
            for (point, gain, riccati), direction in zip(self.designs, self.directions):
                if direction is not None and error is not None and not error.commutes(direction):
                    direction = None  # the shift is not a symmetry of every plant of the box
                if direction is None or any(part is None for part in affine):
                    levels.append(self._proven_level(point, gain, riccati, checks, margins, error))
                    ranges.append(None)
                else:
                    c, shifts = self._family_level(point, gain, riccati, direction, affine, margins, error)
                    levels.append(c)
                    ranges.append(shifts)
            self._levels[key], self._ranges[key] = levels, ranges
        return self._levels[key]

    def ranges(self, barriers: Sequence, margin: Sequence[float], error: DeclaredError | None = None) -> list:
        """Per design, the shifts (s_lo, s_hi) of its family whose sets keep the barriers (see the module's
        docstring), or None for a design that is not a family (under ``error``: of every plant of the box)."""
        self.levels(barriers, margin, error)
        return self._ranges[(tuple(map(str, barriers)), tuple(map(float, margin)),
                             None if error is None else error.key())]

    def _family_level(self, point, gain, riccati, direction, affine, margins, error=None):
        """(c, (s_lo, s_hi)) for a family x* + s r under affine barriers g' x + beta: c proven without the barriers
        (conditions 1 and 2 do not depend on s), then the shifts for which every barrier keeps its margin on
        S(s, c), g' (x* + s r) + beta - sqrt(c g' P^-1 g) >= margin (and >= 0 over the flow's enclosure between
        samples); c halves until some shift fits."""
        inverse = np.linalg.inv(riccati)
        c = self._proven_level(point, gain, riccati, [], [], error)
        between = self.sampled_model.kind in _CONTINUOUS_KINDS
        while c > 0:
            low, high = -math.inf, math.inf
            radius = _up(np.sqrt(c * np.diag(inverse)))
            flow = self._flow_enclosure(point, gain, radius, error) if between else None
            if between and flow is None:
                c /= 2
                continue
            for (g, beta), m in zip(affine, margins):
                slope = float(g @ direction)
                clearance = float(g @ point.state) + beta - math.sqrt(c * float(g @ inverse @ g)) * (1 + 1e-9) - m
                if between:  # the affine barrier's least value over the enclosure's box, at s = 0
                    lowest = beta + float(np.sum(np.minimum(g * flow[0], g * flow[1])))
                    clearance = min(clearance, lowest - 1e-12 * (1 + abs(lowest)))
                # slope s + clearance >= 0
                if slope > 0:
                    low = max(low, -clearance / slope)
                elif slope < 0:
                    high = min(high, -clearance / slope)
                elif clearance < 0:
                    low, high = math.inf, -math.inf
            if low <= high:
                return c, (low, high)
            c /= 2
        return 0.0, None

    def anchors(self, barriers: Sequence, margin: Sequence[float]) -> list[sympy.Matrix]:
        """The equilibria with a proven set, as constants; the certificate tries them nearest first in V / c from
        the state (:attr:`nearest_first`).

        Raises
        ------
        NoBackupError
            If no equilibrium has a proven set inside the barriers.
        """
        levels = self.levels(barriers, margin)
        if not any(c > 0 for c in levels):
            raise NoBackupError(
                f"no equilibrium of plant {self.plant.name!r} has a proven invariant set inside the barriers with "
                f"their margins (levels {levels}): give backup= a safe_envs.backup.BackupController of your own, "
                "or backup=None for the bare ECBF")
        ranges = self.ranges(barriers, margin)
        x = self.plant.state_vector
        families, points = [], []
        for (p, k, s), direction, c, shifts in zip(self.designs, self.directions, levels, ranges):
            if c <= 0:
                continue
            rest = [sympy.Float(v) for v in np.concatenate([p.input, k.ravel(), s.ravel(), [c]])]
            if shifts is None:
                points.append(sympy.Matrix([sympy.Float(v) for v in p.state] + rest))
                continue
            # The family's member nearest the state in the metric P, clipped to the shifts that keep the barriers.
            r = sympy.Matrix(direction)
            weights = (r.T * sympy.Matrix(s))
            shift = (weights * (x - sympy.Matrix(p.state)))[0, 0] / float((weights * r)[0, 0])
            if math.isfinite(shifts[0]):
                shift = sympy.Max(shifts[0], shift)
            if math.isfinite(shifts[1]):
                shift = sympy.Min(shifts[1], shift)
            families.append(sympy.Matrix(list(sympy.Matrix(p.state) + shift * r) + rest))
        return families + points  # with no family, constants only: the certificate orders them (nearest_first)

    # ---- the proofs -------------------------------------------------------------------------------------------

    def _barrier_bounds(self, barrier):
        x = self.plant.state_symbols
        gradient = [sympy.diff(barrier, xi) for xi in x]
        hessian = [sympy.diff(barrier, xi, xj) for xi in x for xj in x]
        try:
            return (interval_function([barrier], x), interval_function(gradient, x),
                    interval_function(hessian, x))
        except UnsupportedExpressionError as error:
            raise UnsupportedBarrierError(f"LinearisedBackup cannot bound barrier {barrier}: {error}; give backup= "
                                          "a backup of your own for it, or backup=None for the bare ECBF") from error

    def _proven_level(self, point, gain, riccati, barriers, margins, error=None) -> float:
        """The largest c (to 1 %) for which the three conditions of the module's docstring hold (for every plant
        and reading of ``error``, when given); 0 if none."""
        design = self._design_terms(point, gain, riccati, barriers, error)
        c_max = design.unsaturated_level
        if c_max <= 0:
            return 0.0
        # The levels that pass need not reach down to 0 (the declared rounding is a disturbance that a tiny set
        # cannot absorb): the largest passing level on a halving grid, then bisection up to its double.
        holds = functools.partial(self._holds, design=design, barriers=barriers, margins=margins, error=error)
        for k in range(60):
            if holds(c_max * 0.5**k):
                break
        else:
            return 0.0
        if k == 0:
            return c_max
        low, high = c_max * 0.5**k, c_max * 0.5 ** (k - 1)
        while high / low > 1.01:
            mid = math.sqrt(low * high)
            low, high = (mid, high) if holds(mid) else (low, mid)
        return low

    def _design_terms(self, point, gain, riccati, barriers, error=None) -> _DesignTerms:
        """What the proof of a design's sets needs that does not depend on their size, computed once; with
        ``error``, for every plant of its box (the Jacobian's spread over the box goes into sigma)."""
        inverse = np.linalg.inv(riccati)
        # Condition 1: the largest c for which the law stays in the saturation's linear part on S.
        centre, half = (self.u_max + self.u_min) / 2, (self.u_max - self.u_min) / 2
        room = self.linear_fraction * half - np.abs(point.input - centre)
        spread = np.einsum("ij,jk,ik->i", gain, inverse, gain)
        unsaturated = 0.0 if np.any(room <= 0) else float(np.min(room**2 / np.maximum(spread, 1e-300))) * (1 - 1e-12)
        root = _matrix_sqrt(riccati)
        if error is None:
            delta, (a_lo, a_hi) = self._map.at_centre(point.state, point.input, gain)
            finite = bool(np.all(np.isfinite(a_lo)) and np.all(np.isfinite(a_hi)))
            a_mid, a_rad = (a_lo + a_hi) / 2, (a_hi - a_lo) / 2
            sigma = float(np.linalg.norm(root @ a_mid @ np.linalg.inv(root), 2)) + 1e-9 if finite else math.inf
        else:
            # Over each part of the parameter box, sigma <= ||P^(1/2) A_mid P^(-1/2)|| + || |P^(1/2)| A_rad
            # |P^(-1/2)| || (for |dA| <= A_rad, as the 2-norm of a non-negative matrix grows with its entries); the
            # worst part bounds every plant. The spread goes into sigma, not the box: a_rad is 0 below.
            delta, sigma = np.zeros(self.plant.n_states), 0.0
            inverse_root = np.linalg.inv(root)
            for part in error.parts():
                part_delta, (a_lo, a_hi) = part.at_centre(point.state, point.input, gain)
                if not (np.all(np.isfinite(a_lo)) and np.all(np.isfinite(a_hi))):
                    sigma = math.inf
                    break
                a_mid, a_rad = (a_lo + a_hi) / 2, (a_hi - a_lo) / 2
                spread = np.linalg.norm(np.abs(root) @ a_rad @ np.abs(inverse_root), 2)
                sigma = max(sigma, float(np.linalg.norm(root @ a_mid @ inverse_root, 2) + spread) * (1 + 1e-9) + 1e-9)
                delta = np.maximum(delta, part_delta)
            a_rad = np.zeros((self.plant.n_states, self.plant.n_states))
        at_centre = []  # per barrier: its lower end at x* and its gradient there, (mid, radius)
        for value, gradient, _ in barriers:
            g_lo, g_hi = gradient(point.state, point.state)
            at_centre.append((value(point.state, point.state)[0][0], (g_lo + g_hi) / 2, (g_hi - g_lo) / 2))
        return _DesignTerms(point, gain, riccati, inverse, unsaturated, delta, a_rad, sigma, at_centre)

    def _holds(self, c, *, design: _DesignTerms, barriers, margins, error: DeclaredError | None = None) -> bool:
        """Whether the set {V <= c} meets the three conditions of the module's docstring; with ``error``, for every
        plant and reading error it declares (the module's docstring, "Declared error")."""
        n = self.plant.n_states
        point, gain, riccati, inverse = design.point, design.gain, design.riccati, design.inverse
        if not c <= design.unsaturated_level or not math.isfinite(design.sigma):
            return False
        radius = _up(np.sqrt(c * np.diag(inverse)))
        reading = np.zeros(self.plant.n_inputs) if error is None else _up(np.abs(gain) @ error.state_error)
        if error is not None:  # condition 1 with the law reading within e of the state
            centre, half = (self.u_max + self.u_min) / 2, (self.u_max - self.u_min) / 2
            spread = np.einsum("ij,jk,ik->i", gain, inverse, gain)
            if not np.all(np.abs(point.input - centre) + np.sqrt(c * spread) * (1 + 1e-12) + reading
                          <= self.linear_fraction * half):
                return False
        if error is None:
            hess = self._map.hessian_bound(point.state, point.input, gain, radius)
        else:
            hess = error.map.hessian_bound(point.state, point.input, gain, radius, reading)
        if not np.all(np.isfinite(hess)):
            return False
        # The environment's own rounding (SampledModel.tolerance), a disturbance of every period.
        delta = design.delta + _up(self.sampled_model.tolerance * (1.0 + np.abs(point.state) + radius))
        rho = delta + design.a_rad @ radius + 0.5 * np.einsum("ijk,j,k->i", hess, radius, radius)
        if error is not None and np.any(reading > 0):
            # The law reading within e: F(x, u(x) - K eta, theta) - F(x, u(x), theta) is at most |dF/du| |K| e
            # entrywise, the Jacobian enclosed over the set's box and every plant.
            spread = _up(np.abs(gain) @ radius) + reading
            _, _, d_lo, d_hi = error.enclosure(_down(point.state - radius), _up(point.state + radius),
                                               _down(point.input - spread), _up(point.input + spread))
            d_abs = np.maximum(np.abs(d_lo), np.abs(d_hi))
            m = self.plant.n_inputs
            rho = _up(rho + d_abs[:, n:n + m] @ reading)
        if not np.all(np.isfinite(rho)):
            return False
        if not design.sigma * math.sqrt(c) + math.sqrt(float(rho @ np.abs(riccati) @ rho)) <= math.sqrt(c):
            return False
        x_lo, x_hi = point.state - radius, point.state + radius
        between = self.sampled_model.kind in _CONTINUOUS_KINDS
        flow = self._flow_enclosure(point, gain, radius, error) if between else None
        if between and flow is None:
            return False
        for (value, gradient, hessian), (b_lo, g_mid, g_rad), m in zip(barriers, design.barriers_at_centre, margins):
            h_lo, h_hi = hessian(x_lo, x_hi)
            h_abs = np.maximum(np.abs(h_lo), np.abs(h_hi)).reshape(n, n)
            lowest = (b_lo - math.sqrt(c * float(g_mid @ inverse @ g_mid)) * (1 + 1e-9) - g_rad @ radius
                      - 0.5 * radius @ h_abs @ radius)
            if not lowest >= m:
                return False
            if between:
                y_lo, y_hi = flow
                direct = value(y_lo, y_hi)[0][0]
                gy_lo, gy_hi = gradient(y_lo, y_hi)
                reach = np.maximum(np.abs(y_lo - point.state), np.abs(y_hi - point.state))
                mean_value = b_lo - np.maximum(np.abs(gy_lo), np.abs(gy_hi)) @ reach
                if not max(direct, mean_value) >= 0:
                    return False
        return True

    def _flow_enclosure(self, point, gain, radius, error=None):
        """A box Y holding the flow from the box x* +- radius over one period under the held inputs it implies
        (Y contains the box plus [0, dt] (f + g u)(Y)), or None if the iteration does not close; with ``error``,
        of every plant of its box, the law reading within its e."""
        spread = _up(np.abs(gain) @ radius)
        if error is not None:
            spread = _up(spread + np.abs(gain) @ error.state_error)
            return error.flow(_down(point.state - radius), _up(point.state + radius), _down(point.input - spread),
                              _up(point.input + spread))
        return _flow_box(self._map, point.state - radius, point.state + radius, point.input - spread,
                         point.input + spread)


def _flow_box(period: _PeriodMap, x_lo, x_hi, u_lo, u_hi):
    """A box Y holding the flow from the box [x_lo, x_hi] over one period (``period.dt``) with the input held in
    [u_lo, u_hi], for every plant of ``period``'s parameter box: Y contains [x_lo, x_hi] + [0, dt] (f + g u)(Y),
    found by widening a guess; None if the iteration does not close in 20 tries."""
    x_lo, x_hi = np.asarray(x_lo, float), np.asarray(x_hi, float)
    y_lo, y_hi = x_lo.copy(), x_hi.copy()
    for _ in range(20):
        r_lo, r_hi = period.rates(np.concatenate([y_lo, u_lo]), np.concatenate([y_hi, u_hi]))
        new_lo = _down(x_lo + np.minimum(0.0, period.dt * r_lo))
        new_hi = _up(x_hi + np.maximum(0.0, period.dt * r_hi))
        if np.all(new_lo >= y_lo) and np.all(new_hi <= y_hi):
            return new_lo, new_hi
        width = new_hi - new_lo
        y_lo, y_hi = new_lo - 0.1 * width, new_hi + 0.1 * width
    return None


def _exact_direction(direction) -> list:
    """A direction's entries as rationals (to 1e-9), for the symbolic shift test of :func:`_commutes`."""
    return [sympy.nsimplify(v, tolerance=1e-9, rational=True) for v in direction]


def _commutes(entries, state_symbols, exact) -> bool:
    """Whether the step ``entries`` commutes with shifts along ``exact`` (:func:`_exact_direction`):
    F(x + s r, u) = F(x, u) + s r for every s, checked symbolically."""
    shift = sympy.Symbol("_shift", real=True)
    moved = {xi: xi + shift * ri for xi, ri in zip(state_symbols, exact)}
    return all(_vanishes(e.xreplace(moved) - e - shift * ri) for e, ri in zip(entries, exact))


def _vanishes(expression) -> bool:
    """Whether an expression is identically 0: exactly, or a polynomial whose coefficients are float rounding
    (below 1e-12; the zero-order-hold matrices are floats)."""
    residual = sympy.expand(expression)
    if residual == 0:
        return True
    symbols = sorted(residual.free_symbols, key=str)
    try:
        coefficients = sympy.Poly(residual, *symbols).coeffs() if symbols else [residual]
        return max(abs(float(c)) for c in coefficients) < 1e-12
    except (sympy.PolynomialError, TypeError):
        return sympy.simplify(residual) == 0


def _on_line(offset: np.ndarray, direction: np.ndarray) -> bool:
    """Whether ``offset`` is a multiple of ``direction`` (to 1e-6)."""
    along = float(offset @ direction) / float(direction @ direction)
    return bool(np.max(np.abs(offset - along * direction)) <= 1e-6 * (1 + np.max(np.abs(offset))))


def _matrix_sqrt(matrix: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh((matrix + matrix.T) / 2)
    return vectors @ np.diag(np.sqrt(values)) @ vectors.T
