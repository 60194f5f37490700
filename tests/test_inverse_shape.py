"""The measured filament shape as data in the joint fit (issue 15, item 3).

One condition (filament 0, 3.44 mT, 3 Hz, h = 11.6 um), n_segments = 16, an 11 x 11 averaged field
over +-0.75 L with independent noise of FLOW_NOISE of the largest speed per vector, and the
co-rotating centre line at N_POINTS equal arc fractions with isotropic noise SHAPE_SE per
coordinate; free: the default set (h, A, M, angle and centre offsets). Every fit of the module
runs one compiled program: the "flow only" fits give the same points a standard error of 1 km
(information 1e-20 of the real one) instead of a program without shape rows.

The predicted effect of the shape is computed without the fit's code: central differences of
the forward model (jaxfil.velocity_field for the flow; the steady state's nodes, interpolated at
the points' arc fractions and projected on the line's normal, for the shape).
"""

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from _held_residuals import fit_and_held_residuals

import inverse
import jaxfil
import piv
from inverse._shape_data import shape_distances

L, RADIUS, A_TRUE, M_TRUE, ETA = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, 1e-3
FIELD, FREQUENCY, HEIGHT = 3.44e-3, 3.0, 11.6e-6
N_SEG, N_POINTS = 16, 21
FLOW_NOISE, SHAPE_SE, NO_INFORMATION = 0.001, 15e-9, 1e3
FIL = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
START = jaxfil.Filament(L, RADIUS, 2.4e-21, 3.6e-8, n_segments=N_SEG)  # 10 % off the truth
XS = np.linspace(-0.75 * L, 0.75 * L, 11)
GX, GY = np.meshgrid(XS, XS)
FRACTIONS = np.linspace(0.0, 1.0, N_POINTS)
SEEDS = (0, 1, 2)


def _model(p):
    """Forward model at ``p = (h, A, M, angle, cx, cy)``: the (u, v) (121, 2) at the grid and
    the centre line (N + 1, 2) in the data frame (turned by angle, shifted by (cx, cy))."""
    h, a_mod, m_mag, angle, cx, cy = p
    state = jaxfil.steady_state(jaxfil.Filament(L, RADIUS, a_mod, m_mag, n_segments=N_SEG),
                                FIELD, FREQUENCY, h, ETA)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    q = (np.column_stack([GX.ravel(), GY.ravel()]) - [cx, cy]) @ rot  # R(-angle) (x - c)
    pts = np.column_stack([q, np.full(len(q), h)])
    u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    return u @ rot.T, np.asarray(state.nodes)[:, :2] @ rot.T + [cx, cy]


