"""A second process runs the joint fit's exported program instead of tracing it again.

:func:`jaxfil._cache.exported_jit` stores ``inverse.fit_core``'s traced and lowered program
(``jax.export``) next to the persistent compilation cache. Checked by counts and files, never by
timing: the second process loads the export (none written, no new cache entry, no compilation
missed), gives the first's numbers, and the normal ``eqx.filter_jit`` path is taken, with the
same numbers, wherever the export cannot be used (a traced call, the cache off, a changed shape,
a damaged file, a program with a host callback). The default suite runs the two processes on a
small exported program (a joint fit's first process alone costs over a minute on 2 cores); the
joint fit itself, in two processes and against the cache-off path, is under ``-m slow``. The
other programs a second `jaxfil fit` runs exported (the eager steady state, the app's flow, the
height fit's; the latter under ``-m slow``) against their traced paths to 1e-10.
"""

import json
import logging
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfil import _cache

# A small joint fit (N = 16, argv[2] x argv[2] points) with the cache in argv[1] (or off by
# JAXFIL_NO_CACHE=1); prints the estimates, the export counts and JAX's cache events.
SCRIPT = r"""
import json, sys
import jax, numpy as np
import jaxfil, inverse, piv
from jaxfil import _cache

events = []
jax.monitoring.register_event_listener(lambda event, **kw: events.append(event))
folder = jaxfil.enable_compilation_cache(sys.argv[1])
fil = jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=16)
st = jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
grid = np.linspace(-60e-6, 60e-6, int(sys.argv[2]))
x, y = np.meshgrid(grid, grid)
pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 11.6e-6)], -1)
u = np.asarray(jaxfil.velocity_field(st, pts, 1e-3))
rng = np.random.default_rng(0)
noise = 2e-8 * rng.standard_normal(u.shape)
avg = piv.VectorField(x=x, y=y, u=(u + noise)[:, 0].reshape(x.shape),
                      v=(u + noise)[:, 1].reshape(x.shape),
                      stderr=np.full(x.shape + (2,), 2e-8), unit="m")
res = inverse.fit([avg], fil.replace(bending_modulus=2.2e-21), 3.44e-3, [3.0], 1e-3,
                  free=("height", "bending_modulus", "magnetization"), initial={"height": 10e-6})
print(json.dumps({
    "folder": folder, "converged": bool(res.converged),
    "estimates": [float(res.params["height"][0]), float(res.params["bending_modulus"]),
                  float(res.params["magnetization"])],
    "stderr": [float(np.ravel(res.stderr[k])[0]) for k in
               ("height", "bending_modulus", "magnetization")],
    "n_steps": int(res.n_steps), "counts": dict(_cache.export_counts),
    "hits": events.count("/jax/compilation_cache/cache_hits"),
    "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


# A small exported program (a straight rod's flow at argv[2] points and its drag) with the
# cache in argv[1]; prints its values, the export counts and JAX's cache events.
SMALL = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
import jaxfil
from jaxfil import _cache

events = []
jax.monitoring.register_event_listener(lambda event, **kw: events.append(event))
folder = jaxfil.enable_compilation_cache(sys.argv[1])


def flow(points, height):
    with jaxfil._checks.host_checked():
        u = jaxfil.rod_velocity(points, height, 2 * jnp.pi * 3.0, 2.13e-6, 72.4e-6)
        return {"u": u, "drag": jaxfil.drag_coefficients(72.4e-6, 2.13e-6, height, 1e-3)[1]}


exported = _cache.exported_jit("test_flow", to_builtin=lambda d: d, from_builtin=lambda d: d)(flow)
n = int(sys.argv[2])
points = jnp.stack([jnp.linspace(-60e-6, 60e-6, n), jnp.full(n, 20e-6), jnp.full(n, 8e-6)], -1)
out = exported(points, jnp.asarray(8e-6))
print(json.dumps({"drag": float(out["drag"]), "u": np.asarray(out["u"]).ravel().tolist(),
                  "counts": dict(_cache.export_counts),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


def _in_new_process(script, folder, size, **env_update):
    env = {k: v for k, v in os.environ.items() if k not in ("JAXFIL_NO_CACHE", "JAXFIL_CACHE_DIR")}
    env.update(env_update)
    proc = subprocess.run([sys.executable, "-c", script, str(folder), str(size)],
                          capture_output=True, text=True, env=env, timeout=1200, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _fit_in_new_process(folder, n_points=7, **env_update):
    return _in_new_process(SCRIPT, folder, n_points, **env_update)


def _entries(folder):
    """Every stored file under the cache folder (JAX's access-time files left out)."""
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, files in os.walk(folder)
                  for f in files if not f.endswith("-atime"))


