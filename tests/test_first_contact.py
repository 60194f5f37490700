"""First contact: the mistakes a new user makes, each answered by a message that says what is wrong
and what to do (unit slips, swapped arguments, shapes, a field in pixels where metres are needed).
Every check here fires before any solve, so the file runs in seconds."""

import numpy as np
import pytest
import tifffile

import inverse
import jaxfil
import piv
from jaxfil.app.cli import main

L, A_RAD, BEND, MAG = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, H, ETA = 3.44e-3, 11.6e-6, 1e-3
IMG = np.random.default_rng(0).random((64, 64))


@pytest.fixture(scope="module")
def fil():
    return jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=16)


def _grid_field(unit="m", **extra):
    g = np.linspace(-40e-6, 40e-6, 9) if unit == "m" else np.arange(9.0) * 16
    x, y = np.meshgrid(g, g)
    return piv.VectorField(x=x, y=y, u=np.zeros((9, 9)), v=np.zeros((9, 9)), unit=unit, **extra)


# --- the model: units and geometry -------------------------------------------------------------


@pytest.mark.parametrize("args, match", [
    (dict(length=72.4, radius=2.13), r"length=72.4 m is implausible.*metres.*72.4e-6"),
    (dict(length=72.4e-6, radius=2.13), r"radius=2.13 m is implausible.*metres"),
    (dict(length=72.4e-6, radius=50e-6), r"radius \(5e-05 m\) must be much smaller than its "
                                          r"length \(7.24e-05 m\)"),
    (dict(length=72.4e-6, radius=2.13e-6, n_segments=1), r"n_segments must be an integer >= 2"),
    (dict(length=72.4e-6, radius=-2.13e-6), r"radius must be positive and finite \(m\)"),
])
def test_filament_in_micrometres_or_impossible(args, match):
    with pytest.raises(ValueError, match=match):
        jaxfil.Filament(bending_modulus=BEND, magnetization=MAG, **args)


def test_height_in_micrometres(fil):
    for solve in (jaxfil.steady_state, jaxfil.simulate):
        with pytest.raises(ValueError, match=r"height=11.6 m is implausible.*11.6e-6 m"):
            solve(fil, FIELD, 3.0, 11.6, ETA)


def test_field_in_millitesla(fil):
    for solve in (jaxfil.steady_state, jaxfil.simulate):
        with pytest.raises(ValueError, match=r"field=3.44 T is implausible.*3.44e-3 T"):
            solve(fil, 3.44, 3.0, H, ETA)


def test_height_below_the_radius(fil):
    with pytest.raises(ValueError, match=r"height must exceed the radius.*wall"):
        jaxfil.steady_state(fil, FIELD, 3.0, 1e-6, ETA)
    with pytest.raises(ValueError, match=r"height must exceed the radius.*in metres"):
        jaxfil.drag_coefficients(L, A_RAD, 1e-6, ETA)


def test_negative_viscosity(fil):
    with pytest.raises(ValueError, match=r"viscosity must be positive"):
        jaxfil.steady_state(fil, FIELD, 3.0, H, -ETA)
    with pytest.raises(ValueError, match=r"viscosity must be positive and finite \(Pa s"):
        jaxfil.drag_coefficients(L, A_RAD, H, -ETA)


def test_static_field(fil):
    """Frequency 0 has no co-rotating state (it used to say 'probably above step-out')."""
    with pytest.raises(ValueError, match=r"frequency must be finite and non-zero.*simulate"):
        jaxfil.steady_state(fil, FIELD, 0.0, H, ETA)
    with pytest.raises(ValueError, match=r"give t1 explicitly for a static field"):
        jaxfil.simulate(fil, FIELD, 0.0, H, ETA)


def test_a_rod_that_is_not_slender():
    with pytest.raises(ValueError, match=r"not slender enough.*length >> radius"):
        jaxfil.drag_coefficients(1.5 * A_RAD, A_RAD, H, ETA)


# --- fields and fits ---------------------------------------------------------------------------


