"""The report stage (``jaxfil report``): figures and ``summary.md`` from the stages' files.

It reads what the other stages wrote (``average_*.h5``, ``fit.h5``, and when present
``simulation.h5`` and the demo's ``truth.h5``) with their readers; it computes only the fitted
straight-rod curves drawn over the height-fit data and the standard error of the fitted model's
flow (:func:`model_flow_stderr`, :func:`inverse.propagate` of the stored joint fit).
"""

from __future__ import annotations

import glob
import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import inverse
import jaxfil
from piv import VectorField

from . import plot
from ._average import read_average
from ._fit import SCHEMA as FIT_SCHEMA
from ._mixing_stage import read_fitted_flux
from ._shared import (
    FILAMENT_0,
    case_name,
    jitted,
    json_list,
    model_filament,
    read_optional,
    required,
    write_text,
)
from ._simulate import SCHEMA as SIMULATION_SCHEMA
from ._simulate import simulation_figures

__all__ = ["design_lines", "report_stage", "summary_text", "model_flow_stderr"]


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


def _not_determined(joint):
    """Free components of a stored joint fit that the data do not determine."""
    if joint is None:
        return []
    return json_list(joint["attrs"].get("not_determined"))


def _profile_interval(joint, key, k=0):
    """``(lower, upper)`` (None on an open side) of a stored profile-likelihood interval: a held
    component's (``key`` its name), or component ``k`` of a parameter profiled with
    ``inverse.fit(..., profile=(key,))`` (stored flattened, a pair per component); None if none."""
    ends = ((joint or {}).get("profile_ci") or {}).get("attrs", {}).get(key)
    if ends is None:
        return None
    ends = np.asarray(ends, dtype=float).reshape(-1, 2)
    if k >= len(ends):
        return None
    lo, hi = ends[k]
    return (lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)


def _bound(interval, scale=1.0):
    """A profile-likelihood interval in words for the summary table."""
    if interval is None:
        return "not determined"
    lo, hi = interval
    if lo is None and hi is None:
        return "not determined (unbounded)"
    if lo is None:
        return f"< {hi / scale:.3g} (profile)"
    if hi is None:
        return f"> {lo / scale:.3g} (profile)"
    return f"[{lo / scale:.3g}, {hi / scale:.3g}] (profile)"


@eqx.filter_jit
def _plane_flow(fil, field, frequency, height, viscosity, xy):
    """In-plane lab-frame flow (u, v) (m/s) of the steady state at co-rotating points (P, 2) (m)
    in the filament's plane z = height; one compilation for every frequency of a grid."""
    state = jaxfil.steady_state(fil, field, frequency, height, viscosity)
    points = jnp.concatenate([xy, jnp.full((xy.shape[0], 1), height)], axis=1)
    return jaxfil.velocity_field(state, points, viscosity)[:, :2]


