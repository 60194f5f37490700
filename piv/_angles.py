"""Filament angle, frame-to-frame registration and centre of rotation from µPIV images.

Angles are measured in the image frame from the +x (column) axis towards +y (down), i.e.
clockwise as displayed, in degrees modulo 180 (a point-symmetric filament looks the same after a
half turn). Angle 0 means the filament's mid-part lies along +x, the co-rotating convention of
:func:`piv.corotating_average`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from scipy import ndimage
from skimage.morphology import dilation, disk
from skimage.registration import phase_cross_correlation
from skimage.transform import radon

from ._beads import chain_order
from ._mask import _check_image, _check_priors, _segment

__all__ = ["AngleResult", "filament_angle", "rotation_angles", "frame_shifts", "rotation_centre"]


def _check_images(images, name="images") -> np.ndarray:
    arr = np.asarray(images)
    if arr.ndim == 2:
        raise ValueError(f"{name} must be a stack (n, H, W) of images, got one 2-D image")
    if arr.ndim != 3:
        raise ValueError(f"{name} must have shape (n, H, W), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    return np.stack([_check_image(im, f"{name}[{k}]") for k, im in enumerate(arr)])


def _check_angles(angles, n) -> np.ndarray:
    a = np.asarray(angles, dtype=float)
    if a.ndim != 1 or len(a) != n:
        raise ValueError(f"angles must have shape ({n},) to match the images, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("angles contain NaN or infinite values")
    return a


def _segmentation(img, threshold=None, min_size=20, polarity="auto", bead_diameter=None,
                  max_gap=None, name="image"):
    """piv.segment_filament's segmentation (no length check); its errors name the frame."""
    try:
        return _segment(img, polarity, bead_diameter, threshold, min_size, 1, max_gap)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


def _weights_of(seg):
    """Grey filament-only image: background-subtracted signal on the (slightly grown) core."""
    return np.where(dilation(seg.core, disk(1)), np.clip(seg.signal, 0.0, None), 0.0)


def _filament_weights(img, threshold=None, min_size=20, name="image", **options):
    return _weights_of(_segmentation(img, threshold, min_size, name=name, **options))


def _centroid(w):
    rows, cols = np.indices(w.shape)
    tot = w.sum()
    return np.array([(w * cols).sum() / tot, (w * rows).sum() / tot])


def _axis_angle(w, centre, radius=None):
    """Principal-axis angle (deg, image frame) of weights w within ``radius`` of ``centre``."""
    rows, cols = np.indices(w.shape)
    dx, dy = cols - centre[0], rows - centre[1]
    if radius is not None:
        w = np.where(dx**2 + dy**2 <= radius**2, w, 0.0)
    mxx, myy, mxy = (w * dx * dx).sum(), (w * dy * dy).sum(), (w * dx * dy).sum()
    return np.rad2deg(0.5 * np.arctan2(2.0 * mxy, mxx - myy))


def _mod180(a):
    out = np.mod(a, 180.0)
    return np.where(np.isclose(out, 180.0, rtol=0.0, atol=1e-9), 0.0, out)


def _circmean180(a):
    """Mean of angles (deg) modulo 180."""
    z = np.exp(2j * np.deg2rad(np.asarray(a, float)))
    return _mod180(np.rad2deg(np.angle(z.mean())) / 2.0)


def _angdiff180(a, b):
    """a - b wrapped to [-90, 90)."""
    return np.mod(np.asarray(a) - np.asarray(b) + 90.0, 180.0) - 90.0


