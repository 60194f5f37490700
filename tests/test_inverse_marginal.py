"""The others' uncertainty next to a held component (``inverse._fit._marginal``), on profiles
whose exact marginal is known: no fits, the same code the fit runs on its walked profiles.

- Linear-Gaussian: (h, A, M) jointly Gaussian, A held at its optimum and profiled at the walk's
  points. The marginal covariance of (h, M) is the joint one (law of total variance), whatever
  the correlation, from the walk's coarse points (steps of 1.5 sd, one past the threshold).
- The image-level shape (README "Uncertainties of the fits"): the data prefer the floppy end of
  the A-M ridge, where the profile is flat and M does not depend on A, down to the walk's span
  limit; towards the stiff end M falls while the profile rises. The union of conditional
  intervals gives the far end, reached only at the interval's edge, the whole budget: its SE
  is ~2x the posterior one (the likelihood-weighted second moment about the estimate, flat in
  ln A over the walked span), which is computed here by quadrature, independently of the code.
"""

import numpy as np
import pytest
from scipy import integrate
from scipy import stats as sps

from inverse._fit import RidgeProfile, _marginal
from inverse._stats import Statistics

Q = float(sps.chi2.ppf(0.95, 1))
HELD = 1  # (h, A, M): A held


def _statistics(estimate, covariance):
    """A Statistics of (h, A, M) at the held A: conditional covariance of h, M; A's row inf."""
    cov = np.array(covariance, dtype=float)
    cov[HELD, :] = cov[:, HELD] = np.inf
    se = np.sqrt(np.diag(cov))
    est = np.asarray(estimate, dtype=float)
    return Statistics(names=("height[0]", "bending_modulus", "magnetization"), estimate=est,
                      stderr=se, covariance=cov, correlation=np.eye(3), t_value=est / se,
                      p_value=np.zeros(3), ci_lower=est - np.sqrt(Q) * se,
                      ci_upper=est + np.sqrt(Q) * se, covariance_theta=cov, chi2=100.0,
                      residual_variance=1.0, n_data=100, dof=97, identifiability=None)


def _ridge(t, delta, values, extend):
    """The fit's ridge: points inside the interval (and its crossings) for the union, and the
    whole walked profile for the weighted marginal."""
    inside = delta <= Q
    return (delta[inside], values[inside], [RidgeProfile(t, delta, values, *extend)])


BOUNDS = (np.array([0.0, 0.0, 0.0]), np.array([np.inf, np.inf, np.inf]))


@pytest.mark.parametrize("rho", [0.0, 0.9, -0.97])
def test_linear_gaussian_marginal_is_the_joint_covariance(rho):
    sd = np.array([0.04, 1.0, 0.2])  # h, ln A, M
    corr = np.array([[1.0, 0.3, 0.3 * rho], [0.3, 1.0, rho], [0.3 * rho, rho, 1.0]])
    joint = corr * np.outer(sd, sd)
    est = np.array([1.0, 0.0, 1.0])
    others = [0, 2]
    # conditional on A and the regression of the others on A
    gain = joint[others, HELD] / joint[HELD, HELD]
    cond = joint.copy()
    cond[np.ix_(others, others)] -= np.outer(gain, gain) * joint[HELD, HELD]
    # the walk: steps of 1.5 sd of A, each side one point past the threshold (delta 9 > q)
    t = np.arange(-2, 3) * 1.5 * sd[HELD]
    delta = (t / sd[HELD]) ** 2
    values = np.repeat(est[None], len(t), axis=0)
    values[:, HELD] = t
    values[:, others] += t[:, None] * gain[None]
    st, record = _marginal(_statistics(est, cond), _ridge(t, delta, values, (True, True)),
                           (HELD,), BOUNDS, 0.95)
    exact = np.sqrt(np.diag(joint))[others]
    np.testing.assert_allclose(st.stderr[others], exact, rtol=0.01)
    np.testing.assert_allclose(record["stderr_conditional"][others],
                               np.sqrt(np.diag(cond))[others], rtol=1e-12)
    np.testing.assert_allclose(st.covariance[0, 2], joint[0, 2], rtol=0.02, atol=1e-6)
    assert np.isinf(st.stderr[HELD])


def test_plateau_ridge_marginal_is_the_posterior_one_not_the_union():
    """Flat profile and constant M on the floppy side (down to the span limit at t = -4.6),
    M falling and the profile rising on the stiff side (walked past the threshold)."""
    floor, s, slope, se_m = -4.6, 1.2, 0.17, 0.09  # ln A; profile width; dM / d ln A; cond. SE
    est = np.array([1.0, floor, 1.07])

    def delta_of(t):
        return np.where(t > 0, (t / s) ** 2, 0.0)

    def m_of(t):
        return est[2] - slope * np.clip(t, 0.0, None)

    t = np.array([floor, floor + 1.5, floor + 4.5, 0.5, 2.0, 3.1])  # the walk's uneven steps
    values = np.stack([np.full(len(t), est[0]), t, m_of(t)], axis=1)
    cond = np.diag([0.04, 1.0, se_m]) ** 2
    st, record = _marginal(_statistics(est, cond),
                           _ridge(t, delta_of(t), values, (False, True)), (HELD,), BOUNDS, 0.95)
    # exact: flat prior in t on [floor, inf), likelihood exp(-delta / 2)
    hi = 6 * s
    norm = integrate.quad(lambda x: np.exp(-delta_of(x) / 2), floor, hi, points=[0.0])[0]
    second = integrate.quad(lambda x: np.exp(-delta_of(x) / 2) * (m_of(x) - est[2]) ** 2,
                            floor, hi, points=[0.0])[0] / norm
    exact = np.sqrt(se_m**2 + second)
    assert st.stderr[2] == pytest.approx(exact, rel=0.03)
    # the union gives the far end, M at the interval's edge (t = s sqrt(q)), the whole budget
    union = record["stderr_union"][2]
    assert union >= slope * s * np.sqrt(Q) / np.sqrt(Q)
    assert union > 1.5 * st.stderr[2]
    # the interval is still the union (the likelihood's statement), wider than +- sqrt(q) SE
    assert st.ci_lower[2] < est[2] - np.sqrt(Q) * st.stderr[2]
    assert st.stderr[0] == pytest.approx(0.04, rel=1e-6)  # h does not move along this ridge
