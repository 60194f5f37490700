"""The phase lag between the rotating field and the filament, from the frame angles.

When the acquisition records the field's phase (a trigger, or the coil current sampled with the
camera), the angle by which the field leads the filament is a measurement of its own: in the
co-rotating flow the data no longer know where the field points, and the lag is what separates
the bending modulus from the magnetisation (issue 15, README "Determining A and M").

Conventions. Filament angles come from :func:`piv.rotation_angles`: degrees in the image frame
(from +x towards +y, i.e. clockwise as displayed), modulo 180. The field's phase is its direction
in the physical frame of :mod:`piv._physical` (from +X towards +Y, counter-clockwise seen from
+z; +X is the image's right in both views), in radians. :func:`physical_angle` is the one place
where an image angle becomes a physical one: the view from below mirrors the image (Y = +y), so
the physical angle is the image angle; from above (Y = -y) it is minus the image angle. The lag
is reported as :attr:`jaxfil.SteadyState.phase_lag` is defined: field angle minus filament
angle, counter-clockwise positive seen from +z, so that it is positive for a filament trailing a
counter-clockwise field (positive frequency) and negative for a clockwise one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._physical import _VIEWS

__all__ = ["PhaseLag", "phase_lag", "physical_angle"]


class PhaseLag(NamedTuple):
    """A measured phase lag (what :func:`inverse.fit` takes in ``phase_lags=``).

    **Fields:**
    - `value`: mean angle by which the field leads the filament's mid-part (rad, in
      [-pi/2, pi/2), counter-clockwise positive seen from +z).
    - `stderr`: its standard error (rad): the sd of the per-frame lags over sqrt(n_frames), the
      frames taken as independent, and the systematic ``angle_accuracy`` in quadrature.
    - `per_frame`: (n,) the lag of each frame (rad), reduced to within a quarter turn of `value`.
    - `n_frames`: number of frames.
    """

    value: float
    stderr: float
    per_frame: np.ndarray
    n_frames: int


def _wrap_half_turn(angle):
    """Angles (rad) reduced to [-pi/2, pi/2): a filament looks the same after a half turn."""
    return angle - np.pi * np.round(angle / np.pi)


def physical_angle(image_angle, view="below"):
    """An angle in the image frame (degrees, clockwise as displayed) as a physical one (rad,
    counter-clockwise seen from +z), for the view of :func:`piv.to_physical`.

    Parameters
    ----------
    image_angle : float or array
        Degrees from +x (columns) towards +y (rows, down), as :func:`piv.rotation_angles` gives.
    view : {"below", "above"}
        ``"below"``: through the wall (inverted microscope; the image is mirrored and its y is
        +Y), ``"above"``: from the fluid side (its y is -Y).

    Returns
    -------
    angle : float or ndarray
        Radians from +X towards +Y.

    Examples
    --------
    >>> import numpy as np, piv
    >>> round(float(np.rad2deg(piv.physical_angle(30.0, view="above"))), 9)
    -30.0
    """
    if view not in _VIEWS:
        raise ValueError(f"view must be one of {_VIEWS}, got {view!r}")
    sign = 1.0 if view == "below" else -1.0
    return sign * np.deg2rad(np.asarray(image_angle, dtype=float))


def _as_series(value, name, n=None):
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D series, one value per frame, got shape "
                         f"{arr.shape}")
    if n is not None and arr.size != n:
        raise ValueError(f"{name} has {arr.size} entries for {n} frame angles: give one per "
                         "frame")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got non-finite entries at "
                         f"{np.flatnonzero(~np.isfinite(arr)).tolist()}")
    return arr


def phase_lag(angles, field_phase=None, *, start_phase=None, frequency=None, times=None,
              exposure=0.0, view="below", angle_accuracy=0.0) -> PhaseLag:
    """Phase lag of a steadily rotating filament behind the field, with its standard error.

    For each frame, the field's direction at mid-exposure minus the filament's direction
    (:func:`physical_angle` of its image angle), reduced modulo a half turn (the filament's
    symmetry); the lag is their circular mean (over doubled angles) and the standard error the sd
    of the per-frame lags about it over sqrt(n).

    Parameters
    ----------
    angles : array (n,)
        Filament angle of each frame, degrees, image frame, modulo 180 (from
        :func:`piv.rotation_angles`, which the co-rotating average must also have used).
    field_phase : array (n,), optional
        The field's direction at mid-exposure of each frame, radians, physical frame
        (counter-clockwise seen from +z, from +X = the image's right). Either this, or
        `start_phase`, `frequency` and `times`.
    start_phase : float, optional
        Field direction at t = 0, radians, physical frame.
    frequency : float, optional
        Field frequency, Hz, counter-clockwise seen from +z positive (as in
        :func:`jaxfil.steady_state` and :func:`inverse.fit`).
    times : array (n,), optional
        Start of each frame's exposure, seconds.
    exposure : float
        Exposure time, seconds: the field is taken at ``times + exposure / 2``.
    view : {"below", "above"}
        As in :func:`piv.to_physical`.
    angle_accuracy : float
        Systematic error (sd, degrees) of the filament's absolute direction, common to all frames
        and so not reduced by averaging (e.g. :func:`piv.rotation_angles` takes it from one
        composite image: ~0.1 degree for a 60-px filament, ~0.4 for a 40-px one on synthetic
        images), or of the field phase's zero; added in quadrature to the standard error.

    Returns
    -------
    PhaseLag
        ``value`` and ``stderr`` in radians (the convention of
        :attr:`jaxfil.SteadyState.phase_lag`), the per-frame lags and their number.

    Raises
    ------
    ValueError
        For series of different lengths, fewer than 2 frames, non-finite values, both or neither
        ways of giving the field phase, or a bad view.

    Examples
    --------
    >>> import numpy as np, piv
    >>> t = np.arange(8) / 50.0
    >>> img = np.rad2deg(2 * np.pi * 3.0 * t) % 180      # filament angle, view from below
    >>> lag = piv.phase_lag(img, start_phase=0.3, frequency=3.0, times=t, view="below")
    >>> round(lag.value, 6), lag.stderr < 1e-9
    (0.3, True)
    """
    theta_img = _as_series(angles, "angles")
    n = theta_img.size
    if n < 2:
        raise ValueError(f"phase_lag needs at least 2 frame angles for a standard error, got {n}")
    by_clock = start_phase is not None or frequency is not None or times is not None
    if (field_phase is None) == (not by_clock):
        raise ValueError("give the field phase either per frame (field_phase=) or as "
                         "start_phase=, frequency= and times=, not both or neither")
    if field_phase is not None:
        phi = _as_series(field_phase, "field_phase", n)
    else:
        if start_phase is None or frequency is None or times is None:
            raise ValueError("the field phase from a clock needs start_phase= (rad), "
                             "frequency= (Hz) and times= (s), all three")
        if not (np.isfinite(start_phase) and np.isfinite(frequency) and frequency != 0):
            raise ValueError(f"start_phase must be finite and frequency finite and non-zero, "
                             f"got {start_phase}, {frequency}")
        if not (np.isfinite(exposure) and exposure >= 0):
            raise ValueError(f"exposure must be a non-negative time (s), got {exposure}")
        t_mid = _as_series(times, "times", n) + 0.5 * float(exposure)
        phi = float(start_phase) + 2.0 * np.pi * float(frequency) * t_mid
    lags = _wrap_half_turn(phi - physical_angle(theta_img, view))
    centre = 0.5 * np.angle(np.mean(np.exp(2j * lags)))
    dev = _wrap_half_turn(lags - centre)
    value = float(_wrap_half_turn(centre + np.mean(dev)))
    if not (np.isfinite(angle_accuracy) and angle_accuracy >= 0):
        raise ValueError(f"angle_accuracy must be a non-negative angle (degrees), got "
                         f"{angle_accuracy}")
    stderr = float(np.hypot(np.std(dev, ddof=1) / np.sqrt(n), np.deg2rad(angle_accuracy)))
    return PhaseLag(value, stderr, value + _wrap_half_turn(lags - value), n)