def filament_angle(image, *, mid_fraction=0.9, polarity="auto", bead_diameter=None,
                   max_gap=None, threshold=None, min_size=20) -> float:
    """Absolute orientation of the filament's mid-part in one image.

    The principal axis of the (background-subtracted) filament intensity, from its second image
    moments (as in :func:`skimage.measure.regionprops` ``orientation``), gives a first estimate and
    the half-length. It is then refined to the tangent at the filament's middle: in axes along
    that estimate, the centre line of the pixels within ``mid_fraction`` of the half-length is
    fitted by an odd polynomial ``y = p1 x + p3 x^3 + p5 x^5`` (weighted least squares; odd because
    the filament is point-symmetric about its middle) and the axis is turned by ``atan(p1)``,
    twice. For a straight rod this is the principal axis; for an S-shaped filament it is the
    direction of its mid-part, not the (tilted) principal axis. Angle 0: mid-part along +x.

    Parameters
    ----------
    image : array (H, W)
        Grey image with a bright filament.
    mid_fraction : float
        Fraction of the half-length (from the centroid) used in the centre-line fit, in (0, 1].
    polarity, bead_diameter, max_gap, threshold, min_size
        As in :func:`piv.filament_mask`.

    Returns
    -------
    angle : float
        Degrees in [0, 180), image frame (from +x towards +y, clockwise as displayed).

    Examples
    --------
    >>> import numpy as np, piv
    >>> img = np.zeros((64, 64)); rr, cc = np.indices(img.shape)
    >>> img[np.abs((rr - 32) - (cc - 32)) < 3] = 1.0          # a bar along the diagonal, +x +y
    >>> round(piv.filament_angle(img), 3)
    45.0
    """
    img = _check_image(image)
    if not 0 < mid_fraction <= 1:
        raise ValueError(f"mid_fraction must be in (0, 1], got {mid_fraction}")
    _check_priors(polarity, None, bead_diameter, None, 0.1, max_gap)
    w = _filament_weights(img, threshold, min_size, polarity=polarity,
                          bead_diameter=bead_diameter, max_gap=max_gap)
    return _angle_from_weights(w, mid_fraction)


def _angle_from_weights(w, mid_fraction):
    c = _centroid(w)
    angle = np.deg2rad(_axis_angle(w, c))
    rows, cols = np.nonzero(w)
    wt = w[rows, cols]
    dx, dy = cols - c[0], rows - c[1]
    for _ in range(2):
        xr = dx * np.cos(angle) + dy * np.sin(angle)
        yr = -dx * np.sin(angle) + dy * np.cos(angle)
        half = np.abs(xr).max()
        xs = xr / half
        # smooth (biweight) taper instead of a hard cut, which would bias the slope on the grid
        taper = np.clip(1.0 - (xs / mid_fraction) ** 2, 0.0, None) ** 2
        sw = np.sqrt(wt * taper)
        design = np.column_stack([xs, xs**3, xs**5]) * sw[:, None]
        coef, *_ = np.linalg.lstsq(design, yr * sw, rcond=None)
        angle = angle + np.arctan(coef[0] / half)
    return float(_mod180(np.rad2deg(angle)))


def _sinogram(w, theta):
    """Mean-free sinogram of w centred on its centroid, odd-sized, over ``theta`` (deg)."""
    c = _centroid(w)
    rows, cols = np.nonzero(w)
    r = np.sqrt(((cols - c[0]) ** 2 + (rows - c[1]) ** 2).max())
    half = int(np.ceil(r)) + 3
    offs = np.arange(-half, half + 1)
    gy, gx = np.meshgrid(offs + c[1], offs + c[0], indexing="ij")
    patch = ndimage.map_coordinates(w, [gy, gx], order=1, mode="constant", cval=0.0)
    sino = radon(patch, theta=theta, circle=True)
    return sino - sino.mean(axis=1, keepdims=True)