def model_flow_stderr(joint, params, index, frequency, x, y, n_segments):
    """The fitted model's in-plane flow at points of the plane z = h and its standard errors.

    The flow of the steady state at the joint fit's (h_k, A, M) (as ``fit/model/<case>`` holds
    it), its standard errors by the delta method (:func:`inverse.propagate`) with the covariance
    the fit reports (``covariance_method``). Conditional on held components where the fit holds
    one (A when the data do not determine it): the flow in the measured plane is what the data
    constrain, and it barely depends on them.

    **Arguments:**
    - `joint`: the stored joint fit group (``fit.h5``'s ``/fit/joint``, read back).
    - `params`: length, radius, field, viscosity (SI).
    - `index`, `frequency`: which of the fit's fields (its height component) and its frequency
      (Hz).
    - `x`, `y`: co-rotating points (m), any equal shapes.
    - `n_segments`: segments of the model filament (as in the fit).

    **Returns:** dict of arrays of the points' shape: ``u``, ``v``, ``speed`` (m/s) and
    ``se_u``, ``se_v``, ``se_speed`` (m/s); and ``held`` (bool: conditional on held
    components).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    xy = jnp.asarray(np.column_stack([x.ravel(), y.ravel()]))
    fitted = {k: float(np.ravel(joint["params"][k])[0]) for k in ("bending_modulus",
                                                                   "magnetization")}
    base = model_filament(dict(params, **fitted), n_segments)
    as_array = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731  one compilation for all values

    def flow_of(p):
        fil = jax.tree_util.tree_map(as_array, base.replace(
            bending_modulus=as_array(p["bending_modulus"]),
            magnetization=as_array(p["magnetization"])))
        uv = _plane_flow(fil, as_array(params["field"]), as_array(frequency),
                         jnp.ravel(p["height"])[index], as_array(params["viscosity"]), xy)
        return jnp.stack([uv[:, 0], uv[:, 1], jnp.hypot(uv[:, 0], uv[:, 1])])

    held = bool(_not_determined(joint))
    value, se = inverse.propagate(joint, flow_of, held="conditional" if held else "nan")
    out = {name: value[k].reshape(x.shape) for k, name in enumerate(("u", "v", "speed"))}
    out.update({f"se_{name}": se[k].reshape(x.shape)
                for k, name in enumerate(("u", "v", "speed"))})
    out["held"] = held
    return out


def report_stage(folder, out_dir=None, *, extra_lines=(), flow_uncertainty=True, light=False):
    """Figures and ``summary.md`` from the result files in ``folder``.

    Reads ``average_*.h5`` (measured fields and line integrals), ``fit.h5`` (fits and fitted
    models), and when present ``truth.h5`` (demo truth) and ``simulation.h5`` (model shapes,
    flow maps, rod fields, tracer paths).

    **Arguments:**
    - `folder`: where the result files are.
    - `out_dir`: where figures and summary go (default `folder`).
    - `extra_lines`: Markdown lines appended to the summary (e.g. stage timings).
    - `flow_uncertainty`: draw the fitted flow's standard-error maps (compiling their Jacobian
      costs about half a minute on 2 cores; the quick demo leaves them to ``jaxfil report``).
    - `light`: cheaper figures (:func:`plot.light_figures`: fewer streamlines, 60 dpi), as the
      quick demo draws them.

    **Returns:** path of ``summary.md``.
    """
    with plot.light_figures(light):
        return _report(folder, out_dir, extra_lines, flow_uncertainty)


def _report(folder, out_dir, extra_lines, flow_uncertainty):
    """:func:`report_stage`'s work (its figures drawn in the caller's style)."""
    out_dir = folder if out_dir is None else out_dir
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no such folder: {folder}")
    avg_files = sorted(glob.glob(os.path.join(folder, "average_*.h5")))
    fit_groups, fit_params = read_optional(os.path.join(folder, "fit.h5"),
                                           required(FIT_SCHEMA))
    truth_groups, truth_params = read_optional(os.path.join(folder, "truth.h5"), {"truth": []})
    sim_groups, sim_params = read_optional(os.path.join(folder, "simulation.h5"),
                                           required(SIMULATION_SCHEMA))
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
                              nodes=[models.get(case_name(f), {}).get("nodes")
                                     for f, *_ in averages]),
             "fields_measured.png")
    for f, avg, _, _ in averages:
        m = models.get(case_name(f))
        if m is None or "u" not in m:
            continue
        model = VectorField(x=m["x"], y=m["y"], u=m["u"], v=m["v"], unit="m")
        save(plot.plot_model_vs_measured(avg, model, speed_scale=speed_scale(f), nodes=m["nodes"],
                                         title=f"{f:g} Hz: fitted model vs measured"),
             f"model_vs_measured_{case_name(f)}.png")
    uncertainty = (_flow_uncertainty_figures(fit, params, models, speed_scale, save)
                   if flow_uncertainty else {})
    with_int = [(f, i) for f, _, i, _ in averages if i is not None]
    if with_int:
        mods = [models.get(case_name(f)) for f, _ in with_int]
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
            g = fit["height"].get(case_name(f))
            h, se = _fit_estimate(g, "height")
            heights.append(h[0])
            errors.append(se[0])
            lines = [dict(label=str(g[k]["attrs"].get("label", k)), y=g[k]["y"], v=g[k]["v"],
                          stderr=g[k].get("stderr"), x=float(g[k]["x"]))
                     for k in sorted(g) if k.startswith("line")]
            _add_rod_model(lines, h[0], f, params)
            save(plot.plot_height_fit(lines, title=f"{f:g} Hz: straight-rod height fit, "
                                                   f"h = {h[0] * 1e6:.3g} µm"),
                 f"height_fit_{case_name(f)}.png")
        estimates = {"height fit (rod)": (heights, errors)}
        if "joint" in fit:
            estimates["joint fit"] = _fit_estimate(fit["joint"], "height")
        save(plot.plot_height_vs_frequency(freqs, estimates,
                                           true=None if truth is None else truth["heights"]),
             "height_vs_frequency.png")
        joint = fit.get("joint")
        profiles = dict((joint or {}).get("profiles") or {})
        for key in ("attrs", "units"):  # the group's own metadata, not profiles
            profiles.pop(key, None)
        held = _not_determined(joint)
        for component, pr in sorted(profiles.items()):
            if component not in held:  # a determined, profiled component: in the table only
                continue
            base = component.split("[")[0]
            unit = str(((joint.get("params") or {}).get("units") or {}).get(base, ""))
            save(plot.plot_profile_likelihood(
                pr["values"], pr["delta"], float(pr["attrs"]["threshold"]), name=component,
                unit=unit, interval=(float(pr["attrs"]["ci_lower"]),
                                     float(pr["attrs"]["ci_upper"])),
                title=f"{component} ({unit}): not determined, "
                      f"{_bound(_profile_interval(joint, component))}"),
                f"profile_{base}{component[len(base):].strip('[]')}.png")
    pumped = read_fitted_flux(os.path.join(folder, "fitted_flux.h5"))
    if pumped is not None:
        save(plot.plot_fitted_flux(pumped["frequencies"], pumped["flux"], pumped["stderr"],
                                   true=pumped.get("true_flux"), rod=pumped.get("rod_flux")),
             "fitted_flux.png")
    if sim_groups is not None:
        sim = sim_groups["simulation"]
        simulation_figures(out_dir, sim, params)
        figures += sorted(glob.glob(os.path.join(out_dir, "flow_*.png")))
        figures += [os.path.join(out_dir, n) for n in ("shapes.png", "rod_fields.png",
                                                       "tracer_paths.png")
                    if os.path.exists(os.path.join(out_dir, n))]
    summary = summary_text(fit, truth, params, averages, figures,
                           list(_frame_lines(folder)) + _flux_lines(pumped)
                           + _uncertainty_lines(fit, uncertainty) + list(extra_lines))
    path = os.path.join(out_dir, "summary.md")
    write_text(path, summary)
    return path


def _flow_uncertainty_figures(fit, params, models, speed_scale, save):
    """``model_uncertainty_<case>.png`` per fitted frequency: the fitted model flow and the
    standard error of its speed (:func:`model_flow_stderr`); returns ``{case: that dict}``."""
    joint = None if fit is None else fit.get("joint")
    if joint is None or "covariance" not in joint:
        return {}
    method = str(joint["attrs"].get("covariance_method", "independent"))
    out = {}
    for k, f in enumerate(np.asarray(fit["frequencies"], float)):
        m = models.get(case_name(f))
        if m is None or "u" not in m:
            continue
        se = model_flow_stderr(joint, params, k, f, m["x"], m["y"], len(m["nodes"]) - 1)
        out[case_name(f)] = se
        model = VectorField(x=m["x"], y=m["y"], u=se["u"], v=se["v"], unit="m")
        note = (f"delta method (inverse.propagate), {method} covariance"
                + (", conditional on the held " + ", ".join(_not_determined(joint))
                   if se["held"] else ""))
        save(plot.plot_model_uncertainty(model, se["se_speed"], speed_scale=speed_scale(f),
                                         nodes=m["nodes"], note=note,
                                         title=f"{f:g} Hz: fitted model flow and its SE"),
             f"model_uncertainty_{case_name(f)}.png")
    return out


def _uncertainty_lines(fit, uncertainty):
    """The Markdown lines on the fitted model flow's standard error (which covariance)."""
    if not uncertainty:
        return []
    joint = fit["joint"]
    method = str(joint["attrs"].get("covariance_method", "independent"))
    held = _not_determined(joint)
    cases = "; ".join(
        f"{name}: median {np.nanmedian(u['se_speed']) * 1e6:.2g} µm/s, "
        f"{100 * np.nanmedian(u['se_speed'] / u['speed']):.2g} % of |u|"
        for name, u in uncertainty.items())
    return ["## Flow uncertainty", "",
            "Standard error of the fitted model's in-plane speed on the averaged field's grid "
            f"(`model_uncertainty_*.png`), by the delta method (inverse.propagate) with the "
            f"joint fit's {method} covariance"
            + (f", conditional on the held {', '.join(held)}" if held else "")
            + f": {cases}.", ""]


