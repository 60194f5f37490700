"""The one conversion between image coordinates (pixels) and the physical frame (metres).

Image frame: x along columns (right), y along rows (down), u, v in pixels per frame; it is
left-handed when seen by the viewer. Physical frame: right-handed, wall at z = 0, +z up into the
fluid, X and Y in metres in the wall plane, velocities in m/s.

* ``view="above"`` (camera above the wall looking down, -z): the image's right is +X and the image's
  up (decreasing row) is +Y, so ``X = (x - x0) s``, ``Y = -(y - y0) s``, ``u_X = u s / dt``,
  ``u_Y = -v s / dt``.
* ``view="below"`` (inverted microscope looking up through the wall, +z): the image is mirrored,
  the image's right is +X and the image's *down* is +Y, so ``Y = +(y - y0) s`` and ``u_Y = +v s / dt``.

A counter-clockwise rotation seen from +z (positive angular velocity in ``jaxfil``) therefore looks
counter-clockwise on screen in a view from above, but clockwise in a view from below.
"""

from __future__ import annotations

import numpy as np

from ._field import VectorField

__all__ = ["to_physical", "to_pixels"]

_VIEWS = ("below", "above")
_MAX_PIXEL_SIZE = 1e-3  # m per pixel in the object plane; larger is a unit mistake (µm as m)


def _check(pixel_size, dt, view, origin):
    if not (np.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"pixel_size must be a positive number (metres per pixel), got {pixel_size!r}")
    if pixel_size > _MAX_PIXEL_SIZE:
        raise ValueError(f"pixel_size={pixel_size:g} m per pixel is implausible for micro-PIV "
                         f"(above {_MAX_PIXEL_SIZE:g} m): the unit is metres, e.g. "
                         f"{pixel_size:g} µm is {pixel_size:g}e-6")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number (seconds between frames), got {dt!r}")
    if view not in _VIEWS:
        raise ValueError(f"view must be one of {_VIEWS}, got {view!r}")
    origin = tuple(float(o) for o in np.ravel(origin))
    if len(origin) != 2:
        raise ValueError(f"origin must be (x0, y0), got {origin!r}")
    return float(pixel_size), float(dt), 1.0 if view == "below" else -1.0, origin


def _opt(a, scale):
    return None if a is None else np.asarray(a, dtype=float) * scale


def _centroid(field, convert):
    """The field's centroids (2, ...) through ``convert(x, y) -> (X, Y)``, or None."""
    if field.centroid is None:
        return None
    c = np.asarray(field.centroid, dtype=float)
    return np.stack(convert(c[0], c[1]))


def _spread(field, scale, sign):
    """Second moments (xx, yy, xy) of the positions scaled by ``scale**2``; the mirror flips
    the sign of xy."""
    if field.spread is None:
        return None
    m = np.asarray(field.spread, dtype=float) * scale**2
    return np.stack([m[0], m[1], sign * m[2]])


