"""The measured filament shape: centre lines averaged in the co-rotating frame."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._physical import _check as _check_mapping

__all__ = ["CorotatingShape", "corotating_shape", "points_to_physical"]


@dataclasses.dataclass(frozen=True)
class CorotatingShape:
    """Mean centre line in the co-rotating frame, with standard errors.

    Attributes
    ----------
    points : ndarray (K, 2)
        Mean (x, y) of the centre lines at K equally spaced fractions of their arc length, from
        the tip at -x to the tip at +x; px (co-rotating image axes) or m (physical frame).
    stderr : ndarray (K, 2)
        Standard error of each coordinate, same unit: the square root of the diagonal of
        ``covariance`` (the frame-to-frame scatter and the errors all frames share).
    length, length_stderr : float
        Mean tip-to-tip length and its standard error (frame-to-frame scatter and ``scale_sd``),
        same unit.
    count : int
        Number of centre lines averaged.
    used : bool ndarray (n,)
        Which of the given centre lines were used (``ok`` ones).
    unit : str
        ``"px"`` or ``"m"``.
    covariance : ndarray (2K, 2K)
        Covariance of the points flattened as ``(x0, y0, x1, y1, ...)``, unit squared: the
        scatter (diagonal), the shared angle error (a rigid turn: fully correlated), the shared
        length error (a stretch), the shared shift and the centre-line error (diagonal).
    scatter_stderr : ndarray (K, 2)
        The frame-to-frame part of ``stderr`` alone (sample std / sqrt(count)).
    """

    points: np.ndarray
    stderr: np.ndarray
    length: float
    length_stderr: float
    count: int
    used: np.ndarray
    unit: str
    covariance: np.ndarray | None = None
    scatter_stderr: np.ndarray | None = None


# Errors shared by all frames, measured on synthetic bead chains with known truth
# (tests/test_piv_beads.py: S-shaped chains of 12 beads of 8 px, 100 px long, 0.03 ppp tracers,
# 8 stuck to the chain, 2 % noise, 6 frames at 6 orientations; seeds 0-23): the error of each
# seed's mean line decomposed by least squares into a rigid turn (rms 0.073 deg, max 0.18: the
# absolute angle of piv.rotation_angles, rms 0.097 deg, partly shared by the centre lines), a
# stretch (rms 0.08 %), a shift (rms 0.04 px along the line, 0.01 across: the tips, and the
# rotation_centre error of 0.008 px rms) and what is left per coordinate (rms 0.029 px; up to
# 0.1 px at the tips' first points).
ANGLE_SD_DEG = 0.08
SCALE_SD = 0.001
CENTRE_SD_PX = 0.03
LINE_SD_PX = 0.03


def _shared_covariance(points, angle_sd, centre_sd, line_sd, scale_sd=0.0):
    """Covariance (2K, 2K) px^2 of the errors shared by all frames, at co-rotating points.

    An angle error ``da`` (rad) turns every point: ``d(x, y) = da (-y, x)``; a relative length
    error ``e`` stretches the line: ``d(x, y) = e (x, y)``; a centre error moves every point by
    the same ``(dx, dy)``; the centre-line error is independent per coordinate.
    """
    turn = np.column_stack([-points[:, 1], points[:, 0]]).ravel()
    stretch = points.ravel()
    shift_x = np.tile([1.0, 0.0], len(points))
    shift_y = np.tile([0.0, 1.0], len(points))
    return (np.deg2rad(angle_sd) ** 2 * np.outer(turn, turn)
            + scale_sd**2 * np.outer(stretch, stretch)
            + centre_sd**2 * (np.outer(shift_x, shift_x) + np.outer(shift_y, shift_y))
            + line_sd**2 * np.eye(turn.size))


def points_to_physical(points, pixel_size, view="below", origin=(0.0, 0.0)):
    """Image points (K, 2) px to physical (X, Y) metres, as :func:`piv.to_physical` does fields.

    ``X = (x - x0) * pixel_size``; ``Y = +(y - y0) * pixel_size`` for ``view="below"`` (mirrored
    image), ``-(y - y0) * pixel_size`` for ``"above"``.

    Examples
    --------
    >>> import piv
    >>> piv.points_to_physical([[10.0, 20.0]], 1e-6, view="above").round(12).tolist()
    [[1e-05, -2e-05]]
    """
    s, _, sign, (x0, y0) = _check_mapping(pixel_size, 1.0, view, origin)
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (K, 2), got {p.shape}")
    return np.column_stack([(p[:, 0] - x0) * s, sign * (p[:, 1] - y0) * s])


def corotating_shape(centrelines, angles, centres, *, n_points=None, out_unit=None,
                     pixel_size=None, view="below", angle_sd=ANGLE_SD_DEG,
                     scale_sd=SCALE_SD, centre_sd=CENTRE_SD_PX,
                     line_sd=LINE_SD_PX) -> CorotatingShape:
    """Average centre lines in the frame co-rotating with the filament.

    Each usable centre line (``ok``) is moved so that its frame's centre of rotation is the origin
    and turned by ``-angle`` (the convention of :func:`piv.corotating_average`: the filament's
    mid-part along +x), run from -x to +x, and resampled at ``n_points`` equally spaced fractions
    of its own arc length; the points at the same fraction are averaged over the frames.

    The standard errors add to the frame-to-frame scatter the errors that all frames share and
    that no averaging removes: the absolute angle (one offset for the sequence: a rigid turn of
    the mean line, ``angle_sd``), the length (a stretch, ``scale_sd``), the centre (a shift,
    ``centre_sd``) and the centre line's own error at each point (``line_sd``). Their defaults
    were measured on synthetic bead chains with known truth (see ``ANGLE_SD_DEG`` in this module
    and the README); set them for other images. ``covariance`` keeps the correlations (the turn
    and the stretch are fully correlated).

    Parameters
    ----------
    centrelines : sequence of piv.Centreline or of (K, 2) arrays
        One per frame, e.g. ``[piv.centreline(f) for f in frames]``; those with ``ok=False`` are
        skipped (arrays of points, tip to tip, px, count as usable).
    angles : array (n,)
        Filament angle of each frame, degrees in the image frame (:func:`piv.rotation_angles`).
    centres : array (n, 2)
        Centre of rotation (x, y) px of each frame (:func:`piv.rotation_centre`).
    n_points : int, optional
        Points of the mean line; default the first usable centre line's.
    out_unit : {None, "px", "m"}
        "m": converted with :func:`points_to_physical` (needs ``pixel_size`` and ``view``).
    pixel_size : float, optional
        Metres per pixel, for ``out_unit="m"``.
    view : {"below", "above"}
        As in :func:`piv.to_physical`.
    angle_sd : float
        Standard deviation of the angle error common to all frames, degrees.
    scale_sd : float
        Standard deviation of the relative length error common to all frames.
    centre_sd : float
        Standard deviation of the shift common to all frames, px (each coordinate).
    line_sd : float
        Standard deviation of a centre line's own error at each point, px (each coordinate;
        not averaged down over frames: it is the same bias in every frame).

    Returns
    -------
    CorotatingShape

    Raises
    ------
    ValueError
        For mismatched shapes, non-finite angles or centres, or fewer than two usable centre
        lines (no standard error).
    """
    # Here, not at the top: reading a shape file (CorotatingShape, as `jaxfil fit` does) should
    # not load the image code (scikit-image) and the averaging (scipy.spatial, scipy.ndimage).
    from ._average import checked_angles_and_centres
    from ._centreline import Centreline, _resample

    for name, val in dict(angle_sd=angle_sd, scale_sd=scale_sd, centre_sd=centre_sd,
                          line_sd=line_sd).items():
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {val!r}")
    lines = list(centrelines)
    n = len(lines)
    a, c = checked_angles_and_centres(angles, centres, n, "centre lines")
    for k, cl in enumerate(lines):
        if not isinstance(cl, Centreline):  # a (K, 2) array of points: a usable line
            p = np.asarray(cl, dtype=float)
            if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
                raise ValueError(f"centrelines[{k}] is neither a piv.Centreline nor a finite "
                                 f"(K, 2) array of points, got shape {p.shape}")
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
            lines[k] = Centreline(p, float(s[-1]), float("nan"), True, "")
    used = np.array([cl.ok and len(cl.points) >= 2 for cl in lines], dtype=bool)
    if used.sum() < 2:
        raise ValueError(f"only {int(used.sum())} usable centre line(s) of {n}: at least two "
                         "are needed for a mean with a standard error")
    k_pts = len(lines[int(np.flatnonzero(used)[0])].points) if n_points is None else int(n_points)
    if k_pts < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points!r}")
    stack, lengths = [], []
    for k in np.flatnonzero(used):
        t = np.deg2rad(a[k])
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        q = (lines[k].points - c[k]) @ rot  # row vectors @ rot == R(-angle) applied
        if q[-1, 0] < q[0, 0]:
            q = q[::-1]
        stack.append(_resample(q, k_pts))
        lengths.append(lines[k].length)
    stack, lengths = np.stack(stack), np.asarray(lengths)
    m = len(stack)
    mean, scatter = stack.mean(axis=0), stack.std(axis=0, ddof=1) / np.sqrt(m)
    cov = (_shared_covariance(mean, angle_sd, centre_sd, line_sd, scale_sd)
           + np.diag(scatter.ravel() ** 2))
    se = np.sqrt(np.diag(cov)).reshape(mean.shape)
    length = float(lengths.mean())
    length_se = float(np.hypot(lengths.std(ddof=1) / np.sqrt(m), scale_sd * length))
    if out_unit in (None, "px"):
        return CorotatingShape(mean, se, length, length_se, m, used, "px", cov, scatter)
    if out_unit != "m":
        raise ValueError(f"out_unit must be None, 'px' or 'm', got {out_unit!r}")
    if pixel_size is None:
        raise ValueError("out_unit='m' needs pixel_size (metres per pixel)")
    s, _, sign, _ = _check_mapping(pixel_size, 1.0, view, (0.0, 0.0))
    flip = np.tile([1.0, sign], len(mean))  # the physical y is +-(image y)
    return CorotatingShape(points_to_physical(mean, pixel_size, view), se * s, length * s,
                           length_se * s, m, used, "m", cov * s**2 * np.outer(flip, flip),
                           scatter * s)
