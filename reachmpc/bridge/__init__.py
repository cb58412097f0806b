"""Bridges from a :class:`reachmpc.control.interface.Controller` to a real or simulated vehicle.

:mod:`reachmpc.bridge.imc` speaks LSTS IMC (DUNE) over UDP through the optional ``imcpy`` package
(``pip install reachmpc[imc]``); :mod:`reachmpc.bridge.clock` runs a controller at its sampling
period on wall time; :mod:`reachmpc.bridge.wire` puts the neighbour payload of
:mod:`reachmpc.control.messages` into bytes for an acoustic modem. Design: ``docs/bridge.md``.
"""
