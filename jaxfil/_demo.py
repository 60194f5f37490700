"""The stages of the command line and the built-in demo, at the edges of the library.

Each stage reads and writes the HDF5 layout of :mod:`jaxfil.io` (one group per stage) and is what
one ``jaxfil`` subcommand runs:

- :func:`simulate_stage` (``jaxfil simulate``): steady shapes, force densities and the flow on a
  grid in the plane z = h, for several frequencies and heights;
- :func:`piv_stage` (``jaxfil piv``): double frames -> filament mask -> rotation angles -> centre of
  rotation -> PIV of every double frame;
- :func:`average_stage` (``jaxfil average``): co-rotating average, conversion to metres, line
  integrals;
- :func:`fit_stage` (``jaxfil fit``): the straight-rod height fit per frequency and the joint
  (h, A, M) fit, with the fitted model's fields for the figures;
- :func:`report_stage` (``jaxfil report``): figures and a Markdown summary from the files.

:func:`run_demo` (``jaxfil demo``) chains them on synthetic µPIV images of the paper's filament 0
(Table 1) with known truth. Nothing here is traced by JAX; the numeric work is done by the
library's pure functions.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import time
from collections.abc import Callable, Sequence

import numpy as np

__all__ = [
    "FILAMENT_0", "DEMO_FREQUENCIES", "DEMO_HEIGHTS", "Imaging", "PivSettings", "StageMissing",
    "simulate_stage", "piv_stage", "average_stage", "fit_stage", "report_stage", "run_demo",
]

#: The paper's filament 0 (Table 1), SI units.
FILAMENT_0 = dict(n_beads=17, length=72.4e-6, radius=2.13e-6, field=3.44e-3,
                  bending_modulus=2.7e-21, magnetization=3.3e-8, viscosity=1e-3)
#: Field frequencies (Hz) of the demo and of ``jaxfil simulate`` without arguments.
DEMO_FREQUENCIES = (1.0, 3.0, 5.0)
#: Hovering heights (m): 2.95 um at 1 Hz and 11.6 um at 3 Hz as in the paper; 5 Hz higher (chosen).
DEMO_HEIGHTS = (2.95e-6, 11.6e-6, 20.0e-6)


class StageMissing(RuntimeError):
    """A stage needs a library function that is not available (yet) in this installation."""


# ------------------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class Imaging:
    """How the synthetic µPIV images are taken (SI units unless stated).

    The optics are an assumption, not the paper's values: 0.65 um per pixel (a 10x objective on a
    camera with 6.5 um pixels); 0.53 um tracers, whose diffraction-limited images are about 3 px
    across at that magnification.

    **Fields:**
    - `pixel_size`: object-plane size of a pixel (m).
    - `frame_rate`: double frames per second (Hz); the paper's camera: 6.1 Hz.
    - `max_displacement`: tracer displacement at the filament tips between the two frames of a
      double frame (px); sets the inter-frame time dt = max_displacement * pixel_size / (omega L/2).
    - `tracer_diameter`: tracer particle diameter (m); the seeded slab keeps them off the wall.
    - `particle_diameter`: e^-2 diameter of a tracer image (px).
    - `density`: tracers per pixel of image area.
    - `depth_of_field`: e^-2 full width of the intensity fall-off with distance from the focal
      plane (m).
    - `depth`: thickness of the seeded slab around the focal plane (m), clipped at the wall.
    - `noise`: image noise (fraction of full scale).
    - `drift`: slow drift of the centre of rotation (px per double frame).
    - `view`: ``"below"`` (inverted microscope, through the wall) or ``"above"``.
    - `shape`: image shape (rows, columns).
    - `n_frames`: double frames per frequency.
    """

    pixel_size: float = 0.65e-6
    frame_rate: float = 6.1
    max_displacement: float = 3.0
    tracer_diameter: float = 0.53e-6
    particle_diameter: float = 3.0
    density: float = 0.02
    depth_of_field: float = 3.0e-6
    depth: float = 6.0e-6
    noise: float = 0.05
    drift: tuple = (0.15, -0.1)
    view: str = "below"
    shape: tuple = (224, 224)
    n_frames: int = 12

    def dt(self, frequency: float, length: float) -> float:
        """Inter-frame time (s) giving ``max_displacement`` px at the tips."""
        tip_speed = 2.0 * math.pi * abs(frequency) * length / 2.0
        return self.max_displacement * self.pixel_size / tip_speed


@dataclasses.dataclass(frozen=True)
class PivSettings:
    """PIV and averaging settings (pixels).

    **Fields:**
    - `window`, `step`: interrogation window and step (int, or tuples for multi-pass).
    - `dilation_radius`: growth of the filament mask (px).
    - `grid`, `radius`: co-rotating averaging grid spacing and averaging radius (px).
    """

    window: int | tuple = 32
    step: int | tuple = 16
    dilation_radius: int = 3
    grid: float = 16.0
    radius: float = 9.0


def _progress(iterable=None, *, desc, total=None, enabled=True):
    from tqdm import tqdm

    # disable=None: bars only on a terminal, so that logs and captured stderr stay clean.
    return tqdm(iterable, desc=desc, total=total, disable=None if enabled else True, leave=False,
                dynamic_ncols=True)


def _case_name(frequency: float) -> str:
    """Group / file name of one frequency: ``3Hz``, ``2.5Hz``."""
    return f"{frequency:g}Hz".replace("-", "m")


# ---------------------------------------------------------------------------------- the model
def _filament(params: dict, n_segments: int):
    from . import Filament

    return Filament(params["length"], params["radius"], params["bending_modulus"],
                    params["magnetization"], n_segments=n_segments)


def _steady(fil, field, frequency, height, viscosity, throw=True):
    import jax.numpy as jnp

    from . import steady_state

    # Arrays, not Python floats: steady_state's jit would otherwise compile once per value.
    return steady_state(fil, jnp.asarray(float(field)), jnp.asarray(float(frequency)),
                        jnp.asarray(float(height)), jnp.asarray(float(viscosity)), throw=throw)


_JITTED = {}


def _jitted(name):
    """``jaxfil.<name>`` under ``eqx.filter_jit``, made once (so its compilations are reused)."""
    import jaxfil

    if not hasattr(jaxfil, name):
        raise StageMissing(f"jaxfil.{name} is not available in this installation")
    if name not in _JITTED:
        import equinox as eqx

        _JITTED[name] = eqx.filter_jit(getattr(jaxfil, name))
    return _JITTED[name]


def _velocity_function():
    return _jitted("velocity_field")


_CHUNK = 512  # points per velocity_field call: one compiled shape for any number of points


def flow(state, points, viscosity=None) -> np.ndarray:
    """Lab-frame fluid velocity (m/s) around a steady state at co-rotating points (P, 3) (m).

    Calls :func:`jaxfil.velocity_field` in fixed-size chunks so that any number of points reuses
    one compiled function.
    """
    fn = _velocity_function()
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    if n == 0:
        return np.zeros((0, 3))
    size = _CHUNK * int(math.ceil(n / _CHUNK))
    padded = np.empty((size, 3))
    padded[:n] = pts
    # Padding far from the filament, in the fluid: harmless values, discarded.
    padded[n:] = [10.0 * float(state.length), 0.0, 2.0 * float(state.length)]
    out = [np.asarray(fn(state, padded[k:k + _CHUNK], viscosity)) for k in range(0, size, _CHUNK)]
    return np.concatenate(out)[:n]


def _grid_points(extent: float, n: int, height: float):
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)])
    return gx, gy, pts


def _circle_integrals(state, radii, height, n_points=180):
    """Exact circulation and flux (m^2/s) of the model's in-plane flow on circles at z = height."""
    phi = 2.0 * np.pi * np.arange(n_points) / n_points
    r = np.asarray(radii, float)
    pts = np.column_stack([(r[:, None] * np.cos(phi)).ravel(), (r[:, None] * np.sin(phi)).ravel(),
                           np.full(r.size * n_points, height)])
    vel = flow(state, pts).reshape(r.size, n_points, 3)
    ds = 2.0 * np.pi * r / n_points
    circ = (-vel[..., 0] * np.sin(phi) + vel[..., 1] * np.cos(phi)).sum(axis=1) * ds
    flux = (vel[..., 0] * np.cos(phi) + vel[..., 1] * np.sin(phi)).sum(axis=1) * ds
    return circ, flux


