"""FFT cross-correlation PIV (piv.correlate and its building blocks), validation, physical units.

The synthetic images are made here (independent of piv's own generator): Gaussian particles whose
intensity is integrated over each pixel with erf, random positions, a known displacement field
applied symmetrically (frame a at p - d(p)/2, frame b at p + d(p)/2, so the truth at a window
centre p is d(p)), Gaussian noise, fixed seeds.
"""

import os
import warnings

import numpy as np
import pytest
from scipy.special import erf

import piv
from piv import FLAG_INVALID, FLAG_MASKED, FLAG_REPLACED, FLAG_VALID


def render(shape, xs, ys, diameter):
    """Particles (e^-2 diameter ``diameter`` px) at (xs, ys), erf-integrated over each pixel."""
    sigma = diameter / 4.0
    img = np.zeros(shape)
    r = int(np.ceil(3 * sigma)) + 1
    off = np.arange(-r, r + 1)
    px = np.round(xs).astype(int)[:, None] + off
    py = np.round(ys).astype(int)[:, None] + off
    c = np.sqrt(2.0) * sigma
    ex = 0.5 * (erf((px + 0.5 - xs[:, None]) / c) - erf((px - 0.5 - xs[:, None]) / c))
    ey = 0.5 * (erf((py + 0.5 - ys[:, None]) / c) - erf((py - 0.5 - ys[:, None]) / c))
    val = ey[:, :, None] * ex[:, None, :] * (2 * np.pi * sigma**2)  # peak intensity ~1
    rows = np.broadcast_to(py[:, :, None], val.shape)
    cols = np.broadcast_to(px[:, None, :], val.shape)
    ok = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    np.add.at(img, (rows[ok], cols[ok]), val[ok])
    return img


def make_pair(shape, displacement, diameter=3.0, density=0.02, noise=0.05, seed=0):
    """Image pair for ``displacement(x, y) -> (u, v)`` in px (u right, v down)."""
    rng = np.random.default_rng(seed)
    margin = 12
    n = int(density * (shape[0] + 2 * margin) * (shape[1] + 2 * margin))
    x = rng.uniform(-margin, shape[1] + margin, n)
    y = rng.uniform(-margin, shape[0] + margin, n)
    u, v = displacement(x, y)
    a = render(shape, x - u / 2, y - v / 2, diameter)
    b = render(shape, x + u / 2, y + v / 2, diameter)
    a += noise * rng.standard_normal(shape)
    b += noise * rng.standard_normal(shape)
    return a, b


def uniform(u0, v0):
    return lambda x, y: (np.full_like(x, u0), np.full_like(x, v0))


SHAPE = (256, 256)
MULTI = dict(window=(96, 48, 48), step=(32, 16, 16))


# ------------------------------------------------------------------------------------------
# accuracy
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep():
    """Uniform sub-pixel shifts 0..1 px (u = s, v = -0.6 s): single pass vs multi-pass errors."""
    rows = []
    for k, s in enumerate(np.linspace(0.0, 1.0, 11)):
        a, b = make_pair(SHAPE, uniform(s, -0.6 * s), seed=k)
        out = [s]
        for kwargs in (dict(window=48, step=16), MULTI):
            f = piv.correlate(a, b, **kwargs)
            eu = f.u - s
            ev = f.v + 0.6 * s
            out += [eu.mean(), ev.mean(), np.sqrt(np.mean(eu**2 + ev**2) / 2)]
        rows.append(out)
    table = np.array(rows)
    print("\n shift | single: bias_u bias_v rms | multi: bias_u bias_v rms   (px)")
    for r in table:
        print(" {:.1f}   | {:+.4f} {:+.4f} {:.4f} | {:+.4f} {:+.4f} {:.4f}".format(*r))
    return table


def test_multipass_meets_accuracy_target(sweep):
    bias = np.abs(sweep[:, [4, 5]])
    rms = sweep[:, 6]
    assert bias.max() <= 0.01, bias.max()
    assert rms.max() <= 0.02, rms.max()