def _exports(folder):
    return [f for f in _entries(folder) if f.endswith(".jaxexport")]


def test_a_second_process_loads_an_exported_program(tmp_path):
    folder = tmp_path / "cache"
    first = _in_new_process(SMALL, folder, 5)
    after_first = _entries(folder)
    second = _in_new_process(SMALL, folder, 5)
    assert first["counts"] == {"written": 1} and len(_exports(folder)) == 1
    assert second["counts"] == {"loaded": 1}
    assert _entries(folder) == after_first  # nothing new traced, compiled or stored
    assert second["misses"] == 0 and second["hits"] > 0
    np.testing.assert_allclose(second["u"], first["u"], rtol=1e-12, atol=0)
    assert second["drag"] == pytest.approx(first["drag"], rel=1e-12)
    # The normal path (no cache, no export) gives the same numbers.
    reference = _in_new_process(SMALL, tmp_path / "unused", 5, JAXFIL_NO_CACHE="1",
                                XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert reference["counts"] == {} and not (tmp_path / "unused").exists()
    np.testing.assert_allclose(second["u"], reference["u"], rtol=1e-10, atol=0)
    assert second["drag"] == pytest.approx(reference["drag"], rel=1e-10)


@pytest.fixture(scope="module")
def two_processes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cache")
    first = _fit_in_new_process(folder)
    after_first = _entries(folder)
    second = _fit_in_new_process(folder)
    return folder, first, after_first, second


@pytest.mark.slow
def test_a_second_process_loads_the_exported_fit(two_processes):
    folder, first, after_first, second = two_processes
    # fit_core and the eager steady state the script solves first
    assert first["counts"] == {"written": 2}
    assert sorted(f.split("-")[0] for f in _exports(folder)) == ["exported/fit_core",
                                                                  "exported/steady_state"]
    assert second["counts"] == {"loaded": 2}  # nothing traced for export, no fallback
    # No new program compiled or stored: everything the second process runs was in the cache.
    assert _entries(folder) == after_first
    assert second["misses"] == 0 and second["hits"] > 0
    assert first["converged"] and second["converged"]
    assert second["n_steps"] == first["n_steps"]
    np.testing.assert_allclose(second["estimates"], first["estimates"], rtol=1e-10)
    np.testing.assert_allclose(second["stderr"], first["stderr"], rtol=1e-10)
    # The fit found the truth it was made from (to a few standard errors).
    truth = np.array([11.6e-6, 2.7e-21, 3.3e-8])
    assert np.all(np.abs(np.array(first["estimates"]) - truth) < 5 * np.array(first["stderr"]))


@pytest.mark.slow
def test_the_exported_fit_equals_the_normal_path_and_a_new_shape_exports_anew(two_processes,
                                                                              tmp_path):
    folder, _, _, second = two_processes
    # The reference path: no cache, no export (and nothing written to the default folder).
    reference = _fit_in_new_process(tmp_path / "unused", JAXFIL_NO_CACHE="1",
                                    XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert reference["folder"] is None and reference["counts"] == {}
    assert not (tmp_path / "unused").exists() and not (tmp_path / "xdg").exists()
    np.testing.assert_allclose(second["estimates"], reference["estimates"], rtol=1e-10)
    np.testing.assert_allclose(second["stderr"], reference["stderr"], rtol=1e-10)
    assert second["n_steps"] == reference["n_steps"]
    # Another data size is another program: exported anew, the first export left alone.
    other = _fit_in_new_process(folder, n_points=6)
    assert other["counts"] == {"written": 1, "loaded": 1} and len(_exports(folder)) == 3
    assert sum("fit_core" in f for f in _exports(folder)) == 2
    assert other["converged"]


class _Data(eqx.Module):
    values: jax.Array
    scale: float = eqx.field(static=True)


class _Out(eqx.Module):
    total: jax.Array
    parts: dict


def _fn(x, data, power):
    y = jnp.sin(x) * data.values ** power / data.scale
    return _Out(total=jnp.sum(y), parts={"y": y, "max": jnp.max(y)})


_exported = _cache.exported_jit("test_fn", to_builtin=lambda o: (o.total, o.parts),
                                from_builtin=lambda t: _Out(*t))(_fn)


def _same(a, b):
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-12, atol=0)


@pytest.fixture
def export_folder(tmp_path, monkeypatch):
    """Exporting on into a temporary folder (JAX's own configuration left alone)."""
    folder = tmp_path / "exported"
    monkeypatch.setitem(_cache._export_state, "folder", str(folder))
    monkeypatch.setattr(_cache, "_exported_calls", {})
    monkeypatch.setattr(_cache, "export_counts", type(_cache.export_counts)())
    return folder


def test_exported_jit_matches_the_normal_path_and_falls_back_cleanly(export_folder, caplog):
    x = jnp.linspace(0.1, 1.0, 5)
    data = _Data(values=jnp.arange(1.0, 6.0), scale=2.0)
    reference = eqx.filter_jit(_fn)(x, data, 3)
    _same(_exported(x, data, 3), reference)
    assert dict(_cache.export_counts) == {"written": 1} and len(os.listdir(export_folder)) == 1
    _same(_exported(x, data, 3), reference)  # this process's program reused: nothing new
    assert dict(_cache.export_counts) == {"written": 1}
    # A new process (the in-process programs forgotten) loads the file.
    _cache._exported_calls.clear()
    _same(_exported(x, data, 3), reference)
    assert _cache.export_counts["loaded"] == 1
    # Another shape, another static value: other programs, other files.
    _same(_exported(x[:3], _Data(values=data.values[:3], scale=2.0), 3),
          eqx.filter_jit(_fn)(x[:3], _Data(values=data.values[:3], scale=2.0), 3))
    _same(_exported(x, _Data(values=data.values, scale=4.0), 2),
          eqx.filter_jit(_fn)(x, _Data(values=data.values, scale=4.0), 2))
    assert _cache.export_counts["written"] == 3 and len(os.listdir(export_folder)) == 3
    # Under a trace the normal path: differentiable, vmappable, nothing exported.
    grad = jax.grad(lambda v: _exported(v, data, 3).total)(x)
    np.testing.assert_allclose(grad, jnp.cos(x) * data.values ** 3 / 2.0, rtol=1e-12)
    batched = jax.vmap(lambda v: _exported(v, data, 3).total)(jnp.stack([x, 2 * x]))
    np.testing.assert_allclose(batched[0], reference.total, rtol=1e-12)
    assert _cache.export_counts["written"] == 3
    # A damaged file: a warning, the normal path, the same numbers.
    _cache._exported_calls.clear()
    for name in os.listdir(export_folder):
        (export_folder / name).write_bytes(b"not an export")
    with caplog.at_level(logging.WARNING, logger="jaxfil._cache"):
        _same(_exported(x, data, 3), reference)
    assert _cache.export_counts["fallback"] == 1 and "not used" in caplog.text


def test_exported_jit_stores_nothing_with_the_cache_off_or_a_host_callback(export_folder,
                                                                           monkeypatch):
    x = jnp.linspace(0.1, 1.0, 5)
    checked = _cache.exported_jit("test_checked", to_builtin=lambda y: y,
                                  from_builtin=lambda y: y)(
        lambda v: eqx.error_if(v, v > 10.0, "too large") * 2.0)
    np.testing.assert_allclose(checked(x), 2 * x)
    assert _cache.export_counts["fallback"] == 1 and not export_folder.exists()
    with pytest.raises(Exception, match="too large"):  # the check still works on that path
        checked(x + 20.0)
    monkeypatch.setitem(_cache._export_state, "folder", None)
    data = _Data(values=jnp.arange(1.0, 6.0), scale=2.0)
    _same(_exported(x, data, 3), eqx.filter_jit(_fn)(x, data, 3))
    assert not export_folder.exists() and "written" not in _cache.export_counts


# ------------------------------------------------------- the other programs a `jaxfil fit` runs
# Each compared once with its traced path (exported and compiled in this process; loading a
# file is the mechanism tested above). N = 16 and a few points: every program compiles twice.
def _close(a, b, rtol=1e-10):
    """Every leaf of ``a`` equal to ``b``'s to ``rtol`` of the leaf's largest magnitude."""
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        u, v = np.asarray(u, float), np.asarray(v, float)
        scale = max(float(np.max(np.abs(v))), 1e-300) if v.size else 1.0
        np.testing.assert_allclose(u, v, rtol=0, atol=rtol * scale)


@pytest.fixture(scope="module")
def exported_state(tmp_path_factory):
    """Exporting on (a module's folder); the steady state (N = 16) by the exported program and
    by the traced one, and the export counts after it."""
    import jaxfil
    from jaxfil import _steady

    folder = tmp_path_factory.mktemp("exported")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(_cache._export_state, "folder", str(folder))
        mp.setattr(_cache, "_exported_calls", {})
        mp.setattr(_cache, "export_counts", type(_cache.export_counts)())
        fil = jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=16)
        config = tuple(jnp.asarray(v) for v in (3.44e-3, 3.0, 11.6e-6, 1e-3))
        traced = _steady._solve(fil, *config, None, None, 1e-11, 1e-11, 64, None,
                                checked_on_host=True)
        state = jaxfil.steady_state(fil, *config)
        counts = dict(_cache.export_counts)
        yield folder, fil, config, state, traced, counts


