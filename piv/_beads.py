"""A bead chain's image model: uniform disks with a soft rim, fitted to the frame.

Classifying a bead's rim pixels one by one against a threshold is a coin toss for every pixel
whose centre lies within the noise's reach of the rim (under 2 % noise ~0.06 px on a dark chain):
about 1-2 % of a bead's area, and a stuck tracer's tail on the rim moves it outwards. A model of
the whole chain instead measures each bead's centre and the common radius from all of its rim
pixels together: the image is fitted by a background plane plus, per bead, an amplitude times
``0.5 erfc((|x - c| - r) / (sqrt 2 w))`` (uniform disk of radius ``r``, edge width ``w``;
overlapping beads take the maximum, one object), with a Cauchy loss so that tracers, free or
stuck, weigh like a few noise sigmas and not their square. The mask is then the pixels whose
centres lie within ``r`` of a bead centre, and the centres give the chain's direction without the
regression dilution of a pixel fit.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree
from scipy.special import erfc
from skimage.feature import peak_local_max
from skimage.morphology import disk

__all__ = ["BeadChain", "fit_bead_chain", "beads_of_diameter"]

_WINDOW = 3.0  # px beyond the segmented core that the fit sees (the rim's tail and background)
_LOSS_SCALE = 2.5  # noise sigmas: residuals beyond this weigh less and less (Cauchy)


@dataclasses.dataclass(frozen=True)
class BeadChain:
    """The fitted bead model of one frame.

    Attributes
    ----------
    centres : ndarray (n, 2)
        Bead centres (x, y), px, in the order found (not along the chain).
    radius : float
        Common bead radius (half-maximum rim), px.
    edge : float
        Edge width (the erfc's sigma), px.
    amplitudes : ndarray (n,)
        Bead amplitude above the local background (polarity-signed), image units.
    mask : bool ndarray (H, W)
        Pixels whose centre lies within ``radius`` of a bead centre.
    rms : float
        Robust residual scatter on the beads, in noise sigmas (about 1 when the model holds).
    """

    centres: np.ndarray
    radius: float
    edge: float
    amplitudes: np.ndarray
    mask: np.ndarray
    rms: float


def _initial_centres(signal, core, d):
    """Bead centres from the peaks of the signal correlated with a bead-sized disk, plus one
    bead in every part of the core farther than a radius from all of them."""
    r = 0.5 * d
    template = disk(max(1, int(round(r)))).astype(float)
    match = ndimage.correlate(np.where(ndimage.binary_dilation(core, disk(1)), signal, 0.0),
                              template / template.sum(), mode="constant")
    # neighbours of a touching chain are a diameter apart; the necks between them are shallow
    # maxima of the match half a diameter from both
    peaks = peak_local_max(match, min_distance=max(1, int(round(0.75 * d))),
                           labels=core.astype(int), exclude_border=False)
    centres = [p[::-1].astype(float) for p in peaks]
    rows, cols = np.indices(core.shape)
    for _ in range(8):  # a bead the peaks missed (a neck's shallow maximum, a stuck tracer's)
        if not centres:
            far = core
        else:
            near = np.zeros(core.shape, dtype=bool)
            for x, y in centres:
                near |= (cols - x) ** 2 + (rows - y) ** 2 <= (r + 0.5) ** 2
            far = core & ~near
        pieces, n = ndimage.label(far)
        if n == 0:
            break
        sizes = np.bincount(pieces.ravel())[1:]
        big = np.flatnonzero(sizes >= max(3.0, 0.3 * np.pi * r**2))
        if len(big) == 0:
            break
        for k in big:
            inside = pieces == k + 1
            y, x = np.unravel_index(np.argmax(np.where(inside, match, -np.inf)), core.shape)
            centres.append(np.array([x, y], dtype=float))
    return np.array(centres).reshape(-1, 2)


def _profile(dist, radius, edge):
    """A bead's profile at distance ``dist`` from its centre, its slope -d/d(dist), and u."""
    u = (dist - radius) / edge
    return 0.5 * erfc(u / np.sqrt(2.0)), np.exp(-0.5 * u**2) / (np.sqrt(2.0 * np.pi) * edge), u


def fit_bead_chain(img, sign, core, d, noise) -> BeadChain | None:
    """Fit the bead model to ``img`` near the segmented ``core``; None when it does not hold.

    ``sign`` is +1 for a bright chain, -1 for a dark one; ``d`` the bead diameter estimate, px;
    ``noise`` the pixel noise sigma, image units.
    """
    # the fit sees the filament's box only (a bead and the window beyond the core)
    rows, cols = np.nonzero(core)
    margin = int(np.ceil(d + _WINDOW)) + 2
    r0, c0 = max(rows.min() - margin, 0), max(cols.min() - margin, 0)
    box = (slice(r0, rows.max() + margin + 1), slice(c0, cols.max() + margin + 1))
    centres = None
    for _ in range(3):
        fit = _fit(img[box], sign, core[box], d, noise, centres)
        if fit is None:
            return None
        keep = _real_beads(fit)
        if keep.all():
            mask = np.zeros(core.shape, dtype=bool)
            mask[box] = fit.mask
            return dataclasses.replace(fit, centres=fit.centres + [c0, r0], mask=mask)
        centres = fit.centres[keep]
    return None


def _real_beads(fit):
    """Which fitted beads are beads: amplitude at least half the median, and not within a
    radius of a stronger bead (a second fit of one bead, or a neck taken for a bead)."""
    return _distinct(fit.centres, fit.amplitudes, fit.radius)


def _distinct(centres, amp, radius):
    """Beads of at least half the median amplitude and not within ``radius`` of a stronger one."""
    keep = amp >= 0.5 * np.median(amp)
    for i in np.argsort(amp)[::-1]:
        if keep[i]:
            near = np.hypot(*(centres - centres[i]).T) < radius
            near[i] = False
            keep &= ~(near & (amp <= amp[i]))
    return keep


def _fit(img, sign, core, d, noise, centres=None):
    """One least-squares fit of the model from ``centres`` (default: found in the image)."""
    window = ndimage.distance_transform_edt(~core) <= _WINDOW
    background = float(np.median(img[window & ~ndimage.binary_dilation(core, disk(2))]))
    saturated = float(img.max()) if (img == img.max()).sum() >= 3 else np.inf
    # saturated pixels well inside the beads say nothing (the model is censored there too)
    depth = ndimage.distance_transform_edt(np.pad(core, 1))[1:-1, 1:-1]
    rows, cols = np.nonzero(window & ~((img >= saturated) & (depth > 1.5)))
    values = img[rows, cols]
    signal = sign * (img - background)
    if centres is None:
        centres = _initial_centres(signal, core, d)
    n = len(centres)
    if n < 2:
        return None
    top = np.array([signal[int(round(y)), int(round(x))] for x, y in centres])
    amp0 = np.full(n, max(float(np.median(top)), 1e-6))
    x0c, y0c = cols.mean(), rows.mean()
    scale = max(np.ptp(rows), np.ptp(cols), 1.0)
    xn, yn = (cols - x0c) / scale, (rows - y0c) / scale
    # a noise-free image: the Cauchy loss needs a scale (1 % of the beads' amplitude)
    sigma = max(noise, 0.01 * amp0[0])

    def unpack(p):
        return p[:3], p[3], p[4], p[5:].reshape(n, 3)

    # The beads that may own a pixel (the largest value there): a bead moves less than
    # ``reach`` (below), so its three nearest starting centres are enough.
    near = cKDTree(centres).query(np.column_stack([cols, rows]), k=min(3, n))[1].reshape(
        len(cols), -1).T
    last = {}

    def model(p):
        if last.get("p") is not None and np.array_equal(last["p"], p):
            return last["out"]
        plane, radius, edge, beads = unpack(p)
        dist = np.hypot(cols[None] - beads[near, 0], rows[None] - beads[near, 1])
        prof, slope, u = _profile(dist, radius, edge)
        vals = beads[near, 2] * prof
        which = np.argmax(vals, axis=0)
        pick = (which, np.arange(len(cols)))
        owner = near[pick]
        base = plane[0] + plane[1] * xn + plane[2] * yn
        out = base + sign * vals[pick]
        last["p"], last["out"] = p.copy(), (out, owner, dist[pick], prof[pick], slope[pick],
                                            u[pick], beads[owner])
        return last["out"]

    def residuals(p):
        out = model(p)[0]
        return (np.minimum(out, saturated) - values) / sigma

    def jacobian(p):
        out, owner, dist, prof, slope, u, bead = model(p)
        live = (out < saturated) / sigma
        amp = sign * bead[:, 2] * live
        safe = np.maximum(dist, 1e-9)
        # each row: the plane, radius, edge and its owner's centre and amplitude (sparse)
        entries = [live, live * xn, live * yn, amp * slope, amp * slope * u,
                   amp * slope * (cols - bead[:, 0]) / safe,
                   amp * slope * (rows - bead[:, 1]) / safe, sign * prof * live]
        first = 5 + 3 * owner
        columns = [np.zeros_like(owner), np.ones_like(owner), np.full_like(owner, 2),
                   np.full_like(owner, 3), np.full_like(owner, 4), first, first + 1, first + 2]
        return csr_matrix((np.concatenate(entries), (np.tile(np.arange(len(cols)), 8),
                                                     np.concatenate(columns))),
                          shape=(len(cols), len(p))).toarray()

    p0 = np.concatenate([[background, 0.0, 0.0, 0.5 * d, 0.5],
                         np.column_stack([centres, amp0]).ravel()])
    # each bead stays within a third of a diameter of where it was found: a trust-region step
    # can otherwise carry a bead off onto a tracer, which the robust loss makes cheap
    reach = 0.35 * d
    lower = np.concatenate([[-np.inf] * 3, [0.25 * d, 0.1], np.column_stack(
        [centres - reach, np.zeros(n)]).ravel()])
    upper = np.concatenate([[np.inf] * 3, [0.75 * d, 0.25 * d], np.column_stack(
        [centres + reach, np.full(n, np.inf)]).ravel()])
    p0 = np.clip(p0, lower + 1e-9, upper - 1e-9)
    try:
        fit = least_squares(residuals, p0, jac=jacobian, bounds=(lower, upper), loss="cauchy",
                            f_scale=_LOSS_SCALE, x_scale="jac", max_nfev=200, xtol=1e-6,
                            ftol=1e-6)
    except (ValueError, np.linalg.LinAlgError):
        return None
    _, radius, edge, beads = unpack(fit.x)
    on_core = core[rows, cols]
    rms = float(1.4826 * np.median(np.abs(fit.fun[on_core])))
    return BeadChain(beads[:, :2].copy(), float(radius), float(edge), beads[:, 2].copy(),
                     _disks(core.shape, beads[:, :2], radius), rms)


def _disks(shape, centres, radius):
    """Pixels whose centre lies within ``radius`` px of one of ``centres`` (x, y)."""
    r_all, c_all = np.indices(shape)
    mask = np.zeros(shape, dtype=bool)
    for x, y in centres:
        mask |= (c_all - x) ** 2 + (r_all - y) ** 2 <= radius**2
    return mask


def _refine_centroid(signal, centres, r, n_iter=3):
    """Sub-pixel peaks (x, y): centroid of the positive signal within ``r`` px, iterated."""
    rows, cols = np.indices(signal.shape)
    weight = np.clip(signal, 0.0, None)
    out = []
    for x, y in centres:
        for _ in range(n_iter):
            w = weight * ((cols - x) ** 2 + (rows - y) ** 2 <= r**2)
            if w.sum() <= 0:
                break
            x, y = (w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()
        out.append([x, y])
    return np.array(out, dtype=float).reshape(-1, 2)


def beads_of_diameter(signal, core, d, fitted=None) -> BeadChain | None:
    """Beads of the user's diameter ``d`` px (a prior): disks of radius d/2 around bead centres.

    The centres are the fitted model's (``fitted``) where it holds, else the peaks of the
    polarity-signed ``signal`` correlated with a bead-sized disk (as the model's start), each
    refined to the centroid of the signal within a radius (measured against a parabola through
    the match's peak, benchmarks/bead_profiles.py seed 0: rms centre error 0.06-0.23 px against
    0.06-0.41 px on sphere, ring and Gaussian beads). The mask then does not depend on the rim's
    profile, which the image alone does not reveal. None with fewer than 2 beads.
    """
    r = 0.5 * d
    if fitted is not None:
        centres, amplitudes = fitted.centres, fitted.amplitudes
    else:
        centres = _refine_centroid(signal, _initial_centres(signal, core, d), r)
        amplitudes = np.array([signal[int(round(y)), int(round(x))] for x, y in centres])
        # a neck's or a stuck tracer's shallow maximum (under half the median bead), and two
        # starts that reached one bead (within a radius of a stronger one)
        keep = _distinct(centres, amplitudes, r) if len(centres) else np.zeros(0, bool)
        centres, amplitudes = centres[keep], amplitudes[keep]
    if len(centres) < 2:
        return None
    return BeadChain(np.asarray(centres, dtype=float).copy(), r, float("nan"),
                     np.asarray(amplitudes, dtype=float).copy(), _disks(core.shape, centres, r),
                     float("nan"))


def chain_order(centres) -> np.ndarray:
    """Bead centres (n, 2) in their order along the chain, from one end.

    Starts at the bead farthest from the others' centroid (an end) and steps to the nearest bead
    not yet visited: right for chains whose neighbours are closer than any two beads across a
    bend.
    """
    centres = np.asarray(centres, dtype=float)
    left = list(range(len(centres)))
    start = int(np.argmax(np.hypot(*(centres - centres.mean(axis=0)).T)))
    order = [start]
    left.remove(start)
    while left:
        here = centres[order[-1]]
        step = min(left, key=lambda j: np.hypot(*(centres[j] - here)))
        order.append(step)
        left.remove(step)
    return centres[order]
