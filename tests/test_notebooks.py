"""The notebooks execute from top to bottom (at small sizes) and are stored without outputs."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

from jaxfil import _cache as jaxfil_cache

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_the_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_forward_model.ipynb", "02_piv_pipeline.ipynb",
                                           "03_inference.ipynb", "04_frequency_sweep.ipynb",
                                           "05_mixing.ipynb", "06_design.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    book = nbformat.read(path, as_version=4)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, path.name


# With `-m slow` only, for the default suite's time (25 minutes on CI's 2 cores): the design
# notebook compiles a two-condition fit (~1 min; tests/test_design.py checks inverse.design and
# `jaxfil design`), the inference notebook its fits (~80 s; tests/test_inverse_*.py and
# test_cli.py's chain run the same calls), the mixing notebook its sweeps (~90-120 s;
# tests/test_mixing.py and test_cli.py's mixing command), the forward-model notebook its first
# compilations (~48 s; tests/test_mechanics.py, test_flow.py, test_dynamics.py) and the sweep
# notebook its sweeps (~21 s; tests/test_sweep.py, test_sharding.py). The PIV notebook runs by
# default.
SLOW_NOTEBOOKS = {"01_forward_model", "03_inference", "04_frequency_sweep", "05_mixing",
                  "06_design"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow)
                                  if p.stem in SLOW_NOTEBOOKS else p for p in NOTEBOOKS],
                         ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    # The kernel inherits this environment: small sizes, one BLAS thread, no display.
    monkeypatch.setenv("JAXFIL_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The session's compilation cache (conftest), also for a notebook that does not call
    # jaxfil.enable_compilation_cache() (those that do find it through JAXFIL_CACHE_DIR): the
    # kernels load what the other kernels and the test processes compiled.
    if not jaxfil_cache.cache_disabled():  # the folder is $JAXFIL_CACHE_DIR, set by conftest
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", jaxfil_cache.default_cache_dir())
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
    book = nbformat.read(path, as_version=4)
    client = NotebookClient(book, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [out for cell in book.cells if cell.cell_type == "code"
              for out in cell.get("outputs", []) if out.get("output_type") == "error"]
    assert not errors
