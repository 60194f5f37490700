"""Near-wall resistive-force-theory coefficients of a slender rod parallel to a no-slip wall.

Following the matched-asymptotics construction of Koens & Montenegro-Johnson (2021): the local drag
is the composite of an inner solution (a 2-D cylinder parallel to the wall, exact in bipolar
coordinates: ``cosh^-1(h/a)``) and an outer solution (slender-body theory of a rod of length L
with Blake's image system at distance 2h, evaluated at the rod's midpoint), minus their common
overlap ``ln(2h/a)``. Writing ``zeta_par = 2 pi eta / c_par`` and ``zeta_perp = 4 pi eta / c_perp``:

    c_par  = [cosh^-1(h/a) - ln(2h/a)] + ln(L/a) - 1/2 - asinh(L/4h) + (s + s^3)/4
    c_perp = [cosh^-1(h/a) - ln(2h/a)] + ln(L/a) + 1/2 - asinh(L/4h) - s/2
    s      = (L/2) / sqrt(L^2/4 + 4 h^2)

Limits: h -> inf gives the unbounded values 2 pi eta/(ln(L/a) - 1/2) and 4 pi eta/(ln(L/a) + 1/2);
a << h << L gives the classical near-wall values 2 pi eta/ln(2h/a) and 4 pi eta/ln(2h/a)
(Katz, Blake & Paveri-Fontana 1975); h -> a gives the lubrication divergence of the inner solution.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._checks import check, is_traced


def _acosh_minus_log2x(x):
    """cosh^-1(x) - ln(2x), stable for large x and exactly 0 at x = inf."""
    return _acosh_minus_log2x_of_inverse(1.0 / x)


def _acosh_minus_log2x_of_inverse(inv_x):
    """cosh^-1(1/y) - ln(2/y) at y = 1/x: smooth (also in its derivative) down to y = 0."""
    return jnp.log1p(jnp.sqrt(1.0 - inv_x**2)) - jnp.log(2.0)


def drag_log_factors(length, radius, height):
    """The dimensionless factors ``(c_par, c_perp)`` with ``zeta_par = 2 pi eta / c_par`` and
    ``zeta_perp = 4 pi eta / c_perp``. Inputs in metres; ``height=inf`` is the unbounded fluid."""
    length, radius, height = (jnp.asarray(v, dtype=float) for v in (length, radius, height))
    valid = (height > radius) & (radius > 0) & (length > 0)
    # Substitute harmless values where invalid so that neither values nor gradients become NaN;
    # the caller reports the invalid input.
    h = jnp.where(valid, height, 2.0 * jnp.abs(radius) + 1.0)
    a = jnp.where(valid, radius, 1.0)
    ell = jnp.where(valid, length, 10.0)
    # Everything in terms of the inverse height, which is 0 (not inf) for the unbounded fluid:
    # written with h itself, the derivatives at h = inf were 0 * inf = NaN.
    inv_h = 1.0 / h
    inner = _acosh_minus_log2x_of_inverse(a * inv_h)
    image = jnp.arcsinh(ell * inv_h / 4.0)
    s = ell * inv_h / jnp.sqrt((ell * inv_h) ** 2 + 16.0)
    log_la = jnp.log(ell / a)
    c_par = inner + log_la - 0.5 - image + (s + s**3) / 4.0
    c_perp = inner + log_la + 0.5 - image - s / 2.0
    return c_par, c_perp, valid & (c_par > 0) & (c_perp > 0)


def drag_law_valid(length, radius, height):
    """Whether the near-wall slender-body drag law applies (a traced boolean, for use inside jit).

    **Arguments:** rod length L, radius a and height h of the centre line (m; ``jnp.inf`` for an
    unbounded fluid), broadcast together.

    **Returns:** True where h > a > 0, L > 0 and both drag coefficients come out positive (the rod
    is slender enough); :func:`drag_coefficients` raises where it is False.
    """
    return drag_log_factors(length, radius, height)[2]


def _check_eagerly(length, radius, height, viscosity, valid):
    """One ValueError naming the argument, its unit and what to do (concrete inputs only;
    ``valid`` as computed by :func:`drag_coefficients`)."""
    for name, value, unit in (("length", length, "m"), ("radius", radius, "m"),
                              ("viscosity", viscosity, "Pa s, e.g. 1e-3 for water")):
        v = np.asarray(value, dtype=float)
        if np.any(~np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"drag_coefficients: {name} must be positive and finite ({unit}), "
                             f"got {value}")
    h, a = np.asarray(height, dtype=float), np.asarray(radius, dtype=float)
    if np.any(np.isnan(h)) or np.any(h <= a):
        raise ValueError(f"height must exceed the radius (got height={height}, radius={radius});"
                         " the rod would touch or cross the wall. The height is that of the centre"
                         " line above the wall, in metres")
    if not bool(jnp.all(valid)):  # what is left: no positive drag from the slender-body law
        raise ValueError(f"drag_coefficients: the rod is not slender enough (length={length} m, "
                         f"radius={radius} m) for the slender-body drag law; it needs "
                         "length >> radius (ln(L/a) well above 1/2)")


def drag_coefficients(length, radius, height, viscosity):
    """Resistive-force coefficients per unit length of a slender rod parallel to a no-slip wall.

    **Arguments:**
    - `length`: rod length L (m).
    - `radius`: rod radius a (m).
    - `height`: height h of the centre line above the wall (m); ``jnp.inf`` for an unbounded fluid.
      Must exceed the radius.
    - `viscosity`: dynamic viscosity eta (Pa s).

    **Returns:** ``(zeta_par, zeta_perp)`` in Pa s (force per length per velocity): drag against
    motion along the rod's axis and perpendicular to it (in the plane parallel to the wall).

    Invalid input (h <= a, non-positive L, a or eta, or a slenderness for which the slender-body
    expansion gives no positive drag) raises ``ValueError``; inside ``jit`` the compiled function
    raises at run time.
    """
    viscosity = jnp.asarray(viscosity, dtype=float)
    c_par, c_perp, valid = drag_log_factors(length, radius, height)
    valid = valid & (viscosity > 0)
    if not is_traced(length, radius, height, viscosity):
        _check_eagerly(length, radius, height, viscosity, valid)
    c_par = check(c_par, ~valid, "drag_coefficients: need height > radius > 0, length > 0 and "
                  "viscosity > 0 with a slender rod (ln(L/a) large enough)")
    zeta_par = 2.0 * jnp.pi * viscosity / c_par
    zeta_perp = 4.0 * jnp.pi * viscosity / c_perp
    return zeta_par, zeta_perp
