"""``jaxfil demo --quick`` end to end: files of every stage, plausible values, truth recovered.

The demo runs once per module (about a minute on 2 cores) and the tests read its report folder.
"""

import glob
import json
import os

import numpy as np
import pytest

import jaxfil
import piv
from jaxfil import app
from jaxfil.app.cli import main
from jaxfil.io import read_hdf5

FREQS = ("1Hz", "3Hz", "5Hz")


@pytest.fixture(scope="module", autouse=True)
def _no_compilation_cache():  # main() would turn on the user's cache for the rest of the suite
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXFIL_NO_CACHE", "1")
        yield


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    code = main(["demo", "--quick", "--out", str(out), "--seed", "0", "--no-progress"])
    return out, code


def test_demo_writes_every_stage(demo):
    out, code = demo
    assert code == 0
    names = set(os.listdir(out))
    expected = {"simulation.h5", "truth.h5", "fit.h5", "summary.md", "shapes.png",
                "fields_measured.png", "line_integrals.png", "height_vs_frequency.png",
                "rod_fields.png"}
    for f in FREQS:
        expected |= {f"images_{f}.tif", f"piv_{f}.h5", f"average_{f}.h5", f"flow_{f}.png",
                     f"model_vs_measured_{f}.png", f"height_fit_{f}.png"}
    assert expected <= names, expected - names
    assert not [n for n in names if n.endswith(".tmp")]  # atomic writes leave no temporaries
    for f in FREQS:
        images = piv.read_images(str(out / f"images_{f}.tif"))
        assert images.shape == (16, 224, 224)  # 8 double frames
        fields = piv.load(out / f"piv_{f}.h5", group="piv")
        assert len(fields) == 8 and fields[0].unit == "px"
        read_hdf5(out / f"average_{f}.h5", required={"average": ["x", "y", "u", "v", "stderr"],
                                                     "integrals": ["circulation", "flux"],
                                                     "filament": ["distance"]})
    read_hdf5(out / "fit.h5", required={"fit": ["height", "joint", "model"]})


def test_geometry_recovered(demo):
    out, _ = demo
    truth, _ = read_hdf5(out / "truth.h5")
    for f in FREQS:
        groups, params = read_hdf5(out / f"piv_{f}.h5")
        geo, tr = groups["geometry"], truth["truth"][f]
        assert not geo["flagged"].any(), geo["attrs"]["reasons"]  # bead chains, none dropped
        used = geo["frame_index"]
        d_angle = (geo["angles"] - tr["angles"][used] + 90) % 180 - 90
        assert np.abs(d_angle).max() < 0.3  # degrees
        assert np.abs(geo["centres"] - tr["centres"][used]).max() < 0.5  # px, drifting centre
        shape, _ = read_hdf5(out / f"average_{f}.h5", required={"shape": ["points", "stderr"]})
        length = app.FILAMENT_0["length"]  # the measured centre line, tip to tip, m
        assert abs(float(shape["shape"]["length"]) - length) < 0.03 * length
        assert params["frame_rate"] == 6.1


def test_averaged_field_matches_the_true_flow(demo):
    """The measured co-rotating average against the true model flow at z = h (no fitting)."""
    out, _ = demo
    truth, params = read_hdf5(out / "truth.h5")
    fit, _ = read_hdf5(out / "fit.h5")
    cutoff = float(fit["fit"]["attrs"]["near_cutoff"])
    fil = jaxfil.Filament(params["length"], params["radius"], params["bending_modulus"],
                          params["magnetization"], n_segments=32)
    for f, freq, h in zip(FREQS, (1.0, 3.0, 5.0), truth["truth"]["heights"]):
        avg, info, _ = app.read_average(out / f"average_{f}.h5")
        st = jaxfil.steady_state(fil, params["field"], freq, h, params["viscosity"])
        se = np.hypot(*np.asarray(avg.stderr))
        ok = np.isfinite(avg.u) & np.isfinite(se) & (info["distance"] >= cutoff)
        pts = np.column_stack([avg.x[ok], avg.y[ok], np.full(ok.sum(), h)])
        model = np.asarray(app.flow(st, pts))
        err = np.hypot(avg.u[ok] - model[:, 0], avg.v[ok] - model[:, 1])
        tip = 2 * np.pi * freq * params["length"] / 2
        assert ok.sum() > 80
        # errors of the size of the standard errors (a bit more: neighbouring PIV vectors are
        # correlated, so the averages' standard errors are lower bounds) ...
        assert np.sqrt(np.mean((err / se[ok]) ** 2)) < 1.6, f
        # ... and small against the tip speed everywhere outside the cut-off (7 %: with the bead
        # chains the demo draws, one node next to a tip at 5 Hz reached 6.0 % in seed 0; the
        # filament as a smooth tube stayed under 5 %)
        assert np.max(err) < 0.07 * tip, f


