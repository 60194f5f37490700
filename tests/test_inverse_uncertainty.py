"""Honest uncertainties of inverse.fit: correlation-aware standard errors calibrated against known
spatially correlated noise, undetermined parameters held and bounded by their profile, priors,
propagated errors, bad input.

Every fit here has one field on one 11 x 11 grid, n_segments = 16 and free (h, A, M), so the whole
module runs one compiled fit program (holding and profiling reuse it through ``problem.hold``).
Noise: each of F frames is the model field plus white noise smoothed by a 3 x 3 box over the grid
nodes (neighbour correlation 2/3 per axis, as PIV windows of side 3 steps); the average is the
frame mean with stderr = std / sqrt(F), as ``piv.corotating_average`` gives.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

import inverse
import jaxfil
import piv

L, RADIUS = 72.4e-6, 2.13e-6
A_TRUE, M_TRUE, FIELD, ETA = 2.7e-21, 3.3e-8, 3.44e-3, 1e-3
HEIGHTS = {1.0: 2.95e-6, 3.0: 11.6e-6}
N_SEG = 16
XS = np.linspace(-0.75 * L, 0.75 * L, 11)
GX, GY = np.meshgrid(XS, XS)
FREE = ("height", "bending_modulus", "magnetization")
N_FRAMES = 16
START = jaxfil.Filament(L, RADIUS, 2.4e-21, 3.5e-8, n_segments=N_SEG)

_CLEAN = {}


def _clean(frequency):
    if frequency not in _CLEAN:
        fil = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
        h = HEIGHTS[frequency]
        state = jaxfil.steady_state(fil, FIELD, frequency, h, ETA)
        pts = np.stack([GX.ravel(), GY.ravel(), np.full(GX.size, h)], -1)
        u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
        _CLEAN[frequency] = u.reshape(GX.shape + (2,))
    return _CLEAN[frequency]


def _frames(frequency, seed, noise):
    """(average, per-frame stack): F frames of model + box-smoothed noise (sd ``noise`` of the
    largest velocity per frame and node)."""
    clean = _clean(frequency)
    sd = noise * np.abs(clean).max()
    rng = np.random.default_rng(seed)
    white = rng.normal(size=(N_FRAMES, 2) + GX.shape)
    smooth = ndimage.uniform_filter(white, size=(1, 1, 3, 3), mode="wrap") * 3.0  # unit sd
    u = clean[..., 0][None] + sd * smooth[:, 0]
    v = clean[..., 1][None] + sd * smooth[:, 1]
    stack = (N_FRAMES,) + GX.shape
    frames = piv.VectorField(x=np.broadcast_to(GX, stack), y=np.broadcast_to(GY, stack), u=u, v=v,
                             count=np.ones(stack, dtype=int), unit="m")
    se = np.stack([u.std(0, ddof=1), v.std(0, ddof=1)]) / np.sqrt(N_FRAMES)
    avg = piv.VectorField(x=GX, y=GY, u=u.mean(0), v=v.mean(0), stderr=se,
                          count=np.full(GX.shape, N_FRAMES), unit="m")
    return avg, frames


def _fit(avg, frequency, **kw):
    return inverse.fit([avg], START, FIELD, [frequency], ETA, free=FREE,
                       initial={"height": [HEIGHTS[frequency] * 1.1]}, **kw)


TRUTH = {"height": HEIGHTS[3.0], "bending_modulus": A_TRUE, "magnetization": M_TRUE}


def _calibration(n_seeds, noise=0.002):
    """z = (estimate - truth) / SE per seed and parameter, frames and independent SEs, and the
    fits."""
    z_frames, z_indep, fits = [], [], []
    for seed in range(n_seeds):
        avg, frames = _frames(3.0, 100 + seed, noise)
        res = _fit(avg, 3.0, frames=[frames])
        assert res.converged, res.message
        assert res.covariance_method == "frames"
        se_ind = res.frame_correlation["stderr_independent"]
        for k, (name, truth) in enumerate(TRUTH.items()):
            est = float(np.ravel(res.params[name])[0])
            z_frames.append((est - truth) / float(np.ravel(res.stderr[name])[0]))
            z_indep.append((est - truth) / float(se_ind[res.names.index(res.table.names[k])]))
        fits.append(res)
    return np.asarray(z_frames), np.asarray(z_indep), fits


@pytest.fixture(scope="module")
def calibration():
    return _calibration(24)


def test_frames_covariance_is_calibrated_and_independent_is_not(calibration):
    z_frames, z_indep, fits = calibration
    cover_f, cover_i = np.mean(np.abs(z_frames) <= 2), np.mean(np.abs(z_indep) <= 2)
    rms_f, rms_i = np.sqrt(np.mean(z_frames**2)), np.sqrt(np.mean(z_indep**2))
    record = fits[0].frame_correlation
    print(f"\nframes: 2-SE coverage {cover_f:.2f}, z rms {rms_f:.2f}; independent: "
          f"{cover_i:.2f}, {rms_i:.2f} over {len(z_frames)} estimates; band "
          f"{record['band']:g}, rho(1) {record['rho'][0][1]:.2f}")
    # 72 estimates (24 seeds x 3): the sd of a calibrated coverage is 0.026, of the rms ~0.09;
    # the bands are about 4 sd wide, and the independent SEs are ~3x too small (sum of the
    # box-filter correlations 9), far outside them.
    assert cover_f >= 0.85 and 0.7 <= rms_f <= 1.35
    assert cover_i <= 0.75 and rms_i >= 1.8
    # the measured neighbour correlation is that of the 3 x 3 box (2/3 along an axis, 4/9 on
    # the diagonal, pooled at lag 1) and the band covers the box's reach
    rho1 = fits[0].frame_correlation["rho"][0][1]
    assert 0.45 < rho1 < 0.7
    assert fits[0].frame_correlation["band"] >= 3


def test_propagate_matches_finite_differences_and_the_spread(calibration):
    _, _, fits = calibration

    def step_out(p):  # rigid-rod step-out frequency 12 M B / (2 pi zeta_perp L^2), Hz
        _, zperp = jaxfil.drag_coefficients(L, RADIUS, p["height"][0], p["viscosity"])
        return 12 * p["magnetization"] * p["field"] / (2 * jnp.pi * zperp * L**2)

    res = fits[0]
    value, se = inverse.propagate(res, step_out)
    # finite differences of fn in the free components, with the fit's covariance
    names = res.names
    x0 = np.array([np.ravel(res.params[n.split("[")[0]])[0] for n in names])

    def f_of(x):
        p = dict(res.params)
        p["height"] = np.array([x[0]])
        p["bending_modulus"], p["magnetization"] = x[1], x[2]
        return float(step_out({k: jnp.asarray(v) for k, v in p.items()}))

    grad = np.zeros(3)
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = 1e-5 * x0[k]
        grad[k] = (f_of(x0 + dx) - f_of(x0 - dx)) / (2 * dx[k])
    se_fd = np.sqrt(grad @ res.covariance @ grad)
    assert float(value) == pytest.approx(f_of(x0), rel=1e-12)
    assert float(se) == pytest.approx(se_fd, rel=1e-5)
    # and against the spread of fn over the seeds (24 seeds: the sd's own sd is ~15 %)
    values = np.array([float(inverse.propagate(r, step_out)[0]) for r in fits])
    ses = np.array([float(inverse.propagate(r, step_out)[1]) for r in fits])
    ratio = np.std(values, ddof=1) / np.mean(ses)
    print(f"\nstep-out frequency: spread over seeds / propagated SE = {ratio:.2f}")
    assert 0.6 < ratio < 1.5
    with pytest.raises(ValueError, match="held"):
        inverse.propagate(res, step_out, held="ignore")
    with pytest.raises(ValueError, match="fn"):
        inverse.propagate(res, 3.0)


def _noisy(seed):
    # 25x the calibration's noise (sd of ln A ~1.5 > the threshold 1): A is not determined at
    # 3 Hz, while h (SE ~3 %) and M (~15 %) still are, in their linear regime
    return _frames(3.0, 500 + seed, 0.05)


def _within_2se(res):
    """Whether h and M lie within 2 (marginal) SE of the truth."""
    return [abs(np.ravel(res.params[n])[0] - t) <= 2 * np.ravel(res.stderr[n])[0]
            for n, t in (("height", HEIGHTS[3.0]), ("magnetization", M_TRUE))]


def test_undetermined_bending_modulus_is_held_and_bounded():
    """Seed 0: the fit ends on the ridge of A and M (A 6.5x, M 0.39x the truth, next to where
    the steady state stops existing); the profile walked from there along the ridge brackets
    the true A on both sides, and M's marginal interval over it reaches the truth."""
    avg, frames = _noisy(0)
    res = _fit(avg, 3.0, frames=[frames])
    assert res.determined["bending_modulus"] is False
    # M ends at the step-out limit there: bounded by its own profile (tests/test_inverse_step_out.py)
    assert bool(res.determined["height"][0]) and res.determined["magnetization"] is False
    assert res.converged, res.message
    assert "not determined" in res.message
    assert np.isinf(res.stderr["bending_modulus"])
    lo, hi = res.profile_ci["bending_modulus"]
    assert (lo is None or lo <= A_TRUE) and (hi is None or A_TRUE <= hi)
    pr = res.profiles["bending_modulus"]
    assert np.all(pr.converged)  # every profile fit reached its optimum (none stuck)
    assert np.nanmin(pr.delta) == 0.0 and np.nanmax(pr.delta) > pr.threshold
    # cheap: the walk stops a side one step past the threshold (the fixed grid took 13 fits)
    assert res.context["profile_fits"] <= 10
    assert _within_2se(res)[0]  # h
    lo_m, hi_m = res.profile_ci["magnetization"]
    assert lo_m <= res.params["magnetization"] <= hi_m and lo_m <= M_TRUE <= hi_m
    assert "profile likelihood" in str(res)


