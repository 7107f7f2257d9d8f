"""Rapidly exponentially stabilising control Lyapunov functions (RES-CLF) on a plant's tracking output.

For outputs y = h(x) with relative degrees r_1..r_p, the transverse variable eta stacks [y_j, L_f y_j, ...,
L_f^{r_j-1} y_j] (paper eq. 6) and, under u = u* + A(x)^{-1} mu (eqs. 4-5), obeys eta' = F eta + G mu (eqs. 7-8),
with A(x) the decoupling matrix (row j: L_g L_f^{r_j-1} y_j) and mu = L_f^r y + A(x) u. With P the solution of the
Riccati equation F'P + PF - PGG'P + Q = 0 and P_eps = I_eps P I_eps (Ames et al. 2014),
V = eta' P_eps eta and the CLF condition (eq. 10)

    L_F V + L_G V mu + lambda V <= d       (eqs. 11-14)

is one row in u, relaxed by the slack d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from safe_envs.plant import ControlAffinePlant
from wrappers.ecbf import chain_of_integrators
from wrappers.lie_derivatives import lie_derivatives

__all__ = ["CLFRow", "RESCLF"]


@dataclass(frozen=True)
class CLFRow:
    """The CLF condition at one state as a soft row ``a @ u + d >= b``, with the terms it came from."""

    a: np.ndarray  # -L_G V A(x), shape (m,)
    b: float  # L_F V + lambda V + L_G V L_f^r y
    value: float  # V(eta)
    eta: np.ndarray
    decoupling: np.ndarray  # A(x), shape (p, m)
    lie_f_r: np.ndarray  # L_f^r y, shape (p,)


class RESCLF:
    """A RES-CLF for the plant's tracking output (or any output given), with its CLF row.

    Parameters
    ----------
    plant : ControlAffinePlant
    output : sympy.Matrix, optional
        y = h(x), shape (p, 1); default ``plant.output``.
    state_cost : float or ndarray, optional
        Q of the Riccati equation, a scalar times the identity or a matrix (default identity).
    epsilon : float
        eps of the RES-CLF (eps < 1 speeds convergence by 1/eps).
    decay_rate : float, optional
        lambda in V' <= -lambda V. Default lambda_min(Q) / lambda_max(P) / eps, the rate the Riccati solution
        guarantees; for high relative degree this is small, so the paper's examples set it explicitly.
    """

    def __init__(
        self,
        plant: ControlAffinePlant,
        output=None,
        state_cost=None,
        epsilon: float = 1.0,
        decay_rate: float | None = None,
    ):
        output = plant.output if output is None else output
        if output is None:
            raise ValueError(f"plant {plant.name!r} has no tracking output: pass output=")
        self.plant = plant
        self.outputs = [lie_derivatives(plant, y, name=f"output {j}") for j, y in enumerate(output)]
        degrees = [chain.relative_degree for chain in self.outputs]
        blocks = [chain_of_integrators(r) for r in degrees]
        self.F = scipy.linalg.block_diag(*(f for f, _ in blocks))
        self.G = scipy.linalg.block_diag(*(g for _, g in blocks))
        n_eta = self.F.shape[0]
        if state_cost is None:
            state_cost = 1.0
        q = np.asarray(state_cost, dtype=float)
        q = q * np.eye(n_eta) if q.ndim == 0 else q
        if q.shape != (n_eta, n_eta):
            raise ValueError(f"state_cost must be a scalar or a ({n_eta}, {n_eta}) matrix; got shape {q.shape}")
        if not (np.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon must be positive; got {epsilon!r}")
        import control  # here, not at the top: python-control is a heavy import (see wrappers.ecbf)

        riccati, _, _ = control.care(self.F, self.G, q)
        scaling = np.concatenate([epsilon ** -np.arange(r - 1, -1, -1.0) for r in degrees])
        self.P = scaling[:, None] * np.asarray(riccati) * scaling[None, :]
        self.epsilon = float(epsilon)
        if decay_rate is None:
            decay_rate = np.linalg.eigvalsh(q).min() / np.linalg.eigvalsh(np.asarray(riccati)).max() / epsilon
        if not (np.isfinite(decay_rate) and decay_rate > 0):
            raise ValueError(f"decay_rate must be positive; got {decay_rate!r}")
        self.decay_rate = float(decay_rate)
        self._lie_f_v = self.F.T @ self.P + self.P @ self.F  # L_F V = eta' (F'P + PF) eta (eq. 12)

    @property
    def relative_degrees(self) -> tuple[int, ...]:
        """Relative degree of each output."""
        return tuple(chain.relative_degree for chain in self.outputs)

    def row(self, x: np.ndarray, reference: np.ndarray | None = None) -> CLFRow:
        """The CLF condition at ``x`` as a soft row on u.

        ``reference``, shape (p, max r_j + 1): a reference y_r(t) of the output and its time derivatives at this
        instant (row j: y_r,j, y_r,j', ...). The CLF is then on the tracking error y - y_r: eta_j less
        [y_r,j, ..., y_r,j^(r_j - 1)] and mu = y^(r) - y_r^(r), so L_f^r y less y_r^(r). None: y_r = 0, the paper's
        regulation to the constant target.
        """
        etas, lie_f_r, decoupling = [], [], []
        for j, chain in enumerate(self.outputs):
            eta_j, lie_f_r_j, lie_g_j = chain(x)
            if reference is not None:
                r = chain.relative_degree
                eta_j = eta_j - reference[j, :r]
                lie_f_r_j = lie_f_r_j - reference[j, r]
            etas.append(eta_j)
            lie_f_r.append(lie_f_r_j)
            decoupling.append(lie_g_j)
        eta = np.concatenate(etas)
        lie_f_r = np.array(lie_f_r)
        decoupling = np.array(decoupling)
        value = float(eta @ self.P @ eta)
        lie_g_v = 2.0 * eta @ self.P @ self.G  # L_G V (eq. 12), shape (p,)
        return CLFRow(
            a=-lie_g_v @ decoupling,
            b=float(eta @ self._lie_f_v @ eta) + self.decay_rate * value + float(lie_g_v @ lie_f_r),
            value=value,
            eta=eta,
            decoupling=decoupling,
            lie_f_r=lie_f_r,
        )
