"""Issue 14 item 3: every file of a fresh table opens in xarray (h5netcdf engine, a peer reader of
netCDF4/HDF5), with a coordinate for every dimension and CF-style units; old tables are refused
with the one-line rebuild error."""

import json
import shutil

import numpy as np
import pytest
from small_table import build_small_table

from reachmpc.reachset.tables import SCHEMA_VERSION, TableError, load_table, table_digest

xr = pytest.importorskip("xarray", reason="xarray is in the test extra")
pytest.importorskip("h5netcdf", reason="h5netcdf is in the test extra")

STATE_UNITS = {"x": "m", "y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s"}


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    # one small level-set cell too, so levelset.h5 is written and checked
    return build_small_table(tmp_path_factory.mktemp("xr") / "t", **{
        "reach.levelset_cells": [[0.8, 0.0, 0.0]], "reach.levelset_shape": [9, 9, 9]})


def _units(ds, name, i=None):
    """The unit of variable ``name`` (of its component ``i`` for a mixed-unit array)."""
    var = ds[name]
    if "units" in var.attrs:
        return var.attrs["units"]
    aux = [c for c in var.coords if c.endswith("_units")]
    assert len(aux) == 1, f"{name}: neither a units attribute nor one <dim>_units coordinate"
    return str(var.coords[aux[0]].values[i])


def test_every_file_opens_in_xarray_with_coords_and_units(table):
    t = load_table(table)
    files = sorted(p.name for p in table.glob("*.h5"))
    assert files == sorted(t.manifest["files"]) == ["levelset.h5", "reach.h5", "value.h5"]
    seen = set()
    for fname in files:
        with xr.open_dataset(table / fname, engine="h5netcdf") as ds:
            for name, var in ds.data_vars.items():
                key = f"{fname[:-3]}/{name}"
                seen.add(key)
                np.testing.assert_array_equal(var.values, t.arrays[key])  # same numbers as the loader
                assert var.attrs.get("long_name")
                for d in var.dims:
                    assert d in ds.coords, f"{fname}: {name} dimension {d} has no coordinate"
                if "units" not in var.attrs:  # mixed units: one per component, none packed
                    comp = var.dims[-1]
                    units = [str(u) for u in ds[f"{comp}_units"].values]
                    assert len(units) == var.shape[-1] and all("," not in u for u in units)
                else:
                    assert "," not in var.attrs["units"] and " or " not in var.attrs["units"]
            for c, coord in ds.coords.items():
                if coord.dtype.kind in "fi":
                    assert "units" in coord.attrs, f"{fname}: coordinate {c} without units"
    assert seen == set(t.manifest["arrays"])  # every array of the manifest was seen by xarray

    with xr.open_dataset(table / "value.h5", engine="h5netcdf") as ds:
        for ax in t.axes:  # the loader's axes are xarray's index coordinates
            np.testing.assert_array_equal(ds[ax.name].values, ax.coords)
            assert ds[ax.name].attrs["units"] == ax.units
        assert ds["e_psi"].attrs["periodic"] == 1 and ds["e_psi"].attrs["period"] == pytest.approx(2 * np.pi)
        assert [str(c) for c in ds["component"].values] == list(t.axis_names)
        assert [_units(ds, "grad_V", i) for i in range(3)] == ["1/m", "1/m", "1/rad"]
        assert [_units(ds, "u_opt", i) for i in range(2)] == list(t.spec.control_units)
        # label-based selection works: the cross-track gradient at a node
        g = ds["grad_V"].sel(component="e_cross", e_along=0.0, e_cross=0.0).values
        i0 = int(np.argmin(np.abs(t.axes[0].coords))), int(np.argmin(np.abs(t.axes[1].coords)))
        np.testing.assert_array_equal(g, t.grad[i0[0], i0[1], :, 1])
    with xr.open_dataset(table / "reach.h5", engine="h5netcdf") as ds:
        states = [str(s) for s in ds["state"].values]
        assert {s: _units(ds, "endpoints", i) for i, s in enumerate(states)} == STATE_UNITS
        assert [_units(ds, "controls", i) for i in range(2)] == ["N", "N m"]
        np.testing.assert_array_equal(ds["u0"].values, t.reach.axes[0])
        assert ds["candidate"].size == t.reach.controls.shape[0]
        np.testing.assert_array_equal(ds["candidate"].values, np.arange(ds["candidate"].size))
    with xr.open_dataset(table / "levelset.h5", engine="h5netcdf") as ds:
        assert ds["phi0"].attrs["units"] == "m" and ds["ls0_psi"].attrs["units"] == "rad"


def test_a_table_of_the_previous_format_gives_the_rebuild_line(table, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(table, old)
    m = json.loads((old / "manifest.json").read_text())
    m["schema_version"] = SCHEMA_VERSION - 1  # the layout before coordinates for every dimension
    m["table_digest"] = table_digest(m)
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TableError) as e:
        load_table(old)
    msg = str(e.value)
    assert "\n" not in msg and f"schema version {SCHEMA_VERSION - 1}" in msg
    assert f"rebuild it: reachmpc precompute default --out {old}" in msg
