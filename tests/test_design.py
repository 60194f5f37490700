"""Experiment design (issue 15, item 5): expected standard errors from the Fisher information and
the greedy choice of the next condition, against actual fits of synthetic data.

Every flow grid here has 11 x 11 nodes over +-0.9 L and every filament n_segments = 16, and the
design evaluates candidates two at a time as a two-field joint problem: the design, the fits (two
fields, free h per field, A, M, one field amplitude per field) and the command line all run one
compiled fit program. Synthetic data: the forward model (jaxfil.steady_state, velocity_field) on
the grid, nodes within a radius of the centre line left out (no tracers inside the filament, as
the design assumes), plus independent Gaussian noise of 0.1 % of the tip speed per vector.
"""

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse import Candidate
from inverse import _design as designmod
from jaxfil.app import cli

L0, L2, RADIUS = 72.4e-6, 46.9e-6, 2.13e-6
A_TRUE, M_TRUE, ETA = 2.7e-21, 3.3e-8, 1e-3
N_SEG = 16
FREE = ("height", "bending_modulus", "magnetization")
FIL0 = jaxfil.Filament(L0, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
FIL2 = jaxfil.Filament(L2, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
# 0.01 of the tip speed per frame, 100 frames: 0.1 % per averaged vector
NOISE = dict(relative_noise=0.01, frames=100)
GRID = dict(spacing=0.18 * L0)  # with the default extent 0.9 L: 11 x 11 nodes


def _cand(fil, field, frequency, height, **kw):
    grid = dict(spacing=0.18 * float(fil.length))
    return Candidate(field, frequency, height, fil=fil, **{**grid, **kw})


BASE = _cand(FIL0, 3.44e-3, 3.0, 11.6e-6, **NOISE)
REPEAT = BASE.replace(label="base again")
SECOND_AMPLITUDE = _cand(FIL0, 1e-3, 1.0, 8e-6, **NOISE)
OTHER_FILAMENT = _cand(FIL2, 3.44e-3, 2.0, 8e-6, **NOISE)
CANDIDATES = [REPEAT, OTHER_FILAMENT, SECOND_AMPLITUDE]


@pytest.fixture(scope="module")
def designed():
    return inverse.design(FIL0, CANDIDATES, base=[BASE], k=1)


def _distance_to_centre_line(points, nodes, n_fine=400):
    """Distance of points (P, 2) to the polyline through nodes (K, 2), by dense sampling."""
    seg = np.linspace(0.0, 1.0, n_fine)
    fine = np.concatenate([a + seg[:, None] * (b - a) for a, b in zip(nodes[:-1], nodes[1:])])
    return np.min(np.linalg.norm(points[:, None] - fine[None], axis=-1), axis=1)


def _average(c: Candidate, seed: int):
    """Synthetic averaged field of a candidate: the model at the truth plus noise."""
    fil = c.fil
    length = float(fil.length)
    xs = np.linspace(-0.9 * length, 0.9 * length, 11)
    gx, gy = np.meshgrid(xs, xs)
    state = jaxfil.steady_state(fil, c.field, c.frequency, c.height, ETA)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, c.height)], -1)
    u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    outside = _distance_to_centre_line(pts[:, :2], np.asarray(state.nodes)[:, :2]) >= RADIUS
    sd = c.relative_noise / np.sqrt(c.frames) * 2 * np.pi * c.frequency * length / 2
    noisy = u + sd * np.random.default_rng(seed).normal(size=u.shape)
    noisy[~outside] = np.nan
    return piv.VectorField(x=gx, y=gy, u=noisy[:, 0].reshape(gx.shape),
                           v=noisy[:, 1].reshape(gx.shape),
                           stderr=np.full((2,) + gx.shape, sd), unit="m")


def _fit(conditions, seed):
    """Joint fit of the conditions' synthetic data from 10 % off the truth."""
    avgs = [_average(c, seed + i) for i, c in enumerate(conditions)]
    start = [jaxfil.Filament(c.fil.length, RADIUS, 1.1 * A_TRUE, 0.9 * M_TRUE,
                             n_segments=N_SEG) for c in conditions]
    return inverse.fit(avgs, start, field=[c.field for c in conditions],
                       frequencies=[c.frequency for c in conditions], viscosity=ETA, free=FREE,
                       initial={"height": [1.05 * c.height for c in conditions]},
                       undetermined="report")


