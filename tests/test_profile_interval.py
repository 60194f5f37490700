"""Profile-likelihood intervals of determined parameters (``inverse.fit(..., profile=(...))``).

The search (``inverse._stats.profile_interval``) against objectives whose interval is known in
closed form: a quadratic (a linear-Gaussian model: the interval is Wald's), a one-parameter
non-quadratic chi-square, an open side, a side where the model cannot be evaluated. The fitted
case (a linear regime: profile = Wald) is in tests/test_inverse_uncertainty.py, which shares the
compiled fit program. The slow test is the calibration over seeds at 1 Hz, where the Wald SE of
the height is not calibrated (README "Uncertainties of the fits").
"""

import json
import os

import numpy as np
import pytest

from inverse._stats import chi2_quantile_1, profile_interval

Q = chi2_quantile_1(0.95)


def _counted(fn):
    calls = []

    def objective(t):
        calls.append(t)
        return fn(t)

    return objective, calls


@pytest.mark.parametrize("sd_guess", [1.0, 0.6, 1.7])
def test_quadratic_profile_gives_the_wald_interval(sd_guess):
    """chi2 = 100 + ((t - 2) / 0.3)^2 (a linear-Gaussian model): the interval is 2 -+ 1.96 x
    0.3 whatever the starting half-width (the Wald guess, off by sd_guess), to round-off when
    the guess is right (one evaluation a side)."""
    sd = 0.3
    objective, calls = _counted(lambda t: 100.0 + ((t - 2.0) / sd) ** 2)
    lo, hi, _ = profile_interval(objective, 2.0, 100.0, np.sqrt(Q) * sd * sd_guess, 1.0 * Q)
    half = np.sqrt(Q) * sd
    np.testing.assert_allclose([lo, hi], [2.0 - half, 2.0 + half], rtol=0, atol=0.01 * half)
    if sd_guess == 1.0:
        assert len(calls) == 2
        np.testing.assert_allclose([lo, hi], [2.0 - half, 2.0 + half], rtol=1e-12)
    assert len(calls) <= 6


@pytest.mark.parametrize("sigma", [0.05, 0.2, 0.35])
def test_non_quadratic_profile_against_its_exact_interval(sigma):
    """chi2(t) = ((e^t - 1) / sigma)^2, t = ln p of a positive parameter p measured with sd
    sigma about p = 1: exact ends ln(1 -+ sigma sqrt(q)); the Wald interval -+sigma sqrt(q) in t
    (curvature at t = 0) is wrong by up to 0.3 half-widths at sigma = 0.35."""
    objective, calls = _counted(lambda t: (np.expm1(t) / sigma) ** 2)
    lo, hi, points = profile_interval(objective, 0.0, 0.0, np.sqrt(Q) * sigma, Q)
    exact = np.log1p(-sigma * np.sqrt(Q)), np.log1p(sigma * np.sqrt(Q))
    half = 0.5 * (exact[1] - exact[0])
    np.testing.assert_allclose([lo, hi], exact, rtol=0, atol=0.01 * half)
    if sigma == 0.35:  # the case the search is for: Wald's end is far off
        assert abs(-np.sqrt(Q) * sigma - exact[0]) > 0.25 * half
    assert len(calls) <= 10
    assert points[0.0] == 0.0 and len(points) == len(calls) + 1


def test_open_side_and_a_side_without_a_model():
    """A profile that levels off below the threshold is open on that side (inf); where the
    objective is NaN past some point (e.g. past step-out) the search steps back, then gives
    up on that side rather than report an end it did not see."""
    flat = lambda t: t**2 if t < 0 else 0.5 * Q * np.tanh(t)  # noqa: E731
    lo, hi, _ = profile_interval(flat, 0.0, 0.0, np.sqrt(Q), Q)
    assert hi == np.inf and lo == pytest.approx(-np.sqrt(Q), abs=1e-9)
    cliff = lambda t: np.nan if t > 1.5 else t**2  # noqa: E731
    lo, hi, points = profile_interval(cliff, 0.0, 0.0, np.sqrt(Q), Q)
    assert hi == np.inf and lo == pytest.approx(-np.sqrt(Q), abs=1e-9)
    assert any(np.isnan(v) for v in points.values())
    # a crossing just inside the cliff is still found (the step halves back to it)
    lo, hi, _ = profile_interval(lambda t: np.nan if t > 2.5 else t**2, 0.0, 0.0, 2.4, Q)
    assert hi == pytest.approx(np.sqrt(Q), abs=0.01)


def test_a_held_point_below_the_estimate_becomes_the_minimum():
    """An estimate slightly off the minimum (an optimiser's tolerance): the interval is that
    of the true minimum."""
    lo, hi, _ = profile_interval(lambda t: (t - 0.1) ** 2, 0.0, 0.01, np.sqrt(Q), Q)
    np.testing.assert_allclose([lo, hi], [0.1 - np.sqrt(Q), 0.1 + np.sqrt(Q)], atol=0.02)


def test_bad_arguments():
    with pytest.raises(ValueError, match="half_width must be positive"):
        profile_interval(lambda t: t**2, 0.0, 0.0, 0.0, Q)
    with pytest.raises(ValueError, match="threshold must be positive"):
        profile_interval(lambda t: t**2, 0.0, 0.0, 1.0, np.nan)


# --- the calibration at 1 Hz over seeds (slow) ---

ONE_HERTZ_SEEDS = 120  # 2 sd of a 0.95 coverage over 120 draws: 0.040, the band


