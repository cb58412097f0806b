"""How a controller's objective counts the formation term of (2.3) (docs/design.md 10.27).

The seed's (2.3) is vehicle ``i``'s cost: its tracking and effort and, for every neighbour
``j in G(i)``, the formation term ``||D^ij (y_i - y_j) - d^ij||^2_L``. Table 2.1's total cost C is
that cost summed over the vehicles (:mod:`reachmpc.sim.metrics`), so each edge ``(i, j)`` enters C
twice, once from ``G(i)`` and once from ``G(j)``. Both MPCs plan vehicle ``i`` together with its
neighbours and add the neighbours' tracking and effort terms (docs/lqmpc.md, "Interpretation");
adding the neighbours' whole costs (2.3), formation terms included, counts every edge with both
ends among the planned vehicles twice as well:

* ``"team"`` (default): each such edge weighted ``2 L``, the sum of the planned vehicles' costs
  (2.3), the accounting of C;
* ``"once"``: ``L``, the edge once (the reading before session 27).

Measured on the 2-core dev box (session 27, 10 seeds): the LQ MPC's C is lower with ``"team"`` in
all ten Table 2.1 cells (0.1-3 %), on the dropouts mission and on the four nonlinear missions,
higher on triangle + obstacle (6,048 against 5,749); docs/design.md 10.27 has the table.
"""

from __future__ import annotations

#: The weight of a planned edge's formation term, in units of the scenario's ``L``.
FORMATION_COSTS = {"team": 2.0, "once": 1.0}


def formation_factor(formation_cost: str) -> float:
    """The factor on ``L`` of ``formation_cost`` (:data:`FORMATION_COSTS`); a one-line error
    naming the choices otherwise."""
    try:
        return FORMATION_COSTS[formation_cost]
    except (KeyError, TypeError):
        raise ValueError(f"formation_cost must be one of {sorted(FORMATION_COSTS)} (how the objective counts "
                         f"an edge of (2.3): 'team' at both ends, as Table 2.1's C; 'once'), "
                         f"got {formation_cost!r}") from None
