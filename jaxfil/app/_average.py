"""The average stage (``jaxfil average``): co-rotating average of the PIV fields, conversion to
metres and m/s, circulation and flux on circles, each node's distance to the filament.

Its file: ``/average`` (m) and ``/average_px`` (:func:`piv.save`'s layout), ``/integrals`` and
``/filament`` (:data:`SCHEMA`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

import piv
from jaxfil.io import write_hdf5

from ._shared import Group, PivSettings, group_content, read_average_shape, read_hdf5, required

__all__ = ["SCHEMA", "average_stage", "write_average", "read_average", "read_average_shape",
           "default_radii", "average_phase_lag", "write_phase_lag"]

#: The layout of an ``average_<f>Hz.h5``.
SCHEMA = {
    "average": Group({"x": "m", "y": "m", "u": "m/s", "v": "m/s", "stderr": "m/s", "count": "1",
                      "centroid": "m", "spread": "m^2"},
                     required=("x", "y", "u", "v"),
                     meaning="co-rotating average, centre of rotation at the origin, mid-part "
                             "along +x; centroid (2, ny, nx): mean position of the vectors "
                             "averaged at each node (the fit's data positions), spread (3, ny, "
                             "nx): their second central moments xx, yy, xy"),
    "average_px": Group({"x": "px", "y": "px", "u": "px/frame", "v": "px/frame"}, optional=True,
                        meaning="the same average in image units"),
    "integrals": Group({"radii": "m", "circulation": "m^2/s", "flux": "m^2/s"}, optional=True,
                       meaning="line integrals on circles about the centre of rotation"),
    "filament": Group({"distance": "m"}, optional=True,
                      meaning="each /average node's distance to the filament's footprint"),
    "frames": Group({"x": "m", "y": "m", "u": "m/s", "v": "m/s", "count": "1"}, optional=True,
                    meaning="each frame's contribution to each node (n_frames, ny, nx), for the "
                            "correlation-aware standard errors of the fit"),
    "shape": Group({"points": "m", "stderr": "m", "length": "m", "length_stderr": "m",
                    "count": "1", "covariance": "m^2", "scatter_stderr": "m", "used": "1"},
                   optional=True,
                   meaning="the measured centre line, averaged in the co-rotating frame "
                           "(piv.corotating_shape), tip at -x to tip at +x; covariance (2K, 2K) "
                           "of the points flattened as (x0, y0, x1, y1, ...)"),
}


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
                  length=None, footprint=None, centrelines=None,
                  field_phase=None, start_phase=None, times=None, exposure=0.0,
                  angle_accuracy=0.0):
    """Co-rotating average of PIV fields, in metres, and its line integrals.

    **Arguments:**
    - `fields`, `angles`, `centres`: from :func:`piv_stage`.
    - `pixel_size` (m), `dt` (s), `view`: the imaging, for :func:`piv.to_physical`.
    - `frequency`: the field frequency (Hz), when known. A PIV vector is the mean velocity over
      the inter-frame time, during which the filament turns by 360 f dt degrees; its orientation
      at mid-exposure, the frame-a angle plus half that turn, is the one the vectors are rotated
      by (without it the averaged field is turned by 180 f dt degrees against the filament).
    - `settings`: averaging grid and radius (px). Nodes seen by fewer than half the frames
      (the field's edge) are masked (``piv.corotating_average(..., min_frames=)``).
    - `extent`: half-width of the averaging grid (px); default that of the data.
    - `radii`: circle radii (m) for :func:`piv.line_integrals`; None: :func:`default_radii`
      within the field when `length` (m) is given, else none.
    - `length`: filament length L (m), for the default radii.
    - `footprint`: (M, 2) co-rotating pixel positions of the filament (from :func:`piv_stage`);
      gives each node's distance to the filament.
    - `centrelines`: (n, K, 2) px, each frame's centre line (from :func:`piv_stage`); gives the
      measured shape (:func:`piv.corotating_shape`, m) as ``shape``.
    - `field_phase` (rad, one per frame: the field's direction at frame a's mid-exposure,
      physical frame), or `start_phase` (rad, at t = 0) with `frequency` and `times` (s, frame a's
      start), `exposure` (s): the recorded field phase; gives the phase lag
      (:func:`average_phase_lag`) as ``phase_lag``, with `angle_accuracy` (deg) added;
      ``jaxfil fit`` reads it back (:func:`read_phase_lag`) and fits it.

    **Returns:** dict with ``average_px``, ``average`` (m, m/s, co-rotating frame with the centre of
    rotation at the origin and the mid-part along +x), ``frames`` (the per-frame stack of
    ``piv.corotating_average(..., per_frame=True)`` in m, for ``inverse.fit(frames=...)``),
    with radii ``radii``, ``circulation``,
    ``flux`` (m^2/s), and with a footprint ``distance`` (m, per node, to the nearest filament
    pixel).
    """
    import piv

    angles = np.asarray(angles, float)
    frame_a_angles = angles  # the centre lines are measured on frame a
    if frequency is not None and np.isfinite(frequency):
        # A counter-clockwise turn (seen from +z) is a growing image angle in the mirrored view
        # from below, a shrinking one from above.
        sense = 1.0 if view == "below" else -1.0
        angles = angles + sense * 0.5 * 360.0 * float(frequency) * float(dt)
    avg_px, frames_px = piv.corotating_average(fields, angles, centres, grid=settings.grid,
                                               radius=settings.radius, extent=extent,
                                               per_frame=True,
                                               min_frames=max(1, (len(fields) + 1) // 2))
    avg = piv.to_physical(avg_px, pixel_size=pixel_size, dt=dt, view=view)
    frames = piv.to_physical(frames_px, pixel_size=pixel_size, dt=dt, view=view)
    out = {"average_px": avg_px, "average": avg, "frames": frames}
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
        nodes = np.column_stack([np.ravel(avg_px.x), np.ravel(avg_px.y)])
        d, _ = cKDTree(np.asarray(footprint, float)).query(nodes)
        out["distance"] = d.reshape(avg_px.shape) * pixel_size
    if centrelines is not None and len(centrelines) >= 2:
        out["shape"] = piv.corotating_shape(list(np.asarray(centrelines, float)), frame_a_angles,
                                            centres, out_unit="m", pixel_size=pixel_size,
                                            view=view)
    if field_phase is not None or start_phase is not None:
        out["phase_lag"] = average_phase_lag(
            frame_a_angles, field_phase=field_phase, start_phase=start_phase,
            frequency=frequency, times=times, exposure=exposure, view=view,
            angle_accuracy=angle_accuracy)
        out["phase_lag_angle_accuracy"] = float(angle_accuracy)
    return out


def write_average(path, result, params):
    """``/average`` (m), ``/average_px``, ``/integrals`` and ``/filament`` (:data:`SCHEMA`)."""
    stages = {"average": result["average"], "average_px": result["average_px"]}
    if result.get("frames") is not None:
        stages["frames"] = result["frames"]
    piv.save(path, stages, params=params)
    if "radii" in result:
        integrals = group_content(
            SCHEMA, "integrals", {k: result[k] for k in ("radii", "circulation", "flux")},
            attrs={"sense": "circulation counter-clockwise seen from +z; flux outward"})
        write_hdf5(path, {"integrals": integrals}, mode="update")
    if "distance" in result:
        meaning = ("distance of each /average node to the filament's co-rotating footprint "
                   "(masked pixels of all frames)")
        near = group_content(SCHEMA, "filament", {"distance": result["distance"]},
                             attrs={"meaning": meaning})
        write_hdf5(path, {"filament": near}, mode="update")
    if "shape" in result:
        sh = result["shape"]
        # the covariance keeps the errors all frames share (a turn anti-correlates the two
        # ends), which the per-coordinate stderr alone loses
        shape = group_content(SCHEMA, "shape", {
            "points": sh.points, "stderr": sh.stderr, "length": np.float64(sh.length),
            "length_stderr": np.float64(sh.length_stderr), "count": np.int64(sh.count),
            "covariance": sh.covariance, "scatter_stderr": sh.scatter_stderr,
            "used": None if sh.used is None else np.asarray(sh.used, np.int8)})
        write_hdf5(path, {"shape": shape}, mode="update")
    if result.get("phase_lag") is not None:
        write_phase_lag(path, result["phase_lag"], result.get("phase_lag_angle_accuracy"))
    return path


def read_average(path):
    """``(average, info, params)`` of an average file: the field in metres, ``info`` with the
    ``integrals`` group (or None), the nodes' ``distance`` to the filament (m, or None) and the
    per-frame stack ``frames`` (or None, in files written before it existed)."""
    groups, params = read_hdf5(path, required=required(SCHEMA))
    avg = piv.load(path, group="average")
    if avg.unit != "m":
        raise ValueError(f"{path}: /average is in {avg.unit!r}; expected metres")
    info = {"integrals": groups.get("integrals"),
            "distance": groups["filament"]["distance"] if "filament" in groups else None,
            "frames": piv.load(path, group="frames") if "frames" in groups else None}
    return avg, info, params


# ------------------------------------------------------------------------------ the phase lag
SCHEMA["phase_lag"] = Group(
    {"value": "rad", "stderr": "rad", "per_frame": "rad", "n_frames": "1"}, optional=True,
    meaning="the field's lead over the filament's mid-part (piv.phase_lag: counter-clockwise "
            "positive seen from +z, as SteadyState.phase_lag), from the frame-a angles and the "
            "recorded field phase; stderr includes the systematic angle accuracy (attrs: "
            "angle_accuracy, deg)")


def average_phase_lag(angles, *, field_phase=None, start_phase=None, frequency=None, times=None,
                      exposure=0.0, view="below", angle_accuracy=0.0):
    """The phase lag of an averaged sequence (:func:`piv.phase_lag`) from its frame angles and
    the recorded field phase, with its standard error.

    **Arguments:**
    - `angles`: (n,) image angles of frame a (deg, :func:`piv.rotation_angles`), the same the
      co-rotating average used before its mid-exposure correction.
    - `field_phase`: (n,) the field's direction at each frame a (rad, physical frame); or
      `start_phase` (rad, at t = 0), `frequency` (Hz) and `times` (n,) (s, frame a's start), the
      field then taken at ``times + exposure / 2``.
    - `view`: as in :func:`piv.to_physical`; `angle_accuracy`: systematic error (deg) of the
      absolute filament angle, added in quadrature.

    **Returns:** :class:`piv.PhaseLag` (value, stderr, per_frame in rad).
    """
    if field_phase is not None:
        return piv.phase_lag(angles, np.asarray(field_phase, float), view=view,
                             angle_accuracy=angle_accuracy)
    return piv.phase_lag(angles, start_phase=start_phase, frequency=frequency, times=times,
                         exposure=exposure, view=view, angle_accuracy=angle_accuracy)


def write_phase_lag(path, lag, angle_accuracy=None):
    """Add the ``phase_lag`` group (:data:`SCHEMA`) of a :class:`piv.PhaseLag` to a file."""
    attrs = {"convention": "field angle minus filament angle, counter-clockwise positive seen "
                           "from +z (SteadyState.phase_lag)"}
    if angle_accuracy is not None:
        attrs["angle_accuracy"] = float(angle_accuracy)
    group = group_content(SCHEMA, "phase_lag", {
        "value": np.float64(lag.value), "stderr": np.float64(lag.stderr),
        "per_frame": np.asarray(lag.per_frame, float), "n_frames": np.int64(lag.n_frames)},
        attrs=attrs)
    return write_hdf5(path, {"phase_lag": group}, mode="update")

