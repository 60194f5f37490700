"""Synthetic µPIV images: seeded volumes, erf-integrated particle images, rotating filaments.

Image <-> physical mapping used by the generator (the same as :func:`piv.to_physical`):

- image coordinates ``(x, y)`` in pixels, x along columns (right), y along rows (down), origin at the
  centre of pixel (0, 0);
- physical coordinates ``(X, Y, Z)`` in metres, right-handed, Z up into the fluid (wall at Z = 0),
  origin of X, Y at the centre of pixel (0, 0);
- ``view="below"`` (inverted microscope, looking up through the wall; the image is mirrored):
  ``X = x * pixel_size``, ``Y = +y * pixel_size``;
- ``view="above"``: ``X = x * pixel_size``, ``Y = -y * pixel_size``.

Velocities map the same way, divided by the inter-frame time: ``U = u * pixel_size / dt`` and
``V = +-v * pixel_size / dt``. Angles in images are measured from the +x (column) axis towards +y
(down), i.e. clockwise as displayed; a counter-clockwise physical rotation (seen from +Z) by ``phi``
is an image rotation by ``+phi`` for ``view="below"`` and by ``-phi`` for ``view="above"``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np
from scipy import ndimage
from scipy.special import erf
from scipy.stats import ncx2

__all__ = ["SyntheticPair", "RotatingSequence", "synthetic_pair", "rotating_sequence"]

_VIEWS = ("below", "above")


def _view_sign(view: str) -> float:
    if view not in _VIEWS:
        raise ValueError(f"view must be one of {_VIEWS}, got {view!r}")
    return 1.0 if view == "below" else -1.0


def _rot2(angle_rad):
    """Rotation matrices (..., 2, 2) by ``angle_rad`` from +x towards +y."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _call_velocity(fn, points: np.ndarray) -> np.ndarray:
    out = np.asarray(fn(points), dtype=float)
    if out.shape != points.shape:
        raise ValueError(
            f"velocity_fn must map points of shape (P, 3) to velocities of shape (P, 3); "
            f"got {out.shape} for {points.shape}"
        )
    return out


def _rk2(vel: Callable, points: np.ndarray, t: float, dt: float) -> np.ndarray:
    """Midpoint (RK2) step of dx/dt = vel(x, t) over dt; returns the new positions."""
    k1 = vel(points, t)
    k2 = vel(points + 0.5 * dt * k1, t + 0.5 * dt)
    return points + dt * k2


def _render_particles(xy, amplitude, shape, sigma):
    """Sum of pixel-integrated Gaussians (exact erf integration over each pixel), vectorised.

    Each particle contributes ``amplitude * exp(-r^2 / (2 sigma^2))`` integrated over the pixel
    squares, in a patch of ``+-(3 sigma + 1)`` pixels, scatter-added with ``np.bincount``.
    """
    h, w = shape
    img = np.zeros(h * w)
    if len(xy) == 0:
        return img.reshape(shape)
    r = int(np.ceil(3.0 * sigma)) + 1
    offs = np.arange(-r, r + 1)
    s = np.sqrt(2.0) * sigma
    norm = np.sqrt(np.pi / 2.0) * sigma
    cols = np.rint(xy[:, 0]).astype(int)[:, None] + offs  # (P, K)
    rows = np.rint(xy[:, 1]).astype(int)[:, None] + offs
    ex = norm * (erf((cols + 0.5 - xy[:, :1]) / s) - erf((cols - 0.5 - xy[:, :1]) / s))
    ey = norm * (erf((rows + 0.5 - xy[:, 1:]) / s) - erf((rows - 0.5 - xy[:, 1:]) / s))
    vals = amplitude[:, None, None] * ey[:, :, None] * ex[:, None, :]
    rr = np.broadcast_to(rows[:, :, None], vals.shape)
    cc = np.broadcast_to(cols[:, None, :], vals.shape)
    ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    img += np.bincount((rr * w + cc)[ok], weights=vals[ok], minlength=h * w)
    return img.reshape(shape)