# ------------------------------------------------------------------------------ simulate stage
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
    from .io import write_hdf5

    params = dict(FILAMENT_0 if params is None else params)
    freqs = [float(f) for f in np.atleast_1d(frequencies)]
    hs = [float(h) for h in np.broadcast_to(np.asarray(heights, float), (len(freqs),))]
    length = params["length"]
    extent = 0.8 * length if extent is None else float(extent)
    if not extent > 0:
        raise ValueError(f"extent must be positive (m), got {extent}")
    if int(grid_points) < 2:
        raise ValueError(f"grid_points must be at least 2, got {grid_points}")
    fil = _filament(params, n_segments)
    groups = {"simulation": {"attrs": {"frequencies": freqs, "heights": hs,
                                        "n_segments": int(n_segments)}}}
    states = []
    bar = _progress(desc="simulate", total=len(freqs), enabled=progress)
    for f, h in zip(freqs, hs):
        st = _steady(fil, params["field"], f, h, params["viscosity"])
        gx, gy, pts = _grid_points(extent, int(grid_points), h)
        vel = flow(st, pts).reshape(gx.shape + (3,))
        groups["simulation"][_case_name(f)] = {
            "nodes": np.asarray(st.nodes), "force_density": np.asarray(st.force_density),
            "tension": np.asarray(st.tension), "phase_lag": float(st.phase_lag),
            "omega": float(st.omega), "x": gx, "y": gy, "u": vel[..., 0], "v": vel[..., 1],
            "w": vel[..., 2],
            "units": {"nodes": "m", "force_density": "N/m", "tension": "N", "phase_lag": "rad",
                      "omega": "rad/s", "x": "m", "y": "m", "u": "m/s", "v": "m/s", "w": "m/s"},
            "attrs": {"frequency": f, "height": h, "converged": bool(st.converged),
                      "plane": "z = height, co-rotating frame (mid-part along +x)"},
        }
        states.append(st)
        bar.update()
    bar.close()
    if rod_heights is not None:
        groups["simulation"]["rod"] = _rod_group(params, rod_heights, freqs[-1], extent,
                                                 int(grid_points))
    if tracers:
        groups["simulation"]["tracers"] = _tracer_group(params, fil, freqs, hs, states, progress)
    path = write_hdf5(os.path.join(out_dir, file_name), groups, params=params)
    if figures:
        _simulation_figures(out_dir, groups["simulation"], params)
    return path, states


def _rod_group(params, heights, frequency, extent, n):
    import jax.numpy as jnp

    rod = _jitted("rod_velocity")
    hs = np.atleast_1d(np.asarray(heights, float))
    omega = 2.0 * np.pi * frequency
    out = {"heights": hs, "units": {"heights": "m"}, "attrs": {"omega": omega}}
    for k, h in enumerate(hs):
        gx, gy, pts = _grid_points(extent, n, h)
        vel = np.asarray(rod(pts, *(jnp.asarray(float(v)) for v in (h, omega, params["radius"],
                                                                      params["length"]))))
        vel = vel.reshape(gx.shape + (3,))
        out[f"{k:02d}"] = {"x": gx, "y": gy, "u": vel[..., 0], "v": vel[..., 1],
                           "units": {"x": "m", "y": "m", "u": "m/s", "v": "m/s"},
                           "attrs": {"height": float(h)}}
    return out


def _tracer_group(params, fil, freqs, hs, states, progress, n_rotations=30, n_tracers=4):
    """Tracer paths near a (nearly) straight rod and near the most bent steady filament."""
    import jaxfil

    if not hasattr(jaxfil, "tracer_paths"):
        raise StageMissing("jaxfil.tracer_paths is not available in this installation")
    k = int(np.argmax([float(np.ptp(np.asarray(s.nodes)[:, 1])) for s in states]))
    f, h = freqs[k], hs[k]
    # A filament 1000x stiffer at the same frequency and height is a straight rod.
    stiff = fil.replace(bending_modulus=fil.bending_modulus * 1e3)
    rod = _steady(stiff, params["field"], f, h, params["viscosity"])
    length = params["length"]
    starts = np.column_stack([np.linspace(0.55, 0.85, n_tracers) * length / 2,
                              np.full(n_tracers, 0.1 * length), np.full(n_tracers, h)])
    out = {"attrs": {"frequency": f, "height": h, "n_rotations": n_rotations}}
    bar = _progress(desc="tracer paths", total=2, enabled=progress)
    for name, st in (("rod", rod), ("bent", states[k])):
        res = jaxfil.tracer_paths(st, starts, n_rotations=n_rotations)
        pos, ts = _paths_arrays(res)
        out[name] = {"positions": pos, "times": ts, "nodes": np.asarray(st.nodes),
                     "units": {"positions": "m", "times": "s", "nodes": "m"}}
        bar.update()
    bar.close()
    return out


def _paths_arrays(res):
    """(n_tracers, n_times, 3) lab-frame positions (m) and (n_times,) times (s) of
    :func:`jaxfil.tracer_paths`' result."""
    return np.asarray(res.lab, float), np.asarray(res.ts, float)


def _simulation_figures(out_dir, sim, params):
    from piv import VectorField

    from . import plot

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


# ---------------------------------------------------------------------------------- piv stage
def piv_stage(frames, *, times=None, settings: PivSettings = PivSettings(), fields=None,
              progress=True):
    """From double frames to PIV fields, filament angles and centres of rotation (pixels).

    **Arguments:**
    - `frames`: (n, 2, H, W) double frames (frame a, frame b).
    - `times`: (n,) frame-a times (s), for the drift model of the centre; default the index.
    - `settings`: PIV settings.
    - `fields`: vectors measured elsewhere (e.g. PIVlab), one field in px per double frame; the
      frames then only give the geometry.
    - `progress`: show progress bars.

    **Returns:** dict with ``fields`` (list of :class:`piv.VectorField` in px), ``angles`` (n,)
    degrees in the image frame, ``centres`` (n, 2) px, ``common_centre`` (2,) px,
    ``masked_fraction`` (n,).
    """
    import piv

    frames = np.asarray(frames, dtype=float)
    if frames.ndim != 4 or frames.shape[1] != 2:
        raise ValueError(f"frames must be double frames of shape (n, 2, H, W), got {frames.shape}")
    first = frames[:, 0]
    bar = _progress(desc="geometry (angles, centre)", total=2, enabled=progress)
    angles = piv.rotation_angles(first)
    bar.update()
    common, centres = piv.rotation_centre(first, angles, times=times)
    bar.update()
    bar.close()
    given = fields is not None
    fields = list(fields) if given else []
    masked, footprint = [], []
    for k, (a, b) in enumerate(_progress(frames, desc="PIV" if not given else "masks",
                                         enabled=progress)):
        mask = piv.filament_mask(a, dilation_radius=settings.dilation_radius)
        if not given:
            fields.append(piv.correlate(a, b, window=settings.window, step=settings.step,
                                        mask=mask))
        masked.append(float(mask.mean()))
        footprint.append(_corotating_pixels(mask, angles[k], centres[k]))
    # The filament's footprint in the co-rotating frame: every masked pixel of every frame, on a
    # 1 px lattice (duplicates removed).
    footprint = np.unique(np.rint(np.concatenate(footprint)), axis=0)
    return {"fields": fields, "angles": np.asarray(angles), "centres": np.asarray(centres),
            "common_centre": np.asarray(common), "masked_fraction": np.asarray(masked),
            "footprint": footprint}