def test_single_pass_underestimates_and_multipass_removes_it(sweep):
    s = sweep[:, 0]
    bias_u_single, bias_u_multi = sweep[:, 1], sweep[:, 4]
    mid = (s > 0.25) & (s < 0.95)
    # single pass: pulled towards zero (u > 0 under-estimated, v < 0 over-estimated upwards)
    assert np.all(bias_u_single[mid] < 0)
    assert np.all(sweep[mid, 2] > 0)
    worst_single = np.abs(sweep[:, [1, 2]]).max()
    worst_multi = np.abs(sweep[:, [4, 5]]).max()
    assert worst_single > 0.02
    assert worst_multi < 0.5 * worst_single
    assert np.abs(bias_u_multi[mid]).mean() < 0.5 * np.abs(bias_u_single[mid]).mean()


def test_sign_convention_right_and_down():
    a, b = make_pair(SHAPE, uniform(2.0, 3.0), noise=0.0)
    f = piv.correlate(a, b, window=48, step=32)
    assert f.unit == "px"
    np.testing.assert_allclose(np.median(f.u), 2.0, atol=0.1)
    np.testing.assert_allclose(np.median(f.v), 3.0, atol=0.1)
    # window centres: origin at the centre of pixel (0, 0), grid centred on the image
    x, y = piv.window_centres(SHAPE, 48, 32)
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.y, y)
    assert x[0, 0] == 23.5 + (256 - (6 * 32 + 48)) // 2


def test_solid_body_rotation_recovered():
    c = 127.5
    half = 0.035 / 2  # rotation angle between the frames: 0.035 rad (4.5 px at the corners)

    def rot(x, y):
        k = 2 * np.sin(half)
        return -k * (y - c), k * (x - c)

    a, b = make_pair(SHAPE, rot, seed=3)
    f = piv.correlate(a, b, **MULTI)
    tu, tv = rot(f.x, f.y)
    rms = np.sqrt(np.mean((f.u - tu) ** 2 + (f.v - tv) ** 2) / 2)  # whole field, edges included
    assert rms < 0.04, rms
    single = piv.correlate(a, b, window=48, step=16)
    rms_single = np.sqrt(np.mean((single.u - tu) ** 2 + (single.v - tv) ** 2) / 2)
    assert rms < 0.6 * rms_single
    assert np.mean(f.flags == FLAG_VALID) > 0.95
    # vorticity: du/dy - dv/dx in image coordinates = -2 k, recovered within 2 %
    k = 2 * np.sin(half)
    dv_dx = np.gradient(f.v, f.x[0], axis=1)
    du_dy = np.gradient(f.u, f.y[:, 0], axis=0)
    np.testing.assert_allclose(np.median(dv_dx - du_dy), 2 * k, rtol=0.02)


def test_outlier_in_correlation_is_flagged_and_replaced():
    a, b = make_pair(SHAPE, uniform(1.5, 0.5), seed=4)
    rng = np.random.default_rng(99)
    x, y = piv.window_centres(SHAPE, 48, 16)
    i, j = 6, 7
    r0, c0 = int(y[i, j] - 23.5), int(x[i, j] - 23.5)
    # decorrelate one interrogation window of frame b: fresh particles there
    other = render(SHAPE, rng.uniform(0, 256, 1500), rng.uniform(0, 256, 1500), 3.0)
    b[r0:r0 + 48, c0:c0 + 48] = other[r0:r0 + 48, c0:c0 + 48]
    raw = piv.correlate(a, b, window=48, step=16, validate=False)
    assert np.hypot(raw.u[i, j] - 1.5, raw.v[i, j] - 0.5) > 1.0  # garbage
    f = piv.correlate(a, b, window=48, step=16)
    assert f.flags[i, j] == FLAG_REPLACED
    assert abs(f.u[i, j] - 1.5) < 0.2 and abs(f.v[i, j] - 0.5) < 0.2
    without = piv.correlate(a, b, window=48, step=16, replace=False)
    assert without.flags[i, j] == FLAG_INVALID and np.isnan(without.u[i, j])


