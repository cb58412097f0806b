"""Results people can reuse: one writer for ``reachmpc run`` and ``reachmpc simulate``.

Per controller run (:class:`reachmpc.sim.simulate.SimResult`):

* :func:`summary`: the same block for both commands -- Table 2.1 metrics (TM, FM [m s^0.5],
  CM [s], C [1]), step times, the channel's per-link counters, collisions, the minimum obstacle
  distance, fallbacks, the largest message -- with :data:`UNITS`;
* :func:`write_trajectory`: the closed loop as netCDF (``xarray`` + ``h5netcdf``, the ``results``
  extra) or, without them, ``.npz`` with the same variables and a ``units`` entry; both open as an
  ``xarray.Dataset`` through :func:`load_trajectory` (netCDF also with plain
  ``xarray.open_dataset(path, engine="h5netcdf")``). Variables (CF-style ``units`` attributes):
  ``x, y`` (m, NED), ``psi`` (rad), ``u, v`` (m/s), ``r`` (rad/s) over ``(time, vehicle)`` and
  the slot references ``x_ref ... r_ref``; inputs ``tau_u`` (N), ``tau_r`` (N m) and the feed-forward
  ``tau_u_ref, tau_r_ref`` over ``(time_input, vehicle)``; per upper-layer step ``step_time`` (s)
  and ``fallback`` (0/1) over ``(step, vehicle)``; the channel's ``sent, lost, delivered,
  duplicated, queued, dropped, waiting`` counts (``link_sent`` ...; half-duplex modems) over ``link`` (``link_sender, link_receiver``), the send
  time of every lost message (``lost_time, lost_sender, lost_receiver`` over ``lost_message``) and every message's size
  (``message_bytes``, bytes). The simulator hands each controller its true state, so the states
  the controllers were given are ``x``; the attribute ``controller_state`` says so;
* :func:`write_json`: strictly valid JSON (``inf`` / ``nan`` become ``null``), written atomically
  with normal file modes (0644 under the usual umask 022).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

STATE = ("x", "y", "psi", "u", "v", "r")
STATE_UNITS = ("m", "m", "rad", "m s-1", "m s-1", "rad s-1")
COORDS = ("time", "time_input", "vehicle", "step", "link", "lost_message", "message")
UNITS = {"TM": "m s^0.5", "FM": "m s^0.5", "CM": "s (actuator-seconds)", "C": "1 (cost 2.3)",
         "median_ms": "ms", "p99_ms": "ms", "min_obstacle_distance": "m", "max_message_bytes": "bytes"}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _clean(v):
    """JSON-safe copy: non-finite floats to None, NumPy scalars and arrays to Python."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.integer, bool, np.bool_)):
        return v.item() if hasattr(v, "item") else v
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def write_text_atomic(path, text: str) -> Path:
    """Write through a temporary file and rename (a reader never sees half a file), mode 0666 & ~umask."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)
    return path


def write_json(path, data) -> Path:
    """Strict JSON (no ``Infinity`` / ``NaN``: they become ``null``), atomically, normal mode."""
    return write_text_atomic(path, json.dumps(_clean(data), indent=2, allow_nan=False) + "\n")


def summary(res) -> dict:
    """What ``run`` and ``simulate`` both report for one controller run (module docstring)."""
    from reachmpc.sim.metrics import metrics, step_time_stats

    return {"metrics": metrics(res), "step_time": step_time_stats(res),
            "channel": res.channel_stats.to_json(), "collisions": int(res.collisions),
            "min_obstacle_distance": res.min_obstacle_distance, "fallbacks": res.fallback_count,
            "local_updates": len(res.local_updates), "max_message_bytes": res.max_message_bytes}


def trajectory_arrays(res) -> tuple[dict, dict, dict]:
    """``(variables, units, attributes)``: ``{name: (dims, array)}``, ``{name: units}`` and global
    attributes of one run (module docstring)."""
    n, K = res.n, res.tau.shape[0]
    v, u = {}, {}
    for k, (name, unit) in enumerate(zip(STATE, STATE_UNITS)):
        v[name] = (("time", "vehicle"), res.x[:, :, k])
        v[name + "_ref"] = (("time", "vehicle"), res.x_ref[:, :, k])
        u[name] = u[name + "_ref"] = unit
    for k, (name, unit) in enumerate((("tau_u", "N"), ("tau_r", "N m"))):
        v[name] = (("time_input", "vehicle"), res.tau[:, :, k])
        v[name + "_ref"] = (("time_input", "vehicle"), res.tau_ref[:K, :, k])
        u[name] = u[name + "_ref"] = unit
    v["step_time"] = (("step", "vehicle"), res.step_times)
    u["step_time"] = "s"
    v["fallback"] = (("step", "vehicle"), np.array([[int(bool(f)) for f in s] for s in res.fallbacks],
                                                   dtype=np.int8).reshape(-1, n))
    u["fallback"] = "1"
    links = sorted(res.channel_stats.links)
    v["link_sender"] = (("link",), np.array([a for a, _ in links], dtype=np.int32))
    v["link_receiver"] = (("link",), np.array([b for _, b in links], dtype=np.int32))
    for c in ("sent", "lost", "delivered", "duplicated", "queued", "dropped", "waiting"):  # half duplex: queued
        v["link_" + c] = (("link",), np.array([getattr(res.channel_stats.links[ln], c) for ln in links],
                                              dtype=np.int64))
        u["link_" + c] = "1"
    lost = [(t, a, b) for (a, b), ts in sorted(res.lost_times.items()) for t in np.asarray(ts, float)]
    v["lost_time"] = (("lost_message",), np.array([t for t, _, _ in lost], dtype=float))
    v["lost_sender"] = (("lost_message",), np.array([a for _, a, _ in lost], dtype=np.int32))
    v["lost_receiver"] = (("lost_message",), np.array([b for _, _, b in lost], dtype=np.int32))
    u["lost_time"] = "s"
    v["message_bytes"] = (("message",), np.asarray(res.message_bytes, dtype=np.int32))
    u["message_bytes"] = "bytes"
    coords = {"time": (("time",), res.t), "time_input": (("time_input",), res.t[:K]),
              "vehicle": (("vehicle",), np.arange(n)),
              "step": (("step",), np.arange(res.step_times.shape[0]) * res.scenario.mpc.T),
              "link": (("link",), np.arange(len(links))), "lost_message": (("lost_message",), np.arange(len(lost))),
              "message": (("message",), np.arange(len(res.message_bytes)))}
    for c in ("time", "time_input", "step"):
        u[c] = "s"
    v.update(coords)
    attrs = {"scenario": res.scenario.name, "controller": res.controller, "frame": "NED (x north, y east)",
             "controller_state": "x (the simulator gives each controller its true state)",
             "collisions": int(res.collisions), "Conventions": "CF-1.8"}
    if math.isfinite(res.min_obstacle_distance):
        attrs["min_obstacle_distance_m"] = float(res.min_obstacle_distance)
    return v, u, attrs


def _have_netcdf() -> bool:
    try:
        import h5netcdf  # noqa: F401
        import xarray  # noqa: F401
    except ImportError:
        return False
    return True


def write_trajectory(res, path, fmt: str | None = None) -> Path:
    """Write one run to ``path`` (suffix replaced by ``.nc`` or ``.npz``); ``fmt`` ``"netcdf"`` or
    ``"npz"`` (default: netCDF when xarray and h5netcdf are installed). Returns the file written."""
    fmt = fmt or ("netcdf" if _have_netcdf() else "npz")
    if fmt not in ("netcdf", "npz"):
        raise ValueError(f"trajectory format must be 'netcdf' or 'npz', got {fmt!r}")
    v, units, attrs = trajectory_arrays(res)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = 0o666 & ~_umask()
    if fmt == "netcdf":
        import xarray as xr

        ds = xr.Dataset({k: val for k, val in v.items() if k not in COORDS},
                        coords={k: v[k] for k in COORDS}, attrs=attrs)
        for k, unit in units.items():
            ds[k].attrs["units"] = unit
        out = path.with_suffix(".nc")
        tmp = out.with_name(f".{out.name}.tmp")
        ds.to_netcdf(tmp, engine="h5netcdf")
    else:
        out = path.with_suffix(".npz")
        tmp = out.with_name(f".{out.name}.tmp.npz")
        np.savez_compressed(tmp, **{k: val[1] for k, val in v.items()},
                            _dims=json.dumps({k: val[0] for k, val in v.items()}),
                            _units=json.dumps(units), _attrs=json.dumps(attrs))
    os.chmod(tmp, mode)
    os.replace(tmp, out)
    return out


def load_trajectory(path):
    """An ``xarray.Dataset`` of a file :func:`write_trajectory` wrote (``.nc`` or ``.npz``)."""
    import xarray as xr

    path = Path(path)
    if path.suffix == ".nc":
        return xr.open_dataset(path, engine="h5netcdf")
    with np.load(path) as z:
        dims, units, attrs = (json.loads(str(z[k])) for k in ("_dims", "_units", "_attrs"))
        coords = {k: (tuple(dims[k]), z[k]) for k in COORDS}
        data = {k: (tuple(d), z[k]) for k, d in dims.items() if k not in coords}
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    for k, unit in units.items():
        ds[k].attrs["units"] = unit
    return ds


def write_results(out, scenario_name: str, results: dict, fmt: str | None = None, options: dict | None = None) -> dict:
    """``results = {controller: SimResult}`` -> ``out/metrics.json`` (``{"scenario", "units",
    "controllers": {name: summary + "trajectory"}}``, and ``"options"`` where ``options`` gives a
    controller's constructor options; with one controller its block is also at the top level with
    ``"controller"``) and one trajectory file per controller.
    Returns ``{"metrics": path, "trajectories": {name: path}, "data": the JSON data}``."""
    out = Path(out)
    data = {"scenario": scenario_name, "units": UNITS, "controllers": {}}
    paths = {}
    for name, res in results.items():
        paths[name] = write_trajectory(res, out / f"trajectory_{name}", fmt)
        data["controllers"][name] = {**summary(res), "trajectory": paths[name].name}
        if options and options.get(name):
            data["controllers"][name]["options"] = dict(options[name])
    if len(results) == 1:
        (name, block), = data["controllers"].items()
        data = {**data, "controller": name, **block}
    return {"metrics": write_json(out / "metrics.json", data), "trajectories": paths, "data": data}
