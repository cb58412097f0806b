"""Total-variation-diminishing Runge-Kutta schemes of orders 1-3 (Shu & Osher 1988,
J. Comput. Phys. 77; Osher & Fedkiw 2003, sec. 3.5), written as convex combinations of forward
Euler steps, with a projection (target / constraint / held values) after every stage.
"""

from __future__ import annotations


def tvd_rk_step(w, dt, rate, project, order: int, extend=None, center=None):
    """One step ``w -> w(t + dt)`` of ``w_t = rate(w)``; ``project`` is applied after each stage.

    With ``extend`` / ``center`` (the solver's padded buffer): every stage value is extended once
    (``extend(w)``, ghost / halo rows around it), ``rate`` takes the extended buffer and the
    stage's own value is read back as ``center(ext)``, so each stage value has one consumer and
    is written once, straight into the buffer the next stage reads.
    """
    if extend is None:
        e1 = project(w + dt * rate(w))
        if order == 1:
            return e1
        if order == 2:
            return project(0.5 * w + 0.5 * (e1 + dt * rate(e1)))
        e2 = project(0.75 * w + 0.25 * (e1 + dt * rate(e1)))
        return project(w / 3.0 + (2.0 / 3.0) * (e2 + dt * rate(e2)))

    def euler(x):
        return center(x) + dt * rate(x)

    x0 = extend(w)
    w0 = center(x0)
    e1 = project(euler(x0))
    if order == 1:
        return e1
    x1 = extend(e1)
    if order == 2:
        return project(0.5 * w0 + 0.5 * euler(x1))
    e2 = project(0.75 * w0 + 0.25 * euler(x1))
    return project(w0 / 3.0 + (2.0 / 3.0) * euler(extend(e2)))