def _log_stderr(res):
    """A fit's SEs of ln h (per field), ln A, ln M."""
    return {n: np.asarray(res.stderr[n]) / np.asarray(res.params[n]) for n in FREE}


@pytest.fixture(scope="module")
def fits():
    return {name: _fit([BASE, c], seed=10) for name, c in
            (("repeat", REPEAT), ("other filament", OTHER_FILAMENT),
             ("second amplitude", SECOND_AMPLITUDE))}


def test_design_recommends_the_second_amplitude(designed):
    print("\n" + str(designed))
    assert designed.chosen == (2,)
    assert [r.chosen for r in designed.rows] == [0, 0, 1]
    # the base measured twice: the information on (A, M) doubles, the SEs fall by sqrt(2)
    rep = designed.rows[0].added
    for name in ("bending_modulus", "magnetization"):
        assert rep[name] == pytest.approx(designed.base_stderr[name] / np.sqrt(2), rel=1e-6)
    # the criterion is var(ln A) with the candidate added
    for row in designed.rows:
        assert row.criterion == pytest.approx(row.added["bending_modulus"] ** 2, rel=1e-9)


def test_expected_stderr_agree_with_the_fits(designed, fits):
    # the SEs inverse.fit reports on noisy synthetic data, against the design's at the truth
    for k, (name, res) in enumerate(fits.items()):
        assert res.converged, (name, res.message)
        got = _log_stderr(res)
        want = designed.stderr_of([k])
        print(f"\n{name}: fit {got}\n    design {want}")
        for p in FREE:
            np.testing.assert_allclose(got[p], want[p], rtol=0.25, err_msg=f"{name}: {p}")


def test_recommended_condition_reduces_the_fitted_stderr_of_A(designed, fits):
    se = {name: _log_stderr(res)["bending_modulus"] for name, res in fits.items()}
    print(f"\nfitted SE(ln A) with the base: {se}; base alone (design) "
          f"{designed.base_stderr['bending_modulus']:.3g}")
    # the fits rank the candidates as the design does, the recommended one first
    order = np.argsort([r.criterion for r in designed.rows])
    assert [list(fits)[i] for i in order] == sorted(se, key=se.get)
    assert se["second amplitude"] < 0.25 * se["repeat"]
    # and below the base alone (its SE is sqrt(2) that of the base measured twice)
    assert se["second amplitude"] < designed.base_stderr["bending_modulus"]


# The issue's table (SE of ln A, ln M; 25 x 25 points over +-0.9 L, noise 3 % of the tip speed).
ISSUE_TABLE = {"filament 2 flow": (5.2, 1.7), "filament 2 + phase lag": (0.57, 0.12),
               "filament 2 two amplitudes": (0.20, 0.17),
               "filament 2 both + phase + shape": (0.056, 0.035), "filament 0 flow": (1.7, 0.18),
               "filament 0 + filament 2": (0.52, 0.07), "filament 0 two amplitudes": (0.15, 0.05)}


@pytest.fixture(scope="module")
def table():
    # the issue's noise (3 % of the tip speed per averaged vector) on the tests' 11 x 11 grid
    lag_se, shape_se = np.deg2rad(1.0), 0.2e-6
    c2 = _cand(FIL2, 3.44e-3, 2.0, 8e-6)
    c2b = _cand(FIL2, 1e-3, 1.0, 6e-6)
    c0 = _cand(FIL0, 3.44e-3, 3.0, 11.6e-6)
    c0b = _cand(FIL0, 1e-3, 1.0, 8e-6)
    cands = [c2, c2.replace(phase_se=lag_se), c2b, c2.replace(phase_se=lag_se, shape_se=shape_se),
             c2b.replace(phase_se=lag_se, shape_se=shape_se), c0, c0b]
    res = inverse.design(FIL0, cands, criterion="D", k=2)
    rows = {"filament 2 flow": [0], "filament 2 + phase lag": [1],
            "filament 2 two amplitudes": [0, 2], "filament 2 both + phase + shape": [3, 4],
            "filament 0 flow": [5], "filament 0 + filament 2": [5, 0],
            "filament 0 two amplitudes": [5, 6]}
    return res, {name: res.stderr_of(idx) for name, idx in rows.items()}