def to_physical(field, pixel_size, dt, view="below", origin=(0.0, 0.0)):
    """Convert a field in pixels (image frame) to metres and m/s (physical frame).

    Parameters
    ----------
    field : VectorField
        ``unit="px"``: x, y in pixels, u, v (and stderr) in pixels per frame.
    pixel_size : float
        Size of one pixel in the object plane, metres.
    dt : float
        Time between the two frames, seconds.
    view : {"below", "above"}
        ``"below"``: imaged from below through the wall (inverted microscope), which mirrors the
        image: ``Y = +(y - y0) * pixel_size``, ``u_Y = +v * pixel_size / dt``.
        ``"above"``: imaged from above: ``Y = -(y - y0) * pixel_size``, ``u_Y = -v * pixel_size / dt``.
        In both, ``X = (x - x0) * pixel_size`` and ``u_X = u * pixel_size / dt``.
    origin : (x0, y0)
        Image position (pixels) of the physical origin, e.g. the centre of rotation.

    Returns
    -------
    VectorField
        ``unit="m"``, in the right-handed frame with z up into the fluid. ``stderr`` is scaled like
        the velocities (both components positive); ``centroid`` is converted like x, y and
        ``spread`` like their products; ``flags``, ``count`` and ``snr`` are kept.

    Examples
    --------
    A fluid rotating counter-clockwise seen from +z, omega = 1 rad/s, about the image point
    (50, 50), filmed from below at 1 µm/px and dt = 0.01 s. Seen in the image the rotation is
    clockwise on screen (y points down): at the point 10 px to the right of the centre the fluid
    moves up the image in a view from above, but down it in a view from below (v > 0):

    >>> import piv
    >>> x = np.array([[60.0]]); y = np.array([[50.0]])
    >>> img = piv.VectorField(x=x, y=y, u=np.array([[0.0]]), v=np.array([[0.1]]), unit="px")
    >>> phys = to_physical(img, pixel_size=1e-6, dt=0.01, view="below", origin=(50, 50))
    >>> print(f"{phys.x[0, 0]:.1e} {phys.v[0, 0]:.1e}")   # X = 10 µm, u_Y = +10 µm/s = omega X
    1.0e-05 1.0e-05
    """
    if not isinstance(field, VectorField):
        raise ValueError(f"field must be a VectorField, got {type(field).__name__}")
    if field.unit != "px":
        raise ValueError(f"to_physical needs a field in pixels (unit='px'), got unit={field.unit!r}")
    s, dt, sign, (x0, y0) = _check(pixel_size, dt, view, origin)
    vel = s / dt

    def convert(x, y):
        return (np.asarray(x, float) - x0) * s, sign * (np.asarray(y, float) - y0) * s

    x, y = convert(field.x, field.y)
    return field.replace(
        x=x, y=y,
        u=np.asarray(field.u, float) * vel,
        v=sign * np.asarray(field.v, float) * vel,
        stderr=_opt(field.stderr, vel),
        centroid=_centroid(field, convert), spread=_spread(field, s, sign),
        unit="m",
    )


def to_pixels(field, pixel_size, dt, view="below", origin=(0.0, 0.0)):
    """Convert a field in metres and m/s (physical frame) back to pixels (image frame).

    The exact inverse of :func:`to_physical` with the same arguments.

    Parameters
    ----------
    field : VectorField
        ``unit="m"``.
    pixel_size, dt, view, origin
        As in :func:`to_physical`.

    Returns
    -------
    VectorField
        ``unit="px"``.

    Examples
    --------
    >>> import piv
    >>> f = piv.VectorField(x=np.array([[1e-5]]), y=np.array([[2e-5]]), u=np.array([[1e-4]]),
    ...                     v=np.array([[0.0]]), unit="m")
    >>> p = to_pixels(f, pixel_size=1e-6, dt=0.01, view="above")
    >>> print(f"{p.x[0, 0]:.1f} {p.y[0, 0]:.1f} {p.u[0, 0]:.1f}")
    10.0 -20.0 1.0
    """
    if not isinstance(field, VectorField):
        raise ValueError(f"field must be a VectorField, got {type(field).__name__}")
    if field.unit != "m":
        raise ValueError(f"to_pixels needs a field in metres (unit='m'), got unit={field.unit!r}")
    s, dt, sign, (x0, y0) = _check(pixel_size, dt, view, origin)
    vel = dt / s

    def convert(x, y):
        return np.asarray(x, float) / s + x0, sign * np.asarray(y, float) / s + y0

    x, y = convert(field.x, field.y)
    return field.replace(
        x=x, y=y,
        u=np.asarray(field.u, float) * vel,
        v=sign * np.asarray(field.v, float) * vel,
        stderr=_opt(field.stderr, vel),
        centroid=_centroid(field, convert), spread=_spread(field, 1.0 / s, sign),
        unit="px",
    )
