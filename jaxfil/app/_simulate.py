"""The simulate stage (``jaxfil simulate``): steady shapes, force densities and the model flow.

One HDF5 group ``/simulation`` with a subgroup per frequency (``1Hz``, ``3Hz``, ...), optional
straight-rod fields (``rod/00``, ``rod/01``, ...) and tracer paths (``tracers/rod``,
``tracers/bent``); :data:`SCHEMA` is the layout.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

import jaxfil
from jaxfil.io import SchemaError, write_hdf5
from piv import VectorField

from . import plot
from ._shared import (
    DEMO_FREQUENCIES,
    DEMO_HEIGHTS,
    FILAMENT_0,
    Group,
    StageMissing,
    case_name,
    flow,
    flow_grid,
    group_content,
    jitted,
    model_filament,
    progress_bar,
    read_hdf5,
    required,
    steady,
)

__all__ = ["SCHEMA", "simulate_stage", "read_simulation", "simulation_figures"]

_FLOW = {"x": "m", "y": "m", "u": "m/s", "v": "m/s"}
#: The layout of ``simulation.h5`` (``<case>``: one subgroup per frequency, see :func:`case_name`).
SCHEMA = {
    "simulation": Group({}, meaning="attrs: frequencies (Hz), heights (m), n_segments"),
    "simulation/<case>": Group(
        {"nodes": "m", "force_density": "N/m", "tension": "N", "phase_lag": "rad",
         "omega": "rad/s", **_FLOW, "w": "m/s"},
        required=("nodes", "x", "y", "u", "v"),
        meaning="steady state and flow in the plane z = h, co-rotating frame"),
    "simulation/rod": Group({"heights": "m"}, optional=True,
                            meaning="straight-rod fields, subgroups 00, 01, ... (attrs: omega)"),
    "simulation/rod/<k>": Group(_FLOW, optional=True, meaning="one rod field (attrs: height)"),
    "simulation/tracers/<rod|bent>": Group({"positions": "m", "times": "s", "nodes": "m"},
                                           optional=True, meaning="tracer paths, lab frame"),
}


def simulate_stage(out_dir, *, params=None, frequencies=DEMO_FREQUENCIES, heights=DEMO_HEIGHTS,
                   n_segments=80, grid_points=41, extent=None, figures=True, tracers=False,
                   rod_heights=None, progress=True, file_name="simulation.h5"):
    """Steady shapes and flows for several frequencies; HDF5 and PNG figures.

    **Arguments:**
    - `out_dir`: output folder.
    - `params`: filament / field / fluid parameters (keys of :data:`FILAMENT_0`, SI units).
    - `frequencies`: field frequencies (Hz).
    - `heights`: one height (m) per frequency, or one for all.
    - `n_segments`: discretisation of the centre line.
    - `grid_points`: flow grid points per side in the plane z = h.
    - `extent`: half-width of the flow grid (m); default 0.8 L.
    - `figures`: write ``shapes.png`` and ``flow_<f>Hz.png``.
    - `tracers`: also integrate tracer paths near a rod and near the bent filament
      (``/simulation/tracers``; needs :func:`jaxfil.tracer_paths`).
    - `rod_heights`: heights (m) of straight-rod fields (``/simulation/rod``; needs
      :func:`jaxfil.rod_velocity`), None for none.
    - `progress`: show a progress bar.
    - `file_name`: name of the HDF5 file in ``out_dir``.

    **Returns:** ``(path, states)``: the HDF5 file and the steady states.
    """
    params = dict(FILAMENT_0 if params is None else params)
    freqs = [float(f) for f in np.atleast_1d(frequencies)]
    hs = [float(h) for h in np.broadcast_to(np.asarray(heights, float), (len(freqs),))]
    length = params["length"]
    extent = 0.8 * length if extent is None else float(extent)
    if not extent > 0:
        raise ValueError(f"extent must be positive (m), got {extent}")
    if int(grid_points) < 2:
        raise ValueError(f"grid_points must be at least 2, got {grid_points}")
    fil = model_filament(params, n_segments)
    groups = {"simulation": {"attrs": {"frequencies": freqs, "heights": hs,
                                        "n_segments": int(n_segments)}}}
    states = []
    bar = progress_bar(desc="simulate", total=len(freqs), enabled=progress)
    for f, h in zip(freqs, hs):
        st = steady(fil, params["field"], f, h, params["viscosity"])
        gx, gy, pts = flow_grid(extent, int(grid_points), h)
        vel = flow(st, pts).reshape(gx.shape + (3,))
        groups["simulation"][case_name(f)] = group_content(SCHEMA, "simulation/<case>", {
            "nodes": np.asarray(st.nodes), "force_density": np.asarray(st.force_density),
            "tension": np.asarray(st.tension), "phase_lag": float(st.phase_lag),
            "omega": float(st.omega), "x": gx, "y": gy, "u": vel[..., 0], "v": vel[..., 1],
            "w": vel[..., 2]}, attrs={"frequency": f, "height": h, "converged": bool(st.converged),
                                      "plane": "z = height, co-rotating frame (mid-part along +x)"})
        states.append(st)
        bar.update()
    bar.close()
    if rod_heights is not None:
        groups["simulation"]["rod"] = _rod_group(params, rod_heights, freqs[-1], extent,
                                                 int(grid_points))
    if tracers:
        groups["simulation"]["tracers"] = _tracer_group(params, fil, freqs, hs, states, progress)
    path = write_simulation(os.path.join(out_dir, file_name), groups["simulation"], params)
    if figures:
        simulation_figures(out_dir, groups["simulation"], params)
    return path, states


def write_simulation(path, simulation, params):
    """Write the ``/simulation`` group (layout :data:`SCHEMA`) atomically; returns the path."""
    return write_hdf5(path, {"simulation": simulation}, params=params)


def read_simulation(path):
    """``(simulation group, params)`` of a ``simulation.h5``, layout checked (:data:`SCHEMA`)."""
    groups, params = read_hdf5(path, required=required(SCHEMA))
    sim = groups["simulation"]
    for name, case in sim.items():
        if isinstance(case, dict) and name not in ("rod", "tracers", "attrs", "units"):
            lacking = [k for k in SCHEMA["simulation/<case>"].required if k not in case]
            if lacking:
                raise SchemaError(f"{path} lacks " + ", ".join(f"/simulation/{name}/{k}"
                                                                 for k in lacking))
    return sim, params


def _rod_group(params, heights, frequency, extent, n):
    rod = jitted("rod_velocity")
    hs = np.atleast_1d(np.asarray(heights, float))
    omega = 2.0 * np.pi * frequency
    out = group_content(SCHEMA, "simulation/rod", {"heights": hs}, attrs={"omega": omega})
    for k, h in enumerate(hs):
        gx, gy, pts = flow_grid(extent, n, h)
        vel = np.asarray(rod(pts, *(jnp.asarray(float(v)) for v in (h, omega, params["radius"],
                                                                      params["length"]))))
        vel = vel.reshape(gx.shape + (3,))
        out[f"{k:02d}"] = group_content(SCHEMA, "simulation/rod/<k>",
                                        {"x": gx, "y": gy, "u": vel[..., 0], "v": vel[..., 1]},
                                        attrs={"height": float(h)})
    return out


def _tracer_group(params, fil, freqs, hs, states, progress, n_rotations=30, n_tracers=4):
    """Tracer paths near a (nearly) straight rod and near the most bent steady filament."""
    if not hasattr(jaxfil, "tracer_paths"):
        raise StageMissing("jaxfil.tracer_paths is not available in this installation")
    k = int(np.argmax([float(np.ptp(np.asarray(s.nodes)[:, 1])) for s in states]))
    f, h = freqs[k], hs[k]
    # A filament 1000x stiffer at the same frequency and height is a straight rod.
    stiff = fil.replace(bending_modulus=fil.bending_modulus * 1e3)
    rod = steady(stiff, params["field"], f, h, params["viscosity"])
    length = params["length"]
    starts = np.column_stack([np.linspace(0.55, 0.85, n_tracers) * length / 2,
                              np.full(n_tracers, 0.1 * length), np.full(n_tracers, h)])
    out = {"attrs": {"frequency": f, "height": h, "n_rotations": n_rotations}}
    bar = progress_bar(desc="tracer paths", total=2, enabled=progress)
    for name, st in (("rod", rod), ("bent", states[k])):
        res = jaxfil.tracer_paths(st, starts, n_rotations=n_rotations)
        pos, ts = _paths_arrays(res)
        out[name] = group_content(SCHEMA, "simulation/tracers/<rod|bent>",
                                  {"positions": pos, "times": ts, "nodes": np.asarray(st.nodes)})
        bar.update()
    bar.close()
    return out


def _paths_arrays(res):
    """(n_tracers, n_times, 3) lab-frame positions (m) and (n_times,) times (s) of
    :func:`jaxfil.tracer_paths`' result."""
    return np.asarray(res.lab, float), np.asarray(res.ts, float)