def _at_fractions(line, fractions):
    """Points of a polyline at fractions of its arc length, and the unit normals there."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    u = fractions * s[-1]
    pts = np.column_stack([np.interp(u, s, line[:, 0]), np.interp(u, s, line[:, 1])])
    k = np.clip(np.searchsorted(s, u, side="right") - 1, 0, len(line) - 2)
    t = (line[k + 1] - line[k]) / np.hypot(*(line[k + 1] - line[k]).T)[:, None]
    return pts, np.column_stack([-t[:, 1], t[:, 0]])


TRUTH = np.array([HEIGHT, A_TRUE, M_TRUE, 0.0, 0.0, 0.0])


@functools.cache
def _truth():
    u, line = _model(TRUTH)
    return u.reshape(GX.shape + (2,)), _at_fractions(line, FRACTIONS)[0]


def _data(seed):
    """(averaged field, shape points (M, 2)) with independent noise."""
    u, points = _truth()
    sd = FLOW_NOISE * np.abs(u).max()
    rng = np.random.default_rng(seed)
    noisy = u + sd * rng.normal(size=u.shape)
    avg = piv.VectorField(x=GX, y=GY, u=noisy[..., 0], v=noisy[..., 1],
                          stderr=np.full((2,) + GX.shape, sd), unit="m")
    return avg, points + SHAPE_SE * rng.normal(size=points.shape)


def _fit(avg, points, shape_se=SHAPE_SE, **kw):
    kw = {"absolute_sigma": True, "undetermined": "report", **kw}
    return inverse.fit([avg], START, FIELD, [FREQUENCY], ETA,
                       initial={"height": [1.1 * HEIGHT]},
                       shapes=[(points, np.full(N_POINTS, shape_se))], **kw)


@pytest.fixture(scope="module")
def fits():
    """Per seed: (fit with the shape, fit with the flow only)."""
    out = {}
    for seed in SEEDS:
        avg, points = _data(seed)
        out[seed] = _fit(avg, points), _fit(avg, points, NO_INFORMATION)
    return out


@functools.cache
def _predicted_se():
    """Predicted SE(A) from the flow alone and from flow and shape, at the truth, by central
    differences of the forward model (absolute standard errors)."""
    u, _ = _truth()
    sd = FLOW_NOISE * np.abs(u).max()
    _, line = _model(TRUTH)
    _, normals = _at_fractions(line, FRACTIONS)
    steps = np.array([1e-4 * HEIGHT, 1e-4 * A_TRUE, 1e-4 * M_TRUE, 1e-5, 1e-9, 1e-9])
    j_flow, j_shape = [], []
    for k, step in enumerate(steps):
        plus, minus = (_model(TRUTH + sign * step * np.eye(6)[k]) for sign in (1.0, -1.0))
        j_flow.append((plus[0] - minus[0]).ravel() / (2 * step * sd))
        moved = _at_fractions(plus[1], FRACTIONS)[0] - _at_fractions(minus[1], FRACTIONS)[0]
        # the distance changes by the normal component of the line's displacement
        j_shape.append(np.sum(moved * normals, axis=1) / (2 * step * SHAPE_SE))
    j_flow, j_shape = np.array(j_flow).T, np.array(j_shape).T
    info_flow = j_flow.T @ j_flow
    se_flow = np.sqrt(np.linalg.inv(info_flow)[1, 1])
    se_both = np.sqrt(np.linalg.inv(info_flow + j_shape.T @ j_shape)[1, 1])
    return se_flow, se_both


def _rel_se(res):
    return res.stderr["bending_modulus"] / res.params["bending_modulus"]


def test_shape_reduces_se_of_A_as_the_fisher_information_predicts(fits):
    se_flow, se_both = _predicted_se()
    predicted = se_flow / se_both
    measured = [_rel_se(flow) / _rel_se(both) for both, flow in fits.values()]
    print(f"\npredicted SE(A)/A: flow {se_flow / A_TRUE:.3f}, with shape {se_both / A_TRUE:.3f} "
          f"(factor {predicted:.2f}); measured factors {np.round(measured, 2)}, SE(A)/A with "
          f"shape {[round(_rel_se(b), 3) for b, _ in fits.values()]}")
    assert predicted > 1.5  # the shape matters here
    assert np.mean(measured) == pytest.approx(predicted, rel=0.25)
    for both, flow in fits.values():
        assert both.converged and flow.converged, (both.message, flow.message)
        assert _rel_se(both) == pytest.approx(se_both / A_TRUE, rel=0.25)
        assert "shape data: 1 centre line(s), 21 points" in both.message


def _z_scores(res):
    truth = {"height": HEIGHT, "bending_modulus": A_TRUE, "magnetization": M_TRUE}
    # in the log (the fit's coordinate), where the estimate is close to Gaussian
    return {n: float((np.log(np.ravel(res.params[n])[0]) - np.log(t))
                     / (np.ravel(res.stderr[n])[0] / np.ravel(res.params[n])[0]))
            for n, t in truth.items()}


def test_fit_with_shape_is_unbiased_over_seeds(fits):
    z = {n: np.array([_z_scores(both)[n] for both, _ in fits.values()])
         for n in ("height", "bending_modulus", "magnetization")}
    print(f"\nz over seeds {SEEDS}: {({n: np.round(v, 2) for n, v in z.items()})}")
    for name, values in z.items():
        assert np.all(np.abs(values) < 3.0), (name, values)
        assert abs(values.mean()) < 3.0 / np.sqrt(len(values)), (name, values)
    chi2 = [both.context["shape"]["chi2"] for both, _ in fits.values()]
    # N_POINTS distances, a few parameters fitted partly from them: chi2 ~ 21 - (a few)
    assert all(5 < c < 45 for c in chi2), chi2


@pytest.mark.slow
def test_fit_with_shape_is_calibrated_over_many_seeds():
    z = {n: [] for n in ("height", "bending_modulus", "magnetization")}
    for seed in range(100, 124):
        res = _fit(*_data(seed))
        assert res.converged, res.message
        for n, v in _z_scores(res).items():
            z[n].append(v)
    for name, values in z.items():
        values = np.asarray(values)
        print(f"\n{name}: z mean {values.mean():+.3f}, sd {values.std(ddof=1):.3f} over "
              f"{len(values)} seeds")
        assert abs(values.mean()) < 3.0 / np.sqrt(len(values))
        assert 0.7 < values.std(ddof=1) < 1.4


def test_jacobian_and_gradient_with_shape_equal_finite_differences():
    avg, points = _data(7)
    prep = inverse.prepare([avg], START, FIELD, [FREQUENCY], ETA,
                           initial={"height": [1.1 * HEIGHT]},
                           shapes=[(points, np.full(N_POINTS, SHAPE_SE))])
    best, residuals_at = fit_and_held_residuals(prep)  # every component held: residuals at theta

    theta_hat = np.asarray(best.theta)
    step = 1e-5
    fd = np.stack([(residuals_at(theta_hat + step * e, prep.problem)
                    - residuals_at(theta_hat - step * e, prep.problem)) / (2 * step)
                   for e in np.eye(theta_hat.size)], axis=1)
    jac = np.asarray(best.jacobian)
    n_flow = prep.problem.mask.size
    rows = slice(n_flow + 1, n_flow + 1 + N_POINTS)  # after the flow rows and the lag row
    rel = np.linalg.norm(jac - fd, axis=0) / np.linalg.norm(fd, axis=0)
    rel_shape = np.linalg.norm(jac[rows] - fd[rows], axis=0) / np.linalg.norm(fd[rows], axis=0)
    print(f"\nJacobian vs central differences, relative error per column {rel}; shape rows "
          f"{rel_shape}")
    assert np.all(rel < 1e-6) and np.all(rel_shape < 1e-6)
    assert np.all(np.linalg.norm(fd[rows], axis=0) > 0)  # every parameter moves the line
    # The gradient of the loss 0.5 |r|^2 at the same point for other flow data: the flow rows'
    # Jacobian does not depend on the data values, the shape rows' (same points) is the same.
    other = _data(8)[0]
    values = np.column_stack([np.ravel(other.u), np.ravel(other.v)])[None]
    problem_q = eqx.tree_at(lambda p: p.values, prep.problem, jnp.asarray(values))
    r_q = residuals_at(theta_hat, problem_q)
    assert np.abs(r_q[rows]).max() > 0.1  # the shape rows contribute
    grad = jac.T @ r_q
    loss = lambda t: 0.5 * np.sum(residuals_at(t, problem_q) ** 2)  # noqa: E731
    fd_grad = np.array([(loss(theta_hat + step * e) - loss(theta_hat - step * e)) / (2 * step)
                        for e in np.eye(theta_hat.size)])
    rel_g = np.abs(grad - fd_grad) / np.abs(fd_grad)
    print(f"gradient {grad}, relative error vs central differences {rel_g}")
    assert np.all(rel_g < 1e-6)


def _frames(seed, n_frames=8):
    """(average, per-frame stack): frames of model + independent noise."""
    u, _ = _truth()
    sd = FLOW_NOISE * np.abs(u).max() * np.sqrt(n_frames)
    noisy = u[None] + sd * np.random.default_rng(seed).normal(size=(n_frames,) + u.shape)
    stack = (n_frames,) + GX.shape
    frames = piv.VectorField(x=np.broadcast_to(GX, stack), y=np.broadcast_to(GY, stack),
                             u=noisy[..., 0], v=noisy[..., 1], count=np.ones(stack, dtype=int),
                             unit="m")
    se = np.full((2,) + GX.shape, sd / np.sqrt(n_frames))
    avg = piv.VectorField(x=GX, y=GY, u=noisy[..., 0].mean(0), v=noisy[..., 1].mean(0),
                          stderr=se, count=np.full(GX.shape, n_frames), unit="m")
    return avg, frames


def test_frames_covariance_adds_the_shape_information():
    avg, frames = _frames(11)
    _, points = _data(11)
    both = _fit(avg, points, frames=[frames])
    flow = _fit(avg, points, NO_INFORMATION, frames=[frames])
    assert both.covariance_method == "frames" and both.converged, both.message
    # independent frame noise: the frames' SE agrees with the independent one, with and without
    # the shape rows (which enter both as independent measurements)
    for res in (both, flow):
        se_ind = res.frame_correlation["stderr_independent"][res.names.index("bending_modulus")]
        assert res.stderr["bending_modulus"] == pytest.approx(se_ind, rel=0.3)
    se_flow, se_both = _predicted_se()
    factor = flow.stderr["bending_modulus"] / both.stderr["bending_modulus"]
    print(f"\nframes covariance: SE(A) reduced by {factor:.2f} by the shape (predicted "
          f"{se_flow / se_both:.2f})")
    assert factor == pytest.approx(se_flow / se_both, rel=0.35)


def test_shape_rows_are_not_flow_data():
    # default covariance (scaled by the flow's residual variance): the shape rows (and a
    # prior's) count in neither n_data nor the residual variance; held fits
    # (undetermined="hold", here forced by a tiny threshold) profile A with the shape rows in
    # the objective
    avg, points = _data(3)
    res = _fit(avg, points, absolute_sigma=False, undetermined="hold",
               identifiability_threshold=0.05, priors={"magnetization": (M_TRUE, 0.5)})
    n_flow = 2 * GX.size
    assert res.n_data == n_flow
    r_flow = np.concatenate([np.ravel(m.u / m.stderr[0]) for m in res.residuals]
                            + [np.ravel(m.v / m.stderr[1]) for m in res.residuals])
    dof = n_flow - len(res.names)
    assert res.residual_variance == pytest.approx(np.sum(r_flow**2) / dof, rel=1e-9)
    shape = res.context["shape"]
    assert shape["n_points"].tolist() == [N_POINTS]
    assert np.all(np.abs(shape["distance"]) < 6 * SHAPE_SE)
    assert "bending_modulus" in res.profile_ci, res.message
    lo, hi = res.profile_ci["bending_modulus"]
    print(f"\nheld A: profile interval {lo}, {hi}; {res.message}")
    assert lo is not None and hi is not None and lo < A_TRUE < hi


def test_bad_shapes_are_refused():
    avg, points = _data(0)
    kw = dict(initial={"height": [HEIGHT]})
    prepare = lambda shapes: inverse.prepare([avg], START, FIELD, [FREQUENCY], ETA,  # noqa: E731
                                             shapes=shapes, **kw)
    se = np.full(N_POINTS, SHAPE_SE)
    with pytest.raises(ValueError, match="shapes has 2 entries for 1"):
        prepare([(points, se), None])
    px = piv.CorotatingShape(points / 1e-6, se[:, None] * np.ones(2) / 1e-6, 72.0, 0.1, 6,
                             np.ones(6, bool), "px")
    with pytest.raises(ValueError, match=r"shapes\[0\] has unit 'px'.*metres"):
        prepare([px])
    with pytest.raises(ValueError, match=r"shapes\[0\].*not px"):
        prepare([(points / 1e-6, se)])
    nan_se = se.copy()
    nan_se[4] = np.nan
    with pytest.raises(ValueError, match=r"shapes\[0\]: stderr must be positive.*\[4\]"):
        prepare([(points, nan_se)])
    with pytest.raises(ValueError, match=r"shapes\[0\]: stderr must have shape \(21,\)"):
        prepare([(points, se[:-1])])
    with pytest.raises(ValueError, match=r"shapes\[0\]: points must have shape"):
        prepare([(points[:, 0], se)])
    with pytest.raises(ValueError, match=r"shapes\[0\] must be a piv.CorotatingShape"):
        prepare([points])
    ok = prepare([piv.CorotatingShape(points, se[:, None] * np.ones(2), L, 0.0, 6,
                                      np.ones(6, bool), "m")])
    assert np.asarray(ok.problem.shape_mask).sum() == N_POINTS


def test_signed_distance_to_a_polyline():
    # an L-shaped line: inside the segments the distance across, past the corner the distance
    # to the vertex, beyond the ends the distance to the extended end segments
    line = jnp.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    pts = jnp.array([[1.0, 0.5], [1.0, -0.5], [3.0, -1.0], [-5.0, 0.3], [2.5, 7.0], [1.5, 1.0]])
    d, sigma_n = shape_distances(pts, jnp.array([[1.0, 2.0]] * 6), line)
    expected = [0.5, -0.5, -np.sqrt(2.0), 0.3, -0.5, 0.5]
    np.testing.assert_allclose(np.asarray(d), expected, atol=1e-12)
    np.testing.assert_allclose(np.asarray(sigma_n), [2.0, 2.0, 2.0, 2.0, 1.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("frequency,view", [(1.0, "above"), (-1.0, "below")])
def test_image_pipeline_shape_is_the_models(frequency, view):
    # the co-rotating centre line measured from rendered images (piv) lies on the model's centre
    # line of the same sense of rotation, not on the mirrored one of the other sense
    fil = jaxfil.Filament(60e-6, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
    lines = {s: np.asarray(jaxfil.steady_state(fil, FIELD, 2.0 * s, 10e-6, ETA).nodes)[:, :2]
             for s in (1.0, -1.0)}
    seq = piv.rotating_sequence(lambda q: np.zeros_like(q), lines[np.sign(frequency)],
                                frequency, 7.5, 4, shape=(96, 96), density=0.0,
                                initial_angle=10.0, view=view, noise=0.02, seed=1)
    res = piv.rotation_angles(seq.frames[:, 0], full_output=True)
    _, centres = piv.rotation_centre(seq.frames[:, 0], res.angles)
    shape = piv.corotating_shape(res.centrelines, res.angles, centres, out_unit="m",
                                 pixel_size=1e-6, view=view)
    rms = {}
    for s, line in lines.items():
        d, _ = shape_distances(jnp.asarray(shape.points), jnp.asarray(shape.stderr),
                               jnp.asarray(line))
        rms[s] = float(np.sqrt(np.mean(np.asarray(d) ** 2)))
    right, wrong = rms[np.sign(frequency)], rms[-np.sign(frequency)]
    print(f"\nf {frequency:+g} Hz, view {view}: rms distance to the model {1e6 * right:.3f} um, "
          f"to the other sense's {1e6 * wrong:.3f} um")
    assert right < 0.3e-6  # 0.3 px
    assert wrong > 5 * right


def test_average_file_shape_reaches_the_fit_command(tmp_path):
    # the average stage's shape group is read back as a CorotatingShape in metres (what
    # `jaxfil fit` passes to the joint fit unless --no-shape)
    from jaxfil.app._average import write_average
    from jaxfil.app._fit import read_shape
    from jaxfil.app.cli import build_parser

    avg = piv.VectorField(x=GX, y=GY, u=np.zeros(GX.shape), v=np.zeros(GX.shape),
                          stderr=np.ones((2,) + GX.shape), count=np.ones(GX.shape), unit="m")
    points = np.column_stack([np.linspace(-L / 2, L / 2, 5), np.zeros(5)])
    shape = piv.CorotatingShape(points, np.full((5, 2), 1e-7), L, 1e-7, 6, np.ones(6, bool), "m")
    with_shape, without = tmp_path / "average_3Hz.h5", tmp_path / "average_1Hz.h5"
    write_average(with_shape, {"average": avg, "average_px": avg, "shape": shape}, {})
    write_average(without, {"average": avg, "average_px": avg}, {})
    back = read_shape(with_shape)
    assert back.unit == "m" and back.count == 6
    np.testing.assert_allclose(back.points, points)
    np.testing.assert_allclose(back.stderr, shape.stderr)
    assert read_shape(without) is None
    parser = build_parser()
    assert parser.parse_args(["fit", str(with_shape), "--no-shape"]).no_shape
    assert not parser.parse_args(["fit", str(with_shape)]).no_shape


CONDITIONS = [(3.44e-3, 3.0, 11.6e-6), (1e-3, 1.0, 8e-6)]


def _condition_data(field, frequency, height, seed, n_points):
    """(averaged field, (shape points, stderr)) of filament 0 at one condition."""
    state = jaxfil.steady_state(FIL, field, frequency, height, ETA)
    pts = np.column_stack([GX.ravel(), GY.ravel(), np.full(GX.size, height)])
    u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    sd = FLOW_NOISE * np.abs(u).max()
    rng = np.random.default_rng(seed)
    u = (u + sd * rng.normal(size=u.shape)).reshape(GX.shape + (2,))
    avg = piv.VectorField(x=GX, y=GY, u=u[..., 0], v=u[..., 1],
                          stderr=np.full((2,) + GX.shape, sd), unit="m")
    line = _at_fractions(np.asarray(state.nodes)[:, :2], np.linspace(0, 1, n_points))[0]
    return avg, (line + SHAPE_SE * rng.normal(size=line.shape), np.full(n_points, SHAPE_SE))


@pytest.mark.slow
def test_conditions_batch_and_loop_with_shapes():
    # two experiments of two conditions (3.44 mT 3 Hz, 1 mT 1 Hz), shapes of 21 points and none,
    # and of 15 and 21 points (padded); A per filament (share=), M shared: fit_batch and the
    # Python loop over fields (vectorize=False) give what fit gives
    layouts = ((21, 0), (15, 21))
    exps, shapes = [], []
    for i, counts in enumerate(layouts):
        data = [_condition_data(*c, seed=40 + 2 * i + j, n_points=max(n, 2))
                for j, (c, n) in enumerate(zip(CONDITIONS, counts))]
        exps.append([d[0] for d in data])
        shapes.append([d[1] if n else None for d, n in zip(data, counts)])
    kw = dict(frequencies=[c[1] for c in CONDITIONS], viscosity=ETA,
              initial={"height": [1.1 * c[2] for c in CONDITIONS]}, share=("magnetization",))
    field = [c[0] for c in CONDITIONS]
    singles = [inverse.fit(e, START, field=field, shapes=s, undetermined="report", **kw)
               for e, s in zip(exps, shapes)]
    batch = inverse.fit_batch(exps, START, field=[field] * 2, shapes=shapes, **kw)
    loop = inverse.fit(exps[1], START, field=field, shapes=shapes[1], undetermined="report",
                       vectorize=False, **kw)
    for name in ("height", "bending_modulus", "magnetization"):
        for i, res in enumerate(singles):
            assert res.converged, res.message
            np.testing.assert_allclose(batch.params(name)[i], res.params[name], rtol=1e-6)
            np.testing.assert_allclose(batch.stderr(name)[i], res.stderr[name], rtol=1e-4)
        np.testing.assert_allclose(loop.params[name], singles[1].params[name], rtol=1e-6)
    assert singles[0].context["shape"]["n_points"].tolist() == [21, 0]
    assert singles[1].context["shape"]["n_points"].tolist() == [15, 21]
    for res in singles:
        z = (np.log(res.params["bending_modulus"]) - np.log(A_TRUE)) / (
            res.stderr["bending_modulus"] / res.params["bending_modulus"])
        print(f"\nA (one per filament) z {z}; {res.message}")
        assert np.all(np.abs(z) < 3)
