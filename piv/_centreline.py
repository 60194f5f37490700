"""The filament's centre line in one image: skeleton, sub-pixel ridge, smoothing spline, tips.

Chosen by measurement over bead centres + spline: bead centres need the beads resolved (touching
beads merge at a few px per bead, a tube has none), while the skeleton of the gap-closed mask
exists for any chain. The skeleton only orders the pixels and gives a first path; the points are
then moved onto the intensity ridge (the signal's centroid across the local normal) and smoothed by
:func:`scipy.interpolate.make_splprep`. The ends are re-measured along the end tangents, where the
signal falls to half the local filament level (the half-maximum edge of the end beads).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage
from scipy.interpolate import make_lsq_spline, make_splprep
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from skimage.morphology import disk, skeletonize

from ._mask import _check_image, _check_priors, _length_reason, _segment

__all__ = ["Centreline", "centreline", "orient_centrelines"]


@dataclasses.dataclass(frozen=True)
class Centreline:
    """Centre line of the filament in one image (image coordinates, px).

    Attributes
    ----------
    points : ndarray (K, 2)
        (x, y) px from tip to tip, equally spaced in arc length; (0, 2) when not ``ok`` and
        nothing could be traced.
    length : float
        Arc length tip to tip, px (NaN when nothing could be traced).
    angle : float
        Direction of the mid-part (middle third), degrees in [0, 180) in the image frame (from +x
        towards +y), NaN when nothing could be traced.
    ok : bool
        False when the frame should not be used.
    reason : str
        Why not ("" when ok).
    polarity : str
        ``"bright"`` or ``"dark"`` (empty when no filament was found).
    bead_diameter : float
        Bead diameter (filament width) used, px.
    """

    points: np.ndarray
    length: float
    angle: float
    ok: bool
    reason: str
    polarity: str = ""
    bead_diameter: float = float("nan")

    def reversed(self) -> Centreline:
        """The same centre line from the other tip."""
        return dataclasses.replace(self, points=self.points[::-1].copy())


def _longest_path(skeleton):
    """(x, y) of the pixels of the longest geodesic path through a skeleton (8-neighbours)."""
    rows, cols = np.nonzero(skeleton)
    n = len(rows)
    if n < 2:
        return np.column_stack([cols, rows]).astype(float)
    index = -np.ones(skeleton.shape, dtype=int)
    index[rows, cols] = np.arange(n)
    padded = np.pad(index, 1, constant_values=-1)
    src, dst, wt = [], [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):  # each neighbour pair once
        nb = padded[rows + 1 + dr, cols + 1 + dc]
        has = nb >= 0
        src.append(np.flatnonzero(has))
        dst.append(nb[has])
        wt.append(np.full(has.sum(), np.hypot(dr, dc)))
    graph = coo_matrix((np.concatenate(wt), (np.concatenate(src), np.concatenate(dst))),
                       shape=(n, n)).tocsr()
    # the two ends of the longest path: farthest from any pixel, then farthest from that one
    dist = dijkstra(graph, directed=False, indices=0)
    a = int(np.argmax(np.where(np.isfinite(dist), dist, -1)))
    dist, pred = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(dist), dist, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    return np.column_stack([cols[path], rows[path]]).astype(float)


def _arc(points):
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def _resample(points, n):
    """n points equally spaced in arc length along a polyline."""
    s = _arc(points)
    u = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])])


def _smooth(points, spacing, noise):
    """Smoothing spline through ordered points, sampled every ``spacing`` px."""
    pts = points[np.r_[True, np.hypot(*np.diff(points, axis=0).T) > 1e-9]]
    if len(pts) < 4:
        return pts
    s = _arc(pts)
    spl, _ = make_splprep([pts[:, 0], pts[:, 1]], u=s / s[-1], k=3, s=len(pts) * noise**2)
    u = np.linspace(0.0, 1.0, max(int(np.ceil(s[-1] / spacing)), 4) + 1)
    return np.asarray(spl(u)).T


def _fit_line(points, spacing, knot_spacing):
    """Least-squares cubic spline through ordered points (knots every ``knot_spacing`` px of arc),
    sampled every ``spacing`` px.

    No roughness penalty: a smoothing spline shrinks the curvature of a bent filament, which
    turns the middle of an S towards its chord (0.38 deg on the test's S chain). Knots a bead
    diameter or more apart do not follow the bead-scale ripple of a chain's ridge.
    """
    pts = points[np.r_[True, np.hypot(*np.diff(points, axis=0).T) > 1e-9]]
    s = _arc(pts)
    n_inner = int(s[-1] // knot_spacing) - 1
    if len(pts) < 8 or n_inner < 0:
        return _smooth(points, spacing, 0.3)
    inner = np.linspace(0.0, s[-1], n_inner + 2)[1:-1]
    knots = np.r_[[0.0] * 4, inner, [s[-1]] * 4]
    try:
        spl = make_lsq_spline(s, pts, knots, k=3, axis=0)
    except (ValueError, np.linalg.LinAlgError):  # too few points between two knots
        return _smooth(points, spacing, 0.3)
    return spl(np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / spacing)), 4) + 1))


def _sample(img, xy):
    return ndimage.map_coordinates(img, [xy[..., 1], xy[..., 0]], order=1, mode="constant",
                                   cval=0.0)


def _tangents(points):
    t = np.gradient(points, axis=0)
    return t / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12)[:, None]


def _onto_ridge(points, weights, half_width):
    """Move each point to the weight centroid across the local normal; drop gap points."""
    normal = _tangents(points) @ np.array([[0.0, 1.0], [-1.0, 0.0]])  # tangent turned +90 deg
    offs = np.arange(-np.ceil(half_width), np.ceil(half_width) + 0.25, 0.5)
    prof = np.clip(_sample(weights, points[:, None, :] + offs[None, :, None] * normal[:, None]),
                   0.0, None)
    tot = prof.sum(axis=1)
    shift = (prof * offs).sum(axis=1) / np.maximum(tot, 1e-300)
    keep = tot > 0.3 * np.median(tot[tot > 0]) if (tot > 0).any() else tot > 0
    return (points + shift[:, None] * normal)[keep]


def _end_curvature(points, direction, span):
    """Curvature (1/px, towards the normal ``direction`` turned +90 deg) of the last ``span`` px.

    A parabola ``v = kappa u^2 / 2`` in the axes of the end (``u`` along ``direction``, behind
    the end negative), least squares.
    """
    d = points - points[-1]
    normal = np.array([-direction[1], direction[0]])
    u, v = d @ direction, d @ normal
    near = u >= -span
    if near.sum() < 4:
        return 0.0
    return float(2.0 * np.sum(v[near] * u[near] ** 2) / np.sum(u[near] ** 4))


def _tip(signal, ridge, end, direction, reach, curvature=0.0):
    """The path (m, 2) from ``end`` to where the signal along the end's continuation last falls
    below half the ridge level (the tip: its last point).

    The continuation is ``end + r direction + curvature r^2 / 2 normal``: on a bent filament a
    straight ray would leave the centre line (by 0.2 px over half a bead on the S chain's
    tips). The last crossing, not the first: ``end`` may lie in a gap before the end bead.
    ``signal`` is zero outside the filament, so nothing beyond it counts.
    """
    r = np.arange(0.0, reach, 0.1)
    normal = np.array([-direction[1], direction[0]])
    ray = end[None] + r[:, None] * direction[None] + (0.5 * curvature * r**2)[:, None] * normal
    values = _sample(signal, ray)
    half = 0.5 * max(ridge, 1e-300)
    above = np.flatnonzero(values >= half)
    if len(above) == 0:
        return end[None]
    if above[-1] == len(r) - 1:
        return ray[1:]
    j = above[-1] + 1
    frac = (values[j - 1] - half) / max(values[j - 1] - values[j], 1e-300)
    return np.vstack([ray[1:j], ray[j - 1] + frac * (ray[j] - ray[j - 1])])


def _mid_angle(points, mid_fraction=0.9):
    """Tangent direction at the middle of a centre line, degrees in [0, 180).

    In axes along the chord of the middle part, ``y = p1 x + p3 x^3 + p5 x^5`` is fitted to the
    points within ``mid_fraction`` of the half-length of the middle (odd: the filament is
    point-symmetric about it) and the axes are turned by ``atan(p1)``, twice. A straight fit of
    the middle part of an S would be tilted by its cubic, and a short fit by the kinks of a bead
    chain's polygon.
    """
    s = _arc(points)
    mid = np.abs(s - s[-1] / 2) <= mid_fraction * s[-1] / 2
    p = points[mid]
    centre = np.array([np.interp(s[-1] / 2, s, points[:, 0]),
                       np.interp(s[-1] / 2, s, points[:, 1])])
    chord = p[-1] - p[0]
    angle = np.arctan2(chord[1], chord[0])
    for _ in range(2):
        d = p - centre
        x = d[:, 0] * np.cos(angle) + d[:, 1] * np.sin(angle)
        y = -d[:, 0] * np.sin(angle) + d[:, 1] * np.cos(angle)
        half = np.abs(x).max()
        xs = x / half
        coef, *_ = np.linalg.lstsq(np.column_stack([xs, xs**3, xs**5]), y, rcond=None)
        angle += np.arctan(coef[0] / half)
    return float(np.mod(np.rad2deg(angle), 180.0))


def _trace(seg, n_points=51):
    """(points (K, 2), length, reason) of a segmentation's centre line."""
    d = seg.bead_diameter
    closed = ndimage.binary_closing(np.pad(seg.core, int(d) + 2),
                                    disk(max(1, int(np.ceil(0.5 * d)))))
    closed = ndimage.binary_fill_holes(closed)[int(d) + 2 : -int(d) - 2, int(d) + 2 : -int(d) - 2]
    path = _longest_path(skeletonize(closed | seg.core))
    if len(path) < 4 or _arc(path)[-1] < d:
        return (np.empty((0, 2)), float("nan"),
                "no filament: centre line shorter than one bead diameter")
    # the ridge of the cleaned signal: tracers on the filament's edge would pull it sideways
    weights = np.where(ndimage.binary_dilation(seg.core, disk(1)), seg.cleaned, 0.0)
    line = _smooth(path, 0.5, 0.7)
    for _ in range(2):
        ridge = _onto_ridge(line, weights, 0.6 * d)
        if len(ridge) < 4:
            break
        line = _fit_line(ridge, 0.5, 2.5 * d)
    # trim the ends (where the skeleton and the ridge are poorly defined), re-measure the tips
    s = _arc(line)
    inner = line[(s >= 0.5 * d) & (s <= s[-1] - 0.5 * d)]
    if len(inner) < 4:
        inner = line
    t = _tangents(inner)
    si = _arc(inner)
    ridge = _sample(seg.signal, inner)
    own = np.where(ndimage.binary_dilation(seg.core, disk(2)), seg.signal, 0.0)
    start = _tip(own, np.median(ridge[si <= d]), inner[0], -t[0], 1.5 * d,
                 _end_curvature(inner[::-1], -t[0], 4.0 * d))
    stop = _tip(own, np.median(ridge[si >= si[-1] - d]), inner[-1], t[-1], 1.5 * d,
                _end_curvature(inner, t[-1], 4.0 * d))
    # the tips joined to the line along their continuations (a chord would cut the bend)
    full = np.vstack([start[::-1], inner, stop])
    length = float(_arc(full)[-1])
    return _resample(full, int(n_points)), length, ""


def centreline(image, *, polarity="auto", n_beads=None, bead_diameter=None, length=None,
               length_tol=0.1, n_points=51, threshold=None, min_size=20, opening_radius=1,
               max_gap=None) -> Centreline:
    """Centre line of the filament in one image, tip to tip, sub-pixel.

    The filament is segmented by :func:`piv.segment_filament`; its gap-closed mask is skeletonised
    (:func:`skimage.morphology.skeletonize`) and the longest skeleton path orders the pixels. The
    path is moved onto the intensity ridge (signal centroid across the local normal, twice) and
    smoothed by a cubic smoothing spline; both tips are re-measured along the end tangents at the
    half-maximum edge of the end beads. A frame with no filament, two filaments, a filament at the
    border or a length that contradicts the priors comes back with ``ok=False`` and a reason, not
    an error.

    Parameters
    ----------
    image : array (H, W)
        Grey image.
    polarity, n_beads, bead_diameter, length, length_tol, threshold, min_size, opening_radius, \
max_gap
        As in :func:`piv.segment_filament`.
    n_points : int
        Number of points returned, equally spaced in arc length (>= 3).

    Returns
    -------
    Centreline

    Raises
    ------
    ValueError
        Only for bad arguments (not 2-D, NaN pixels, bad priors); a constant image is a flagged
        frame.

    Examples
    --------
    >>> import numpy as np, piv
    >>> img = np.full((48, 96), 0.05); img[22:27, 18:78] = 1.0      # 60 px long, 5 px wide
    >>> cl = piv.centreline(img)
    >>> cl.ok, round(cl.length), round(cl.angle) % 180, cl.points.shape
    (True, 60, 0, (51, 2))
    """
    img = _check_image(image, allow_constant=True)
    _check_priors(polarity, n_beads, bead_diameter, length, length_tol, max_gap)
    if int(n_points) < 3:
        raise ValueError(f"n_points must be >= 3, got {n_points!r}")
    nothing = np.empty((0, 2)), float("nan"), float("nan")
    if np.ptp(img) == 0:
        return Centreline(*nothing, False, "constant image: no filament")
    try:
        seg = _segment(img, polarity, bead_diameter, threshold, min_size, opening_radius,
                       max_gap)
    except ValueError as err:
        return Centreline(*nothing, False, str(err))
    return _centreline_of(seg, n_beads, bead_diameter, length, length_tol, n_points)


def _centreline_of(seg, n_beads=None, bead_diameter=None, length=None, length_tol=0.1,
                   n_points=51):
    """Centreline of a segmentation, flagged by the segmentation's and the length's reasons."""
    points, arc, why = _trace(seg, n_points)
    if why:
        nan = float("nan")
        return Centreline(np.empty((0, 2)), nan, nan, False, seg.reason or why, seg.polarity,
                          seg.bead_diameter)
    why = seg.reason or _length_reason(arc, n_beads, bead_diameter, length, length_tol)
    return Centreline(points, arc, _mid_angle(points), not why, why, seg.polarity,
                      seg.bead_diameter)


def orient_centrelines(centrelines, angles=None):
    """The same centre lines, each run in a direction consistent along the sequence.

    With ``angles`` (degrees, image frame, e.g. :func:`piv.rotation_angles`) each line is run so
    that, turned into the co-rotating frame (by ``-angle``), it goes from -x to +x: the convention
    of :func:`piv.corotating_shape`. Without, each line is run so that its tip-to-tip vector points
    within 90 degrees of the previous usable line's (for rotations of less than 90 degrees per
    frame). Lines with no points are kept as they are.

    Parameters
    ----------
    centrelines : sequence of Centreline
    angles : array (n,), optional

    Returns
    -------
    list of Centreline
    """
    lines = list(centrelines)
    if angles is not None:
        a = np.asarray(angles, dtype=float)
        if a.shape != (len(lines),) or not np.all(np.isfinite(a)):
            raise ValueError(f"angles must be a finite array of shape ({len(lines)},), "
                             f"got {a.shape}")
    out, previous = [], None
    for k, cl in enumerate(lines):
        if not isinstance(cl, Centreline):
            raise ValueError(f"centrelines[{k}] is not a piv.Centreline")
        if len(cl.points) < 2:
            out.append(cl)
            continue
        chord = cl.points[-1] - cl.points[0]
        if angles is not None:
            t = np.deg2rad(a[k])
            flip = chord @ np.array([np.cos(t), np.sin(t)]) < 0
        else:
            flip = previous is not None and chord @ previous < 0
        cl = cl.reversed() if flip else cl
        previous = cl.points[-1] - cl.points[0]
        out.append(cl)
    return out