def _corotating_pixels(mask, angle_deg, centre):
    """Image positions of the True pixels of ``mask`` in the co-rotating frame (px)."""
    rows, cols = np.nonzero(mask)
    t = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return np.column_stack([cols - centre[0], rows - centre[1]]) @ rot  # R(-angle) (p - c)


def write_piv(path, result, params):
    """Write :func:`piv_stage`'s result: ``/piv`` (fields) and ``/geometry`` (angles, centres)."""
    import piv

    from .io import write_hdf5

    piv.save(path, result["fields"], group="piv", params=params)
    names = ("angles", "centres", "common_centre", "masked_fraction", "footprint")
    geometry = {k: result[k] for k in names if k in result}
    geometry["units"] = {"angles": "deg", "centres": "px", "common_centre": "px",
                         "masked_fraction": "1", "footprint": "px"}
    geometry["attrs"] = {"angles": "image frame, from +x towards +y (clockwise as displayed), "
                                   "filament mid-part, modulo 180",
                         "footprint": "masked pixels of all frames, co-rotating image frame",
                         "window": json.dumps(np.atleast_1d(result.get("window", 0)).tolist())}
    if result.get("times") is not None:
        geometry["times"] = np.asarray(result["times"])
        geometry["units"]["times"] = "s"
    return write_hdf5(path, {"geometry": geometry}, mode="update")


def read_piv(path):
    """Read what :func:`write_piv` wrote: ``(fields, geometry dict, params)``."""
    import piv

    from .io import read_hdf5

    groups, params = read_hdf5(path, required={"piv": [], "geometry": ["angles", "centres"]})
    fields = piv.load(path, group="piv")
    if not isinstance(fields, list):
        fields = [fields]
    return fields, groups["geometry"], params


# ------------------------------------------------------------------------------ average stage
def default_radii(length, max_radius=np.inf, n=9):
    """Circle radii (m) for the line integrals: from 1.1 half-lengths (outside the filament) to
    1.9 half-lengths or ``max_radius``, whichever is smaller."""
    top = min(1.9 * length / 2, max_radius)
    if top <= 1.1 * length / 2:
        raise ValueError(f"the averaged field reaches only {max_radius * 1e6:.3g} µm from the "
                         f"centre: no circle around the whole filament (L/2 = "
                         f"{length / 2 * 1e6:.3g} µm) fits in it")
    return np.linspace(1.1 * length / 2, top, n)


def average_stage(fields, angles, centres, *, pixel_size, dt, view="below", frequency=None,
                  settings: PivSettings = PivSettings(), extent=None, radii=None,
                  length=None, footprint=None):
    """Co-rotating average of PIV fields, in metres, and its line integrals.

    **Arguments:**
    - `fields`, `angles`, `centres`: from :func:`piv_stage`.
    - `pixel_size` (m), `dt` (s), `view`: the imaging, for :func:`piv.to_physical`.
    - `frequency`: the field frequency (Hz), when known. A PIV vector is the mean velocity over
      the inter-frame time, during which the filament turns by 360 f dt degrees; its orientation
      at mid-exposure, the frame-a angle plus half that turn, is the one the vectors are rotated
      by (without it the averaged field is turned by 180 f dt degrees against the filament).
    - `settings`: averaging grid and radius (px).
    - `extent`: half-width of the averaging grid (px); default that of the data.
    - `radii`: circle radii (m) for :func:`piv.line_integrals`; None: :func:`default_radii`
      within the field when `length` (m) is given, else none.
    - `length`: filament length L (m), for the default radii.
    - `footprint`: (M, 2) co-rotating pixel positions of the filament (from :func:`piv_stage`);
      gives each node's distance to the filament.

    **Returns:** dict with ``average_px``, ``average`` (m, m/s, co-rotating frame with the centre of
    rotation at the origin and the mid-part along +x), with radii ``radii``, ``circulation``,
    ``flux`` (m^2/s), and with a footprint ``distance`` (m, per node, to the nearest filament
    pixel).
    """
    import piv

    angles = np.asarray(angles, float)
    if frequency is not None and np.isfinite(frequency):
        # A counter-clockwise turn (seen from +z) is a growing image angle in the mirrored view
        # from below, a shrinking one from above.
        sense = 1.0 if view == "below" else -1.0
        angles = angles + sense * 0.5 * 360.0 * float(frequency) * float(dt)
    avg_px = piv.corotating_average(fields, angles, centres, grid=settings.grid,
                                    radius=settings.radius, extent=extent)
    avg = piv.to_physical(avg_px, pixel_size=pixel_size, dt=dt, view=view)
    out = {"average_px": avg_px, "average": avg}
    if radii is None and length is not None:
        # Circles must stay 1.5 grid spacings inside the averaged field to be sampled everywhere.
        reach = min(np.nanmax(np.abs(avg.x)), np.nanmax(np.abs(avg.y)))
        radii = default_radii(length, reach - 1.5 * settings.grid * pixel_size)
    if radii is not None:
        r = np.asarray(radii, float)
        # line_integrals' default sampling radius (1.25 grid spacings) always reaches a node.
        circ, flux = piv.line_integrals(avg, r)
        out.update(radii=r, circulation=circ, flux=flux)
    if footprint is not None and len(footprint):
        from scipy.spatial import cKDTree

        nodes = np.column_stack([np.ravel(avg_px.x), np.ravel(avg_px.y)])
        d, _ = cKDTree(np.asarray(footprint, float)).query(nodes)
        out["distance"] = d.reshape(avg_px.shape) * pixel_size
    return out


def write_average(path, result, params):
    """``/average`` (m), ``/average_px`` and ``/integrals`` in one atomic write."""
    import piv

    from .io import write_hdf5

    piv.save(path, {"average": result["average"], "average_px": result["average_px"]},
             params=params)
    if "radii" in result:
        integrals = {k: result[k] for k in ("radii", "circulation", "flux")}
        integrals["units"] = {"radii": "m", "circulation": "m^2/s", "flux": "m^2/s"}
        integrals["attrs"] = {"sense": "circulation counter-clockwise seen from +z; flux outward"}
        write_hdf5(path, {"integrals": integrals}, mode="update")
    if "distance" in result:
        near = {"distance": result["distance"], "units": {"distance": "m"},
                "attrs": {"meaning": "distance of each /average node to the filament's "
                                     "co-rotating footprint (masked pixels of all frames)"}}
        write_hdf5(path, {"filament": near}, mode="update")
    return path


def read_average(path):
    """``(average, info, params)`` of an average file: the field in metres, ``info`` with the
    ``integrals`` group (or None) and the nodes' ``distance`` to the filament (m, or None)."""
    import piv

    from .io import read_hdf5

    groups, params = read_hdf5(path, required={"average": ["x", "y", "u", "v"]})
    avg = piv.load(path, group="average")
    if avg.unit != "m":
        raise ValueError(f"{path}: /average is in {avg.unit!r}; expected metres")
    info = {"integrals": groups.get("integrals"),
            "distance": groups["filament"]["distance"] if "filament" in groups else None}
    return avg, info, params


def exclude_near_filament(avg, distance, cutoff):
    """The field with the nodes closer than ``cutoff`` (m) to the filament set to NaN.

    Next to the filament the flow varies on scales smaller than an interrogation window, which
    PIV averages over; vectors there are biased low and a point-wise model cannot match them.

    **Returns:** ``(field, n_excluded)``.
    """
    near = np.asarray(distance) < cutoff
    u = np.where(near, np.nan, np.asarray(avg.u, float))
    v = np.where(near, np.nan, np.asarray(avg.v, float))
    flags = None if avg.flags is None else np.where(near, 2, np.asarray(avg.flags))
    return avg.replace(u=u, v=v, flags=flags), int(near.sum())


