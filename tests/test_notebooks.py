"""The notebooks in notebooks/ run top to bottom on CI settings (03 in the default run, all four
with ``-m slow``), and are stored without outputs.

Each notebook is executed in memory with nbclient (kernel ``python3``, cwd = repository root,
``REACHMPC_NB_QUICK=1``); nothing is written back to notebooks/. The reduced precompute that
notebooks 02-04 share is cached in a temporary folder for this module only
(``REACHMPC_NB_TABLES``), so a run never reuses a table built by older code.
"""

import json
import os
import sys
import time
from pathlib import Path

import nbclient
import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
EXPECTED = (
    "01_solver_validation.ipynb",
    "02_value_function_and_reach_sets.ipynb",
    "03_table_2_1_and_comparison.ipynb",
    "04_figures_2_2_and_2_3.ipynb",
)
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))


def test_expected_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert set(EXPECTED) <= names, f"missing: {sorted(set(EXPECTED) - names)}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stripped(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not dirty, f"{path.name}: cells {dirty} have outputs or execution counts; strip them before committing"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"


@pytest.fixture(scope="module")
def table_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("notebook_tables")


@pytest.fixture(scope="module")
def python3_kernel(tmp_path_factory):
    """A ``python3`` kernelspec that launches this interpreter (first on JUPYTER_PATH), so a user's
    own ``python3`` kernelspec for another Python cannot hijack the run."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (reachmpc tests)", "language": "python"}))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JUPYTER_PATH", str(root) + os.pathsep + os.environ.get("JUPYTER_PATH", ""))
        yield "python3"


def kernel_env(table_cache) -> dict:
    env = dict(os.environ)
    env["REACHMPC_NB_QUICK"] = "1"
    env["REACHMPC_NB_TABLES"] = str(table_cache)
    env.pop("MPLBACKEND", None)  # let the kernel use its inline backend, as in Jupyter
    return env


#: The notebook the default run executes (CI time, docs/design.md 10.15: the four took 77-122 s of
#: a worker); the others run with ``-m slow``. Its cells use the table, simulation, metrics and
#: plotting APIs the other three do.
DEFAULT_RUN = "03_table_2_1_and_comparison"


@pytest.mark.parametrize("path", [pytest.param(p, id=p.stem, marks=() if p.stem == DEFAULT_RUN else pytest.mark.slow)
                                  for p in NOTEBOOKS])
def test_notebook_runs(path, table_cache, python3_kernel):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name=python3_kernel,
                                     resources={"metadata": {"path": str(ROOT)}})
    t0 = time.perf_counter()
    try:
        client.execute(env=kernel_env(table_cache))
    except nbclient.exceptions.CellExecutionError as exc:
        pytest.fail(f"{path.name} failed:\n{exc}", pytrace=False)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, f"{path.name}: {errors[0].ename}: {errors[0].evalue}"
    print(f"{path.name}: {time.perf_counter() - t0:.1f} s")