def test_fisher_table_reproduces_the_issue(table):
    res, se = table
    scale = np.sqrt(625 / 121)  # the issue's 25 x 25 points against 11 x 11
    print("\n" + str(res))
    for name, (a_ref, m_ref) in ISSUE_TABLE.items():
        a, m = se[name]["bending_modulus"] / scale, se[name]["magnetization"] / scale
        print(f"{name:34s} SE(ln A) {a:.3g} (issue {a_ref}), SE(ln M) {m:.3g} (issue {m_ref})")
    a = {name: s["bending_modulus"] for name, s in se.items()}
    # flow alone leaves A weak; the phase lag, a second amplitude, a second filament fix it
    assert a["filament 2 flow"] > 3 * scale and a["filament 0 flow"] > scale
    assert a["filament 2 + phase lag"] < a["filament 2 flow"] / 5
    assert a["filament 2 two amplitudes"] < a["filament 2 flow"] / 10
    assert a["filament 0 two amplitudes"] < a["filament 0 flow"] / 5
    assert a["filament 0 + filament 2"] < a["filament 0 flow"] / 2
    assert a["filament 2 both + phase + shape"] < a["filament 2 two amplitudes"] / 1.5
    # every entry within a factor 2 of the issue's (other heights, N = 16 here)
    for name, (a_ref, m_ref) in ISSUE_TABLE.items():
        assert 0.5 < se[name]["bending_modulus"] / (scale * a_ref) < 2.0, name
        assert 0.5 < se[name]["magnetization"] / (scale * m_ref) < 2.0, name
    # the D choice: the low amplitude with phase and shape data first
    assert res.chosen[0] == 4


