"""Co-rotating averaging, line integrals and phase-locked ensemble correlation."""

import numpy as np
import pytest

import piv


def _lab_grid(step=4.0, n=33, c=(64.0, 64.0)):
    y, x = np.mgrid[0:n, 0:n].astype(float) * step
    return x, y


def _rot(a):
    t = np.deg2rad(a)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def test_uniform_flow_rotated_frame_by_frame():
    # co-rotating flow (0.7, -0.2) px/frame seen in frames at several angles and centres
    angles = np.array([0.0, 37.0, 95.0, 160.0])
    centres = np.array([[60.0, 66.0], [61.5, 65.0], [63.0, 64.2], [64.0, 63.0]])
    x, y = _lab_grid()
    fields = []
    for a in angles:
        u, v = _rot(a) @ np.array([0.7, -0.2])
        fields.append(piv.VectorField(x=x, y=y, u=np.full_like(x, u), v=np.full_like(x, v),
                                      unit="px"))
    avg = piv.corotating_average(fields, angles, centres, grid=8, radius=5, extent=40)
    assert avg.unit == "px" and avg.shape == (11, 11)
    np.testing.assert_allclose(avg.x[0], np.arange(-40, 41, 8))
    np.testing.assert_allclose(avg.u, 0.7, atol=1e-12)
    np.testing.assert_allclose(avg.v, -0.2, atol=1e-12)
    np.testing.assert_allclose(avg.stderr, 0.0, atol=1e-12)
    assert np.all(avg.count >= 4)  # about pi 5^2 / 4^2 ~ 5 vectors per frame, 4 frames
    assert np.all(avg.flags == piv.FLAG_VALID)


def test_solid_body_rotation_is_recovered():
    omega = 0.02  # rad/frame, image frame
    angles = np.linspace(0, 150, 6)
    centres = np.array([[64.0 + 0.3 * k, 64.0 - 0.2 * k] for k in range(6)])
    x, y = _lab_grid(step=2.0, n=65)
    fields = [piv.VectorField(x=x, y=y, u=-omega * (y - c[1]), v=omega * (x - c[0]), unit="px")
              for c in centres]
    avg = piv.corotating_average(fields, angles, centres, grid=8, radius=4, extent=40)
    np.testing.assert_allclose(avg.u, -omega * avg.y, atol=omega * 0.5)
    np.testing.assert_allclose(avg.v, omega * avg.x, atol=omega * 0.5)


def test_counts_and_stderr():
    x, y = _lab_grid(step=4.0, n=9)  # 0..32
    rng = np.random.default_rng(0)
    u = rng.normal(1.0, 0.1, x.shape)
    f = piv.VectorField(x=x, y=y, u=u, v=np.zeros_like(u), unit="px")
    one = piv.corotating_average([f], [0.0], [(16.0, 16.0)], grid=4, radius=1.0)
    np.testing.assert_array_equal(one.count, 1)
    assert np.all(np.isnan(one.stderr))  # n < 2
    np.testing.assert_allclose(one.u, u)  # the node sits on the vector
    five = piv.corotating_average([f], [0.0], [(16.0, 16.0)], grid=4, radius=4.01, extent=8)
    assert five.count[2, 2] == 5  # centre + 4 neighbours
    # the centre node: vectors at (16,16) and its 4 neighbours
    vals = np.array([u[4, 4], u[3, 4], u[5, 4], u[4, 3], u[4, 5]])
    assert five.u[2, 2] == pytest.approx(vals.mean())
    assert five.stderr[0, 2, 2] == pytest.approx(vals.std(ddof=1) / np.sqrt(5))
    assert five.stderr[1, 2, 2] == 0.0


