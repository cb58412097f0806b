"""Fuzz of table files (issue 13, item 5): corrupted, truncated, swapped and edited files.

A small table (``tests/small_table.py``) is copied and damaged by 1-3 generated operations:
flipped bytes anywhere in a file, truncation, appended bytes, an emptied, deleted or non-UTF-8
file, a file (or both data files) swapped in from a second table, the two data files' names
swapped, an edited manifest value (no digest fixed). Properties: unless the result is one of the
two complete tables (any data file's bytes or the manifest's parsed JSON differ from both),
:func:`load_table` refuses it with one
:class:`TableError` line that names the damaged table's file or folder and the rebuild command
(``reachmpc precompute ... --out FOLDER``), never a traceback and never silently; the command
line does the same (exit 2, one line); an unchanged table loads.
"""

import json
import shutil

import pytest
from hypothesis import given, strategies as st

from reachmpc.cli import main
from reachmpc.reachset.tables import TableError, load_table

from fuzz_util import fuzz_settings, long_run, one_line
from small_table import build_small_table

FILES = ("manifest.json", "value.h5", "reach.h5")


def _other_table(a, b):
    """A second complete, self-consistent table ``b``: ``a`` with another value function (V
    scaled by 1.5, as a longer or shorter solve would give) and every checksum and the digest
    recomputed, so only mixing files of the two can be wrong (saves a second build)."""
    import h5py
    import numpy as np

    from reachmpc.reachset.tables import sha256_array, sha256_file, table_digest

    shutil.copytree(a, b)
    m = json.loads((b / "manifest.json").read_text())
    info = m["arrays"]["value/V"]
    with h5py.File(b / info["file"], "r+") as h:
        v = h[info["dataset"]][()] * 1.5
        h[info["dataset"]][...] = v
    info["sha256"] = sha256_array(np.ascontiguousarray(v))
    m["files"][info["file"]] = {"sha256": sha256_file(b / info["file"]), "bytes": (b / info["file"]).stat().st_size}
    m["table_digest"] = table_digest(m)
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    load_table(b)  # a valid table
    return b


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz_tables")
    a = build_small_table(base / "a")
    return a, _other_table(a, base / "b")


def _manifest_edits():
    keys = st.sampled_from([("spec", "discount"), ("spec", "T"), ("spec", "N_p"), ("spec", "vehicle"),
                            ("reachmpc_version",), ("schema_version",), ("command",), ("table_digest",),
                            ("files",), ("arrays",), ("model_params", "m"), ("spec", "Q"), ("config", "name")])
    vals = st.sampled_from([0.0, -1.0, 1e300, "x", None, [], {}, 2, True, "nauv3_fine"])
    return st.tuples(st.just("edit"), keys, vals)


OPS = st.one_of(
    st.tuples(st.just("flip"), st.sampled_from(FILES), st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)),
    st.tuples(st.just("truncate"), st.sampled_from(FILES), st.floats(0.0, 1.0, exclude_max=True)),
    st.tuples(st.just("append"), st.sampled_from(FILES), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("empty"), st.sampled_from(FILES)),
    st.tuples(st.just("delete"), st.sampled_from(FILES)),
    st.tuples(st.just("garbage"), st.sampled_from(FILES)),
    st.tuples(st.just("swap_in"), st.sampled_from(FILES + ("both",))),
    st.tuples(st.just("swap_names")),
    _manifest_edits(),
)


def apply(op, t, other):
    kind = op[0]
    if kind == "flip":
        p = t / op[1]
        if p.exists() and p.stat().st_size:
            data = bytearray(p.read_bytes())
            data[int(op[2] * len(data))] ^= op[3]
            p.write_bytes(bytes(data))
    elif kind == "truncate":
        p = t / op[1]
        if p.exists():
            data = p.read_bytes()
            p.write_bytes(data[: int(op[2] * len(data))])
    elif kind == "append":
        p = t / op[1]
        if p.exists():
            p.write_bytes(p.read_bytes() + op[2])
    elif kind == "empty":
        (t / op[1]).write_bytes(b"")
    elif kind == "delete":
        (t / op[1]).unlink(missing_ok=True)
    elif kind == "garbage":
        (t / op[1]).write_bytes(b"\xff\xfe\x00garbage\x80\x81" * 7)
    elif kind == "swap_in":
        for f in (("value.h5", "reach.h5") if op[1] == "both" else (op[1],)):
            shutil.copy(other / f, t / f)
    elif kind == "swap_names":
        v, r = t / "value.h5", t / "reach.h5"
        if v.exists() and r.exists():
            tmp = t / "x.tmp"
            v.rename(tmp), r.rename(v), tmp.rename(r)
    elif kind == "edit":
        p = t / "manifest.json"
        try:
            m = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError, FileNotFoundError):
            return
        if not isinstance(m, dict):
            return
        cur = m
        for k in op[1][:-1]:
            cur = cur.setdefault(k, {}) if isinstance(cur.get(k), dict) else {}
        cur[op[1][-1]] = op[2]
        p.write_text(json.dumps(m, indent=2))


def _content(folder):
    """What the table means: the manifest's parsed JSON (or its bytes) and the data files' bytes."""
    out = {}
    for f in FILES:
        p = folder / f
        if not p.exists():
            out[f] = None
            continue
        data = p.read_bytes()
        if f == "manifest.json":
            try:
                # canonical text, not the dict: True == 1 in Python, not in the file
                out[f] = json.dumps(json.loads(data.decode()), sort_keys=True)
            except (ValueError, UnicodeDecodeError):
                out[f] = data
        else:
            out[f] = data
    return out


def _fuzz(tables, tmp_path, n, cli_every):
    a, b = tables
    whole = (_content(a), _content(b))  # the two complete tables (b's reach.h5 may equal a's)
    counts = {"refused": 0, "unchanged_loaded": 0, "cli": 0}
    state = {"k": 0}

    @fuzz_settings(n)
    @given(st.lists(OPS, min_size=1, max_size=3))
    def check(ops):
        state["k"] += 1
        t = tmp_path / f"t{state['k']}"
        shutil.copytree(a, t)
        for op in ops:
            apply(op, t, b)
        changed = _content(t) not in whole
        try:
            load_table(t)
        except TableError as exc:
            msg = one_line(str(exc))
            assert changed, ("refused an unchanged table", ops, msg)
            assert str(t) in msg, (msg, ops)
            assert "rebuild it: reachmpc precompute " in msg and msg.endswith(f" --out {t}"), (msg, ops)
            counts["refused"] += 1
            if state["k"] % cli_every == 0:
                rc = main(["simulate", "side_by_side", "--controller", "reachset", "--table", str(t),
                           "--out", str(tmp_path / "r"), "--quiet"])
                assert rc == 2
                counts["cli"] += 1
        else:
            assert not changed, ("silently accepted a changed table", ops)
            counts["unchanged_loaded"] += 1
        shutil.rmtree(t)

    check()
    print(f"\ntable fuzz: {counts}")
    assert counts["refused"] > 0


def test_table_file_fuzz(tables, tmp_path, capsys):
    _fuzz(tables, tmp_path, 60, 10)
    err = capsys.readouterr().err.strip().splitlines()
    # the CLI names the fix: the rebuild command, or (a folder `run` did not build) --rebuild
    assert err and all(line.startswith("reachmpc: error: ") and ("precompute" in line or "--rebuild" in line)
                       for line in err), err


@pytest.mark.slow
def test_table_file_fuzz_long(tables, tmp_path):
    _fuzz(tables, tmp_path, long_run(1500), 50)