def _render_filament(nodes_xy, radius, intensity, shape):
    """A bright tube along the centre line ``nodes_xy`` (in order), pixel-integrated, vectorised.

    The polyline is resampled every ``min(0.5, sigma / 2)`` px and each sample is rendered as an
    erf-integrated Gaussian (sigma = radius / 2, so ``radius`` is the e^-2 half-width of the tube)
    with the amplitude that makes the ridge ``intensity``. Because the rendering is linear in the
    exact pixel integrals, a translated filament gives exactly the translated image (no pixel
    locking), which the sub-pixel registration tests rely on.
    """
    if nodes_xy is None or len(nodes_xy) == 0:
        return np.zeros(shape)
    sigma = radius / 2.0
    if len(nodes_xy) == 1:
        return _render_particles(nodes_xy, np.array([intensity]), shape, sigma)
    seg = np.hypot(*np.diff(nodes_xy, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    spacing = min(0.5, sigma / 2.0)
    n = max(int(np.ceil(arc[-1] / spacing)), 1) + 1
    s = np.linspace(0.0, arc[-1], n)
    pts = np.column_stack([np.interp(s, arc, nodes_xy[:, 0]), np.interp(s, arc, nodes_xy[:, 1])])
    step = arc[-1] / (n - 1)
    amp = np.full(n, intensity * step / (np.sqrt(2.0 * np.pi) * sigma))
    return _render_particles(pts, amp, shape, sigma)


def _bead_centres(nodes_xy, n_beads, radius):
    """Centres (n_beads, 2) of beads of ``radius`` along a centre line, equally spaced in arc.

    The first and last beads touch the tips (their outer edges lie on the centre line's ends), so
    the chain is as long as the centre line; neighbours are ``(L - 2 n r) / (n - 1)`` apart
    (surface to surface, along the arc).
    """
    seg = np.hypot(*np.diff(nodes_xy, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if n_beads == 1:
        s = np.array([arc[-1] / 2.0])
    else:
        s = np.linspace(radius, arc[-1] - radius, n_beads)
    return np.column_stack([np.interp(s, arc, nodes_xy[:, 0]), np.interp(s, arc, nodes_xy[:, 1])])


_PSF_SIGMA = 0.4  # px: the default PSF of a bead chain (with the pixel's own width, an edge
# of about 0.5 px, the look of the erfc rim drawn before)
_PROFILE_STEP = 0.005  # px: the blurred disk's radial profile is tabulated this finely
_PIXEL_STEP = 0.05  # px: the pixel-integrated bead is tabulated this finely in (dx, dy)


def _blurred_disk(rho, radius, psf_sigma):
    """A uniform disk of ``radius`` px (1 inside) convolved with a 2-D Gaussian of sigma
    ``psf_sigma`` px, at ``rho`` px from its centre, in closed form: the chance that a point
    Gaussian-scattered about ``rho`` lands in the disk, a non-central chi-square (2 degrees of
    freedom) distribution function, ``1 - Q_1(rho / s, R / s)`` (Marcum Q)."""
    return ncx2.cdf((radius / psf_sigma) ** 2, 2, (np.asarray(rho) / psf_sigma) ** 2)


@functools.lru_cache(maxsize=16)
def _pixel_bead_table(radius, psf_sigma):
    """(half-width px, cubic-spline coefficients) of one blurred disk integrated over a pixel,
    as a function of the pixel centre's offset (dx, dy) from the bead centre on a grid of
    ``_PIXEL_STEP`` px: ``ceil(2 / psf_sigma)`` Gauss-Legendre points per pixel side (errors
    below 1e-5 of the bead's level), the radial profile (:func:`_blurred_disk`) interpolated
    from a table of ``_PROFILE_STEP`` px. Built once per (radius, PSF)."""
    reach = radius + 9.0 * psf_sigma + 1.0
    rho = np.arange(0.0, reach + 1.0, _PROFILE_STEP)
    radial = _blurred_disk(rho, radius, psf_sigma)
    n_sub = int(np.clip(np.ceil(2.0 / psf_sigma), 3, 20))
    nodes, weights = np.polynomial.legendre.leggauss(n_sub)
    half = int(np.ceil(reach / _PIXEL_STEP))
    u = np.arange(half + 1) * _PIXEL_STEP  # one quadrant: the table is even in dx and dy
    quadrant = np.zeros((half + 1, half + 1))
    for dy, wy in zip(0.5 * nodes, weights / 2.0):
        for dx, wx in zip(0.5 * nodes, weights / 2.0):
            quadrant += (wx * wy) * np.interp(np.hypot(u[None, :] + dx, u[:, None] + dy), rho,
                                              radial, right=0.0)
    full = np.block([[quadrant[:0:-1, :0:-1], quadrant[:0:-1]], [quadrant[:, :0:-1], quadrant]])
    return half * _PIXEL_STEP, ndimage.spline_filter(full, order=3, mode="nearest")


def _render_beads(centres, radius, shape, psf_sigma=_PSF_SIGMA):
    """Image in [0, 1] of uniform disks of ``radius`` px (1 inside) as a microscope gives it.

    Each disk is convolved with a 2-D Gaussian PSF of sigma ``psf_sigma`` px and integrated over
    each pixel's square (:func:`_pixel_bead_table`, interpolated by cubic splines). ``radius``
    is the bead's physical edge: the half-maximum contour lies ~ s_eff^2 / 2R inside it (s_eff^2
    = psf_sigma^2 + 1/12, the pixel's variance). Beads add (the blurred image of disjoint disks
    is the sum of their blurred images: exact for touching or separated beads), capped at 1 where
    a chain shorter than its beads makes them overlap. A translated chain is the translated
    image.
    """
    h, w = shape
    out = np.zeros(h * w)
    if len(centres) == 0:
        return out.reshape(shape)
    reach, coeffs = _pixel_bead_table(float(radius), float(psf_sigma))
    r = int(np.ceil(reach))
    offs = np.arange(-r, r + 1)
    cols = np.rint(centres[:, 0]).astype(int)[:, None, None] + offs[None, None, :]
    rows = np.rint(centres[:, 1]).astype(int)[:, None, None] + offs[None, :, None]
    cols, rows = np.broadcast_arrays(cols, rows)
    dx = cols - centres[:, 0, None, None]
    dy = rows - centres[:, 1, None, None]
    ok = ((np.abs(dx) < reach) & (np.abs(dy) < reach) & (rows >= 0) & (rows < h) & (cols >= 0)
          & (cols < w))
    at = (np.array([dy[ok], dx[ok]]) + reach) / _PIXEL_STEP
    vals = ndimage.map_coordinates(coeffs, at, order=3, prefilter=False)
    out += np.bincount((rows * w + cols)[ok], weights=vals, minlength=h * w)
    return np.minimum(out, 1.0).reshape(shape)


def _stuck_offsets(rng, n, n_beads, radius, nodes_xy, sigma):
    """Co-rotating positions (n, 2) px of tracers stuck to the filament's surface."""
    if n == 0:
        return np.empty((0, 2))
    if n_beads is not None:
        centres = _bead_centres(nodes_xy, n_beads, radius)[rng.integers(0, n_beads, n)]
    else:
        centres = _resample_polyline(nodes_xy, rng.uniform(0.0, 1.0, n))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    return centres + (radius + sigma) * np.column_stack([np.cos(phi), np.sin(phi)])


def _resample_polyline(nodes_xy, fractions):
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(nodes_xy, axis=0).T))])
    s = np.asarray(fractions) * arc[-1]
    return np.column_stack([np.interp(s, arc, nodes_xy[:, 0]), np.interp(s, arc, nodes_xy[:, 1])])