def simulation_figures(out_dir, sim, params):
    """``shapes.png``, ``flow_<f>Hz.png`` and, when present, ``rod_fields.png`` and
    ``tracer_paths.png`` from a ``/simulation`` group (as :func:`read_simulation` returns it)."""
    cases = [(k, v) for k, v in sim.items() if isinstance(v, dict) and "nodes" in v]
    labels = [f"{v['attrs']['frequency']:g} Hz, h = {v['attrs']['height'] * 1e6:.3g} µm"
              for _, v in cases]
    plot.save_figure(plot.plot_shapes([v["nodes"] for _, v in cases], labels),
                     os.path.join(out_dir, "shapes.png"))
    for (name, v), label in zip(cases, labels):
        field = VectorField(x=v["x"], y=v["y"], u=v["u"], v=v["v"], unit="m")
        scale = abs(float(v["omega"])) * params["length"] / 2
        fig = plot.plot_field(field, speed_scale=scale, nodes=v["nodes"],
                              title=f"model flow at z = h, {label}")
        plot.save_figure(fig, os.path.join(out_dir, f"flow_{name}.png"))
    if "rod" in sim:
        rod = sim["rod"]
        fields = [VectorField(x=rod[k]["x"], y=rod[k]["y"], u=rod[k]["u"], v=rod[k]["v"],
                              unit="m") for k in sorted(rod) if k.isdigit()]
        scale = float(rod["attrs"]["omega"]) * params["length"] / 2
        fig = plot.plot_rod_fields(fields, rod["heights"], speed_scale=scale,
                                   length=params["length"])
        plot.save_figure(fig, os.path.join(out_dir, "rod_fields.png"))
    if "tracers" in sim:
        tr = sim["tracers"]
        fig = plot.plot_tracer_paths([tr["rod"]["positions"], tr["bent"]["positions"]],
                                     [tr["rod"]["times"], tr["bent"]["times"]],
                                     ["near a straight rod", "near the bent filament"],
                                     nodes=[tr["rod"]["nodes"], tr["bent"]["nodes"]])
        plot.save_figure(fig, os.path.join(out_dir, "tracer_paths.png"))