def test_joint_fit_recovers_truth_within_errors(demo):
    out, _ = demo
    groups, _ = read_hdf5(out / "fit.h5")
    truth, params = read_hdf5(out / "truth.h5")
    joint = groups["fit"]["joint"]
    est, se = joint["params"], joint["stderr"]
    h_true = truth["truth"]["heights"]
    assert np.all(np.isfinite(est["height"])) and np.all(se["height"] > 0)
    assert np.all(se["height"] < 0.15 * h_true)  # a measurement, not a shrug
    # 3 SE at 3 and 5 Hz (z rms 0.90 and 1.09 over 21 seeds each, |z| at most 2.5). At 1 Hz
    # the Wald SE is not calibrated: h 2.95 µm sits 0.82 µm above the wall, its likelihood is
    # asymmetric (steep below the estimate, slow above) and the SE from the curvature at the
    # estimate is smallest where h comes out low (41 seeds of the demo's 1 Hz images, PIV and
    # average, h alone, frames covariance: z rms 1.63, 2-SE coverage 0.80, |z| up to 4.3). The
    # demo profiles the heights; at 1 Hz the bound is on the profile interval: the truth within
    # 2.5x its 95 % half-width on its side (121 seeds of that set-up, session 13: at most 2.08x,
    # coverage of the interval 0.925, while 3 of them exceed 5 Wald SE; README "Uncertainties of
    # the fits").
    h_est, se_h = np.asarray(est["height"]), np.asarray(se["height"])
    fast = np.asarray(h_true) > 5e-6
    np.testing.assert_array_less(np.abs(h_est - h_true)[fast], 3 * se_h[fast])
    ends = np.asarray(joint["profile_ci"]["attrs"]["height"], float).reshape(-1, 2)
    for k in np.flatnonzero(~fast):
        side = ends[k, 1] - h_est[k] if h_true[k] > h_est[k] else h_est[k] - ends[k, 0]
        assert abs(h_true[k] - h_est[k]) < 2.5 * side, (k, h_est[k], ends[k])
    m, sm = float(est["magnetization"]), float(se["magnetization"])
    # While A is held (one field amplitude: A and M trade along a ridge), M's SE is marginal over
    # A's profile interval: ~22 % of M in the quick demo, not the ~2 % conditional on A.
    assert 0 < sm < 0.35 * params["magnetization"]
    assert abs(m - params["magnetization"]) < 3 * sm
    # A: with Cm = mu0 M H L^2 / A ~ 220 the bending matters only in thin layers at the tips; the
    # fit must either recover it or say that the data do not determine it (never a false claim).
    a, sa = float(est["bending_modulus"]), float(se["bending_modulus"])
    undetermined = json.loads(joint["fisher"]["attrs"]["undetermined"])
    assert abs(a - params["bending_modulus"]) < 3 * sa, (a, sa)
    if not bool(joint["attrs"]["converged"]):
        assert any("bending_modulus" in d for d in undetermined), joint["attrs"]["message"]
    # the fit did not just stay at its start: A started at 2x, M at 0.6x the truth
    start = json.loads(groups["fit"]["attrs"]["start"])
    assert start["bending_modulus"] == pytest.approx(2 * params["bending_modulus"])
    assert start["magnetization"] == pytest.approx(0.6 * params["magnetization"])
    # (judged against the distance to the truth, not in SEs: M's marginal SE is ~20 % of M, so
    # the 40 % start lies only ~2 SE away)
    assert abs(m - params["magnetization"]) < 0.75 * abs(start["magnetization"]
                                                         - params["magnetization"])


def test_fitted_filament_pumps_and_the_rod_does_not(demo):
    out, _ = demo
    groups, _ = read_hdf5(out / "fitted_flux.h5")
    g = groups["fitted_flux"]
    flux, se, true, rod = (np.asarray(g[k], float) for k in ("flux", "stderr", "true_flux",
                                                             "rod_flux"))
    assert np.all(flux > 0) and np.all(se > 0) and np.all(np.isfinite(se))
    np.testing.assert_array_less(np.abs(flux - true), 3 * se)  # the truth within 3 SE
    np.testing.assert_array_less(np.abs(rod), 1e-2 * flux)  # a straight rod pumps nothing
    assert "## Pumping" in (out / "summary.md").read_text()


