"""The fit stage (``jaxfil fit``): the paper's straight-rod height fit per frequency and the joint
(h, A, M) fit of every frequency with the full model, plus the fitted model's fields.

Its file: ``/fit`` (:data:`SCHEMA`; the fits themselves in :meth:`inverse.FitResult.to_groups`'
layout).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

import inverse
import jaxfil
import piv
from jaxfil._cache import exported_jit
from jaxfil._checks import host_checked
from jaxfil.io import write_hdf5

from ._shared import (
    Group,
    StageMissing,
    case_name,
    flow,
    group_content,
    model_filament,
    progress_bar,
    read_average_shape,
    read_hdf5,
    required,
    steady,
)

__all__ = ["SCHEMA", "fit_stage", "write_fit", "read_fit", "read_shape", "read_phase_lag",
           "estimate",
           "height_lines", "near_cutoff", "exclude_near_filament"]

#: The layout of ``fit.h5`` (``<case>``: one subgroup per frequency).
SCHEMA = {
    "fit": Group({"frequencies": "Hz", "excluded": "1"}, required=("frequencies", "height"),
                 meaning="attrs: start (JSON), joint, near_cutoff (m), window (m), "
                         "averaging_radius (m), window_order, shape_points (measured "
                         "centre-line points in the joint fit, per field; 0: none)"),
    "fit/height/<case>": Group({}, meaning="one height fit (FitResult.to_groups layout)"),
    "fit/height/<case>/line<j>": Group({"x": "m", "y": "m", "v": "m/s", "stderr": "m/s"},
                                       meaning="the data along x = +-L/4 (attrs: label)"),
    "fit/joint": Group({}, optional=True, meaning="the joint fit (FitResult.to_groups layout)"),
    "fit/model/<case>": Group({"nodes": "m", "radii": "m", "circulation": "m^2/s",
                               "flux": "m^2/s", "x": "m", "y": "m", "u": "m/s", "v": "m/s"},
                              meaning="fitted model shape, field and line integrals "
                                      "(attrs: height, frequency)"),
}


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


def read_shape(path):
    """The measured co-rotating centre line of an average file (its ``shape`` group, written by
    the average stage) as a :class:`piv.CorotatingShape` in metres, or None without one; with
    its covariance where the file has one (:func:`._shared.read_average_shape`)."""
    return read_average_shape(path)


def read_phase_lag(path):
    """The measured phase lag of an average file (its ``phase_lag`` group, written by the
    average stage from the recorded field phase) as a :class:`piv.PhaseLag` (rad), or None
    when the file has none."""
    groups, _ = read_hdf5(path)
    g = groups.get("phase_lag")
    if not g or "value" not in g or "stderr" not in g:
        return None
    per_frame = np.asarray(g.get("per_frame", []), float)
    n = int(np.asarray(g.get("n_frames", per_frame.size)))
    return piv.PhaseLag(float(np.asarray(g["value"])), float(np.asarray(g["stderr"])),
                        per_frame, n)


# ---------------------------------------------------------------------------------- fit stage
def _inverse(name):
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
              frames=None, priors=None, shapes=None, fields=None, phase_lags=None,
              profile=None, progress=True):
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
    - `frames`: per field, its per-frame stack (``average_stage``'s ``frames``): the joint
      fit's standard errors are then correlation-aware (``covariance_method="frames"``); None,
      or a None entry: the independent-vector covariance.
    - `priors`: ``inverse.fit``'s priors, ``{name: (value, relative_sd)}``.
    - `shapes`: per field, its measured co-rotating centre line (:func:`read_shape`, m) or
      None: the joint fit's ``shapes`` (the shape as data next to the flow).
    - `fields`: per field, its amplitude mu0 H (T); None: ``params["field"]`` for all.
    - `phase_lags`: per field, its measured phase lag (:func:`piv.phase_lag`, or None): the
      joint fit's ``phase_lags``.
    - `profile`: parameters of the joint fit whose determined components get
      profile-likelihood intervals (``inverse.fit``'s ``profile``, e.g. ``("height",)``), or
      None.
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
    if shapes is not None and len(shapes) != len(freqs):
        raise ValueError(f"one shape (or None) per averaged field: {len(averages)} fields, "
                         f"{len(shapes)} shapes")
    amplitudes = [float(params["field"])] * len(freqs) if fields is None else \
        [float(b) for b in fields]
    if len(amplitudes) != len(freqs):
        raise ValueError(f"one field amplitude per averaged field: {len(averages)} fields, "
                         f"{len(amplitudes)} amplitudes")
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
           "shape_points": [0 if s is None else len(s.points)
                            for s in (shapes or [None] * len(freqs))],
           "window": dict(window=window, averaging_radius=averaging_radius,
                          window_order=int(window_order)) if windowed else None}
    bar = progress_bar(desc="height fit", total=len(freqs), enabled=progress)
    # The paper's method uses the whole lines x = +-L/4, right up to the filament.
    for avg, f in zip(averages, freqs):
        out["height"].append(fit_height(avg, length=length, radius=radius,
                                        omega=2.0 * np.pi * f))
        out["lines"].append(height_lines(avg, length))
        bar.update()
    bar.close()
    start = dict(params)
    start.update(initial or {})
    out["fields"] = np.asarray(amplitudes)
    heights0 = _initial_heights(out["height"], freqs, start, amplitudes)
    out["start"] = {"bending_modulus": float(start["bending_modulus"]),
                    "magnetization": float(start["magnetization"]),
                    "height": [float(h) for h in heights0]}
    if joint:
        fit = _inverse("fit")
        fil = model_filament(start, n_segments)
        kwargs = {} if free is None else {"free": tuple(free)}
        if windowed:
            kwargs.update(window=window, averaging_radius=averaging_radius,
                          window_order=int(window_order))
        if frames is not None and all(fr is not None for fr in frames):
            kwargs["frames"] = list(frames)
        if priors:
            kwargs["priors"] = dict(priors)
        if shapes is not None and any(s is not None for s in shapes):
            kwargs["shapes"] = list(shapes)
        if phase_lags is not None and any(p is not None for p in phase_lags):
            kwargs["phase_lags"] = list(phase_lags)
        if profile:
            kwargs["profile"] = tuple(profile)
        bar = progress_bar(desc="joint fit (h, A, M)", total=1, enabled=progress)
        field = amplitudes if fields is not None else params["field"]
        out["joint"] = fit(data, fil, field=field, frequencies=freqs,
                           viscosity=params["viscosity"], initial={"height": heights0},
                           depth_of_correlation=depth_of_correlation, **kwargs)
        bar.update()
        bar.close()
    out["model"] = _fitted_models(averages, freqs, params, out, n_segments, amplitudes)
    return out


@exported_jit("perpendicular_drag")
def _perpendicular_drag(length, radius, heights, viscosity):
    """zeta_perp (Pa s) at each height (m); NaN where the drag law does not hold (no traced
    checks: a height there is then not usable as a start). Exported next to the persistent
    cache: a second `jaxfil fit` neither traces nor dispatches it op by op."""
    with host_checked(True):
        zeta_perp = jaxfil.drag_coefficients(length, radius, heights, viscosity)[1]
    valid = jaxfil.drag_law_valid(length, radius, heights) & (viscosity > 0)
    return jnp.where(valid, zeta_perp, jnp.nan)


def _initial_heights(height_fits, freqs, start, fields):
    """Starting heights of the joint fit: the height fits' estimates, where they are finite and
    leave the frequency well below step-out; else the lowest height that does.

    Below that height there may be no rigidly co-rotating state at the starting A and M, and a
    fit cannot start where its model cannot be evaluated.
    """
    length, radius = start["length"], start["radius"]
    scan = np.geomspace(1.2 * radius, 20 * length, 200)
    fits = np.array([float(estimate(res, "height")[0][0]) for res in height_fits])
    # One drag-law call for the scan and the fits' heights (op by op per height it was ~6 s of
    # eager dispatch at load ~6 in a second `jaxfil fit`).
    usable = np.isfinite(fits) & (fits > radius)
    zperp = np.asarray(_perpendicular_drag(
        *(jnp.asarray(v, dtype=float) for v in (length, radius, np.concatenate(
            [scan, np.where(usable, fits, scan[0])]), start["viscosity"]))))
    heights = []
    for k, (h, f, field) in enumerate(zip(fits, freqs, fields)):
        # rigid-rod estimate 12 mu0 M H / (2 pi zeta_perp L^2)
        step_out = 12.0 * start["magnetization"] * field / (2 * np.pi * zperp * length**2)
        if not (usable[k] and abs(f) < 0.7 * step_out[scan.size + k]):
            ok = np.flatnonzero(abs(f) < 0.7 * step_out[:scan.size])
            h = scan[ok[0]] if ok.size else scan[-1]
        heights.append(float(h))
    return np.asarray(heights)


def _fitted_models(averages, freqs, params, result, n_segments, fields):
    """Fitted model shapes, fields at the averages' points and their line integrals, per frequency.

    The full model in the plane z = h at the joint fit's (h, A, M) (without its nuisance offsets,
    depth weighting and window average, for display); with height fits only, at the fitted height
    and the starting A and M.
    """
    joint = result["joint"]
    models = []
    for k, (avg, f, field) in enumerate(zip(averages, freqs, fields)):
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
        st = steady(model_filament(p, n_segments), field, f, h, p["viscosity"], throw=False)
        if not bool(st.converged):
            models.append(None)
            continue
        x, y = np.asarray(avg.x, float), np.asarray(avg.y, float)
        vel = flow(st, np.column_stack([x.ravel(), y.ravel(), np.full(x.size, h)]))
        model_field = piv.VectorField(x=x, y=y, u=vel[:, 0].reshape(x.shape),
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
    shapes and line integrals); :data:`SCHEMA` is the layout."""
    attrs = {"start": result["start"], "joint": result["joint"] is not None,
             "near_cutoff": np.nan if result["near_cutoff"] is None
             else float(result["near_cutoff"]),
             "shape_points": [int(n) for n in result.get("shape_points") or []]
             if result["joint"] is not None else []}
    win = result.get("window")
    if win is not None:
        attrs.update(
            window=np.nan if win["window"] is None else float(win["window"]),
            averaging_radius=np.nan if win["averaging_radius"] is None
            else float(win["averaging_radius"]),
            window_order=int(win["window_order"]))
    height = {}
    for f, res, lines in zip(result["frequencies"], result["height"], result["lines"]):
        g = res.to_groups()["fit"]
        for j, line in enumerate(lines):
            g[f"line{j}"] = group_content(SCHEMA, "fit/height/<case>/line<j>",
                                          {k: line[k] for k in ("x", "y", "v", "stderr")},
                                          attrs={"label": line["label"]})
        height[case_name(f)] = g
    models = {}
    for f, m in zip(result["frequencies"], result["model"]):
        if m is None:
            continue
        values = {k: m[k] for k in ("nodes", "radii", "circulation", "flux")}
        if m.get("field") is not None:
            values.update(x=m["field"].x, y=m["field"].y, u=m["field"].u, v=m["field"].v)
        models[case_name(f)] = group_content(SCHEMA, "fit/model/<case>", values,
                                             attrs={"height": m["height"], "frequency": float(f)})
    joint = None if result["joint"] is None else result["joint"].to_groups()["fit"]
    fit = group_content(SCHEMA, "fit", {"frequencies": result["frequencies"],
                                        "excluded": np.asarray(result["excluded"]),
                                        "height": height, "joint": joint, "model": models},
                        attrs=attrs)
    return write_hdf5(path, {"fit": fit}, params=params)


def read_fit(path):
    """``(fit group, params)`` of a ``fit.h5``, its layout checked (:data:`SCHEMA`)."""
    groups, params = read_hdf5(path, required=required(SCHEMA))
    return groups["fit"], params
