"""The design fed the noise measured from the frames (issue 15, follow-up of item 5): the
expected SEs of a design whose candidates carry :func:`inverse.measured_noise` of a per-frame
stack agree with the SEs a fit of the same data reports (correlation-aware, from the frames).

Sizes as tests/test_design.py (filament 0, N = 16, 11 x 11 grids over +-0.9 L, two conditions:
3.44 mT at 3 Hz and 1 mT at 1 Hz), so the design and the fit run the two-field fit program that
module compiles (the same shapes and options: in one session the compilation cache should serve
it; alone, this module compiles it, ~3 min at a load of 8). Synthetic frames: the model flow
at every node plus, per frame, Gaussian noise averaged over 2 x 2 nodes (neighbouring vectors
share half their windows, as overlapping PIV windows do), 0.6 % of the tip speed per frame, 40
frames; nodes within a radius of the centre line carry no vector.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse import Candidate

L0, RADIUS, A_TRUE, M_TRUE, ETA = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8, 1e-3
N_SEG, FRAMES, RELATIVE = 16, 40, 0.006
FREE = ("height", "bending_modulus", "magnetization")
FIL0 = jaxfil.Filament(L0, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)
CONDITIONS = ((3.44e-3, 3.0, 11.6e-6), (1e-3, 1.0, 8e-6))  # field (T), frequency (Hz), h (m)


def _stack(field, frequency, height, seed):
    """(average, per-frame stack) of one condition: 40 noisy frames of the model flow."""
    xs = np.linspace(-0.9 * L0, 0.9 * L0, 11)
    gx, gy = np.meshgrid(xs, xs)
    state = jaxfil.steady_state(FIL0, field, frequency, height, ETA)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], -1)
    u = np.asarray(jaxfil.velocity_field(state, jnp.asarray(pts), ETA))[:, :2]
    line = np.asarray(state.nodes)[:, :2]
    seg = np.linspace(0.0, 1.0, 200)
    fine = np.concatenate([a + seg[:, None] * (b - a) for a, b in zip(line[:-1], line[1:])])
    inside = np.min(np.linalg.norm(pts[:, None, :2] - fine[None], axis=-1), axis=1) < RADIUS
    sd = RELATIVE * 2 * np.pi * frequency * L0 / 2
    raw = np.random.default_rng(seed).normal(size=(FRAMES, 2, 12, 12))
    # mean of 2 x 2 independent values (sd / 2), scaled back to sd: correlated neighbours
    noise = sd * (raw[..., 1:, 1:] + raw[..., :-1, 1:] + raw[..., 1:, :-1] + raw[..., :-1, :-1]) / 2
    frames_u = u[:, 0].reshape(gx.shape)[None] + noise[:, 0]
    frames_v = u[:, 1].reshape(gx.shape)[None] + noise[:, 1]
    count = np.where(inside.reshape(gx.shape), 0, 1)[None].repeat(FRAMES, axis=0)
    frames_u, frames_v = (np.where(count > 0, a, np.nan) for a in (frames_u, frames_v))
    stack = piv.VectorField(x=np.broadcast_to(gx, count.shape).copy(),
                            y=np.broadcast_to(gy, count.shape).copy(), u=frames_u, v=frames_v,
                            count=count, unit="m")
    mean_u, mean_v = frames_u.mean(axis=0), frames_v.mean(axis=0)
    se = np.stack([frames_u.std(axis=0, ddof=1), frames_v.std(axis=0, ddof=1)]) / np.sqrt(FRAMES)
    avg = piv.VectorField(x=gx, y=gy, u=mean_u, v=mean_v, stderr=se, unit="m",
                          count=count.sum(axis=0))
    return avg, stack


@pytest.fixture(scope="module")
def measured():
    data = [_stack(*c, seed=20 + k) for k, c in enumerate(CONDITIONS)]
    noises = [inverse.measured_noise(stack, avg, frequency=c[1], length=L0)
              for (avg, stack), c in zip(data, CONDITIONS)]
    return data, noises


@pytest.fixture(scope="module")
def fitted(measured):
    data, _ = measured
    start = jaxfil.Filament(L0, RADIUS, 1.1 * A_TRUE, 0.9 * M_TRUE, n_segments=N_SEG)
    return inverse.fit([d[0] for d in data], [start, start],
                       field=[c[0] for c in CONDITIONS], frequencies=[c[1] for c in CONDITIONS],
                       viscosity=ETA, free=FREE, frames=[d[1] for d in data],
                       initial={"height": [1.05 * c[2] for c in CONDITIONS]},
                       undetermined="report")


def _design_stderr(noise_of):
    """Design SEs (ln h per condition, ln A, ln M) of the two conditions measured together,
    each candidate's noise from ``noise_of(k)`` (Candidate fields)."""
    cands = [Candidate(b, f, h, fil=FIL0, frames=FRAMES, spacing=0.18 * L0, **noise_of(k))
             for k, (b, f, h) in enumerate(CONDITIONS)]
    res = inverse.design(FIL0, cands[1:], base=cands[:1], k=1)
    return res.stderr_of([0])