def _flux_lines(pumped):
    """The Markdown line on the fitted filament's axial flux against the rod's."""
    if pumped is None:
        return []
    a = pumped.get("attrs", {})
    true = pumped.get("true_flux")
    cases = "; ".join(
        f"{f:g} Hz: {_fmt(q, se, 1e-18)}"
        + ("" if true is None else f" (true {_fmt(float(true[k]), None, 1e-18)})")
        + f", rod {_fmt(float(pumped['rod_flux'][k]), None, 1e-18)}"
        for k, (f, q, se) in enumerate(zip(pumped["frequencies"], pumped["flux"],
                                           pumped["stderr"])))
    held = (" SE conditional on the held parameters (the data do not determine them)."
            if bool(a.get("held", False)) else "")
    offset, radius = float(a.get("disk_offset", 0.25)), float(a.get("disk_radius", 0.5))
    return ["## Pumping", "",
            f"Axial flux of the fitted filament through a disk {offset:g} L above it, radius "
            f"{radius:g} L (µm³/s, ± SE by the "
            f"delta method, inverse.propagate): {cases}.{held}", ""]


def _frame_lines(folder):
    """Markdown lines on the frames the PIV stage dropped (``piv*.h5``: geometry flags) and on
    those it used with a remark (its notes, the pooled bead model's note)."""
    lines = []
    for path in sorted(glob.glob(os.path.join(folder, "piv*.h5"))):
        groups, _ = read_optional(path, {"geometry": []})
        geometry = (groups or {}).get("geometry", {})
        flagged = np.asarray(geometry.get("flagged", []), dtype=bool)
        if flagged.size == 0:
            continue
        if not lines:
            lines += ["## Frames", "", "| file | frames | used | dropped (why) | noted, used |",
                      "|---|---|---|---|---|"]
        attrs = geometry.get("attrs") if isinstance(geometry.get("attrs"), dict) else {}
        reasons = json.loads(attrs.get("reasons", "[]"))
        notes = json.loads(attrs.get("notes", "[]"))  # absent in files before session 11
        why = "; ".join(f"{k}: {reasons[k] if k < len(reasons) else 'flagged'}"
                        for k in np.flatnonzero(flagged)) or "none"
        pooled = json.loads(attrs.get("bead_model", "{}") or "{}").get("note", "")
        noted = "; ".join([f"{k}: {note}" for k, note in enumerate(notes) if note]
                          + ([f"pooled bead model: {pooled}"] if pooled else [])) or "none"
        lines.append(f"| {os.path.basename(path)} | {flagged.size} | {int((~flagged).sum())} | "
                     f"{why} | {noted} |")
    return lines + ([""] if lines else [])