def _relative_angles(weights, theta_step, reference, upsample):
    """Rotation of each frame's filament weights from the reference frame's, degrees [0, 180).

    A rotation of the image is a circular shift of the sinogram along the angle axis (over 360
    degrees with the projection axis flipped past 180): the peak of the circular
    cross-correlation along that axis, by FFT, Fourier-upsampled by ``upsample`` and refined by
    a parabola through the peak.
    """
    theta = np.arange(0.0, 180.0, theta_step)
    sinos = [_sinogram(w, theta) for w in weights]
    size = min(s.shape[0] for s in sinos)
    nt = len(theta)

    def ext(s):  # crop to a common odd size and extend to 360 degrees (rho flipped past 180)
        cut = (s.shape[0] - size) // 2
        s = s[cut : cut + size]
        return np.concatenate([s, s[::-1]], axis=1)

    n = len(weights)
    spectra = np.fft.fft(np.stack([ext(s) for s in sinos]), axis=2)  # (n, rho, 2 nt)
    g = (np.conj(spectra[reference])[None] * spectra).sum(axis=1)  # (n, 2 nt): correlation
    m = 2 * nt
    big = m * upsample
    gp = np.zeros((n, big), dtype=complex)
    half = m // 2
    gp[:, :half] = g[:, :half]
    gp[:, big - half :] = g[:, half:]
    corr = np.fft.ifft(gp, axis=1).real  # C(alpha) sampled every theta_step / upsample
    k = np.argmax(corr, axis=1)
    idx = np.arange(n)
    cm, c0, cp = corr[idx, k - 1], corr[idx, k], corr[idx, (k + 1) % big]
    denom = cm - 2 * c0 + cp
    delta = np.where(denom < 0, 0.5 * (cm - cp) / np.where(denom < 0, denom, 1.0), 0.0)
    rel = _mod180((k + delta) * theta_step / upsample)
    # skimage's radon measures theta the other way round from our image angle.
    return _mod180(-rel)


def rotation_angles(images, *, reference=0, theta_step=0.5, upsample=16, absolute=True,
                    mid_fraction=0.9, polarity="auto", n_beads=None, bead_diameter=None,
                    length=None, length_tol=0.1, max_gap=None, angle_tol=5.0,
                    mask_angle_tol=2.5, check_centreline=True, full_output=False, threshold=None,
                    min_size=20):
    """Filament angle in every frame by cross-correlating Radon sinograms.

    Each frame's whole filament (:func:`piv.segment_filament`: every bead, tracers removed; its
    background-subtracted signal) is centred on its centroid and transformed with
    :func:`skimage.transform.radon` over [0, 180) degrees. A rotation of the image is a circular
    shift of the sinogram along the angle axis (over 360 degrees with the projection axis
    flipped past 180), so the rotation relative to the reference frame is the peak of the
    circular cross-correlation along the angle axis, computed by FFT, Fourier-upsampled by
    ``upsample`` and refined by a parabola through the peak.
    Where the filament is not a chain of fitted beads and at least 3 frames are usable, the
    relative angles are taken again from the frames with what the template (the per-pixel median
    of the usable frames turned back) does not have taken off: free tracers on and beside the
    filament, fresh in every frame, and a tracer cluster grouped into one frame's mask.
    With ``absolute=True`` the relative angles are offset by the reference frame's absolute
    direction (mid-part along +x is 0): on bead chains the robust mean over the frames of each
    frame's mid-part direction through its fitted bead centres less its relative angle (one
    frame's outlier left out); otherwise :func:`filament_angle`'s fit on the per-pixel median of
    the frames turned back to the reference (tracers and a piece of one frame's mask left out).

    Parameters
    ----------
    images : array (n, H, W)
        Frames (e.g. the frame-a images of a sequence).
    reference : int
        Index of the reference frame.
    theta_step : float
        Angular step of the sinograms, degrees.
    upsample : int
        Fourier upsampling factor of the correlation along the angle axis.
    absolute : bool
        Return absolute angles (True) or angles relative to the reference frame (False).
    mid_fraction
        As in :func:`filament_angle`.
    polarity, n_beads, bead_diameter, length, length_tol, max_gap, threshold, min_size
        As in :func:`piv.segment_filament`.
    angle_tol : float
        Flag a frame whose sinogram angle and centre-line angle (:func:`piv.centreline`'s
        mid-part direction) disagree by more than this, degrees (relative angles: after removing
        their mean offset).
    mask_angle_tol : float
        Flag a frame whose own direction (:func:`filament_angle`'s fit on its mask's signal) and
        sinogram angle disagree by more than this, degrees (relative angles: after removing their
        mean offset): a tracer cluster grouped into the frame's mask turns its own direction by
        3-7 deg, not its centre line (0.3-1 deg). Clean frames: within 2.1 deg (README
        "Filament images", session 13).
    check_centreline : bool
        Trace each frame's centre line for that check (and the length check of the priors).
    full_output : bool
        Return an :class:`AngleResult` with per-frame flags and reasons instead of the angles.
        Without it, flagged frames raise a ``UserWarning`` that names them.

    Returns
    -------
    angles : ndarray (n,) or AngleResult
        Degrees in [0, 180), image frame (from +x towards +y, clockwise as displayed).

    Raises
    ------
    ValueError
        For bad input, or a frame with no filament candidate at all (named in the message).

    Examples
    --------
    >>> import numpy as np, piv
    >>> nodes = np.column_stack([np.linspace(-30e-6, 30e-6, 40), np.zeros(40)])
    >>> seq = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, 1.0, 6.0, 3,
    ...                             shape=(96, 96), density=0.0, initial_angle=10.0, seed=0)
    >>> np.round(piv.rotation_angles(seq.frames[:, 0]), 0).tolist()
    [10.0, 70.0, 130.0]
    """
    imgs = _check_images(images)
    n = len(imgs)
    if not -n <= int(reference) < n:
        raise ValueError(f"reference must index one of the {n} images, got {reference}")
    if not 0 < theta_step <= 5:
        raise ValueError(f"theta_step must be in (0, 5] degrees, got {theta_step}")
    upsample = int(upsample)
    if upsample < 1:
        raise ValueError(f"upsample must be >= 1, got {upsample}")
    _check_priors(polarity, n_beads, bead_diameter, length, length_tol, max_gap)
    for name, tol in (("angle_tol", angle_tol), ("mask_angle_tol", mask_angle_tol)):
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"{name} must be a positive angle in degrees, got {tol!r}")
    segs = [_segmentation(im, threshold, min_size, polarity, bead_diameter, max_gap,
                          f"images[{k}]") for k, im in enumerate(imgs)]
    weights = [_weights_of(seg) for seg in segs]
    reasons = [seg.reason for seg in segs]
    lines = [None] * n
    if check_centreline or n_beads is not None or length is not None:
        from ._centreline import _centreline_of

        lines = [_centreline_of(seg, n_beads, bead_diameter, length, length_tol) for seg in segs]
        reasons = [cl.reason for cl in lines]
    own = np.array([_angle_from_weights(w, mid_fraction) for w in weights])
    angles = _sinogram_angles(weights, reasons, [seg.beads for seg in segs], int(reference),
                              theta_step, upsample, absolute, mid_fraction)
    return _angle_result(angles, reasons, lines, own, absolute, angle_tol, mask_angle_tol,
                         full_output)