def test_the_exported_steady_state_equals_the_traced_solve(exported_state):
    import jaxfil

    folder, fil, (field, frequency, height, viscosity), state, traced, counts = exported_state
    assert counts == {"written": 1} and bool(state.converged)
    assert [f.split("-")[0] for f in os.listdir(folder)] == ["steady_state"]
    _close(state, traced)
    assert int(state.n_steps) == int(traced.n_steps)
    # Step-out still raises after the exported program (its status checked on the host).
    with pytest.raises(jaxfil.SteppedOutError):
        jaxfil.steady_state(fil, field, 100 * frequency, height, viscosity)


def test_the_apps_exported_flow_equals_velocity_field(exported_state):
    import jaxfil
    from jaxfil.app import _shared

    folder, _, _, state, _, _ = exported_state
    grid = np.linspace(-60e-6, 60e-6, 5)
    x, y = np.meshgrid(grid, grid)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 11.6e-6)], -1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(_cache._export_state, "folder", str(folder))
        u = _shared.flow(state, pts, 2e-3)
        assert "velocity_field" in [f.split("-")[0] for f in os.listdir(folder)]
        with pytest.raises(ValueError, match="above the wall"):
            _shared.flow(state, pts * np.array([1.0, 1.0, -1.0]))
        with pytest.raises(ValueError, match="viscosity"):
            _shared.flow(state, pts, -1e-3)
    _close(u, jaxfil.velocity_field(state, pts, 2e-3))