def test_one_standard_error_per_vector(fil):
    """One SE per vector (the shape of u) is rejected when the field is built, naming the
    expected shape, before fit_height or fit could fail on a reshape."""
    se = np.full((9, 9), 1e-7)
    match = r"stderr must have shape \(2, \*u.shape\) = \(2, 9, 9\).*np.stack\(\[s, s\]\)"
    with pytest.raises(ValueError, match=match):
        inverse.fit_height(_grid_field(stderr=se), length=L, radius=A_RAD, omega=18.8)
    with pytest.raises(ValueError, match=match):
        inverse.fit([_grid_field(stderr=se)], fil, frequencies=[3.0])
    with pytest.raises(ValueError, match=match):
        _grid_field().replace(stderr=se)
    with pytest.raises(ValueError, match=r"count must have the shape of u, \(9, 9\)"):
        _grid_field(count=np.ones(9))
    assert _grid_field(stderr=np.stack([se, se])).stderr.shape == (2, 9, 9)


def test_a_field_in_pixels_where_metres_are_needed(fil):
    px = _grid_field(unit="px")
    with pytest.raises(ValueError, match=r"unit 'px'.*metres.*piv.to_physical"):
        inverse.fit_height(px, length=L, radius=A_RAD, omega=18.8)
    with pytest.raises(ValueError, match=r"unit 'px'.*metres.*piv.to_physical"):
        inverse.fit([px], fil, frequencies=[3.0])


def test_to_physical_units():
    with pytest.raises(ValueError, match=r"needs a field in pixels"):
        piv.to_physical(_grid_field(unit="m"), pixel_size=1e-6, dt=0.01)
    with pytest.raises(ValueError, match=r"pixel_size=0.5 m per pixel is implausible.*0.5e-6"):
        piv.to_physical(_grid_field(unit="px"), pixel_size=0.5, dt=0.01)
    with pytest.raises(ValueError, match=r"dt must be a positive number \(seconds"):
        piv.to_physical(_grid_field(unit="px"), pixel_size=1e-6, dt=-0.01)


def test_fit_height_without_rotation():
    with pytest.raises(ValueError, match=r"omega must be a non-zero angular velocity \(rad/s\)"):
        inverse.fit_height(_grid_field(), length=L, radius=A_RAD, omega=0.0)


# --- images ------------------------------------------------------------------------------------


@pytest.mark.parametrize("frame_a, frame_b, kwargs, match", [
    (IMG, IMG, dict(window=128, step=16), r"window \(128 px\) is larger than the image"),
    (IMG, IMG, dict(window=16, step=32), r"step \(32 px\) must not exceed window \(16 px\).*"
                                         r"window=32, step=16"),
    (IMG, IMG[:32], dict(window=16, step=8), r"frame_a and frame_b must have the same shape"),
    (np.where(IMG > 0.99, np.nan, IMG), IMG, dict(window=16, step=8),
     r"frame_a contains \d+ NaN or infinite pixels"),
    (np.stack([IMG] * 3, -1), IMG, dict(window=16, step=8), r"colour image.*grey"),
])
def test_correlate_inputs(frame_a, frame_b, kwargs, match):
    with pytest.raises(ValueError, match=match):
        piv.correlate(frame_a, frame_b, **kwargs)


# --- the command line inherits the checks (one line, exit status 2) ----------------------------


def _user_error(capsys, *argv):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_cli_units(tmp_path, capsys):
    err = _user_error(capsys, "simulate", "--length", "72.4", "--radius", "2.13", "--frequencies",
                      "3", "--heights", "11.6", "--n-segments", "16", "--out", tmp_path / "a")
    assert "length=72.4 m is implausible" in err and "metres" in err
    err = _user_error(capsys, "simulate", "--frequencies", "3", "--heights", "11.6",
                      "--n-segments", "16", "--out", tmp_path / "b")
    assert "height=11.6 m is implausible" in err
    err = _user_error(capsys, "simulate", "--field", "3.44", "--frequencies", "3", "--heights",
                      "11.6e-6", "--n-segments", "16", "--out", tmp_path / "c")
    assert "field=3.44 T is implausible" in err


def test_cli_odd_number_of_frames(tmp_path, capsys):
    for k in range(3):
        tifffile.imwrite(tmp_path / f"f{k}.tif", (IMG * 255).astype(np.uint8))
    err = _user_error(capsys, "piv", tmp_path / "f*.tif", "--pixel-size", "0.65e-6", "--dt",
                      "0.01", "--out", tmp_path / "out")
    assert "even number of frames" in err and "got 3" in err