def test_validation_functions():
    rng = np.random.default_rng(0)
    u = 1.0 + 0.02 * rng.standard_normal((12, 14))
    v = -0.5 + 0.02 * rng.standard_normal((12, 14))
    spots = [(0, 0), (5, 6), (11, 13), (3, 10)]
    for r, c in spots:
        u[r, c] += 4.0
    v[8, 2] -= 3.0
    spots.append((8, 2))
    u[2, 2] = np.nan  # a missing vector is ignored, never an outlier
    bad = piv.normalized_median_test(u, v, threshold=2.0, eps=0.1)
    assert sorted(map(tuple, np.argwhere(bad))) == sorted(spots)
    ru, rv = piv.replace_outliers(u, v, bad)
    np.testing.assert_allclose(ru[bad], 1.0, atol=0.1)
    np.testing.assert_allclose(rv[bad], -0.5, atol=0.1)
    assert np.isnan(ru[2, 2])  # not in `invalid`: left alone
    # global std and snr filters
    assert piv.global_std_filter(u, v, 3.0)[5, 6]
    assert not piv.global_std_filter(u, v, 3.0)[1, 1]
    np.testing.assert_array_equal(piv.snr_filter(np.array([1.1, 2.0, np.nan]), 1.3),
                                  [True, False, False])
    # a region without any valid vector stays NaN
    inv = np.zeros((5, 5), bool)
    inv[:] = True
    uu, vv = piv.replace_outliers(np.ones((5, 5)), np.ones((5, 5)), inv)
    assert np.all(np.isnan(uu))
    # holes are filled from their rim inwards
    inv = np.zeros((9, 9), bool)
    inv[2:7, 2:7] = True
    uu, _ = piv.replace_outliers(np.ones((9, 9)), np.zeros((9, 9)), inv)
    np.testing.assert_allclose(uu, 1.0)


def test_snr_and_std_threshold_options():
    a, b = make_pair(SHAPE, uniform(1.0, 1.0), seed=5)
    f = piv.correlate(a, b, window=48, step=16)
    assert np.all(np.isfinite(f.snr)) and np.all(f.snr > 1)
    g = piv.correlate(a, b, window=48, step=16, snr_threshold=1e6, replace=False)
    assert np.all(g.flags == FLAG_INVALID)
    h = piv.correlate(a, b, window=48, step=16, std_threshold=4.0)
    assert np.mean(h.flags == FLAG_VALID) > 0.95


# ------------------------------------------------------------------------------------------
# masks
# ------------------------------------------------------------------------------------------


