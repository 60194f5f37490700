"""Figures of the seed paper's kind, drawn from our own data (matplotlib, Agg backend).

Every function is pure plotting: it takes arrays, :class:`piv.VectorField` objects or result
objects, draws, and returns the :class:`matplotlib.figure.Figure` (nothing is computed beyond
interpolation for display and nothing is saved; :func:`save_figure` writes a figure atomically).
Lengths are drawn in micrometres, speeds normalised by a scale the caller passes (the paper uses the
tip speed omega L / 2 of the rigidly rotating filament).

The figure set:

- :func:`plot_field` / :func:`plot_fields`: averaged fields with streamlines and normalised speed;
- :func:`plot_model_vs_measured`: model and measured fields side by side, and their difference;
- :func:`plot_model_uncertainty`: the fitted model flow and the standard error of its speed;
- :func:`plot_rod_fields`: straight-rod fields at several heights;
- :func:`plot_height_fit`: the height-fit lines, v_y along x = +-L/4, data and fitted model;
- :func:`plot_height_vs_frequency`: fitted height against frequency with error bars;
- :func:`plot_line_integrals`: circulation and flux against r (model lines, measured crosses);
- :func:`plot_tracer_paths`: tracer trajectories coloured by time;
- :func:`plot_shapes`: steady filament shapes for several frequencies;
- :func:`plot_mixing_sweep`, :func:`plot_meridional_flow`, :func:`plot_fitted_flux`: pumping
  against frequency, the time-averaged flow in a vertical plane through the axis, and the fitted
  filament's axial flux with its standard error.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import tempfile
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # figures are files: never need a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

__all__ = [
    "plot_field", "plot_fields", "plot_model_vs_measured", "plot_rod_fields", "plot_height_fit",
    "plot_height_vs_frequency", "plot_line_integrals", "plot_tracer_paths", "plot_shapes",
    "plot_profile_likelihood", "plot_mixing_sweep", "plot_meridional_flow", "plot_fitted_flux",
    "plot_model_uncertainty", "save_figure", "light_figures",
]

UM = 1e-6  # metres per micrometre, for axis labels

#: Inside :func:`light_figures`: (streamline density factor, resolution in dpi).
_LIGHT = contextvars.ContextVar("jaxfil_light_figures", default=None)
LIGHT_DENSITY, LIGHT_DPI = 0.45, 60


@contextlib.contextmanager
def light_figures(on: bool = True):
    """Draw cheaper figures inside the block (when ``on``): :func:`plot_field` draws arrows
    instead of streamlines, :func:`plot_meridional_flow` about a quarter of its streamlines,
    and PNGs are written at 60 dpi instead of 90.

    For the quick demo (the test suite's size), whose report spent ~20 s of its 25 s in
    matplotlib, ~40 % of it integrating streamlines and drawing their arrows (2 cores,
    load ~4: 23 s with fewer streamlines, 16 s with arrows); the data drawn are the same.
    """
    token = _LIGHT.set((LIGHT_DENSITY, LIGHT_DPI) if on else None)
    try:
        yield
    finally:
        _LIGHT.reset(token)


def _streamline_density(density: float) -> float:
    light = _LIGHT.get()
    return density if light is None else density * light[0]


def _file_mode() -> int:
    """Permissions of a newly created file under the current umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int | None = None) -> str:
    """Write ``fig`` to ``path`` (PNG, or any format matplotlib knows from the suffix) atomically.

    **Arguments:**
    - `fig`: the figure; it is closed afterwards.
    - `path`: destination; a temporary file in the same folder is renamed into place.
    - `dpi`: resolution; default 90 (60 inside :func:`light_figures`).

    **Returns:** the path written.
    """
    if dpi is None:
        light = _LIGHT.get()
        dpi = 90 if light is None else light[1]
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    suffix = os.path.splitext(path)[1] or ".png"
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        os.chmod(tmp, _file_mode())  # mkstemp makes it private; a figure is for sharing
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    finally:
        plt.close(fig)
    return path


