"""Field schedules in simulate, relaxation after switch-off, and fits of A to centre-line series.

Every default test here runs the one compiled program of a transient fit
(``inverse._transient.trajectory_and_jacobian``) at N = 16, T = 11 save times and tolerances
1e-10, so the module compiles it once: the Jacobian check, the relaxation rate and the fits all
evaluate that program (the schedule's numbers, the times and the start shape are its inputs).
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse import _transient
from jaxfil._dynamics import _end_force
from jaxfil._schedule import as_schedule

L, A_RAD, A_BEND, M_MAG = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, FREQ, ETA, HEIGHT = 3.44e-3, 3.0, 1e-3, 11.6e-6
N, T, TOL = 16, 11, 1e-10
BETA_1 = 4.730040744862704  # first root of cos x cosh x = 1 (free-free beam)


def filament(n=N, bending_modulus=A_BEND):
    return jaxfil.Filament(L, A_RAD, bending_modulus, M_MAG, n_segments=n)


def bending_time(fil=None):
    """zeta_perp L^4 / A (s) at the test height."""
    _, zperp = jaxfil.drag_coefficients(L, A_RAD, HEIGHT, ETA)
    a = A_BEND if fil is None else fil.bending_modulus
    return float(zperp) * L**4 / a


def problem(times, schedule, initial_shape=None, fil=None):
    return _transient.transient_problem(fil or filament(), schedule, times, height=HEIGHT,
                                        viscosity=ETA, initial_shape=initial_shape, rtol=TOL,
                                        atol=TOL)


def evaluate(prob, theta=(0.0, 0.0, 0.0)):
    nodes, jac, ok = _transient.trajectory_and_jacobian(prob, jnp.asarray(theta, dtype=float))
    assert bool(ok)
    return np.asarray(nodes), np.asarray(jac)


# Relaxation: the steady state at 3.44 mT, 3 Hz until t_off = 5 ms, then no field; 11 frames.
T_OFF = 5e-3
RELAX_TIMES = np.linspace(0.0, 0.05, T)


@pytest.fixture(scope="module")
def relaxation():
    schedule = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, T_OFF)
    nodes, jac = evaluate(problem(RELAX_TIMES, schedule))
    return schedule, nodes, jac


# --------------------------------------------------------------------------- derivatives
def test_jacobian_through_simulate_with_a_schedule_matches_finite_differences(relaxation):
    """d nodes / d (ln A, ln(h - a), ln M) by forward-mode autodiff through the steady state and
    the switched-off solve, against fourth-order central differences (step 1e-2: truncation
    ~1e-8). The differences carry the adaptive solver's noise (its step sequence changes with
    the parameters; tolerance 1e-10): measured at steps 5e-3, 1e-2, 2e-2 as 2.7e-6, 1.2e-5,
    8.6e-6 of the ln A column's size at its worst element (not monotonic in the step: noise, not
    truncation), 5e-6 of its norm, and the worst element's value depends on the CPU. So each
    element within 1e-4 of its column's size and each column within 3e-5 in norm: an error of
    the derivative itself shows at 1e-3 or more."""
    schedule, nodes, jac = relaxation
    prob = problem(RELAX_TIMES, schedule)
    step = 1e-2
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        f = {m: evaluate(prob, m * e)[0] for m in (-2, -1, 1, 2)}
        fd = (8.0 * (f[1] - f[-1]) - (f[2] - f[-2])) / (12.0 * step)
        scale = np.max(np.abs(jac[..., k]))
        assert scale > 1e-3 * L  # the data do depend on every parameter
        np.testing.assert_allclose(jac[..., k], fd, rtol=0, atol=1e-4 * scale)
        assert np.linalg.norm(jac[..., k] - fd) <= 3e-5 * np.linalg.norm(jac[..., k])


# --------------------------------------------------------------------------- the physics
def mode_one_shape(n, amplitude):
    """Nodes (N+1, 3) m of a filament bent into the first free-free bending mode, its largest
    deflection ``amplitude`` L, equally spaced in arc length (angle = amplitude * phi')."""
    s = np.linspace(0.0, 1.0, 4097)
    b = BETA_1
    sigma = (np.cosh(b) - np.cos(b)) / (np.sinh(b) - np.sin(b))
    phi = np.cosh(b * s) + np.cos(b * s) - sigma * (np.sinh(b * s) + np.sin(b * s))
    slope = np.gradient(phi, s) / np.max(np.abs(phi))
    angle = amplitude * slope
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(angle[1:]) + np.cos(angle[:-1])) *
                                         np.diff(s))])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(angle[1:]) + np.sin(angle[:-1])) *
                                         np.diff(s))])
    # resample at equal arc length (the fine curve is parametrised by arc length already)
    si = np.linspace(0.0, 1.0, n + 1)
    pts = np.stack([np.interp(si, s, x), np.interp(si, s, y)], -1)
    pts -= pts.mean(axis=0)
    # equal chords to 1e-9: rebuild from the chord directions
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) * n
    pts = np.concatenate([np.zeros((1, 2)), np.cumsum(d, axis=0)])
    pts -= pts.mean(axis=0)
    return np.concatenate([pts * L, np.full((n + 1, 1), HEIGHT)], axis=1)


