"""Transient fits with more than A free (issue 15, item 4): the relaxation with the height free
next to A, and the start-up transient with h, A and M.

Sizes as in tests/test_transient.py (N = 16, 11 frames, tolerances 1e-10, 17 points per frame
with 0.2 um noise): the relaxation here is the same problem as there (same schedule, times and
filament), so in one session it can load the compiled program that module compiles (alone it
compiles it: 80 s here at a load of 7); the start-up (straight at rest, no steady state at
t = 0) is a second program (46 s here, its compilation included).

Why the start-up cannot give h, A and M together: the dynamics are ``zeta_perp y_t = -A y'''' +
(magnetic and tension terms)``, so (h, A, M) enter only as A / zeta_perp, M / zeta_perp and the
ratio zeta_par / zeta_perp, which depends on h only weakly (through the logarithms of the
near-wall drag law). Raising zeta_perp by a factor and A and M by the same factor leaves the
motion nearly unchanged: that direction is the Fisher information's weakest, and the test
checks that the information says so. The relaxation does not have it: with M known the magnetic
steady shape at t = 0 fixes A / (zeta_perp omega L^4) and Cm = mu0 M H L^2 / A, the decay
A / zeta_perp.
"""

import types

import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse import _transient

L, A_RAD, A_BEND, M_MAG = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, FREQ, ETA, HEIGHT = 3.44e-3, 3.0, 1e-3, 11.6e-6
N, T, TOL = 16, 11, 1e-10
NOISE, POINTS = 0.2e-6, 17
T_OFF = 5e-3
RELAX_TIMES = np.linspace(0.0, 0.05, T)  # tests/test_transient.py's
START_TIMES = np.linspace(0.0, 0.25, T)  # about three quarters of a turn at 3 Hz


def filament(bending_modulus=A_BEND, magnetization=M_MAG):
    return jaxfil.Filament(L, A_RAD, bending_modulus, magnetization, n_segments=N)


def truth(schedule, times):
    """Noise-free nodes (T, N+1, 3) and their Jacobian in (ln A, ln(h - a), ln M)."""
    prob = _transient.transient_problem(filament(), schedule, times, height=HEIGHT,
                                        viscosity=ETA, rtol=TOL, atol=TOL)
    nodes, jac, ok = _transient.trajectory_and_jacobian(prob, jnp.zeros(3))
    assert bool(ok)
    return np.asarray(nodes), np.asarray(jac)


def point_jacobian(jac, times):
    """Fisher matrix (3, 3) of the centre-line points (POINTS per frame, NOISE each) in
    (ln A, ln(h - a), ln M), from the nodes' Jacobian."""
    interp = _transient._arc_matrix(np.linspace(0.0, 1.0, POINTS), N)
    j = np.einsum("kn,tndp->tkdp", interp, jac[..., :2, :]).reshape(-1, 3) / NOISE
    return j.T @ j


def check_recovered(res, free):
    assert res.converged, res.message
    assert res.free == tuple(sorted(free, key=_transient.TRANSIENT_PARAMETERS.index))
    want = {"bending_modulus": A_BEND, "height": HEIGHT, "magnetization": M_MAG}
    for name in free:
        se = res.stderr[name]
        assert 0 < se < np.inf
        assert abs(res.params[name] - want[name]) < 2.5 * se, (name, res.params[name], se)
    assert res.residual_variance == pytest.approx(1.0, abs=0.25)


