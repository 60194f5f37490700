"""Correlation-aware covariance of a fit to co-rotating averages, measured from the frames.

Neighbouring vectors of one PIV frame share interrogation windows (and the averaging disks of
neighbouring nodes overlap), so the errors of neighbouring averaged vectors are correlated and the
least-squares covariance, which treats them as independent, is too small. The frames themselves
measure that correlation: an averaged node value is ``y_i = sum_f w_fi m_fi`` (frame f's mean
``m_fi`` near node i, weight ``w_fi = count_fi / sum_f count_fi``, from
``piv.corotating_average(..., per_frame=True)``), frames are independent, and the error of the
normalised residuals ``r = (model - y) / sigma`` is ``-sum_f u_f`` with
``u_fi = w_fi (m_fi - truth_i) / sigma_i``, estimated by ``w_fi (m_fi - y_i) / sigma_i``.

The score ``J^T r`` then has the covariance ``M = F/(F-1) sum_f (J^T u_f)(J^T u_f)^T`` (a
cluster-robust "meat", frames as clusters), and the estimate the sandwich covariance
``H^-1 M H^-1`` with ``H = J^T J``. With a handful of frames the plain cluster sum has rank at most
F - 1, fewer than the parameters; the products are therefore kept only between nodes closer than
the measured correlation range (a banded, HAC-type estimator pooled over the whole field), the
range being the first lag at which the pooled per-frame correlation of the deviations falls below
:data:`RANGE_CORRELATION`. Fields (frequencies) are independent: their meats add.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import piv

# Pooled correlation of per-frame deviations below which a lag counts as uncorrelated (about
# 3 / sqrt(pairs) for the demo's fields, i.e. above the estimate's noise).
RANGE_CORRELATION = 0.02
_MAX_LAGS = 12  # grid spacings scanned for the correlation range


@dataclasses.dataclass(frozen=True)
class FrameDeviations:
    """Per-frame deviations of one averaged field, on the fit's points.

    **Fields:**
    - `u`: (F, P, 2) ``w_fi (m_fi - y_i) / sigma_i`` (0 where frame f has no vector near node i
      or the component is not fitted).
    - `points`: (P, 2) positions (m).
    - `n_frames`: F (frames contributing anywhere).
    """

    u: np.ndarray
    points: np.ndarray
    n_frames: int


def check_frames(frames, avg, what: str) -> None:
    """ValueError unless ``frames`` is a per-frame stack belonging to the averaged field."""
    if not isinstance(frames, piv.VectorField):
        raise ValueError(f"{what} must be a piv.VectorField stack from piv.corotating_average("
                         f"..., per_frame=True), got {type(frames).__name__}")
    if frames.unit != "m":
        raise ValueError(f"{what} has unit {frames.unit!r}; convert it with piv.to_physical "
                         "exactly as the averaged field")
    shape = np.shape(frames.u)
    if len(shape) != 3 or shape[1:] != tuple(avg.shape):
        raise ValueError(f"{what} must have shape (n_frames,) + the averaged field's grid "
                         f"{tuple(avg.shape)}, got {shape}")
    if frames.count is None or np.shape(frames.count) != shape:
        raise ValueError(f"{what} has no per-frame counts: the correlation-aware covariance "
                         "needs piv.corotating_average(..., per_frame=True)")
    if shape[0] < 2:
        raise ValueError(f"{what} has {shape[0]} frame; the correlation-aware covariance needs "
                         "at least 2 frames")


def frame_deviations(frames, data) -> FrameDeviations:
    """:class:`FrameDeviations` of one field from its per-frame stack and its fit data
    (:class:`inverse._data.FieldData`)."""
    count = np.asarray(frames.count, dtype=float).reshape(len(frames.count), -1)
    m = np.stack([np.asarray(frames.u, dtype=float).reshape(count.shape),
                  np.asarray(frames.v, dtype=float).reshape(count.shape)], axis=-1)
    total = count.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(total > 0, count / np.where(total > 0, total, 1.0), 0.0)
    m = np.where(count[..., None] > 0, m, 0.0)
    centre = np.einsum("fp,fpc->pc", w, m)
    u = w[..., None] * (m - centre[None]) / data.sigma[None]
    u = np.where(data.mask[None] & np.isfinite(u), u, 0.0)
    n_frames = int(np.sum(np.any(count > 0, axis=1)))
    return FrameDeviations(u, np.asarray(data.points, dtype=float), n_frames)


def _spacing(points):
    d = np.abs(points[:, None, :] - points[None, :, :]).max(axis=-1)
    d = d[d > 0]
    return float(d.min()) if d.size else 1.0


def correlation_profile(devs: FrameDeviations):
    """Pooled correlation of the per-frame deviations against node separation.

    **Returns:** ``(lags, rho, spacing)``: lags in grid spacings (0, 1, 2, ...; separations rounded
    to the nearest spacing), the correlation at each, and the grid spacing (m).
    """
    pts, u = devs.points, devs.u
    spacing = _spacing(pts)
    dist = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)) / spacing
    lag = np.rint(dist).astype(int)
    norm = np.sqrt(np.sum(u**2, axis=0))  # (P, 2) per node and component
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(norm > 0, u / np.where(norm > 0, norm, 1.0), 0.0)
    used = norm > 0
    lags = np.arange(min(_MAX_LAGS, int(lag.max())) + 1)
    num = np.zeros(len(lags))
    den = np.zeros(len(lags))
    for c in range(2):
        zz = np.einsum("fi,fj->ij", z[..., c], z[..., c])
        both = used[:, c][:, None] & used[:, c][None, :]
        for k in lags:
            sel = both & (lag == k)
            num[k] += zz[sel].sum()
            den[k] += sel.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(den > 0, num / den, np.nan)
    # z is normalised per node over frames, so rho[0] is 1 by construction.
    return lags, rho, spacing


def correlation_range(profiles) -> float:
    """The band of the covariance estimate (grid spacings): the first lag at which the pooled
    correlation of all fields falls below :data:`RANGE_CORRELATION`."""
    n = max(len(p[0]) for p in profiles)
    num, den = np.zeros(n), np.zeros(n)
    for lags, rho, _ in profiles:
        ok = np.isfinite(rho)
        num[lags[ok]] += rho[ok]
        den[lags[ok]] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = num / den
    for k in range(1, n):
        if np.isfinite(rho[k]) and rho[k] < RANGE_CORRELATION:
            return float(k)
    return float(n)


def frame_meat(jac_fields, devs_list, band: float) -> np.ndarray:
    """Covariance ``M`` (p, p) of the score ``J^T r`` from the per-frame deviations.

    **Arguments:**
    - `jac_fields`: per field, (P, 2, p) Jacobian rows of its normalised residuals.
    - `devs_list`: per field, its :class:`FrameDeviations` (same P).
    - `band`: products are kept between nodes less than ``band`` grid spacings apart.
    """
    p = jac_fields[0].shape[-1]
    meat = np.zeros((p, p))
    for jac, devs in zip(jac_fields, devs_list):
        n_pts = devs.u.shape[1]
        jac = np.asarray(jac)[:n_pts]
        g = np.einsum("fic,icq->fiq", devs.u, jac)  # (F, P, p): each frame's score per node
        pts = devs.points
        spacing = _spacing(pts)
        dist = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)) / spacing
        near = (np.rint(dist) < band).astype(float)
        f = max(devs.n_frames, 2)
        # sum_f g_f^T near g_f as two products (the three-operand einsum looped over
        # F P^2 p^2 terms: ~5 s of a second `jaxfil fit`)
        meat += f / (f - 1) * np.einsum("fiq,fir->qr", g, np.einsum("ij,fjr->fir", near, g))
    # A banded estimate need not be positive semi-definite: clip its negative eigenvalues.
    meat = 0.5 * (meat + meat.T)
    evals, evecs = np.linalg.eigh(meat)
    return (evecs * np.clip(evals, 0.0, None)) @ evecs.T


def _near(points, band):
    spacing = _spacing(points)
    dist = np.hypot(*(points[:, None, :] - points[None, :, :]).transpose(2, 0, 1)) / spacing
    return (np.rint(dist) < band).astype(float)


def residual_meat(jac_fields, r_fields, devs_list, band: float) -> np.ndarray:
    """Covariance (p, p) of the score ``J^T r`` from the fit's residuals themselves: the spatial
    HAC estimate ``sum_ij [|i - j| < band] (J_i r_i)(J_j r_j)^T`` over each field's nodes.

    The frames' meat (:func:`frame_meat`) measures only the part of the error that changes from
    frame to frame. An error that repeats in every frame (at nearly one orientation per
    rotation a node is measured by the same vectors, at the same place in the image and the
    same displacement, in every frame: the PIV's own bias there) is invisible to it but is in
    the residuals. One field gives one realisation of it, so the estimate pools over the
    field's nodes (it needs the error's correlation range to be short against the field, as
    the banded frames estimate does).

    **Arguments:**
    - `jac_fields`: per field, (P, 2, p) Jacobian rows of its normalised residuals.
    - `r_fields`: per field, (P, 2) normalised residuals (0 where unused).
    - `devs_list`: per field, its :class:`FrameDeviations` (for the points).
    - `band`: as in :func:`frame_meat`.
    """
    p = jac_fields[0].shape[-1]
    meat = np.zeros((p, p))
    for jac, r, devs in zip(jac_fields, r_fields, devs_list):
        n_pts = devs.u.shape[1]
        g = np.einsum("ic,icq->iq", np.asarray(r)[:n_pts], np.asarray(jac)[:n_pts])
        meat += np.einsum("iq,ij,jr->qr", g, _near(devs.points, band), g)
    meat = 0.5 * (meat + meat.T)
    evals, evecs = np.linalg.eigh(meat)
    return (evecs * np.clip(evals, 0.0, None)) @ evecs.T


def repeated_error(r_fields, devs_list) -> float:
    """Ratio of the residuals' sum of squares to what the frame-to-frame scatter alone
    predicts for it (``sum_i var(y_i)`` from the frames): about 1 when the frames covariance
    describes the whole error, larger by the part that repeats in every frame."""
    rss, expected = 0.0, 0.0
    for r, devs in zip(r_fields, devs_list):
        f = max(devs.n_frames, 2)
        rss += float(np.sum(np.asarray(r)[:devs.u.shape[1]] ** 2))
        expected += f / (f - 1) * float(np.sum(devs.u ** 2))
    return rss / expected if expected > 0 else float("nan")


def repeated_error_record(jac, jac_fields, r_fields, devs_list, band, meat) -> dict:
    """``{"repeated_error": ratio, "repeated_error_scale": max(1, ratio), "residual_se_ratio":
    (p,)}``: :func:`repeated_error`, the factor the frames' meat is multiplied by to count the
    error that repeats in every frame, and, per free component, the SE from
    :func:`residual_meat` over the SE from the frames' ``meat`` (both sandwiches with
    ``H = J^T J`` of all rows; held components' zero columns give NaN; a diagnostic, not used:
    one field's residuals make it too noisy, measured).

    Why a scale: the residuals' sum of squares is 0.98-2.1 times (median 1.36, 56 of 60
    image-level seeds at 3 Hz, README; 3.5-7.7 in the other 4, field-edge nodes now masked by
    the average stage) what the frames' scatter predicts, and nodes seen in all frames carry
    that excess as much as the others, so the repeated part is modelled as the frame-to-frame
    part times ``ratio - 1`` (same spatial structure, as the classical residual-variance scaling of
    least squares assumes of the independent part). Never below 1: the frames measure a part
    of the error with more degrees of freedom than the residuals do."""
    jac = np.asarray(jac)
    h_inv = np.linalg.pinv(jac.T @ jac)
    m_res = residual_meat(list(jac_fields), list(r_fields), devs_list, band)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.diag(h_inv @ m_res @ h_inv) / np.diag(h_inv @ meat @ h_inv))
    excess = repeated_error(r_fields, devs_list)
    return {"repeated_error": excess,
            "repeated_error_scale": float(max(1.0, excess)) if np.isfinite(excess) else 1.0,
            "residual_se_ratio": np.where(np.any(jac != 0, axis=0), ratio, np.nan)}