def test_mask_semantics():
    a, b = make_pair(SHAPE, uniform(1.3, -0.7), seed=6)
    mask = np.zeros(SHAPE, bool)
    mask[96:160, 64:192] = True  # e.g. the filament
    # a bright object that does not move sits in the masked region: it must not contribute
    a[100:156, 70:186] += 3.0
    b[100:156, 70:186] += 3.0
    f = piv.correlate(a, b, window=48, step=16, mask=mask)
    x, y = piv.window_centres(SHAPE, 48, 16)
    frac = np.zeros(x.shape)
    for (i, j), _ in np.ndenumerate(x):
        r0, c0 = int(y[i, j] - 23.5), int(x[i, j] - 23.5)
        frac[i, j] = mask[r0:r0 + 48, c0:c0 + 48].mean()
    assert np.array_equal(f.flags == FLAG_MASKED, frac > 0.5)
    assert np.all(np.isnan(f.u[frac > 0.5])) and np.all(np.isnan(f.v[frac > 0.5]))
    partly = (frac > 0.1) & (frac <= 0.5)
    assert partly.sum() >= 8
    assert np.all(f.flags[partly] != FLAG_MASKED)
    # a smaller effective window: more loss of pairs in one pass, still close
    np.testing.assert_allclose(f.u[partly], 1.3, atol=0.25)
    np.testing.assert_allclose(f.v[partly], -0.7, atol=0.25)
    # without the mask the stationary object drags those vectors towards zero
    g = piv.correlate(a, b, window=48, step=16, validate=False)
    assert np.median(np.abs(g.u[partly] - 1.3)) > 0.3
    # mask_fraction=1 keeps every window that has any fluid
    h = piv.correlate(a, b, window=48, step=16, mask=mask, mask_fraction=1.0)
    np.testing.assert_array_equal(h.flags == FLAG_MASKED, frac == 1.0)
    assert 0 < np.sum(frac == 1.0) < np.sum(frac > 0.5)
    # multi-pass with a mask
    m = piv.correlate(a, b, window=(64, 48, 48), step=16, mask=mask)
    np.testing.assert_array_equal(m.flags == FLAG_MASKED, frac > 0.5)
    np.testing.assert_allclose(m.u[partly], 1.3, atol=0.15)
    np.testing.assert_allclose(m.v[partly], -0.7, atol=0.15)
    ok = m.flags == FLAG_VALID
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.mean(m.u[ok]), 1.3, atol=0.02)
    np.testing.assert_allclose(np.mean(m.v[ok]), -0.7, atol=0.02)


def test_bad_masks():
    a, b = make_pair((64, 64), uniform(0.5, 0.5))
    with pytest.raises(ValueError, match="whole image"):
        piv.correlate(a, b, window=32, step=16, mask=np.ones((64, 64), bool))
    with pytest.raises(ValueError, match="mask must have the image shape"):
        piv.correlate(a, b, window=32, step=16, mask=np.zeros((64, 63), bool))
    with pytest.raises(ValueError, match="mask_fraction"):
        piv.correlate(a, b, window=32, step=16, mask_fraction=1.5)


# ------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("correlation", ["circular", "linear"])
def test_planes_contract(correlation):
    rng = np.random.default_rng(2)
    a = rng.random((96, 96))
    b = np.roll(a, (3, -5), axis=(0, 1))  # 5 px left, 3 px down
    x, y, planes, frac = piv.correlation_planes(a, b, 32, 16, correlation=correlation)
    assert planes.shape == (5, 5, 32, 32) and planes.dtype == np.float64
    assert np.all(frac == 0)
    i, j = np.unravel_index(planes[2, 2].argmax(), (32, 32))
    assert (i - 16, j - 16) == (3, -5)
    assert planes[2, 2].max() <= 1.0 + 1e-12  # normalised
    dx, dy, snr = piv.peak_displacement(planes)
    np.testing.assert_allclose(np.median(dx), -5, atol=0.3)
    np.testing.assert_allclose(np.median(dy), 3, atol=0.3)


def test_circular_vs_linear():
    a, b = make_pair(SHAPE, uniform(2.3, -1.2), seed=7)
    fc = piv.correlate(a, b, window=48, step=16, correlation="circular")
    fl = piv.correlate(a, b, window=48, step=16, correlation="linear")
    for f in (fc, fl):
        np.testing.assert_allclose(np.median(f.u), 2.3, atol=0.15)
        np.testing.assert_allclose(np.median(f.v), -1.2, atol=0.15)
    # different estimators: the zero-padded planes have no wrap-around
    assert not np.allclose(fc.u, fl.u)
    rng = np.random.default_rng(3)
    p = rng.random((64, 64))
    q = np.roll(p, 20, axis=1)  # large shift: the circular plane wraps it to -12
    _, _, pc, _ = piv.correlation_planes(p, q, 32, 32, correlation="circular")
    _, _, pl, _ = piv.correlation_planes(p, q, 32, 32, correlation="linear")
    assert np.unravel_index(pc[0, 0].argmax(), (32, 32))[1] != 16 + 20
    assert pl[0, 0, 16, 16 - 12] < pc[0, 0, 16, 16 - 12]
    # with window deformation both converge to the truth
    for corr in ("circular", "linear"):
        m = piv.correlate(a, b, **MULTI, correlation=corr)
        np.testing.assert_allclose(np.mean(m.u), 2.3, atol=0.02)
        np.testing.assert_allclose(np.mean(m.v), -1.2, atol=0.02)