def near_cutoff(window, pixel_size):
    """Default distance (m) from the filament within which vectors are left out of the joint
    fit: 1.5 (last-pass) interrogation windows.

    A PIV vector is the mean displacement over its window, while the model is evaluated at the
    window's centre; next to the filament the flow changes within a window (steeply so close to
    the wall, where the wall screens the flow within about h of the filament), so those vectors
    are biased. On the demo's synthetic data, with A and M fixed at the truth, the fitted height
    at 1 Hz (h = 2.95 um) was biased by +3.3, +1.9 and +0.5 standard errors for cut-offs of
    1, 1.3 and 1.7 windows; at 3 and 5 Hz by less than 1.7 for any cut-off of at least one window.
    """
    return 1.5 * float(np.atleast_1d(window)[-1]) * float(pixel_size)


# ---------------------------------------------------------------------------------- fit stage
def _inverse(name):
    try:
        import inverse
    except ImportError as err:  # pragma: no cover - the package ships with jaxfil
        raise StageMissing(f"the inverse package cannot be imported: {err}") from None
    if not hasattr(inverse, name):
        raise StageMissing(f"inverse.{name} is not available in this installation yet")
    return getattr(inverse, name)


def estimate(res, name):
    """``(values, stderr)`` of one parameter of a :class:`inverse.FitResult` as 1-D arrays."""
    value = np.atleast_1d(np.asarray(res.params[name], float))
    se = res.stderr.get(name) if isinstance(res.stderr, dict) else None
    se = np.full_like(value, np.nan) if se is None else np.atleast_1d(np.asarray(se, float))
    return value, se


def height_lines(avg, length):
    """The averaged field's v_y along the grid columns nearest to x = +-L/4 (the paper's lines).

    **Returns:** list of dicts ``label, x, y, v, stderr`` (m, m/s) for :func:`plot.plot_height_fit`.
    """
    x = np.asarray(avg.x, float)
    xs = x[0]
    lines = []
    for sign in (-1.0, 1.0):
        j = int(np.argmin(np.abs(xs - sign * length / 4)))
        se = None if avg.stderr is None else np.asarray(avg.stderr)[1][:, j]
        lines.append({"label": f"x = {xs[j] * 1e6:+.1f} µm", "x": float(xs[j]),
                      "y": np.asarray(avg.y, float)[:, j], "v": np.asarray(avg.v, float)[:, j],
                      "stderr": se})
    return lines


def fit_stage(averages: Sequence, frequencies: Sequence[float], *, params, n_segments=80,
              free=None, initial=None, joint=True, depth_of_correlation=None, distances=None,
              near_cutoff=None, window=None, averaging_radius=None, window_order=2,
              progress=True):
    """Height fit per frequency and the joint (h, A, M) fit, with the fitted model's shapes.

    **Arguments:**
    - `averages`: co-rotating averaged fields (:class:`piv.VectorField` in m), one per frequency.
    - `frequencies`: field frequency (Hz) of each field.
    - `params`: length, radius, field, viscosity (SI); bending_modulus and magnetization are the
      joint fit's starting values unless `initial` gives them.
    - `n_segments`: discretisation of the model filament.
    - `free`: parameters of the joint fit (default :func:`inverse.fit`'s: heights, A, M and the
      frame-convention nuisance offsets).
    - `initial`: optional starting values ``{"bending_modulus": .., "magnetization": ..}``.
    - `joint`: run the joint fit (else only the height fits).
    - `depth_of_correlation`: Gaussian depth weight (m) of the model in the joint fit, or None.
    - `distances`: per field, each node's distance to the filament (m) (from
      :func:`average_stage`), or None.
    - `near_cutoff`: nodes closer than this to the filament (m) are left out of the joint fit
      (:func:`exclude_near_filament`); None keeps all. The height fit, the paper's method, always
      uses the whole lines x = +-L/4.
    - `window`: side (m) of the last PIV pass's interrogation window, and `averaging_radius`
      (m) the co-rotating average's radius: the joint fit's model is averaged over them
      (``inverse.fit``'s ``window``, ``averaging_radius``) by a `window_order` x `window_order`
      Gauss-Legendre rule; None for both: the model at the nodes.
    - `progress`: show progress bars.

    **Returns:** dict with ``frequencies``, ``height`` (one :class:`inverse.FitResult` per
    frequency), ``lines`` (the data along x = +-L/4), ``joint`` (:class:`inverse.FitResult` or
    None), ``start`` (the joint fit's starting values), ``excluded`` (nodes left out per field)
    and ``model`` (fitted model shapes, fields and line integrals per frequency). Raises
    :class:`StageMissing` when the inverse package lacks the functions.
    """
    freqs = [float(f) for f in frequencies]
    if len(averages) != len(freqs):
        raise ValueError(f"one frequency per averaged field: {len(averages)} fields, "
                         f"{len(freqs)} frequencies")
    if not freqs:
        raise ValueError("no averaged fields to fit")
    fit_height = _inverse("fit_height")
    length, radius = params["length"], params["radius"]
    data, excluded = list(averages), [0] * len(freqs)
    if near_cutoff is not None:
        if distances is None or any(d is None for d in distances):
            raise ValueError("leaving out the nodes near the filament needs their distances "
                             "(an average written with the filament footprint)")
        pairs = [exclude_near_filament(a, d, near_cutoff) for a, d in zip(averages, distances)]
        data, excluded = [p[0] for p in pairs], [p[1] for p in pairs]
    windowed = window is not None or averaging_radius is not None
    out = {"frequencies": np.asarray(freqs), "height": [], "lines": [], "joint": None,
           "excluded": excluded, "near_cutoff": near_cutoff,
           "window": dict(window=window, averaging_radius=averaging_radius,
                          window_order=int(window_order)) if windowed else None}
    bar = _progress(desc="height fit", total=len(freqs), enabled=progress)
    # The paper's method uses the whole lines x = +-L/4, right up to the filament.
    for avg, f in zip(averages, freqs):
        out["height"].append(fit_height(avg, length=length, radius=radius,
                                        omega=2.0 * np.pi * f))
        out["lines"].append(height_lines(avg, length))
        bar.update()
    bar.close()
    start = dict(params)
    start.update(initial or {})
    heights0 = _initial_heights(out["height"], freqs, start)
    out["start"] = {"bending_modulus": float(start["bending_modulus"]),
                    "magnetization": float(start["magnetization"]),
                    "height": [float(h) for h in heights0]}
    if joint:
        fit = _inverse("fit")
        fil = _filament(start, n_segments)
        kwargs = {} if free is None else {"free": tuple(free)}
        if windowed:
            kwargs.update(window=window, averaging_radius=averaging_radius,
                          window_order=int(window_order))
        bar = _progress(desc="joint fit (h, A, M)", total=1, enabled=progress)
        out["joint"] = fit(data, fil, field=params["field"], frequencies=freqs,
                           viscosity=params["viscosity"], initial={"height": heights0},
                           depth_of_correlation=depth_of_correlation, **kwargs)
        bar.update()
        bar.close()
    out["model"] = _fitted_models(averages, freqs, params, out, n_segments)
    return out


