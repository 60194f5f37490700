"""The others' uncertainty next to a held component, over seeds at several truths along the
ridge (issue 14, s9): which statements stay valid where the data cannot tell the truths apart.

A toy of the image-level A-M ridge (README "Uncertainties of the fits"), linear in M so each
profile point is closed-form: a well-measured combination ``u = M (1 + (A / K)^2)`` (sd
``S_U``: M is fixed by A, constant on the floppy plateau A << K and falling above it), a weak
one ``v = M A^3`` (sd ``S_V``: it closes the stiff end), no state below ``M_C`` (step-out: a
seed whose ridge minimum lies past it is reported by M's own profile, left out here). A is
held at the best point of its walked profile (flat prior's support: the walk's span in ln A
around a fixed initial value), the others' statistics are ``inverse._fit._marginal``'s, run on
that walk. Truth A = 1 (near the plateau's end, as the image-level truth) and A = 3 (on the
slope). Measured: the sampling sd of M differs between them while each truth's data leave
the other plausible, so no SE read from one data set is calibrated at both; the union
interval (``res.ci``) holds the truth at both; the flat-in-ln-A marginal does at one truth and
not at the other, and which depends on the span.
"""

import numpy as np
import pytest
from scipy import stats as sps

from inverse._fit import RidgeProfile, _marginal
from inverse._stats import Statistics

Q = float(sps.chi2.ppf(0.95, 1))
K, S_U, S_V, M_C = 4.0, 0.1, 60.0, 0.39
HELD = 1  # (h, A, M)
N_SEEDS = 300


def _statistics(m_hat, se):
    cov = np.diag([1.0, np.inf, se**2])
    cov[HELD, :] = cov[:, HELD] = np.inf
    est, sd = np.array([1.0, 0.0, m_hat]), np.sqrt(np.diag(cov))
    return Statistics(names=("height[0]", "bending_modulus", "magnetization"), estimate=est,
                      stderr=sd, covariance=cov, correlation=np.eye(3), t_value=est / sd,
                      p_value=np.zeros(3), ci_lower=est - np.sqrt(Q) * sd,
                      ci_upper=est + np.sqrt(Q) * sd, covariance_theta=cov, chi2=1.0,
                      residual_variance=1.0, n_data=2, dof=1, identifiability=None)


def _seeds(a_true, floor_shift=0.0, a_other=1.0, span=6.0, step=0.5, initial=2.0):
    """Per determined-M seed: (error of M, conditional SE, weighted SE, truth in res.ci, delta
    of A's profile at ``a_other``: how plausible another truth on the ridge is)."""
    rng = np.random.default_rng(0)
    t = np.arange(np.log(initial) - span, np.log(initial) + span + 1e-9, step)
    a, b = 1 + (np.exp(t) / K) ** 2, np.exp(3 * t)
    info = a**2 / S_U**2 + b**2 / S_V**2
    u = (1 + (a_true / K) ** 2) + S_U * rng.standard_normal(N_SEEDS)
    v = a_true**3 + S_V * rng.standard_normal(N_SEEDS)
    m_ridge = (u[:, None] * a / S_U**2 + v[:, None] * b / S_V**2) / info
    chi2 = (u[:, None] - m_ridge * a) ** 2 / S_U**2 + (v[:, None] - m_ridge * b) ** 2 / S_V**2
    rows = []
    for s in range(N_SEEDS):
        valid = m_ridge[s] >= M_C
        c = np.where(valid, chi2[s], np.inf)
        k = int(np.argmin(c))
        if (~valid).any() and np.min(chi2[s][~valid]) < c[k]:
            continue  # at step-out
        keep = valid & (t >= t[0] + floor_shift)
        tk, delta, mk = t[keep], c[keep] - c[k], m_ridge[s][keep]
        values = np.stack([np.ones(len(tk)), tk, mk], axis=1)
        inside = delta <= Q
        ridge = (delta[inside], values[inside],
                 [RidgeProfile(tk, delta, values, False, bool(delta[-1] > Q))])
        st, rec = _marginal(_statistics(m_ridge[s, k], 1 / np.sqrt(info[k])), ridge, (HELD,),
                            (np.full(3, -np.inf), np.full(3, np.inf)), 0.95)
        rows.append((m_ridge[s, k] - 1.0, rec["stderr_conditional"][2], st.stderr[2],
                     st.ci_lower[2] <= 1.0 <= st.ci_upper[2],
                     np.interp(np.log(a_other), tk, delta)))
    return np.asarray(rows)


def _coverage(err, se):
    return float(np.mean(np.abs(err / se) <= 2))


@pytest.mark.parametrize("a_true", [1.0, 3.0])
def test_union_interval_holds_the_truth_along_the_ridge(a_true):
    rows = _seeds(a_true)
    assert len(rows) > N_SEEDS / 2
    assert np.mean(rows[:, 3]) >= 0.93  # res.ci: a valid 95 % statement at either truth
    # the SE conditional on the held A ignores the ridge: it fails at either truth
    assert _coverage(rows[:, 0], rows[:, 1]) < 0.75


def test_no_se_from_one_data_set_is_calibrated_at_both_truths():
    knee, slope = _seeds(1.0, a_other=3.0), _seeds(3.0, a_other=1.0)
    # each truth's data leave the other plausible (delta of A's profile there well below q) ...
    assert np.median(knee[:, 4]) < 1.0 and np.median(slope[:, 4]) < 1.0
    # ... while M's sampling sd differs between them
    sd_knee, sd_slope = knee[:, 0].std(), slope[:, 0].std()
    assert sd_slope > 1.5 * sd_knee
    # the flat-in-ln-A marginal: calibrated-ish at one truth, not at the other ...
    assert _coverage(knee[:, 0], knee[:, 2]) >= 0.95
    assert _coverage(slope[:, 0], slope[:, 2]) < 0.85
    # ... and at the slope the span's floor decides (less plateau, less weight on M there)
    raised = _seeds(3.0, floor_shift=4.5)
    assert _coverage(raised[:, 0], raised[:, 2]) >= 0.93
