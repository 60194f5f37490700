"""The PIV observation window: the model velocity averaged over the area a vector stands for.

A PIV vector is the mean displacement of the tracers in its interrogation window (a square of
side ``window``), and the co-rotating average of :func:`piv.corotating_average` is the mean of
the vectors within ``averaging_radius`` of a node; both were evaluated at a point by the plain
model. Where the flow varies on the scale of the window (within a few heights h of the
filament, and h is ~3 um at 1 Hz against a 15.6 um window) the point value is biased: the fit
then moves h and M to make up for it.

The observation model here is the mean of the model velocity over a square centred on the data
point, by a tensor-product Gauss-Legendre rule of static order. The square's side is
``sqrt(window**2 + 3 averaging_radius**2)``: a square of side w has the second moment w^2 / 12
in every direction whatever its orientation (so the PIV window, square in the image, which turns
against the co-rotating frame from frame to frame, is represented), and a disk of radius R has
R^2 / 4; the convolution of the two has the sum, which this one square matches, so the
remaining error is of fourth order in the window size.

When the averaged field carries each node's centroid and the second moments of its vectors'
positions (``VectorField.centroid``, ``.spread`` from :func:`piv.corotating_average`), the data
point is the centroid and the disk's uniform R^2 / 4 is replaced by the measured moments C: the
square becomes, per node, the parallelogram ``S [-1/2, 1/2]^2`` with the symmetric
``S = sqrt(window^2 I + 12 C)``, whose second moments ``S S^T / 12 = window^2 / 12 I + C`` are
those of the PIV window convolved with the node's actual vector positions
(:func:`point_windows`). At nearly one orientation per rotation (3 Hz, 6.1 Hz camera) a node
has the same 1-4 vectors in every frame, up to a disk radius off the node, so the disk's
uniform moments do not describe them.
"""

from __future__ import annotations

import numpy as np


def effective_window(window, averaging_radius=0.0):
    """Side (m) of the square whose second moment equals that of the PIV window convolved with
    the averaging disk.

    **Arguments:**
    - `window`: side of the PIV interrogation window (m), 0 for none.
    - `averaging_radius`: radius of the co-rotating averaging disk (m), 0 for none.

    **Returns:** ``sqrt(window**2 + 3 averaging_radius**2)`` (m), same shape as the inputs.
    """
    window = np.asarray(window, dtype=float)
    averaging_radius = np.asarray(averaging_radius, dtype=float)
    return np.sqrt(window**2 + 3.0 * averaging_radius**2)


def window_rule(order: int):
    """Tensor-product Gauss-Legendre rule on the unit square [-1/2, 1/2]^2.

    **Arguments:**
    - `order`: nodes per side (static; >= 1).

    **Returns:** ``(offsets, weights)``: (order^2, 2) nodes (units of the square's side) and
    (order^2,) weights summing to 1 (numpy, so they are constants under jit).
    """
    x, w = np.polynomial.legendre.leggauss(int(order))
    gx, gy = np.meshgrid(0.5 * x, 0.5 * x, indexing="xy")
    return np.column_stack([gx.ravel(), gy.ravel()]), np.outer(0.5 * w, 0.5 * w).ravel()


def window_points(points, side, order: int):
    """The rule's sample points around each data point.

    **Arguments:** `points` (P, 2) (m); `side` of the square (m), scalar, or (P, 2, 2) one
    symmetric shape matrix ``S`` per point (the window ``S [-1/2, 1/2]^2``, m; from
    :func:`point_windows`); `order` nodes per side, 0 for none (the points themselves).

    **Returns:** ``(samples, weights)``: (P, order^2, 2) positions (m) and (order^2,) weights
    summing to 1 (numpy); with order 0, (P, 1, 2) and ``[1.0]``.
    """
    if order <= 0:
        return points[:, None, :], np.ones(1)
    offsets, weights = window_rule(order)
    if np.ndim(side) == 3:  # per-point parallelograms: offsets @ S (S symmetric)
        return points[:, None, :] + offsets[None] @ side, weights
    return points[:, None, :] + side * offsets[None], weights


def shape_matrices(window, spread):
    """Per-point window shapes ``S = sqrt(window^2 I + 12 C)`` (P, 2, 2), m.

    **Arguments:** `window`: side of the PIV window (m, scalar); `spread`: (P, 3) second
    central moments (xx, yy, xy) of the positions of the vectors averaged at each point (m^2).

    **Returns:** the symmetric square roots (eigen-decomposition), so ``S S^T / 12`` is the
    window's second moment ``window^2 / 12`` plus the positions' ``C``.
    """
    c = np.asarray(spread, dtype=float)
    m = np.empty((len(c), 2, 2))
    m[:, 0, 0], m[:, 1, 1] = 12.0 * c[:, 0], 12.0 * c[:, 1]
    m[:, 0, 1] = m[:, 1, 0] = 12.0 * c[:, 2]
    m += float(window) ** 2 * np.eye(2)
    evals, evecs = np.linalg.eigh(m)
    return (evecs * np.sqrt(np.clip(evals, 0.0, None))[:, None, :]) @ np.swapaxes(evecs, 1, 2)


def point_windows(side, window, order, datas):
    """The window of :func:`check_window` per field, or, when every field's data carry their
    vectors' position moments (:attr:`inverse._data.FieldData.spread`) and there is a window
    model, one shape matrix per point (K, P, 2, 2) from the PIV window alone
    (:func:`shape_matrices`): the measured moments take the averaging disk's place.

    **Arguments:** `side` (K,) from :func:`check_window`; `window` the fit's `window` argument
    (m, None, one or one per field); `order` the window order (0: no window model); `datas`
    the fields' :class:`inverse._data.FieldData` (padded to one P as in
    :func:`inverse._data.stack_padded`).
    """
    if order <= 0 or any(d.spread is None for d in datas):
        return side
    w = np.broadcast_to(np.asarray(0.0 if window is None else window, dtype=float),
                        (len(datas),))
    n = max(len(d.points) for d in datas)
    out = np.zeros((len(datas), n, 2, 2))
    for k, d in enumerate(datas):
        out[k, :len(d.points)] = shape_matrices(w[k], d.spread)
        out[k, len(d.points):] = out[k, 0]  # padding points: never used
    return out


def check_window(window, averaging_radius, order, n_fields=None, what="window"):
    """Validate the window options; the effective side (m) per field (or scalar) and the order.

    **Returns:** ``(side, order)``: ``side`` (n_fields,) or scalar (m); ``order`` 0 when there
    is no window (``window`` and ``averaging_radius`` both None).
    """
    if window is None and averaging_radius is None:
        return (np.zeros(n_fields) if n_fields is not None else 0.0), 0
    shape = () if n_fields is None else (n_fields,)
    sides = []
    for name, value in ((what, window), ("averaging_radius", averaging_radius)):
        v = np.asarray(0.0 if value is None else value, dtype=float)
        try:
            v = np.broadcast_to(v, shape).copy()
        except ValueError:
            raise ValueError(f"{name} must be one length or one per field {shape}, got shape "
                             f"{v.shape}") from None
        if not np.all(np.isfinite(v) & (v >= 0)):
            raise ValueError(f"{name} must be non-negative lengths (m), got {value}")
        sides.append(v)
    order = int(order)
    if order < 1:
        raise ValueError(f"window_order must be >= 1, got {order}")
    side = effective_window(*sides)
    return (float(side) if n_fields is None else side), order