def test_prior_on_the_bending_modulus():
    avg, _ = _noisy(0)
    prior_value = 1.05 * A_TRUE  # half a prior sd off the truth
    res = _fit(avg, 3.0, priors={"bending_modulus": (prior_value, 0.1)})
    assert res.converged, res.message
    assert res.determined["bending_modulus"] is True
    assert res.priors == {"bending_modulus": (prior_value, 0.1)}
    est, se = res.params["bending_modulus"], res.stderr["bending_modulus"]
    assert abs(est - A_TRUE) <= 2 * se
    assert se <= 0.1 * est * 1.02  # no worse than the prior (delta-method SE of a log-normal)
    assert "constrained by priors" in str(res)


def test_profile_intervals_of_determined_parameters_are_walds_when_linear(calibration,
                                                                          tmp_path):
    """At the calibration's noise h, A, M are determined (SEs 0.2-7 %) and the flow is linear
    in h over its interval: h's profile-likelihood interval (held fits re-fitting A and M,
    scaled by h's own independent / frames variance ratio) equals the frames covariance's Wald
    interval to 1.5 % of its half-width (the t against the normal quantile: 0.5 %), at one
    held fit a side. M's is not quite Wald's: re-fitted along the curved A-M ridge its profile
    is skewed (delta 3.45 and 4.47 at the Wald ends, not 3.84): its ends lie 5-8 % of the
    half-width below Wald's. ``res.ci`` holds the profile intervals, ``res.stderr`` stays the
    Wald SE, the table shows both and they survive the HDF5 round trip."""
    from jaxfil.io import read_hdf5, write_hdf5

    avg, frames = _frames(3.0, 100, 0.002)
    res = _fit(avg, 3.0, frames=[frames], profile=("height", "magnetization"))
    assert res.converged, res.message
    (h_lo, h_hi), = res.profile_ci["height"]  # one pair per component
    m_lo, m_hi = res.profile_ci["magnetization"]
    table = res.table
    for j, (lo, hi), tol in ((0, (h_lo, h_hi), 0.015), (2, (m_lo, m_hi), 0.15)):
        half = 0.5 * (table.ci_upper[j] - table.ci_lower[j])
        np.testing.assert_allclose([lo, hi], [table.ci_lower[j], table.ci_upper[j]],
                                   rtol=0, atol=tol * half)
        assert (table.profile_lower[j], table.profile_upper[j]) == (lo, hi)
        pr = res.profiles[res.names[j]]  # the walk bracketed both ends
        assert pr.delta.max() >= 0.99 * pr.threshold and np.all(pr.converged)
    assert np.isnan(table.profile_lower[1])  # A not profiled
    assert res.ci["height"][0][0] == h_lo and res.ci["magnetization"] == (m_lo, m_hi)
    plain = calibration[2][0]  # the same data (seed 100) without profiles
    assert res.stderr["magnetization"] == plain.stderr["magnetization"]
    np.testing.assert_array_equal(res.table.ci_upper, plain.table.ci_upper)
    assert res.context["profiled_fits"] <= 10
    assert res.component_profile_ci("height[0]") == (h_lo, h_hi)
    assert "profile 95% CI" in str(res.table) and "height[0]: in [" in str(res)
    write_hdf5(tmp_path / "fit.h5", res.to_groups())
    stored = read_hdf5(tmp_path / "fit.h5")[0]["fit"]
    np.testing.assert_allclose(np.asarray(stored["profile_ci"]["attrs"]["height"], float),
                               [h_lo, h_hi])
    np.testing.assert_allclose(stored["table"]["profile_upper"], table.profile_upper)


