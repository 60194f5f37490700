"""The measured filament shape as data: signed distances of measured centre-line points to the
model's centre line, in units of their standard errors.

A measured co-rotating centre line (:func:`piv.corotating_shape` in metres, or any
``(points, stderr)``) is a set of points at equal fractions of the *measured* arc length. Where a
point lies along the line depends on where the segmentation put the tips (the measured length is
biased by the bead ends and the image's blur), so the points are not compared with the model's at
the same arc fraction: each residual is the signed distance of a measured point to the model's
centre line (the polyline of :attr:`jaxfil.SteadyState.nodes`), which only the shape across the
line determines.

The distance is to the nearest segment of the polyline, the two end segments extended as rays (a
measured tip a little beyond the model's must not be pulled back along the line: the length is
not a fit parameter). That function is continuous everywhere and smooth except where the nearest
segment changes: on the bisector of an inner corner it has a kink of relative size of the turning
angle between two segments (~0.01 rad at N = 80) times the distance (the data lie within a few
standard errors of the line), and outside a corner, where the nearest point is the vertex, it is
continuously differentiable. So it is differentiable almost everywhere, and forward-mode
Jacobians and gradients are those of the active segment; a smooth spline projection would cost a
Newton solve per point for a difference far below the data's errors.

Host-side validation (:func:`shape_arrays`) runs once per fit; :func:`shape_distances` is pure JAX.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import piv

# A co-rotating centre line farther than this from the centre of rotation is not in metres (a
# filament is tens of µm long; in px the same numbers are 10^6 times larger).
_MAX_EXTENT = 1e-3  # m


def _one_shape(item, what: str):
    """``(points (M, 2), sigma (M, 2))`` in metres from a CorotatingShape or a pair."""
    if isinstance(item, piv.CorotatingShape):
        if item.unit != "m":
            raise ValueError(f"{what} has unit {item.unit!r}; the fit needs metres in the "
                             "co-rotating frame: piv.corotating_shape(..., out_unit='m', "
                             "pixel_size=..., view=...)")
        points, stderr = item.points, item.stderr
    else:
        try:
            points, stderr = item
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be a piv.CorotatingShape in metres, a pair "
                             f"(points (K, 2) m, stderr (K,) or (K, 2) m) or None, got "
                             f"{type(item).__name__}") from None
    points = np.asarray(points, dtype=float)
    stderr = np.asarray(stderr, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 1:
        raise ValueError(f"{what}: points must have shape (K, 2) (m), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{what}: points must be finite (m); non-finite at point(s) "
                         f"{np.flatnonzero(~np.all(np.isfinite(points), axis=1)).tolist()}")
    if np.abs(points).max() > _MAX_EXTENT:
        raise ValueError(f"{what}: points reach {np.abs(points).max():.3g} from the centre of "
                         f"rotation: they must be in metres (co-rotating frame), not px")
    if stderr.shape == (len(points),):
        stderr = np.repeat(stderr[:, None], 2, axis=1)
    if stderr.shape != points.shape:
        raise ValueError(f"{what}: stderr must have shape ({len(points)},) or ({len(points)}, 2) "
                         f"(m), one per point or per coordinate, got {stderr.shape}")
    bad = ~np.all(np.isfinite(stderr) & (stderr > 0), axis=1)
    if bad.any():
        raise ValueError(f"{what}: stderr must be positive and finite (m); not at point(s) "
                         f"{np.flatnonzero(bad).tolist()} (drop those points, or give their "
                         "standard errors)")
    return points, stderr


def shape_arrays(shapes, k: int):
    """Padded arrays of the measured shapes of K averaged fields.

    **Arguments:**
    - `shapes`: None, one :class:`piv.CorotatingShape` (for K = 1), or a list of K entries, each
      a :class:`piv.CorotatingShape` in metres, a pair ``(points (M, 2), stderr (M,) or (M, 2))``
      in metres in the co-rotating frame, or None (no shape for that field).
    - `k`: number of averaged fields.

    **Returns:** ``(points (K, M, 2), sigma (K, M, 2), mask (K, M), counts (K,))``, M the largest
    number of points (1 without any shape); padded points sit at the origin with sigma 1 and
    mask False. Raises ``ValueError`` naming the entry for bad input.
    """
    if shapes is None:
        items = [None] * k
    elif isinstance(shapes, piv.CorotatingShape):
        items = [shapes]
    elif isinstance(shapes, (list, tuple)):
        items = list(shapes)
    else:
        raise ValueError(f"shapes must be None or a list with one entry per averaged field, got "
                         f"{type(shapes).__name__}")
    if len(items) != k:
        raise ValueError(f"shapes has {len(items)} entries for {k} averaged fields (avgs): give "
                         "one piv.CorotatingShape (m) or (points, stderr) pair, or None, per "
                         "averaged field")
    parsed = [None if item is None else _one_shape(item, f"shapes[{i}]")
              for i, item in enumerate(items)]
    m = max([1] + [len(p[0]) for p in parsed if p is not None])
    points, sigma = np.zeros((k, m, 2)), np.ones((k, m, 2))
    mask = np.zeros((k, m), dtype=bool)
    counts = np.zeros(k, dtype=int)
    for i, p in enumerate(parsed):
        if p is None:
            continue
        n = len(p[0])
        points[i, :n], sigma[i, :n], mask[i, :n], counts[i] = p[0], p[1], True, n
    return points, sigma, mask, counts


def shape_distances(points, sigma, line):
    """Signed distances of measured points to a model centre line, and their standard errors.

    **Arguments:**
    - `points`: (M, 2) measured points (m).
    - `sigma`: (M, 2) standard errors of their x and y (m).
    - `line`: (n, 2) the model's centre line (m), in order along the filament, in the data's
      frame.

    **Returns:** ``(distance (M,), sigma_n (M,))``: the distance to the nearest segment (the end
    segments extended as rays; module docstring), positive on the left of the line's direction,
    and the standard error of the point along that segment's normal n,
    ``sqrt((n_x sigma_x)^2 + (n_y sigma_y)^2)`` (the along-line error does not enter).
    """
    a, seg = line[:-1], line[1:] - line[:-1]
    n_seg = seg.shape[0]
    length2 = jnp.sum(seg**2, axis=-1)
    rel = points[:, None, :] - a[None]  # (M, S, 2)
    t = jnp.sum(rel * seg[None], axis=-1) / length2
    idx = jnp.arange(n_seg)
    t_clip = jnp.clip(t, jnp.where(idx == 0, -jnp.inf, 0.0),
                      jnp.where(idx == n_seg - 1, jnp.inf, 1.0))
    gap = rel - t_clip[..., None] * seg[None]
    nearest = jnp.argmin(jnp.sum(gap**2, axis=-1), axis=1)  # piecewise constant in the inputs
    pick = lambda x: jnp.take_along_axis(  # noqa: E731
        x, nearest.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]
    seg_k = seg[nearest]
    tangent = seg_k / jnp.sqrt(length2[nearest])[:, None]
    normal = jnp.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    rel_k, t_k, gap_k = pick(rel), pick(t), pick(gap)
    across = jnp.sum(rel_k * normal, axis=-1)  # distance to the segment's line
    # Past a vertex (t clipped) the nearest point is the vertex, at a positive distance (t is
    # strictly outside the segment there); the inner where keeps sqrt's derivative finite.
    clipped = t_k != pick(t_clip)
    r2 = jnp.where(clipped, jnp.sum(gap_k**2, axis=-1), 1.0)
    distance = jnp.where(clipped, jnp.sign(across) * jnp.sqrt(r2), across)
    sigma_n = jnp.sqrt(jnp.sum((normal * sigma) ** 2, axis=-1))
    return distance, sigma_n


def shape_residuals(points, sigma, mask, line):
    """(M,) normalised residuals ``distance / sigma_n`` (:func:`shape_distances`), 0 where
    ``mask`` is False, and the (M,) signed distances (m)."""
    distance, sigma_n = shape_distances(points, sigma, line)
    return jnp.where(mask, distance / sigma_n, 0.0), jnp.where(mask, distance, 0.0)