def _initial_heights(height_fits, freqs, start):
    """Starting heights of the joint fit: the height fits' estimates, where they are finite and
    leave the frequency well below step-out; else the lowest height that does.

    Below that height there may be no rigidly co-rotating state at the starting A and M, and a
    fit cannot start where its model cannot be evaluated.
    """
    from . import drag_coefficients

    length, radius = start["length"], start["radius"]

    def step_out(h):  # rigid-rod estimate 12 mu0 M H / (2 pi zeta_perp L^2)
        _, zperp = drag_coefficients(length, radius, h, start["viscosity"])
        return 12.0 * start["magnetization"] * start["field"] / (2 * np.pi * float(zperp)
                                                                  * length**2)

    scan = np.geomspace(1.2 * radius, 20 * length, 200)
    heights = []
    for res, f in zip(height_fits, freqs):
        h = float(estimate(res, "height")[0][0])
        if not (np.isfinite(h) and h > radius and abs(f) < 0.7 * step_out(h)):
            ok = [x for x in scan if abs(f) < 0.7 * step_out(x)]
            h = ok[0] if ok else scan[-1]
        heights.append(h)
    return np.asarray(heights)


def _fitted_models(averages, freqs, params, result, n_segments):
    """Fitted model shapes, fields at the averages' points and their line integrals, per frequency.

    The full model in the plane z = h at the joint fit's (h, A, M) (without its nuisance offsets,
    depth weighting and window average, for display); with height fits only, at the fitted height
    and the starting A and M.
    """
    import piv
    from piv import VectorField

    joint = result["joint"]
    models = []
    for k, (avg, f) in enumerate(zip(averages, freqs)):
        if joint is not None:
            h = float(estimate(joint, "height")[0][k])
            p = dict(params, bending_modulus=float(estimate(joint, "bending_modulus")[0][0]),
                     magnetization=float(estimate(joint, "magnetization")[0][0]))
        else:
            h = float(estimate(result["height"][k], "height")[0][0])
            p = dict(params, **result["start"])
        if not (np.isfinite(h) and h > params["radius"]):
            models.append(None)
            continue
        st = _steady(_filament(p, n_segments), p["field"], f, h, p["viscosity"], throw=False)
        if not bool(st.converged):
            models.append(None)
            continue
        x, y = np.asarray(avg.x, float), np.asarray(avg.y, float)
        vel = flow(st, np.column_stack([x.ravel(), y.ravel(), np.full(x.size, h)]))
        model_field = VectorField(x=x, y=y, u=vel[:, 0].reshape(x.shape),
                                  v=vel[:, 1].reshape(x.shape), unit="m")
        # Like for like: the model field on the averaged field's grid through the same
        # line_integrals (its sampling smooths over about a grid spacing).
        spacing = float(np.abs(x[0, 1] - x[0, 0]))
        reach = min(np.nanmax(np.abs(x)), np.nanmax(np.abs(y))) - 1.5 * spacing
        radii = np.linspace(1.05 * params["length"] / 2, max(reach, 1.1 * params["length"] / 2),
                            40)
        circ, flux = piv.line_integrals(model_field, radii)
        models.append({"field": model_field, "nodes": np.asarray(st.nodes), "height": h,
                       "radii": radii, "circulation": circ, "flux": flux})
    return models


def write_fit(path, result, params):
    """``/fit``: ``height/<f>Hz`` (each height fit and its data lines), ``joint`` (the joint
    fit, :meth:`inverse.FitResult.to_groups` layout) and ``model/<f>Hz`` (fitted model fields,
    shapes and line integrals)."""
    from .io import write_hdf5

    fit = {"frequencies": result["frequencies"], "excluded": np.asarray(result["excluded"]),
           "units": {"frequencies": "Hz", "excluded": "1"},
           "attrs": {"start": result["start"], "joint": result["joint"] is not None,
                     "near_cutoff": np.nan if result["near_cutoff"] is None
                     else float(result["near_cutoff"])}}
    win = result.get("window")
    if win is not None:
        fit["attrs"].update(
            window=np.nan if win["window"] is None else float(win["window"]),
            averaging_radius=np.nan if win["averaging_radius"] is None
            else float(win["averaging_radius"]),
            window_order=int(win["window_order"]))
    height = {}
    for f, res, lines in zip(result["frequencies"], result["height"], result["lines"]):
        g = res.to_groups()["fit"]
        for j, line in enumerate(lines):
            g[f"line{j}"] = {"x": line["x"], "y": line["y"], "v": line["v"],
                             "stderr": line["stderr"],
                             "units": {"x": "m", "y": "m", "v": "m/s", "stderr": "m/s"},
                             "attrs": {"label": line["label"]}}
        height[_case_name(f)] = g
    fit["height"] = height
    if result["joint"] is not None:
        fit["joint"] = result["joint"].to_groups()["fit"]
    models = {}
    for k, (f, m) in enumerate(zip(result["frequencies"], result["model"])):
        if m is None:
            continue
        g = {"nodes": m["nodes"], "radii": m["radii"], "circulation": m["circulation"],
             "flux": m["flux"],
             "units": {"nodes": "m", "radii": "m", "circulation": "m^2/s", "flux": "m^2/s",
                       "x": "m", "y": "m", "u": "m/s", "v": "m/s"},
             "attrs": {"height": m["height"], "frequency": float(f)}}
        if m.get("field") is not None:
            g.update(x=m["field"].x, y=m["field"].y, u=m["field"].u, v=m["field"].v)
        models[_case_name(f)] = g
    fit["model"] = models
    return write_hdf5(path, {"fit": fit}, params=params)


# ------------------------------------------------------------------------------- report stage
def _read_optional(path, required=None):
    from .io import read_hdf5

    if not os.path.exists(path):
        return None, {}
    return read_hdf5(path, required=required)


def _fmt(value, se=None, scale=1.0, unit=""):
    if value is None or not np.isfinite(value):
        return "—"
    text = f"{value / scale:.4g}"
    if se is not None and np.isfinite(se):
        text += f" ± {se / scale:.2g}"
    return text + (f" {unit}" if unit else "")


def _fit_estimate(group, name):
    """(values, stderr) of ``name`` from a stored fit group (the to_groups layout)."""
    if group is None or name not in group.get("params", {}):
        return None, None
    value = np.atleast_1d(np.asarray(group["params"][name], float))
    se = np.atleast_1d(np.asarray(group["stderr"][name], float))
    return value, se


