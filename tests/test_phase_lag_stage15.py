"""The phase lag through the stages (issue 15, item 1 in the application): the average stage
computes it from the frame angles and the recorded field phase and writes it into the average
file (``/phase_lag``), ``jaxfil average --field-phase / --start-phase`` pass the recording in,
and ``jaxfil fit`` reads it back and hands it to the joint fit (``--no-phase-lag``: not).

Synthetic sequences of a filament turning at f with a known lag behind the field, in both
views and both senses of rotation; the PIV fields are zeros on a small grid (the lag does not
depend on them), so nothing here compiles a model.
"""

import numpy as np
import pytest

import piv
from jaxfil.app import _fit as fitmod
from jaxfil.app import cli
from jaxfil.app._average import average_stage, write_average
from jaxfil.app._fit import read_phase_lag
from jaxfil.app._piv import write_piv
from jaxfil.app._shared import PivSettings

N_FRAMES, FRAME_RATE, LAG = 12, 6.1, 0.45  # frames, Hz, rad
PIXEL, DT = 0.65e-6, 3e-3
SETTINGS = PivSettings(grid=8.0, radius=6.0)


def _sequence(frequency, view, seed=0, angle_noise=0.05):
    """Image angles (deg), centres (px), times (s) and the field phase (rad, physical) of a
    filament turning at ``frequency`` LAG behind the field (in the field's sense of rotation);
    zero PIV fields."""
    rng = np.random.default_rng(seed)
    times = np.arange(N_FRAMES) / FRAME_RATE
    field_phase = 0.3 + 2 * np.pi * frequency * times
    jitter = np.deg2rad(angle_noise) * rng.normal(size=N_FRAMES)
    physical = field_phase - np.sign(frequency) * LAG + jitter
    image = np.rad2deg(physical if view == "below" else -physical) % 180.0
    xs = np.arange(8.0, 57.0, 8.0)
    gx, gy = np.meshgrid(xs, xs)
    fields = [piv.VectorField(x=gx, y=gy, u=np.zeros_like(gx), v=np.zeros_like(gx), unit="px")
              for _ in range(N_FRAMES)]
    centres = np.full((N_FRAMES, 2), 32.0)
    return fields, image, centres, times, field_phase


def _average(frequency, view, **phase):
    fields, image, centres, times, _ = _sequence(frequency, view)
    return average_stage(fields, image, centres, pixel_size=PIXEL, dt=DT, view=view,
                         frequency=frequency, settings=SETTINGS, extent=16.0, **phase)


@pytest.mark.parametrize("view", ["below", "above"])
@pytest.mark.parametrize("frequency", [3.0, -2.0])
def test_average_stage_measures_the_lag_for_both_senses_and_views(view, frequency, tmp_path):
    """The lag of the sequence (LAG for a counter-clockwise field, the sign convention of
    SteadyState.phase_lag: -LAG trails a clockwise one) within 3 SE, per frame or from a start
    phase; the file holds it and read_phase_lag gives it back; the accuracy adds in quadrature."""
    _, _, _, times, field_phase = _sequence(frequency, view)
    expected = np.sign(frequency) * LAG  # field minus filament, counter-clockwise positive
    per_frame = _average(frequency, view, field_phase=field_phase)["phase_lag"]
    clock = _average(frequency, view, start_phase=0.3, times=times)["phase_lag"]
    for lag in (per_frame, clock):
        assert lag.n_frames == N_FRAMES
        assert 0 < lag.stderr < np.deg2rad(0.1)
        assert abs(lag.value - expected) < 3 * lag.stderr
    assert clock.value == pytest.approx(per_frame.value, abs=1e-12)
    accurate = _average(frequency, view, field_phase=field_phase, angle_accuracy=0.25)
    assert accurate["phase_lag"].stderr == pytest.approx(
        np.hypot(per_frame.stderr, np.deg2rad(0.25)), rel=1e-12)

    path = write_average(str(tmp_path / "average.h5"), accurate, {"frequency": frequency})
    back = read_phase_lag(path)
    assert back.value == pytest.approx(accurate["phase_lag"].value, abs=1e-15)
    assert back.stderr == pytest.approx(accurate["phase_lag"].stderr, abs=1e-15)
    np.testing.assert_allclose(back.per_frame, accurate["phase_lag"].per_frame, atol=1e-15)
    assert back.n_frames == N_FRAMES
    # without a recorded field phase there is no lag, in the result or the file
    plain = _average(frequency, view)
    assert "phase_lag" not in plain
    assert read_phase_lag(write_average(str(tmp_path / "plain.h5"), plain,
                                        {"frequency": frequency})) is None


def _piv_file(path, frequency, view):
    fields, image, centres, times, field_phase = _sequence(frequency, view)
    write_piv(str(path), {"fields": fields, "angles": image, "centres": centres,
                          "times": times, "frame_index": np.arange(N_FRAMES)},
              {"pixel_size": PIXEL, "dt": DT, "view": view, "frequency": frequency,
               "frame_rate": FRAME_RATE})
    return field_phase


GRID = ("--grid", "8", "--radius", "6", "--radii", "8e-6")  # the small synthetic grid


class _Captured(Exception):
    pass


def test_average_and_fit_commands_pass_the_lag_on(tmp_path, monkeypatch, capsys):
    """``jaxfil average --field-phase FILE`` and ``--start-phase`` write the lag; ``jaxfil
    fit`` gives the joint fit one lag per file (None for a file without), none with
    ``--no-phase-lag``; a field-phase file of the wrong length is a one-line user error."""
    phase = _piv_file(tmp_path / "piv.h5", 3.0, "above")
    np.savetxt(tmp_path / "phase.txt", phase)
    with_lag = str(tmp_path / "avg_lag.h5")
    assert cli.main(["average", str(tmp_path / "piv.h5"), *GRID,
                     "--field-phase", str(tmp_path / "phase.txt"), "--out", with_lag]) == 0
    assert "phase lag" in capsys.readouterr().out
    clock = str(tmp_path / "avg_clock.h5")
    assert cli.main(["average", str(tmp_path / "piv.h5"), *GRID,
                     "--start-phase", "0.3", "--out", clock]) == 0
    plain = str(tmp_path / "avg_plain.h5")
    assert cli.main(["average", str(tmp_path / "piv.h5"), *GRID,
                     "--out", plain]) == 0
    lag, lag_clock = read_phase_lag(with_lag), read_phase_lag(clock)
    assert abs(lag.value - LAG) < 3 * lag.stderr
    assert lag_clock.value == pytest.approx(lag.value, abs=1e-12)
    assert read_phase_lag(plain) is None

    np.savetxt(tmp_path / "short.txt", phase[:5])
    assert cli.main(["average", str(tmp_path / "piv.h5"), "--field-phase",
                     str(tmp_path / "short.txt"), "--out", str(tmp_path / "x.h5")]) == 2
    assert "--field-phase has 5 values" in capsys.readouterr().err

    seen = []

    def fake_fit_stage(averages, frequencies, **kwargs):
        seen.append(kwargs["phase_lags"])
        raise _Captured

    monkeypatch.setattr(fitmod, "fit_stage", fake_fit_stage)
    for flags in ([], ["--no-phase-lag"]):
        with pytest.raises(_Captured):
            cli.main(["fit", with_lag, plain, "--near-filament", "0", *flags])
    assert seen[0][0].value == pytest.approx(lag.value) and seen[0][1] is None
    assert seen[1] == [None, None]