def test_summed_planes_ensemble():
    """Planes of several weak pairs summed, then one peak search (ensemble correlation)."""
    total = None
    for seed in range(4):
        a, b = make_pair((128, 128), uniform(0.8, 1.6), density=0.004, noise=0.1, seed=seed)
        x, y, planes, _ = piv.correlation_planes(a, b, 32, 16)
        total = planes if total is None else total + planes
    dx, dy, snr = piv.peak_displacement(total)
    assert dx.shape == x.shape
    np.testing.assert_allclose(np.median(dx), 0.8, atol=0.1)
    np.testing.assert_allclose(np.median(dy), 1.6, atol=0.1)
    # a predictor (e.g. a previous pass) makes the planes measure the residual
    pred = piv.VectorField(x=x, y=y, u=np.full(x.shape, 0.8), v=np.full(x.shape, 1.6), unit="px")
    a, b = make_pair((128, 128), uniform(0.8, 1.6), seed=9)
    _, _, planes, _ = piv.correlation_planes(a, b, 32, 16, predictor=pred)
    rx, ry, _ = piv.peak_displacement(planes)
    assert np.abs(np.median(rx)) < 0.03 and np.abs(np.median(ry)) < 0.03


@pytest.mark.parametrize("kwargs", [
    dict(correlation="circular", masked=True, subpixel="parabolic"),
    dict(correlation="linear", search=48, normalize=False),
])
def test_fused_pass_equals_planes_then_peak(kwargs):
    """correlate's fused pass (windows cut, correlated and peak-searched per row of the grid in one
    compiled call) gives the vectors of the two public building blocks run one after the other."""
    kwargs = dict(kwargs)
    a, b = make_pair((128, 144), lambda x, y: (1.3 + 0.01 * y, -0.7 + 0.01 * x), seed=11)
    mask = None
    if kwargs.pop("masked", False):
        mask = np.zeros(a.shape, bool)
        mask[50:80, 40:100] = True
    subpixel = kwargs.pop("subpixel", "gauss")
    f = piv.correlate(a, b, window=32, step=16, mask=mask, validate=False, subpixel=subpixel,
                      **kwargs)
    x, y, planes, frac = piv.correlation_planes(a, b, 32, 16, mask=mask, **kwargs)
    dx, dy, snr = piv.peak_displacement(planes, subpixel=subpixel)
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.y, y)
    keep = f.flags != FLAG_MASKED
    assert keep.sum() > 0.8 * keep.size and np.all(np.isfinite(f.u[keep]))
    np.testing.assert_allclose(f.u[keep], dx[keep], rtol=0, atol=1e-10)
    np.testing.assert_allclose(f.v[keep], dy[keep], rtol=0, atol=1e-10)
    np.testing.assert_allclose(f.snr[keep], snr[keep], rtol=1e-10)
    if mask is not None:
        assert np.any(f.flags == FLAG_MASKED) and np.all(frac[~keep] > 0.5)


