"""Determining A and M (issue 15, items 1 and 2): joint fits over several conditions (field
amplitudes, filaments) and the phase lag between field and filament as data.

Every fit here has two averaged fields on 11 x 11 grids over +-0.75 L, n_segments = 16, free
(h per field, A, M) and one field amplitude per field, so the whole module runs one compiled fit
program (the two-filament and phase-lag cases reuse it: only arrays differ). Synthetic data: the
forward model plus independent Gaussian noise of 1 % of the largest speed per vector (an average
of many frames), ``stderr`` that sd.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _held_residuals import fit_and_held_residuals

import inverse
import jaxfil
import piv
from inverse import _fit as fitmod

L0, L2, RADIUS = 72.4e-6, 46.9e-6, 2.13e-6
A_TRUE, M_TRUE, ETA = 2.7e-21, 3.3e-8, 1e-3
N_SEG = 16
NOISE = 0.01
FREE = ("height", "bending_modulus", "magnetization")
FIL0 = jaxfil.Filament(L0, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
FIL2 = jaxfil.Filament(L2, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)


def _start(fil):
    """The filament with the fit's initial A and M (10 % off the truth)."""
    return jaxfil.Filament(fil.length, fil.radius, 2.4e-21, 3.6e-8, n_segments=fil.n_segments)


def _clean(fil, field, frequency, height):
    """Model (u, v) (11, 11, 2) m/s on the grid over +-0.75 L, the grid, and the phase lag."""
    xs = np.linspace(-0.75 * float(fil.length), 0.75 * float(fil.length), 11)
    gx, gy = np.meshgrid(xs, xs)
    state = jaxfil.steady_state(fil, field, frequency, height, ETA)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], -1)
    u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    return u.reshape(gx.shape + (2,)), gx, gy, float(state.phase_lag)


def _average(fil, field, frequency, height, seed):
    """A noisy averaged field and the true phase lag (rad)."""
    u, gx, gy, lag = _clean(fil, field, frequency, height)
    sd = NOISE * np.abs(u).max()
    noisy = u + sd * np.random.default_rng(seed).normal(size=u.shape)
    avg = piv.VectorField(x=gx, y=gy, u=noisy[..., 0], v=noisy[..., 1],
                          stderr=np.full((2,) + gx.shape, sd), unit="m")
    return avg, lag


def _fit(conditions, seed=0, **kw):
    """Fit conditions ``[(fil, field, frequency, height), ...]`` from initial values 10 % off."""
    avgs, lags = zip(*[_average(f, b, fr, h, seed + i)
                       for i, (f, b, fr, h) in enumerate(conditions)])
    res = inverse.fit(list(avgs), [_start(c[0]) for c in conditions],
                      field=[c[1] for c in conditions], frequencies=[c[2] for c in conditions],
                      viscosity=ETA, free=FREE,
                      initial={"height": [1.1 * c[3] for c in conditions]}, **kw)
    return res, lags


def _z_scores(res, heights):
    truth = {"height": np.asarray(heights), "bending_modulus": A_TRUE, "magnetization": M_TRUE}
    return {n: (np.asarray(res.params[n]) - t) / np.asarray(res.stderr[n])
            for n, t in truth.items()}


TWO_AMPLITUDES = [(FIL0, 3.44e-3, 3.0, 11.6e-6), (FIL0, 1e-3, 1.0, 8e-6)]
TWO_FILAMENTS = [(FIL0, 3.44e-3, 3.0, 11.6e-6), (FIL2, 3.44e-3, 2.0, 8e-6)]
FIL2_TWO_FREQUENCIES = [(FIL2, 3.44e-3, 2.0, 8e-6), (FIL2, 3.44e-3, 1.0, 6e-6)]


