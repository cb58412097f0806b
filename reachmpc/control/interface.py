"""The one Controller interface every controller implements.

Decentralisation is structural: the simulator holds one :class:`Controller` per vehicle and gives
vehicle ``i`` only its own state estimate and the messages the acoustic channel has delivered to it
(seed section 2.3, steps 2-3). :meth:`Controller.step` runs at the sampling period ``T`` (the upper,
MPC layer) and returns a :class:`Decision`: the command, an optional message to broadcast to the
formation neighbours, and diagnostics. :meth:`Controller.inner` is the lower, fast layer, called at
every simulation step ``dt`` between two MPC steps; by default it holds the command (zero-order
hold). The simulator calls exactly these methods and never branches on the controller type.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from reachmpc.vehicle.model import VehicleParams, wrap_angle


@dataclass(frozen=True)
class Setup:
    """What a vehicle's controller knows before the mission: scenario and its own index."""

    scenario: "object"  # reachmpc.mission.scenario.Scenario
    index: int

    @property
    def params(self) -> VehicleParams:
        return self.scenario.params

    @property
    def neighbours(self) -> list[int]:
        return self.scenario.form.neighbours(self.index)


@dataclass
class Decision:
    """Output of one upper-layer step of one vehicle."""

    tau: np.ndarray  # (2,) command [tau_u, tau_r]
    message: np.ndarray | None = None  # payload broadcast to neighbours (None: send nothing)
    size_bytes: int = 0
    info: dict = field(default_factory=dict)


class Controller(ABC):
    """One vehicle's controller (see module docstring)."""

    name = "controller"

    def reset(self, setup: Setup) -> None:
        """Prepare for a new mission; called once before the first :meth:`step`."""
        self.setup = setup

    @abstractmethod
    def step(self, t: float, state: np.ndarray, inbox: list) -> Decision:
        """Upper layer at ``t = k T``: own state estimate ``(6,)`` and delivered messages."""

    def inner(self, t: float, state: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Lower layer at every simulation step; default: hold the upper layer's ``tau``."""
        return tau