def demo_seed(seed, frequency=1.0):
    """The demo's images, PIV and average at `frequency` (Hz) of one seed (``seed`` None: the
    demo's own stream at 1 Hz), h fitted alone (A, M at the truth, frames covariance, the demo's
    cut-off and window model; started at the truth, as in session 12: LM then stops at its
    iteration limit in 6 of 121 seeds with the estimate already there, e.g. seed 7, 2.95664 µm
    against 2.95666 µm converged from 1.1x the truth) with its profile interval:
    ``{seed, truth, h, se, wald, profile, n_fits, converged, walked}`` (SI; walked: the
    profile's points and their delta)."""
    import inverse
    from jaxfil import app
    from jaxfil.app._shared import model_filament, steady
    from test_calibration_images import _pipeline

    imaging, settings, n_seg, _ = app.demo_settings(True)
    p = dict(app.FILAMENT_0)
    h_true = dict(zip(app.DEMO_FREQUENCIES, app.DEMO_HEIGHTS))[frequency]
    fil = model_filament(p, n_seg)
    state = steady(fil, p["field"], frequency, h_true, p["viscosity"])
    if seed is None:
        seed = int(np.random.SeedSequence(0).generate_state(3)[0])
    data, frames = _pipeline(app, seed, state, h_true, frequency=frequency)
    res = inverse.fit([data], fil, p["field"], [frequency], p["viscosity"], free=("height",),
                      initial={"height": [h_true]}, frames=[frames], profile=("height",),
                      window=np.atleast_1d(settings.window)[-1] * imaging.pixel_size,
                      averaging_radius=settings.radius * imaging.pixel_size, window_order=2)
    lo, hi = res.profile_ci["height"][0]
    walked = res.profiles["height[0]"]
    return {"seed": seed, "truth": h_true, "h": float(res.params["height"][0]),
            "se": float(res.stderr["height"][0]),
            "wald": [float(res.table.ci_lower[0]), float(res.table.ci_upper[0])],
            "profile": [np.nan if lo is None else lo, np.nan if hi is None else hi],
            "n_fits": int(res.context["profiled_fits"]), "converged": bool(res.converged),
            "walked": [walked.values.tolist(), walked.delta.tolist()]}


def coverage(records):
    """Coverage of the truth by the Wald and the profile intervals over the records."""
    def inside(key):
        return np.mean([(r[key][0] <= r["truth"] <= r[key][1]) for r in records])
    return inside("wald"), inside("profile")


@pytest.mark.slow
def test_one_hertz_profile_interval_is_calibrated():
    """Over 120 seeds of the demo's 1 Hz images (h alone, the frames covariance) the 95 %
    profile interval holds the truth in 0.95 +- 0.04 of them (the band 2 sd of the estimate);
    the Wald interval does not (0.80 over 41 seeds in session 12). ~15 s a seed on 2 cores.
    ``JAXFIL_PROFILE_RECORDS=path`` appends each seed's record (JSON lines)."""
    path = os.environ.get("JAXFIL_PROFILE_RECORDS")
    records = []
    for seed in range(ONE_HERTZ_SEEDS):
        records.append(demo_seed(seed))
        if path:
            with open(path, "a") as fh:
                fh.write(json.dumps(records[-1]) + "\n")
    assert all(np.all(np.isfinite(r["profile"])) for r in records)  # both sides closed
    wald, profile = coverage(records)
    print(f"1 Hz h over {len(records)} seeds: 95 % coverage Wald {wald:.3f}, profile {profile:.3f}")
    assert abs(profile - 0.95) <= 0.04


def test_summary_shows_the_profile_interval_next_to_the_wald_one():
    """The report's table: a profiled height shows estimate ± SE and its profile interval,
    and whether the truth lies inside it (a stored fit group, as read_hdf5 returns it)."""
    from jaxfil.app._report import summary_text

    h, se, truth = 2.58e-6, 0.105e-6, 2.95e-6
    joint = {"params": {"height": np.array([h]), "bending_modulus": np.float64(2.7e-21),
                        "magnetization": np.float64(3.3e-8)},
             "stderr": {"height": np.array([se]), "bending_modulus": np.float64(1e-22),
                        "magnetization": np.float64(1e-9)},
             "profile_ci": {"attrs": {"height": np.array([2.46e-6, 3.19e-6])}},
             "fisher": {"attrs": {"undetermined": "[]"}},
             "attrs": {"free": json.dumps(["height", "bending_modulus", "magnetization"]),
                       "not_determined": "[]", "priors": "[]", "covariance_method": "frames",
                       "converged": True, "message": "converged", "chi2": 1.0, "dof": 1}}
    fit = {"frequencies": np.array([1.0]), "joint": joint, "excluded": [0],
           "height": {"1Hz": {"params": {"height": np.array([h])},
                              "stderr": {"height": np.array([se])}, "attrs": {}}},
           "attrs": {"start": "{}"}}
    text = summary_text(fit, {"heights": np.array([truth]), "bending_modulus": 2.7e-21,
                              "magnetization": 3.3e-8}, {}, [], [])
    row = next(line for line in text.splitlines() if line.startswith("| h at 1 Hz"))
    assert "2.58 ± 0.11; 95 % [2.46, 3.19] (profile)" in row, row
    assert "(in profile CI)" in row and "-3.52" in row, row  # Wald's z stays
    assert "profile-likelihood interval" in text
