"""The jaxfil command line: every subcommand on a small case, TOML configs, one-line user errors."""

import os
import subprocess
import sys

import numpy as np
import pytest
import tifffile

import jaxfil
import piv
from jaxfil.app._shared import json_list
from jaxfil.app.cli import main
from jaxfil.io import read_hdf5

L, A_RADIUS = 72.4e-6, 2.13e-6


@pytest.fixture(scope="module", autouse=True)
def _no_compilation_cache():  # main() would turn on the user's cache for the rest of the suite
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXFIL_NO_CACHE", "1")
        yield


def run(capsys, *argv):
    """Run ``jaxfil argv`` in this process; returns (exit status, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_user_error(code, err, *words):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one clear line ...
    assert "Traceback" not in err  # ... and no traceback
    for w in words:
        assert w in lines[0], lines[0]


# ------------------------------------------------------------------------------------ help
@pytest.mark.parametrize("command, units", [
    ("simulate", ["(Hz)", "(m)", "(T)", "(J m)", "(A m)", "(Pa s)"]),
    ("piv", ["(m per px)", "(s)", "(px)", "(Hz)"]),
    ("average", ["(px)", "(m)"]),
    ("fit", ["(Hz)", "(m)", "(J m)", "(A m)"]),
    ("demo", ["--quick", "--seed", "--out"]),
    ("report", ["DIR"]),
    ("mixing", ["(Hz)", "(m)", "(J m)", "--rotations"]),
])
def test_help_shows_units(capsys, command, units):
    assert main([command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for unit in units:
        assert unit in text, f"{command} --help lacks {unit}"


# -------------------------------------------------------------------------------- simulate
def test_simulate_small_case(tmp_path, capsys):
    out = tmp_path / "sim"
    code, stdout, _ = run(capsys, "simulate", "--frequencies", "1,3", "--heights", "11.6e-6",
                          "--n-segments", "16", "--grid-points", "9", "--out", out)
    assert code == 0, stdout
    groups, params = read_hdf5(out / "simulation.h5", required={"simulation": []})
    assert params["length"] == L and params["bending_modulus"] == 2.7e-21  # Table 1 defaults
    sim = groups["simulation"]
    assert list(sim["attrs"]["frequencies"]) == [1.0, 3.0]
    lags = []
    for name in ("1Hz", "3Hz"):
        case = sim[name]
        nodes = case["nodes"]
        assert nodes.shape == (17, 3) and case["units"]["nodes"] == "m"
        np.testing.assert_allclose(np.linalg.norm(np.diff(nodes, axis=0), axis=1), L / 16,
                                   rtol=1e-9)  # inextensible centre line
        np.testing.assert_allclose(nodes[:, 2], 11.6e-6)  # in the plane z = h
        assert case["u"].shape == (9, 9) and np.all(np.isfinite(case["u"]))
        lags.append(float(case["phase_lag"]))
    assert 0 < lags[0] < lags[1] < np.pi / 2  # the filament lags the field more at higher f
    # The stored grid is the flow at (x, y, h): compare two grid points with the library directly.
    fil = jaxfil.Filament(L, A_RADIUS, 2.7e-21, 3.3e-8, n_segments=16)
    st = jaxfil.steady_state(fil, 3.44e-3, 3.0, 11.6e-6, 1e-3)
    case = sim["3Hz"]
    pts = np.array([[case["x"][1, 7], case["y"][1, 7], 11.6e-6],
                    [case["x"][6, 2], case["y"][6, 2], 11.6e-6]])
    direct = np.asarray(jaxfil.velocity_field(st, pts))
    np.testing.assert_allclose([case["u"][1, 7], case["v"][1, 7], case["w"][6, 2]],
                               [direct[0, 0], direct[0, 1], direct[1, 2]], rtol=1e-8, atol=1e-12)
    for png in ("shapes.png", "flow_1Hz.png", "flow_3Hz.png"):
        assert (out / png).stat().st_size > 1000


def test_simulate_config_file_and_flag_precedence(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text('n_segments = 16\ngrid_points = 5\nno_figures = true\n'
                   '[simulate]\nfrequencies = [2.0]\nheights = [8e-6]\n'
                   '[piv]\npixel_size = 1e-6\n')  # another subcommand's table is ignored
    code, _, err = run(capsys, "simulate", "--config", cfg, "--grid-points", "7", "--out",
                       tmp_path / "s")
    assert code == 0, err
    groups, _ = read_hdf5(tmp_path / "s" / "simulation.h5")
    sim = groups["simulation"]
    assert list(sim["attrs"]["frequencies"]) == [2.0]
    assert sim["2Hz"]["nodes"].shape == (17, 3)  # n_segments from the file
    assert sim["2Hz"]["u"].shape == (7, 7)  # the flag wins over the file's grid_points
    assert not (tmp_path / "s" / "shapes.png").exists()


# ---------------------------------------------------------------------------------- mixing
# slow (50 s, the suite's budget): the mixing functions are tested in test_mixing.py and the
# demo runs the fitted-flux stage through the CLI (test_demo.py)
@pytest.mark.slow
def test_mixing_compares_the_bent_filament_with_a_rod(tmp_path, capsys):
    """`jaxfil mixing` on a small case: the bent filament pumps upward, more at the higher
    frequency, the straight rod (the filament 1e5 times stiffer) does not; above step-out there
    is no steady state (NaN, not a crash). No tracers here
    (their compilation alone is ~14 s; tracer_mixing has its own slow test)."""
    out = tmp_path / "mix"
    code, stdout, err = run(capsys, "mixing", "--frequencies", "2,6,14", "--n-segments", "16",
                            "--bending-moduli", "1e-20", "--tracers", "0", "--grid-points", "7",
                            "--out", out)
    assert code == 0, err
    groups, params = read_hdf5(out / "mixing.h5", required={"mixing": ["frequencies"]})
    mix = groups["mixing"]
    assert json_list(mix["attrs"]["cases"]) == ["filament", "A0", "rod"]
    fil, rod = mix["filament"], mix["rod"]
    assert list(fil["converged"]) == [True, True, False]  # 14 Hz is above step-out
    q = fil["axial_flux"]
    assert fil["units"]["axial_flux"] == "m^3/s" and np.isnan(q[2])
    assert 0 < q[0] < q[1]
    assert np.all(np.abs(rod["axial_flux"][:2]) < 1e-3 * q[1])
    assert np.all(fil["peak_inflow"][:2] > 0) and fil["inflow"].shape == (3, 16)
    assert np.all(np.isnan(fil["lifted_fraction"]))  # no tracers asked for
    assert "max axial flux" in stdout and "steps out above 6 Hz" in stdout
    for png in ("mixing_flux.png", "mixing_streamlines.png"):
        assert (out / png).stat().st_size > 1000


# ------------------------------------------------------------------ piv -> average -> fit
H_TRUE = 8.0e-6
PIXEL, F_HZ = 0.65e-6, 2.0


@pytest.fixture(scope="module")
def rod_images(tmp_path_factory):
    """A short synthetic µPIV sequence of a straight rod (known height) as a TIFF file."""
    folder = tmp_path_factory.mktemp("rod")
    omega = 2 * np.pi * F_HZ
    nodes = np.column_stack([np.linspace(-L / 2, L / 2, 41), np.zeros(41)])

    def rod(q):
        return np.asarray(jaxfil.rod_velocity(q, H_TRUE, omega, A_RADIUS, L))

    dt = 2.5 * PIXEL / (omega * L / 2)
    seq = piv.rotating_sequence(rod, nodes, F_HZ, 6.1, 8, shape=(192, 192), pixel_size=PIXEL,
                                dt=dt, drift=(0.2, -0.1), focal_plane=H_TRUE, depth=2e-6,
                                depth_of_field=2e-6, bead_radius=A_RADIUS / PIXEL, seed=3)
    path = folder / "rod.tif"
    tifffile.imwrite(path, np.rint(seq.frames.reshape(-1, 192, 192) * 4095).astype(np.uint16))
    return folder, path, dt, seq


def test_piv_average_fit_report_chain(rod_images, capsys):
    folder, tif, dt, seq = rod_images
    piv_h5, avg_h5, fit_h5 = folder / "piv.h5", folder / "average_2Hz.h5", folder / "fit.h5"
    code, out, err = run(capsys, "piv", tif, "--pixel-size", PIXEL, "--dt", dt, "--frame-rate",
                         6.1, "--frequency", F_HZ, "--polarity", "bright", "--out", piv_h5)
    assert code == 0, err
    groups, params = read_hdf5(piv_h5, required={"piv": [], "geometry": ["angles", "centres"]})
    assert not groups["geometry"]["flagged"].any()  # every frame used, none dropped
    assert groups["geometry"]["centrelines"].shape == (8, 51, 2)
    assert params["pixel_size"] == PIXEL and params["view"] == "below"
    err_deg = np.abs((groups["geometry"]["angles"] - seq.angles + 90) % 180 - 90)
    assert err_deg.max() < 0.5  # the rod's angle in every frame
    assert np.abs(groups["geometry"]["centres"] - seq.centres).max() < 0.5  # px, with drift
    fields = piv.load(piv_h5, group="piv")
    assert len(fields) == 8 and fields[0].unit == "px"

    code, out, err = run(capsys, "average", piv_h5, "--out", avg_h5)
    assert code == 0, err
    avg = piv.load(avg_h5, group="average")
    assert avg.unit == "m" and avg.stderr is not None
    # Co-rotating frame: on the +y axis the rod drives the fluid towards -x (counter-clockwise
    # rotation seen from +z), on the +x axis towards +y.
    mid = avg.shape[0] // 2
    right = np.nanmean(avg.v[mid, avg.x[mid] > L / 2 + 5e-6])
    above = np.nanmean(avg.u[avg.y[:, mid] > 10e-6, mid])
    assert right > 0 and above < 0
    groups, _ = read_hdf5(avg_h5, required={"integrals": ["radii", "circulation", "flux"],
                                            "shape": ["points", "stderr"]})
    assert np.all(groups["integrals"]["circulation"] > 0)  # counter-clockwise flow
    ends = groups["shape"]["points"][[0, -1], 0]  # the measured rod, tip at -x to tip at +x, m
    np.testing.assert_allclose(ends, [-L / 2, L / 2], atol=2 * PIXEL)

    code, out, err = run(capsys, "fit", avg_h5, "--height-only", "--out", fit_h5)
    assert code == 0, err
    groups, _ = read_hdf5(fit_h5, required={"fit": ["frequencies", "height"]})
    h = float(groups["fit"]["height"]["2Hz"]["params"]["height"])
    se = float(groups["fit"]["height"]["2Hz"]["stderr"]["height"])
    assert 0 < se < 0.3 * H_TRUE
    assert abs(h - H_TRUE) < max(3 * se, 0.1 * H_TRUE), (h, se)  # the straight-rod truth

    code, out, err = run(capsys, "report", folder)
    assert code == 0, err
    summary = (folder / "summary.md").read_text()
    assert "height fit" in summary and "2 Hz" in summary
    for png in ("fields_measured.png", "height_fit_2Hz.png", "height_vs_frequency.png",
                "line_integrals.png"):
        assert (folder / png).stat().st_size > 1000, png


def test_piv_takes_vectors_from_pivlab_exports(rod_images, tmp_path, capsys):
    folder, tif, dt, seq = rod_images
    frames = piv.read_images(str(tif)).reshape(-1, 2, 192, 192)
    exported = []
    for k, (a, b) in enumerate(frames[:8]):
        f = piv.correlate(a, b, window=32, step=16)
        exported.append(f)
        rows = ["PIVlab by W.Th. & E.J.S.", "FRAME: 1",
                "x [px],y [px],u [px/frame],v [px/frame],vector type [-]"]
        for j in range(f.x.shape[1]):  # y varies fastest, MATLAB's 1-based pixels
            for i in range(f.x.shape[0]):
                rows.append(f"{f.x[i, j] + 1},{f.y[i, j] + 1},{f.u[i, j]},{f.v[i, j]},1")
        (tmp_path / f"PIVlab_{k:04d}.txt").write_text("\n".join(rows) + "\n")
    out = tmp_path / "piv.h5"
    code, _, err = run(capsys, "piv", tif, "--pixel-size", PIXEL, "--dt", dt, "--vectors",
                       str(tmp_path / "PIVlab_*.txt"), "--out", out)
    assert code == 0, err
    fields = piv.load(out, group="piv")
    for mine, theirs in zip(fields, exported):
        np.testing.assert_allclose(mine.x, theirs.x)  # back on our 0-based pixel centres
        np.testing.assert_allclose(mine.u, theirs.u)
    code, _, err = run(capsys, "piv", tif, "--pixel-size", PIXEL, "--dt", dt, "--vectors",
                       str(tmp_path / "PIVlab_000[0-3].txt"), "--out", out)
    assert_user_error(code, err, "4 fields for 8 double frames")


# ------------------------------------------------------------------------------ user errors
def test_user_errors_one_line_exit_2(tmp_path, capsys, rod_images):
    folder, tif, dt, _ = rod_images
    code, _, err = run(capsys, "piv", tmp_path / "missing.tif", "--pixel-size", 1e-6, "--dt",
                       1e-3)
    assert_user_error(code, err, "no such image file")
    code, _, err = run(capsys, "piv", tif, "--dt", 1e-3)
    assert_user_error(code, err, "--pixel-size is required")
    code, _, err = run(capsys, "piv", tif, "--pixel-size", 0.65, "--dt", 1e-3)
    assert_user_error(code, err, "metres")
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"this is not a TIFF file")
    code, _, err = run(capsys, "piv", bad, "--pixel-size", 1e-6, "--dt", 1e-3)
    assert_user_error(code, err, "cannot read image")
    code, _, err = run(capsys, "simulate", "--heights", "1e-6", "--out", tmp_path / "x")
    assert_user_error(code, err, "must exceed the radius")
    code, _, err = run(capsys, "simulate", "--frequencies", "60", "--heights", "11.6e-6",
                       "--n-segments", "16", "--out", tmp_path / "x")
    assert_user_error(code, err, "step-out")
    code, _, err = run(capsys, "simulate", "--viscosity", "-1")
    assert_user_error(code, err, "--viscosity must be positive")
    code, _, err = run(capsys, "simulate", "--frequencies", "abc")
    assert_user_error(code, err, "not a number")
    code, _, err = run(capsys, "simulate", "--no-such-option")
    assert_user_error(code, err, "unrecognized arguments")
    # wrong kind of file: an image where an HDF5 result is expected, a piv file as an average
    code, _, err = run(capsys, "average", tif)
    assert_user_error(code, err, "not an HDF5 file")
    code, _, err = run(capsys, "fit", tmp_path / "nothing.h5")
    assert_user_error(code, err, "no such result file")
    code, _, err = run(capsys, "report", tmp_path / "empty")
    assert_user_error(code, err, "no such folder")
    cfg = tmp_path / "bad.toml"
    cfg.write_text("pixel_sise = 1e-6\n")
    code, _, err = run(capsys, "piv", tif, "--config", cfg)
    assert_user_error(code, err, "unknown option", "pixel_sise")
    cfg.write_text("pixel_size = \n")
    code, _, err = run(capsys, "piv", tif, "--config", cfg)
    assert_user_error(code, err, "not valid TOML")
    cfg.write_text('pixel_size = "small"\n')
    code, _, err = run(capsys, "piv", tif, "--config", cfg)
    assert_user_error(code, err, "pixel_size")


def test_console_script_user_error_has_no_traceback(tmp_path):
    env = dict(os.environ)
    env.pop("JAXFIL_DEBUG", None)
    proc = subprocess.run([sys.executable, "-m", "jaxfil.app.cli", "average",
                           str(tmp_path / "no.h5")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"jaxfil average: error: no such result file: {tmp_path / 'no.h5'}"]


def test_classic_emitters_chosen_before_the_backend_only(monkeypatch):
    """The command line asks XLA:CPU for its classic emitters (faster compiles of the fits,
    README speed section) only where the user has not chosen and the backend has not started."""
    from jax._src import xla_bridge

    from jaxfil.app import cli

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert cli._prefer_classic_cpu_emitters(env)
    assert env["XLA_FLAGS"] == "--xla_dump_to=/tmp/x " + cli.CLASSIC_EMITTERS_FLAG
    env = {}
    assert cli._prefer_classic_cpu_emitters(env) and env["XLA_FLAGS"] == cli.CLASSIC_EMITTERS_FLAG
    for env in ({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, {"JAXFIL_XLA_DEFAULTS": "1"}):
        before = dict(env)
        assert not cli._prefer_classic_cpu_emitters(env) and env == before
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    env = {}
    assert not cli._prefer_classic_cpu_emitters(env) and env == {}