def _field_arrays(field):
    """x, y, u, v of a field in metres as float arrays (x, y in um)."""
    if getattr(field, "unit", "m") != "m":
        raise ValueError("plots take fields in metres (unit='m'); convert with piv.to_physical")
    x = np.asarray(field.x, float) / UM
    y = np.asarray(field.y, float) / UM
    u = np.asarray(field.u, float)
    v = np.asarray(field.v, float)
    return x, y, u, v


def _regular_axes(x, y):
    """1-D axes of a regular grid field (rows = y, columns = x), or None when not regular."""
    if x.ndim != 2:
        return None
    xs, ys = x[0], y[:, 0]
    if np.allclose(x, xs[None]) and np.allclose(y, ys[:, None]) and xs.size > 1 and ys.size > 1:
        if np.all(np.diff(xs) > 0) and np.all(np.diff(ys) > 0):
            return xs, ys
    return None


def plot_field(field, ax=None, *, speed_scale=None, nodes=None, title=None, streamlines=True,
               vmax=None, colorbar=True, cmap="viridis"):
    """One field: normalised speed as colour, streamlines (or arrows) on top.

    **Arguments:**
    - `field`: a :class:`piv.VectorField` in metres and m/s (e.g. a co-rotating average).
    - `ax`: axes to draw on; a new figure when None.
    - `speed_scale`: speed (m/s) the colour is normalised by, e.g. omega L / 2; None: the field's
      largest speed.
    - `nodes`: optional (n, 2 or 3) filament centre line (m), drawn in white.
    - `title`: axes title.
    - `streamlines`: streamlines on a regular grid (arrows otherwise, and inside
      :func:`light_figures`).
    - `vmax`: upper end of the colour scale (normalised speed); default the field's largest.
    - `colorbar`: add a colour bar.
    - `cmap`: matplotlib colour map.

    **Returns:** the figure.
    """
    x, y, u, v = _field_arrays(field)
    speed = np.hypot(u, v)
    scale = float(np.nanmax(speed)) if speed_scale is None else float(speed_scale)
    if not np.isfinite(scale) or scale <= 0:
        scale = 1.0
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.6, 4.0))
    fig = ax.figure
    axes = _regular_axes(x, y)
    norm_speed = np.ma.masked_invalid(speed / scale)
    if vmax is None:
        vmax = float(np.ma.max(norm_speed)) if norm_speed.count() else 1.0
    light = streamlines and _LIGHT.get() is not None  # light figures: arrows instead
    if axes is not None:
        xs, ys = axes
        mesh = ax.pcolormesh(xs, ys, norm_speed, shading="nearest", cmap=cmap, vmin=0, vmax=vmax)
        if streamlines and not light:
            if np.isfinite(u).sum() > 4:
                ax.streamplot(xs, ys, np.ma.masked_invalid(u), np.ma.masked_invalid(v),
                              color="w", linewidth=0.6, density=0.9, arrowsize=0.7)
        elif light:
            # At most ~13 arrows a side, the fastest 1.5 of their spacings long (the flow's
            # pattern, as the streamlines show it).
            k = max(1, int(np.ceil(max(x.shape) / 13)))
            spacing = k * float(np.min(np.diff(xs)))
            top = float(np.nanmax(speed)) if np.isfinite(speed).any() else 1.0
            ax.quiver(x[::k, ::k], y[::k, ::k], u[::k, ::k], v[::k, ::k], color="w",
                      angles="xy", scale_units="xy", scale=top / (1.5 * spacing), width=0.005)
        else:
            # Arrows on a fixed scale: a speed of `scale` is one grid spacing long.
            spacing = float(np.min(np.diff(xs)))
            ax.quiver(x, y, u, v, color="w", angles="xy", scale_units="xy",
                      scale=scale / spacing, width=0.004)
    else:
        mesh = ax.scatter(x.ravel(), y.ravel(), c=norm_speed.ravel(), cmap=cmap, vmin=0,
                          vmax=vmax, s=12)
        ax.quiver(x, y, u, v, color="k")
    if nodes is not None:
        nd = np.asarray(nodes, float)
        ax.plot(nd[:, 0] / UM, nd[:, 1] / UM, color="w", lw=3.0, solid_capstyle="round")
        ax.plot(nd[:, 0] / UM, nd[:, 1] / UM, color="k", lw=1.0)
    ax.set_aspect("equal")
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    if title:
        ax.set_title(title, fontsize=10)
    if colorbar:
        label = "|u| / (ω L/2)" if speed_scale is not None else "|u| / max |u|"
        fig.colorbar(mesh, ax=ax, shrink=0.85, label=label)
    return fig