def report_stage(folder, out_dir=None, *, extra_lines=()):
    """Figures and ``summary.md`` from the result files in ``folder``.

    Reads ``average_*.h5`` (measured fields and line integrals), ``fit.h5`` (fits and fitted
    models), and when present ``truth.h5`` (demo truth) and ``simulation.h5`` (model shapes,
    flow maps, rod fields, tracer paths).

    **Arguments:**
    - `folder`: where the result files are.
    - `out_dir`: where figures and summary go (default `folder`).
    - `extra_lines`: Markdown lines appended to the summary (e.g. stage timings).

    **Returns:** path of ``summary.md``.
    """
    from piv import VectorField

    from . import plot

    out_dir = folder if out_dir is None else out_dir
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no such folder: {folder}")
    avg_files = sorted(glob.glob(os.path.join(folder, "average_*.h5")))
    fit_groups, fit_params = _read_optional(os.path.join(folder, "fit.h5"), {"fit": []})
    truth_groups, truth_params = _read_optional(os.path.join(folder, "truth.h5"), {"truth": []})
    sim_groups, sim_params = _read_optional(os.path.join(folder, "simulation.h5"),
                                            {"simulation": []})
    if not avg_files and fit_groups is None and sim_groups is None:
        raise FileNotFoundError(f"{folder} holds no average_*.h5, fit.h5 or simulation.h5")
    params = dict(sim_params or {})
    params.update(truth_params or {})
    params.update(fit_params or {})
    length = float(params.get("length", FILAMENT_0["length"]))
    figures = []
    averages = []
    for path in avg_files:
        avg, info, p = read_average(path)
        averages.append((float(p.get("frequency", np.nan)), avg, info["integrals"], p))
        for key in ("pixel_size", "frame_rate"):
            if isinstance(p.get(key), (int, float)):
                params.setdefault(key, p[key])
    averages.sort(key=lambda t: t[0])

    def speed_scale(f):
        return 2 * np.pi * abs(f) * length / 2 if np.isfinite(f) else None

    def save(fig, name):
        figures.append(plot.save_figure(fig, os.path.join(out_dir, name)))

    fit = None if fit_groups is None else fit_groups["fit"]
    models = {} if fit is None else {k: v for k, v in fit.get("model", {}).items()
                                     if isinstance(v, dict) and "nodes" in v}
    if averages:
        save(plot.plot_fields([a for _, a, _, _ in averages],
                              [f"measured average, {f:g} Hz" for f, *_ in averages],
                              speed_scales=[speed_scale(f) for f, *_ in averages],
                              nodes=[models.get(_case_name(f), {}).get("nodes")
                                     for f, *_ in averages]),
             "fields_measured.png")
    for f, avg, _, _ in averages:
        m = models.get(_case_name(f))
        if m is None or "u" not in m:
            continue
        model = VectorField(x=m["x"], y=m["y"], u=m["u"], v=m["v"], unit="m")
        save(plot.plot_model_vs_measured(avg, model, speed_scale=speed_scale(f), nodes=m["nodes"],
                                         title=f"{f:g} Hz: fitted model vs measured"),
             f"model_vs_measured_{_case_name(f)}.png")
    with_int = [(f, i) for f, _, i, _ in averages if i is not None]
    if with_int:
        mods = [models.get(_case_name(f)) for f, _ in with_int]
        save(plot.plot_line_integrals(
            with_int[0][1]["radii"], [i["circulation"] for _, i in with_int],
            [i["flux"] for _, i in with_int],
            model_radii=[None if m is None else m["radii"] for m in mods],
            model_circulation=[None if m is None else m["circulation"] for m in mods],
            model_flux=[None if m is None else m["flux"] for m in mods],
            labels=[f"{f:g} Hz" for f, _ in with_int], length=length), "line_integrals.png")
    truth = None if truth_groups is None else truth_groups["truth"]
    if fit is not None:
        freqs = np.asarray(fit["frequencies"], float)
        heights, errors = [], []
        for f in freqs:
            g = fit["height"].get(_case_name(f))
            h, se = _fit_estimate(g, "height")
            heights.append(h[0])
            errors.append(se[0])
            lines = [dict(label=str(g[k]["attrs"].get("label", k)), y=g[k]["y"], v=g[k]["v"],
                          stderr=g[k].get("stderr"), x=float(g[k]["x"]))
                     for k in sorted(g) if k.startswith("line")]
            _add_rod_model(lines, h[0], f, params)
            save(plot.plot_height_fit(lines, title=f"{f:g} Hz: straight-rod height fit, "
                                                   f"h = {h[0] * 1e6:.3g} µm"),
                 f"height_fit_{_case_name(f)}.png")
        estimates = {"height fit (rod)": (heights, errors)}
        if "joint" in fit:
            estimates["joint fit"] = _fit_estimate(fit["joint"], "height")
        save(plot.plot_height_vs_frequency(freqs, estimates,
                                           true=None if truth is None else truth["heights"]),
             "height_vs_frequency.png")
    if sim_groups is not None:
        sim = sim_groups["simulation"]
        _simulation_figures(out_dir, sim, params)
        figures += sorted(glob.glob(os.path.join(out_dir, "flow_*.png")))
        figures += [os.path.join(out_dir, n) for n in ("shapes.png", "rod_fields.png",
                                                       "tracer_paths.png")
                    if os.path.exists(os.path.join(out_dir, n))]
    summary = _summary(fit, truth, params, averages, figures, extra_lines)
    path = os.path.join(out_dir, "summary.md")
    _write_text(path, summary)
    return path


def _add_rod_model(lines, height, frequency, params):
    """The fitted straight-rod model v_y along each height-fit line, for the figure."""
    if not np.isfinite(height):
        return
    import jax.numpy as jnp

    rod = _jitted("rod_velocity")
    # Arrays, not floats: one compilation for every line, height and frequency.
    args = [jnp.asarray(float(v)) for v in (height, 2 * np.pi * frequency, params["radius"],
                                            params["length"])]
    for line in lines:
        y = np.linspace(np.nanmin(line["y"]), np.nanmax(line["y"]), 200)
        pts = np.column_stack([np.full_like(y, line["x"]), y, np.full_like(y, height)])
        line["y_model"], line["v_model"] = y, np.asarray(rod(pts, *args))[:, 1]


def _file_mode() -> int:
    from .plot import _file_mode as mode

    return mode()


def _write_text(path, text):
    import tempfile

    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", dir=folder)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(tmp, _file_mode())
    os.replace(tmp, path)


def _json_list(value):
    """A list attribute as written by :func:`jaxfil.io.write_hdf5` (JSON text or an array)."""
    if value is None:
        return []
    if isinstance(value, (bytes, str)):
        text = value.decode() if isinstance(value, bytes) else value
        try:
            return list(json.loads(text))
        except json.JSONDecodeError:
            return [text]
    return [str(v) for v in np.atleast_1d(value)]


def _relative(value, truth):
    if truth is None or not np.isfinite(value) or truth == 0:
        return "—"
    return f"{100 * (value - truth) / truth:+.1f} %"


def _zscore(value, se, truth):
    if truth is None or not (np.isfinite(value) and np.isfinite(se) and se > 0):
        return "—"
    return f"{(value - truth) / se:+.2f}"