def test_warm_calls_do_not_recompile():
    """Every pass is one compiled correlation call (and one deformation call per frame) with static
    shapes: a three-pass run compiles one correlation kernel for the 64 px pass, one shared by both
    32 px passes and one deformation kernel, and a second pair of the same shape compiles
    nothing. Compilations are counted through JAX's public monitoring events."""
    import jax.monitoring

    kernels = ("_displacements_from_images", "resample")
    compiled = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(kwargs.get("fun_name", ""))

    def counts():
        return [sum(name == f"jit({k})" for name in compiled) for k in kernels]

    shape = (176, 160)  # a shape no other test uses, so the caches start without it
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        a, b = make_pair(shape, uniform(1.2, 0.4), seed=12)
        piv.correlate(a, b, window=(64, 32, 32), step=(32, 16, 16))
        # correlation: one for 64 px, one for both 32 px passes; deformation: one for every frame
        assert counts() == [2, 1], compiled
        a, b = make_pair(shape, uniform(-0.5, 2.1), seed=13)
        f = piv.correlate(a, b, window=(64, 32, 32), step=(32, 16, 16))
        assert counts() == [2, 1], compiled
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    np.testing.assert_allclose(np.median(f.u), -0.5, atol=0.05)
    np.testing.assert_allclose(np.median(f.v), 2.1, atol=0.05)


@pytest.mark.parametrize("order", [1, 3, 5])
def test_deformation_equals_scipy_map_coordinates(order):
    """piv._deform's B-spline resampling (JAX) against scipy.ndimage.map_coordinates on the same
    coefficients (mode "mirror"), with shifts that leave the image far beyond its edges."""
    from scipy import ndimage

    from piv import _deform

    rng = np.random.default_rng(order)
    img = rng.random((37, 53))
    rows, cols = np.indices(img.shape, dtype=float)
    sy = 0.7 + 1.2 * np.cos(cols / 9) + rng.normal(0, 30, img.shape)
    sx = -2.3 + 1.5 * np.sin(rows / 7) + rng.normal(0, 3, img.shape)
    coef = ndimage.spline_filter(img, order=order, mode="mirror") if order > 1 else img
    ref = ndimage.map_coordinates(coef, np.stack([rows + sy, cols + sx]), order=order,
                                  mode="mirror", prefilter=False)
    out = np.asarray(_deform.resample(_deform.spline_coefficients(img, order), sy, sx, order=order))
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13)
    # integer shifts inside the image reproduce the pixels (interpolating spline)
    out = _deform.resample(_deform.spline_coefficients(img, order), np.full(img.shape, 2.0),
                           np.full(img.shape, -1.0), order=order)
    np.testing.assert_allclose(np.asarray(out)[:-2, 1:], img[2:, :-1], rtol=0, atol=1e-12)


def test_peak_displacement_subpixel_and_snr():
    yy, xx = np.mgrid[:32, :32]
    plane = np.exp(-((xx - 16.3) ** 2 + (yy - 14.8) ** 2) / 4.0)
    plane2 = plane + 0.5 * np.exp(-((xx - 5) ** 2 + (yy - 25) ** 2) / 4.0)
    dx, dy, snr = piv.peak_displacement(np.stack([plane, plane2]))
    np.testing.assert_allclose(dx, 0.3, atol=1e-9)  # the Gaussian estimator is exact here
    np.testing.assert_allclose(dy, -1.2, atol=1e-9)
    assert snr[0] > 5  # next highest value just outside the 5 x 5 exclusion zone
    np.testing.assert_allclose(snr[1], 2.0, rtol=0.05)
    dxp, _, _ = piv.peak_displacement(plane, subpixel="parabolic")
    assert abs(dxp - 0.3) < 0.1
    # negative neighbours: parabolic fallback, no NaN
    neg = plane - 0.2
    assert np.isfinite(piv.peak_displacement(neg)[0])
    # a peak on the border cannot be refined
    edge = np.exp(-((xx - 0) ** 2 + (yy - 16) ** 2) / 4.0)
    assert np.isnan(piv.peak_displacement(edge)[0])
    with pytest.raises(ValueError, match="NaN"):
        piv.peak_displacement(np.full((8, 8), np.nan))


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------