def plot_fields(fields: Sequence, titles: Sequence[str], *, speed_scales=None, nodes=None,
                vmax=None, ncols=None):
    """Several fields in a row (e.g. the averaged measured field at each frequency).

    **Arguments:**
    - `fields`: :class:`piv.VectorField` objects in metres.
    - `titles`: one title per field.
    - `speed_scales`: one normalising speed (m/s) per field, or None.
    - `nodes`: one centre line (m) per field, or None.
    - `vmax`: colour-scale top (normalised speed); default each field's largest.
    - `ncols`: panels per row (default all in one row).

    **Returns:** the figure.
    """
    n = len(fields)
    if n == 0:
        raise ValueError("plot_fields needs at least one field")
    ncols = n if ncols is None else int(ncols)
    nrows = int(np.ceil(n / ncols))
    fig, axs = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.9 * nrows), squeeze=False)
    for k, field in enumerate(fields):
        plot_field(field, axs.flat[k], title=titles[k], vmax=vmax,
                   speed_scale=None if speed_scales is None else speed_scales[k],
                   nodes=None if nodes is None else nodes[k])
    for ax in axs.flat[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def plot_model_vs_measured(measured, model, *, speed_scale=None, nodes=None, title=None):
    """Measured and model fields side by side, and the measured-minus-model difference.

    **Arguments:**
    - `measured`, `model`: :class:`piv.VectorField` objects in metres on the same points.
    - `speed_scale`: normalising speed (m/s), e.g. omega L / 2.
    - `nodes`: optional filament centre line (m).
    - `title`: figure title.

    **Returns:** the figure.
    """
    if np.shape(measured.u) != np.shape(model.u):
        raise ValueError("measured and model fields must be on the same points")
    fig, axs = plt.subplots(1, 3, figsize=(13.2, 3.9))
    scale = speed_scale
    if scale is None:
        scale = float(np.nanmax(np.hypot(np.asarray(model.u), np.asarray(model.v))))
    top = float(np.nanmax(np.hypot(np.asarray(model.u), np.asarray(model.v)))) / scale
    plot_field(measured, axs[0], speed_scale=scale, nodes=nodes, title="measured (µPIV)",
               vmax=top)
    plot_field(model, axs[1], speed_scale=scale, nodes=nodes, title="model", vmax=top)
    diff = measured.replace(u=np.asarray(measured.u) - np.asarray(model.u),
                            v=np.asarray(measured.v) - np.asarray(model.v), stderr=None)
    plot_field(diff, axs[2], speed_scale=scale, nodes=nodes, title="measured − model",
               streamlines=False, vmax=0.25 * top)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_model_uncertainty(model, speed_stderr, *, speed_scale=None, nodes=None, title=None,
                           note=None):
    """The fitted model flow, the standard error of its speed and that error relative to it.

    **Arguments:**
    - `model`: the fitted model field (:class:`piv.VectorField` in metres).
    - `speed_stderr`: the standard error (m/s) of the model's speed |u| at the same points
      (e.g. :func:`inverse.propagate` of the flow), NaN where none.
    - `speed_scale`: normalising speed (m/s), e.g. omega L / 2.
    - `nodes`: optional filament centre line (m).
    - `title`: figure title; `note`: a line under the panels (e.g. the covariance used).

    **Returns:** the figure.
    """
    se = np.asarray(speed_stderr, float)
    if se.shape != np.shape(model.u):
        raise ValueError(f"speed_stderr has shape {se.shape}, the model field {np.shape(model.u)}")
    x, y, u, v = _field_arrays(model)
    speed = np.hypot(u, v)
    fig, axs = plt.subplots(1, 3, figsize=(13.2, 4.1))
    plot_field(model, axs[0], speed_scale=speed_scale, nodes=nodes, title="fitted model")
    axes = _regular_axes(x, y)
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = 100 * se / speed
    panels = ((axs[1], np.ma.masked_invalid(se / UM), "SE of |u| (µm/s)", "magma", None),
              (axs[2], np.ma.masked_invalid(relative), "SE of |u| / |u| (%)", "cividis",
               float(np.nanpercentile(relative, 95)) if np.isfinite(relative).any() else 1.0))
    for ax, values, label, cmap, top in panels:
        if axes is not None:
            mesh = ax.pcolormesh(*axes, values, shading="nearest", cmap=cmap, vmin=0, vmax=top)
        else:
            mesh = ax.scatter(x.ravel(), y.ravel(), c=values.ravel(), cmap=cmap, vmin=0,
                              vmax=top, s=12)
        if nodes is not None:
            nd = np.asarray(nodes, float)
            ax.plot(nd[:, 0] / UM, nd[:, 1] / UM, color="w", lw=1.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("y (µm)")
        ax.set_title(label, fontsize=10)
        fig.colorbar(mesh, ax=ax, shrink=0.85, label=label)
    if title:
        fig.suptitle(title)
    if note:
        fig.text(0.5, 0.01, note, ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.04 if note else 0, 1, 1))
    return fig


def plot_rod_fields(fields: Sequence, heights, *, speed_scale, length=None):
    """Straight-rod fields in the plane of the rod at several heights above the wall.

    **Arguments:**
    - `fields`: one :class:`piv.VectorField` (m, m/s) per height, e.g. from
      :func:`jaxfil.rod_velocity` sampled on a grid.
    - `heights`: the heights h (m).
    - `speed_scale`: normalising speed (m/s), omega L / 2.
    - `length`: rod length L (m); drawn as a bar along x when given.

    **Returns:** the figure.
    """
    heights = np.atleast_1d(np.asarray(heights, float))
    if len(fields) != heights.size:
        raise ValueError("one field per height")
    nodes = None
    if length is not None:
        nodes = [np.array([[-length / 2, 0.0], [length / 2, 0.0]])] * len(fields)
    titles = [f"rod, h = {h / UM:.3g} µm" for h in heights]
    return plot_fields(fields, titles, speed_scales=[speed_scale] * len(fields), nodes=nodes)


def plot_height_fit(lines: Sequence[dict], *, title=None):
    """The paper's height fit: v_y along the lines x = +-L/4, data with error bars and the model.

    **Arguments:**
    - `lines`: one dict per line with ``label`` (str), ``y`` (m), ``v`` (m/s, measured),
      optional ``stderr`` (m/s), and ``y_model`` (m), ``v_model`` (m/s, the fitted model).
    - `title`: axes title.

    **Returns:** the figure.
    """
    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    for k, line in enumerate(lines):
        colour = f"C{k}"
        y = np.asarray(line["y"], float) / UM
        v = np.asarray(line["v"], float) / UM
        err = line.get("stderr")
        err = None if err is None else np.asarray(err, float) / UM
        ax.errorbar(y, v, yerr=err, fmt="x", color=colour, ms=5, capsize=2,
                    label=f"{line['label']} measured")
        if line.get("v_model") is not None:
            ax.plot(np.asarray(line["y_model"], float) / UM,
                    np.asarray(line["v_model"], float) / UM, "-", color=colour,
                    label=f"{line['label']} model")
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_xlabel("y (µm)")
    ax.set_ylabel("v_y (µm/s)")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_profile_likelihood(values, delta, threshold, *, name, unit="", interval=None,
                            title=None):
    """Profile likelihood of one parameter: delta chi-square against its value (log axis for a
    positive parameter), the chi-square threshold and the interval it gives.

    **Arguments:**
    - `values`: (n,) values the parameter was held at (SI); `delta`: (n,) scaled chi-square
      differences (:class:`inverse.ProfileLikelihood`); `threshold`: the chi-square quantile.
    - `name`, `unit`: for the axis label; `interval`: ``(lower, upper)``, NaN or None on an open
      side; `title`: axes title.

    **Returns:** the figure.
    """
    values, delta = np.asarray(values, float), np.asarray(delta, float)
    order = np.argsort(values)
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    ax.plot(values[order], delta[order], "o-", color="C0", ms=4)
    ax.axhline(threshold, color="C3", lw=1, ls="--", label=f"threshold {threshold:.3g}")
    for end in (interval or ()):
        if end is not None and np.isfinite(end):
            ax.axvline(end, color="C3", lw=0.8, ls=":")
    if np.all(values > 0):
        ax.set_xscale("log")
    ax.set_xlabel(f"{name} ({unit})" if unit else name)
    ax.set_ylabel("Δχ² (profile)")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_height_vs_frequency(frequencies, estimates: dict, *, true=None):
    """Fitted hovering height against field frequency, with standard-error bars.

    **Arguments:**
    - `frequencies`: (n,) Hz.
    - `estimates`: ``{label: (heights (n,) m, stderr (n,) m)}``, e.g. the height fit and the joint
      fit; NaN entries (no estimate) are skipped.
    - `true`: optional (n,) true heights (m), drawn as open circles.

    **Returns:** the figure.
    """
    f = np.asarray(frequencies, float)
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    offsets = np.linspace(-0.06, 0.06, max(len(estimates), 1))
    for k, (label, (h, se)) in enumerate(estimates.items()):
        h = np.asarray(h, float)
        se = None if se is None else np.asarray(se, float)
        ok = np.isfinite(h)  # an unbounded height fit has no finite estimate
        err = None if se is None else np.where(np.isfinite(se[ok]), 2 * se[ok], 0.0) / UM
        ax.errorbar(f[ok] + offsets[k], h[ok] / UM, yerr=err, fmt="s", capsize=3,
                    label=f"{label} (±2 SE)")
    if true is not None:
        ax.plot(f, np.asarray(true, float) / UM, "o", mfc="none", mec="k", ms=9, label="true")
    ax.set_xlabel("field frequency f (Hz)")
    ax.set_ylabel("height h (µm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_line_integrals(radii, circulation, flux, *, model_radii=None, model_circulation=None,
                        model_flux=None, labels=None, length=None):
    """Circulation and flux on circles about the centre of rotation against their radius.

    **Arguments:**
    - `radii`: (m,) circle radii (m) of the measured values.
    - `circulation`, `flux`: (k, m) or (m,) measured values (m^2/s), drawn as crosses.
    - `model_radii`, `model_circulation`, `model_flux`: the model's values, drawn as lines: one
      radii array for all or one per curve, and k curves (None for a curve without a model).
    - `labels`: k labels (e.g. the frequencies).
    - `length`: filament length L (m): radii are then shown as r / (L/2).

    **Returns:** the figure.
    """
    circ = np.atleast_2d(np.asarray(circulation, float))
    flux = np.atleast_2d(np.asarray(flux, float))
    if isinstance(model_circulation, np.ndarray):  # one curve given as a plain array
        model_circulation = list(np.atleast_2d(model_circulation))
        model_flux = list(np.atleast_2d(model_flux))
    r = np.asarray(radii, float)
    unit = (length / 2) if length is not None else UM
    xlabel = "r / (L/2)" if length is not None else "r (µm)"
    labels = labels or [None] * len(circ)
    fig, axs = plt.subplots(1, 2, figsize=(9.6, 3.6))
    for k in range(len(circ)):
        colour = f"C{k}"
        axs[0].plot(r / unit, circ[k] / UM**2, "x", color=colour, label=labels[k])
        axs[1].plot(r / unit, flux[k] / UM**2, "x", color=colour, label=labels[k])
        if model_circulation is not None and len(model_circulation) > k \
                and model_circulation[k] is not None:
            mr = model_radii[k] if isinstance(model_radii, (list, tuple)) else model_radii
            mr = np.asarray(mr, float) / unit
            axs[0].plot(mr, np.asarray(model_circulation[k]) / UM**2, "-", color=colour)
            axs[1].plot(mr, np.asarray(model_flux[k]) / UM**2, "-", color=colour)
    axs[0].set_ylabel("circulation Γ (µm²/s)")
    axs[1].set_ylabel("flux Q (µm²/s)")
    for ax in axs:
        ax.set_xlabel(xlabel)
        ax.axhline(0, color="0.7", lw=0.8)
    if any(lab is not None for lab in labels):
        axs[0].legend(fontsize=8, title="crosses: measured, lines: model", title_fontsize=7)
    fig.tight_layout()
    return fig


def plot_tracer_paths(paths: Sequence, times: Sequence, titles: Sequence[str], *, nodes=None):
    """Tracer trajectories in 3-D, coloured by time.

    **Arguments:**
    - `paths`: one (n_tracers, n_times, 3) array (m) per panel, lab frame.
    - `times`: one (n_times,) array (s) per panel.
    - `titles`: one title per panel (e.g. "straight rod", "bent filament").
    - `nodes`: optional list of filament centre lines (m) to draw in the plane z = h.

    **Returns:** the figure.
    """
    n = len(paths)
    fig = plt.figure(figsize=(5.0 * n, 4.4))
    for k in range(n):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        p = np.asarray(paths[k], float)
        if p.ndim == 2:
            p = p[None]
        t = np.asarray(times[k], float)
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        norm = plt.Normalize(t.min(), t.max())
        sc = None
        for tr in p:
            pts = tr / UM
            segments = np.stack([pts[:-1], pts[1:]], axis=1)  # one coloured piece per step
            sc = Line3DCollection(segments, cmap="plasma", norm=norm, linewidths=1.0)
            sc.set_array(0.5 * (t[:-1] + t[1:]))
            ax.add_collection(sc)
        allp = p.reshape(-1, 3) / UM
        for setter, col in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), allp.T):
            pad = 0.05 * (col.max() - col.min()) + 1e-3
            setter(col.min() - pad, col.max() + pad)
        if nodes is not None and nodes[k] is not None:
            nd = np.asarray(nodes[k], float)
            z = nd[:, 2] if nd.shape[1] > 2 else np.zeros(len(nd))
            ax.plot(nd[:, 0] / UM, nd[:, 1] / UM, z / UM, "k-", lw=2)
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("y (µm)")
        ax.set_zlabel("z (µm)")
        ax.set_title(titles[k], fontsize=10)
        if sc is not None:
            fig.colorbar(sc, ax=ax, shrink=0.6, label="t (s)", pad=0.1)
    return fig