def _summary(fit, truth, params, averages, figures, extra_lines):
    lines = ["# jaxfil report", ""]
    if truth is not None:
        lines += ["Synthetic µPIV of the paper's filament 0 (Table 1) with known truth "
                  "(`jaxfil demo`).", ""]
    shown = [k for k in ("length", "radius", "field", "bending_modulus", "magnetization",
                         "viscosity", "pixel_size", "frame_rate")
             if isinstance(params.get(k), (int, float))]
    if shown:
        lines += ["## Parameters", "", "| parameter | value (SI) |", "|---|---|"]
        lines += [f"| {k} | {params[k]:.4g} |" for k in shown]
        lines.append("")
        if all(isinstance(params.get(k), (int, float))
               for k in ("magnetization", "field", "length", "bending_modulus")):
            cm = params["magnetization"] * params["field"] * params["length"]**2 / params[
                "bending_modulus"]
            lines += [f"Magnetoelastic number Cm = µ0 M H L² / A = {cm:.3g}: for Cm ≫ 1 the "
                      "shape is set by the magnetic tension except in layers of width about "
                      f"L / √Cm = {params['length'] / np.sqrt(cm) * 1e6:.2g} µm at the tips, so "
                      "the flow says little about A.", ""]
    if fit is None:
        lines += ["## Fits", "", "No fit.h5 in this folder: the fit stage did not run.", ""]
    else:
        freqs = np.asarray(fit["frequencies"], float)
        th = None if truth is None else np.asarray(truth["heights"], float)
        joint = fit.get("joint")
        lines += ["## Fitted vs true parameters", "",
                  "Estimates ± one standard error; z = (estimate − truth) / SE; error = "
                  "(estimate − truth) / truth.", "",
                  "| parameter | true | height fit (rod) | joint fit | z (rod) | z (joint) | "
                  "error (joint) |",
                  "|---|---|---|---|---|---|---|"]
        jh, js = _fit_estimate(joint, "height")
        unbounded = []
        for k, f in enumerate(freqs):
            g = fit["height"][_case_name(f)]
            h, se = _fit_estimate(g, "height")
            t = None if th is None else float(th[k])
            jv = np.nan if jh is None else float(jh[k])
            jsk = np.nan if js is None else float(js[k])
            rod = _fmt(h[0], se[0], 1e-6)
            if bool(g["attrs"].get("unbounded", False)):
                lower = float(g["attrs"].get("lower_bound", np.nan))
                rod = f"unbounded (h > {lower * 1e6:.3g})"
                unbounded.append(f"{f:g} Hz")
            lines.append(f"| h at {f:g} Hz (µm) | {_fmt(t, None, 1e-6)} | {rod} | "
                         f"{_fmt(jv, jsk, 1e-6)} | {_zscore(h[0], se[0], t)} | "
                         f"{_zscore(jv, jsk, t)} | {_relative(jv, t)} |")
        for name, unit in (("bending_modulus", "J m"), ("magnetization", "A m")):
            t = None if truth is None else float(truth[name])
            v, se = _fit_estimate(joint, name)
            fitted = joint is not None and name in _json_list(joint["attrs"].get("free"))
            text = _fmt(v[0], se[0]) if (v is not None and fitted) else "not fitted"
            z = _zscore(v[0], se[0], t) if (v is not None and fitted) else "—"
            rel = _relative(v[0], t) if (v is not None and fitted) else "—"
            lines.append(f"| {name} ({unit}) | {_fmt(t)} | — | {text} | — | {z} | {rel} |")
        lines.append("")
        if joint is not None:
            a = joint["attrs"]
            lines += [f"Joint fit: converged = {bool(a.get('converged'))} "
                      f"({a.get('message')}); chi2 = {float(a.get('chi2', np.nan)):.4g} on "
                      f"{a.get('dof')} degrees of freedom; free: "
                      f"{', '.join(_json_list(a.get('free')))}; started from "
                      f"{fit['attrs'].get('start')}.", ""]
        else:
            lines += ["Joint fit: not run.", ""]
        cutoff = float(fit["attrs"].get("near_cutoff", np.nan))
        if joint is not None and np.isfinite(cutoff):
            counts = ", ".join(str(int(n)) for n in fit["excluded"])
            lines += [f"Left out of the joint fit: the nodes closer than {cutoff * 1e6:.3g} µm to "
                      f"the filament ({counts} per field), where the flow varies within an "
                      "interrogation window.", ""]
        window = float(fit["attrs"].get("window", np.nan))
        if joint is not None and np.isfinite(window):
            disk = float(fit["attrs"].get("averaging_radius", np.nan))
            order = int(fit["attrs"].get("window_order", 0))
            disk_text = (f" convolved with the co-rotating average's {disk * 1e6:.3g} µm radius "
                         "disk" if np.isfinite(disk) and disk > 0 else "")
            lines += [f"The joint fit's model is what PIV measures: the steady-state flow "
                      f"averaged over the {window * 1e6:.3g} µm interrogation window"
                      f"{disk_text} (a {order} x {order} Gauss-Legendre rule over the square of "
                      "the same second moment), not the flow at the nodes.", ""]
        lines += ["The height fit is the paper's method: the straight-rod model of v_y along "
                  "x = ±L/4, right up to the filament, at the nodes. It ignores the filament's "
                  "bending, so a bent filament biases it, and it relies on the vectors next to "
                  "the filament, which PIV smooths over an interrogation window; the joint fit "
                  "uses the full steady-state model and leaves those vectors out.", ""]
        if unbounded:
            lines += [f"At {', '.join(unbounded)} the height fit finds the field along the lines "
                      "indistinguishable from that of a rod in an unbounded fluid and gives only "
                      "a lower bound.", ""]
        if joint is not None:
            undetermined = _json_list(joint.get("fisher", {}).get("attrs", {}).get(
                "undetermined"))
            if undetermined:
                lines += ["Not determined by these data (Fisher information): "
                          + "; ".join(undetermined) + ". The estimate along such a direction "
                          "wanders to wherever the optimiser stops, and its standard error is "
                          "correspondingly huge.", ""]
    if averages:
        lines += ["## Averaged fields", "", "| frequency | vectors | max speed (µm/s) |",
                  "|---|---|---|"]
        for f, avg, _, _ in averages:
            n = int(np.isfinite(np.asarray(avg.u, float)).sum())
            vmax = float(np.nanmax(np.hypot(avg.u, avg.v))) * 1e6
            lines.append(f"| {f:g} Hz | {n} | {vmax:.3g} |")
        lines.append("")
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures]
        lines.append("")
    lines += list(extra_lines)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------- the demo
def demo_settings(quick: bool):
    """``(Imaging, PivSettings, n_segments, fit options)`` of the demo.

    ``quick`` (the test suite's size): 8 double frames of 224 x 224 px per frequency, N = 32, and
    a joint fit of (h, A, M). Full: 30 double frames of 288 x 288 px, N = 40, the same fit.
    Both use two-pass PIV (48 then 24 px windows). The fit's nuisance offsets are off: the angle
    at mid-exposure is corrected for instead (:func:`average_stage`), and with free angle offsets
    the full fit ended in a wrong minimum (h doubled at 5 Hz, M halved). The depth-of-correlation
    weighting is off too: with these optics (sd 0.53 um) it moved the fitted heights by less
    than 0.4 standard errors, at several times the cost. N = 80 with all nuisance offsets made
    the full fit alone take over ten minutes on 2 cores. The joint fit's model is averaged over
    the last PIV window and the averaging disk by ``window_order`` = 2 Gauss-Legendre nodes per
    side (within 0.01 SE rms of a 10 x 10 rule, 4 model evaluations per node): sampled at
    the nodes instead, the full demo's fit put h at 1 Hz 13% (3.4 SE) too high.
    """
    if quick:
        return (Imaging(shape=(224, 224), n_frames=8),
                PivSettings(window=(48, 24), step=(24, 12)), 32,
                {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
                 "window_order": 2})
    return (Imaging(shape=(288, 288), n_frames=30),
            PivSettings(window=(48, 24), step=(24, 12)), 40,
            {"free": ("height", "bending_modulus", "magnetization"), "depth": False,
             "window_order": 2})


def synthesize(state, frequency, imaging: Imaging, seed: int, length: float):
    """A synthetic µPIV sequence of the steady state rotating at ``frequency``."""
    import piv

    height = float(state.height)
    dt = imaging.dt(frequency, length)
    # The seeded slab around the focal plane z = h stays a tracer radius off the wall.
    depth = min(imaging.depth, 2.0 * (height - imaging.tracer_diameter))
    pixel = imaging.pixel_size
    return piv.rotating_sequence(
        lambda q: flow(state, q), np.asarray(state.nodes)[:, :2], frequency, imaging.frame_rate,
        imaging.n_frames, shape=imaging.shape, drift=imaging.drift, pixel_size=pixel, dt=dt,
        view=imaging.view, density=imaging.density, particle_diameter=imaging.particle_diameter,
        depth=depth, focal_plane=height, depth_of_field=imaging.depth_of_field,
        noise=imaging.noise, bead_radius=float(state.radius) / pixel, seed=seed,
        initial_angle=float(np.random.default_rng(seed).uniform(0, 180)))


def _write_tiff(path, frames):
    import tempfile

    import tifffile

    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tif", dir=folder)
    os.close(fd)
    pages = np.rint(np.clip(frames, 0, 1) * 4095).astype(np.uint16).reshape(
        (-1,) + frames.shape[-2:])
    tifffile.imwrite(tmp, pages)
    os.chmod(tmp, _file_mode())
    os.replace(tmp, path)
    return path