def test_height_fit_is_plausible(demo):
    out, _ = demo
    groups, _ = read_hdf5(out / "fit.h5")
    truth, _ = read_hdf5(out / "truth.h5")
    for f, h_true in zip(FREQS, truth["truth"]["heights"]):
        g = groups["fit"]["height"][f]
        h, se = float(g["params"]["height"]), float(g["stderr"]["height"])
        if bool(g["attrs"]["unbounded"]):
            # "indistinguishable from an unbounded fluid": only a lower bound, which the truth obeys
            lower = float(g["attrs"]["lower_bound"])
            assert np.isinf(h) and np.isfinite(lower) and lower < h_true, f
        else:
            assert np.isfinite(h) and 0 < se < h
            # the straight-rod model ignores the bending: only the right scale is expected
            assert 0.4 * h_true < h < 2.5 * h_true, (f, h, h_true)


def test_line_integrals_are_plausible(demo):
    out, _ = demo
    fit, _ = read_hdf5(out / "fit.h5")
    for f in FREQS:
        groups, _ = read_hdf5(out / f"average_{f}.h5")
        ig = groups["integrals"]
        assert ig["radii"].min() > 72.4e-6 / 2  # circles around the whole filament
        assert np.all(np.isfinite(ig["circulation"])) and np.all(ig["circulation"] > 0)
        # in-plane inflow: the flow leaves along the rotation axis (the paper's finding)
        assert np.all(ig["flux"] < 0)
        # against the fitted model's field on the same grid through the same line integrals:
        # within 25 %, or within a mean azimuthal speed of 5 % of the tip speed. The circles
        # (1.1-1.3 L/2) pass 4-11 µm from the tips, within a PIV window of them, where the PIV
        # under-measures the flow (the joint fit leaves those nodes out); at 1 Hz (h 2.95 µm,
        # the flow there screened within ~h) the measured circulation on the innermost circle
        # is 0.68 +- 0.03 of the true model's (0.63-0.76), on the outermost 1.29 (the tips' peak
        # smoothed outwards), and it differs from the fitted model's by a mean azimuthal speed
        # of 2.8 +- 0.5 % of the tip speed, at most 4.1 % (41 seeds of the demo's 1 Hz images,
        # PIV and average, h fitted alone; README "Uncertainties of the fits"): the 3 % used
        # before failed 12 of them. At 3 and 5 Hz 0.87 and 0.88 there, within 25 % (at most
        # 19 %) in 21 seeds each.
        model = fit["fit"]["model"][f]
        circ_model = np.interp(ig["radii"], model["radii"], model["circulation"])
        tip = 2 * np.pi * float(f[:-2]) * 72.4e-6 / 2
        tol = np.maximum(0.25 * np.abs(circ_model), 0.05 * tip * 2 * np.pi * ig["radii"])
        assert np.all(np.abs(ig["circulation"] - circ_model) < tol), f


def test_summary_reports_truth_and_fits(demo):
    out, _ = demo
    text = (out / "summary.md").read_text()
    assert "| h at 3 Hz (µm) | 11.6 |" in text
    assert "bending_modulus (J m) | 2.7e-21" in text
    assert "did not run" not in text
    for png in glob.glob(str(out / "*.png")):
        assert f"({os.path.basename(png)})" in text


def test_images_are_reproducible_from_the_seed(demo):
    out, _ = demo
    fil = jaxfil.Filament(72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, n_segments=32)
    st = jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
    imaging = app.demo_settings(quick=True)[0]
    imaging = imaging.__class__(**{**imaging.__dict__, "n_frames": 2})
    seed = int(np.random.SeedSequence(0).generate_state(3)[1])
    a = app.synthesize(st, 3.0, imaging, seed, 72.4e-6)
    b = app.synthesize(st, 3.0, imaging, seed, 72.4e-6)
    c = app.synthesize(st, 3.0, imaging, seed + 1, 72.4e-6)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert not np.array_equal(a.frames, c.frames)
    stored = piv.read_images(str(out / "images_3Hz.tif"))[:4].reshape(a.frames.shape)
    np.testing.assert_allclose(stored, np.rint(np.clip(a.frames, 0, 1) * 4095), atol=0)


def test_joint_fit_averages_the_model_over_the_piv_window(demo, capsys):
    """The demo's joint fit uses the window-averaged model; the files carry the PIV sizes."""
    out, _ = demo
    groups, _ = read_hdf5(out / "fit.h5")
    attrs = groups["fit"]["attrs"]
    imaging, settings, _, options = app.demo_settings(quick=True)
    last = np.atleast_1d(settings.window)[-1]
    assert float(attrs["window"]) == pytest.approx(last * imaging.pixel_size)
    assert float(attrs["averaging_radius"]) == pytest.approx(settings.radius * imaging.pixel_size)
    assert int(attrs["window_order"]) == options["window_order"] >= 2
    assert "averaged over the 15.6 µm interrogation window" in (out / "summary.md").read_text()
    _, params = read_hdf5(out / "average_1Hz.h5")
    assert list(params["window"]) == list(np.atleast_1d(settings.window))
    assert params["averaging_radius"] == settings.radius
    # jaxfil fit reads the sizes from these files; a negative order is a user error (exit 2)
    code = main(["fit", str(out / "average_1Hz.h5"), "--window-order", "-1",
                 "--out", str(out / "unused.h5")])
    assert code == 2 and "--window-order" in capsys.readouterr().err