def _illumination(shape, amount):
    """Multiplicative illumination: a tilt from 1 - amount to 1 + amount across the diagonal."""
    if amount == 0:
        return 1.0
    h, w = shape
    rows, cols = np.indices(shape, dtype=float)
    return 1.0 + amount * ((cols - (w - 1) / 2) / w + (rows - (h - 1) / 2) / h)


def _compose(particles, filament, stuck, background, polarity, filament_intensity, light):
    """Background, tracers and the filament.

    Bright: the filament over the tracers (``filament`` is its image). Dark: ``filament`` is its
    profile in [0, 1]; it absorbs ``filament_intensity`` of the background light and hides the
    tracers behind it.
    """
    if polarity == "bright":
        img = background + np.maximum(particles, filament)
    else:
        p = np.clip(filament, 0.0, 1.0)
        img = background * (1.0 - filament_intensity * p) + particles * (1.0 - p)
    return (img + stuck) * light


def _filament_image(nodes_xy, n_beads, radius, intensity, shape, polarity,
                    psf_sigma=_PSF_SIGMA):
    """The filament alone: tube or bead chain, its image (bright) or its profile (dark)."""
    intensity = intensity if polarity == "bright" else 1.0
    if n_beads is None:
        return _render_filament(nodes_xy, radius, intensity, shape)
    return intensity * _render_beads(_bead_centres(nodes_xy, n_beads, radius), radius, shape,
                                     psf_sigma)


def _finish(img, rng, noise, bit_depth, read_rng=None):
    """Shot + read noise, saturation at 1 and quantisation; the read noise from ``read_rng``
    (default ``rng``, after the shot noise)."""
    if noise > 0:
        gain = noise**2 / 2.0  # half the variance at full scale from shot noise ...
        img = gain * rng.poisson(np.clip(img, 0.0, None) / gain)
        read_rng = rng if read_rng is None else read_rng
        img = img + read_rng.normal(0.0, noise / np.sqrt(2.0), img.shape)  # ... half from read
    img = np.clip(img, 0.0, 1.0)
    if bit_depth is not None:
        levels = 2.0 ** int(bit_depth) - 1.0
        img = np.rint(img * levels) / levels
    return img


def _check_filament_options(n_beads, polarity, stuck_tracers, illumination, bleaching,
                            filament_intensity, psf_sigma=_PSF_SIGMA):
    if not (np.isfinite(psf_sigma) and psf_sigma >= 0.1):
        # below, the pixel quadrature of the disk's sharp rim would need ever more points
        raise ValueError(f"psf_sigma must be at least 0.1 px, got {psf_sigma!r}")
    if n_beads is not None and (int(n_beads) != n_beads or n_beads < 1):
        raise ValueError(f"n_beads must be None (a tube) or a positive integer, got {n_beads!r}")
    if polarity not in ("bright", "dark"):
        raise ValueError(f"polarity must be 'bright' or 'dark', got {polarity!r}")
    if polarity == "dark" and not 0 < filament_intensity <= 1:
        raise ValueError("a dark filament's filament_intensity is its absorption, in (0, 1]; "
                         f"got {filament_intensity!r}")
    if int(stuck_tracers) != stuck_tracers or stuck_tracers < 0:
        raise ValueError(f"stuck_tracers must be a non-negative integer, got {stuck_tracers!r}")
    if not (np.isfinite(illumination) and abs(illumination) < 1):
        raise ValueError(f"illumination must be a relative tilt in (-1, 1), got {illumination!r}")
    if not (np.isfinite(bleaching) and bleaching >= 0):
        raise ValueError(f"bleaching must be a non-negative rate per frame, got {bleaching!r}")