def _add_rod_model(lines, height, frequency, params):
    """The fitted straight-rod model v_y along each height-fit line, for the figure."""
    if not np.isfinite(height):
        return
    rod = jitted("rod_velocity")
    # Arrays, not floats: one compilation for every line, height and frequency.
    args = [jnp.asarray(float(v)) for v in (height, 2 * np.pi * frequency, params["radius"],
                                            params["length"])]
    for line in lines:
        y = np.linspace(np.nanmin(line["y"]), np.nanmax(line["y"]), 200)
        pts = np.column_stack([np.full_like(y, line["x"]), y, np.full_like(y, height)])
        line["y_model"], line["v_model"] = y, np.asarray(rod(pts, *args))[:, 1]


def _determined_text(joint, name, held):
    """The summary table's "determined" cell of a joint-fit parameter."""
    if joint is None:
        return "—"
    if held:
        return "no: held, profile bound"
    priors = [p.split(":")[0] for p in json_list(joint["attrs"].get("priors"))]
    return "yes (with prior)" if name in priors else "yes"


def _relative(value, truth):
    if truth is None or not np.isfinite(value) or truth == 0:
        return "—"
    return f"{100 * (value - truth) / truth:+.1f} %"


def _zscore(value, se, truth):
    if truth is None or not (np.isfinite(value) and np.isfinite(se) and se > 0):
        return "—"
    return f"{(value - truth) / se:+.2f}"