def _sinogram_angles(weights, reasons, beads, reference, theta_step, upsample, absolute,
                     mid_fraction):
    """rotation_angles from the frames' filament weights (n,) and the segmentations' reasons and
    fitted beads: relative angles, again after the template pass, and the absolute offset."""
    n = len(weights)
    rel = _relative_angles(weights, theta_step, reference, upsample)
    usable = [k for k in range(n) if not reasons[k]] or list(range(n))
    chains = [beads[k] for k in usable]
    on_beads = all(b is not None and len(b.centres) >= _MIN_BEADS for b in chains)
    # Bead chains' weights are the fitted beads' pixels (free tracers beside them are not in the
    # model), and the pass cost them accuracy under uneven illumination (the chain's brightness
    # along it changes with its orientation; README "Filament images", session 13).
    if not on_beads and len(usable) >= _MIN_TEMPLATE_FRAMES:
        rel = _relative_angles(_without_excess(weights, rel, usable), theta_step, reference,
                               upsample)
    if not absolute:
        return rel
    if on_beads:
        return _mod180(rel + _bead_offset(chains, rel[usable], mid_fraction))
    return _mod180(rel + _absolute_offset([weights[k] for k in usable], rel[usable],
                                          mid_fraction))


_MIN_BEADS = 5  # fewer fitted beads than this: the mid-part's odd polynomial is not determined


def _bead_offset(beads, rel, mid_fraction):
    """Absolute angle of the reference frame from the fitted bead centres of every frame.

    Each frame's mid-part direction is :func:`piv.centreline`'s odd-polynomial fit through its
    bead centres in chain order (points on the centre line: no pixel spreads across it, so no
    regression dilution towards the chord; stuck tracers are outliers of the bead fit, not
    part of it); the offset is the robust mean (:func:`_robust_mean180`) of those directions
    less the relative angles, so that one frame's misfitted chain does not turn every frame.
    """
    from ._centreline import _mid_angle

    own = [_mid_angle(chain_order(b.centres), mid_fraction) for b in beads]
    return _robust_mean180(np.asarray(own) - np.asarray(rel))