def run_demo(out_dir="jaxfil-demo", *, quick=False, seed=0, progress=True,
             log: Callable[[str], None] = print, frequencies=DEMO_FREQUENCIES,
             heights=DEMO_HEIGHTS):
    """The whole pipeline on synthetic µPIV data of filament 0, with a report.

    Steady shapes and flows at 1, 3, 5 Hz -> synthetic double-frame sequences (TIFF) -> mask,
    angles, centre of rotation, PIV -> co-rotating average, line integrals -> height fit ->
    joint (h, A, M) fit -> figures and ``summary.md`` (true vs fitted ± SE).

    **Arguments:**
    - `out_dir`: report folder (created).
    - `quick`: small images, few frames, N = 40 segments (the test suite's size).
    - `seed`: seed of everything random; the same seed gives the same files.
    - `progress`: tqdm progress bars.
    - `log`: where one-line stage messages go.
    - `frequencies`, `heights`: the cases (Hz, m).

    **Returns:** dict with ``out_dir``, ``summary`` (path), ``timings`` (s per stage) and
    ``missing`` (stages that could not run, with the reason).
    """
    from .io import write_hdf5

    os.makedirs(out_dir, exist_ok=True)
    imaging, settings, n_segments, fit_options = demo_settings(quick)
    params = dict(FILAMENT_0)
    freqs = [float(f) for f in frequencies]
    hs = [float(h) for h in heights]
    timings, missing = {}, {}
    streams = np.random.SeedSequence(seed).generate_state(len(freqs))

    def stage(name):
        timings[name] = time.perf_counter()

    def done(name, message):
        timings[name] = time.perf_counter() - timings[name]
        log(f"[{name}] {message} ({timings[name]:.1f} s)")

    stage("forward")
    sim_path, states = simulate_stage(out_dir, params=params, frequencies=freqs, heights=hs,
                                      n_segments=n_segments, grid_points=25 if quick else 41,
                                      figures=False, progress=progress,
                                      rod_heights=(3e-6, 10e-6, 30e-6),
                                      tracers=not quick)
    done("forward", f"steady states at {', '.join(f'{f:g}' for f in freqs)} Hz -> {sim_path}")

    truth = {"heights": np.asarray(hs), "frequencies": np.asarray(freqs),
             "bending_modulus": params["bending_modulus"],
             "magnetization": params["magnetization"],
             "units": {"heights": "m", "frequencies": "Hz", "bending_modulus": "J m",
                       "magnetization": "A m"},
             "attrs": {"imaging": json.dumps(dataclasses.asdict(imaging)),
                       "piv": json.dumps(dataclasses.asdict(settings)), "seed": int(seed),
                       "quick": bool(quick)}}
    averages, distances = [], []
    # One co-rotating grid for every frequency: the largest that the image covers at any angle.
    window = np.atleast_1d(settings.window)[-1]
    extent = settings.grid * np.floor((min(imaging.shape) / 2 - window / 2) / settings.grid)
    for k, (f, st) in enumerate(zip(freqs, states)):
        name = _case_name(f)
        stage(f"images {name}")
        seq = synthesize(st, f, imaging, int(streams[k]), params["length"])
        tif = _write_tiff(os.path.join(out_dir, f"images_{name}.tif"), seq.frames)
        truth[name] = {"angles": seq.angles, "centres": seq.centres, "times": seq.times,
                       "units": {"angles": "deg", "centres": "px", "times": "s"},
                       "attrs": {"dt": seq.dt, "frame_rate": seq.frame_rate, "tiff": tif}}
        done(f"images {name}", f"{imaging.n_frames} double frames {imaging.shape} -> {tif}")

        stage(f"piv {name}")
        res = piv_stage(seq.frames, times=seq.times, settings=settings, progress=progress)
        res["times"], res["window"] = seq.times, settings.window
        # The PIV window and averaging radius (px) go with the files: `jaxfil fit` reads them.
        case_params = dict(params, frequency=f, pixel_size=imaging.pixel_size, dt=seq.dt,
                           view=imaging.view, frame_rate=imaging.frame_rate,
                           window=list(np.atleast_1d(settings.window).tolist()),
                           averaging_radius=float(settings.radius))
        piv_path = write_piv(os.path.join(out_dir, f"piv_{name}.h5"), res, case_params)
        err = np.abs((res["angles"] - seq.angles + 90) % 180 - 90)
        cerr = np.hypot(*(res["centres"] - seq.centres).T)
        truth[name]["attrs"].update(angle_error_max=float(err.max()),
                                    centre_error_max=float(cerr.max()))
        done(f"piv {name}", f"angle error <= {err.max():.2f} deg, centre error <= "
                            f"{cerr.max():.2f} px -> {piv_path}")

        stage(f"average {name}")
        avg = average_stage(res["fields"], res["angles"], res["centres"],
                            pixel_size=imaging.pixel_size, dt=seq.dt, view=imaging.view,
                            frequency=f, settings=settings, length=params["length"],
                            extent=extent,
                            footprint=res["footprint"])
        avg_path = write_average(os.path.join(out_dir, f"average_{name}.h5"), avg, case_params)
        averages.append(avg["average"])
        distances.append(avg["distance"])
        done(f"average {name}", f"{avg['average'].shape} co-rotating grid -> {avg_path}")
    write_hdf5(os.path.join(out_dir, "truth.h5"), {"truth": truth}, params=params)

    stage("fit")
    try:
        start = {"bending_modulus": 2.0 * params["bending_modulus"],
                 "magnetization": 0.6 * params["magnetization"]}
        # Tracer images fall off as exp(-8 dz^2 / dof^2); a correlation peak weighs the product
        # of both exposures, exp(-16 dz^2 / dof^2): a Gaussian in z of sd dof / sqrt(32).
        depth = imaging.depth_of_field / np.sqrt(32.0) if fit_options["depth"] else None
        result = fit_stage(averages, freqs, params=params, n_segments=n_segments, initial=start,
                           free=fit_options["free"], depth_of_correlation=depth,
                           distances=distances, near_cutoff=near_cutoff(settings.window,
                                                                        imaging.pixel_size),
                           window=window * imaging.pixel_size,
                           averaging_radius=settings.radius * imaging.pixel_size,
                           window_order=fit_options["window_order"], progress=progress)
        fit_path = write_fit(os.path.join(out_dir, "fit.h5"), result, params)
        done("fit", f"height fit and joint fit -> {fit_path}")
    except StageMissing as err:
        missing["fit"] = str(err)
        timings["fit"] = time.perf_counter() - timings["fit"]
        log(f"[fit] NOT RUN: {err}")

    stage("report")
    extra = ["## Stages", "", "| stage | time (s) |", "|---|---|"]
    extra += [f"| {k} | {v:.1f} |" for k, v in timings.items() if k != "report"]
    extra.append("")
    if missing:
        extra += ["## Stages that did not run", ""]
        extra += [f"- {k}: {v}" for k, v in missing.items()]
        extra.append("")
    extra += ["## Synthetic imaging (assumed optics)", "",
              f"- {imaging.pixel_size * 1e6:.3g} µm per pixel, {imaging.shape} px, "
              f"{imaging.n_frames} double frames per frequency at {imaging.frame_rate} Hz, "
              f"view from {imaging.view}",
              f"- {imaging.tracer_diameter * 1e6:.3g} µm tracers imaged "
              f"{imaging.particle_diameter:g} px across, {imaging.density} per px, "
              f"depth of field {imaging.depth_of_field * 1e6:.3g} µm, noise {imaging.noise}",
              f"- drift {imaging.drift} px per double frame; inter-frame time chosen for "
              f"{imaging.max_displacement:g} px at the filament tips",
              f"- PIV window {settings.window}, step {settings.step}; averaging grid "
              f"{settings.grid:g} px, radius {settings.radius:g} px; model N = {n_segments}",
              f"- seed {seed}{' (quick mode)' if quick else ''}", ""]
    summary = report_stage(out_dir, extra_lines=extra)
    done("report", f"figures and {summary}")
    return {"out_dir": out_dir, "summary": summary, "timings": timings, "missing": missing}