def decay_rate(n, fil=None):
    """Measured decay rate (1/s) of a small mode-one deflection with the field off, from the
    amplitude of the shape's projection on its initial form after the higher modes decayed."""
    fil = fil or filament(n)
    rate = BETA_1**4 / bending_time()
    times = np.linspace(0.0, 2.5 / rate, T)
    shape = mode_one_shape(n, 1e-3)
    off = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, 0.0)
    nodes, _ = evaluate(problem(times, off, initial_shape=shape, fil=fil))
    y0 = shape[:, 1] - shape[:, 1].mean()
    amp = np.array([np.dot(nd[:, 1] - nd[:, 1].mean(), y0) for nd in nodes]) / np.dot(y0, y0)
    late = times > 0.5 / rate
    return -np.polyfit(times[late], np.log(amp[late]), 1)[0], rate


def test_small_deflection_relaxes_at_the_lowest_free_free_bending_mode():
    """rate = A (beta L)^4 / (zeta_perp L^4), beta L = 4.7300, zeta_perp of the near-wall drag
    law at the height: within 5 % at N = 16 (measured -3.1 %, the discretisation's error: -0.8 %
    at N = 32, second order; -m slow checks the convergence)."""
    measured, rate = decay_rate(N)
    assert measured == pytest.approx(rate, rel=0.05)
    assert measured < rate  # the discrete rod is softer, as measured at N = 16, 32, 64


# --------------------------------------------------------------------------- fits
def test_relaxation_data_recover_the_bending_modulus_within_its_standard_error(relaxation):
    """Noisy centre lines (0.2 µm, 17 points per frame) of the relaxation, h known: A from a
    start 30 % off, within 2.5 SE, for two seeds (24 in -m slow); the tip order of reversed
    frames is found."""
    schedule, nodes, _ = relaxation
    trajectory = types.SimpleNamespace(ts=RELAX_TIMES, nodes=nodes)
    start = filament(bending_modulus=0.7 * A_BEND)
    for seed in range(2):
        series = piv.relaxation_sequence(trajectory, n_points=17, noise=0.2e-6, seed=seed)
        if seed == 1:  # frames may run from the other tip
            pts = series.points.copy()
            pts[::2] = pts[::2, ::-1]
            series = piv.CentrelineSeries(series.times, pts, series.stderr, series.arc)
        res = inverse.fit_transient(series, start, schedule, height=HEIGHT, viscosity=ETA,
                                    rtol=TOL, atol=TOL)
        assert res.converged, res.message
        assert res.free == ("bending_modulus",)
        se = res.stderr["bending_modulus"]
        assert 0 < se < 0.2 * A_BEND
        assert abs(res.params["bending_modulus"] - A_BEND) < 2.5 * se
        assert res.params["height"] == HEIGHT and res.stderr["height"] == 0.0
        assert res.residual_variance == pytest.approx(1.0, abs=0.25)
        if seed == 1:
            assert np.array_equal(res.flipped, np.arange(T) % 2 == 0)


