"""inverse.fit: joint (h, A, M) fits to synthetic fields made by the forward model with known truth.

All fits here share one grid (11 x 11 nodes over +-0.75 L), n_segments = 20 and free set, so the
compiled fit is reused across tests (compilation dominates the cost).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse import _fit as fitmod
from jaxfil.io import read_hdf5, write_hdf5

L, RADIUS = 72.4e-6, 2.13e-6
A_TRUE, M_TRUE, FIELD, ETA = 2.7e-21, 3.3e-8, 3.44e-3, 1e-3
HEIGHTS = {1.0: 2.95e-6, 3.0: 11.6e-6, 5.0: 15.0e-6}
N_SEG = 20
XS = np.linspace(-0.75 * L, 0.75 * L, 11)
GX, GY = np.meshgrid(XS, XS)
FREE = ("height", "bending_modulus", "magnetization")
NOISE = 0.003  # of the largest velocity component: A is determined to ~20% (it is weak in the flow)
START = jaxfil.Filament(L, RADIUS, 2.0e-21, 4.0e-8, n_segments=N_SEG)  # 30% off the truth


def _clean_field(frequency, height=None, a_mod=A_TRUE, m_mag=M_TRUE, z=None):
    """The forward model's (u, v) on the grid (m/s), in the filament's plane by default."""
    h = HEIGHTS[frequency] if height is None else height
    fil = jaxfil.Filament(L, RADIUS, a_mod, m_mag, n_segments=N_SEG)
    state = jaxfil.steady_state(fil, FIELD, frequency, h, ETA)
    pts = np.stack([GX.ravel(), GY.ravel(), np.full(GX.size, h if z is None else z)], -1)
    return np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]


_CLEAN = {}


def _field(frequency, seed, noise=NOISE):
    if frequency not in _CLEAN:
        _CLEAN[frequency] = _clean_field(frequency)
    u = _CLEAN[frequency]
    sigma = noise * np.abs(u).max()
    noisy = u + np.random.default_rng(seed).normal(0.0, sigma, u.shape)
    return piv.VectorField(x=GX, y=GY, u=noisy[:, 0].reshape(GX.shape),
                           v=noisy[:, 1].reshape(GX.shape),
                           stderr=np.full((2,) + GX.shape, sigma), unit="m")


def _fit(fields, freqs, **kw):
    return inverse.fit(fields, START, FIELD, freqs, ETA, free=kw.pop("free", FREE), **kw)


@pytest.fixture(scope="module")
def single_fits():
    fields = {f: _field(f, seed=int(10 * f)) for f in HEIGHTS}
    return fields, {f: _fit([fields[f]], [f]) for f in HEIGHTS}


def _within(res, k, name, truth, n_se=2.0):
    est, se = res.params[name], res.stderr[name]
    if np.ndim(est):
        est, se = est[k], se[k]
    return abs(est - truth) <= n_se * se


def test_recovery_single_and_multi_frequency(single_fits):
    fields, singles = single_fits
    freqs = list(HEIGHTS)
    multi = _fit([fields[f] for f in freqs], freqs)
    print("\n" + str(multi))
    for res in list(singles.values()) + [multi]:
        assert res.converged, res.message
        assert np.all(np.isfinite(res.covariance))
    # 2 SE for the joint fit's five estimates; the nine single-frequency ones (some of which
    # should fall beyond 2 SE by chance) within 3 SE
    for k, f in enumerate(freqs):
        assert _within(singles[f], 0, "height", HEIGHTS[f], n_se=3.0)
        assert _within(multi, k, "height", HEIGHTS[f])
    for name, truth in (("bending_modulus", A_TRUE), ("magnetization", M_TRUE)):
        assert _within(multi, 0, name, truth)
        se_single = [singles[f].stderr[name] for f in freqs]
        print(f"{name}: SE multi {multi.stderr[name]:.3g}, single {np.round(se_single, 25)}")
        assert multi.stderr[name] < min(se_single)
        for f in freqs:
            assert _within(singles[f], 0, name, truth, n_se=3.0)
    assert multi.params["height"].shape == (3,)
    assert isinstance(multi.params["bending_modulus"], float)
    # the covariance is consistent with its correlation and standard errors
    se = np.sqrt(np.diag(multi.covariance))
    np.testing.assert_allclose(multi.correlation, multi.covariance / np.outer(se, se))
    np.testing.assert_allclose(se[multi.names.index("magnetization")],
                               multi.stderr["magnetization"])


def test_jacobian_and_gradient_match_central_differences(single_fits):
    _, singles = single_fits
    ctx = singles[3.0].context
    problem, model = ctx["problem"], ctx["model"]
    theta_hat = jnp.asarray(ctx["theta"])

    @jax.jit
    def loss_grad_residuals(theta):
        def loss(t):
            r, _ = fitmod.joint_residuals(t, (problem, model))
            return 0.5 * jnp.sum(r**2), r
        (value, r), g = jax.value_and_grad(loss, has_aux=True)(theta)
        return value, g, r

    def central(fun, theta, eps=1e-4):
        cols = []
        for i in range(theta.size):
            e = jnp.zeros_like(theta).at[i].set(eps)
            cols.append((fun(theta + e) - fun(theta - e)) / (2 * eps))
        return np.stack(cols, axis=-1)

    # forward-mode Jacobian through the implicit steady-state solve (what LM uses), at the optimum
    jac = np.asarray(_jacobian_at(theta_hat, problem, model))
    fd = central(lambda t: np.asarray(loss_grad_residuals(t)[2]), theta_hat)
    rel = np.linalg.norm(jac - fd, axis=0) / np.linalg.norm(fd, axis=0)
    print(f"\njacfwd vs central differences, relative error per parameter: {rel}")
    assert np.all(rel < 1e-6)
    # reverse-mode gradient of the loss (what L-BFGS uses), away from the optimum
    theta = theta_hat + jnp.array([0.05, -0.1, 0.08])
    _, grad, _ = loss_grad_residuals(theta)
    fd_grad = central(lambda t: np.asarray(loss_grad_residuals(t)[0])[None], theta)[0]
    rel_g = np.abs(np.asarray(grad) - fd_grad) / np.abs(fd_grad)
    print(f"grad vs central differences, relative error: {rel_g}")
    assert np.all(rel_g < 1e-6)


def _jacobian_at(theta, problem, model):
    out = inverse.fit_core(theta, problem, model, fitmod.SolveOptions())
    np.testing.assert_allclose(out.theta, theta, atol=1e-6)  # already at the optimum
    return out.jacobian


def test_calibration_over_noise_seeds():
    inside, t_values = [], []
    truth = {"height": HEIGHTS[3.0], "bending_modulus": A_TRUE, "magnetization": M_TRUE}
    for seed in range(20):
        res = _fit([_field(3.0, seed=1000 + seed)], [3.0])
        assert res.converged, res.message
        for name, value in truth.items():
            est, se = np.ravel(res.params[name])[0], np.ravel(res.stderr[name])[0]
            t_values.append((est - value) / se)
            inside.append(abs(est - value) <= 2 * se)
    coverage = np.mean(inside)
    print(f"\njoint fit: 2-SE coverage {coverage:.2f} over 20 seeds x 3 parameters, "
          f"std of (estimate - truth) / SE = {np.std(t_values):.2f}")
    assert coverage >= 0.85
    assert 0.6 < np.std(t_values) < 1.4


def test_identifiability_and_profile(single_fits):
    fields, singles = single_fits
    res = singles[1.0]
    ident = res.identifiability
    assert ident.eigenvalues.shape == (3,) and np.all(np.diff(ident.eigenvalues) >= 0)
    # the weakest direction is mostly the bending modulus (it barely changes the flow)
    weakest = np.abs(ident.eigenvectors[:, 0])
    assert np.argmax(weakest) == res.names.index("bending_modulus")
    assert ident.condition_number > 10
    assert "ln(bending_modulus)" in str(ident)
    # with 30x the noise A is no longer determined, and the result says so
    noisy = _fit([_field(1.0, seed=5, noise=30 * NOISE)], [1.0])
    assert noisy.identifiability.undetermined
    assert "not determined" in noisy.message and "bending_modulus" in noisy.message
    # profile likelihood of A (held fixed, h and M re-fitted): zero at the estimate, non-negative,
    # crossing the chi-square quantile on both sides; each point is the fit with A held there
    # (checked by a direct fit with A fixed)
    pr = inverse.profile_likelihood(res, "bending_modulus", n_points=9, span=4.0)
    assert pr.converged.all()
    est = res.params["bending_modulus"]
    k = int(np.argmin(np.abs(pr.values - est)))
    assert pr.values[k] == pytest.approx(est, rel=1e-12)
    assert pr.delta[k] == pytest.approx(0.0, abs=1e-6)
    assert np.all(pr.delta >= -1e-6)
    lo, hi = pr.ci
    assert pr.values[0] < lo < est < hi < pr.values[-1]
    held = inverse.fit([fields[1.0]], START.replace(bending_modulus=pr.values[2]), FIELD, [1.0],
                       ETA, free=("height", "magnetization"),
                       initial={"height": res.params["height"]})
    assert held.chi2 == pytest.approx(pr.chi2[2], rel=1e-6)
    print(f"\nA: covariance 95% interval {res.ci['bending_modulus']}, profile {pr.ci}")
    # the same through fit(profile=...)
    again = _fit([fields[1.0]], [1.0], profile={"name": "bending_modulus", "n_points": 3})
    assert again.profile is not None and again.profile.name == "bending_modulus"
    assert again.profile.values.shape == (3,) and again.profile.converged.all()
    with pytest.raises(ValueError, match="not a free parameter"):
        inverse.profile_likelihood(res, "viscosity")


# slow (~100 s, its own optax program): the default suite keeps the robust loss (LM,
# test_inverse_machinery::test_robust_loss_resists_outliers) and the optax paths reaching the LM
# optimum (test_inverse_machinery::test_optax_paths_reach_the_lm_optimum).
@pytest.mark.slow
def test_robust_optax_path_resists_outliers():
    field = _field(3.0, seed=77)
    rng = np.random.default_rng(0)
    u = np.array(field.u)
    sigma = float(field.stderr[0, 0, 0])
    bad = rng.choice(u.size, 6, replace=False)
    u.flat[bad] += 40 * sigma * rng.choice([-1, 1], bad.size)
    dirty = field.replace(u=u)
    plain = _fit([dirty], [3.0])
    robust = _fit([dirty], [3.0], method="lbfgs", loss="cauchy", f_scale=3.0)
    assert isinstance(robust, inverse.FitResult) and robust.method == "lbfgs"
    assert robust.converged, robust.message
    clean = _fit([field], [3.0])
    for name in ("magnetization", "height"):
        err_plain = abs(np.ravel(plain.params[name])[0] - np.ravel(clean.params[name])[0])
        err_robust = abs(np.ravel(robust.params[name])[0] - np.ravel(clean.params[name])[0])
        assert err_robust < 0.5 * err_plain
        assert err_robust < 2 * np.ravel(robust.stderr[name])[0]
    # same result object: table, covariance, residual maps, identifiability
    assert robust.table.names == plain.table.names
    assert robust.residuals[0].shape == GX.shape
    assert np.isfinite(robust.covariance).all()
    # the outliers stand out in the robust fit's residual map
    resid = np.abs(np.asarray(robust.residuals[0].u)).ravel() / sigma
    assert set(np.argsort(resid)[-6:]) == set(bad)


def test_bad_input_and_reporting(single_fits, tmp_path):
    fields, singles = single_fits
    f = fields[3.0]
    with pytest.raises(ValueError, match="empty"):
        _fit([], [])
    masked = f.replace(flags=np.full(GX.shape, piv.FLAG_MASKED))
    with pytest.raises(ValueError, match="no usable vectors"):
        _fit([masked], [3.0], initial={"height": [1e-5]})
    with pytest.raises(ValueError, match="one entry per field"):
        _fit([f], [1.0, 3.0])
    with pytest.raises(ValueError, match="height"):
        _fit([f], [3.0], initial={"height": [RADIUS / 2]})
    with pytest.raises(ValueError, match="bending_modulus"):
        _fit([f], [3.0], initial={"height": [1e-5], "bending_modulus": -1e-21})
    with pytest.raises(ValueError, match="physical bounds"):
        _fit([f], [3.0], bounds={"height": (0.0, 1e-4)})
    with pytest.raises(ValueError, match="unknown parameter"):
        _fit([f], [3.0], free=("height", "stiffness"))
    with pytest.raises(ValueError, match="method"):
        _fit([f], [3.0], method="newton")
    with pytest.raises(ValueError, match="unit"):
        _fit([f.replace(unit="px")], [3.0])
    # NaN vectors are dropped and counted; the fit still works
    u = np.array(f.u)
    u[2, 3:7] = np.nan
    res = _fit([f.replace(u=u)], [3.0])
    assert res.dropped[0]["nan_vector"] == 4
    assert res.n_data == 2 * GX.size - 4
    assert res.converged and np.isnan(res.residuals[0].u[2, 3:7]).all()
    # no steady state (far above step-out) at the initial values: said so, no NaN estimates
    stuck = _fit([f], [40.0])
    assert not stuck.converged
    assert "step-out" in stuck.message
    assert all(np.all(np.isfinite(v)) for v in stuck.params.values())
    # saving: to_groups -> write_hdf5 -> read_hdf5 round trip
    good = singles[3.0]
    path = write_hdf5(tmp_path / "fit.h5", good.to_groups(), params={"frequency": 3.0})
    groups, params = read_hdf5(path, required={"fit": ["params", "covariance", "residuals"]})
    fit_group = groups["fit"]
    np.testing.assert_allclose(fit_group["params"]["magnetization"],
                               good.params["magnetization"])
    np.testing.assert_allclose(fit_group["covariance"], good.covariance)
    assert fit_group["params"]["units"]["height"] == "m"
    assert bool(fit_group["attrs"]["converged"]) and params["frequency"] == 3.0
    np.testing.assert_allclose(fit_group["residuals"]["field0"]["u"], good.residuals[0].u)


@pytest.mark.slow  # one more compilation (~30 s); the batch fit of inverse/_batch.py builds on this
def test_fit_core_vmaps_over_experiments(single_fits):
    # the per-item core is a pure function of arrays: a batch of two experiments in one call
    fields, singles = single_fits
    first = inverse.prepare([fields[3.0]], START, FIELD, [3.0], ETA, free=FREE)
    second = inverse.prepare([_field(3.0, seed=99)], START, FIELD, [3.0], ETA, free=FREE)
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), first.problem, second.problem)
    out = eqx.filter_vmap(inverse.fit_core, in_axes=(None, 0, None, None))(
        first.theta0, batch, first.model, first.options)
    assert out.theta.shape == (2, 3) and bool(out.success.all())
    np.testing.assert_allclose(out.theta[0], singles[3.0].context["theta"], atol=1e-5)
    alone = inverse.fit_core(second.theta0, second.problem, second.model, second.options)
    np.testing.assert_allclose(out.theta[1], alone.theta, atol=1e-5)


def test_depth_of_correlation_and_focal_plane_model():
    # The model with a Gaussian depth weight (sd 1.5 µm) around a focal plane 1 µm above the
    # filament equals an independent fine quadrature of velocity_field over z.
    h, focal, sd = HEIGHTS[3.0], HEIGHTS[3.0] + 1e-6, 1.5e-6
    prep = inverse.prepare([_field(3.0, seed=1)], START, FIELD, [3.0], ETA, free=FREE,
                           initial={"height": [h]}, focal_plane=focal, depth_of_correlation=sd)
    values = prep.problem.transform.to_value(
        fitmod.full_theta(prep.theta0, prep.problem, prep.model))
    u, ok = eqx.filter_jit(fitmod.model_fields)(values, prep.problem, prep.model)
    assert bool(ok.all())
    state = jaxfil.steady_state(START, FIELD, 3.0, h, ETA)
    z = np.linspace(focal - 7 * sd, focal + 7 * sd, 141)
    w = np.exp(-0.5 * ((z - focal) / sd) ** 2)
    w /= w.sum()
    pts = np.stack([np.repeat(GX.ravel()[None], z.size, 0), np.repeat(GY.ravel()[None], z.size, 0),
                    np.repeat(z[:, None], GX.size, 1)], -1).reshape(-1, 3)
    u_z = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    expected = np.tensordot(w, u_z.reshape(z.size, GX.size, 2), axes=1)
    # nodes over the filament see its own velocity for |z - h| < a (a jump in z that no
    # quadrature integrates well): compare the others
    nodes = np.asarray(state.nodes)[:, :2]
    dist = np.min(np.hypot(GX.ravel()[:, None] - nodes[None, :, 0],
                           GY.ravel()[:, None] - nodes[None, :, 1]), axis=1)
    away = dist > 2 * RADIUS
    assert away.sum() > 100
    scale = np.abs(expected).max()
    np.testing.assert_allclose(np.asarray(u[0])[away], expected[away], atol=1e-4 * scale)
    # and the weighting matters here: the focal plane alone differs by much more
    plane = u_z.reshape(z.size, GX.size, 2)[70]
    assert np.abs(plane - expected)[away].max() > 30 * 1e-4 * scale
