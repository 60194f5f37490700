"""The report's flow uncertainty: the standard error of the fitted model flow
(``model_flow_stderr``, :func:`inverse.propagate` of a stored joint fit) against central finite
differences of the flow with the same covariance, conditional on a held component; the figure
and the summary line.

One small filament (n_segments = 16), one frequency, five points: one compiled steady state.
"""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil
from jaxfil.app import plot
from jaxfil.app._report import _uncertainty_lines, model_flow_stderr
from piv import VectorField

PARAMS = dict(length=72.4e-6, radius=2.13e-6, field=3.44e-3, viscosity=1e-3)
A, M, H, FREQUENCY, N_SEG = 2.7e-21, 3.3e-8, 11.6e-6, 3.0, 16
L = PARAMS["length"]
X = np.array([[0.6, -0.2, 0.0], [0.3, 0.7, -0.6]]) * L  # two rows: a grid's shape kept
Y = np.array([[0.1, 0.5, 0.65], [-0.4, 0.0, 0.3]]) * L
NAMES = ["height[0]", "bending_modulus", "magnetization"]
SD = np.array([0.02 * H, 0.3 * A, 0.05 * M])
CORR = np.array([[1.0, 0.4, -0.3], [0.4, 1.0, 0.6], [-0.3, 0.6, 1.0]])


def _stored_fit(covariance, not_determined=()):
    """A joint fit group as ``read_hdf5`` gives it back (FitResult.to_groups layout)."""
    return {"params": {"height": np.array([H]), "bending_modulus": np.float64(A),
                       "magnetization": np.float64(M), "field": np.float64(PARAMS["field"]),
                       "viscosity": np.float64(PARAMS["viscosity"]), "attrs": {}, "units": {}},
            "covariance": covariance,
            "attrs": {"names": json.dumps(NAMES),
                      "free": json.dumps(["height", "bending_modulus", "magnetization"]),
                      "not_determined": json.dumps(list(not_determined)),
                      "covariance_method": "frames"}}


def _model_field(out):
    return VectorField(x=X, y=Y, u=out["u"], v=out["v"], unit="m")


def _flow(h, a, m):
    """(u, v) at the points by jaxfil's public functions (not the report's)."""
    arr = lambda v: jnp.asarray(float(v))  # noqa: E731  arrays: one compilation for all values
    fil = jaxfil.Filament(arr(L), arr(PARAMS["radius"]), arr(a), arr(m), n_segments=N_SEG)
    st = jaxfil.steady_state(fil, arr(PARAMS["field"]), arr(FREQUENCY), arr(h),
                             arr(PARAMS["viscosity"]))
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, h)])
    return np.asarray(jaxfil.velocity_field(st, jnp.asarray(pts), PARAMS["viscosity"]))[:, :2]


@pytest.fixture(scope="module")
def finite_differences():
    """Central differences of (u, v, |u|) in (h, A, M): (3 outputs * P, 3)."""
    p0 = np.array([H, A, M])
    cols = []
    for k in range(3):
        step = np.zeros(3)
        step[k] = 1e-4 * p0[k]
        up, down = _flow(*(p0 + step)), _flow(*(p0 - step))
        speed = lambda uv: np.hypot(uv[:, 0], uv[:, 1])  # noqa: E731
        cols.append(np.concatenate([up[:, 0] - down[:, 0], up[:, 1] - down[:, 1],
                                    speed(up) - speed(down)]) / (2 * step[k]))
    return np.stack(cols, axis=1), _flow(H, A, M)


def test_flow_stderr_equals_finite_difference_propagation(finite_differences):
    jac, uv = finite_differences
    cov = CORR * np.outer(SD, SD)
    out = model_flow_stderr(_stored_fit(cov), PARAMS, 0, FREQUENCY, X, Y, N_SEG)
    assert out["u"].shape == X.shape and not out["held"]
    np.testing.assert_allclose(out["u"].ravel(), uv[:, 0], rtol=1e-9, atol=1e-15)
    expected = np.sqrt(np.einsum("ip,pq,iq->i", jac, cov, jac)).reshape(3, -1)
    got = np.stack([out["se_u"].ravel(), out["se_v"].ravel(), out["se_speed"].ravel()])
    np.testing.assert_allclose(got, expected, rtol=2e-3)
    assert np.all(got > 0)

    # A held (not determined): its variance is infinite; the SE is conditional on its value,
    # i.e. the propagation with (h, M) only.
    held = cov.copy()
    held[1, :] = held[:, 1] = np.nan
    held[1, 1] = np.inf
    out = model_flow_stderr(_stored_fit(held, ["bending_modulus"]), PARAMS, 0, FREQUENCY, X, Y,
                            N_SEG)
    keep = [0, 2]
    j = jac[:, keep]
    expected = np.sqrt(np.einsum("ip,pq,iq->i", j, cov[np.ix_(keep, keep)], j)).reshape(3, -1)
    assert out["held"]
    np.testing.assert_allclose(out["se_speed"].ravel(), expected[2], rtol=2e-3)

    lines = "\n".join(_uncertainty_lines({"joint": _stored_fit(held, ["bending_modulus"])},
                                         {"3Hz": out}))
    assert "frames covariance" in lines and "conditional on the held bending_modulus" in lines
    fig = plot.plot_model_uncertainty(
        _model_field(out), out["se_speed"], speed_scale=2 * np.pi * FREQUENCY * L / 2,
        note="frames covariance")
    assert len(fig.axes) == 6  # three panels and their colour bars
    with pytest.raises(ValueError, match="speed_stderr"):
        plot.plot_model_uncertainty(_model_field(out), out["se_speed"][:1])


def test_propagate_refuses_an_incomplete_stored_fit():
    import inverse

    with pytest.raises(ValueError, match="result: a stored fit group needs covariance"):
        inverse.propagate({"params": {}, "attrs": {}}, lambda p: p["height"])
    bad = _stored_fit(np.eye(2))
    with pytest.raises(ValueError, match="covariance of shape"):
        inverse.propagate(bad, lambda p: p["height"])
    with pytest.raises(ValueError, match="result must be"):
        inverse.propagate([1.0], lambda p: p["height"])