def plot_shapes(nodes: Sequence, labels: Sequence[str], *, title=None):
    """Steady filament shapes in the co-rotating frame (mid-part along +x).

    **Arguments:**
    - `nodes`: one (N+1, 2 or 3) array of node positions (m) per shape.
    - `labels`: one label per shape (e.g. "1 Hz, h = 2.95 µm").
    - `title`: axes title.

    **Returns:** the figure.
    """
    fig, ax = plt.subplots(figsize=(5.4, 3.4))
    for k, nd in enumerate(nodes):
        nd = np.asarray(nd, float)
        ax.plot(nd[:, 0] / UM, nd[:, 1] / UM, "-", lw=2, label=labels[k])
    ax.set_aspect("equal")
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.legend(fontsize=8)
    ax.set_title(title or "steady shapes in the co-rotating frame", fontsize=10)
    fig.tight_layout()
    return fig


def plot_mixing_sweep(frequencies, cases: dict):
    """Pumping against field frequency for several filaments: axial flux, peak radial inflow and
    the lifted fraction of a tracer cloud (``jaxfil mixing``).

    **Arguments:**
    - `frequencies`: (F,) Hz.
    - `cases`: ``{label: group}``, each group with ``axial_flux`` (F,) m^3/s, ``peak_inflow``
      (F,) m^2/s and ``lifted_fraction`` (F,); NaN (above step-out) is left out.

    **Returns:** the figure.
    """
    f = np.asarray(frequencies, float)
    panels = (("axial_flux", 1e-18, "axial flux (µm³/s)"),
              ("peak_inflow", 1e-12, "peak radial inflow (µm²/s)"),
              ("lifted_fraction", 1.0, "lifted fraction"))
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6))
    for ax, (key, unit, ylabel) in zip(axes, panels):
        for label, group in cases.items():
            y = np.asarray(group[key], float) / unit
            ok = np.isfinite(y)
            ax.plot(f[ok], y[ok], "o-", ms=3, label=label)
        ax.set_xlabel("field frequency f (Hz)")
        ax.set_ylabel(ylabel)
        ax.axhline(0, color="0.8", lw=0.6)
    axes[0].legend(fontsize=7)
    fig.suptitle("bent filament vs straight rod, up to step-out", fontsize=10)
    fig.tight_layout()
    return fig