def _check_options(shape, pixel_size, dt, density, particle_diameter, depth, depth_of_field,
                   noise, background, bit_depth, bead_radius):
    if len(shape) != 2 or min(shape) < 8:
        raise ValueError(f"shape must be (rows, columns) with at least 8 pixels each, got {shape}")
    for name, val in dict(pixel_size=pixel_size, dt=dt, particle_diameter=particle_diameter,
                          depth_of_field=depth_of_field, bead_radius=bead_radius).items():
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive number, got {val!r}")
    for name, val in dict(density=density, depth=depth, noise=noise,
                          background=background).items():
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name} must be a non-negative number, got {val!r}")
    if bit_depth is not None and not (1 <= int(bit_depth) <= 32):
        raise ValueError(f"bit_depth must be None or between 1 and 32, got {bit_depth!r}")


@dataclasses.dataclass(frozen=True)
class SyntheticPair:
    """A rendered double frame with its ground truth.

    Attributes
    ----------
    frame_a, frame_b : ndarray, shape (H, W)
        Images in [0, 1] (1 = saturation).
    points_a, points_b : ndarray, shape (P, 3)
        Particle positions in metres (physical frame, see the module notes) at the two exposures;
        particles are seeded in a padded domain, so some lie outside the image.
    positions_a, positions_b : ndarray, shape (P, 2)
        The same positions in image coordinates (x, y) in pixels.
    amplitude_a, amplitude_b : ndarray, shape (P,)
        Peak intensity of each particle image (depth-of-field attenuation included).
    displacement : callable
        ``displacement(x, y) -> (u, v)``: true displacement in px/frame of a tracer starting at image
        position (x, y) in the focal plane (midpoint RK2 over ``dt``).
    pixel_size, dt, view
        The mapping used.
    filament_nodes : ndarray (n, 2) or None
        The filament's centre line (x, y) px as given.
    bead_centres : ndarray (n_beads, 2) or None
        Bead centres (x, y) px of a bead chain (None for a tube).
    """

    frame_a: np.ndarray
    frame_b: np.ndarray
    points_a: np.ndarray
    points_b: np.ndarray
    positions_a: np.ndarray
    positions_b: np.ndarray
    amplitude_a: np.ndarray
    amplitude_b: np.ndarray
    displacement: Callable
    pixel_size: float
    dt: float
    view: str
    filament_nodes: np.ndarray | None = None
    bead_centres: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class RotatingSequence:
    """Double frames of a filament rotating about a (slowly drifting) centre.

    Attributes
    ----------
    frames : ndarray, shape (n, 2, H, W)
        Double frames (frame a, frame b) in [0, 1].
    angles : ndarray, shape (n,)
        True filament angle at each frame-a exposure, degrees in the image frame (from +x towards
        +y, i.e. clockwise as displayed), modulo 180.
    centres : ndarray, shape (n, 2)
        True centre of rotation (x, y) in px at each frame-a exposure.
    times : ndarray, shape (n,)
        Frame-a exposure times, s.
    corotating_displacement : callable
        ``corotating_displacement(x, y, frame=0) -> (u, v)``: true displacement (px/frame) of a
        tracer in the focal plane at co-rotating image position (x, y) (px, centre of rotation at
        the origin, filament's mid-part along +x), expressed in the co-rotating image axes, for
        double frame ``frame``. This is what :func:`piv.corotating_average` estimates.
    pixel_size, dt, view, frequency, frame_rate
        The parameters used.
    filament_nodes : ndarray (n, N, 2)
        True centre line (x, y) px of the filament at each frame-a exposure, tip to tip.
    bead_centres : ndarray (n, n_beads, 2) or None
        True bead centres (x, y) px at each frame-a exposure (None for a tube).
    """

    frames: np.ndarray
    angles: np.ndarray
    centres: np.ndarray
    times: np.ndarray
    corotating_displacement: Callable
    pixel_size: float
    dt: float
    view: str
    frequency: float
    frame_rate: float
    filament_nodes: np.ndarray | None = None
    bead_centres: np.ndarray | None = None


def _seed_and_move(rng, vel_t, t0, shape, pad, density, z_lo, z_hi, ps, sgn, dt):
    h, w = shape
    area = (h + 2 * pad) * (w + 2 * pad)
    n = int(np.rint(density * area))
    xy = rng.uniform(-pad - 0.5, [w - 0.5 + pad, h - 0.5 + pad], size=(n, 2))
    z = rng.uniform(z_lo, z_hi, size=n)
    pts_a = np.column_stack([xy[:, 0] * ps, sgn * xy[:, 1] * ps, z])
    pts_b = _rk2(vel_t, pts_a, t0, dt) if n else pts_a.copy()
    return pts_a, pts_b


