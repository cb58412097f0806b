"""Process noise of Table 2.1 and where it enters the model (2.1) (scenario ``[noise]``).

The seed gives its noise only as "Gaussian noise with mean and variance values (0, 0.1),
(0, 0.25) and (0.1, 0.02)" (section 2.3, "Results"); it does not say where it enters or in what
units. :func:`process_noise` offers both readings (docs/design.md section 4):

* ``entry = "acceleration"`` (default): ``w ~ N(mean, variance)`` per vehicle for surge, sway
  (m/s^2) and yaw (rad/s^2), added to ``(udot, vdot, rdot)``. The vehicle's own velocity and
  heading sensors see its effect, so dead reckoning follows it.
* ``entry = "velocity"``: a random water current ``w ~ N(mean, variance)`` per vehicle for north
  and east (m/s), added to ``(xdot, ydot)``. It moves the vehicle over ground without changing
  its water-relative velocities, so dead reckoning does not see it.

``hold`` says how long one draw lasts: ``"period"`` (default) one draw per vehicle and axis per
sampling period ``T``, held over it; ``"step"`` a fresh draw at every simulation step ``dt``
(white at ``1/dt``: its effect on the closed loop is about ``T/dt`` times smaller per unit of
variance, while a mean acts the same either way).
"""

from __future__ import annotations

import numpy as np

from reachmpc.vehicle.model import NX

#: Columns of the state derivative the noise is added to, per entry.
ENTRY_COLUMNS = {"acceleration": slice(3, 6), "velocity": slice(0, 2)}


def process_noise(noise, rng: np.random.Generator, n: int, substeps: int) -> np.ndarray:
    """The additive ``xdot`` disturbance ``(substeps, n, 6)`` of one sampling period, one slice
    per simulation step (zeros without noise).

    ``noise`` is a :class:`reachmpc.mission.scenario.NoiseSection`. ``hold = "period"``: one
    draw held over the period (the slices are one read-only array); ``hold = "step"``: a fresh
    draw at every simulation step ``dt``. With ``entry = "acceleration"`` and ``hold =
    "period"`` the draws are exactly those of the simulator before these options existed (same
    stream, same shape), so earlier results reproduce bit for bit.
    """
    sd = float(np.sqrt(noise.variance))
    if not (sd > 0 or noise.mean != 0):
        return np.broadcast_to(np.zeros((n, NX)), (substeps, n, NX))
    cols = ENTRY_COLUMNS[noise.entry]
    k = cols.stop - cols.start
    if noise.hold == "period":
        one = np.zeros((n, NX))
        one[:, cols] = rng.normal(noise.mean, sd, size=(n, k))
        return np.broadcast_to(one, (substeps, n, NX))
    out = np.zeros((substeps, n, NX))
    out[:, :, cols] = rng.normal(noise.mean, sd, size=(substeps, n, k))
    return out
