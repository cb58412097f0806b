"""The neighbour payload of :func:`reachmpc.control.messages.encode_state` as bytes, and back.

Layout (little-endian), as documented there: ``uint32`` time stamp in ms, ``uint16`` plan period in
ms, ``uint8`` format version (1), one spare byte, the state ``x, y, psi, u, v, r`` as ``float32``,
then each plan step ``(tau_u, tau_r)`` as ``float16``. A bare state is 32 bytes, a state with an
8-step plan 64 bytes: one EvoLogics instant message (``UamTxFrame.data``). The float64 payload
``encode_state`` returns already holds exactly these rounded values, so
``from_bytes(to_bytes(p)) == p``.
"""

from __future__ import annotations

import struct

import numpy as np

from reachmpc.control.messages import EVOLOGICS_IM_MAX_BYTES
from reachmpc.vehicle.model import NU, NX

VERSION = 1
_HEAD = struct.Struct("<IHBB")


def to_bytes(payload) -> bytes:
    """Bytes of an ``encode_state`` payload ``[stamp, plan_dt, x (6), plan (k*2)]``."""
    p = np.asarray(payload, dtype=float)
    if p.size < 2 + NX or (p.size - 2 - NX) % NU:
        raise ValueError(f"payload of length {p.size} is not an encoded state")
    if not (0 <= p[0] < 2**32 / 1000 and 0 <= p[1] < 2**16 / 1000):
        raise ValueError(f"time stamp {p[0]} s or plan period {p[1]} s out of the wire range")
    head = _HEAD.pack(int(round(p[0] * 1000)), int(round(p[1] * 1000)), VERSION, 0)
    out = head + p[2:2 + NX].astype("<f4").tobytes() + p[2 + NX:].astype("<f2").tobytes()
    if len(out) > EVOLOGICS_IM_MAX_BYTES:
        raise ValueError(f"payload of {len(out)} bytes exceeds an instant message ({EVOLOGICS_IM_MAX_BYTES} bytes)")
    return out


def from_bytes(data: bytes) -> np.ndarray:
    """Inverse of :func:`to_bytes`; ``ValueError`` for anything that is not such a frame."""
    data = bytes(data)
    n_plan = len(data) - _HEAD.size - 4 * NX
    if n_plan < 0 or n_plan % (2 * NU):
        raise ValueError(f"frame of {len(data)} bytes is not a reachmpc state message")
    stamp_ms, dt_ms, version, _ = _HEAD.unpack_from(data)
    if version != VERSION:
        raise ValueError(f"state message format version {version}, this reachmpc reads {VERSION}")
    x = np.frombuffer(data, "<f4", NX, _HEAD.size).astype(float)
    plan = np.frombuffer(data, "<f2", n_plan // 2, _HEAD.size + 4 * NX).astype(float)
    return np.concatenate([[stamp_ms / 1000.0, dt_ms / 1000.0], x, plan])