def test_measured_noise_is_the_frames_noise(measured):
    """The measured frame noise is the synthetic one (0.6 % of the tip speed, within 10 %),
    relative to the tip speed at both frequencies; the correlation profile is that of 2 x 2
    averaging (pooled lag 1: axis pairs 1/2 and diagonals 1/4, 3/8; none beyond)."""
    _, noises = measured
    for noise, (_, f, _) in zip(noises, CONDITIONS):
        assert noise.n_frames == FRAMES
        assert noise.relative_noise == pytest.approx(RELATIVE, rel=0.1)
        assert noise.frame_noise == pytest.approx(RELATIVE * np.pi * f * L0, rel=0.1)
        lags, rho = noise.correlation
        assert rho[0] == pytest.approx(1.0)
        assert rho[1] == pytest.approx(0.375, abs=0.06)
        assert np.all(np.abs(rho[2:5]) < 0.06)


def test_design_with_measured_noise_predicts_the_fitted_stderr(measured, fitted):
    """The design's SEs with the measured noise equal the fit's frames-covariance SEs within
    25 % for every parameter (measured: 3 % for ln A and ln M, 1-10 % for the heights); the
    default noise model (30 % of the tip speed per frame) and the measured frame noise with the
    correlation of 2 x 2 windows as a scalar inflation (4: SE(ln A) 0.63 of the fit's) are both
    further off than that; the measured correlation raises the SEs over independent vectors."""
    _, noises = measured
    assert fitted.converged, fitted.message
    assert fitted.covariance_method == "frames"
    got = {n: np.atleast_1d(np.asarray(fitted.stderr[n]) / np.asarray(fitted.params[n]))
           for n in FREE}
    want = _design_stderr(lambda k: {"noise": noises[k]})
    default = _design_stderr(lambda k: {})
    independent = _design_stderr(lambda k: {"frame_noise": noises[k].frame_noise})
    scalar = _design_stderr(lambda k: {"frame_noise": noises[k].frame_noise,
                                       "piv_window": 2 * 0.18 * L0})
    print(f"\nfit (frames) {got}\ndesign, measured noise {want}\ndesign, default {default}"
          f"\ndesign, measured without correlation {independent}"
          f"\ndesign, scalar inflation {scalar}")
    for n in FREE:
        np.testing.assert_allclose(got[n], want[n], rtol=0.25, err_msg=n)
    for other in (default, scalar):
        assert not 0.75 < got["bending_modulus"][0] / other["bending_modulus"] < 1.25
    assert want["bending_modulus"] > 1.1 * independent["bending_modulus"]
    # and the fit recovers the truth within 2.5 of those SEs
    for n, truth in (("bending_modulus", A_TRUE), ("magnetization", M_TRUE)):
        assert abs(np.log(float(fitted.params[n]) / truth)) < 2.5 * got[n][0]


def test_measured_noise_rejects_bad_input(measured):
    data, noises = measured
    avg, stack = data[0]
    with pytest.raises(ValueError, match="frames"):
        inverse.measured_noise(avg)  # the average, not the stack
    with pytest.raises(ValueError, match="mask"):
        inverse.measured_noise(stack, mask=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="noise"):
        inverse.design(FIL0, [Candidate(3.44e-3, 3.0, 11.6e-6, noise=noises[0],
                                        piv_window=1e-5)])


def test_design_command_measures_the_noise_from_an_average_file(measured, tmp_path, capsys):
    """``jaxfil design --noise-from average.h5`` uses the file's frames: the same SEs as the
    design with that file's measured noise for every candidate, and the file says so."""
    import h5py

    from jaxfil.app import cli
    from jaxfil.app._average import write_average

    data, noises = measured
    avg, stack = data[0]
    path = write_average(str(tmp_path / "average_3Hz.h5"),
                         {"average": avg, "average_px": avg, "frames": stack},
                         {"frequency": CONDITIONS[0][1], "length": L0})
    out = str(tmp_path / "design.h5")
    (b0, f0, h0), (b1, f1, h1) = CONDITIONS
    assert cli.main(["design", "--fields", str(b1), "--frequencies", str(f1), "--heights",
                     str(h1), "--base-field", str(b0), "--base-frequency", str(f0),
                     "--base-height", str(h0), "--n-segments", str(N_SEG), "--grid-points", "11",
                     "--frames", str(FRAMES), "--noise-from", path, "--out", out]) == 0
    text = capsys.readouterr().out
    assert "measured noise" in text and "% of the tip speed at 3 Hz" in text
    want = _design_stderr(lambda k: {"noise": noises[0]})
    with h5py.File(out, "r") as f:
        assert bool(f["design/measured_noise"][0])
        got = float(f["design/stderr_added_bending_modulus"][0])
    assert got == pytest.approx(want["bending_modulus"], rel=1e-6)