_OUTLIER_SIGMAS = 3.5  # a frame's offset this many robust sigmas from the median is left out
_OUTLIER_FLOOR = 0.1  # deg: ... and at least this far (bead chains' frames scatter 0.03-0.08)


def _robust_mean180(a):
    """Mean of angles (deg, modulo 180) without the outliers: the values farther from their
    median than ``_OUTLIER_SIGMAS`` robust sigmas (1.4826 MAD) and ``_OUTLIER_FLOOR`` are left
    out. With fewer than 3 values, the plain mean."""
    a = np.asarray(a, float)
    centre = _circmean180(a)
    d = _angdiff180(a, centre)
    if len(d) >= 3:
        med = np.median(d)
        sigma = 1.4826 * np.median(np.abs(d - med))
        d = d[np.abs(d - med) <= max(_OUTLIER_SIGMAS * sigma, _OUTLIER_FLOOR)]
    return _mod180(centre + d.mean())


def _absolute_offset(weights, rel, mid_fraction):
    """Absolute angle of the reference frame from the median of the frames turned back to it.

    Every frame's filament weights (the sinograms' own) are turned back to the reference
    orientation about their centroid; the per-pixel **median** over the frames is the composite,
    whose mid-part is measured with :func:`filament_angle`'s centre-line fit. Free tracers lie
    elsewhere in every frame and a piece of one frame's mask (a tracer cluster grouped with the
    filament) is in that frame only: the median leaves both out, where the mean of the frames
    (before session 12) carried each frame's tracers into the offset shared by every frame
    (tests/test_piv_geometry.py's tube over seeds 0-15, both views, two noise draws: offset
    error max 0.49 -> 0.13 deg; README "Filament images"). With one or two frames the median
    is their mean.
    """
    turned, _ = _turned_back(weights, rel)
    return _angle_from_weights(np.median(turned, axis=0), mid_fraction)


def _turned_back(weights, rel):
    """Each frame's weights turned by ``-rel`` about its centroid onto one square grid centred on
    it: the stack (n, size, size) and, per frame, the affine map (matrix, frame point of the
    grid's centre, grid centre) in (row, col) order: frame point = centre + matrix @ (q - o)."""
    size = 2 * int(np.ceil(max(np.hypot(*(np.nonzero(w)[::-1] - _centroid(w)[:, None])).max()
                               for w in weights))) + 7
    o = np.array([(size - 1) / 2.0] * 2)
    turned, maps = [], []
    for w, a in zip(weights, rel):
        t = np.deg2rad(a)
        mat = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])  # (row, col) order
        c_rc = _centroid(w)[::-1]
        turned.append(ndimage.affine_transform(w, mat, offset=c_rc - mat @ o, output_shape=(
            size, size), order=1, mode="constant", cval=0.0))
        maps.append((mat, c_rc, o))
    return np.stack(turned), maps


_MIN_TEMPLATE_FRAMES = 3  # fewer usable frames: the median is their mean, no template
_EXCESS_SIGMAS = 3.0  # a pixel this many robust sigmas above the template is not the filament's
_EXCESS_FLOOR = 0.2  # ... and at least this fraction of the frame's level above it


