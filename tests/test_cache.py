"""The persistent compilation cache: a second process loads what the first compiled.

Checked by the files in a temporary cache folder, by JAX's own cache-hit events
(``jax.monitoring``) and by its log line for programs it refuses to store (those holding host
callbacks), never by timing. The large programs (the steady state's Newton solve, the joint fit)
are only storable when they hold no ``eqx.error_if`` callback: the lowered programs are checked
for callbacks directly, against a user's own ``jit`` that keeps them.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil

# Runs the straight rod's flow (argv[1] = rod), also a steady state (steady) or a small joint fit
# (fit), with the cache in argv[2] (or the default folder), and reports JAX's cache events and
# the programs it would not store.
SCRIPT = r"""
import json, logging, sys
import jax, jax.numpy as jnp, numpy as np
import jaxfil

events = []
jax.monitoring.register_event_listener(lambda event, **kw: events.append(event))
refused = []


class Refusals(logging.Handler):
    def emit(self, record):
        if "not writing persistent cache entry" in record.getMessage().lower():
            refused.append(record.getMessage())


for name in ("jax._src.compiler", "jax._src.compilation_cache"):
    logging.getLogger(name).setLevel(logging.DEBUG)
    logging.getLogger(name).addHandler(Refusals())
what = sys.argv[1]
folder = jaxfil.enable_compilation_cache(*sys.argv[2:3])
fil = jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=16)
points = jnp.array([[40e-6, 5e-6, 8e-6], [0.0, 50e-6, 8e-6], [-30e-6, -20e-6, 4e-6]])
out = jaxfil.rod_velocity(points, 8e-6, 2 * jnp.pi * 3.0, 2.13e-6, 72.4e-6).tolist()
if what == "steady":
    st = jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
    out = [out, float(st.phase_lag), int(st.n_steps)]
elif what == "fit":
    import inverse, piv
    st = jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
    grid = np.linspace(-60e-6, 60e-6, 7)
    x, y = np.meshgrid(grid, grid)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 11.6e-6)], -1)
    u = np.asarray(jaxfil.velocity_field(st, pts, 1e-3))
    avg = piv.VectorField(x=x, y=y, u=u[:, 0].reshape(x.shape), v=u[:, 1].reshape(x.shape),
                          stderr=np.full(x.shape + (2,), 1e-7), unit="m")
    res = inverse.fit([avg], fil, 3.44e-3, [3.0], 1e-3,
                      free=("height", "bending_modulus", "magnetization"))
    out = [bool(res.converged), float(res.params["height"][0]),
           float(res.params["bending_modulus"])]
print(json.dumps({"folder": folder, "out": out, "refused": refused,
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses"),
                  "config_dir": jax.config.jax_compilation_cache_dir}))
