"""Table folders: labelled HDF5 readable by h5py alone, checksums, atomic writes."""

import json

import h5py
import numpy as np
import pytest

from reachmpc.reachset.tables import SCHEMA_VERSION, Axis, Labeled, TableError, load_table, save_table, sha256_file


def _write(folder, V=None):
    ax = {"e_along": Axis("e_along", "m", np.linspace(-1, 1, 5)),
          "e_psi": Axis("e_psi", "rad", np.linspace(-np.pi, np.pi, 4, endpoint=False), True, 2 * np.pi)}
    V = np.arange(20.0).reshape(5, 4) if V is None else V
    arrays = {"value/V": Labeled(V, ("e_along", "e_psi"), "cost", "test value"),
              "value/grad_V": Labeled(np.zeros((5, 4, 2)), ("e_along", "e_psi", "component")),
              "extra/k": Labeled(np.arange(3, dtype=np.int32), ("candidate",), "1")}
    return save_table(folder, {"config": {"name": "t"}, "command": "reachmpc precompute x.toml --out T"},
                      arrays, ax)


def test_roundtrip_and_h5py_alone(tmp_path):
    f = _write(tmp_path / "t")
    t = load_table(f)
    np.testing.assert_array_equal(t.V, np.arange(20.0).reshape(5, 4))
    assert t.axis_names == ("e_along", "e_psi") and t.axes[1].periodic
    assert t.config == {"name": "t"} and t.manifest["schema_version"] == SCHEMA_VERSION == 2
    v, out = t.value(np.array([[0.0, np.pi], [0.25, -np.pi]]))  # periodic heading wraps
    np.testing.assert_allclose(v, [8.0, 10.0])  # V = 4 i + j; e_psi = pi is node 0
    with h5py.File(f / "value.h5", "r") as h:  # no reachmpc needed to read
        ds = h["V"]
        assert ds.attrs["units"] == "cost" and ds.dims[0].label == "e_along"
        np.testing.assert_allclose(ds.dims[0][0][()], np.linspace(-1, 1, 5))
        assert h["e_psi"].attrs["periodic"]
    m = json.loads((f / "manifest.json").read_text())
    assert m["files"]["value.h5"]["sha256"] == sha256_file(f / "value.h5")


def test_flipped_byte_is_refused(tmp_path):
    f = _write(tmp_path / "t")
    p = f / "value.h5"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(TableError, match=r"value\.h5: sha256 mismatch.*rebuild it: reachmpc precompute CONFIG\.toml --out ") as e:
        load_table(f)
    assert "x.toml" not in str(e.value)  # generated, not echoed from the manifest


def test_truncated_missing_and_incompatible(tmp_path):
    f = _write(tmp_path / "t")
    p = f / "extra.h5"
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(TableError, match="truncated"):
        load_table(f)
    f = _write(tmp_path / "t")  # rewrite replaces the folder atomically
    load_table(f)
    m = json.loads((f / "manifest.json").read_text())
    m["schema_version"] = 99
    (f / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TableError, match="schema version 99"):
        load_table(f)
    (f / "manifest.json").write_text("{ truncated")
    with pytest.raises(TableError, match="not valid JSON"):
        load_table(f)
    with pytest.raises(TableError, match="no such table folder"):
        load_table(tmp_path / "nope")
    assert "\n" not in str(pytest.raises(TableError, load_table, tmp_path / "nope").value)


def test_atomic_replace_leaves_no_temporaries(tmp_path):
    _write(tmp_path / "t")
    _write(tmp_path / "t", V=np.ones((5, 4)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t"]
    assert load_table(tmp_path / "t").V.sum() == 20.0
    with pytest.raises(ValueError, match="dims"):
        save_table(tmp_path / "u", {}, {"value/V": Labeled(np.ones(3), ("a", "b"))}, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t"]


def test_identical_inputs_give_identical_files(tmp_path):
    a, b = _write(tmp_path / "a"), _write(tmp_path / "b")
    for name in ("value.h5", "extra.h5"):
        assert sha256_file(a / name) == sha256_file(b / name)