def _without_excess(weights, rel, usable):
    """Each usable frame's weights with what the template does not have replaced by the template.

    The template is the per-pixel median of the usable frames turned back to the reference, each
    divided by its level (the median of its weights: bleaching dims whole frames); turned onto
    each frame and scaled by its level, the pixels above it by more than ``_EXCESS_SIGMAS``
    robust sigmas of the difference (1.4826 MAD on either's support) and ``_EXCESS_FLOOR`` of
    the level (a noise-free difference has a tiny MAD: the rims' interpolation would count),
    grown by 1 px, take the template's value. Free tracers on and beside the filament and a
    tracer cluster grouped into one frame's mask are in that frame only, and turned its sinogram
    angle with them. Only excess is removed (a frame's missing piece is not filled in), and
    flagged frames neither enter the template nor are changed.
    """
    level = {k: np.median(weights[k][weights[k] > 0]) for k in usable}
    turned, maps = _turned_back([weights[k] / level[k] for k in usable], rel[usable])
    template = np.median(turned, axis=0)
    out = list(weights)
    for k, (mat, c_rc, o) in zip(usable, maps):
        w = weights[k]
        # the template onto frame k: q = o + mat.T @ (p - c) inverts p = c + mat @ (q - o)
        back = level[k] * ndimage.affine_transform(template, mat.T, offset=o - mat.T @ c_rc,
                                                   output_shape=w.shape, order=1,
                                                   mode="constant", cval=0.0)
        diff = w - back
        support = (w > 0) | (back > 0)
        spread = 1.4826 * np.median(np.abs(diff[support] - np.median(diff[support])))
        excess = diff > max(_EXCESS_SIGMAS * spread, _EXCESS_FLOOR * level[k])
        out[k] = np.where(ndimage.binary_dilation(excess, iterations=1) & support, back, w)
    return out


@dataclasses.dataclass(frozen=True)
class AngleResult:
    """Per-frame angles with the frames that should not be used.

    Attributes
    ----------
    angles : ndarray (n,)
        Sinogram angles, degrees in [0, 180) (image frame).
    flags : bool ndarray (n,)
        True where the frame is flagged.
    reasons : tuple of str
        Why each frame is flagged ("" where it is not).
    centreline_angles : ndarray (n,)
        Mid-part direction of each frame's centre line, degrees (NaN where not traced).
    centrelines : tuple
        :class:`piv.Centreline` of each frame (None where not traced).
    mask_angles : ndarray (n,)
        Each frame's own direction from its mask's signal (:func:`filament_angle`), degrees.
    """

    angles: np.ndarray
    flags: np.ndarray
    reasons: tuple
    centreline_angles: np.ndarray
    centrelines: tuple
    mask_angles: np.ndarray


def _disagreement(angles, other, good, absolute):
    """other - angles wrapped to [-90, 90) (0 where other is NaN); for relative angles less
    the common offset of the ``good`` frames (that offset is no disagreement)."""
    known = np.isfinite(other)
    diff = np.where(known, _angdiff180(np.where(known, other, 0.0), angles), 0.0)
    if not absolute and known.any():
        use = known & good
        diff = _angdiff180(diff, _circmean180(diff[use if use.any() else known]))
    return np.where(known, diff, 0.0)


def _angle_result(angles, reasons, lines, mask_angles, absolute, angle_tol, mask_angle_tol,
                  full_output):
    reasons = list(reasons)
    cl_angles = np.array([np.nan if cl is None or not len(cl.points) else cl.angle
                          for cl in lines])
    good = np.array([not r for r in reasons])
    checks = ((cl_angles, angle_tol, "centre-line angle", "angle_tol", ""),
              (mask_angles, mask_angle_tol, "the mask's own direction", "mask_angle_tol",
               " (a tracer cluster grouped into the mask?)"))
    for other, tol, what, name, why in checks:
        diff = _disagreement(angles, other, good, absolute)
        for k in np.flatnonzero(np.abs(diff) > tol):
            reasons[k] = reasons[k] or (
                f"sinogram angle {angles[k]:.2f} deg and {what} {other[k]:.2f} deg "
                f"disagree{'' if absolute else ' (less their common offset)'} by more than "
                f"{name}={tol:g} deg{why}")
    flags = np.array([bool(r) for r in reasons])
    if full_output:
        return AngleResult(angles, flags, tuple(reasons), cl_angles, tuple(lines),
                           np.asarray(mask_angles))
    if flags.any():
        listed = "; ".join(f"frame {k}: {reasons[k]}" for k in np.flatnonzero(flags))
        warnings.warn(f"rotation_angles flagged {int(flags.sum())} frame(s) ({listed}); "
                      "full_output=True returns the flags", UserWarning, stacklevel=3)
    return angles