"""


def _run(env_update, what="rod", *args):
    env = {k: v for k, v in os.environ.items() if k != "JAXFIL_NO_CACHE"}
    env.update(env_update)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, what, *args], capture_output=True,
                          text=True, env=env, timeout=900, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _files(folder):
    return sorted(os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs)


def _second_process_reads_the_first(folder, what):
    first = _run({"JAXFIL_CACHE_DIR": str(folder)}, what)
    assert first["folder"] == str(folder) == first["config_dir"]
    assert first["refused"] == []  # every program was storable (no host callbacks)
    written = _files(folder)
    assert written and first["misses"] >= 1
    second = _run({"JAXFIL_CACHE_DIR": str(folder)}, what)
    assert second["hits"] >= 1 and second["misses"] == 0  # loaded, not compiled
    assert _files(folder) == written  # and nothing new to write
    assert second["out"] == first["out"]
    return first


def test_second_process_reads_what_the_first_wrote(tmp_path):
    # The rod's flow and a steady state, called eagerly. Before issue 16 the Newton solve held
    # eqx.error_if callbacks and was compiled again in every process ("Not writing persistent
    # cache entry ... host callbacks").
    first = _second_process_reads_the_first(tmp_path / "cache", "steady")
    assert first["out"][2] >= 2  # a real Newton solve


@pytest.mark.slow
def test_joint_fit_is_compiled_once_per_machine(tmp_path):
    first = _second_process_reads_the_first(tmp_path / "cache", "fit")
    converged, height, bending = first["out"]
    assert converged
    np.testing.assert_allclose(height, 11.6e-6, rtol=1e-3)
    np.testing.assert_allclose(bending, 2.7e-21, rtol=1e-2)


def test_no_cache_writes_nothing_and_the_library_leaves_jax_alone(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    off = _run({"JAXFIL_CACHE_DIR": str(folder), "JAXFIL_NO_CACHE": "1"})
    assert off["folder"] is None and off["config_dir"] is None and off["hits"] == 0
    assert not folder.exists()
    # An explicit folder is honoured too; JAXFIL_NO_CACHE still wins over it and leaves JAX's
    # configuration as it was (here: the test session's cache; in this process, not a new one).
    monkeypatch.setenv("JAXFIL_NO_CACHE", "1")
    before = jax.config.jax_compilation_cache_dir
    assert jaxfil.enable_compilation_cache(tmp_path / "explicit") is None
    assert not (tmp_path / "explicit").exists()
    assert jax.config.jax_compilation_cache_dir == before


def test_default_folder_follows_xdg_and_jaxfil_cache_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXFIL_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jaxfil._cache.default_cache_dir() == str(tmp_path / "xdg" / "jaxfil" / "jax")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert jaxfil._cache.default_cache_dir() == str(tmp_path / "home" / ".cache" / "jaxfil" / "jax")
    monkeypatch.setenv("JAXFIL_CACHE_DIR", str(tmp_path / "moved"))
    assert jaxfil._cache.default_cache_dir() == str(tmp_path / "moved")
    for value, off in (("1", True), ("0", False), ("", False), ("true", True)):
        monkeypatch.setenv("JAXFIL_NO_CACHE", value)
        assert jaxfil._cache.cache_disabled() is off


# ------------------------------------------------------------------ callbacks in the programs
FIL = jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=16)
CONFIG = tuple(jnp.asarray(v) for v in (3.44e-3, 3.0, 11.6e-6, 1e-3))


def _callbacks(lowered) -> int:
    """Host-callback custom calls in a lowered program's StableHLO."""
    text = lowered.as_text()
    return sum("custom_call @" in line and "callback" in line for line in text.splitlines())


def test_eager_steady_state_compiles_no_callback_a_users_jit_keeps_them():
    # Lowered only (traced, not compiled): the StableHLO of the program the eager call runs.
    from jaxfil import _steady

    field, frequency, height, viscosity = CONFIG
    solve = _steady._solve_eager.lower(FIL, field, frequency, height, viscosity, None, None,
                                       1e-11, 1e-11, 64, None)
    assert _callbacks(solve) == 0
    # Under the user's jit the same public call keeps its checks (drag law, step-out): the
    # callback count is what the test above would see if the eager path lost its host checks.
    users = jax.jit(lambda h: jaxfil.steady_state(FIL, field, frequency, h, viscosity).nodes)
    assert _callbacks(users.lower(height)) >= 2


def test_joint_fit_core_compiles_no_callback():
    import inverse
    import piv
    from inverse import _fit

    grid = np.linspace(-60e-6, 60e-6, 5)
    x, y = np.meshgrid(grid, grid)
    avg = piv.VectorField(x=x, y=y, u=np.zeros_like(x), v=1e-6 * np.ones_like(x),
                          stderr=np.full(x.shape + (2,), 1e-7), unit="m")
    prep = _fit.prepare([avg], FIL, 3.44e-3, [3.0], 1e-3, initial={"height": [11.6e-6]})
    lowered = _fit.fit_core.lower(prep.theta0, prep.problem, prep.model, prep.options)
    assert _callbacks(lowered) == 0
    del inverse
