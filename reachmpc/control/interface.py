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

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from reachmpc.vehicle.model import VehicleParams


@dataclass(frozen=True)
class Setup:
    """What a vehicle's controller may know before the mission.

    ``scenario`` is the mission as planned (reference, formation, cost, horizon, vehicle) without
    its obstacles: those reach the controller through :meth:`Controller.step` once they are
    visible. ``communicate`` says whether messages are exchanged at all (the seed's "no
    communication" case), ``predict`` whether neighbour data is predicted through the delay
    (seed sec. 2.3, "a prediction model was used to mitigate the impact of the delay"), and
    ``max_obstacles`` how many obstacles the mission area may hold (so a controller can size its
    problem and compile its obstacle machinery before the mission, not when one appears).
    """

    scenario: "object"  # reachmpc.mission.scenario.Scenario, obstacles removed
    index: int
    communicate: bool = True
    predict: bool = True
    max_obstacles: int = 0

    @classmethod
    def for_vehicle(cls, scenario, index: int) -> "Setup":
        """The setup the simulator hands vehicle ``index`` of ``scenario``."""
        return cls(scenario.with_(obstacles=()), index, communicate=scenario.channel.mode != "none",
                   predict=bool(scenario.channel.predict), max_obstacles=len(scenario.obstacles))

    @property
    def params(self) -> VehicleParams:
        return self.scenario.params

    @property
    def neighbours(self) -> list[int]:
        return self.scenario.form.neighbours(self.index)


@dataclass
class Decision:
    """Output of one upper-layer step of one vehicle.

    ``fallback`` names why the step did not apply its optimiser's own answer (``None``: it did),
    e.g. ``"extended_value"`` (reach-set MPC outside its table) or ``"qp_primal_infeasible"``
    (LQ MPC, shifted previous plan applied); the simulator counts these. ``local_update`` holds the
    statistics of a value-function update started at this step (reach-set MPC, obstacles).
    ``info`` carries controller-specific diagnostics no other stage reads.
    """

    tau: np.ndarray  # (2,) command [tau_u, tau_r]
    message: np.ndarray | None = None  # payload broadcast to neighbours (None: send nothing)
    size_bytes: int = 0
    fallback: str | None = None
    local_update: dict | None = None
    info: dict = field(default_factory=dict)
    #: the plan's own state ``[x, y, psi, u, v, r]`` at ``t + T`` (what an autopilot setpoint
    #: needs, e.g. :mod:`reachmpc.bridge`); None for a controller without a state plan
    planned_state: np.ndarray | None = None


class Controller(ABC):
    """One vehicle's controller (see module docstring)."""

    name = "controller"

    def reset(self, setup: Setup) -> None:
        """Prepare for a new mission; called once before the first :meth:`step`."""
        self.setup = setup

    @abstractmethod
    def step(self, t: float, state: np.ndarray, inbox: list, obstacles: tuple = ()) -> Decision:
        """Upper layer at ``t = k T``: own state estimate ``(6,)``, the messages delivered since
        the last step and the obstacles visible now (:class:`reachmpc.mission.scenario.Obstacle`)."""

    def inner(self, t: float, state: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Lower layer at every simulation step; default: hold the upper layer's ``tau``."""
        return tau