def summary_text(fit, truth, params, averages, figures, extra_lines=()):
    """The Markdown of ``summary.md`` (see :func:`report_stage` for what the arguments are)."""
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
        held = _not_determined(joint)
        method = "" if joint is None else str(joint["attrs"].get("covariance_method",
                                                                   "independent"))
        method_text = {"frames": "correlation-aware, measured from the frames' deviations",
                       "independent": "every averaged vector independent"}.get(method, method)
        lines += ["## Fitted vs true parameters", "",
                  "Estimates ± one standard error; z = (estimate − truth) / SE; error = "
                  "(estimate − truth) / truth."
                  + (f" Joint-fit standard errors: {method} covariance ({method_text})."
                     if joint is not None else "")
                  + " Height-fit (rod) standard errors: every vector independent."
                  + (" Joint-fit heights also show their 95 % profile-likelihood interval "
                     "(the others re-fitted at each held height, the chi-square scaled like the "
                     "covariance): unlike estimate ± 1.96 SE it follows the likelihood where the "
                     "flow is not linear in h (at 1 Hz, near the wall)."
                     if _profile_interval(joint, "height", 0) is not None else "")
                  + (" A parameter the data do not determine shows its profile-likelihood "
                     "interval instead (\"< x\": a one-sided 95 % bound), and the standard "
                     "errors of the others are marginal over that interval, not conditional on "
                     "the held value." if held else ""), "",
                  "| parameter | true | height fit (rod) | joint fit | z (rod) | z (joint) | "
                  "error (joint) | determined |",
                  "|---|---|---|---|---|---|---|---|"]
        jh, js = _fit_estimate(joint, "height")
        unbounded = []
        for k, f in enumerate(freqs):
            g = fit["height"][case_name(f)]
            h, se = _fit_estimate(g, "height")
            t = None if th is None else float(th[k])
            jv = np.nan if jh is None else float(jh[k])
            jsk = np.nan if js is None else float(js[k])
            rod = _fmt(h[0], se[0], 1e-6)
            if bool(g["attrs"].get("unbounded", False)):
                lower = float(g["attrs"].get("lower_bound", np.nan))
                rod = f"unbounded (h > {lower * 1e6:.3g})"
                unbounded.append(f"{f:g} Hz")
            joint_text, joint_z = _fmt(jv, jsk, 1e-6), _zscore(jv, jsk, t)
            interval = _profile_interval(joint, "height", k)
            if interval is not None and f"height[{k}]" not in held:
                joint_text += f"; 95 % {_bound(interval, 1e-6)}"
                if t is not None:
                    inside = ((interval[0] is None or interval[0] <= t)
                              and (interval[1] is None or t <= interval[1]))
                    joint_z += " (in profile CI)" if inside else " (outside profile CI)"
            if f"height[{k}]" in held:
                joint_text = _bound(_profile_interval(joint, f"height[{k}]"), 1e-6)
                joint_z = "—"
            lines.append(f"| h at {f:g} Hz (µm) | {_fmt(t, None, 1e-6)} | {rod} | "
                         f"{joint_text} | {_zscore(h[0], se[0], t)} | "
                         f"{joint_z} | {_relative(jv, t)} | "
                         f"{_determined_text(joint, 'height', f'height[{k}]' in held)} |")
        for name, unit in (("bending_modulus", "J m"), ("magnetization", "A m")):
            t = None if truth is None else float(truth[name])
            v, se = _fit_estimate(joint, name)
            fitted = joint is not None and name in json_list(joint["attrs"].get("free"))
            text = _fmt(v[0], se[0]) if (v is not None and fitted) else "not fitted"
            z = _zscore(v[0], se[0], t) if (v is not None and fitted) else "—"
            rel = _relative(v[0], t) if (v is not None and fitted) else "—"
            if fitted and name in held:
                interval = _profile_interval(joint, name)
                text, z = _bound(interval), "—"
                rel = "—"
                if interval is not None and t is not None:
                    inside = ((interval[0] is None or interval[0] <= t)
                              and (interval[1] is None or t <= interval[1]))
                    rel = "truth inside" if inside else "truth outside"
            det = _determined_text(joint, name, name in held) if fitted else "—"
            lines.append(f"| {name} ({unit}) | {_fmt(t)} | — | {text} | — | {z} | {rel} | "
                         f"{det} |")
        lines.append("")
        if joint is not None:
            a = joint["attrs"]
            lines += [f"Joint fit: converged = {bool(a.get('converged'))} "
                      f"({a.get('message')}); chi2 = {float(a.get('chi2', np.nan)):.4g} on "
                      f"{a.get('dof')} degrees of freedom; free: "
                      f"{', '.join(json_list(a.get('free')))}; started from "
                      f"{fit['attrs'].get('start')}.", ""]
            priors = json_list(a.get("priors"))
            if priors:
                lines += ["Constrained by priors (Gaussian on the log): " + "; ".join(priors)
                          + ".", ""]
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
            undetermined = json_list(joint.get("fisher", {}).get("attrs", {}).get(
                "undetermined"))
            if undetermined:
                lines += ["Not determined by these data (Fisher information): "
                          + "; ".join(undetermined) + "."
                          + (" " + ", ".join(held) + " held at the best point of the profile "
                             "likelihood while the rest converged; the table gives the "
                             "profile-likelihood interval (one-sided where the data bound it "
                             "on one side only), the figures the profile." if held else
                             " The estimate along such a direction wanders to wherever the "
                             "optimiser stops, and its standard error is correspondingly "
                             "huge."), ""]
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