def test_bad_input_names_the_argument():
    avg, frames = _frames(3.0, 0, 0.02)
    with pytest.raises(ValueError, match="priors: unknown parameter 'stiffness'"):
        _fit(avg, 3.0, priors={"stiffness": (1.0, 0.1)})
    with pytest.raises(ValueError, match="priors: 'viscosity' is not free"):
        _fit(avg, 3.0, priors={"viscosity": (1e-3, 0.1)})
    with pytest.raises(ValueError, match="relative_sd must be positive"):
        _fit(avg, 3.0, priors={"bending_modulus": (A_TRUE, 0.0)})
    with pytest.raises(ValueError, match="value must be positive"):
        _fit(avg, 3.0, priors={"magnetization": (-1.0, 0.1)})
    with pytest.raises(ValueError, match="covariance='frames' needs frames"):
        _fit(avg, 3.0, covariance="frames")
    with pytest.raises(ValueError, match="covariance must be one of"):
        _fit(avg, 3.0, covariance="bootstrap")
    with pytest.raises(ValueError, match=r"frames\[0\] has no per-frame counts"):
        _fit(avg, 3.0, frames=[frames.replace(count=None)])
    with pytest.raises(ValueError, match=r"frames\[0\] must have shape"):
        _fit(avg, 3.0, frames=[frames.replace(u=frames.u[:, :5], v=frames.v[:, :5],
                                              x=frames.x[:, :5], y=frames.y[:, :5],
                                              count=frames.count[:, :5])])
    with pytest.raises(ValueError, match="profile: unknown parameter 'stiffness'"):
        _fit(avg, 3.0, profile=("stiffness",))
    with pytest.raises(ValueError, match="profile: 'viscosity' is fixed"):
        _fit(avg, 3.0, profile=("height", "viscosity"))
    with pytest.raises(ValueError, match="undetermined must be"):
        _fit(avg, 3.0, undetermined="drop")