# --------------------------------------------------------------------------- schedules
def test_constant_field_is_the_schedule_with_constant_functions():
    """The magnetic end force simulate's right-hand side takes for (field, frequency) equals
    that of FieldSchedule.from_functions(constant amplitude, 2 pi f t) and of
    FieldSchedule.constant (-m slow compares whole solves); the piecewise schedules' amplitude,
    phase and frequency are the closed forms."""
    constant = as_schedule(FIELD, FREQ)
    functions = jaxfil.FieldSchedule.from_functions(lambda t: FIELD + 0.0 * t,
                                                    lambda t: 2 * jnp.pi * FREQ * t)
    tau, cm = bending_time(), M_MAG * L**2 / A_BEND
    for t in (0.0, 0.21):
        ref = _end_force(t / tau, constant, cm, tau, 2)
        expected = cm * FIELD * np.array([np.cos(2 * np.pi * FREQ * t),
                                          np.sin(2 * np.pi * FREQ * t)])
        np.testing.assert_allclose(ref, expected, rtol=1e-12, atol=1e-12 * cm * FIELD)
        for other in (functions, jaxfil.FieldSchedule.constant(FIELD, FREQ)):
            np.testing.assert_allclose(_end_force(t / tau, other, cm, tau, 2), ref, rtol=1e-13,
                                       atol=1e-13 * cm * FIELD)
        assert float(functions.frequency(t)) == pytest.approx(FREQ, rel=1e-12)
    off = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, 0.1, ramp=0.02)
    assert [float(off.amplitude(t)) for t in (0.05, 0.11, 0.2)] == pytest.approx(
        [FIELD, 0.5 * FIELD, 0.0], abs=1e-15)
    up = jaxfil.FieldSchedule.start_up(FIELD, FREQ, t_on=0.1)
    assert float(up.amplitude(0.099)) == 0.0 and float(up.amplitude(0.1)) == FIELD
    assert float(up.phase(0.1)) == pytest.approx(0.0, abs=1e-14)
    step = jaxfil.FieldSchedule.piecewise(FIELD, [1.0, 4.0], frequency_times=[0.5])
    assert float(step.phase(0.75)) == pytest.approx(2 * np.pi * (0.5 + 4.0 * 0.25), rel=1e-14)
    assert float(step.frequency(0.75)) == 4.0 and float(step.frequency(0.25)) == 1.0
    jumped = jaxfil.FieldSchedule.amplitude_step(FIELD, 1e-3, FREQ, 0.3)
    assert float(jumped.amplitude(0.31)) == 1e-3 and float(jumped.amplitude(0.29)) == FIELD


# --------------------------------------------------------------------------- bad input
def test_bad_schedules_and_series_are_rejected_naming_the_argument():
    fil = filament()
    with pytest.raises(TypeError, match="amplitude must be a function of time"):
        jaxfil.FieldSchedule.from_functions(FIELD, lambda t: t)
    with pytest.raises(TypeError, match=r"phase\(t\) must return a scalar"):
        jaxfil.FieldSchedule.from_functions(lambda t: FIELD, lambda t: jnp.ones(3) * t)
    with pytest.raises(TypeError, match="phase must be a function of one scalar time"):
        jaxfil.FieldSchedule.from_functions(lambda t: FIELD, lambda t, u: t)
    with pytest.raises(TypeError, match="FieldSchedule.from_functions"):
        jaxfil.simulate(fil, lambda t: FIELD, FREQ, HEIGHT, ETA, t1=0.1)
    schedule = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, 0.01)
    with pytest.raises(ValueError, match="frequency=None"):
        jaxfil.simulate(fil, schedule, FREQ, HEIGHT, ETA, t1=0.1)
    with pytest.raises(ValueError, match="t1 or ts"):
        jaxfil.simulate(fil, schedule, None, HEIGHT, ETA)
    with pytest.raises(ValueError, match="one more entry"):
        jaxfil.FieldSchedule.piecewise([FIELD, 0.0], FREQ)
    with pytest.raises(ValueError, match="ramps must be non-negative"):
        jaxfil.FieldSchedule.switch_off(FIELD, FREQ, 0.01, ramp=-1.0)
    with pytest.raises(ValueError, match="mT"):
        jaxfil.FieldSchedule.switch_off(3.44, FREQ, 0.01)
    times, pts = np.linspace(0, 0.01, 4), np.zeros((4, 5, 2))
    with pytest.raises(ValueError, match=r"points must have shape \(T, K, 2\)"):
        piv.CentrelineSeries(times, pts[:3], 1e-7, np.linspace(0, 1, 5))
    with pytest.raises(ValueError, match="stderr"):
        piv.CentrelineSeries(times, pts, np.ones(3), np.linspace(0, 1, 5))
    bad = pts.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="points contain NaN"):
        piv.CentrelineSeries(times, bad, 1e-7, np.linspace(0, 1, 5))
    with pytest.raises(ValueError, match="points contain NaN"):
        inverse.fit_transient((times, bad, 1e-7), fil, schedule, height=HEIGHT, viscosity=ETA)
    with pytest.raises(TypeError, match="series must be"):
        inverse.fit_transient(pts, fil, schedule, height=HEIGHT, viscosity=ETA)
    good = (times, pts, 1e-7)
    with pytest.raises(TypeError, match="schedule must be a jaxfil.FieldSchedule"):
        inverse.fit_transient(good, fil, lambda t: FIELD, height=HEIGHT, viscosity=ETA)
    with pytest.raises(ValueError, match="free must be distinct names"):
        inverse.fit_transient(good, fil, schedule, height=HEIGHT, viscosity=ETA, free=("A",))
    with pytest.raises(ValueError, match="height must be finite and positive"):
        inverse.fit_transient(good, fil, schedule, height=0.5 * A_RAD, viscosity=ETA)