@pytest.mark.slow
def test_one_hertz_bounds_over_seeds():
    """The measurement behind the 1 Hz bounds above: the demo's 1 Hz images, PIV and average
    over seeds 0-39 and the demo's own 1 Hz stream, h fitted alone (A and M at the truth, the
    frames covariance, the demo's cut-off and window model), the measured circulation against
    the true and the fitted model's. ~10 s a seed on 2 cores (README "Uncertainties of the fits").
    """
    import inverse
    from jaxfil.app._shared import model_filament, steady
    from test_calibration_images import _pipeline

    imaging, settings, n_seg, _ = app.demo_settings(True)
    p = dict(app.FILAMENT_0)
    h_true = dict(zip(app.DEMO_FREQUENCIES, app.DEMO_HEIGHTS))[1.0]
    fil = model_filament(p, n_seg)
    state = steady(fil, p["field"], 1.0, h_true, p["viscosity"])
    options = dict(window=np.atleast_1d(settings.window)[-1] * imaging.pixel_size,
                   averaging_radius=settings.radius * imaging.pixel_size, window_order=2)
    tip = 2 * np.pi * 1.0 * p["length"] / 2

    def circulation(h, field, radii):
        vel = np.asarray(app.flow(steady(fil, p["field"], 1.0, h, p["viscosity"]), np.column_stack(
            [np.ravel(field.x), np.ravel(field.y), np.full(field.x.size, h)])))
        model = piv.VectorField(x=field.x, y=field.y, u=vel[:, 0].reshape(field.x.shape),
                                v=vel[:, 1].reshape(field.x.shape), unit="m")
        return piv.line_integrals(model, radii)[0]

    z, z_profile, ratio, speed = [], [], [], []
    seeds = [*range(40), int(np.random.SeedSequence(0).generate_state(3)[0])]
    for seed in seeds:
        data, frames, avg = _pipeline(app, seed, state, h_true, frequency=1.0, with_average=True)
        fits = [inverse.fit([data], fil, p["field"], [1.0], p["viscosity"], free=("height",),
                            initial={"height": [h_true]}, frames=[frames], **options, **more)
                for more in ({}, {"bounds": {"height": (h_true * (1 - 1e-7),
                                                        h_true * (1 + 1e-7))}})]
        h, se = float(fits[0].params["height"][0]), float(fits[0].stderr["height"][0])
        z.append((h - h_true) / se)
        # the signed root of the profile's chi-square at the truth, scaled as the fit scales
        # its profiles (inverse._fit._profile_scale: independent over frames variance)
        scale = (fits[0].frame_correlation["stderr_independent"][0] / se) ** 2
        delta = scale * max(fits[1].chi2 - fits[0].chi2, 0.0) / fits[0].residual_variance
        z_profile.append(np.sign(h - h_true) * np.sqrt(delta))
        circ, radii = np.asarray(avg["circulation"]), np.asarray(avg["radii"])
        ratio.append(circ / circulation(h_true, avg["average"], radii))
        speed.append(np.abs(circ - circulation(h, avg["average"], radii)) / (2 * np.pi * radii)
                     / tip)
    z, z_profile, ratio, speed = map(np.asarray, (z, z_profile, ratio, speed))
    for name, v in (("Wald", z), ("profile", z_profile)):
        print(f"1 Hz h ({name}): z mean {v.mean():+.2f}, rms {np.sqrt(np.mean(v**2)):.2f}, "
              f"2-SE coverage {np.mean(np.abs(v) <= 2):.3f}, |z| > 3 in {np.sum(np.abs(v) > 3)}, "
              f"max {np.abs(v).max():.2f} over {len(v)}")
    print("measured / true circulation per circle, mean:", np.round(ratio.mean(0), 3))
    print("|measured - fitted| / (2 pi r tip speed), max:", np.round(speed.max(0), 4))
    assert np.all(np.abs(z) < 5)  # test_joint_fit_recovers_truth_within_errors' 1 Hz bound
    assert np.all(speed < 0.05)  # test_line_integrals_are_plausible's floor