@pytest.mark.slow
def test_point_level_calibration_many_seeds():
    """The default suite's point-level check with 100 seeds (300 estimates: bands of 2 sd)."""
    z_frames, z_indep, _ = _calibration(100)
    cover = np.mean(np.abs(z_frames) <= 2)
    rms = np.sqrt(np.mean(z_frames**2))
    print(f"\nframes: coverage {cover:.3f}, z rms {rms:.2f}; independent: coverage "
          f"{np.mean(np.abs(z_indep) <= 2):.3f}, rms {np.sqrt(np.mean(z_indep**2)):.2f}")
    assert abs(cover - 0.95) <= 0.03 and abs(rms - 1.0) <= 0.1


@pytest.mark.slow
def test_undetermined_profile_interval_over_seeds():
    """The true A lies in the profile interval in >= 90 % of 20 seeds, and h and M within 2
    (marginal) SE in >= 85 % of the seeds where A is held."""
    inside, h_m_ok = [], []
    for seed in range(20):
        avg, frames = _noisy(100 + seed)
        res = _fit(avg, 3.0, frames=[frames])
        assert res.converged, res.message
        if res.determined["bending_modulus"]:
            est, se = res.params["bending_modulus"], res.stderr["bending_modulus"]
            inside.append(abs(est - A_TRUE) <= 2 * se)
            print(f"\nseed {seed}: A determined, z {(est - A_TRUE) / se:+.2f}")
            continue
        lo, hi = res.profile_ci["bending_modulus"]
        inside.append((lo is None or lo <= A_TRUE) and (hi is None or A_TRUE <= hi))
        h_m_ok.extend(_within_2se(res))
        z = [(np.ravel(res.params[n])[0] - t) / np.ravel(res.stderr[n])[0]
             for n, t in (("height", HEIGHTS[3.0]), ("magnetization", M_TRUE))]
        print(f"\nseed {seed}: A in [{lo}, {hi}] ({'in' if inside[-1] else 'OUT'}), z h "
              f"{z[0]:+.2f}, z M {z[1]:+.2f}, {res.context['profile_fits']} profile fits")
    print(f"\ntrue A inside the interval in {np.mean(inside):.2f} of {len(inside)} seeds; "
          f"h, M within 2 SE in {np.mean(h_m_ok):.2f} of {len(h_m_ok)}")
    assert np.mean(inside) >= 0.9
    assert np.mean(h_m_ok) >= 0.85