def plot_meridional_flow(fields: Sequence[dict], titles: Sequence[str], *, height=None):
    """Streamlines of the time-averaged flow in a vertical plane through the rotation axis.

    **Arguments:**
    - `fields`: one dict per panel with ``x``, ``z`` (m, regular grid, x across the axis, z up
      from the wall) and ``u``, ``w`` (m/s, horizontal and vertical velocity).
    - `titles`: one per panel.
    - `height`: the filament's plane (m), drawn as a dashed line.

    **Returns:** the figure.
    """
    fig, axes = plt.subplots(1, len(fields), figsize=(4.6 * len(fields), 4.0), squeeze=False)
    for ax, fld, title in zip(axes[0], fields, titles):
        x, z = np.asarray(fld["x"], float), np.asarray(fld["z"], float)
        u, w = np.asarray(fld["u"], float), np.asarray(fld["w"], float)
        speed = np.hypot(u, w)
        mesh = ax.pcolormesh(x[0] / UM, z[:, 0] / UM, speed / UM, shading="nearest",
                             cmap="viridis")
        if np.isfinite(speed).sum() > 4 and np.nanmax(speed) > 0:
            ax.streamplot(x[0] / UM, z[:, 0] / UM, u, w, color="w", linewidth=0.6,
                          density=_streamline_density(1.0), arrowsize=0.7)
        if height is not None:
            ax.axhline(height / UM, color="w", ls="--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("z (µm)")
        ax.set_title(title, fontsize=9)
        fig.colorbar(mesh, ax=ax, shrink=0.8, label="|(u, w)| (µm/s)")
    fig.tight_layout()
    return fig


def plot_fitted_flux(frequencies, flux, stderr, *, true=None, rod=None):
    """The fitted filament's axial flux (±2 SE, delta method) against the rod's (and the truth).

    **Arguments:**
    - `frequencies`: (F,) Hz.
    - `flux`, `stderr`: (F,) m^3/s, the fitted filament's flux and its standard error.
    - `true`: optional (F,) m^3/s, the flux of the true filament (the demo's truth).
    - `rod`: optional (F,) m^3/s, the straight rod's flux.

    **Returns:** the figure.
    """
    f = np.asarray(frequencies, float)
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    se = np.nan_to_num(np.asarray(stderr, float), nan=0.0)
    ax.errorbar(f, np.asarray(flux, float) / 1e-18, yerr=2 * se / 1e-18, fmt="s", capsize=3,
                label="fitted filament (±2 SE)")
    if true is not None:
        ax.plot(f, np.asarray(true, float) / 1e-18, "o", mfc="none", mec="k", ms=9,
                label="true filament")
    if rod is not None:
        ax.plot(f, np.asarray(rod, float) / 1e-18, "^-", color="C3", label="straight rod")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.set_xlabel("field frequency f (Hz)")
    ax.set_ylabel("axial flux (µm³/s)")
    ax.set_title("pumping of the fitted filament", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