def test_two_field_amplitudes_determine_A_and_M():
    res, _ = _fit(TWO_AMPLITUDES)
    assert res.converged, res.message
    z = _z_scores(res, [c[3] for c in TWO_AMPLITUDES])
    rel_a = res.stderr["bending_modulus"] / res.params["bending_modulus"]
    rel_m = res.stderr["magnetization"] / res.params["magnetization"]
    print(f"\ntwo amplitudes: SE(A)/A {rel_a:.3f}, SE(M)/M {rel_m:.3f}, z {z}")
    for name, zs in z.items():
        assert np.all(np.abs(zs) < 2.5), (name, zs)
    assert all(np.all(v) for v in res.determined.values())
    # The Fisher table gives SE(ln A) = 0.15 for 3 % noise on 25 x 25 points; here
    # 1 % noise on 11 x 11 points: about 0.15 / 3 * sqrt(625 / 121) = 0.11.
    assert rel_a <= 0.3
    assert res.params["field"].shape == (2,)
    assert np.all(res.params["field"] == [3.44e-3, 1e-3])


def test_two_filaments_share_A_and_M():
    res, _ = _fit(TWO_FILAMENTS, seed=10)
    assert res.converged, res.message
    z = _z_scores(res, [c[3] for c in TWO_FILAMENTS])
    print(f"\ntwo filaments: SE(A)/A "
          f"{res.stderr['bending_modulus'] / res.params['bending_modulus']:.3f}, z {z}")
    for name, zs in z.items():
        assert np.all(np.abs(zs) < 2.5), (name, zs)
    # each field's residual map is on its own filament's grid
    assert np.nanmax(np.abs(res.residuals[1].x)) == pytest.approx(0.75 * L2)


def test_phase_lag_determines_A_where_flow_alone_does_not():
    # flow only: A is not determined (undetermined="report": only its SE, no profile scan)
    flow, lags = _fit(FIL2_TWO_FREQUENCIES, seed=20, undetermined="report")
    se = np.deg2rad(1.0)  # the lag measured to 1 degree, as in the Fisher table
    noise = se * np.random.default_rng(21).normal(size=2)
    measured = [(lag + e, se) for lag, e in zip(lags, noise)]
    both, _ = _fit(FIL2_TWO_FREQUENCIES, seed=20, phase_lags=measured)
    rel = lambda r: r.stderr["bending_modulus"] / r.params["bending_modulus"]  # noqa: E731
    print(f"\nfilament 2 at 3.44 mT, 2 and 1 Hz: SE(A)/A flow only {rel(flow):.3g} "
          f"(determined: {flow.determined['bending_modulus']}), with the phase lag "
          f"{rel(both):.3g}; model lags {np.rad2deg(both.context['phase_lag'])} deg")
    assert both.converged, both.message
    z = _z_scores(both, [c[3] for c in FIL2_TWO_FREQUENCIES])
    for name, zs in z.items():
        assert np.all(np.abs(zs) < 2.5), (name, zs)
    # the table: SE(ln A) 5.2 from flow, 0.57 with the lag (one frequency); a factor > 5 here
    assert rel(both) < 0.2 * rel(flow)
    # the fitted lags reproduce the measured ones within their errors
    assert np.all(np.abs(both.context["phase_lag"] - [m[0] for m in measured]) < 3 * se)


