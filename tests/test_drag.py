"""Near-wall resistive-force coefficients: limits, monotonicity, bad input, gradients.

The reference values are the classical slender-body results, not the formula under test: the
unbounded-fluid coefficients 2 pi eta/(ln(L/a) - 1/2), 4 pi eta/(ln(L/a) + 1/2) and the near-wall
ones 2 pi eta/ln(2h/a), 4 pi eta/ln(2h/a) (Katz, Blake & Paveri-Fontana 1975) for a << h << L.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil

ETA = 1e-3
L, A_RAD = 72.4e-6, 2.13e-6  # the paper's filament 0


def unbounded(length, radius, eta=ETA):
    return (2 * np.pi * eta / (np.log(length / radius) - 0.5),
            4 * np.pi * eta / (np.log(length / radius) + 0.5))


@pytest.mark.parametrize("aspect", [10.0, 34.0, 1e3, 1e6])
def test_unbounded_limit_is_exact(aspect):
    zpar, zperp = jaxfil.drag_coefficients(aspect * A_RAD, A_RAD, jnp.inf, ETA)
    want = unbounded(aspect * A_RAD, A_RAD)
    np.testing.assert_allclose([zpar, zperp], want, rtol=1e-14)


def test_converges_to_unbounded_limit_like_one_over_height():
    """Far from the wall the wall's images are weak: zeta(h) -> zeta(inf) with a 1/h correction,
    the coefficient 3L/16 (par) and 3L/8 (perp) in the log factor coming from the image terms
    (asinh(L/4h) ~ L/4h and the end factor s ~ L/4h)."""
    hs = L * np.array([1e1, 1e2, 1e3, 1e4, 1e5])
    z = np.array([jaxfil.drag_coefficients(L, A_RAD, h, ETA) for h in hs])
    z_inf = np.array(unbounded(L, A_RAD))
    excess = z - z_inf
    assert np.all(excess > 0)
    assert np.all(np.diff(excess, axis=0) < 0)
    c_inf = np.array([np.log(L / A_RAD) - 0.5, np.log(L / A_RAD) + 0.5])
    prefactor = np.array([2 * np.pi * ETA, 4 * np.pi * ETA])
    slope = prefactor * np.array([3 / 16, 3 / 8]) * L / c_inf**2  # d zeta ~ slope / h
    scaled = excess * hs[:, None] / slope
    np.testing.assert_allclose(scaled[-1], 1.0, rtol=1e-4)
    # The remaining error shrinks in proportion to L/h.
    err = np.abs(scaled - 1.0)
    assert np.all(err[1:] < err[:-1] * 0.2)


@pytest.mark.parametrize("aspect", [1e6, 1e10])
def test_classical_near_wall_limit(aspect):
    """For a << h << L the coefficients approach 2 pi eta/ln(2h/a) and 4 pi eta/ln(2h/a); the
    corrections to the log factor are O(a^2/h^2) (the exact cylinder) and O(h^2/L^2) (the ends)."""
    length = aspect * A_RAD
    h = np.sqrt(aspect) * A_RAD  # geometric mean: both corrections ~ 1/aspect
    zpar, zperp = jaxfil.drag_coefficients(length, A_RAD, h, ETA)
    log = np.log(2 * h / A_RAD)
    bound = 20.0 / aspect / log  # relative size of O(a^2/h^2 + h^2/L^2) against ln(2h/a)
    assert abs(zpar / (2 * np.pi * ETA / log) - 1) < bound
    assert abs(zperp / (4 * np.pi * ETA / log) - 1) < bound


def test_near_wall_corrections_have_the_expected_size():
    """Expansion of the log factors for a << h << L, with y = a/h and e = h/L:
    c_par = ln(2h/a) - y^2/4 - 12 e^2 + 168 e^4, c_perp = ln(2h/a) - y^2/4 - 24 e^4 (to the
    orders shown), checked where the cylinder term (y) or the end term (e) dominates."""
    a = 1e-9
    # Cylinder-dominated: y = 1e-2, e = 1e-6 (next term 3 y^4/32, relative 4e-5).
    h, length = 1e-7, 0.1
    c_par, c_perp = _log_factors(length, a, h)
    log = np.log(2 * h / a)
    np.testing.assert_allclose(c_par - log, -(a / h) ** 2 / 4, rtol=1e-4)
    np.testing.assert_allclose(c_perp - log, -(a / h) ** 2 / 4, rtol=1e-4)
    # End-dominated: y = 1e-6, e = 1e-2.
    h, length = 1e-3, 0.1
    c_par, c_perp = _log_factors(length, a, h)
    log = np.log(2 * h / a)
    e = h / length
    np.testing.assert_allclose(c_par - log, -12 * e**2 + 168 * e**4, rtol=1e-5)
    np.testing.assert_allclose(c_perp - log, -24 * e**4, rtol=2e-2)


def _log_factors(length, radius, height):
    zpar, zperp = jaxfil.drag_coefficients(length, radius, height, ETA)
    return 2 * np.pi * ETA / float(zpar), 4 * np.pi * ETA / float(zperp)


@pytest.mark.parametrize("aspect", [34.0, 100.0, 1e4])
def test_drag_decreases_monotonically_with_height(aspect):
    hs = A_RAD * np.geomspace(1.01, 1e6 * aspect, 3000)
    zpar, zperp = jax.jit(jax.vmap(
        lambda h: jaxfil.drag_coefficients(aspect * A_RAD, A_RAD, h, ETA)))(jnp.asarray(hs))
    assert np.all(np.diff(np.asarray(zpar)) < 0)
    assert np.all(np.diff(np.asarray(zperp)) < 0)
    assert np.all(np.asarray(zperp) > np.asarray(zpar))  # perpendicular motion is harder
    z_inf = unbounded(aspect * A_RAD, A_RAD)
    assert np.all(np.asarray(zpar) > z_inf[0]) and np.all(np.asarray(zperp) > z_inf[1])


BAD = [
    dict(height=A_RAD),            # touching the wall
    dict(height=0.5 * A_RAD),      # crossing it
    dict(height=-1e-6),
    dict(length=-L),
    dict(length=0.0),
    dict(radius=0.0),
    dict(radius=-A_RAD),
    dict(viscosity=0.0),
    dict(viscosity=-1e-3),
]


def _args(**change):
    args = dict(length=L, radius=A_RAD, height=11.6e-6, viscosity=ETA)
    args.update(change)
    return args


@pytest.mark.parametrize("change", BAD)
def test_bad_input_raises_eagerly(change):
    with pytest.raises(ValueError):
        jaxfil.drag_coefficients(**_args(**change))


@pytest.mark.parametrize("change", BAD)
def test_bad_input_raises_under_jit(change):
    args = _args(**change)
    f = eqx.filter_jit(jaxfil.drag_coefficients)
    with pytest.raises(eqx.EquinoxRuntimeError, match="drag_coefficients: need height > radius"):
        jax.block_until_ready(f(**{k: jnp.asarray(v) for k, v in args.items()}))
    # Under plain jax.jit the same check fires (as an XLA runtime error carrying the message).
    with pytest.raises(Exception, match="drag_coefficients: need height > radius"):
        jax.block_until_ready(jax.jit(jaxfil.drag_coefficients)(**args))


def test_values_and_gradients_finite_over_the_valid_range():
    """No NaN anywhere in the valid range, including the unbounded fluid, and the gradients
    match central finite differences (in log parameters)."""
    @jax.jit
    def log_drag(logp):
        return jnp.log(jnp.stack(jaxfil.drag_coefficients(*jnp.exp(logp))))

    jacobian = jax.jit(jax.jacfwd(log_drag))
    for h in [1.05 * A_RAD, 11.6e-6, 1e-3, 1e3]:
        p = np.log(np.array([L, A_RAD, h, ETA]))
        jac = np.asarray(jacobian(jnp.asarray(p)))
        assert np.all(np.isfinite(jac))
        step = 1e-5
        fd = np.stack([(log_drag(p + step * e) - log_drag(p - step * e)) / (2 * step)
                       for e in np.eye(4)], axis=-1)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)
    jac_inf = jax.jit(jax.jacfwd(lambda p: jnp.stack(jaxfil.drag_coefficients(*p))))(
        jnp.array([L, A_RAD, jnp.inf, ETA]))
    assert np.all(np.isfinite(np.asarray(jac_inf)))
    assert float(jac_inf[0, 2]) == 0.0 and float(jac_inf[1, 2]) == 0.0
    # d zeta / d eta = zeta / eta exactly (Stokes flow is linear in the viscosity).
    np.testing.assert_allclose(jac_inf[:, 3], np.array(unbounded(L, A_RAD)) / ETA, rtol=1e-13)


def test_drag_law_valid_agrees_with_drag_coefficients():
    """The traced validity flag is False exactly where drag_coefficients refuses the input
    (viscosity aside, which the flag does not take), and works under jit and vmap."""
    for change in BAD:
        if "viscosity" in change:
            continue
        a = _args(**change)
        assert not bool(jaxfil.drag_law_valid(a["length"], a["radius"], a["height"])), change
    assert bool(jaxfil.drag_law_valid(L, A_RAD, 11.6e-6))
    assert bool(jaxfil.drag_law_valid(L, A_RAD, jnp.inf))
    # Not slender: ln(L/a) too small for a positive parallel coefficient.
    assert not bool(jaxfil.drag_law_valid(1.5 * A_RAD, A_RAD, 11.6e-6))
    with pytest.raises(ValueError):
        jaxfil.drag_coefficients(1.5 * A_RAD, A_RAD, 11.6e-6, ETA)
    heights = jnp.array([0.5, 1.0, 1.01, 5.0, jnp.inf]) * A_RAD
    got = jax.jit(jax.vmap(lambda h: jaxfil.drag_law_valid(L, A_RAD, h)))(heights)
    np.testing.assert_array_equal(got, [False, False, True, True, True])
