"""The formation term of (2.3) inside the value function: cooperative modes (docs/design.md 7.1).

Vehicle ``i``'s local problem is the LQ MPC's: itself and its neighbours ``V = {i} u G(i)``, every
vehicle's own tracking cost ``Q`` and the formation edges ``E(V)`` with weight ``L = l I``
(isotropic). With slot-frame position errors ``E`` (one row per vehicle of ``V``) the position part
of the running cost is ``sum_a e_a' Q e_a + l sum_(a,b) |e_a - e_b|^2 = sum_mu (Q + l mu) |P_mu E|^2``
over the eigenvalues ``mu`` of the local graph Laplacian, ``P_mu`` the projector on the eigenspace.
Each mode moves like one vehicle (same dynamics, linear regime), so the joint cost-to-go is the sum
of single-vehicle values with position weight ``Q + l mu``; as a function of ``e_i`` with the
neighbours' errors ``e~_j`` held (the same per step as (2.7)'s neighbour prediction), mode ``mu``
contributes ``V_{Q + l mu}(P_ii (e_i - c_mu)) / P_ii`` with ``c_mu = -sum_{j != i} P_ij e~_j / P_ii``:
a scaled and translated read of a table. The mode ``mu = 0`` (``Q``) is the default table.
"""

from __future__ import annotations

import math

import numpy as np


def local_laplacian(form, i: int):
    """``(members, Lap)``: ``V = {i} u G(i)`` (``i`` first) and the Laplacian of the edges ``E(V)``."""
    members = [i] + [j for j in form.neighbours(i)]
    pos = {v: k for k, v in enumerate(members)}
    Lap = np.zeros((len(members), len(members)))
    for a, b in form.edges:
        if a in pos and b in pos:
            ia, ib = pos[a], pos[b]
            Lap[ia, ia] += 1
            Lap[ib, ib] += 1
            Lap[ia, ib] -= 1
            Lap[ib, ia] -= 1
    return members, Lap


def modes(form, i: int, tol: float = 1e-9):
    """Cooperative modes of vehicle ``i``: list of ``(mu, P_ii, coef)`` with ``coef[j] = P_ij / P_ii``
    for the neighbours (in ``form.neighbours(i)`` order); modes with ``P_ii = 0`` do not involve ``i``."""
    members, Lap = local_laplacian(form, i)
    mu, vec = np.linalg.eigh(Lap)
    out = []
    k = 0
    while k < len(mu):
        grp = [k]
        while k + len(grp) < len(mu) and abs(mu[k + len(grp)] - mu[k]) < 1e-6:
            grp.append(k + len(grp))
        P = sum(np.outer(vec[:, g], vec[:, g]) for g in grp)
        if P[0, 0] > tol:
            m = float(np.mean(mu[grp]))
            m = float(round(m)) if abs(m - round(m)) < 1e-6 else m
            out.append((m, float(P[0, 0]), P[0, 1:] / P[0, 0]))
        k += len(grp)
    return out


def mode_weights(Q, l: float, mu: float) -> list:
    """Table weights of mode ``mu``: ``(Q_a + l mu, Q_c + l mu, Q_psi)``."""
    return [float(Q[0]) + l * mu, float(Q[1]) + l * mu, float(Q[2])]


def check_isotropic(weight) -> float:
    from reachmpc.mission.config import ConfigError

    L = [float(w) for w in weight]
    if not math.isclose(L[0], L[1]):
        raise ConfigError(f"formation.weight: the formation-in-value tables need an isotropic L (equal x and y "
                          f"weights), got {L}; run the reach-set MPC without value_tables for this scenario")
    return L[0]
