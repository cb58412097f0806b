"""Table 2.1 metrics of a closed-loop run: TM, FM, CM and C.

With simulation times ``t_k`` (step ``dt``), vehicles ``i = 1..n``, formation edges ``E``, slot
references ``p_ref,i``, desired offsets ``d^ij`` and feed-forward inputs ``tau_ref,i``:

* **TM**, trajectory tracking, the L2 norm over the mission of the position error, averaged over
  vehicles: ``TM = sqrt( (1/n) sum_i int ||p_i - p_ref,i||^2 dt )``  [m s^0.5]
* **FM**, formation tracking, likewise over edges:
  ``FM = sqrt( (1/|E|) sum_(i,j) int ||(p_i - p_j) - d^ij||^2 dt )``  [m s^0.5]
* **CM**, control effort ("fuel") beyond the feed-forward trim, in actuator-seconds:
  ``CM = (1/n) sum_i int ( |tau_u - tau_u,ref| / tau_u,max + |tau_r - tau_r,ref| / tau_r,max ) dt``
* **C**, the accumulated cost (2.3) of the realised closed loop, sampled at the MPC instants
  ``t = kT``: ``C = sum_k sum_i [ ||y_ref,i - y_i||^2_Q + ||tau_i - tau_ref,i||^2_R
  + sum_(j in G(i)) ||D^ij (y_i - y_j) - d^ij||^2_L ]`` with ``y = (x, y, psi)`` and the heading
  error wrapped to ``[-pi, pi)``.

Integrals use the rectangle rule on the simulation grid (inputs are piecewise constant).
"""

from __future__ import annotations

import numpy as np

from reachmpc.vehicle.frames import wrap_angle


def metrics(res) -> dict:
    """TM, FM, CM, C of a :class:`~reachmpc.sim.simulate.SimResult` (formulas in the module doc)."""
    sc = res.scenario
    p = sc.params
    dt = sc.dt
    n = res.n
    e_pos = res.x[1:, :, :2] - res.x_ref[1:, :, :2]
    TM = float(np.sqrt(np.sum(e_pos**2) * dt / n))
    edges = sc.form.edges
    t = res.t[1:]
    fe2 = 0.0
    d_all = {}
    for i, j in edges:
        d = sc.form.desired_offset(sc.ref, i, j, res.t)
        d_all[(i, j)] = d
        fe = (res.x[1:, i, :2] - res.x[1:, j, :2]) - d[1:]
        fe2 += np.sum(fe**2) * dt
    FM = float(np.sqrt(fe2 / len(edges))) if edges else 0.0
    dtau = res.tau - res.tau_ref[:-1]
    CM = float(np.sum(np.abs(dtau[..., 0]) / p.tau_u_max + np.abs(dtau[..., 1]) / p.tau_r_max) * dt / n)
    # (2.3) at the sampling instants
    S = sc.substeps
    ks = np.arange(0, len(t) + 1, S)[:-1] if len(t) else np.array([], int)
    Q, R, L = np.asarray(sc.cost.Q), np.asarray(sc.cost.R), np.asarray(sc.form.weight)
    ey = res.x_ref[ks, :, :3] - res.x[ks, :, :3]
    ey[..., 2] = wrap_angle(ey[..., 2])
    C = float(np.sum(ey**2 * Q) + np.sum(dtau[ks] ** 2 * R))
    for (i, j), d in d_all.items():
        fe = (res.x[ks, i, :2] - res.x[ks, j, :2]) - d[ks]
        C += 2.0 * float(np.sum(fe**2 * L))  # the edge appears in both G(i) and G(j)
    return {"TM": TM, "FM": FM, "CM": CM, "C": C}


def step_time_stats(res) -> dict:
    """Median and 99th percentile of the per-vehicle upper-layer step time, in milliseconds."""
    st = res.step_times.ravel() * 1e3
    return {"median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)), "steps": int(st.size)}