def test_multi_condition_jacobian_and_gradient_equal_finite_differences():
    # two filaments, a phase lag on the first field: the forward-mode Jacobian LM uses (through
    # the implicit steady-state solves) against central differences of the residuals, both from
    # the module's one compiled fit program (a point is evaluated by holding every component)
    conditions = TWO_FILAMENTS
    avgs, lags = zip(*[_average(f, b, fr, h, 30 + i)
                       for i, (f, b, fr, h) in enumerate(conditions)])
    prep = inverse.prepare(list(avgs), [_start(c[0]) for c in conditions],
                           field=[c[1] for c in conditions],
                           frequencies=[c[2] for c in conditions], viscosity=ETA, free=FREE,
                           initial={"height": [1.1 * c[3] for c in conditions]},
                           phase_lags=[(lags[0] + 0.02, 0.01), None])
    best, residuals_at = fit_and_held_residuals(prep)

    theta_hat = np.asarray(best.theta)
    assert np.allclose(residuals_at(theta_hat), np.asarray(best.residuals), rtol=0, atol=1e-9)
    step = 1e-5
    fd = np.stack([(residuals_at(theta_hat + step * e) - residuals_at(theta_hat - step * e))
                   / (2 * step) for e in np.eye(theta_hat.size)], axis=1)
    jac = np.asarray(best.jacobian)
    rel = np.linalg.norm(jac - fd, axis=0) / np.linalg.norm(fd, axis=0)
    n_flow = int(np.prod(prep.problem.mask.shape))  # (K, P, 2) flow rows first
    lag_row = n_flow  # the first field's phase-lag residual
    print(f"\nJacobian vs central differences, relative error per column {rel}; phase-lag "
          f"row {jac[lag_row]} vs {fd[lag_row]}")
    assert np.all(rel < 1e-6)
    assert np.all(np.abs(jac[lag_row] - fd[lag_row]) <= 1e-6 * np.abs(fd[lag_row]).max())
    assert np.abs(fd[lag_row]).max() > 0 and np.all(fd[lag_row + 1] == 0)
    # the gradient of the loss 0.5 |r|^2 (what the optax path uses) where it is not zero: the
    # same point for other data (other noise, another measured lag): J does not depend on the
    # data values, so the gradient is J^T r with the new residuals
    other = [_average(f, b, fr, h, 40 + i)[0] for i, (f, b, fr, h) in enumerate(conditions)]
    values = np.stack([np.column_stack([np.ravel(a.u), np.ravel(a.v)]) for a in other])
    problem_q = eqx.tree_at(lambda p: (p.values, p.phase_lag), prep.problem,
                            (jnp.asarray(values), prep.problem.phase_lag + 0.03))

    def residuals_q(theta):
        return residuals_at(theta, problem_q)

    grad = jac.T @ residuals_q(theta_hat)
    loss = lambda t: 0.5 * np.sum(residuals_q(t) ** 2)  # noqa: E731
    fd_grad = np.array([(loss(theta_hat + step * e) - loss(theta_hat - step * e)) / (2 * step)
                        for e in np.eye(theta_hat.size)])
    rel_g = np.abs(grad - fd_grad) / np.abs(fd_grad)
    print(f"gradient {grad}, relative error vs central differences {rel_g}")
    assert np.all(rel_g < 1e-6)


@pytest.mark.slow  # ~2 min each (four programs compiled); the default suite checks the per-field
# Jacobian against central differences (test_multi_condition_jacobian_and_gradient_equal_...)
@pytest.mark.parametrize("free", [FREE, fitmod.DEFAULT_FREE], ids=["h-A-M", "with-offsets"])
def test_per_field_jacobian_equals_plain_forward_mode(monkeypatch, free):
    """Each field differentiated in its own directions (``_with_local_tangents``: 3 or 6 local
    tangents where the fit has 4 or 10 coordinates) against forward mode pushed through every
    field in all coordinates, and the reverse-mode gradient through it against J^T r."""
    conditions = TWO_AMPLITUDES
    avgs = [_average(f, b, fr, h, 50 + i)[0] for i, (f, b, fr, h) in enumerate(conditions)]
    prep = inverse.prepare(avgs, [_start(c[0]) for c in conditions],
                           field=[c[1] for c in conditions],
                           frequencies=[c[2] for c in conditions], viscosity=ETA, free=free,
                           initial={"height": [1.1 * c[3] for c in conditions]})
    problem, model = prep.problem, prep.model
    assert len(model.free_index) > len(fitmod._local_free(model))  # the per-field path is used
    theta = jnp.asarray(prep.theta0) + 0.02

    def residuals(t):
        return fitmod.joint_residuals(t, (problem, model))[0]

    jac = np.asarray(jax.jit(jax.jacfwd(residuals))(theta))
    r = np.asarray(jax.jit(residuals)(theta))
    grad = np.asarray(jax.jit(jax.grad(lambda t: 0.5 * jnp.sum(residuals(t) ** 2)))(theta))
    monkeypatch.setattr(fitmod, "_with_local_tangents", lambda fn, active: fn)
    plain = np.asarray(jax.jit(jax.jacfwd(residuals))(theta))
    assert np.abs(plain).max() > 0
    np.testing.assert_allclose(jac, plain, rtol=0, atol=1e-10 * np.abs(plain).max())
    np.testing.assert_allclose(grad, plain.T @ r, rtol=0, atol=1e-10 * np.abs(grad).max())


