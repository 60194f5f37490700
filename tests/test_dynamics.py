"""Lab-frame time integration: structured Jacobian, length conservation, agreement with the
steady state, the rigid rod's slipping above step-out (Adler's equation), composability.

All simulate calls but the vmap / grad ones share N = 20, n_save = 101 and the default tolerances,
so they share one compiled solver.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil
from jaxfil._dynamics import _projected_velocity, _velocity

L, A_RAD, A_BEND, M_MAG = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, ETA, HEIGHT = 3.44e-3, 1e-3, 11.6e-6
N = 20


def filament(bending_modulus=A_BEND, n=N):
    return jaxfil.Filament(L, A_RAD, bending_modulus, M_MAG, n_segments=n)


def rigid_step_out():
    _, zperp = jaxfil.drag_coefficients(L, A_RAD, HEIGHT, ETA)
    return 12 * M_MAG * FIELD / (2 * np.pi * float(zperp) * L**2)


def to_corotating(sol, index, phase_lag, omega):
    """Lab-frame nodes at save `index` rotated so that the field points at `phase_lag` from +x,
    as in SteadyState (the field is at angle omega t in the lab)."""
    angle = omega * float(sol.ts[index]) - phase_lag
    c, s = np.cos(-angle), np.sin(-angle)
    x = np.asarray(sol.nodes[index])
    return np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1], x[:, 2]], axis=-1)


# ------------------------------------------------------------------------ structured Jacobian
@pytest.mark.parametrize("dim", [2, 3])
def test_structured_jacobian_equals_autodiff(dim):
    """The custom JVP (coloured local derivatives + tridiagonal tension solve) against plain
    forward and reverse autodiff through the projection, off the constraint manifold too."""
    rng = np.random.default_rng(dim)
    n = 23
    s = np.linspace(0, 1, n + 1)
    x = np.stack([s - 0.5] + [0.05 * np.sin((k + 2) * s) for k in range(dim - 1)], axis=-1)
    x = jnp.asarray(x + 1e-3 * rng.normal(size=x.shape))  # slightly off-length segments
    params = (jnp.asarray(rng.normal(size=dim) * 100), jnp.asarray(0.55), jnp.asarray(3e3))
    def plain(y, p):
        return _projected_velocity(y, p)[0]

    cot = jnp.asarray(rng.normal(size=x.shape))

    def derivatives(velocity):  # forward-mode Jacobian and a reverse-mode VJP, in x and params
        return jax.jit(lambda y, p: (
            jax.jacfwd(velocity, argnums=(0, 1))(y, p),
            jax.grad(lambda yy, pp: jnp.sum(cot * velocity(yy, pp)), argnums=(0, 1))(y, p)))

    got = jax.tree_util.tree_leaves(derivatives(_velocity)(x, params))
    want = jax.tree_util.tree_leaves(derivatives(plain)(x, params))
    assert len(got) == len(want) == 8
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())


# ------------------------------------------------------------- a long run of filament 0, N = 20
@pytest.fixture(scope="module")
def long_run():
    """Filament 0 at 3 Hz from straight, 10 field periods, default tolerances."""
    fil = filament()
    sol = jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA)
    return fil, sol


def test_length_conserved_over_ten_periods(long_run):
    fil, sol = long_run
    assert sol.result == diffrax.RESULTS.successful
    np.testing.assert_allclose(float(sol.ts[-1]), 10 / 3.0, rtol=1e-14)
    segments = np.linalg.norm(np.diff(np.asarray(sol.nodes), axis=1), axis=-1)
    total = segments.sum(-1)
    assert np.max(np.abs(total / L - 1)) < 1e-5
    assert np.max(np.abs(segments * N / L - 1)) < 1e-5  # every segment, not just the sum
    np.testing.assert_allclose(sol.nodes[..., 2], HEIGHT)  # planar at the wall distance


def test_simulation_reaches_the_steady_state(long_run):
    """After the transient, the lab-frame shape rotated into the co-rotating frame is the
    directly computed steady state, to 1e-6 of the length (measured: ~1e-7)."""
    fil, sol = long_run
    st = jaxfil.steady_state(fil, FIELD, 3.0, HEIGHT, ETA)
    omega = 2 * np.pi * 3.0
    for index in [-1, -3, -26]:  # three instants of the last period: it is rotating rigidly
        x = to_corotating(sol, index, float(st.phase_lag), omega)
        assert np.max(np.abs(x - np.asarray(st.nodes))) / L < 1e-6
    # The tension follows too (it is recomputed from the saved shapes).
    np.testing.assert_allclose(sol.tension[-1], st.tension, rtol=1e-4,
                               atol=1e-5 * float(jnp.max(jnp.abs(st.tension))))


def test_starting_in_the_steady_state_stays_there():
    """initial = the steady shape, oriented as it is at t = 0 (field along +x, filament lagging
    by phi): no transient, the filament keeps rotating rigidly with the field."""
    fil = filament()
    st = jaxfil.steady_state(fil, FIELD, 3.0, HEIGHT, ETA)
    phi = float(st.phase_lag)
    c, s = np.cos(-phi), np.sin(-phi)
    x = np.asarray(st.nodes)
    initial = np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1], x[:, 2]], -1)
    sol = jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=2 / 3.0, initial=initial)
    for index in [10, 50, -1]:
        x_rot = to_corotating(sol, index, phi, 2 * np.pi * 3.0)
        assert np.max(np.abs(x_rot - x)) / L < 3e-7


def test_free_three_dimensional_motion_far_from_walls():
    """height = inf integrates in 3-D; a planar start in the rotating (planar) field stays planar
    and is the 2-D motion with the same drag."""
    fil = filament()
    drag = jaxfil.drag_coefficients(L, A_RAD, jnp.inf, ETA)
    sol3 = jaxfil.simulate(fil, FIELD, 3.0, jnp.inf, ETA, t1=0.5)
    sol2 = jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=0.5, drag=drag)
    assert np.max(np.abs(np.asarray(sol3.nodes[..., 2]))) == 0.0
    np.testing.assert_allclose(sol3.nodes[..., :2], sol2.nodes[..., :2], rtol=0, atol=1e-6 * L)
    st = jaxfil.steady_state(fil, FIELD, 3.0, jnp.inf, ETA)
    x = to_corotating(sol3, -1, float(st.phase_lag), 2 * np.pi * 3.0)
    assert np.max(np.abs(x - np.asarray(st.nodes))) / L < 1e-6


# ------------------------------------------------------------------------------ rigid rod, slip
def _lab_lag(sol, omega):
    """Unwrapped lag omega t - (angle of the end-to-end vector), starting at 0."""
    d = np.asarray(sol.nodes[:, -1, :2] - sol.nodes[:, 0, :2])
    angle = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return omega * np.asarray(sol.ts) - angle


def test_stiff_filament_below_step_out_locks_at_the_rigid_rod_lag():
    fil = filament(bending_modulus=1e7 * A_BEND)
    f = 0.5 * rigid_step_out()
    sol = jaxfil.simulate(fil, FIELD, f, HEIGHT, ETA, t1=4 / f)
    lag = _lab_lag(sol, 2 * np.pi * f)
    st = jaxfil.steady_state(fil, FIELD, f, HEIGHT, ETA)
    np.testing.assert_allclose(lag[-10:], float(st.phase_lag), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.sin(lag[-1]), 0.5 * (1 + 2 / N**2), rtol=1e-5)


def test_stiff_filament_above_step_out_slips_as_adler_predicts():
    """Above step-out the rigid rod's lag phi obeys d phi/dt = omega - omega_c sin(phi) (Adler):
    it grows without bound, one turn every 2 pi / sqrt(omega^2 - omega_c^2), where for N nodes
    omega_c = 2 pi f_c / (1 + 2/N^2) (trapezoidal rotational drag). Crossing times of
    phi = 3 pi/2 + 2 pi k (inflection points, where linear interpolation is second-order)."""
    fil = filament(bending_modulus=1e7 * A_BEND)
    f = 1.5 * rigid_step_out()
    omega = 2 * np.pi * f
    sol = jaxfil.simulate(fil, FIELD, f, HEIGHT, ETA, t1=4 / f)
    lag = _lab_lag(sol, omega)
    assert lag[-1] > 4 * np.pi  # non-synchronous: slipped twice and more
    assert np.all(np.diff(lag) > 0)
    ts = np.asarray(sol.ts)
    levels = 1.5 * np.pi + 2 * np.pi * np.arange(3)
    crossings = np.interp(levels, lag, ts)
    omega_c = 2 * np.pi * rigid_step_out() / (1 + 2 / N**2)
    period = 2 * np.pi / np.sqrt(omega**2 - omega_c**2)
    np.testing.assert_allclose(np.diff(crossings), period, rtol=2e-3)
    # steady_state agrees that there is no synchronous state.
    assert not bool(jaxfil.steady_state(fil, FIELD, f, HEIGHT, ETA, throw=False).converged)


# -------------------------------------------------------------------- jit / vmap / grad compose
def test_vmap_over_frequency_with_status():
    fil = filament()
    freqs = jnp.array([2.0, 3.0, 4.0])
    t1 = 0.2  # s
    batch = jax.vmap(lambda f: jaxfil.simulate(fil, FIELD, f, HEIGHT, ETA, t1=t1, n_save=5,
                                               throw=False))(freqs)
    assert np.all(np.asarray(batch.result == diffrax.RESULTS.successful))
    assert batch.nodes.shape == (3, 5, N + 1, 3)
    for i, f in enumerate([2.0, 3.0, 4.0]):
        one = jaxfil.simulate(fil, FIELD, f, HEIGHT, ETA, ts=jnp.linspace(0.0, t1, 101))
        np.testing.assert_allclose(batch.nodes[i, -1], one.nodes[-1], rtol=0, atol=1e-6 * L)


# slow (~60 s): the default suite checks derivatives through simulate against central
# differences in tests/test_transient.py (the steady state followed by a switch-off solve).
@pytest.mark.slow
def test_grad_through_simulate_matches_finite_differences():
    """d(tip deflection after half a period)/d(log mu0 H, log A, log h) by reverse-mode autodiff
    through the ODE solve (jit of grad), against central differences of the same
    (default-tolerance) solver; the step 1e-3 keeps the solver's noise (~tol/step) at 1e-4."""
    fil = filament()

    def tip(logp, ts):
        field, bending, height = jnp.exp(logp)
        sol = jaxfil.simulate(fil.replace(bending_modulus=bending), field, 3.0, height, ETA,
                              ts=ts)
        return sol.nodes[-1, -1, 1] / L

    ts = jnp.linspace(0.0, 0.5 / 3.0, 101)
    p = jnp.log(jnp.array([FIELD, A_BEND, HEIGHT]))
    grad = np.asarray(eqx.filter_jit(jax.grad(tip))(p, ts))
    step = 1e-3
    fd = np.array([(float(tip(p + step * e, ts)) - float(tip(p - step * e, ts))) / (2 * step)
                   for e in jnp.eye(3)])
    assert np.all(np.abs(fd) > 1e-3)
    np.testing.assert_allclose(grad, fd, rtol=2e-3)


