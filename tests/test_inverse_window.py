"""The PIV-window observation model of inverse.fit and inverse.fit_height.

Synthetic data are made by averaging the true model over the window by brute force (a fine
midpoint grid, evaluated here with jaxfil.velocity_field / jaxfil.rod_velocity directly, not with
the library's Gauss-Legendre rule). The windowed model fits them without bias, the point model
with bias; the rule converges under refinement; its derivatives match central differences.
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
from inverse._window import effective_window
from jaxfil import app

L, RADIUS = 72.4e-6, 2.13e-6
A_TRUE, M_TRUE, FIELD, ETA = 2.7e-21, 3.3e-8, 3.44e-3, 1e-3
FREQ, H_TRUE = 1.0, 2.95e-6  # the demo's 1 Hz case: the flow varies on the scale h << window
N_SEG = 16
WINDOW, DISK = 15.6e-6, 5.85e-6  # the demo's 24 px window and 9 px disk at 0.65 um/px
# Nodes at least 1.5 windows from the filament (the demo leaves the nearer ones out).
XS = np.linspace(-1.05 * L, 1.05 * L, 8)
GX, GY = np.meshgrid(XS, XS)
FAR = (np.abs(GY) > 1.5 * WINDOW) | (np.abs(GX) > L / 2 + 1.5 * WINDOW)
FIL = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)


def _state(height=H_TRUE):
    return jaxfil.steady_state(FIL, FIELD, FREQ, height, ETA)


def _flow(state, xy, z):
    # jaxfil.velocity_field in fixed-size chunks: one compilation for every number of points.
    return app.flow(state, np.column_stack([xy, np.full(len(xy), z)]), ETA)[:, :2]


def _midpoint_average(fn, xy, side, disk=0.0, n=8, n_disk=(3, 6)):
    """Mean of fn over the square of ``side`` centred on each point (n x n midpoint rule),
    convolved with a uniform disk of radius ``disk`` (polar midpoint rule), by plain numpy."""
    t = (np.arange(n) + 0.5) / n - 0.5
    sq = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2) * side
    if disk > 0:
        nr, nt = n_disk
        rho = np.sqrt((np.arange(nr) + 0.5) / nr) * disk  # equal-area rings
        phi = 2 * np.pi * (np.arange(nt) + 0.5) / nt
        dk = np.stack([np.outer(rho, np.cos(phi)).ravel(), np.outer(rho, np.sin(phi)).ravel()], 1)
        sq = (sq[:, None, :] + dk[None]).reshape(-1, 2)
    vals = fn((xy[:, None, :] + sq[None]).reshape(-1, 2))
    return vals.reshape(len(xy), len(sq), -1).mean(axis=1)


def _brute_force_average(fn, xy, side, n=8):
    """The window mean by Richardson extrapolation of the n and 2n midpoint rules (error
    O(n^-4)): an independent reference for the Gauss-Legendre rule."""
    return (4 * _midpoint_average(fn, xy, side, n=2 * n) - _midpoint_average(fn, xy, side, n=n)) / 3


_CACHE = {}
_model_fields = eqx.filter_jit(fitmod.model_fields)


def _true_fields():
    """Point values and brute-force window (x disk) averages of the true flow at the nodes."""
    if not _CACHE:
        st = _state()
        xy = np.column_stack([GX[FAR], GY[FAR]])
        fn = lambda q: _flow(st, q, H_TRUE)  # noqa: E731
        _CACHE["point"] = fn(xy)
        _CACHE["window"] = _brute_force_average(fn, xy, WINDOW)
        _CACHE["window_disk"] = _midpoint_average(fn, xy, WINDOW, DISK)
    return _CACHE


def _as_field(uv, sigma):
    u = np.full(GX.shape, np.nan)
    v = np.full(GX.shape, np.nan)
    u[FAR], v[FAR] = uv[:, 0], uv[:, 1]
    return piv.VectorField(x=GX, y=GY, u=u, v=v, stderr=np.full((2,) + GX.shape, sigma),
                           unit="m")


def _model(field, **window):
    """The fit's model at the truth on the field's nodes (what the fit compares with data)."""
    prep = inverse.prepare([field], FIL, FIELD, [FREQ], ETA, free=("height",),
                           initial={"height": H_TRUE}, **window)
    values = prep.problem.transform.to_value(fitmod.full_theta(prep.theta0, prep.problem,
                                                               prep.model))
    u, ok = _model_fields(values, prep.problem, prep.model)
    assert bool(ok[0])
    return np.asarray(u[0])[FAR.ravel()]


def test_window_rule_converges_to_the_brute_force_average():
    true = _true_fields()
    field = _as_field(true["point"], 1.0)
    scale = np.abs(true["window"]).max()
    point_err = np.abs(_model(field) - true["window"]).max() / scale
    errs = [np.abs(_model(field, window=WINDOW, window_order=n) - true["window"]).max() / scale
            for n in (2, 3)]
    print("\nwindow: point model error", point_err, "Gauss-Legendre 2, 3:", errs)
    assert point_err > 0.03  # the window matters here (the data are 1.5 windows off)
    # Refinement: point (order 1) -> 2 -> 3 nodes per side, each an order of magnitude closer
    # to the reference (measured 6e-2, 4e-3, 2e-5).
    assert errs[0] < 0.1 * point_err and errs[1] < 0.05 * errs[0] and errs[1] < 1e-4
    # The co-rotating averaging disk: one square of the second-moment-matched side.
    ref = true["window_disk"]
    err_disk = np.abs(_model(field, window=WINDOW, averaging_radius=DISK, window_order=3)
                      - ref).max() / scale
    err_window_only = np.abs(_model(field, window=WINDOW, window_order=3) - ref).max() / scale
    print("window x disk: effective square", err_disk, "window alone", err_window_only)
    assert err_disk < 0.25 * err_window_only
    assert effective_window(WINDOW, DISK) == pytest.approx(np.sqrt(WINDOW**2 + 3 * DISK**2))


def _fit_height_only(field, **window):
    start = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
    return inverse.fit([field], start, FIELD, [FREQ], ETA, free=("height", "magnetization"),
                       initial={"height": 1.2 * H_TRUE, "magnetization": 0.9 * M_TRUE},
                       absolute_sigma=True, **window)


def test_window_averaged_data_fitted_without_bias_by_the_windowed_model():
    true = _true_fields()
    sigma = 0.01 * np.abs(true["window"]).max()
    noisy = true["window"] + np.random.default_rng(3).normal(0, sigma, true["window"].shape)
    field = _as_field(noisy, sigma)
    win = _fit_height_only(field, window=WINDOW, window_order=3)
    # The point model as a window of side 0 (every node at the centre): the same compiled fit.
    pt = _fit_height_only(field, window=0.0, window_order=3)
    print("\n" + str(win.table) + "\n" + str(pt.table))
    assert win.converged and pt.converged
    z_win = [(win.params["height"][0] - H_TRUE) / win.stderr["height"][0],
             (win.params["magnetization"] - M_TRUE) / win.stderr["magnetization"]]
    z_pt = (pt.params["height"][0] - H_TRUE) / pt.stderr["height"][0]
    print("z windowed (h, M):", z_win, " z point (h):", z_pt)
    assert np.all(np.abs(z_win) < 2.5)
    assert z_pt > 4  # the point model puts the filament higher to make up for the window
    assert win.chi2 < pt.chi2


# slow (~45 s, its own reverse-mode program of the windowed model): the windowed model is the
# point model at the window's nodes, averaged; the default suite checks that model's reverse-
# and forward-mode derivatives against central differences
# (test_inverse_fit::test_jacobian_and_gradient_match_central_differences) and fits through the
# windowed model (the tests above and below, and the demo's fit).
@pytest.mark.slow
def test_gradient_of_the_windowed_loss_matches_central_differences():
    true = _true_fields()
    field = _as_field(true["window"] * 1.02, 0.01 * np.abs(true["window"]).max())
    prep = inverse.prepare([field], FIL, FIELD, [FREQ], ETA,
                           free=("height", "bending_modulus", "magnetization"),
                           initial={"height": H_TRUE}, window=WINDOW, averaging_radius=DISK,
                           window_order=3)
    value_and_grad = jax.jit(jax.value_and_grad(
        lambda t: fitmod.joint_loss(t, prep.problem, prep.model)))
    theta = jnp.asarray([0.1, -0.2, 0.05])
    grad = np.asarray(value_and_grad(theta)[1])
    eps = 1e-5
    fd = np.array([(float(value_and_grad(theta.at[i].add(eps))[0])
                    - float(value_and_grad(theta.at[i].add(-eps))[0])) / (2 * eps)
                   for i in range(3)])
    print("\ngrad", grad, "fd", fd)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_height_fit_with_window():
    """fit_height on straight-rod data averaged over the window by brute force."""
    omega = 2 * np.pi * FREQ
    rod = jax.jit(jaxfil.rod_velocity)
    xs = np.array([-0.25, 0.25]) * L
    ys = np.linspace(-0.8 * L, 0.8 * L, 25)
    gx, gy = np.meshgrid(xs, ys)
    keep = np.abs(gy) > WINDOW  # off the rod (a PIV window on it is masked)
    xy = np.column_stack([gx[keep], gy[keep]])

    def fn(q):
        pts = np.column_stack([q, np.full(len(q), H_TRUE)])
        return np.asarray(rod(jnp.asarray(pts), H_TRUE, omega, RADIUS, L))[:, :2]

    vy = _brute_force_average(fn, xy, WINDOW)[:, 1]
    sigma = 0.01 * np.abs(vy).max()
    v = np.full(gx.shape, np.nan)
    v[keep] = vy + np.random.default_rng(5).normal(0, sigma, vy.shape)
    field = piv.VectorField(x=gx, y=gy, u=np.zeros_like(v), v=v,
                            stderr=np.full((2,) + gx.shape, sigma), unit="m")
    win = inverse.fit_height(field, L, RADIUS, omega, window=WINDOW, absolute_sigma=True)
    pt = inverse.fit_height(field, L, RADIUS, omega, window=0.0, absolute_sigma=True)
    z_win = (win.params["height"] - H_TRUE) / win.stderr["height"]
    z_pt = (pt.params["height"] - H_TRUE) / pt.stderr["height"]
    print(f"\nrod fit: windowed z = {z_win:+.2f}, point z = {z_pt:+.2f}")
    assert win.converged and abs(z_win) < 2.5
    assert abs(z_pt) > 4


def test_zero_window_is_the_point_model():
    field = _as_field(_true_fields()["point"], 1.0)
    np.testing.assert_allclose(_model(field, window=0.0, window_order=3), _model(field),
                               rtol=1e-12, atol=0)


def test_window_bad_input():
    field = _as_field(_true_fields()["point"], 1e-7)
    for kw, what in ((dict(window=-1e-6), "window"), (dict(window=np.nan), "window"),
                     (dict(averaging_radius=-1.0), "averaging_radius"),
                     (dict(window=1e-5, window_order=0), "window_order"),
                     (dict(window=[1e-5, 2e-5]), "one per field")):
        with pytest.raises(ValueError, match=what):
            inverse.fit([field], FIL, FIELD, [FREQ], ETA, free=("height",),
                        initial={"height": H_TRUE}, **kw)
    with pytest.raises(ValueError, match="window"):
        inverse.fit_height(field, L, RADIUS, 2 * np.pi, window=-1.0)