def test_bad_input():
    a = np.random.default_rng(0).random((64, 64))
    with pytest.raises(ValueError, match="same shape"):
        piv.correlate(a, a[:, :60])
    with pytest.raises(ValueError, match="2-D"):
        piv.correlate(np.stack([a, a]), np.stack([a, a]))
    bad = a.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        piv.correlate(a, bad, window=32)
    with pytest.raises(ValueError, match="larger than the image"):
        piv.correlate(a, a, window=96)
    with pytest.raises(ValueError, match="step must be positive"):
        piv.correlate(a, a, window=32, step=0)
    with pytest.raises(ValueError, match="step must be positive"):
        piv.correlate(a, a, window=(32, 16), step=(16, -1))
    with pytest.raises(ValueError, match="window must be >= 4"):
        piv.correlate(a, a, window=2, step=1)
    with pytest.raises(ValueError, match="step has 3 entries"):
        piv.correlate(a, a, window=(32, 16), step=(16, 8, 8))
    with pytest.raises(ValueError, match="correlation must be one of"):
        piv.correlate(a, a, window=32, correlation="direct")
    with pytest.raises(ValueError, match="subpixel must be one of"):
        piv.correlate(a, a, window=32, subpixel="centroid")
    with pytest.raises(ValueError, match="integer"):
        piv.correlate(a, a, window=32.5)


@pytest.mark.parametrize("value", [0.0, 255.0])
def test_blank_or_saturated_images_are_invalid_with_warning(value):
    blank = np.full((96, 96), value)
    with pytest.warns(RuntimeWarning, match="blank"):
        f = piv.correlate(blank, blank, window=32, step=16)
    assert np.all(f.flags == FLAG_INVALID)
    assert np.all(np.isnan(f.u)) and np.all(np.isnan(f.v))
    # partly blank: the blank windows are not reported as valid
    a, b = make_pair((96, 96), uniform(1.0, 0.0), seed=1)
    a[:, :40] = value
    b[:, :40] = value
    with pytest.warns(RuntimeWarning, match="blank"):
        g = piv.correlate(a, b, window=32, step=16)
    assert np.all(g.flags[:, 0] != FLAG_VALID)
    assert np.all(g.flags[:, -1] == FLAG_VALID)


def test_multipass_with_blank_images_does_not_crash():
    blank = np.zeros((128, 128))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        f = piv.correlate(blank, blank, window=(64, 32), step=(32, 16))
    assert np.all(f.flags == FLAG_INVALID)


# ------------------------------------------------------------------------------------------
# physical units
# ------------------------------------------------------------------------------------------


def _rotation_px(omega_img):
    """Image-frame field of a rotation about (50, 50); omega_img > 0: clockwise on screen."""
    x, y = np.meshgrid(np.arange(10.0, 91.0, 10.0), np.arange(10.0, 91.0, 10.0))
    u = -omega_img * (y - 50)
    v = omega_img * (x - 50)
    stderr = np.stack([np.full(x.shape, 0.01), np.full(x.shape, 0.02)])
    return piv.VectorField(x=x, y=y, u=u, v=v, stderr=stderr, unit="px")


