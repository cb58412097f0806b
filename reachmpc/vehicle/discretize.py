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

import math

import numpy as np

from reachmpc.vehicle.model import NU, NX, VehicleParams, dynamics, jacobians


def expm_batched(M, order: int = 12):
    """Matrix exponential of a batch ``(..., n, n)``: scaling and squaring with a degree-12
    Taylor polynomial (Horner), error below 1e-13 after scaling to norm <= 1/2. For the small
    ZOH generators here it is an order of magnitude faster than a per-matrix Pade loop."""
    M = np.asarray(M, float)
    norm = np.max(np.sum(np.abs(M), axis=-1)) if M.size else 0.0
    sq = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    A = M / 2.0**sq
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    E = eye + A / order
    for k in range(order - 1, 0, -1):
        E = eye + (A @ E) / k
    for _ in range(sq):
        E = E @ E
    return E


@dataclass(frozen=True)
class DiscreteModel:
    """``x_{k+1} = Phi x_k + Psi tau_k + gamma`` (arrays may carry leading batch axes)."""

    Phi: np.ndarray
    Psi: np.ndarray
    gamma: np.ndarray

    def __iter__(self):  # Phi, Psi, gamma = zoh(...)
        return iter((self.Phi, self.Psi, self.gamma))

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
    E = expm_batched(T * M)
    return DiscreteModel(E[..., :NX, :NX], E[..., :NX, NX : NX + NU], E[..., :NX, -1])


def discretize(x0, tau0, T: float, p: VehicleParams, current=(0.0, 0.0)) -> DiscreteModel:
    """Linearise (2.1) about ``(x0, tau0)`` and discretise exactly with ZOH: Phi(T), Psi(T)."""
    return zoh(*linearize(x0, tau0, p, current), T)
