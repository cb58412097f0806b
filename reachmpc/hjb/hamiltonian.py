"""Lax-Friedrichs numerical Hamiltonians (Osher & Fedkiw 2003, sec. 5.3; Osher & Shu 1991;
Mitchell, ToolboxLS manual, ``termLaxFriedrichs``).

For ``W_tau = H(x, grad W)`` (the backward HJB written in time-to-go, see :mod:`.solver`) the
monotone Lax-Friedrichs rate is

    rate = H(x, (p^- + p^+)/2) + sum_i alpha_i (p^+_i - p^-_i) / 2,

``p^-``/``p^+`` the left/right upwind derivatives and ``alpha_i >= |dH/dp_i|``:

* ``GLOBAL_LF``: ``alpha_i = max_x alpha_i(x)`` over the grid (most dissipative);
* ``LOCAL_LF``: ``alpha_i(x)`` at each node, the tight box bound of
  :meth:`ControlAffineDynamics.dissipation` (Osher & Fedkiw's local LF with the neighbourhood
  reduced to the node, which for dynamics that depend on ``x`` smoothly is their "stencil LF").
"""

from __future__ import annotations

import enum

from .options import parse_option


class Dissipation(enum.Enum):
    GLOBAL_LF = "global_lf"
    LOCAL_LF = "local_lf"

    @classmethod
    def parse(cls, value) -> "Dissipation":
        return parse_option(cls, value, "hamiltonian", "numerical Hamiltonian")


def lax_friedrichs_rate(dynamics, coef, alphas, lefts, rights, reverse: bool = False):
    """LF rate from per-axis left/right derivatives (tuples) and dissipation ``alphas``.

    ``reverse=True`` evaluates ``H(x, -p)`` (forward-in-time reach sets, see :mod:`.solver`).
    """
    pbar, diss = [], 0
    for a, lo, hi in zip(alphas, lefts, rights):
        m = 0.5 * (lo + hi)
        pbar.append(-m if reverse else m)
        diss = diss + a * (0.5 * (hi - lo))
    return dynamics.hamiltonian(coef, tuple(pbar)) + diss