def test_fields_of_different_n_segments_form_groups():
    avgs = [_flat_field(L0), _flat_field(L2), _flat_field(L2)]
    fil12 = jaxfil.Filament(L2, RADIUS, A_TRUE, M_TRUE, n_segments=12)
    prep = inverse.prepare(avgs, [FIL0, fil12, FIL2], field=3.44e-3, frequencies=[3, 2, 1],
                           viscosity=ETA, free=FREE, initial={"height": [1e-5, 8e-6, 8e-6]})
    assert prep.model.n_segments == (16, 12, 16)
    assert fitmod._segment_groups(prep.model) == ((16, (0, 2)), (12, (1,)))


@pytest.mark.slow
@pytest.mark.parametrize("vectorize", [False, True])
def test_fields_are_grouped_by_n_segments_and_keep_their_order(vectorize):
    # three fields, the middle one of a filament with another discretisation: two groups, run
    # eagerly against the forward model field by field (~2 min each on 2 loaded cores).
    fil12 = jaxfil.Filament(L2, RADIUS, A_TRUE, M_TRUE, n_segments=12)
    conditions = [(FIL0, 3.44e-3, 3.0, 11.6e-6), (fil12, 2e-3, 1.5, 8e-6),
                  (FIL2, 1e-3, 1.0, 6e-6)]
    clean = [_clean(*c) for c in conditions]
    avgs = [piv.VectorField(x=gx, y=gy, u=u[..., 0], v=u[..., 1], unit="m")
            for u, gx, gy, _ in clean]
    prep = inverse.prepare(avgs, [c[0] for c in conditions], field=[c[1] for c in conditions],
                           frequencies=[c[2] for c in conditions], viscosity=ETA, free=FREE,
                           initial={"height": [c[3] for c in conditions]}, vectorize=vectorize)
    assert prep.model.n_segments == (16, 12, 16)
    values = prep.problem.transform.to_value(prep.problem.theta_fixed)
    u, ok, lag = fitmod.model_outputs(values, prep.problem, prep.model)
    assert np.all(np.asarray(ok))
    for i, (u_i, *_, lag_i) in enumerate(clean):
        scale = np.abs(u_i).max()
        assert np.max(np.abs(np.asarray(u[i]) - u_i.reshape(-1, 2))) < 1e-9 * scale, i
        assert float(lag[i]) == pytest.approx(lag_i, abs=1e-9)


def _flat_field(length, value=1e-6):
    """A uniform averaged field on the 11 x 11 grid over +-0.75 length (for input checks)."""
    xs = np.linspace(-0.75 * length, 0.75 * length, 11)
    gx, gy = np.meshgrid(xs, xs)
    return piv.VectorField(x=gx, y=gy, u=np.full(gx.shape, value), v=np.zeros(gx.shape),
                           stderr=np.full((2,) + gx.shape, 0.1 * value), unit="m")


def test_per_filament_parameters_map_to_their_fields():
    avgs = [_flat_field(L0), _flat_field(L2), _flat_field(L0)]
    fil2 = jaxfil.Filament(L2, RADIUS, 2.0e-21, 4.0e-8, n_segments=N_SEG)
    prep = inverse.prepare(avgs, [FIL0, fil2, FIL0], field=3.44e-3, frequencies=[3, 2, 1],
                           viscosity=ETA, free=FREE, initial={"height": [1e-5, 8e-6, 8e-6]},
                           share=("magnetization",))
    shapes = dict(zip(prep.spec.names, prep.spec.shapes))
    assert shapes["bending_modulus"] == (2,) and shapes["magnetization"] == ()
    assert shapes["field"] == ()
    values = prep.problem.transform.to_value(prep.problem.theta_fixed)
    h, a, m, field, *_ = fitmod._unpack(values, prep.model)
    assert np.allclose(a, [A_TRUE, 2.0e-21, A_TRUE], rtol=1e-12)
    assert np.allclose(m, M_TRUE, rtol=1e-12)  # shared: the first filament's value
    assert np.allclose(field, 3.44e-3, rtol=1e-12)
    assert prep.model.filament_of == (0, 1, 0)


