"""reachmpc: model predictive control of AUV formations.

Two controllers behind one interface (:class:`reachmpc.control.interface.Controller`): the seed's
decentralised LQ MPC (section 2.3) and the HJB reach-set MPC (section 2.4), on one vehicle model
(:mod:`reachmpc.vehicle.model`, seed eq. 2.1), one simulator and one acoustic channel.
"""

__version__ = "0.1.0"
