"""Line-of-sight slot tracker: the autopilot-style baseline every MPC must beat."""

from __future__ import annotations

import math

import numpy as np

from reachmpc.control.interface import Controller, Decision
from reachmpc.vehicle.frames import wrap_angle


class SlotTracker(Controller):
    """Line-of-sight slot tracker: a simple autopilot-style baseline (no communication).

    Heading command ``psi_d = psi_ref + atan(e_cross / lookahead)`` steers onto the slot's track,
    the speed command ``u_d = u_ref + k_along e_along`` closes the along-track gap; thrust is the
    trim for ``u_d`` plus a proportional term, the yaw moment a PD law on heading with feed-forward.
    Commands are clipped to the actuator box of the parameter set.
    """

    name = "los"

    def __init__(self, lookahead: float = 8.0, k_along: float = 0.15, k_u: float = 20.0,
                 k_psi: float = 6.0, k_r: float = 4.0):
        self.lookahead, self.k_along, self.k_u, self.k_psi, self.k_r = lookahead, k_along, k_u, k_psi, k_r

    def step(self, t, state, inbox, obstacles=()):
        sc, i, p = self.setup.scenario, self.setup.index, self.setup.params
        xr, taur = sc.reference_at(t)
        xr, taur = xr[i], taur[i]
        c, s = math.cos(xr[2]), math.sin(xr[2])
        dx, dy = xr[0] - state[0], xr[1] - state[1]
        e_along, e_cross = c * dx + s * dy, -s * dx + c * dy
        psi_d = xr[2] + math.atan2(e_cross, self.lookahead)
        u_d = float(np.clip(xr[3] + self.k_along * e_along, 0.2, 1.6))
        tau_u = p.trim_thrust(u_d) + self.k_u * (u_d - state[3])
        e_psi = float(wrap_angle(psi_d - state[2]))
        tau_r = taur[1] + p.m33 * (self.k_psi * e_psi + self.k_r * (xr[5] - state[5]))
        tau = np.clip([tau_u, tau_r], p.tau_lb, p.tau_ub)
        return Decision(tau=tau, info={"e_along": e_along, "e_cross": e_cross})