def test_bad_conditions_are_named():
    avgs = [_average(*c, seed=0)[0] for c in TWO_AMPLITUDES]  # the fit below needs real data
    kw = dict(frequencies=[3.0, 1.0], viscosity=ETA, free=FREE)
    with pytest.raises(ValueError, match="fil has 3 filaments for 2"):
        inverse.prepare(avgs, [FIL0] * 3, field=3.44e-3, **kw)
    with pytest.raises(ValueError, match="field has 3 entries for 2"):
        inverse.prepare(avgs, FIL0, field=[1e-3, 2e-3, 3e-3], **kw)
    with pytest.raises(ValueError, match="phase_lags has 1 entries for 2"):
        inverse.prepare(avgs, FIL0, field=3.44e-3, phase_lags=[(0.1, 0.01)], **kw)
    with pytest.raises(ValueError, match=r"phase_lags\[1\].*standard error"):
        inverse.prepare(avgs, FIL0, field=3.44e-3, phase_lags=[None, (0.1, 0.0)], **kw)
    with pytest.raises(ValueError, match=r"fil\[1\] must be a jaxfil.Filament"):
        inverse.prepare(avgs, [FIL0, "filament 2"], field=3.44e-3, **kw)
    with pytest.raises(ValueError, match="share"):
        inverse.prepare(avgs, FIL0, field=3.44e-3, share=("height",), **kw)
    # a condition above step-out (1 mT at 20 Hz: the rigid-rod estimate is ~4 Hz) is named
    res = inverse.fit(avgs, FIL0, field=[3.44e-3, 1e-3], frequencies=[3.0, 20.0],
                      viscosity=ETA, free=FREE, initial={"height": [11.6e-6, 8e-6]})
    assert not res.converged
    assert "avgs[1] (20 Hz, 1 mT" in res.message and "step-out" in res.message
    assert "avgs[0]" not in res.message


# --- the phase lag from frame angles (piv.phase_lag) ---


@pytest.mark.parametrize("view", ["below", "above"])
def test_physical_angle_is_the_direction_to_physical_gives(view):
    # a vector along the image angle, converted by the one conversion of image to physical
    angles = np.array([0.0, 20.0, 75.0, 130.0])
    img = piv.VectorField(x=np.zeros(4), y=np.zeros(4), u=np.cos(np.deg2rad(angles)),
                          v=np.sin(np.deg2rad(angles)), unit="px")
    phys = piv.to_physical(img, pixel_size=1e-6, dt=1e-2, view=view)
    expected = np.arctan2(phys.v, phys.u)
    assert np.allclose(piv.physical_angle(angles, view=view), expected, atol=1e-12)


def test_phase_lag_standard_error_is_calibrated():
    # per-frame angle noise of 0.5 degree: z-scores of 200 sequences have unit sd
    rng = np.random.default_rng(3)
    t = np.arange(12) / 7.0
    lag, z = 0.3, []
    for _ in range(200):
        fil_phys = 0.7 + 2 * np.pi * 2.0 * t + np.deg2rad(0.5) * rng.normal(size=t.size)
        image = np.rad2deg(fil_phys) % 180  # view from below: the image angle is the physical
        res = piv.phase_lag(image, start_phase=0.7 + lag, frequency=2.0, times=t)
        z.append((res.value - lag) / res.stderr)
    z = np.asarray(z)
    print(f"\nphase lag z: mean {z.mean():.3f}, sd {z.std(ddof=1):.3f}")
    assert abs(z.mean()) < 0.25 and 0.8 < z.std(ddof=1) < 1.25
    # half-turn wrapping: a lag near +-90 degrees is not split into two
    res = piv.phase_lag(np.rad2deg(fil_phys) % 180, field_phase=fil_phys + np.deg2rad(89.9))
    assert np.rad2deg(abs(res.value)) == pytest.approx(89.9, abs=0.2)
    assert np.rad2deg(res.stderr) < 0.5


def test_phase_lag_exposure_midpoint():
    t = np.arange(6) / 10.0
    image = np.rad2deg(2 * np.pi * 1.5 * (t + 0.002)) % 180  # filament angle at mid-exposure
    res = piv.phase_lag(image, start_phase=0.25, frequency=1.5, times=t, exposure=0.004)
    assert res.value == pytest.approx(0.25, abs=1e-9)


@pytest.mark.parametrize("frequency,view", [(1.0, "below"), (-1.0, "below"), (1.0, "above"),
                                            (-1.0, "above")])