# --------------------------------------------------------------------------- slow checks
@pytest.mark.slow
def test_relaxation_fit_calibration_over_seeds():
    """Over 24 seeds, A lies within 2.5 SE in >= 22 (97.5 % expected for a calibrated SE
    (binomial: P(<= 21) < 1 %)); the pulls' mean and sd are those of N(0, 1) within their
    sampling error (+-0.6 and [0.6, 1.5])."""
    schedule = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, T_OFF)
    nodes, _ = evaluate(problem(RELAX_TIMES, schedule))
    trajectory = types.SimpleNamespace(ts=RELAX_TIMES, nodes=nodes)
    pulls = []
    for seed in range(24):
        series = piv.relaxation_sequence(trajectory, n_points=17, noise=0.2e-6, seed=100 + seed)
        res = inverse.fit_transient(series, filament(bending_modulus=0.7 * A_BEND), schedule,
                                    height=HEIGHT, viscosity=ETA, rtol=TOL, atol=TOL)
        assert res.converged, res.message
        pulls.append((res.params["bending_modulus"] - A_BEND) / res.stderr["bending_modulus"])
    pulls = np.array(pulls)
    print(f"pulls: mean {pulls.mean():.3f}, sd {pulls.std(ddof=1):.3f}, "
          f"within 2.5 SE {np.mean(np.abs(pulls) < 2.5):.3f}, max |pull| {np.abs(pulls).max():.2f}")
    assert np.sum(np.abs(pulls) < 2.5) >= 22
    assert abs(pulls.mean()) < 0.6 and 0.6 < pulls.std(ddof=1) < 1.5


@pytest.mark.slow
def test_relaxation_rate_converges_with_n_segments():
    errors = []
    for n in (16, 32, 64):
        measured, rate = decay_rate(n)
        errors.append(abs(measured / rate - 1.0))
    print("relative error of the mode-one rate at N = 16, 32, 64:", errors)
    assert errors[2] < errors[1] < errors[0] and errors[2] < 0.01


@pytest.mark.slow
def test_reverse_mode_gradient_through_simulate_wrt_schedule_parameters():
    """jax.grad (diffrax's RecursiveCheckpointAdjoint) of a tip coordinate after a ramped
    switch-off w.r.t. the amplitude, the switch time and its ramp, and ln A, against central
    differences, to 1e-5 relative (2e-4 for the switch time); and simulate with a constant field equals the schedule of
    constant functions over a full solve."""
    fil = filament()
    ts = jnp.linspace(0.0, 0.04, T)

    def tip(p):
        field, t_off, ramp, log_a = p
        sch = jaxfil.FieldSchedule.switch_off(field, FREQ, t_off, ramp=ramp)
        sol = jaxfil.simulate(fil.replace(bending_modulus=A_BEND * jnp.exp(log_a)), sch, None,
                              HEIGHT, ETA, ts=ts, rtol=TOL, atol=TOL)
        return sol.nodes[-1, -1, 1] / L

    p = jnp.array([FIELD, 0.01, 0.005, 0.0])
    grad = np.asarray(jax.jit(jax.grad(tip))(p))
    steps = np.array([1e-2 * FIELD, 1e-4, 1e-4, 1e-2])
    f = jax.jit(tip)
    fd = []
    for k in range(4):
        e = np.zeros(4)
        e[k] = steps[k]
        v = {m: float(f(p + m * e)) for m in (-2, -1, 1, 2)}
        fd.append((8 * (v[1] - v[-1]) - (v[2] - v[-2])) / (12 * steps[k]))
    fd = np.array(fd)
    print("grad", grad, "fd", fd)
    assert np.all(np.abs(fd * steps) > 1e-6)
    # d/d t_off agreed to 6.7e-5 (measured), the others to <= 4e-6: the switch's kinks are
    # jump times of the step-size controller, which move with t_off without a derivative.
    np.testing.assert_allclose(grad[[0, 2, 3]], fd[[0, 2, 3]], rtol=1e-5)
    np.testing.assert_allclose(grad[1], fd[1], rtol=2e-4)
    a = jaxfil.simulate(fil, FIELD, FREQ, HEIGHT, ETA, ts=ts)
    b = jaxfil.simulate(fil, jaxfil.FieldSchedule.from_functions(
        lambda t: FIELD + 0.0 * t, lambda t: 2 * jnp.pi * FREQ * t), None, HEIGHT, ETA, ts=ts)
    # not at round-off: another CPU may take other steps
    np.testing.assert_allclose(a.nodes, b.nodes, rtol=0, atol=1e-9 * L)