def test_per_frame_stack_reproduces_the_average():
    # three frames at different angles, one with a NaN vector: each frame's node means and
    # counts add up to the pooled average, in px and after conversion to metres
    x, y = _lab_grid(step=4.0, n=17)
    rng = np.random.default_rng(1)
    fields = []
    for k in range(3):
        u, v = rng.normal(0.5, 0.2, x.shape), rng.normal(-0.1, 0.2, x.shape)
        if k == 1:
            u[3, 3] = np.nan
        fields.append(piv.VectorField(x=x, y=y, u=u, v=v, unit="px"))
    angles, centres = [0.0, 50.0, 130.0], [(32.0, 32.0), (31.0, 33.0), (32.5, 32.0)]
    plain = piv.corotating_average(fields, angles, centres, grid=6, radius=5, extent=24)
    avg, frames = piv.corotating_average(fields, angles, centres, grid=6, radius=5, extent=24,
                                         per_frame=True)
    np.testing.assert_array_equal(avg.u, plain.u)
    assert frames.u.shape == (3,) + avg.shape and frames.unit == "px"
    np.testing.assert_array_equal(frames.count.sum(axis=0), avg.count)
    c = frames.count
    pooled = np.nansum(c * np.nan_to_num(frames.u), axis=0) / avg.count
    np.testing.assert_allclose(pooled, avg.u, rtol=1e-12)
    assert np.all(np.isnan(frames.u[c == 0])) and np.all(frames.flags[c == 0] == piv.FLAG_MASKED)
    avg_m, frames_m = piv.corotating_average(fields, angles, centres, grid=6, radius=5,
                                             extent=24, per_frame=True, out_unit="m",
                                             pixel_size=1e-6, dt=0.01)
    assert frames_m.unit == "m"
    pooled_v = np.nansum(c * np.nan_to_num(frames_m.v), axis=0) / avg.count
    np.testing.assert_allclose(pooled_v, avg_m.v, rtol=1e-12)
    np.testing.assert_allclose(frames_m.y[0], avg_m.y)


def test_masked_and_nan_vectors_are_ignored():
    x, y = _lab_grid(step=4.0, n=9)
    u = np.ones_like(x)
    flags = np.zeros(x.shape, dtype=int)
    u[4, 4] = 100.0
    flags[4, 4] = piv.FLAG_MASKED  # garbage under a mask flag
    u[2, 2] = np.nan
    flags[3, 3] = piv.FLAG_REPLACED  # replaced vectors count
    f = piv.VectorField(x=x, y=y, u=u, v=np.zeros_like(u), flags=flags, unit="px")
    avg = piv.corotating_average([f], [0.0], [(16.0, 16.0)], grid=4, radius=1.0)
    assert avg.count[4, 4] == 0 and np.isnan(avg.u[4, 4])
    assert avg.flags[4, 4] == piv.FLAG_MASKED
    assert avg.count[2, 2] == 0 and avg.count[3, 3] == 1
    np.testing.assert_allclose(avg.u[avg.count > 0], 1.0)


def test_average_bad_inputs():
    x, y = _lab_grid(n=5)
    f = piv.VectorField(x=x, y=y, u=x * 0, v=x * 0, unit="px")
    with pytest.raises(ValueError, match="empty"):
        piv.corotating_average([], [], np.zeros((0, 2)))
    with pytest.raises(ValueError, match="angles must have shape"):
        piv.corotating_average([f, f], [0.0], [(0, 0), (0, 0)])
    with pytest.raises(ValueError, match="centres must have shape"):
        piv.corotating_average([f, f], [0.0, 1.0], [(0, 0)])
    with pytest.raises(ValueError, match="unit"):
        piv.corotating_average([f.replace(unit="m")], [0.0], [(0, 0)])
    nan = f.replace(u=np.full_like(x, np.nan))
    with pytest.raises(ValueError, match="no valid vectors"):
        piv.corotating_average([nan], [0.0], [(0, 0)])
    with pytest.raises(ValueError, match="finite"):
        piv.corotating_average([f], [np.nan], [(0, 0)])


# -------------------------------------------------------------------------- line integrals
def _centred_grid(step=2.0, half=60.0):
    y, x = np.mgrid[-half : half + step : step, -half : half + step : step]
    return x, y


def test_line_integrals_solid_body():
    omega = 0.01
    x, y = _centred_grid()
    f = piv.VectorField(x=x, y=y, u=-omega * y, v=omega * x, unit="px")
    radii = np.array([10.0, 25.0, 40.0])
    circ, flux = piv.line_integrals(f, radii)
    np.testing.assert_allclose(circ, 2 * np.pi * omega * radii**2, rtol=0.01)
    np.testing.assert_allclose(flux, 0.0, atol=1e-9 * circ.max())


def test_line_integrals_source():
    q = 3.0
    x, y = _centred_grid()
    r2 = x**2 + y**2
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = q / (2 * np.pi) * x / r2, q / (2 * np.pi) * y / r2
    f = piv.VectorField(x=x, y=y, u=u, v=v, unit="px")  # NaN at the origin: skipped
    circ, flux = piv.line_integrals(f, [15.0, 30.0, 45.0])
    np.testing.assert_allclose(flux, q, rtol=0.01)
    np.testing.assert_allclose(circ, 0.0, atol=1e-9)


