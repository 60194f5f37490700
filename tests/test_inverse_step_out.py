"""A joint fit that ends where the steady state stops existing (issue 14, the cluster of image-level
fits at 0.38-0.40 x the true M).

With A not determined by one 3 Hz field, the data may prefer the stiff end of the A-M ridge,
where M would have to be below the step-out limit M_c (the rigid rod's, ~0.39 x the truth here,
nearly independent of A): the fit stops on that boundary, from any start, and there the state's
shape changes like sqrt(M - M_c), so M's Jacobian column diverges and a Gaussian standard error
means nothing. The case: test_inverse_uncertainty's noisy 3 Hz field, seed 0 (A 6.5 x, M
0.39 x the truth at the unconstrained fit's end). Its fit is the one compiled program of that
module (same grid, n_segments, free set), loaded from the session's compilation cache.
"""

import numpy as np
import pytest
from test_inverse_uncertainty import (
    ETA,
    FIELD,
    HEIGHTS,
    M_TRUE,
    N_SEG,
    RADIUS,
    L,
    _fit,
    _noisy,
)

import jaxfil


@pytest.fixture(scope="module")
def at_step_out():
    avg, frames = _noisy(0)
    return _fit(avg, 3.0, frames=[frames])


def _state_exists(magnetization, bending_modulus, height):
    fil = jaxfil.Filament(L, RADIUS, bending_modulus, magnetization, n_segments=N_SEG)
    return bool(jaxfil.steady_state(fil, FIELD, 3.0, height, ETA, throw=False).converged)


def test_magnetization_at_step_out_is_a_profile_interval_not_a_gaussian_se(at_step_out):
    res = at_step_out
    assert res.converged, res.message
    assert res.context["at_step_out"] == ("magnetization",)
    assert res.determined["magnetization"] is False
    assert res.determined["bending_modulus"] is False
    assert np.isinf(res.stderr["magnetization"])
    assert "step-out limit" in res.message and "profile likelihood" in str(res)
    lo, hi = res.profile_ci["magnetization"]
    assert lo is not None and hi is not None
    # The lower end is where the state stops existing, by jaxfil.steady_state itself (not the
    # fit): it exists 2 % above and not 2 % below, at the fitted A and h.
    a_mod, h = res.params["bending_modulus"], float(res.params["height"][0])
    assert _state_exists(1.02 * lo, a_mod, h) and not _state_exists(0.98 * lo, a_mod, h)
    assert abs(res.params["magnetization"] / lo - 1) < 0.02  # the fit sits on the boundary
    # The upper end is a crossing of M's own profile (A and h re-fitted along it), and the
    # interval holds the truth, which the old Gaussian "1.28e-8 +- 1.09e-8" barely reached.
    pr = res.profiles["magnetization"]
    assert np.nanmin(pr.delta) == 0.0 and np.nanmax(pr.delta) > pr.threshold
    assert lo < M_TRUE < hi
    assert res.ci["magnetization"] == (lo, hi)
    # h stays determined, its SE marginal over both profiles, within 2 SE of the truth.
    assert bool(res.determined["height"][0])
    se_h = float(res.stderr["height"][0])
    assert np.isfinite(se_h) and abs(float(res.params["height"][0]) - HEIGHTS[3.0]) <= 2 * se_h