@pytest.mark.parametrize("view, sense", [("below", +1), ("above", -1)])
def test_to_physical_solid_body_rotation(view, sense):
    # in the image (y down) u = -w (y - yc), v = w (x - xc) with w > 0 turns clockwise on screen
    pixel_size, dt = 0.5e-6, 0.02
    f = _rotation_px(0.01)
    p = piv.to_physical(f, pixel_size=pixel_size, dt=dt, view=view, origin=(50, 50))
    assert p.unit == "m"
    # physical angular velocity about +z: Omega = (d uY/dX - d uX/dY) / 2
    duy_dx = np.gradient(p.v, p.x[0], axis=1)
    dux_dy = np.gradient(p.u, p.y[:, 0], axis=0)
    omega = np.median(duy_dx - dux_dy) / 2
    # clockwise on screen seen from below is counter-clockwise from +z (positive); from above
    # the image is not mirrored, so clockwise on screen is clockwise from +z (negative)
    np.testing.assert_allclose(omega, sense * 0.01 / dt, rtol=1e-9)
    # solid body: u = Omega x r in the physical frame
    np.testing.assert_allclose(p.u, -omega * p.y, atol=1e-18)
    np.testing.assert_allclose(p.v, omega * p.x, atol=1e-18)
    np.testing.assert_allclose(p.x[0, 0], -40 * pixel_size)
    np.testing.assert_allclose(p.y[0, 0], -sense * 40 * pixel_size)
    np.testing.assert_allclose(p.stderr[1], 0.02 * pixel_size / dt)
    back = piv.to_pixels(p, pixel_size=pixel_size, dt=dt, view=view, origin=(50, 50))
    for name in ("x", "y", "u", "v", "stderr"):
        np.testing.assert_allclose(getattr(back, name), getattr(f, name), atol=1e-12)
    assert back.unit == "px"


def test_physical_rejects_unit_mismatch_and_bad_arguments():
    f = _rotation_px(0.01)
    p = piv.to_physical(f, 1e-6, 0.01)
    with pytest.raises(ValueError, match="unit='px'"):
        piv.to_physical(p, 1e-6, 0.01)
    with pytest.raises(ValueError, match="unit='m'"):
        piv.to_pixels(f, 1e-6, 0.01)
    with pytest.raises(ValueError, match="view"):
        piv.to_physical(f, 1e-6, 0.01, view="side")
    with pytest.raises(ValueError, match="pixel_size"):
        piv.to_physical(f, -1.0, 0.01)
    with pytest.raises(ValueError, match="dt"):
        piv.to_physical(f, 1e-6, 0.0)


# ------------------------------------------------------------------------------------------
# OpenPIV on its bundled real images
# ------------------------------------------------------------------------------------------


def test_matches_openpiv_on_real_images():
    openpiv = pytest.importorskip("openpiv")
    from openpiv import pyprocess

    folder = os.path.join(os.path.dirname(openpiv.__file__), "data", "test1")
    a, b = piv.read_images([os.path.join(folder, "exp1_001_a.bmp"),
                            os.path.join(folder, "exp1_001_b.bmp")])
    window, step = 32, 16
    # OpenPIV lays its windows from pixel (0, 0); ours are centred on the image. Crop so that no
    # pixel is left over and both grids coincide: window (i, j) covers the same pixels.
    h = (a.shape[0] - window) // step * step + window
    w = (a.shape[1] - window) // step * step + window
    a, b = a[:h, :w], b[:h, :w]
    ours = piv.correlate(a, b, window=window, step=step, validate=False)
    u, v, s2n = pyprocess.extended_search_area_piv(
        a, b, window_size=window, overlap=window - step, search_area_size=window,
        correlation_method="circular", subpixel_method="gaussian", sig2noise_method="peak2peak",
        normalized_correlation=True)
    x_op, y_op = pyprocess.get_coordinates(a.shape, window, window - step)
    # OpenPIV measures from the pixel corner (centre of window 0 at w/2), we from pixel centres
    np.testing.assert_allclose(ours.x, x_op - 0.5)
    np.testing.assert_allclose(ours.y, y_op - 0.5)
    # pyprocess returns the image convention (v > 0 down, like ours) before transform_coordinates
    ok = np.isfinite(u) & np.isfinite(v) & np.isfinite(ours.u) & (s2n > 1.2)
    ok[0], ok[-1], ok[:, 0], ok[:, -1] = False, False, False, False
    assert ok.sum() > 0.7 * ok[1:-1, 1:-1].size
    rms = np.sqrt(np.mean((ours.u - u)[ok] ** 2 + (ours.v - v)[ok] ** 2))
    assert rms < 0.1, rms
    assert np.median(np.abs(v[ok])) > 0.5  # a real, non-trivial flow was compared