def test_line_integral_handedness_in_metres():
    # positive circulation in px (from +x towards +y, clockwise as displayed) is counter-clockwise
    # seen from +z for the mirrored view from below, clockwise for the view from above
    omega = 0.01
    x, y = _centred_grid()
    f = piv.VectorField(x=x, y=y, u=-omega * y, v=omega * x, unit="px")
    c_px, _ = piv.line_integrals(f, [20.0])
    ps, dt = 1e-6, 1e-3
    for view, sign in (("below", 1.0), ("above", -1.0)):
        m = piv.to_physical(f, pixel_size=ps, dt=dt, view=view)
        c_m, _ = piv.line_integrals(m, [20.0 * ps])
        assert c_m[0] == pytest.approx(sign * c_px[0] * ps**2 / dt, rel=1e-9)


def test_line_integrals_bad_inputs():
    x, y = _centred_grid(half=10)
    f = piv.VectorField(x=x, y=y, u=x * 0, v=x * 0, unit="px")
    with pytest.raises(ValueError, match="radii"):
        piv.line_integrals(f, [])
    with pytest.raises(ValueError, match="radii"):
        piv.line_integrals(f, [-1.0])
    with pytest.raises(ValueError, match="VectorField"):
        piv.line_integrals(np.zeros((3, 3)), [1.0])
    circ, flux = piv.line_integrals(f, [50.0])  # off the field: NaN
    assert np.isnan(circ[0]) and np.isnan(flux[0])


# --------------------------------------------------------------- ensemble vs vector averaging
L_PX = 60.0
NODES = np.column_stack([np.linspace(-1, 1, 61) * L_PX / 2, np.zeros(61)]) * 1e-6


def _flow(q):
    # a swirl with an orientation-dependent strain, decaying away from the centre, ~3 px/frame
    r2 = (q[:, 0] ** 2 + q[:, 1] ** 2) / (45e-6) ** 2
    g = np.exp(-r2)
    om, st = 80.0, 30.0
    return np.column_stack([(-om * q[:, 1] + st * q[:, 0]) * g,
                            (om * q[:, 0] - st * q[:, 1]) * g, np.zeros(len(q))])


def test_ensemble_beats_vector_averaging():
    seq = piv.rotating_sequence(_flow, NODES, 1.0, 6.0, 18, shape=(160, 160), centre=(78.4, 81.2),
                                drift=(0.1, -0.05), density=0.003, noise=0.03, seed=7)
    window, step, grid, radius = 32, 16, 16, 12
    fields = []
    for a, b in seq.frames:
        mask = piv.filament_mask(a)
        fields.append(piv.correlate(a, b, window=window, step=step, mask=mask))
    vec = piv.corotating_average(fields, seq.angles, seq.centres, grid=grid, radius=radius,
                                 extent=48)
    ens = piv.ensemble_average(seq.frames, seq.angles, seq.centres, window, step, grid=grid,
                               radius=radius, extent=48)
    np.testing.assert_allclose(ens.x, vec.x)
    tu, tv = seq.corotating_displacement(vec.x, vec.y)
    # compare away from the filament (|y| > 12 px or |x| > L/2 + 12), where both have vectors
    away = (np.abs(vec.y) > 12) | (np.abs(vec.x) > L_PX / 2 + 12)
    ok = away & np.isfinite(vec.u) & np.isfinite(ens.u)
    assert ok.sum() >= 20

    def rms(f):
        return np.sqrt(np.mean((f.u[ok] - tu[ok]) ** 2 + (f.v[ok] - tv[ok]) ** 2))

    r_vec, r_ens = rms(vec), rms(ens)
    print(f"\nRMS error vs truth (px/frame): vector averaging {r_vec:.3f}, "
          f"ensemble {r_ens:.3f}, ratio ensemble/vector {r_ens / r_vec:.2f} "
          f"({ok.sum()} nodes, max |truth| {np.hypot(tu, tv)[ok].max():.2f})")
    assert r_ens < r_vec
    assert r_ens < 0.3


def test_ensemble_bad_inputs():
    with pytest.raises(ValueError, match="frame_pairs"):
        piv.ensemble_average(np.zeros((2, 32, 32)), [0, 0], [(0, 0), (0, 0)], 16, 8)
    with pytest.raises(ValueError, match="empty"):
        piv.ensemble_average(np.zeros((0, 2, 32, 32)), [], np.zeros((0, 2)), 16, 8)
    frames = np.random.default_rng(0).random((2, 2, 32, 32))
    with pytest.raises(ValueError, match="to match"):
        piv.ensemble_average(frames, [0.0], [(0, 0), (0, 0)], 16, 8)