def _sample_line(nodes, n_points):
    """Points at equally spaced arc-length fractions of a polyline."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(nodes, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n_points)
    return np.column_stack([np.interp(t, s, nodes[:, 0]), np.interp(t, s, nodes[:, 1])])


def test_shape_information_equals_finite_differences(table):
    res, _ = table
    info = res.information[4]  # filament 2 at 1 mT with phase and shape data
    c = res.rows[4].candidate
    n_pts = int(round(L2 / (2 * RADIUS))) + 1

    def line(log_h=0.0, log_a=0.0, log_m=0.0):
        fil = jaxfil.Filament(L2, RADIUS, A_TRUE * np.exp(log_a), M_TRUE * np.exp(log_m),
                              n_segments=N_SEG)
        st = jaxfil.steady_state(fil, c.field, c.frequency, c.height * np.exp(log_h), ETA)
        return _sample_line(np.asarray(st.nodes)[:, :2], n_pts)

    ref = line()
    tangent = np.gradient(ref, axis=0)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.linalg.norm(
        tangent, axis=1, keepdims=True)
    eps = 1e-5
    cols = []
    for k in range(3):
        step = np.eye(3)[k] * eps
        cols.append(np.sum(normal * (line(*step) - line(*-step)), axis=1) / (2 * eps))
    j = np.stack(cols, axis=1) / c.shape_se
    assert info.names == ("height[0]", "bending_modulus", "magnetization")
    print(f"\nshape information\n{info.shape}\nfinite differences\n{j.T @ j}")
    np.testing.assert_allclose(info.shape, j.T @ j, rtol=1e-4,
                               atol=1e-4 * np.abs(j.T @ j).max())
    # the parts add up, and the phase row is one rank
    np.testing.assert_allclose(info.fisher, info.flow + info.phase + info.shape)
    assert np.linalg.matrix_rank(info.phase, tol=1e-9 * np.abs(info.phase).max()) == 1


def test_noise_inflation_of_overlapping_windows():
    s = 1e-6
    assert designmod.noise_inflation(s) == 1.0
    assert designmod.noise_inflation(s, window=s) == 1.0
    # (W/s)^2 fewer independent vectors for windows overlapping by 50 % and 75 %
    assert designmod.noise_inflation(s, window=2 * s) == pytest.approx(4.0)
    assert designmod.noise_inflation(s, window=4 * s) == pytest.approx(16.0)
    # a measured profile (lags: separations rounded to grid spacings): the sum of rho over the
    # lattice offsets within its range, here the 8 neighbours at 1 and sqrt(2) spacings
    lags, rho = np.arange(4), np.array([1.0, 0.5, 0.01, 0.0])
    assert designmod.noise_inflation(s, correlation=(lags, rho)) == pytest.approx(1 + 8 * 0.5)


def test_bad_input_is_named(designed):
    with pytest.raises(ValueError, match="candidates is empty"):
        inverse.design(FIL0, [])
    with pytest.raises(ValueError, match="unknown criterion 'E'"):
        inverse.design(FIL0, [BASE], criterion="E")
    with pytest.raises(ValueError, match=r"candidates\[1\].height"):
        inverse.design(FIL0, [BASE, BASE.replace(height=1e-6)])
    with pytest.raises(ValueError, match=r"candidates\[0\].frames"):
        inverse.design(FIL0, [BASE.replace(frames=0)])
    with pytest.raises(ValueError, match="k = 3 exceeds"):
        inverse.design(FIL0, [BASE, SECOND_AMPLITUDE], k=3)
    # above step-out: an error naming the candidate, or (step_out="mark") an infeasible row
    stepped = SECOND_AMPLITUDE.replace(frequency=40.0)
    with pytest.raises(ValueError, match=r"candidates\[1\] .*40 Hz.*step-out"):
        inverse.design(FIL0, [REPEAT, stepped], base=[BASE])
    marked = inverse.design(FIL0, [REPEAT, stepped, SECOND_AMPLITUDE], base=[BASE],
                            step_out="mark", k=2)
    assert [r.feasible for r in marked.rows] == [True, False, True]
    assert marked.chosen == (2, 0) and marked.rows[1].chosen == 0
    assert np.isinf(marked.rows[1].criterion) and "infeasible" in str(marked)
    # the feasible rows are those of the design without it
    assert marked.rows[2].added == pytest.approx(designed.rows[2].added, rel=1e-9)


def test_command_line_design(tmp_path, capsys, monkeypatch, designed):
    monkeypatch.setenv("JAXFIL_NO_CACHE", "1")
    out = tmp_path / "design.h5"
    code = cli.main(["design", "--fields", "3.44e-3,1e-3", "--frequencies", "3,1",
                     "--heights", "11.6e-6,8e-6", "--n-segments", str(N_SEG),
                     "--grid-points", "11", "--frames", "100", "--relative-noise", "0.01",
                     "--base-field", "3.44e-3", "--base-frequency", "3",
                     "--base-height", "11.6e-6", "--k", "1", "--out", str(out)])
    text = capsys.readouterr().out
    print(text)
    assert code == 0
    assert "step 1" in text and "SE(ln A)" in text
    with h5py.File(out) as f:
        group = f["design"]
        # every (field, frequency): 3.44 mT at 3 and 1 Hz, 1 mT at 3 and 1 Hz
        fields, freqs = group["field"][()], group["frequency"][()]
        assert list(zip(fields, freqs)) == [(3.44e-3, 3.0), (3.44e-3, 1.0), (1e-3, 3.0),
                                            (1e-3, 1.0)]
        steps = group["chosen_step"][()]
        assert list(steps) == [0, 0, 0, 1]
        se_a = group["stderr_added_bending_modulus"][()][3]
        assert list(group["steps/index"][()]) == [3]
        print("feasible", group["feasible"][()])
    # the 1 mT, 1 Hz candidate is the module's second amplitude: the same numbers
    assert se_a == pytest.approx(designed.rows[2].added["bending_modulus"], rel=1e-6)


@pytest.mark.slow
def test_expected_stderr_agree_with_the_spread_over_seeds(designed):
    # 50 noise realisations of the recommended pair (base + second amplitude): the standard
    # deviation of the fitted logs against the design's SEs (sampling error of an sd over 50
    # seeds: 10 %)
    n_seeds = 50
    fitted = []
    for seed in range(n_seeds):
        res = _fit([BASE, SECOND_AMPLITUDE], seed=1000 + 2 * seed)
        assert res.converged, res.message
        fitted.append(np.concatenate([np.log(np.atleast_1d(res.params[n])) for n in FREE]))
    fitted = np.asarray(fitted)
    truth = np.log([BASE.height, SECOND_AMPLITUDE.height, A_TRUE, M_TRUE])
    want = designed.stderr_of([2])
    expected = np.concatenate([want["height"], [want["bending_modulus"], want["magnetization"]]])
    spread = fitted.std(axis=0, ddof=1)
    bias = (fitted.mean(axis=0) - truth) / (expected / np.sqrt(n_seeds))
    print(f"\nspread over {n_seeds} seeds {spread}\ndesign {expected}\nratio "
          f"{spread / expected}\nbias in SEs of the mean {bias}")
    np.testing.assert_allclose(spread, expected, rtol=0.25)
    assert np.all(np.abs(bias) < 4)
