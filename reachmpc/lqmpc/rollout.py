"""The LQ MPC's nominal trajectory and its linearised dynamics along the horizon (seed eq. 2.4).

:meth:`reachmpc.lqmpc.controller.LQMPC._solve` needs, for every vehicle block ``b`` and step
``k = 0..N-1``: the nominal input ``taubar_k = clip(tau_shift_k + K_T e_k)`` (``e_k`` the error
of ``xbar_k`` against the previous prediction, in its heading frame), the exact ZOH model
``Phi_k, Psi_k, gamma_k`` of (2.1) linearised about ``(xbar_k, taubar_k)``, and the next nominal
state ``xbar_{k+1} = Phi_k xbar_k + Psi_k taubar_k + gamma_k``. The recursion is sequential in
``k`` (each point depends on the last), so it is one compiled routine (:func:`nominal_rollout`,
numba) rather than ``N`` rounds of small NumPy calls; :func:`nominal_rollout_reference` is the
same recursion on the NumPy definitions (``plan_frame_error``, ``linearize``, ``zoh``), kept as
the reference the tests compare against (to 1e-9).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from reachmpc.control.lowlevel import plan_frame_error
from reachmpc.vehicle.discretize import discretize_into, linearize, zoh
from reachmpc.vehicle.model import NU, NX, VehicleParams, packed_params

_TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, nogil=True)
def _rollout(x0, target, tau_shift, K, lb, ub, prm, cx, cy, T, xbar, tau_nom, Phi, Psi):
    nV, N = tau_shift.shape[0], tau_shift.shape[1]
    e = np.empty(NX)
    g = np.empty(NX)
    for b in range(nV):
        for j in range(NX):
            xbar[b, 0, j] = x0[b, j]
        for k in range(N):
            xk, tg = xbar[b, k], target[b, k]
            for j in range(NX):
                e[j] = tg[j] - xk[j]
            c, s = math.cos(tg[2]), math.sin(tg[2])
            e0, e1 = e[0], e[1]
            e[0], e[1] = c * e0 + s * e1, -s * e0 + c * e1
            e[2] = (e[2] + math.pi) % _TWO_PI - math.pi
            for i in range(NU):
                acc = tau_shift[b, k, i]
                for j in range(NX):
                    acc += K[i, j] * e[j]
                tau_nom[b, k, i] = min(max(acc, lb[i]), ub[i])
            discretize_into(xk, tau_nom[b, k], T, prm, cx, cy, Phi[b, k], Psi[b, k], g)
            for i in range(NX):
                acc = g[i]
                for j in range(NX):
                    acc += Phi[b, k, i, j] * xk[j]
                for j in range(NU):
                    acc += Psi[b, k, i, j] * tau_nom[b, k, j]
                xbar[b, k + 1, i] = acc


def nominal_rollout(x0, target, tau_shift, K_T, p: VehicleParams, current, T, prm=None):
    """Nominal trajectory and its ZOH models along the horizon (module docstring).

    ``x0`` (nV, 6) initial estimates, ``target`` (nV, N, 6) previous prediction shifted to now,
    ``tau_shift`` (nV, N, 2) shifted plan, ``K_T`` (2, 6) correction gain. Returns ``xbar``
    (nV, N+1, 6), ``tau_nom`` (nV, N, 2), ``Phi`` (nV, N, 6, 6), ``Psi`` (nV, N, 6, 2).
    ``prm`` is :func:`reachmpc.vehicle.model.packed_params` of ``p`` (computed if None).
    """
    nV, N = tau_shift.shape[:2]
    xbar = np.empty((nV, N + 1, NX))
    tau_nom = np.empty((nV, N, NU))
    Phi = np.empty((nV, N, NX, NX))
    Psi = np.empty((nV, N, NX, NU))
    _rollout(np.ascontiguousarray(x0, float), np.ascontiguousarray(target, float),
             np.ascontiguousarray(tau_shift, float), np.ascontiguousarray(K_T, float),
             p.tau_lb, p.tau_ub, packed_params(p) if prm is None else prm,
             float(current[0]), float(current[1]), float(T), xbar, tau_nom, Phi, Psi)
    return xbar, tau_nom, Phi, Psi


def nominal_rollout_reference(x0, target, tau_shift, K_T, p: VehicleParams, current, T):
    """:func:`nominal_rollout` as a Python loop over the horizon of the NumPy definitions
    (``plan_frame_error``, ``linearize``, ``zoh``; batched over the vehicle blocks): the
    reference implementation for the tests, and the LQ MPC's path before it was compiled."""
    nV, N = tau_shift.shape[:2]
    xbar = np.empty((nV, N + 1, NX))
    xbar[:, 0] = x0
    tau_nom = np.empty_like(np.asarray(tau_shift, float))
    Phi = np.empty((nV, N, NX, NX))
    Psi = np.empty((nV, N, NX, NU))
    for k in range(N):
        e = plan_frame_error(target[:, k], xbar[:, k])
        tau_nom[:, k] = np.clip(tau_shift[:, k] + e @ K_T.T, p.tau_lb, p.tau_ub)
        Ph, Ps, gam = zoh(*linearize(xbar[:, k], tau_nom[:, k], p, current), T)
        Phi[:, k], Psi[:, k] = Ph, Ps
        xbar[:, k + 1] = (Ph @ xbar[:, k, :, None] + Ps @ tau_nom[:, k, :, None])[..., 0] + gam
    return xbar, tau_nom, Phi, Psi