def _to_image(pts, ps, sgn):
    return np.column_stack([pts[:, 0] / ps, sgn * pts[:, 1] / ps])


def _amplitudes(z, focal_plane, depth_of_field, intensity):
    # e^-2 full width of the depth of field: amplitude exp(-8 (z - z0)^2 / dof^2).
    return intensity * np.exp(-8.0 * (z - focal_plane) ** 2 / depth_of_field**2)


def _pad_for(vel_t, t0, shape, ps, sgn, dt, focal_plane, sigma, extra_px=0.0):
    """Seeding margin: particle patch + the largest displacement on a coarse grid (+ extra)."""
    h, w = shape
    gy, gx = np.meshgrid(np.linspace(0, h - 1, 12), np.linspace(0, w - 1, 12), indexing="ij")
    pts = np.column_stack([gx.ravel() * ps, sgn * gy.ravel() * ps,
                           np.full(gx.size, focal_plane)])
    d = np.abs(vel_t(pts, t0)) * dt / ps
    dmax = float(np.nanmax(d[:, :2])) if d.size else 0.0
    return int(np.ceil(3.0 * sigma + 2 + 1.5 * dmax + extra_px))


def synthetic_pair(
    velocity_fn: Callable,
    shape: tuple[int, int] = (256, 256),
    *,
    pixel_size: float = 1.0e-6,
    dt: float = 1.0e-3,
    view: str = "below",
    density: float = 0.02,
    particle_diameter: float = 3.0,
    depth: float = 5.0e-6,
    focal_plane: float = 10.0e-6,
    depth_of_field: float = 5.0e-6,
    intensity: float = 0.8,
    noise: float = 0.05,
    background: float = 0.05,
    bit_depth: int | None = 12,
    filament_nodes=None,
    bead_radius: float = 3.0,
    filament_intensity: float = 1.0,
    n_beads: int | None = None,
    polarity: str = "bright",
    stuck_tracers: int = 0,
    illumination: float = 0.0,
    psf_sigma: float = _PSF_SIGMA,
    seed: int = 0,
) -> SyntheticPair:
    """Render a synthetic µPIV double frame of tracers moving in a 3-D velocity field.

    Tracers are seeded uniformly (``density`` per pixel of the image, in a slab of thickness
    ``depth`` centred on ``focal_plane``), moved over ``dt`` by a midpoint RK2 step of the full 3-D
    velocity (so they may leave the focal plane), and imaged as pixel-integrated (erf) Gaussians
    whose peak falls off as a Gaussian of the distance from the focal plane.

    Parameters
    ----------
    velocity_fn : callable
        ``velocity_fn(points) -> velocities``, points (P, 3) in metres in the physical frame (see
        the module notes for the image <-> physical mapping), velocities (P, 3) in m/s.
    shape : (int, int)
        Image shape (rows, columns).
    pixel_size : float
        Metres per pixel in the object plane.
    dt : float
        Time between the two exposures, s.
    view : {"below", "above"}
        ``"below"``: Y = +y * pixel_size (inverted microscope, mirrored image);
        ``"above"``: Y = -y * pixel_size.
    density : float
        Particles per pixel of image area (all depths together).
    particle_diameter : float
        e^-2 diameter of a particle image, px (Gaussian sigma = diameter / 4).
    depth : float
        Thickness of the seeded slab, m, centred on ``focal_plane``.
    focal_plane : float
        Height Z of the focal plane above the wall, m.
    depth_of_field : float
        e^-2 full width of the intensity fall-off with distance from the focal plane, m: the peak
        is ``intensity * exp(-8 (Z - focal_plane)^2 / depth_of_field^2)``.
    intensity : float
        Peak of an in-focus particle image (before pixel integration), in units of full scale.
    noise : float
        Noise standard deviation at full scale; half the variance is shot noise (Poisson, so it
        scales with the signal), half Gaussian read noise. 0 for none.
    background : float
        Uniform background level.
    bit_depth : int or None
        Quantisation to ``2**bit_depth`` levels (None: none). Images saturate at 1.
    filament_nodes : array (n, 2), optional
        Image positions (x, y) in px of the centre line of a filament (in order along it), drawn
        on both frames as a tube with a Gaussian cross-section or as a chain of beads.
    bead_radius : float
        Tube: e^-2 half-width of the filament's cross-section, px. Bead chain: the beads' radius.
    filament_intensity : float
        Brightness of the filament's ridge (bright) or its absorption in (0, 1] (dark: the
        background under the filament is multiplied by ``1 - filament_intensity``; the tracers
        behind it are hidden).
    n_beads : int, optional
        Draw a chain of ``n_beads`` uniform disks of radius ``bead_radius`` along the centre
        line, equally spaced in arc length, the end beads' rims at the tips, as a microscope
        images them: convolved with a Gaussian PSF (``psf_sigma``) and integrated over each
        pixel; ``bead_radius`` is the physical edge (the half-maximum contour lies about
        ``(psf_sigma^2 + 1/12) / (2 bead_radius)`` inside it). Neighbours are
        ``(L - 2 n_beads bead_radius) / (n_beads - 1)`` px apart (surface to surface). None: a
        tube.
    polarity : {"bright", "dark"}
        Filament brighter than the background (fluorescence) or darker (bright field: use a
        ``background`` well above 0).
    stuck_tracers : int
        Number of tracers stuck to the filament's surface (peak ``intensity``, drawn on top).
    illumination : float
        Uneven illumination: the whole image is multiplied by a tilt from ``1 - illumination`` to
        ``1 + illumination`` across its diagonal.
    psf_sigma : float
        Sigma of the Gaussian PSF that blurs a bead chain, px (at least 0.1).
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same images.

    Returns
    -------
    SyntheticPair

    Examples
    --------
    >>> import numpy as np, piv
    >>> shift = lambda p: np.tile([2.0e-3, 1.0e-3, 0.0], (len(p), 1))   # m/s
    >>> pair = piv.synthetic_pair(shift, (64, 64), pixel_size=1e-6, dt=1e-3, seed=1)
    >>> pair.frame_a.shape
    (64, 64)
    >>> [float(d[0]) for d in pair.displacement(np.array([10.0]), np.array([10.0]))]
    [2.0, 1.0]
    """
    shape = tuple(int(s) for s in shape)
    _check_options(shape, pixel_size, dt, density, particle_diameter, depth, depth_of_field,
                   noise, background, bit_depth, bead_radius)
    _check_filament_options(n_beads, polarity, stuck_tracers, illumination, 0.0,
                            filament_intensity, psf_sigma)
    sgn = _view_sign(view)
    ps = float(pixel_size)
    sigma = particle_diameter / 4.0

    def vel_t(p, t):
        return _call_velocity(velocity_fn, p)

    rng = np.random.default_rng(seed)
    pad = _pad_for(vel_t, 0.0, shape, ps, sgn, dt, focal_plane, sigma)
    pts_a, pts_b = _seed_and_move(rng, vel_t, 0.0, shape, pad, density,
                                  focal_plane - depth / 2, focal_plane + depth / 2, ps, sgn, dt)
    xy_a, xy_b = _to_image(pts_a, ps, sgn), _to_image(pts_b, ps, sgn)
    amp_a = _amplitudes(pts_a[:, 2], focal_plane, depth_of_field, intensity)
    amp_b = _amplitudes(pts_b[:, 2], focal_plane, depth_of_field, intensity)
    beads = None
    if filament_nodes is not None:
        beads = np.asarray(filament_nodes, dtype=float)
        if beads.ndim != 2 or beads.shape[1] != 2 or not np.all(np.isfinite(beads)):
            raise ValueError(f"filament_nodes must be a finite (n, 2) array, got {beads.shape}")
    fil = (_filament_image(beads, n_beads, bead_radius, filament_intensity, shape, polarity,
                           psf_sigma) if beads is not None else np.zeros(shape))
    stuck = np.zeros(shape)
    if beads is not None and stuck_tracers:
        # their own stream, so that adding them leaves the free tracers and the noise unchanged
        own = np.random.default_rng([seed, 1])
        xy = _stuck_offsets(own, int(stuck_tracers), n_beads, bead_radius, beads, sigma)
        stuck = _render_particles(xy, np.full(len(xy), intensity), shape, sigma)
    light = _illumination(shape, illumination)
    frames = []
    for xy, amp in ((xy_a, amp_a), (xy_b, amp_b)):
        img = _compose(_render_particles(xy, amp, shape, sigma), fil, stuck, background,
                       polarity, filament_intensity, light)
        frames.append(_finish(img, rng, noise, bit_depth))

    def displacement(x, y):
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        p = np.column_stack([x.ravel() * ps, sgn * y.ravel() * ps,
                             np.full(x.size, focal_plane)])
        q = _rk2(vel_t, p, 0.0, dt)
        d = _to_image(q, ps, sgn) - _to_image(p, ps, sgn)
        return d[:, 0].reshape(x.shape), d[:, 1].reshape(x.shape)

    bead_xy = (None if beads is None or n_beads is None
               else _bead_centres(beads, int(n_beads), bead_radius))
    return SyntheticPair(frames[0], frames[1], pts_a, pts_b, xy_a, xy_b, amp_a, amp_b,
                         displacement, ps, float(dt), view, beads, bead_xy)


