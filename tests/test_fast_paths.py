"""The fast paths of issue 16 against the reference paths they replace.

- :func:`inverse._lsq.lm_solve` (Levenberg-Marquardt, the model traced once)
  against :func:`inverse._lsq.lm_solve_reference` (``optimistix.LevenbergMarquardt``) on an
  analytic model and on a small joint fit;
- :func:`jaxfil._steady.differentiable_at` (the implicit derivative attached to a state solved
  without derivatives) against :func:`jaxfil.steady_state`'s own derivative and finite differences;
- :func:`jaxfil._checks.jit_host_checked`: the static ``checked_on_host`` switch;
- the joint model evaluated field after field (``lax.map``) against the vmapped evaluation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil
from inverse import _lsq
from jaxfil._checks import check, jit_host_checked
from jaxfil._steady import differentiable_at

X = np.linspace(0.0, 3.0, 40)
SIGMA = 0.05
L, RADIUS = 72.4e-6, 2.13e-6
P0 = jnp.array([2.7e-21, 3.3e-8, 11.6e-6])  # A (J m), M (A m), h (m)


def _exponential(theta, y):
    p = jnp.array([1.0, 1.0, 0.0]) + theta
    return (p[0] * jnp.exp(-p[1] * X) + p[2] - y) / SIGMA, {"ok": jnp.array(True)}


@pytest.mark.parametrize("loss", ["linear", "cauchy"])
def test_lm_matches_the_optimistix_reference(loss):
    rng = np.random.default_rng(4)
    y = 2.0 * np.exp(-1.3 * X) + 0.1 + rng.normal(0, SIGMA, X.size)
    y[[3, 17]] += 1.0  # two outliers: the robust loss has something to do
    kw = dict(loss=loss, f_scale=2.0, rtol=1e-10, atol=1e-10)
    new = jax.jit(lambda yy: _lsq.lm_solve(_exponential, jnp.zeros(3), yy, **kw))(y)
    ref = jax.jit(lambda yy: _lsq.lm_solve_reference(_exponential, jnp.zeros(3), yy, **kw))(y)
    assert int(new.code) == int(ref.code) == 0
    np.testing.assert_allclose(new.theta, ref.theta, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(new.residuals, ref.residuals, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(new.jacobian, ref.jacobian, rtol=1e-6, atol=1e-7)


def test_lm_traces_the_model_once():
    # optimistix traces the residual function's primal (closure conversion) and, under
    # `linearize`, its JVP rule: both evaluate one traced jaxpr, so the model's Python runs once
    # per compiled fit (it ran twice before: half the trace time of a first joint fit).
    calls = []

    def counted(theta, y):
        calls.append(1)
        return _exponential(theta, y)

    y = 2.0 * np.exp(-1.3 * X) + 0.1
    out = jax.jit(lambda yy: _lsq.lm_solve(counted, jnp.zeros(3), yy))(y)
    assert len(calls) == 1
    assert int(out.code) == 0
    np.testing.assert_allclose(out.theta, [1.0, 0.3, 0.1], atol=1e-8)


@pytest.mark.slow  # two compilations of a joint fit: ~230 s at load 9, ~60 s idle
def test_joint_fit_matches_the_optimistix_reference():
    # A small joint fit (N = 16, 7 x 7 field, h, A, M free from 30 % off in A and M).
    import piv
    from inverse import _fit

    truth = jaxfil.Filament(L, RADIUS, 2.7e-21, 3.3e-8, n_segments=16)
    st = jaxfil.steady_state(truth, 3.44e-3, 3.0, 11.6e-6, 1e-3)
    xs = np.linspace(-L, L, 7)
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 11.6e-6)], -1)
    u = np.asarray(jaxfil.velocity_field(st, jnp.asarray(pts), 1e-3))[:, :2]
    sigma = 0.003 * np.abs(u).max()
    u = u + np.random.default_rng(0).normal(0, sigma, u.shape)
    avg = piv.VectorField(x=gx, y=gy, u=u[:, 0].reshape(gx.shape), v=u[:, 1].reshape(gx.shape),
                          stderr=np.full((2,) + gx.shape, sigma), unit="m")
    start = truth.replace(bending_modulus=0.7 * 2.7e-21, magnetization=1.3 * 3.3e-8)
    prep = _fit.prepare([avg], start, 3.44e-3, [3.0], 1e-3,
                        free=("height", "bending_modulus", "magnetization"))
    args = (prep.problem, prep.model)
    kw = dict(rtol=1e-10, atol=1e-10)
    new = jax.jit(lambda t: _lsq.lm_solve(_fit.joint_residuals, t, args, **kw))(prep.theta0)
    ref = jax.jit(lambda t: _lsq.lm_solve_reference(_fit.joint_residuals, t, args, **kw))(
        prep.theta0)
    assert int(new.code) == int(ref.code) == 0
    # the standard errors in these coordinates are ~1e-2: agreement far inside them
    np.testing.assert_allclose(new.theta, ref.theta, rtol=0, atol=1e-7)
    np.testing.assert_allclose(new.jacobian, ref.jacobian, rtol=0,
                               atol=1e-6 * np.abs(ref.jacobian).max())


def _state(p, n=16):
    fil = jaxfil.Filament(L, RADIUS, p[0], p[1], n_segments=n)
    return jaxfil.steady_state(fil, 3.44e-3, 3.0, p[2], 1e-3, throw=False)


def _outputs(state):
    return jnp.concatenate([state.nodes[:, :2].ravel() / L, state.phase_lag[None]])


def _attached(p, n=16):
    sg = jax.lax.stop_gradient
    solved = _state(sg(p), n)
    fil = jaxfil.Filament(L, RADIUS, p[0], p[1], n_segments=n)
    return differentiable_at(solved, fil, 3.44e-3, 3.0, p[2], 1e-3)


def _value_jacobian_gradient(state_of):
    """One compiled program: outputs, their Jacobian in relative parameter changes, and the
    reverse-mode gradient of their sum of squares, at P0."""
    def outputs(scale):
        return _outputs(state_of(P0 * scale))

    return jax.jit(lambda s: (outputs(s), jax.jacfwd(outputs)(s),
                              jax.grad(lambda t: jnp.sum(outputs(t)**2))(s)))(jnp.ones(3))


def test_differentiable_at_has_the_steady_states_value_and_derivative():
    value, jac, grad = _value_jacobian_gradient(_state)
    value_at, jac_at, grad_at = _value_jacobian_gradient(_attached)
    # same root, solved twice: equal to the Newton tolerance, not to round-off
    np.testing.assert_allclose(value_at, value, rtol=0, atol=1e-9 * np.abs(value).max())
    np.testing.assert_allclose(jac_at, jac, rtol=0, atol=1e-9 * np.abs(jac).max())
    np.testing.assert_allclose(grad_at, grad, rtol=0, atol=1e-9 * np.abs(grad).max())
    # and against central differences of the solved state (relative step 1e-5), through the
    # eagerly called steady_state (its own compiled program)
    step = 1e-5

    def solved(p):
        return np.asarray(_outputs(_state(jnp.asarray(p))))

    fd = np.stack([(solved(P0 * (1 + step * e)) - solved(P0 * (1 - step * e))) / (2 * step)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(jac_at, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_differentiable_at_a_failed_state_stays_finite():
    # Far above step-out: no state; the stand-in is finite in value and derivative.
    fil = jaxfil.Filament(L, RADIUS, 2.7e-21, 3.3e-8, n_segments=16)

    def f(m):
        failed = jaxfil.steady_state(fil, 3.44e-3, 300.0, 11.6e-6, 1e-3, throw=False)
        st = differentiable_at(failed, fil.replace(magnetization=m), 3.44e-3, 300.0, 11.6e-6,
                               1e-3)
        return jnp.sum(st.nodes**2) / L**2, st.converged

    (value, converged), grad = jax.jit(jax.value_and_grad(f, has_aux=True))(3.3e-8)
    assert not bool(converged)
    assert np.isfinite(float(value)) and np.isfinite(float(grad))


def test_jit_host_checked_switches_the_traced_checks():
    def positive(x):
        return check(x, x <= 0, "x must be positive")

    compiled = jit_host_checked(positive, default=False)
    np.testing.assert_allclose(compiled(jnp.asarray(-1.0), checked_on_host=True), -1.0)
    with pytest.raises(Exception, match="x must be positive"):
        jax.block_until_ready(compiled(jnp.asarray(-1.0)))
    np.testing.assert_allclose(compiled(jnp.asarray(2.0)), 2.0)


def test_fields_one_after_another_match_the_vmapped_fields():
    # vectorize=False evaluates the fields by lax.map (the model traced once); same residuals as
    # the vmapped evaluation. Two fields at 1 and 3 Hz, N = 16, 5 x 5 points each, primal only.
    import piv
    from inverse import _fit

    fil = jaxfil.Filament(L, RADIUS, 2.7e-21, 3.3e-8, n_segments=16)
    xs = np.linspace(-L, L, 5)
    gx, gy = np.meshgrid(xs, xs)
    avg = piv.VectorField(x=gx, y=gy, u=np.zeros_like(gx), v=1e-6 * np.ones_like(gx),
                          stderr=np.full((2,) + gx.shape, 1e-7), unit="m")
    residuals = {}
    for vectorize in (True, False):
        prep = _fit.prepare([avg, avg], fil, 3.44e-3, [1.0, 3.0], 1e-3,
                            initial={"height": [3e-6, 11.6e-6]}, vectorize=vectorize)
        residuals[vectorize] = jax.jit(lambda t, p=prep: _fit.joint_residuals(
            t, (p.problem, p.model))[0])(prep.theta0)
    assert np.all(np.isfinite(residuals[True]))
    # the same arithmetic in another loop form: sums may be reordered, so not to round-off
    np.testing.assert_allclose(residuals[False], residuals[True], rtol=1e-9,
                               atol=1e-9 * np.abs(residuals[True]).max())