def test_phase_lag_from_an_image_sequence_both_senses_and_views(frequency, view):
    # a bent filament (its steady state) trailing the field: the true lag has the sign of the
    # frequency (jaxfil.SteadyState.phase_lag's convention)
    fil = jaxfil.Filament(60e-6, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
    state = jaxfil.steady_state(fil, 3.44e-3, 2.0 * frequency, 10e-6, ETA)
    true_lag = float(state.phase_lag)
    assert np.sign(true_lag) == np.sign(frequency)
    n, rate, angle0 = 7, 7.5, 10.0
    seq = piv.rotating_sequence(lambda q: np.zeros_like(q), np.asarray(state.nodes)[:, :2],
                                frequency, rate, n, shape=(96, 96), density=0.0,
                                initial_angle=angle0, view=view, noise=0.05, seed=1)
    angles = piv.rotation_angles(seq.frames[:, 0], check_centreline=False)
    # the filament's physical angle (rotating_sequence's convention), the field lag ahead of it
    sign = 1.0 if view == "below" else -1.0
    t = np.arange(n) / rate
    lag = piv.phase_lag(angles, start_phase=sign * np.deg2rad(angle0) + true_lag,
                        frequency=frequency, times=t, view=view)
    err = np.rad2deg(lag.value - true_lag)
    print(f"\nf {frequency:+g} Hz, view {view}: lag {np.rad2deg(lag.value):.3f} deg, truth "
          f"{np.rad2deg(true_lag):.3f}, SE {np.rad2deg(lag.stderr):.3f}, error {err:+.3f} deg")
    # rotation_angles' absolute direction is one estimate for all frames, so its systematic error
    # (~0.05-0.4 degree for 40-80 px filaments) is not in the frame-scatter SE: allow 0.5 degree
    assert abs(err) < 3 * np.rad2deg(lag.stderr) + 0.5
    # the wrong view, or the wrong sense, gives a lag off by far more
    wrong = piv.phase_lag(angles, start_phase=sign * np.deg2rad(angle0) + true_lag,
                          frequency=frequency, times=t, view="above" if view == "below" else
                          "below")
    assert abs(np.rad2deg(wrong.value - true_lag)) > 5


def test_phase_lag_bad_input():
    a = np.array([10.0, 40.0, 70.0])
    with pytest.raises(ValueError, match="field_phase has 2 entries for 3 frame angles"):
        piv.phase_lag(a, field_phase=[0.1, 0.2])
    with pytest.raises(ValueError, match="times has 4 entries for 3"):
        piv.phase_lag(a, start_phase=0.0, frequency=1.0, times=np.arange(4.0))
    with pytest.raises(ValueError, match="not both or neither"):
        piv.phase_lag(a)
    with pytest.raises(ValueError, match="not both or neither"):
        piv.phase_lag(a, field_phase=[0, 1, 2], frequency=1.0)
    with pytest.raises(ValueError, match="all three"):
        piv.phase_lag(a, start_phase=0.0, times=[0, 1, 2])
    with pytest.raises(ValueError, match="view"):
        piv.phase_lag(a, field_phase=[0, 1, 2], view="side")
    with pytest.raises(ValueError, match="at least 2"):
        piv.phase_lag([10.0], field_phase=[0.0])
    with pytest.raises(ValueError, match="finite"):
        piv.phase_lag([10.0, np.nan], field_phase=[0.0, 1.0])


@pytest.mark.slow
def test_fit_batch_of_multi_condition_experiments_equals_separate_fits():
    items = [[_average(*c, seed=s + i)[0] for i, c in enumerate(TWO_AMPLITUDES)]
             for s in (0, 5)]
    kw = dict(frequencies=[3.0, 1.0], viscosity=ETA, free=FREE,
              initial={"height": [12e-6, 9e-6]})
    # per experiment: a list of filaments and a list of amplitudes (one per condition)
    batch = inverse.fit_batch(items, [[_start(FIL0)] * 2] * 2, field=[[3.44e-3, 1e-3]] * 2,
                              **kw)
    for item, res in zip(items, batch.results):
        alone = inverse.fit(item, [_start(FIL0)] * 2, field=[3.44e-3, 1e-3],
                            undetermined="report", **kw)
        assert res.converged and alone.converged
        for name in FREE:
            assert np.allclose(res.params[name], alone.params[name], rtol=1e-6)
            assert np.allclose(res.stderr[name], alone.stderr[name], rtol=1e-4)
