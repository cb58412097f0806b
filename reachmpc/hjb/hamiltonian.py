"""Lax-Friedrichs numerical Hamiltonians (Osher & Fedkiw 2003, sec. 5.3; Osher & Shu 1991;
Mitchell, ToolboxLS manual, ``termLaxFriedrichs``).

For ``W_tau = H(x, grad W)`` (the backward HJB written in time-to-go, see :mod:`.solver`) the
monotone Lax-Friedrichs rate is

    rate = H(x, (p^- + p^+)/2) + sum_i alpha_i (p^+_i - p^-_i) / 2,

``p^-``/``p^+`` the left/right upwind derivatives and ``alpha_i >= |dH/dp_i|``:

* ``GLOBAL_LF``: ``alpha_i = max_x alpha_i(x)`` over the grid (most dissipative);
* ``LOCAL_LF``: ``alpha_i(x)`` at each node, the tight box bound of
  :meth:`ControlAffineDynamics.dissipation` (Osher & Fedkiw's local LF with the neighbourhood
  reduced to the node, which for dynamics that depend on ``x`` smoothly is their "stencil LF");
* ``LOCAL_LOCAL_LF``: ``alpha_i(x, p)`` bounds ``|dH/dp_i|`` only for ``p`` between the two
  one-sided derivatives at the node (:meth:`Dynamics.dissipation_range`; ToolboxLS's LLLF):
  with a running cost on the control the optimal input is nearly fixed by ``p``, so the
  dissipation drops from the whole actuator range to the local spread, which is what cuts the
  error of a 4-state LQR (docs/design.md 8.4). Recomputed at every stage; the CFL step keeps the
  ``LOCAL_LF`` bound, which is never smaller.
"""

from __future__ import annotations

import enum

from .options import parse_option


class Dissipation(enum.Enum):
    GLOBAL_LF = "global_lf"
    LOCAL_LF = "local_lf"
    LOCAL_LOCAL_LF = "local_local_lf"

    @classmethod
    def parse(cls, value) -> "Dissipation":
        return parse_option(cls, value, "hamiltonian", "numerical Hamiltonian")


def lax_friedrichs_rate(dynamics, coef, alphas, lefts, rights, reverse: bool = False):
    """LF rate from per-axis left/right derivatives (tuples) and dissipation ``alphas``.

    ``reverse=True`` evaluates ``H(x, -p)`` (forward-in-time reach sets, see :mod:`.solver`).
    ``alphas=None``: the local-local coefficients ``dynamics.dissipation_range`` of the box
    spanned by the two derivatives.
    """
    if alphas is None:
        import jax.numpy as jnp

        lo_b = [jnp.minimum(lo, hi) for lo, hi in zip(lefts, rights)]
        hi_b = [jnp.maximum(lo, hi) for lo, hi in zip(lefts, rights)]
        if reverse:
            lo_b, hi_b = [-h for h in hi_b], [-l for l in lo_b]
        alphas = dynamics.dissipation_range(coef, tuple(lo_b), tuple(hi_b))
    pbar, diss = [], 0
    for a, lo, hi in zip(alphas, lefts, rights):
        m = 0.5 * (lo + hi)
        pbar.append(-m if reverse else m)
        diss = diss + a * (0.5 * (hi - lo))
    return dynamics.hamiltonian(coef, tuple(pbar)) + diss
