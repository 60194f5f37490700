"""The persistent compilation cache: a second process loads what the first compiled.

Checked by the files in a temporary cache folder and by JAX's own cache-hit events
(``jax.monitoring``), never by timing.
"""

import json
import os
import subprocess
import sys

import jaxfil

# A small jitted model: the straight rod's closed-form flow at a few points.
SCRIPT = r"""
import json, os, sys
import jax, jax.numpy as jnp
import jaxfil

events = []
jax.monitoring.register_event_listener(lambda event, **kw: events.append(event))
folder = jaxfil.enable_compilation_cache(*sys.argv[1:2])
points = jnp.array([[40e-6, 5e-6, 8e-6], [0.0, 50e-6, 8e-6], [-30e-6, -20e-6, 4e-6]])
u = jax.jit(jaxfil.rod_velocity)(points, 8e-6, 2 * jnp.pi * 3.0, 2.13e-6, 72.4e-6)
print(json.dumps({"folder": folder, "u": u.tolist(),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses"),
                  "config_dir": jax.config.jax_compilation_cache_dir}))
"""


def _run(env_update, *args):
    env = {k: v for k, v in os.environ.items() if k != "JAXFIL_NO_CACHE"}
    env.update(env_update)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, *args], capture_output=True, text=True,
                          env=env, timeout=600, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _files(folder):
    return sorted(os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs)


def test_second_process_reads_what_the_first_wrote(tmp_path):
    folder = tmp_path / "cache"
    first = _run({"JAXFIL_CACHE_DIR": str(folder)})
    assert first["folder"] == str(folder) == first["config_dir"]
    written = _files(folder)
    assert written and first["misses"] >= 1 and first["hits"] == 0
    second = _run({"JAXFIL_CACHE_DIR": str(folder)})
    assert second["hits"] >= 1 and second["misses"] == 0  # loaded, not compiled
    assert _files(folder) == written  # and nothing new to write
    assert second["u"] == first["u"]


def test_no_cache_writes_nothing_and_the_library_leaves_jax_alone(tmp_path):
    folder = tmp_path / "cache"
    off = _run({"JAXFIL_CACHE_DIR": str(folder), "JAXFIL_NO_CACHE": "1"})
    assert off["folder"] is None and off["config_dir"] is None and off["hits"] == 0
    assert not folder.exists()
    # An explicit folder is honoured too; JAXFIL_NO_CACHE still wins over it.
    off = _run({"JAXFIL_NO_CACHE": "1"}, str(tmp_path / "explicit"))
    assert off["folder"] is None and not (tmp_path / "explicit").exists()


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