def _group_angles(angles, tol):
    """Group labels (n,) for angles equal within ``tol`` degrees modulo 180 (greedy, in order)."""
    reps, labels = [], np.empty(len(angles), dtype=int)
    for k, a in enumerate(angles):
        d = np.abs(_angdiff180(a, np.array(reps))) if reps else np.array([])
        if d.size and d.min() <= tol:
            labels[k] = int(np.argmin(d))
        else:
            reps.append(a)
            labels[k] = len(reps) - 1
    return labels


def _register(reference, moving, upsample_factor, n_iter=3):
    """(row, col) shift registering ``moving`` onto ``reference``, iterated.

    :func:`~skimage.registration.phase_cross_correlation` refines its upsampled peak only within
    +-0.75 px of the integer peak, which for an elongated object can be the wrong one; re-registering
    the moving image after shifting it by the estimate (cubic spline) removes that error.
    """
    total = np.zeros(2)
    for _ in range(n_iter):
        moved = moving if not total.any() else ndimage.shift(moving, total, order=3)
        s, _, _ = phase_cross_correlation(reference, moved, upsample_factor=upsample_factor,
                                          normalization=None)
        total = total + s
        if np.all(np.abs(s) < 1.0 / upsample_factor):
            break
    return total


def frame_shifts(images, angles, *, tol=1.0, upsample_factor=20, polarity="auto",
                 bead_diameter=None, max_gap=None, threshold=None, min_size=20):
    """Sub-pixel displacement of each frame's filament relative to the first frame of its angle.

    Frames whose angles agree within ``tol`` degrees (modulo 180) form one group; each frame's
    filament image (thresholded, largest component) is registered to the group's first frame with
    :func:`skimage.registration.phase_cross_correlation` (``upsample_factor`` for sub-pixel).

    Parameters
    ----------
    images : array (n, H, W)
    angles : array (n,)
        Filament angles, degrees (e.g. from :func:`rotation_angles`).
    tol : float
        Angle tolerance of a group, degrees.
    upsample_factor : int
        Sub-pixel precision 1 / upsample_factor px.
    polarity, bead_diameter, max_gap, threshold, min_size
        As in :func:`piv.filament_mask`.

    Returns
    -------
    shifts : ndarray (n, 2)
        (dx, dy) in px: frame k's filament is the group reference's moved by (dx, dy).
    groups : ndarray (n,) of int
        Group label of each frame (0, 1, ... in order of first appearance).

    Examples
    --------
    >>> import numpy as np, piv
    >>> img = np.zeros((64, 64)); img[30:34, 12:52] = 1.0
    >>> moved = np.roll(img, (2, -3), axis=(0, 1))
    >>> shifts, groups = piv.frame_shifts(np.stack([img, moved]), [0.0, 0.0])
    >>> shifts.round(2).tolist(), groups.tolist()
    ([[0.0, 0.0], [-3.0, 2.0]], [0, 0])
    """
    imgs = _check_images(images)
    a = _check_angles(angles, len(imgs))
    _check_priors(polarity, None, bead_diameter, None, 0.1, max_gap)
    weights = [_filament_weights(im, threshold, min_size, f"images[{k}]", polarity=polarity,
                                 bead_diameter=bead_diameter, max_gap=max_gap)
               for k, im in enumerate(imgs)]
    return _shifts_of(weights, a, tol, upsample_factor)


def _shifts_of(weights, a, tol, upsample_factor):
    groups = _group_angles(a, tol)
    first = {g: int(np.flatnonzero(groups == g)[0]) for g in np.unique(groups)}
    shifts = np.zeros((len(weights), 2))
    for k, w in enumerate(weights):
        r = first[groups[k]]
        if r == k:
            continue
        shifts[k] = -_register(weights[r], w, upsample_factor)[::-1]  # (row, col) to register -> (dx, dy) of the motion
    return shifts, groups


def _symmetry_centre(w):
    """Centre of point symmetry: register w with its half-turn about the array centre."""
    h, wd = w.shape
    m = np.array([(wd - 1) / 2.0, (h - 1) / 2.0])
    s = _register(w, w[::-1, ::-1], 20)
    # w[::-1, ::-1] is w moved by 2 (m - c); registering it needs a shift 2 (c - m).
    return m + s[::-1] / 2.0


