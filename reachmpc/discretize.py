"""Linearisation and exact zero-order-hold discretisation, seed eq. (2.4).

About a point ``(x0, tau0)`` the model (2.1) is ``xdot ~ A x + B tau + c`` with
``c = f(x0, tau0) - A x0 - B tau0`` (non-zero when the point is not an equilibrium). Holding
``tau`` constant over the sampling period ``T`` gives the exact discrete model

    x_{k+1} = Phi(T) x_k + Psi(T) tau_k + gamma(T),

read off one matrix exponential of the augmented generator (Van Loan 1978)::

    expm(T [[A, B, c], [0, 0, 0]]) = [[Phi, Psi, gamma], [0, I, 0], [0, 0, 1]].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .model import NU, NX, VehicleParams, dynamics, jacobians


@dataclass(frozen=True)
class DiscreteModel:
    """``x_{k+1} = Phi x_k + Psi tau_k + gamma`` (arrays may carry leading batch axes)."""

    Phi: np.ndarray
    Psi: np.ndarray
    gamma: np.ndarray

    def __call__(self, x, tau):
        return (
            np.einsum("...ij,...j->...i", self.Phi, x)
            + np.einsum("...ij,...j->...i", self.Psi, tau)
            + self.gamma
        )


def linearize(x0, tau0, p: VehicleParams, current=(0.0, 0.0)):
    """Return ``A, B, c`` of the affine model of (2.1) about ``(x0, tau0)`` (batched)."""
    x0 = np.asarray(x0, dtype=float)
    tau0 = np.asarray(tau0, dtype=float)
    A, B = jacobians(x0, tau0, p)
    f = dynamics(x0, tau0, p, current)
    c = f - np.einsum("...ij,...j->...i", A, x0) - np.einsum("...ij,...j->...i", B, tau0)
    return A, B, c


def zoh(A, B, c, T: float) -> DiscreteModel:
    """Exact ZOH discretisation of ``xdot = A x + B tau + c`` over ``T`` (batched over axis 0)."""
    A = np.asarray(A, dtype=float)
    batch = A.shape[:-2]
    n = NX + NU + 1
    M = np.zeros(batch + (n, n))
    M[..., :NX, :NX] = A
    M[..., :NX, NX : NX + NU] = B
    M[..., :NX, -1] = c
    E = expm(T * M)  # scipy's expm is batched over leading axes
    return DiscreteModel(E[..., :NX, :NX], E[..., :NX, NX : NX + NU], E[..., :NX, -1])


def discretize(x0, tau0, T: float, p: VehicleParams, current=(0.0, 0.0)) -> DiscreteModel:
    """Linearise (2.1) about ``(x0, tau0)`` and discretise exactly with ZOH: Phi(T), Psi(T)."""
    return zoh(*linearize(x0, tau0, p, current), T)
