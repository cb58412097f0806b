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

_HEADER_BYTES = 8  # uint32 time stamp (ms), uint16 plan period (ms), uint8 version, uint8 spare
_STATE_BYTES = NX * 4  # x, y, psi, u, v, r as float32
_PLAN_STEP_BYTES = NU * 2  # tau_u, tau_r as float16
_HEAD = 2  # payload entries before the state: stamp (s), plan period (s; 0 without a plan)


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


@dataclass(frozen=True)
class StateMessage:
    """A decoded state payload: time stamp (s), state ``(6,)``, planned inputs ``(N, 2)`` or None,
    and the plan period (s; each plan entry holds for ``plan_dt`` from ``stamp + k plan_dt``)."""

    stamp: float
    state: np.ndarray
    plan: np.ndarray | None = None
    plan_dt: float | None = None


def encode_state(t: float, x, plan=None, plan_dt: float | None = None) -> tuple[np.ndarray, int]:
    """Pack a time-stamped state (and optional control plan with its period) into a payload.

    Wire format: an 8-byte header (time stamp as uint32 milliseconds, the plan period as uint16
    milliseconds, a format version and a spare byte), ``x, y, psi, u, v, r`` as float32
    (24 bytes), then each plan step ``(tau_u, tau_r)`` as float16 (4 bytes). A bare state is
    32 bytes and a state with an 8-step plan is 64 bytes, both within an EvoLogics instant message
    (64 bytes; a full IMC EstimatedState is 110 bytes and would take 8.8 s at DUNE's 100 bit/s).
    The plan period travels with the plan, so controllers with different plan steps (the LQ MPC
    plans at ``T``, the reach-set MPC at ``T / S``) predict each other correctly.

    Returns ``(payload, size_bytes)``: ``payload`` is the float64 array
    ``[stamp, plan_dt or 0, x (rounded to float32), plan.ravel() (rounded to float16)]``, exactly
    the values the receiver would decode.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (NX,):
        raise ValueError(f"state must have shape ({NX},), got {x.shape}")
    stamp = round(float(t) * 1000.0) / 1000.0
    n_plan = 0
    if plan is not None:
        plan = np.asarray(plan, dtype=float).reshape(-1, NU)
        n_plan = plan.shape[0]
        if n_plan and (plan_dt is None or not plan_dt > 0):
            raise ValueError("a plan needs its period plan_dt > 0 s")
    out = np.empty(_HEAD + NX + NU * n_plan)  # one buffer, filled in place
    out[0] = stamp
    out[1] = round(float(plan_dt) * 1000.0) / 1000.0 if n_plan else 0.0
    out[_HEAD:_HEAD + NX] = x.astype(np.float32)
    if n_plan:
        out[_HEAD + NX:] = plan.astype(np.float16).ravel()
    return out, _HEADER_BYTES + _STATE_BYTES + _PLAN_STEP_BYTES * n_plan


def decode_state(payload, copy: bool = True) -> StateMessage:
    """Inverse of :func:`encode_state`. ``copy=False``: the state and plan are views of the
    payload (for a caller that copies them itself, e.g. :meth:`NeighbourModel.reset`)."""
    payload = np.asarray(payload, dtype=float)
    if payload.size < _HEAD + NX or (payload.size - _HEAD - NX) % NU:
        raise ValueError(f"payload of length {payload.size} is not an encoded state")
    plan = payload[_HEAD + NX:].reshape(-1, NU) if payload.size > _HEAD + NX else None
    plan_dt = float(payload[1]) if plan is not None else None
    state = payload[_HEAD:_HEAD + NX]
    return StateMessage(float(payload[0]), state.copy() if copy else state, plan, plan_dt)
