"""Co-rotating averaging of µPIV fields and phase-locked ensemble correlation."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ._field import FLAG_MASKED, FLAG_REPLACED, FLAG_VALID, VectorField

__all__ = ["corotating_average", "ensemble_average"]


def _valid_points(field: VectorField):
    """Flattened x, y, u, v of the vectors that count: finite, flag valid or replaced."""
    x, y, u, v = (np.asarray(a, dtype=float).ravel() for a in (field.x, field.y, field.u, field.v))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(u) & np.isfinite(v)
    if field.flags is not None:
        f = np.asarray(field.flags).ravel()
        ok &= (f == FLAG_VALID) | (f == FLAG_REPLACED)
    return x[ok], y[ok], u[ok], v[ok]


def _radius_mean(points, values, nodes, radius):
    """Mean, sample std (ddof=1) and count of ``values`` within ``radius`` of each node.

    points (N, 2), values (N, k), nodes (M, 2). No Python loop over points or nodes: the pairs come
    from :meth:`scipy.spatial.cKDTree.sparse_distance_matrix` and are reduced with ``bincount``.
    Mean is NaN where the count is 0, std NaN where it is below 2.
    """
    m, k = len(nodes), values.shape[1]
    mean = np.full((m, k), np.nan)
    std = np.full((m, k), np.nan)
    if len(points) == 0 or m == 0:
        return mean, std, np.zeros(m, dtype=int)
    pairs = cKDTree(nodes).sparse_distance_matrix(cKDTree(points), radius, output_type="ndarray")
    i, j = pairs["i"].astype(np.intp), pairs["j"].astype(np.intp)
    count = np.bincount(i, minlength=m)
    has = count > 0
    for c in range(k):
        s = np.bincount(i, weights=values[j, c], minlength=m)
        mean[has, c] = s[has] / count[has]
        dev2 = np.bincount(i, weights=(values[j, c] - mean[i, c]) ** 2, minlength=m)
        two = count > 1
        std[two, c] = np.sqrt(dev2[two] / (count[two] - 1))
    return mean, std, count


def _position_moments(points, nodes, radius):
    """Centroid (M, 2) and second central moments (M, 3: xx, yy, xy) of the ``points`` within
    ``radius`` of each node (NaN where none; moments with ddof 0, so 0 for one point)."""
    x, y = points[:, 0], points[:, 1]
    mean, _, _ = _radius_mean(points, np.column_stack([x, y, x * x, y * y, x * y]), nodes,
                              radius)
    cx, cy = mean[:, 0], mean[:, 1]
    spread = np.column_stack([mean[:, 2] - cx * cx, mean[:, 3] - cy * cy, mean[:, 4] - cx * cy])
    # Round-off of E[x^2] - E[x]^2 (px-sized coordinates: ~1e-11 px^2) must not go negative.
    spread[:, :2] = np.maximum(spread[:, :2], 0.0)
    return mean[:, :2], spread


def _rotation(angle_deg):
    t = np.deg2rad(angle_deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def _check_sequence(fields, angles, centres):
    if isinstance(fields, VectorField):
        fields = [fields]
    fields = list(fields)
    if len(fields) == 0:
        raise ValueError("fields is empty: nothing to average")
    for k, f in enumerate(fields):
        if not isinstance(f, VectorField):
            raise ValueError(f"fields[{k}] is not a VectorField")
        if f.unit != "px":
            raise ValueError(f"fields[{k}] has unit {f.unit!r}; corotating_average works in 'px' "
                             "(average first, then convert with piv.to_physical)")
    n = len(fields)
    a = np.asarray(angles, dtype=float)
    c = np.asarray(centres, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"angles must have shape ({n},) to match {n} fields, got {a.shape}")
    if c.shape != (n, 2):
        raise ValueError(f"centres must have shape ({n}, 2) to match {n} fields, got {c.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(c))):
        raise ValueError("angles and centres must be finite")
    return fields, a, c


def _grid_nodes(points, grid, extent):
    if not (np.isfinite(grid) and grid > 0):
        raise ValueError(f"grid must be a positive spacing in px, got {grid!r}")
    if extent is None:
        if len(points) == 0:
            raise ValueError("no valid vectors in any field: nothing to average")
        half = np.abs(points).max(axis=0)
    else:
        half = np.broadcast_to(np.asarray(extent, dtype=float), (2,))
        if not np.all(np.isfinite(half)) or np.any(half < 0):
            raise ValueError(f"extent must be a non-negative half-width (or (hx, hy)), got {extent}")
    nx, ny = (int(np.floor(h / grid + 1e-9)) for h in half)
    xs = np.arange(-nx, nx + 1) * float(grid)
    ys = np.arange(-ny, ny + 1) * float(grid)
    return np.meshgrid(xs, ys, indexing="xy")


def _frame_means(p, vec, frame, n_frames, nodes, radius):
    """Per-frame mean (F, M, 2) and count (F, M) of the vectors within ``radius`` of each node."""
    m = len(nodes)
    sums = np.zeros((n_frames * m, 2))
    count = np.zeros(n_frames * m, dtype=int)
    if len(p):
        pairs = cKDTree(nodes).sparse_distance_matrix(cKDTree(p), radius, output_type="ndarray")
        i, j = pairs["i"].astype(np.intp), pairs["j"].astype(np.intp)
        key = frame[j] * m + i
        count = np.bincount(key, minlength=n_frames * m)
        for c in range(2):
            sums[:, c] = np.bincount(key, weights=vec[j, c], minlength=n_frames * m)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count[:, None] > 0, sums / np.maximum(count, 1)[:, None], np.nan)
    return mean.reshape(n_frames, m, 2), count.reshape(n_frames, m)


def _average_points(p, vec, grid, radius, extent, frame=None, n_frames=0):
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be positive, got {radius!r}")
    gx, gy = _grid_nodes(p, grid, extent)
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    mean, std, count = _radius_mean(p, vec, nodes, radius)
    shape = gx.shape
    with np.errstate(invalid="ignore"):
        se = std / np.sqrt(count)[:, None]
    flags = np.where(count > 0, FLAG_VALID, FLAG_MASKED).reshape(shape)
    centroid, spread = _position_moments(p, nodes, radius)
    avg = VectorField(
        x=gx, y=gy, u=mean[:, 0].reshape(shape), v=mean[:, 1].reshape(shape),
        stderr=np.stack([se[:, 0].reshape(shape), se[:, 1].reshape(shape)]),
        count=count.reshape(shape), flags=flags, unit="px",
        centroid=centroid.T.reshape((2,) + shape), spread=spread.T.reshape((3,) + shape),
    )
    if frame is None:
        return avg
    fm, fc = _frame_means(p, vec, frame, n_frames, nodes, radius)
    stack = (n_frames,) + shape
    frames = VectorField(
        x=np.broadcast_to(gx, stack).copy(), y=np.broadcast_to(gy, stack).copy(),
        u=fm[..., 0].reshape(stack), v=fm[..., 1].reshape(stack), count=fc.reshape(stack),
        flags=np.where(fc > 0, FLAG_VALID, FLAG_MASKED).reshape(stack), unit="px")
    return avg, frames


def _mask_few_frames(avg, frame_count, min_frames):
    """``avg`` with the nodes seen by fewer than ``min_frames`` frames masked."""
    few = np.sum(np.asarray(frame_count) > 0, axis=0) < min_frames
    if not few.any():
        return avg
    return avg.replace(u=np.where(few, np.nan, avg.u), v=np.where(few, np.nan, avg.v),
                       flags=np.where(few, FLAG_MASKED, avg.flags))


def _convert(avg, out_unit, pixel_size, dt, view):
    if out_unit in (None, "px"):
        return avg
    if out_unit != "m":
        raise ValueError(f"out_unit must be None, 'px' or 'm', got {out_unit!r}")
    if pixel_size is None or dt is None:
        raise ValueError("out_unit='m' needs pixel_size and dt")
    from ._physical import to_physical  # the one place that converts px -> m

    return to_physical(avg, pixel_size=pixel_size, dt=dt, view=view)


def checked_angles_and_centres(angles, centres, n, what):
    """``(angles, centres)`` as float arrays of shapes (n,) and (n, 2), finite, or a ValueError
    naming ``what`` they must match (e.g. "frame pairs", "centre lines")."""
    a = np.asarray(angles, dtype=float)
    c = np.asarray(centres, dtype=float)
    if a.shape != (n,) or c.shape != (n, 2):
        raise ValueError(f"angles must have shape ({n},) and centres ({n}, 2) to match "
                         f"{n} {what}, got {a.shape} and {c.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(c))):
        raise ValueError("angles and centres must be finite")
    return a, c


def corotating_average(fields, angles, centres, grid=16, radius=9, *, extent=None, out_unit=None,
                       pixel_size=None, dt=None, view="below", per_frame=False, min_frames=1):
    """Average µPIV fields in the frame co-rotating with the filament.

    Each frame's vectors are moved so that the frame's centre of rotation is the origin, and their
    positions *and* components are rotated by ``-angle`` so that the filament's mid-part lies along
    +x. All valid vectors (flag valid or replaced, finite) of all frames are pooled, and on a square
    grid of spacing ``grid`` px, symmetric about the origin, each node gets the mean of the pooled
    vectors within ``radius`` px (a :class:`scipy.spatial.cKDTree` neighbourhood, no loop over
    points), their count and the standard error ``std / sqrt(count)`` (NaN where count < 2).
    Neighbouring PIV vectors of one frame are correlated (overlapping windows), so this standard
    error treats neighbouring nodes as independent although they share frames; ``per_frame=True``
    also returns each frame's contribution to each node, from which :func:`inverse.fit`
    (``frames=``) measures that correlation.

    Parameters
    ----------
    fields : sequence of VectorField
        Fields in ``unit="px"`` (image coordinates, px/frame), one per frame.
    angles : array (n,)
        Filament angle of each frame, degrees in the image frame (from +x towards +y, i.e.
        clockwise as displayed), e.g. from :func:`piv.rotation_angles`.
    centres : array (n, 2)
        Centre of rotation (x, y) px of each frame, e.g. from :func:`piv.rotation_centre`.
    grid : float
        Node spacing of the output grid, px.
    radius : float
        Averaging radius, px.
    extent : float or (float, float), optional
        Half-width (or half-widths (hx, hy)) of the output grid, px; default the extent of the
        pooled vectors.
    out_unit : {None, "px", "m"}
        None / "px": the result stays in co-rotating image coordinates (px, px/frame). "m":
        converted with :func:`piv.to_physical` (needs ``pixel_size``, ``dt``, ``view``).
    pixel_size, dt, view
        Passed to :func:`piv.to_physical` when ``out_unit="m"``.
    per_frame : bool
        Also return the per-frame node values (see Returns).
    min_frames : int
        Nodes whose vectors come from fewer frames are masked (``FLAG_MASKED``, u, v NaN; the
        grid, counts and centroids are kept). At the field's edge a node is covered by the
        image in a few frames only; its value then carries the PIV's error at the image
        border in the same way in each, and its standard error and frame scatter rest on a
        few vectors (measured at 3 Hz, 8 frames: 6 such nodes took the joint fit's height
        21 % low).

    Returns
    -------
    VectorField
        On the co-rotating grid, with ``stderr`` (2, ny, nx), ``count`` and ``flags``
        (``FLAG_MASKED`` where no vector fell within ``radius``), ``centroid`` (2, ny, nx): the
        mean co-rotating position of the vectors averaged at each node (NaN where none), and
        ``spread`` (3, ny, nx): their second central moments (xx, yy, xy), px^2. The grid
        stays as it is (for plots and integrals); the value at a node is the mean flow about
        its centroid, which :func:`inverse.fit` uses as the data position (the pooled vectors
        of a few frames at nearly one orientation sit up to a disk radius off the node).
    frames : VectorField, only with ``per_frame=True``
        A stack of n fields on the same grid, arrays (n, ny, nx): ``u``, ``v`` the mean of frame
        k's vectors within ``radius`` of each node (NaN where it has none), ``count`` their
        number. The average is ``sum_k count_k u_k / sum_k count_k``. Convert it with
        :func:`piv.to_physical` exactly as the average.

    Examples
    --------
    >>> import numpy as np, piv
    >>> y, x = np.mgrid[0:64:8, 0:64:8].astype(float)
    >>> f = piv.VectorField(x=x, y=y, u=np.ones_like(x), v=np.zeros_like(x), unit="px")
    >>> avg = piv.corotating_average([f], [90.0], [(32.0, 32.0)], grid=8, radius=5)
    >>> float(np.nanmean(avg.u)).__round__(6), float(np.nanmean(avg.v)).__round__(6)
    (0.0, -1.0)
    """
    fields, a, c = _check_sequence(fields, angles, centres)
    if not (np.isfinite(min_frames) and min_frames >= 1):
        raise ValueError(f"min_frames must be >= 1, got {min_frames!r}")
    p_all, v_all, frame_all = [], [], []
    for k, (f, ang, cen) in enumerate(zip(fields, a, c)):
        x, y, u, v = _valid_points(f)
        rot = _rotation(ang)  # row vectors @ rot == R(-angle) applied
        p_all.append(np.column_stack([x - cen[0], y - cen[1]]) @ rot)
        v_all.append(np.column_stack([u, v]) @ rot)
        frame_all.append(np.full(len(x), k, dtype=np.intp))
    p, vec = np.concatenate(p_all), np.concatenate(v_all)
    if len(p) == 0:
        raise ValueError("no valid vectors in any field: nothing to average")
    if not per_frame and min_frames <= 1:
        return _convert(_average_points(p, vec, grid, radius, extent), out_unit, pixel_size, dt,
                        view)
    if not per_frame:
        avg, frames = _average_points(p, vec, grid, radius, extent, np.concatenate(frame_all),
                                      len(fields))
        return _convert(_mask_few_frames(avg, frames.count, min_frames), out_unit, pixel_size,
                        dt, view)
    avg, frames = _average_points(p, vec, grid, radius, extent, np.concatenate(frame_all),
                                  len(fields))
    avg = _mask_few_frames(avg, frames.count, min_frames)
    return (_convert(avg, out_unit, pixel_size, dt, view),
            _convert(frames, out_unit, pixel_size, dt, view))


def ensemble_average(frame_pairs, angles, centres, window=32, step=16, *, angle_tol=1.0,
                     grid=16, radius=9, extent=None, mask=True, dilation_radius=3,
                     max_masked=0.5, subpixel="gauss", **correlation_options) -> VectorField:
    """Phase-locked ensemble correlation, then co-rotating averaging across phases.

    Frames are grouped by filament angle (equal within ``angle_tol`` degrees modulo 180: one group
    per phase). Every double frame is shifted (sub-pixel, :func:`scipy.ndimage.shift`, cubic
    spline) so that its centre of rotation coincides with the mean centre of the sequence; within a
    phase the correlation planes of all its frames are *summed* before the peak search
    (:func:`piv._correlate.correlation_planes`, :func:`piv._correlate.peak_displacement`), giving
    one field per phase. Summing planes rather than vectors is what makes sparse seeding work: the
    true peak adds up coherently while the random particle pairings do not. The phase fields are
    then rotated into the co-rotating frame and averaged with :func:`corotating_average`.

    Parameters
    ----------
    frame_pairs : array (n, 2, H, W)
        Double frames.
    angles : array (n,)
        Filament angle per frame, degrees (image frame).
    centres : array (n, 2)
        Centre of rotation (x, y) px per frame.
    window, step : int
        Interrogation window size and step, px.
    angle_tol : float
        Tolerance for grouping frames into phases, degrees.
    grid, radius, extent
        As in :func:`corotating_average`.
    mask : bool
        Mask the filament (:func:`piv.filament_mask` of each shifted frame a, OR-ed over a phase).
    dilation_radius : int
        Passed to :func:`piv.filament_mask`.
    max_masked : float
        Windows whose masked fraction exceeds this are dropped (``FLAG_MASKED``).
    subpixel : str
        Peak fit, passed to ``peak_displacement``.
    **correlation_options
        Passed to ``correlation_planes`` (e.g. ``correlation=``, ``normalize=``).

    Returns
    -------
    VectorField
        Co-rotating average in px (as :func:`corotating_average`), ``count`` = number of phase
        vectors within ``radius`` of each node.

    Examples
    --------
    >>> import numpy as np, piv
    >>> nodes = np.column_stack([np.linspace(-40e-6, 40e-6, 81), np.zeros(81)])
    >>> seq = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, 1.0, 6.0, 6,
    ...                             shape=(128, 128), density=0.01, seed=0)
    >>> avg = piv.ensemble_average(seq.frames, seq.angles, seq.centres, 32, 16)
    >>> bool(np.nanmax(np.hypot(avg.u, avg.v)) < 0.5)
    True
    """
    from ._correlate import correlation_planes, peak_displacement
    from ._mask import _check_image, filament_mask

    pairs = np.asarray(frame_pairs)
    if pairs.ndim != 4 or pairs.shape[1] != 2:
        raise ValueError(f"frame_pairs must have shape (n, 2, H, W), got {pairs.shape}")
    n = pairs.shape[0]
    if n == 0:
        raise ValueError("frame_pairs is empty")
    for k in range(n):
        for j in range(2):
            _check_image(pairs[k, j], f"frame_pairs[{k}, {j}]")
    a, c = checked_angles_and_centres(angles, centres, n, "frame pairs")
    from ._angles import _circmean180, _group_angles

    groups = _group_angles(a, angle_tol)
    common = c.mean(axis=0)
    phase_fields, phase_angles = [], []
    for g in np.unique(groups):
        members = np.flatnonzero(groups == g)
        shifted, union = [], None
        for k in members:
            d = common - c[k]  # move this frame's centre onto the common one, (row, col) order
            fa = ndimage.shift(pairs[k, 0].astype(float), (d[1], d[0]), order=3, mode="nearest")
            fb = ndimage.shift(pairs[k, 1].astype(float), (d[1], d[0]), order=3, mode="nearest")
            if mask:
                m = filament_mask(fa, dilation_radius=dilation_radius)
                union = m if union is None else (union | m)
            shifted.append((fa, fb))
        summed, masked_fraction = None, None
        for fa, fb in shifted:
            xc, yc, planes, mf = correlation_planes(fa, fb, window, step, mask=union,
                                                    **correlation_options)
            planes = np.asarray(planes, dtype=float)
            summed = planes if summed is None else summed + planes
            masked_fraction = np.asarray(mf)
        dx, dy, snr = peak_displacement(summed, subpixel=subpixel)
        dx, dy = np.array(dx, dtype=float), np.array(dy, dtype=float)
        flags = np.full(dx.shape, FLAG_VALID)
        if mask and masked_fraction is not None:
            drop = np.broadcast_to(masked_fraction, dx.shape) > max_masked
            dx[drop] = np.nan
            dy[drop] = np.nan
            flags[drop] = FLAG_MASKED
        xc, yc = np.asarray(xc, dtype=float), np.asarray(yc, dtype=float)
        if xc.shape != dx.shape:
            xc, yc = np.meshgrid(xc, yc, indexing="xy")
        phase_fields.append(VectorField(x=xc, y=yc, u=dx, v=dy, flags=flags,
                                        snr=np.asarray(snr), unit="px"))
        phase_angles.append(_circmean180(a[members]))
    centres_out = np.tile(common, (len(phase_fields), 1))
    return corotating_average(phase_fields, phase_angles, centres_out, grid=grid, radius=radius,
                              extent=extent)
