"""Total-variation-diminishing Runge-Kutta schemes of orders 1-3 (Shu & Osher 1988,
J. Comput. Phys. 77; Osher & Fedkiw 2003, sec. 3.5), written as convex combinations of forward
Euler steps, with a projection (target / constraint / held values) after every stage.
"""

from __future__ import annotations


def tvd_rk_step(w, dt, rate, project, order: int):
    """One step ``w -> w(t + dt)`` of ``w_t = rate(w)``; ``project`` is applied after each stage."""
    e1 = project(w + dt * rate(w))
    if order == 1:
        return e1
    if order == 2:
        return project(0.5 * w + 0.5 * (e1 + dt * rate(e1)))
    e2 = project(0.75 * w + 0.25 * (e1 + dt * rate(e1)))
    return project(w / 3.0 + (2.0 / 3.0) * (e2 + dt * rate(e2)))
