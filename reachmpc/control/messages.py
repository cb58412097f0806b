"""Neighbour messages: the envelope the channel carries and the compact state payload.

The seed (sec. 2.3, steps 2-3) exchanges time-stamped states and planned controls over acoustic
modems. EvoLogics S2CR "instant messages" carry at most 64 bytes (DUNE ``Transports/Evologics``;
shared/reference/vehicle_and_channel.md), hence the compact wire format of :func:`encode_state`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reachmpc.vehicle.model import NU, NX

#: Largest EvoLogics S2CR instant message, bytes (DUNE ``Transports/Evologics``).
EVOLOGICS_IM_MAX_BYTES = 64

_STAMP_BYTES = 8  # float64 timestamp
_STATE_BYTES = NX * 4  # x, y, psi, u, v, r as float32
_PLAN_STEP_BYTES = NU * 2  # tau_u, tau_r as float16


@dataclass(frozen=True, eq=False)
class Message:
    """One acoustic message as seen by the receiver.

    Parameters
    ----------
    sender, receiver : int
        Vehicle indices.
    send_time : float
        Time the message left the sender, s.
    payload : numpy.ndarray
        Content (float array, e.g. from :func:`encode_state`).
    size_bytes : int
        Size on the wire; enters the transmission time and DUNE's loss model.
    arrival_time : float
        Time the last bit reaches the receiver, s; never earlier than ``send_time``.
    seq : int
        Per-link sequence number assigned by the channel (duplicates share it).
    duplicate : bool
        True for an extra copy created by the channel's duplication model.
    """

    sender: int
    receiver: int
    send_time: float
    payload: np.ndarray
    size_bytes: int
    arrival_time: float
    seq: int = 0
    duplicate: bool = False

    @property
    def delay(self) -> float:
        """End-to-end delay ``arrival_time - send_time``, s."""
        return self.arrival_time - self.send_time


def encode_state(t: float, x, plan=None) -> tuple[np.ndarray, int]:
    """Pack a time-stamped state (and optional control plan) into a compact payload.

    Wire format: float64 timestamp (8 bytes), ``x, y, psi, u, v, r`` as float32 (24 bytes), then
    each plan step ``(tau_u, tau_r)`` as float16 (4 bytes). A bare state is 32 bytes and a state
    with an 8-step plan is 64 bytes, both within an EvoLogics instant message (64 bytes; a full
    IMC EstimatedState is 110 bytes and would take 8.8 s at DUNE's 100 bit/s).

    Parameters
    ----------
    t : float
        Time stamp of the state, s.
    x : array_like, shape (6,)
        State ``[x, y, psi, u, v, r]``.
    plan : array_like, shape (N, 2), optional
        Planned inputs ``tau_k`` for the periods ``[t + kT, t + (k+1)T)``.

    Returns
    -------
    payload : numpy.ndarray, float64
        ``[t, x (rounded to float32), plan.ravel() (rounded to float16)]``: exactly the values
        the receiver would decode.
    size_bytes : int
        Size of the wire format.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (NX,):
        raise ValueError(f"state must have shape ({NX},), got {x.shape}")
    parts = [np.array([float(t)]), x.astype(np.float32).astype(float)]
    size = _STAMP_BYTES + _STATE_BYTES
    if plan is not None:
        plan = np.asarray(plan, dtype=float).reshape(-1, NU)
        parts.append(plan.astype(np.float16).astype(float).ravel())
        size += _PLAN_STEP_BYTES * plan.shape[0]
    return np.concatenate(parts), size


def decode_state(payload) -> tuple[float, np.ndarray, np.ndarray | None]:
    """Inverse of :func:`encode_state`: ``(t, x, plan)``, ``plan`` is None when absent."""
    payload = np.asarray(payload, dtype=float)
    if payload.size < 1 + NX or (payload.size - 1 - NX) % NU:
        raise ValueError(f"payload of length {payload.size} is not an encoded state")
    plan = payload[1 + NX :].reshape(-1, NU) if payload.size > 1 + NX else None
    return float(payload[0]), payload[1 : 1 + NX].copy(), plan