def rotating_sequence(
    velocity_fn_corotating: Callable,
    nodes_corotating,
    frequency: float,
    frame_rate: float,
    n_frames: int,
    *,
    shape: tuple[int, int] = (256, 256),
    centre=None,
    drift=(0.0, 0.0),
    initial_angle: float = 0.0,
    pixel_size: float = 1.0e-6,
    dt: float = 1.0e-3,
    view: str = "below",
    density: float = 0.02,
    particle_diameter: float = 3.0,
    depth: float = 5.0e-6,
    focal_plane: float = 10.0e-6,
    depth_of_field: float = 5.0e-6,
    intensity: float = 0.8,
    noise: float = 0.05,
    background: float = 0.05,
    bit_depth: int | None = 12,
    bead_radius: float = 3.0,
    filament_intensity: float = 1.0,
    n_beads: int | None = None,
    polarity: str = "bright",
    stuck_tracers: int = 0,
    illumination: float = 0.0,
    bleaching: float = 0.0,
    psf_sigma: float = _PSF_SIGMA,
    seed: int = 0,
) -> RotatingSequence:
    """Render double frames of tracers around a filament rotating at ``frequency``.

    The filament turns counter-clockwise seen from +Z at ``frequency`` Hz (physical angle
    ``phi(t) = phi0 + 2 pi f t``); in the image this is ``+phi`` (clockwise as displayed) for
    ``view="below"`` and ``-phi`` for ``view="above"``. Double frame k is exposed at
    ``t_k = k / frame_rate`` (frame a) and ``t_k + dt`` (frame b), so the angle advances by
    ``360 f / frame_rate`` degrees per double frame and only a few distinct angles (mod 180)
    appear when ``2 f / frame_rate`` is rational with a small denominator: e.g. with
    ``frame_rate = 6`` Hz, ``f = 3`` gives 1 angle, ``f = 1.5`` gives 2, ``f = 1`` gives 3 and
    ``f = 0.5`` or ``f = 2.5`` gives 6. Each double frame has its own fresh seeding.

    Parameters
    ----------
    velocity_fn_corotating : callable
        ``fn(points) -> velocities``: points (P, 3) in metres in the co-rotating frame (centre of
        rotation at the origin, filament's mid-part along +X, Z the height above the wall); returns
        the lab-frame fluid velocity (P, 3) m/s at the instant the filament has that orientation,
        in the co-rotating axes. It is rotated into the lab frame at every instant.
    nodes_corotating : array (n, 2) or (n, 3)
        Filament centre line in the co-rotating frame, metres (only X, Y are used), in order along
        the filament; drawn at the rotated positions as a tube (e^-2 half-width ``bead_radius``
        px) or, with ``n_beads``, as a chain of beads of radius ``bead_radius``.
    frequency : float
        Rotation frequency, Hz (positive: counter-clockwise seen from +Z).
    frame_rate : float
        Double frames per second.
    n_frames : int
        Number of double frames.
    shape : (int, int)
        Image shape.
    centre : (float, float), optional
        Centre of rotation (x, y) in px at t = 0; default the image centre.
    drift : (float, float)
        Slow drift of the centre, px per double frame (vx, vy).
    initial_angle : float
        Filament angle at t = 0 in the image frame, degrees.
    pixel_size, dt, view, density, particle_diameter, depth, focal_plane, depth_of_field, \
intensity, noise, background, bit_depth, bead_radius, filament_intensity, n_beads, polarity, \
illumination, psf_sigma
        As in :func:`synthetic_pair`.
    stuck_tracers : int
        Number of tracers stuck to the filament, at fixed places on its surface for the whole
        sequence (they turn with it).
    bleaching : float
        Photobleaching rate per double frame: the filament's and the tracers' brightness (not the
        background) in double frame k is multiplied by ``exp(-bleaching k)``.
    seed : int
        Seed; each double frame's tracers get an independent child stream, each image's shot
        and read noise their own streams (``default_rng([seed, 2, k, j])`` and ``[seed, 3, k,
        j]``, frame k, image j): two sequences of one seed that differ only in the filament
        share the read noise, and the shot noise up to the first pixel (row-major) where the
        images differ.

    Returns
    -------
    RotatingSequence

    Examples
    --------
    >>> import numpy as np, piv
    >>> nodes = np.column_stack([np.linspace(-30e-6, 30e-6, 40), np.zeros(40)])
    >>> spin = lambda q: np.zeros_like(q)
    >>> seq = piv.rotating_sequence(spin, nodes, frequency=1.0, frame_rate=6.0, n_frames=6,
    ...                             shape=(96, 96), seed=0)
    >>> np.round(seq.angles, 6).tolist()
    [0.0, 60.0, 120.0, 0.0, 60.0, 120.0]
    """
    shape = tuple(int(s) for s in shape)
    _check_options(shape, pixel_size, dt, density, particle_diameter, depth, depth_of_field,
                   noise, background, bit_depth, bead_radius)
    _check_filament_options(n_beads, polarity, stuck_tracers, illumination, bleaching,
                            filament_intensity, psf_sigma)
    sgn = _view_sign(view)
    n_frames = int(n_frames)
    if n_frames < 1:
        raise ValueError(f"n_frames must be at least 1, got {n_frames}")
    if not (np.isfinite(frame_rate) and frame_rate > 0) or not np.isfinite(frequency):
        raise ValueError("frame_rate must be positive and frequency finite")
    nodes = np.asarray(nodes_corotating, dtype=float)
    if nodes.ndim != 2 or nodes.shape[1] not in (2, 3) or not np.all(np.isfinite(nodes)):
        raise ValueError(f"nodes_corotating must be a finite (n, 2) or (n, 3) array, "
                         f"got shape {nodes.shape}")
    ps = float(pixel_size)
    h, w = shape
    c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0] if centre is None else centre, dtype=float)
    drift = np.asarray(drift, dtype=float)
    if c0.shape != (2,) or drift.shape != (2,):
        raise ValueError("centre and drift must be pairs (x, y)")
    sigma = particle_diameter / 4.0
    phi0 = sgn * np.deg2rad(initial_angle)
    omega = 2.0 * np.pi * frequency

    def phi(t):
        return phi0 + omega * t

    def centre_px(t):
        return c0 + drift * t * frame_rate

    def centre_phys(t):
        c = centre_px(t)
        return np.array([c[0] * ps, sgn * c[1] * ps])

    def vel_t(p, t):
        rot = _rot2(phi(t))
        q = p.copy()
        q[:, :2] = (p[:, :2] - centre_phys(t)) @ rot  # R(-phi) (P - C), row-vector form
        wq = _call_velocity(velocity_fn_corotating, q)
        out = wq.copy()
        out[:, :2] = wq[:, :2] @ rot.T  # R(phi) w
        return out

    times = np.arange(n_frames) / frame_rate
    angles = np.mod(np.rad2deg(sgn * phi(times)), 180.0)
    angles = np.where(np.isclose(angles, 180.0, rtol=0, atol=1e-9), 0.0, angles)
    centres = np.array([centre_px(t) for t in times])
    nodes_xy = nodes[:, :2] / ps * np.array([1.0, sgn])  # co-rotating image coordinates
    streams = np.random.SeedSequence(seed).spawn(n_frames)
    # tracers stuck to the filament: fixed co-rotating places, from their own stream
    stuck_xy = _stuck_offsets(np.random.default_rng([seed, 1]), int(stuck_tracers), n_beads,
                              bead_radius, nodes_xy, sigma)
    light = _illumination(shape, illumination)
    true_nodes = np.array([nodes_xy @ _rot2(sgn * phi(t)).T + centre_px(t) for t in times])
    true_beads = None
    if n_beads is not None:
        bead_xy = _bead_centres(nodes_xy, int(n_beads), bead_radius)
        true_beads = np.array([bead_xy @ _rot2(sgn * phi(t)).T + centre_px(t) for t in times])
    frames = np.empty((n_frames, 2, h, w))
    for k, t in enumerate(times):
        rng = np.random.default_rng(streams[k])
        pad = _pad_for(vel_t, t, shape, ps, sgn, dt, focal_plane, sigma)
        pts_a, pts_b = _seed_and_move(rng, vel_t, t, shape, pad, density,
                                      focal_plane - depth / 2, focal_plane + depth / 2,
                                      ps, sgn, dt)
        fade = np.exp(-bleaching * k)
        for j, (pts, tj) in enumerate(((pts_a, t), (pts_b, t + dt))):
            turn = _rot2(sgn * phi(tj)).T
            beads = nodes_xy @ turn + centre_px(tj)
            strength = filament_intensity * (fade if polarity == "bright" else 1.0)
            fil = _filament_image(beads, n_beads, bead_radius, strength, shape, polarity,
                                  psf_sigma)
            amp = _amplitudes(pts[:, 2], focal_plane, depth_of_field, intensity) * fade
            img = _render_particles(_to_image(pts, ps, sgn), amp, shape, sigma)
            stuck = (_render_particles(stuck_xy @ turn + centre_px(tj),
                                       np.full(len(stuck_xy), intensity * fade), shape, sigma)
                     if len(stuck_xy) else 0.0)
            # shot and read noise from their own streams per image: numpy's Poisson sampler
            # draws a number of variates that depends on the image, so a shared stream would
            # make all later noise depend on the images drawn before (with or without the
            # filament, say). Now two draws of one seed share the read noise, and the shot noise
            # up to the first pixel (row-major) where their images differ
            frames[k, j] = _finish(_compose(img, fil, stuck, background, polarity,
                                            filament_intensity, light),
                                   np.random.default_rng([seed, 2, k, j]), noise, bit_depth,
                                   read_rng=np.random.default_rng([seed, 3, k, j]))

    def corotating_displacement(x, y, frame=0):
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        t = times[frame]
        rot_img = _rot2(sgn * phi(t))
        q = np.column_stack([x.ravel(), y.ravel()])
        lab = q @ rot_img.T + centre_px(t)
        p = np.column_stack([lab[:, 0] * ps, sgn * lab[:, 1] * ps,
                             np.full(x.size, focal_plane)])
        d = _to_image(_rk2(vel_t, p, t, dt), ps, sgn) - lab
        d = d @ rot_img  # back into the co-rotating image axes: R(-theta) d
        return d[:, 0].reshape(x.shape), d[:, 1].reshape(x.shape)

    return RotatingSequence(frames, angles, centres, times, corotating_displacement, ps,
                            float(dt), view, float(frequency), float(frame_rate), true_nodes,
                            true_beads)