def design_lines(design, before, after, truth, *, extra_label):
    """Markdown lines of the demo's design step: the design table, then A and M before and after
    the extra condition was measured and fitted.

    **Arguments:**
    - `design`: the :class:`inverse.DesignResult` (its base: the conditions already measured).
    - `before`, `after`: the joint fits (:class:`inverse.FitResult`) without and with the extra
      condition.
    - `truth`: ``{"bending_modulus": J m, "magnetization": A m, "heights": m per condition}``.
    - `extra_label`: the condition that was added.

    **Returns:** a list of lines.
    """
    short = {"bending_modulus": "A", "magnetization": "M"}
    names = [n for n in ("bending_modulus", "magnetization") if n in design.shared]
    lines = ["## Experiment design: the next condition", "",
             f"Expected SEs (Fisher information at the first fit's A and M; criterion "
             f"{design.criterion}) of each candidate measured alone and added to the conditions "
             f"already measured (flow and phase lag).", "",
             "| # | condition | " + " | ".join(f"SE(ln {short[n]}) alone" for n in names)
             + " | " + " | ".join(f"SE(ln {short[n]}) with it" for n in names) + " | chosen |",
             "|---|---|" + "---|" * (2 * len(names) + 1)]
    for r in design.rows:
        chosen = f"step {r.chosen}" if r.chosen else ("above step-out" if not r.feasible else "")
        lines.append(f"| {r.index} | {r.label} | "
                     + " | ".join(f"{r.alone[n]:.3g}" for n in names) + " | "
                     + " | ".join(f"{r.added[n]:.3g}" for n in names) + f" | {chosen} |")
    if design.base_stderr is not None:
        lines += ["", "Without the extra data (the conditions already measured): "
                  + ", ".join(f"SE(ln {short[n]}) {design.base_stderr[n]:.3g}" for n in names)
                  + "."]
    lines += ["", f"Measured and fitted with the extra condition {extra_label} "
              "(A and M shared, phase lags as data):", "",
              "| parameter | true | first fit (flow only) | with the extra condition | z | "
              "determined |", "|---|---|---|---|---|---|"]

    def cell(res, n):
        value = float(np.atleast_1d(res.params[n])[0])
        if not np.all(res.determined.get(n, True)):
            lo, hi = (res.profile_ci or {}).get(n) or (None, None)
            bounds = ", ".join("-" if b is None else f"{float(b):.3g}" for b in (lo, hi))
            return f"not determined (held at {value:.3g}; 95 % profile [{bounds}])"
        return f"{value:.3g} ± {float(np.atleast_1d(res.stderr[n])[0]):.2g}"

    for n in names:
        value = float(np.atleast_1d(after.params[n])[0])
        se = float(np.atleast_1d(after.stderr[n])[0])
        det = bool(np.all(after.determined.get(n, False)))
        lines.append(f"| {n} | {truth[n]:.3g} | {cell(before, n)} | {cell(after, n)} | "
                     f"{(value - truth[n]) / se:+.2f} | {'yes' if det else 'no'} |")
    heights = np.atleast_1d(after.params["height"])
    h_se = np.atleast_1d(after.stderr["height"])
    lines += ["", "Heights of the joint fit with the extra condition (µm, fitted ± SE / true): "
              + ", ".join(f"{1e6 * h:.3g} ± {1e6 * e:.2g} / {1e6 * t:.3g}"
                          for h, e, t in zip(heights, h_se, truth["heights"])) + ".",
              "", f"Joint fit with the extra condition: converged {bool(after.converged)}"
              f" ({after.message}).", ""]
    return lines