# 55 s of suite time; the default suite keeps the relaxation fit at known h (test_transient.py)
@pytest.mark.slow
def test_relaxation_recovers_height_and_bending_modulus():
    """The relaxation with h free next to A (M known): both within 2.5 SE from starts 30 %
    and 20 % off, and the SE of A with h free is that of the Fisher information of the same
    data (within 25 %), larger than with h known."""
    schedule = jaxfil.FieldSchedule.switch_off(FIELD, FREQ, T_OFF)
    nodes, jac = truth(schedule, RELAX_TIMES)
    trajectory = types.SimpleNamespace(ts=RELAX_TIMES, nodes=nodes)
    series = piv.relaxation_sequence(trajectory, n_points=POINTS, noise=NOISE, seed=3)
    res = inverse.fit_transient(series, filament(bending_modulus=0.7 * A_BEND), schedule,
                                height=1.2 * HEIGHT, viscosity=ETA,
                                free=("bending_modulus", "height"), rtol=TOL, atol=TOL)
    print("\n" + str(res.table), "\ncorrelation", res.correlation[0, 1])
    check_recovered(res, ("bending_modulus", "height"))
    fisher = point_jacobian(jac, RELAX_TIMES)[:2, :2]
    cov = np.linalg.inv(fisher)
    se_ln_a = np.sqrt(cov[0, 0])
    print(f"Fisher SE(ln A): h free {se_ln_a:.4f}, h known {1 / np.sqrt(fisher[0, 0]):.4f}")
    assert res.stderr["bending_modulus"] / res.params["bending_modulus"] == pytest.approx(
        se_ln_a, rel=0.25)
    assert se_ln_a > 1.0 / np.sqrt(fisher[0, 0])


# 28 s of suite time; run once, passed (README, Relaxation); fit_transient's Jacobian through a
# schedule stays in the default suite (test_transient.py)
@pytest.mark.slow
def test_start_up_information_has_the_drag_scaling_degeneracy():
    """Start-up from rest (h, A, M): the weakest direction of the Fisher information is the
    common scaling of zeta_perp, A and M, and it makes h, A and M all but undetermined (SE of
    ln A with all three free at least 5x that with h known); with h known A and M are
    determined, and a fit of (A, M) recovers both within 2.5 SE."""
    schedule = jaxfil.FieldSchedule.start_up(FIELD, FREQ)
    nodes, jac = truth(schedule, START_TIMES)
    fisher = point_jacobian(jac, START_TIMES)
    # The scaling direction in (ln A, ln(h - a), ln M): d ln zeta_perp / d ln(h - a) = s, so
    # moving ln(h - a) by 1 and ln A, ln M by s keeps A / zeta_perp and M / zeta_perp.
    dh = 1e-4 * (HEIGHT - A_RAD)
    z_hi = float(jaxfil.drag_coefficients(L, A_RAD, HEIGHT + dh, ETA)[1])
    z_lo = float(jaxfil.drag_coefficients(L, A_RAD, HEIGHT - dh, ETA)[1])
    s = (np.log(z_hi) - np.log(z_lo)) / (2 * dh / (HEIGHT - A_RAD))
    scaling = np.array([s, 1.0, s]) / np.sqrt(1 + 2 * s**2)
    evals, evecs = np.linalg.eigh(fisher)
    weakest = evecs[:, 0]
    cov = np.linalg.inv(fisher)
    se_all = np.sqrt(np.diag(cov))
    se_known_h = np.sqrt(np.diag(np.linalg.inv(fisher[np.ix_([0, 2], [0, 2])])))
    print(f"\nd ln zeta_perp / d ln(h-a) = {s:.3f}; eigenvalues {evals}; weakest {weakest}; "
          f"|cos| to scaling {abs(weakest @ scaling):.4f}")
    print(f"SE (ln A, ln(h-a), ln M) all free {se_all}; h known (ln A, ln M) {se_known_h}")
    assert abs(weakest @ scaling) > 0.95
    assert se_all[0] > 5 * se_known_h[0]
    assert se_known_h[0] < 0.2 and se_known_h[1] < 0.2

    trajectory = types.SimpleNamespace(ts=START_TIMES, nodes=nodes)
    series = piv.relaxation_sequence(trajectory, n_points=POINTS, noise=NOISE, seed=5)
    res = inverse.fit_transient(series, filament(0.7 * A_BEND, 1.2 * M_MAG), schedule,
                                height=HEIGHT, viscosity=ETA,
                                free=("bending_modulus", "magnetization"), rtol=TOL, atol=TOL)
    print(res.table)
    check_recovered(res, ("bending_modulus", "magnetization"))
    for k, name in enumerate(("bending_modulus", "magnetization")):
        assert res.stderr[name] / res.params[name] == pytest.approx(se_known_h[k], rel=0.25)
