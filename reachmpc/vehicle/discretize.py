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


# ---------------------------------------------------------------------------------------------
# Compiled twins (numba): one linearisation + exact ZOH per call, no NumPy dispatch. Same
# algorithm as :func:`linearize` + :func:`zoh` (degree-12 Taylor, scaling and squaring), written
# on the 6 x 9 top block of the augmented generator: its last three rows are zero, so
# ``[[F, G], [0, 0]] @ [[E11, E12], [0, I]] = [[F E11, F E12 + G], [0, 0]]``. Agreement with the
# NumPy path to 1e-12 is tested (tests/test_discretize.py).
# ---------------------------------------------------------------------------------------------

import numba as _nb  # noqa: E402

from reachmpc.vehicle.model import dynamics_into, jacobians_into  # noqa: E402



@_nb.njit(cache=True, nogil=True, inline="always")
def _product_top(F, E, W, n, m):
    """``W = (F_aug @ E_aug)[:n]`` for top blocks ``F, E`` (n, m) of ``[[X11, X12], [0, I]]``:
    ``W = [F11 E11, F11 E12 + F12]``, zero entries of ``F11`` skipped."""
    for i in range(n):
        for j in range(m):
            W[i, j] = F[i, j] if j >= n else 0.0  # F12 @ I
        for l in range(n):
            a = F[i, l]
            if a != 0.0:
                for j in range(m):
                    W[i, j] += a * E[l, j]


@_nb.njit(cache=True, nogil=True)
def zoh_into(A, B, c, T, Phi, Psi, gamma, order=12):
    """Compiled :func:`zoh` of one affine model ``xdot = A x + B tau + c`` over ``T``: writes
    ``Phi`` (6, 6), ``Psi`` (6, 2), ``gamma`` (6,)."""
    n = A.shape[0]
    m = n + B.shape[1] + 1
    F = np.empty((n, m))  # top block of T * [[A, B, c], [0, 0, 0]]
    for i in range(n):
        for j in range(n):
            F[i, j] = T * A[i, j]
        for j in range(B.shape[1]):
            F[i, n + j] = T * B[i, j]
        F[i, m - 1] = T * c[i]
    norm = 0.0
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += abs(F[i, j])
        norm = max(norm, s)
    sq = 0
    if norm > 0.5:
        sq = max(0, int(math.ceil(math.log2(norm / 0.5))))
    scale = 2.0 ** sq
    for i in range(n):
        for j in range(m):
            F[i, j] = F[i, j] / scale
    # Horner: E = I + A/order; E = I + (A @ E) / k  (top block only: E = [[E1, E2], [0, I]])
    E = np.empty((n, m))
    W = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            E[i, j] = F[i, j] / order + (1.0 if i == j else 0.0)
    # Products row by row, ``l`` outside ``j``: each entry still sums its terms in the order
    # l = 0..n-1 after the F12 (or E12) term, as the plain triple loop does (the same values), but
    # the inner loop runs along contiguous rows and skips the zero entries of the row; the
    # generator's A block is 16 of 36 entries nonzero (2.1: positions enter nothing, the heading
    # only the kinematics), and the exponential keeps the zero blocks.
    # Measured on the 2-core dev box (AMD EPYC), one 6 x 9 model: 14.3 -> 4.7 us (issue 10).
    for k in range(order - 1, 0, -1):
        _product_top(F, E, W, n, m)
        for i in range(n):
            for j in range(m):
                W[i, j] = W[i, j] / k + (1.0 if i == j else 0.0)
        E, W = W, E
    for _ in range(sq):  # E @ E on the top block
        _product_top(E, E, W, n, m)
        E, W = W, E
    for i in range(n):
        for j in range(n):
            Phi[i, j] = E[i, j]
        for j in range(B.shape[1]):
            Psi[i, j] = E[i, n + j]
        gamma[i] = E[i, m - 1]


@_nb.njit(cache=True, nogil=True)
def discretize_into(x0, tau0, T, prm, cx, cy, Phi, Psi, gamma):
    """Compiled :func:`discretize` of one vehicle (``prm`` from
    :func:`reachmpc.vehicle.model.packed_params`): linearise (2.1) about ``(x0, tau0)``,
    ``c = f - A x0 - B tau0``, and discretise exactly over ``T`` (eq. 2.4)."""
    A = np.empty((6, 6))
    B = np.empty((6, 2))
    f = np.empty(6)
    jacobians_into(x0, prm, A, B)
    dynamics_into(x0, tau0, prm, cx, cy, f)
    c = np.empty(6)
    for i in range(6):
        s = f[i]
        ax = 0.0
        for j in range(6):
            ax += A[i, j] * x0[j]
        bt = 0.0
        for j in range(2):
            bt += B[i, j] * tau0[j]
        c[i] = s - ax - bt
    zoh_into(A, B, c, T, Phi, Psi, gamma)