def rotation_centre(images, angles, *, times=None, drift="linear", method="symmetry", tol=1.0,
                    registration_weight=10.0, upsample_factor=20, polarity="auto",
                    bead_diameter=None, max_gap=None, threshold=None, min_size=20):
    """Centre of rotation in every frame, by least squares over positions and registrations.

    Two kinds of observation constrain the per-frame centres ``c_k``:

    - the filament's position in each frame, which for a point-symmetric filament rotating about
      its middle is the centre of rotation (``method="symmetry"``: the centre of point symmetry,
      found by registering the filament image with its half-turn; ``"centroid"``: its intensity
      centroid), weight 1;
    - the sub-pixel shift between frames of the same angle (:func:`frame_shifts`), which measures
      ``c_k - c_ref`` directly, weight ``registration_weight``.

    With ``drift="linear"`` the centres are modelled as ``c_k = c_0 + v t_k`` (a slow uniform drift),
    with ``"none"`` as one fixed centre, with ``"free"`` as independent per-frame centres tied
    together by the registrations. The model is solved with :func:`numpy.linalg.lstsq`.

    Parameters
    ----------
    images : array (n, H, W)
    angles : array (n,)
        Filament angles, degrees.
    times : array (n,), optional
        Frame times (any unit); default the frame index.
    drift : {"linear", "none", "free"}
    method : {"symmetry", "centroid"}
    tol : float
        Angle tolerance for grouping same-angle frames, degrees.
    registration_weight : float
        Weight of the registration equations relative to the position equations.
    upsample_factor, polarity, bead_diameter, max_gap, threshold, min_size
        As in :func:`frame_shifts`.

    Returns
    -------
    common_centre : ndarray (2,)
        (x, y) px: the mean of the per-frame centres (where :func:`piv.ensemble_average` moves
        every frame's centre).
    centres : ndarray (n, 2)
        (x, y) px per frame.

    Examples
    --------
    >>> import numpy as np, piv
    >>> img = np.zeros((64, 64)); img[30:34, 12:52] = 1.0        # centre (31.5, 31.5)
    >>> c, per_frame = piv.rotation_centre(img[None], [0.0])
    >>> c.round(2).tolist()
    [31.5, 31.5]
    """
    imgs = _check_images(images)
    n = len(imgs)
    a = _check_angles(angles, n)
    if drift not in ("linear", "none", "free"):
        raise ValueError(f"drift must be 'linear', 'none' or 'free', got {drift!r}")
    if method not in ("symmetry", "centroid"):
        raise ValueError(f"method must be 'symmetry' or 'centroid', got {method!r}")
    t = np.arange(n, dtype=float) if times is None else np.asarray(times, dtype=float)
    if t.shape != (n,) or not np.all(np.isfinite(t)):
        raise ValueError(f"times must be a finite array of shape ({n},), got {t.shape}")
    _check_priors(polarity, None, bead_diameter, None, 0.1, max_gap)
    options = dict(polarity=polarity, bead_diameter=bead_diameter, max_gap=max_gap)
    weights = [_filament_weights(im, threshold, min_size, f"images[{k}]", **options)
               for k, im in enumerate(imgs)]
    find = _symmetry_centre if method == "symmetry" else _centroid
    pos = np.array([find(w) for w in weights])  # (n, 2)
    shifts, groups = _shifts_of(weights, a, tol, upsample_factor)
    first = {g: int(np.flatnonzero(groups == g)[0]) for g in np.unique(groups)}
    ref = np.array([first[g] for g in groups])
    # Per-frame centre as a linear map of the unknowns: c_k = B[k] @ p.
    if drift == "linear":
        tc = t - t.mean()
        basis = np.column_stack([np.ones(n), tc])
    elif drift == "none":
        basis = np.ones((n, 1))
    else:
        basis = np.eye(n)
    others = np.flatnonzero(ref != np.arange(n))
    design = np.vstack([basis, registration_weight * (basis[others] - basis[ref[others]])])
    rhs = np.vstack([pos, registration_weight * shifts[others]])
    coef, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    centres = basis @ coef
    return centres.mean(axis=0), centres
