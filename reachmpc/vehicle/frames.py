"""The frames every stage shares: world (NED), body and formation-slot frames (docs/design.md 7).

* world: ``(x, y)`` north/east metres, heading ``psi`` (seed eq. 2.1's ``eta``);
* body: the vehicle's own pose at the origin, heading 0 (where the one-step reach sets of (2.7)
  are tabulated, seed sec. 2.4 "rotations and translations of the Reach set");
* slot: the frame of a formation slot with pose ``(x_s, y_s, psi_s)``; a state's slot-frame error
  is ``e_p = R(psi_s)^T (p - p_s)`` (``e_along, e_cross``), ``e_psi = wrap(psi - psi_s)``, where
  the value tables of (2.8) live.

This module is the one definition of these transforms; the numba kernels of
:mod:`reachmpc.reachset.kernels` carry inline copies (tested against these functions).
"""

from __future__ import annotations

import math

import numpy as np


def _cos_sin(psi):
    """``cos, sin`` of a heading: ``math`` for a scalar (one slot or pose), NumPy for arrays."""
    if np.ndim(psi) == 0:
        a = float(psi)
        return math.cos(a), math.sin(a)
    return np.cos(psi), np.sin(psi)


def wrap_angle(a):
    """Wrap an angle (array) to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def angle_difference(a, b):
    """``a - b`` wrapped to ``(-pi, pi]``, accurate to rounding for nearby angles (used for
    finite differences of headings, where :func:`wrap_angle`'s modulo would lose digits)."""
    return np.angle(np.exp(1j * (np.asarray(a, float) - np.asarray(b, float))))


def rot(psi):
    """Rotation matrices ``R(psi)`` (``psi`` scalar or array ``(...,)`` -> ``(..., 2, 2)``)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_slot(X, slot):
    """Slot-frame error of states ``X`` (``(..., k)``, ``k >= 3``) in the slot ``(x_s, y_s, psi_s)``.

    Returns ``(e_along, e_cross, e_psi, X[..., 3:])``: the position rotated into the slot frame,
    the heading error wrapped to ``[-pi, pi)`` and the remaining (body-velocity) columns unchanged.
    ``slot`` broadcasts against ``X[..., :3]``.
    """
    X = np.asarray(X, np.float64)
    slot = np.asarray(slot, np.float64)
    c, s = _cos_sin(slot[..., 2])
    dx, dy = X[..., 0] - slot[..., 0], X[..., 1] - slot[..., 1]
    out = np.empty(np.broadcast_shapes(X.shape, slot[..., :1].shape[:-1] + (X.shape[-1],)))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(X[..., 2] - slot[..., 2])
    out[..., 3:] = X[..., 3:]
    return out


def points_to_slot(xy, p, psi):
    """World points ``xy`` (V, 2) in the slot frames ``(p (S, 2), psi (S,))``: ``(S, V, 2)``."""
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    dx = xy[None, :, 0] - p[:, None, 0]
    dy = xy[None, :, 1] - p[:, None, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def points_to_world(ep, p, psi):
    """Slot-frame points ``ep`` (N, 2) at slot poses ``(p (S, 2), psi (S,))``: world ``(S, N, 2)``."""
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    x = p[:, None, 0] + c * ep[None, :, 0] - s * ep[None, :, 1]
    y = p[:, None, 1] + s * ep[None, :, 0] + c * ep[None, :, 1]
    return np.stack([x, y], -1)


def body_to_world(pose, body):
    """States ``body`` (``(K, k)``, reached from pose ``(0, 0, 0)``) moved to ``pose = (x, y, psi, ...)``.

    Rotates the position by ``psi``, translates it by ``(x, y)`` and adds ``psi`` to the heading
    (not wrapped); velocity columns (body frame) are unchanged.
    """
    body = np.asarray(body, np.float64)
    c, s = _cos_sin(pose[2])
    world = np.empty_like(body)
    world[..., 0] = pose[0] + c * body[..., 0] - s * body[..., 1]
    world[..., 1] = pose[1] + s * body[..., 0] + c * body[..., 1]
    world[..., 2] = pose[2] + body[..., 2]
    world[..., 3:] = body[..., 3:]
    return world
