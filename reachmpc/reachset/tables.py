"""Precomputed tables on disk: one folder, a ``manifest.json`` and labelled HDF5 arrays.

Layout (``tables/README.md`` documents it for readers without reachmpc)::

    NAME/manifest.json   schema, version, the table contract "spec" (:class:`reachmpc.reachset.spec.TableSpec`),
                         config, model parameters, axes, scheme, residual,
                         sha256 and size of every file, sha256/shape/dtype/dims of every array
    NAME/value.h5        V and its control tables on the slot-frame grid (seed eq. 2.8)
    NAME/reach.h5        one-step reach sets on the velocity grid (seed eq. 2.7)
    NAME/levelset.h5     level-set reach sets of a few cells, compared with the polytopes

Every file is netCDF4-compatible HDF5 (schema version 2, issue 14 item 3): every array is a plain
dataset (C-contiguous float64 / float32 / int32), every one of its dimensions has a coordinate
variable attached as an HDF5 dimension scale (a grid axis: its node coordinates; a component
dimension such as ``state``: the component names; any other, e.g. ``candidate``: the index
``0..n-1``), and every variable has CF-style ``units`` and ``long_name`` attributes. An array whose
components have different units (``endpoints``: m, m, rad, m/s, ...) instead carries the
auxiliary coordinate ``<dim>_units`` (one unit string per component; named in its ``coordinates``
attribute). So ``h5py`` or ``xarray.open_dataset(..., engine="h5netcdf")`` read it without reachmpc.

:func:`save_table` builds the folder under a temporary name next to the target and renames it into
place, so a reader never sees half a table. :func:`load_table` verifies the schema version and
every checksum and raises :class:`TableError` (one line, naming the file and the fix) on a
corrupted, truncated or incompatible table.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCHEMA = "reachmpc-table"
SCHEMA_VERSION = 2  # 2: netCDF4 layout (coordinates for every dimension, one unit per variable)
MANIFEST = "manifest.json"


class TableError(ValueError):
    """A table folder is missing, corrupted, truncated or of an incompatible schema."""


@dataclass(frozen=True)
class Axis:
    """One labelled grid axis: ``coords`` are the node coordinates (periodic: ``hi`` excluded)."""

    name: str
    units: str
    coords: np.ndarray
    periodic: bool = False
    period: float = 0.0  # the period for a periodic axis (2 pi for a heading)


@dataclass(frozen=True)
class Labeled:
    """An array with its dimension names (axis names or free labels), units and description.

    ``components`` names the entries of the last dimension (e.g. ``("x", "y", "psi")``; written as
    that dimension's string coordinate). ``units`` is one CF unit string, or a tuple of one per
    component when they differ (written as the ``<dim>_units`` auxiliary coordinate).
    """

    data: np.ndarray
    dims: tuple
    units: str | tuple = "1"
    description: str = ""
    components: tuple = ()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_array(a) -> str:
    """Digest of an array's dtype, shape and C-order bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def shipped_config_names() -> dict:
    """``{config name: shipped file name}``, e.g. ``{"nauv3": "default"}``, read from the package's
    precompute configs (:func:`reachmpc.reachset.job_config.shipped_configs`)."""
    import tomllib

    from reachmpc.reachset.job_config import shipped_configs

    names = {}
    for stem, path in shipped_configs().items():
        try:
            name = tomllib.loads(path.read_text()).get("name")
        except (OSError, tomllib.TOMLDecodeError):
            continue
        if isinstance(name, str):
            names.setdefault(name, stem)
    return names


def rebuild_command(folder, manifest=None) -> str:
    """The command that rebuilds ``folder``, generated (never copied from the manifest): the
    shipped config of the table's config name (``reachmpc precompute default ...``, which works
    from a pip install too), else ``CONFIG.toml`` for the user's own."""
    import shlex

    cfg = (manifest or {}).get("config") if isinstance(manifest, dict) else None
    name = cfg.get("name") if isinstance(cfg, dict) else None
    config = shipped_config_names().get(name, "CONFIG.toml") if isinstance(name, str) else "CONFIG.toml"
    return f"reachmpc precompute {config} --out {shlex.quote(str(folder))}"


def _fix(folder, manifest=None) -> str:
    return f"rebuild it: {rebuild_command(folder, manifest)}"


def table_digest(manifest: dict) -> str:
    """sha256 over the whole table: the manifest (which lists every file's sha256 and every
    array's checksum) without its ``table_digest`` key, as canonical JSON."""
    m = {k: v for k, v in manifest.items() if k != "table_digest"}
    m = json.loads(json.dumps(m, default=_json_default))  # the form a reader sees
    return hashlib.sha256(json.dumps(m, sort_keys=True, allow_nan=True).encode()).hexdigest()


def clean_stale(folder) -> list:
    """Remove what a killed run left next to ``folder``: ``.NAME.*.tmp`` table folders,
    ``.NAME.*.old`` folders and ``.NAME.checkpoint.npz.*.tmp`` checkpoint temp files. Returns
    the removed paths."""
    folder = Path(folder)
    if not folder.parent.is_dir():
        return []
    removed = []
    for pat in (f".{folder.name}.*.tmp", f".{folder.name}.*.old"):
        for p in folder.parent.glob(pat):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


# ------------------------------------------------------------------------------------ write
def _coords_of_file(arrays: dict, axes: dict) -> dict:
    """``{dim: (values, units, long_name)}`` for every dimension used in one file: grid axes,
    component names (strings) and plain indices; a dimension used with two sizes or two sets of
    component names is refused."""
    coords: dict = {}
    for name, lab in arrays.items():
        shape = np.shape(lab.data)
        if len(shape) != len(lab.dims):
            raise ValueError(f"array '{name}': {len(shape)} dimensions but {len(lab.dims)} dims labels")
        if lab.components and len(lab.components) != shape[-1]:
            raise ValueError(f"array '{name}': {len(lab.components)} component names for {shape[-1]} entries")
        if isinstance(lab.units, tuple) and len(lab.units) != shape[-1]:
            raise ValueError(f"array '{name}': {len(lab.units)} units for {shape[-1]} components")
        for i, d in enumerate(lab.dims):
            if d in axes:
                ax = axes[d]
                if len(ax.coords) != shape[i]:
                    raise ValueError(f"array '{name}': dim {d} has {shape[i]} entries, axis has {len(ax.coords)}")
                c = (np.asarray(ax.coords, dtype=np.float64), ax.units, f"grid axis {d}")
            elif i == len(lab.dims) - 1 and lab.components:
                c = (np.array(lab.components, dtype=object), None, f"name of each {d} entry")
            else:
                c = (np.arange(shape[i], dtype=np.int32), "1", f"{d} index")
            if d in coords:
                have = coords[d][0]
                if len(have) != len(c[0]) or (have.dtype == object) != (c[0].dtype == object) or (
                        have.dtype == object and list(have) != list(c[0])):
                    raise ValueError(f"array '{name}': dim {d} disagrees with another array of the file")
            else:
                coords[d] = c
    return coords


def _write_h5(path: Path, arrays: dict, axes: dict):
    """One netCDF4-compatible HDF5 file: coordinate variables (dimension scales) first, then the
    arrays with ``units`` / ``long_name`` and, for mixed units, the ``<dim>_units`` coordinate."""
    import h5py

    coords = _coords_of_file(arrays, axes)
    with h5py.File(path, "w", track_order=True) as f:
        for d, (values, units, long_name) in coords.items():
            if values.dtype == object:
                ds = f.create_dataset(d, data=values.astype(str).tolist(), dtype=h5py.string_dtype(),
                                      track_times=False)
            else:
                ds = f.create_dataset(d, data=values, track_times=False)
            if units is not None:
                ds.attrs["units"] = units
            ds.attrs["long_name"] = long_name
            if d in axes:
                ds.attrs["periodic"] = np.int8(axes[d].periodic)
                ds.attrs["period"] = float(axes[d].period)
            ds.make_scale(d)
        for name, lab in arrays.items():
            if isinstance(lab.units, tuple):
                d = lab.dims[-1]
                aux = f"{d}_units"
                if aux not in f:
                    f.create_dataset(aux, data=list(lab.units), dtype=h5py.string_dtype(), track_times=False)
                    f[aux].attrs["long_name"] = f"units of each {d} entry"
                    f[aux].dims[0].attach_scale(f[d])
                elif [u.decode() if isinstance(u, bytes) else u for u in f[aux][()]] != list(lab.units):
                    raise ValueError(f"array '{name}': units per {d} disagree with another array of the file")
            data = np.ascontiguousarray(lab.data)
            ds = f.create_dataset(name, data=data, track_times=False)
            if isinstance(lab.units, tuple):
                ds.attrs["coordinates"] = f"{lab.dims[-1]}_units"
            else:
                ds.attrs["units"] = lab.units
            ds.attrs["long_name"] = lab.description or name
            for i, d in enumerate(lab.dims):
                ds.dims[i].label = d  # h5py readers: f["V"].dims[i].label
                ds.dims[i].attach_scale(f[d])


def save_table(folder, manifest: dict, arrays: dict, axes: dict) -> Path:
    """Write a table folder atomically.

    ``arrays`` maps ``"file/name"`` (e.g. ``"value/V"``) to :class:`Labeled`; ``axes`` maps axis
    names to :class:`Axis` (written as dimension scales). ``manifest`` is the caller's metadata;
    this function adds the schema, the axes and the checksums. Returns the folder.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise TableError(f"{folder}: an existing file, not a table folder; choose another path")
    folder.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(folder)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".tmp"))
    try:
        groups: dict = {}
        for key, lab in arrays.items():
            fname, _, name = key.partition("/")
            if not name:
                raise ValueError(f"array key '{key}': use 'file/name', e.g. 'value/V'")
            groups.setdefault(fname, {})[name] = lab
        files, arr_meta = {}, {}
        for fname, group in groups.items():
            path = tmp / f"{fname}.h5"
            _write_h5(path, group, axes)
            files[path.name] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
            for name, lab in group.items():
                a = np.ascontiguousarray(lab.data)
                arr_meta[f"{fname}/{name}"] = {"file": path.name, "dataset": name, "dims": list(lab.dims),
                                               "shape": list(a.shape), "dtype": a.dtype.str,
                                               "units": list(lab.units) if isinstance(lab.units, tuple) else lab.units,
                                               "sha256": sha256_array(a)}
        full = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, **manifest,
                "axes": {n: {"units": a.units, "n": len(a.coords), "lo": float(a.coords[0]),
                             "hi": float(a.coords[-1]), "periodic": bool(a.periodic), "period": float(a.period)}
                         for n, a in axes.items()},
                "arrays": arr_meta, "files": files}
        full["table_digest"] = table_digest(full)
        with open(tmp / MANIFEST, "w") as fh:
            json.dump(full, fh, indent=2, default=_json_default)
        os.chmod(tmp, 0o755)
        _replace_dir(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _replace_dir(src: Path, dst: Path):
    """Rename ``src`` onto ``dst``; an existing ``dst`` is moved aside first and then deleted."""
    if dst.exists():
        old = Path(tempfile.mkdtemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".old"))
        os.rmdir(old)
        os.rename(dst, old)
        os.rename(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(src, dst)


# ------------------------------------------------------------------------------------- read
@dataclass(frozen=True)
class Table:
    """A loaded, verified table.

    ``V`` on ``axes`` (the slot-frame grid); ``grad`` (``grid + (ndim,)``) and ``u_opt``
    (``grid + (m,)``) for cheap control extraction; ``reach`` the one-step reach sets
    (:class:`reachmpc.reachset.reach_sets.ReachSets`); ``arrays`` every array by ``"file/name"``;
    ``spec`` the typed table contract (:class:`reachmpc.reachset.spec.TableSpec`) from the
    manifest's ``"spec"``.
    """

    folder: Path
    manifest: dict
    V: np.ndarray
    axes: tuple
    grad: np.ndarray | None
    u_opt: np.ndarray | None
    reach: object | None
    arrays: dict = field(repr=False)
    spec: object | None = None  # reachmpc.reachset.spec.TableSpec (None: a table without a "spec" key)

    @property
    def config(self) -> dict:
        return self.manifest.get("config", {})

    @property
    def axis_names(self) -> tuple:
        return tuple(a.name for a in self.axes)

    def grid(self):
        """The :class:`reachmpc.hjb.Grid` of ``V``."""
        from reachmpc.hjb import Grid

        lo = [a.coords[0] for a in self.axes]
        hi = [a.coords[0] + a.period if a.periodic else a.coords[-1] for a in self.axes]
        return Grid.from_bounds(lo, hi, [len(a.coords) for a in self.axes],
                                periodic=[i for i, a in enumerate(self.axes) if a.periodic])

    def value(self, points, outside="clamp"):
        """Multilinear interpolation of ``V`` at ``points`` (``batch + (ndim,)``), NumPy.

        Returns ``(values, outside_mask)``; periodic axes wrap.
        """
        from reachmpc.hjb import interpolate

        return interpolate(self.grid(), self.V, np.asarray(points, dtype=np.float64), outside=outside)


def _read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST
    if not folder.is_dir():
        raise TableError(f"{folder}: no such table folder; {_fix(folder)}")
    if not path.is_file():
        raise TableError(f"{path}: missing (not a finished table); {_fix(folder)}")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TableError(f"{path}: not valid JSON ({exc.__class__.__name__}: corrupted or truncated); "
                         f"{_fix(folder)}") from None
    if not isinstance(m, dict) or m.get("schema") != SCHEMA:
        raise TableError(f"{path}: not a reachmpc table (schema {m.get('schema') if isinstance(m, dict) else None!r}); "
                         f"{_fix(folder)}")
    if m.get("schema_version") != SCHEMA_VERSION:
        raise TableError(f"{path}: schema version {m.get('schema_version')!r}, this reachmpc reads "
                         f"{SCHEMA_VERSION}; {_fix(folder, m)}")
    for key in ("files", "arrays", "axes"):
        if not isinstance(m.get(key), dict):
            raise TableError(f"{path}: manifest lacks '{key}' (corrupted); {_fix(folder, m)}")
    if "table_digest" not in m:
        raise TableError(f"{path}: table_digest missing (a table made by an older reachmpc); {_fix(folder, m)}")
    if m["table_digest"] != table_digest(m):
        raise TableError(f"{path}: table_digest does not match the manifest (the manifest was edited or "
                         f"files were mixed from another table); {_fix(folder, m)}")
    return m


def verify_table(folder) -> dict:
    """Check the manifest and every file's size and sha256; return the manifest."""
    folder = Path(folder)
    m = _read_manifest(folder)
    for fname, info in m["files"].items():
        path = folder / fname
        if not path.is_file():
            raise TableError(f"{path}: missing; {_fix(folder, m)}")
        size = path.stat().st_size
        if size != info.get("bytes"):
            raise TableError(f"{path}: {size} bytes, manifest says {info.get('bytes')} (truncated or "
                             f"modified); {_fix(folder, m)}")
        if sha256_file(path) != info.get("sha256"):
            raise TableError(f"{path}: sha256 mismatch (corrupted or modified); {_fix(folder, m)}")
    return m


def load_table(folder) -> Table:
    """Load and verify a table folder (checksums, schema); raises :class:`TableError`."""
    import h5py

    folder = Path(folder)
    m = verify_table(folder)
    arrays = {}
    handles = {}
    try:
        for key, info in m["arrays"].items():
            fname = info["file"]
            if fname not in handles:
                handles[fname] = h5py.File(folder / fname, "r")
            a = np.ascontiguousarray(handles[fname][info["dataset"]][()])
            if list(a.shape) != info["shape"] or sha256_array(a) != info["sha256"]:
                raise TableError(f"{folder / fname}: array '{info['dataset']}' does not match the manifest; "
                                 f"{_fix(folder, m)}")
            arrays[key] = a
        coords = {}
        for fname, h in handles.items():
            for name in m["axes"]:
                if name in h and name not in coords:
                    coords[name] = np.asarray(h[name][()], dtype=np.float64)
    except (OSError, KeyError) as exc:
        raise TableError(f"{folder}: unreadable array ({exc}); {_fix(folder, m)}") from None
    finally:
        for h in handles.values():
            h.close()
    for key, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            raise TableError(f"{folder / m['arrays'][key]['file']}: array '{key}' holds {bad} NaN/inf values "
                             f"(checksums agree: written so, not corrupted in transit); {_fix(folder, m)}")
    if "value/V" not in arrays:
        raise TableError(f"{folder}: manifest has no value/V array; {_fix(folder, m)}")
    vdims = m["arrays"]["value/V"]["dims"]
    axes = tuple(Axis(n, m["axes"][n]["units"], coords[n], m["axes"][n]["periodic"], m["axes"][n]["period"])
                 for n in vdims)
    reach = None
    if "reach/endpoints" in arrays:
        from reachmpc.reachset.reach_sets import ReachSets

        g = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("reach/")}
        reach = ReachSets(axes=(coords["u0"], coords["v0"], coords["r0"]),
                          **{k: g[k] for k in ReachSets.__dataclass_fields__ if k != "axes"})
    spec = None
    if "spec" in m:
        from reachmpc.reachset.spec import TableSpec

        try:
            spec = TableSpec.from_dict(m["spec"])
        except (TypeError, ValueError, KeyError) as exc:
            raise TableError(f"{folder / MANIFEST}: {exc}; {_fix(folder, m)}") from None
        if tuple(vdims) != spec.axis_names or tuple(a.n for a in spec.axes) != tuple(arrays["value/V"].shape):
            raise TableError(f"{folder / MANIFEST}: spec.axes {spec.axis_names} {spec.shape} do not match value/V "
                             f"{tuple(vdims)} {arrays['value/V'].shape}; {_fix(folder, m)}")
        for sec, key, want in (("reach", "Delta", spec.Delta), ("problem", "kind", spec.problem_name)):
            have = m.get(sec, {}).get(key) if isinstance(m.get(sec), dict) else None
            if have is None:
                raise TableError(f"{folder / MANIFEST}: {sec}.{key} missing; {_fix(folder, m)}")
            if have != want:
                raise TableError(f"{folder / MANIFEST}: {sec}.{key} = {have!r} disagrees with the table's spec "
                                 f"({want!r}: axes {spec.axis_names}); {_fix(folder, m)}")
    return Table(folder, m, arrays["value/V"], axes, arrays.get("value/grad_V"), arrays.get("value/u_opt"),
                 reach, arrays, spec)