@pytest.mark.slow  # four compilations of the rod fit: ~20 s on 2 idle cores
def test_the_exported_height_fit_equals_the_traced_one(export_folder, monkeypatch):
    import jaxfil
    import inverse
    import piv

    length, radius, omega, h = 72.4e-6, 2.13e-6, 2 * np.pi * 1.0, 5e-6
    xs = np.linspace(-length, length, 9)  # nodes at x = +-L/4
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, h)], -1)
    u = np.asarray(jaxfil.rod_velocity(jnp.asarray(pts), h, omega, radius, length))
    sigma = 0.01 * np.abs(u[:, 1]).max()
    noisy = u[:, :2] + np.random.default_rng(3).normal(0.0, sigma, (len(u), 2))
    avg = piv.VectorField(x=gx, y=gy, u=noisy[:, 0].reshape(gx.shape),
                          v=noisy[:, 1].reshape(gx.shape),
                          stderr=np.full((2,) + gx.shape, sigma), unit="m")

    def fitted():
        res = inverse.fit_height(avg, length, radius, omega)
        return (res.params["height"], res.stderr["height"], res.chi2, res.n_steps,
                res.profile.chi2, np.asarray(res.model[0].v)[np.isfinite(res.model[0].v)])

    monkeypatch.setitem(_cache._export_state, "folder", None)
    traced = fitted()  # eqx.filter_jit's path
    monkeypatch.setitem(_cache._export_state, "folder", str(export_folder))
    exported = fitted()
    # height_core, the chi-square scan (one program for the scan and the profile) and the
    # coordinate map (at the fit's point and on the profile's grid: two shapes)
    assert sorted(f.split("-")[0] for f in os.listdir(export_folder)) == [
        "height_chi2", "height_coordinates", "height_coordinates", "height_core"]
    assert abs(exported[0] - h) < 4 * exported[1]  # and the fit found the truth
    assert exported[3] == traced[3]
    _close(exported, traced)


def test_the_frames_meat_is_the_banded_sum_over_frames():
    from inverse import _covariance

    rng = np.random.default_rng(0)
    n_frames, n_pts, p = 4, 9, 3
    xs = np.arange(3.0) * 1e-6
    points = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    devs = _covariance.FrameDeviations(u=rng.normal(size=(n_frames, n_pts, 2)), points=points,
                                       n_frames=n_frames)
    jac = rng.normal(size=(n_pts, 2, p))
    meat = _covariance.frame_meat([jac], [devs], band=1.5)
    # sum over frames and node pairs less than 1.5 grid spacings apart, term by term
    expected = np.zeros((p, p))
    for f in range(n_frames):
        g = [devs.u[f, i] @ jac[i] for i in range(n_pts)]
        for i in range(n_pts):
            for j in range(n_pts):
                if np.rint(np.hypot(*(points[i] - points[j])) / 1e-6) < 1.5:
                    expected += np.outer(g[i], g[j])
    expected *= n_frames / (n_frames - 1)
    evals, evecs = np.linalg.eigh(expected)
    expected = (evecs * np.clip(evals, 0.0, None)) @ evecs.T
    np.testing.assert_allclose(meat, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
