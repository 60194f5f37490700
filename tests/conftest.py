"""Test configuration: one BLAS thread and float64, both before jax is first imported; one
persistent compilation cache shared by every process of a test session."""

import os
import shutil
import tempfile

# With 2 cores OpenBLAS threading fights JAX's thread pool (a diffrax solve ran ~46x slower).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

# The session's compilation cache: set by the process that starts the session (the xdist
# controller, or the only process), inherited by the workers, notebook kernels and CLI
# subprocesses. It is empty at the start of every session (as in a clean CI clone) and removed
# at the end.
SESSION_CACHE = "JAXFIL_TEST_SESSION_CACHE"
_OWN_CACHE = pytest.StashKey[str]()  # the folder this process created (and removes)


def pytest_configure(config):
    """Point every process of the session at one fresh compilation cache folder.

    Most of the suite's time is XLA compilation, and the two workers, the notebook kernels and
    the CLI subprocesses compile many of the same programs (the eager primitives, the steady
    state's Newton solve, the flow), as does a module after ``jax.clear_caches()``. With the
    folder shared they compile each once per session and load it elsewhere. ``JAXFIL_CACHE_DIR``
    points at it, so ``jaxfil.enable_compilation_cache()`` (CLI, demo, notebooks) uses it, never
    the user's own cache; ``JAXFIL_NO_CACHE=1`` turns it off for the whole session.
    """
    import jaxfil

    if not hasattr(config, "workerinput"):  # the controller, before any worker starts
        folder = tempfile.mkdtemp(prefix="jaxfil-test-cache-")
        os.environ[SESSION_CACHE] = os.environ["JAXFIL_CACHE_DIR"] = folder
        config.stash[_OWN_CACHE] = folder
    jaxfil.enable_compilation_cache(os.environ[SESSION_CACHE])


def pytest_unconfigure(config):
    folder = config.stash.get(_OWN_CACHE, None)
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


# The files that take longest (their tests' sum, measured with --durations), longest first. The
# suite runs on two pytest-xdist workers, a whole file each (pyproject.toml); starting the long
# files first lets the two finish together instead of one waiting on a long file left to the end.
LONGEST_FIRST = ("test_demo.py", "test_inverse_fit.py", "test_notebooks.py", "test_flow.py",
                 "test_inverse_conditions.py", "test_inverse_shape.py", "test_inverse_window.py",
                 "test_batch_fit.py", "test_inverse_uncertainty.py", "test_cli.py",
                 "test_mixing.py", "test_design.py", "test_design_noise15.py", "test_dynamics.py",
                 "test_transient.py", "test_transient_free15.py", "test_fast_paths.py",
                 "test_centroids.py",
                 "test_sweep.py", "test_sharding.py", "test_mechanics.py",
                 "test_report_uncertainty.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_code():
    """Drop JAX's compiled executables after each test module.

    Every executable keeps its code in memory mappings of its own; the whole suite in one process
    compiled enough of them to approach the kernel's limit (vm.max_map_count, 65530 here), and the
    next compilation then crashed inside XLA (a segfault, not an error). Modules rarely share
    compiled functions, so clearing between them costs little.
    """
    yield
    jax.clear_caches()


# The paper's filament 0 (Table 1) at N = 40 and its steady state at 3.44 mT, 3 Hz, h = 11.6 µm in
# water: the bent filament that test_flow and test_mixing probe (a module that defines its own
# `fil` or `bent` overrides these).
@pytest.fixture(scope="module")
def fil():
    import jaxfil

    return jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=40)


@pytest.fixture(scope="module")
def bent(fil):
    import jaxfil

    return jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