# ------------------------------------------------------------------------------------ bad input
def test_simulate_rejects_bad_input():
    fil = filament()
    straight = np.stack([np.linspace(-L / 2, L / 2, N + 1), np.zeros(N + 1),
                         np.full(N + 1, HEIGHT)], -1)
    with pytest.raises(ValueError, match="shape"):
        jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=0.1, initial=straight[:-1])
    bent = straight.copy()
    bent[5:, 0] *= 1.1
    with pytest.raises(ValueError, match="equally spaced"):
        jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=0.1, initial=bent)
    with pytest.raises(ValueError, match="t1"):
        jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=-1.0)
    with pytest.raises(ValueError, match="static field"):
        jaxfil.simulate(fil, FIELD, 0.0, HEIGHT, ETA)
    with pytest.raises(ValueError, match="non-decreasing"):
        jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, ts=jnp.array([0.0, 0.2, 0.1]))
    with pytest.raises(ValueError, match="height"):
        jaxfil.simulate(fil, FIELD, 3.0, 0.5 * A_RAD, ETA, t1=0.1)
    with pytest.raises(ValueError, match="drag"):
        jaxfil.simulate(fil, FIELD, 3.0, HEIGHT, ETA, t1=0.1, drag=(1e-3, 0.0))
    with pytest.raises(ValueError, match="t1 explicitly"):
        jax.vmap(lambda f: jaxfil.simulate(fil, FIELD, f, HEIGHT, ETA).nodes)(jnp.ones(2))
