"""piv.io: image stacks, PIVlab and OpenPIV exports, HDF5 result files."""

import numpy as np
import pytest
import tifffile

import piv
from jaxfil.io import SchemaError
from piv import FLAG_INVALID, FLAG_MASKED, FLAG_REPLACED, FLAG_VALID


def _field(ny=4, nx=5, unit="px", **extra):
    x, y = np.meshgrid(16.0 + 16 * np.arange(nx), 16.0 + 16 * np.arange(ny))
    u = 0.1 * x + 0.01 * y
    v = -0.05 * y + 0.3
    return piv.VectorField(x=x, y=y, u=u, v=v, unit=unit, **extra)


# ------------------------------------------------------------------------------------------
# images
# ------------------------------------------------------------------------------------------


def test_read_images_tiff_png_bmp(tmp_path):
    rng = np.random.default_rng(0)
    stack = rng.integers(0, 4096, (3, 20, 30)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "stack.tif", stack, photometric="minisblack")
    out = piv.read_images(tmp_path / "stack.tif")
    assert out.dtype == np.float64 and out.shape == (3, 20, 30)
    np.testing.assert_array_equal(out, stack)
    # a double-frame TIFF written page by page
    with tifffile.TiffWriter(tmp_path / "double.tiff") as tw:
        tw.write(stack[0])
        tw.write(stack[1])
    np.testing.assert_array_equal(piv.read_images(tmp_path / "double.tiff"), stack[:2])
    # an RGB TIFF becomes grey
    rgbt = rng.integers(0, 256, (20, 30, 3)).astype(np.uint8)
    tifffile.imwrite(tmp_path / "rgb.tif", rgbt, photometric="rgb")
    np.testing.assert_allclose(piv.read_images(tmp_path / "rgb.tif")[0],
                               rgbt @ np.array([0.2125, 0.7154, 0.0721]))
    # PNG (RGB -> grey, intensities keep their scale) and BMP via skimage.io
    from skimage import io as skio

    rgb = rng.integers(0, 256, (20, 30, 3)).astype(np.uint8)
    skio.imsave(tmp_path / "c.png", rgb, check_contrast=False)
    grey = piv.read_images(tmp_path / "c.png")
    np.testing.assert_allclose(grey[0], rgb @ np.array([0.2125, 0.7154, 0.0721]))
    g8 = rng.integers(0, 256, (20, 30)).astype(np.uint8)
    skio.imsave(tmp_path / "frame_1.bmp", g8, check_contrast=False)
    skio.imsave(tmp_path / "frame_2.bmp", g8[::-1], check_contrast=False)
    both = piv.read_images(str(tmp_path / "frame_*.bmp"))
    np.testing.assert_array_equal(both, np.stack([g8, g8[::-1]]))
    # list of files, mixed formats
    assert piv.read_images([tmp_path / "frame_1.bmp", tmp_path / "stack.tif"]).shape == (4, 20, 30)


def test_read_images_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such image"):
        piv.read_images(tmp_path / "missing.tif")
    with pytest.raises(FileNotFoundError, match="no image files match"):
        piv.read_images(str(tmp_path / "*.png"))
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match="cannot read image"):
        piv.read_images(tmp_path / "junk.png")
    tifffile.imwrite(tmp_path / "a.tif", np.zeros((8, 8), np.uint8))
    tifffile.imwrite(tmp_path / "b.tif", np.zeros((8, 9), np.uint8))
    with pytest.raises(ValueError, match="differ in shape"):
        piv.read_images([tmp_path / "a.tif", tmp_path / "b.tif"])


# ------------------------------------------------------------------------------------------
# PIVlab
# ------------------------------------------------------------------------------------------


def _write_pivlab(path, field, types, units=("px", "px/frame")):
    """PIVlab ASCII export: 3 header lines, y varying fastest (column-major over the grid)."""
    lines = ["PIVlab by W.Th. & E.J.S., ASCII chart output - 01-Jan-2024",
             "FRAME: 1, filenames: a.tif & b.tif, conversion factor xy (px -> m): 1, "
             "conversion factor uv (px/frame -> m/s): 1",
             f"x [{units[0]}],y [{units[0]}],u [{units[1]}],v [{units[1]}],vector type [-],"
             f"vorticity [1/frame],magnitude [{units[1]}]"]
    ny, nx = field.shape
    for j in range(nx):
        for i in range(ny):
            vals = [field.x[i, j], field.y[i, j], field.u[i, j], field.v[i, j], types[i, j], 0.0,
                    np.hypot(field.u[i, j], field.v[i, j])]
            lines.append(",".join("NaN" if np.isnan(val) else repr(float(val)) for val in vals))
    path.write_text("\n".join(lines) + "\n")


def test_read_pivlab_ascii_round_trip(tmp_path):
    f = _field(ny=4, nx=6)
    u = f.u.copy()
    v = f.v.copy()
    types = np.ones(f.shape, int)
    types[1, 2] = 0  # masked
    types[2, 4] = 2  # interpolated
    u[1, 2] = v[1, 2] = np.nan
    f = f.replace(u=u, v=v)
    _write_pivlab(tmp_path / "PIVlab_0001.txt", f, types)
    g = piv.read_pivlab(tmp_path / "PIVlab_0001.txt")
    assert g.shape == (4, 6) and g.unit == "px"  # (ny, nx): transposed from the y-fastest rows
    np.testing.assert_array_equal(g.x, f.x)
    np.testing.assert_array_equal(g.y, f.y)
    np.testing.assert_allclose(g.u, f.u)
    np.testing.assert_allclose(g.v, f.v)
    assert g.flags[1, 2] == FLAG_MASKED and g.flags[2, 4] == FLAG_REPLACED
    assert np.sum(g.flags == FLAG_VALID) == f.u.size - 2
    # calibrated export: metres
    _write_pivlab(tmp_path / "m.txt", _field(), np.ones((4, 5)), units=("m", "m/s"))
    assert piv.read_pivlab(tmp_path / "m.txt").unit == "m"


def test_read_pivlab_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        piv.read_pivlab(tmp_path / "none.txt")
    (tmp_path / "bad.txt").write_text("a\nb\nfoo,bar\n1,2\n")
    with pytest.raises(ValueError, match="third line"):
        piv.read_pivlab(tmp_path / "bad.txt")
    (tmp_path / "holes.txt").write_text("a\nb\nx [px],y [px],u [px/frame],v [px/frame]\n"
                                        "1,1,0,0\n1,2,0,0\n2,1,0,0\n")
    with pytest.raises(ValueError, match="rectangular grid"):
        piv.read_pivlab(tmp_path / "holes.txt")


def test_read_pivlab_mat(tmp_path):
    from scipy.io import savemat

    f1, f2 = _field(), _field()
    f2 = f2.replace(u=2 * f2.u)
    def cell(arrays):  # a MATLAB cell array (n x 1) of matrices
        out = np.empty((len(arrays), 1), dtype=object)
        for k, arr in enumerate(arrays):
            out[k, 0] = arr
        return out

    types = np.ones(f1.shape)
    types[0, 0] = 0
    savemat(tmp_path / "session.mat", {
        "x": cell([f1.x, f2.x]), "y": cell([f1.y, f2.y]),
        "u_original": cell([f1.u, f2.u]), "v_original": cell([f1.v, f2.v]),
        "typevector_original": cell([types, types]),
        "u_filtered": cell([f1.u, f2.u]), "v_filtered": cell([f1.v, f2.v]),
        "typevector_filtered": cell([types, 2 * types]),
    })
    out = piv.read_pivlab(tmp_path / "session.mat")
    assert isinstance(out, list) and len(out) == 2
    np.testing.assert_allclose(out[1].u, f2.u)
    np.testing.assert_allclose(out[0].x, f1.x)
    assert out[0].flags[0, 0] == FLAG_MASKED and out[0].flags[1, 1] == FLAG_VALID
    assert out[1].flags[1, 1] == FLAG_REPLACED
    savemat(tmp_path / "other.mat", {"a": np.zeros(3)})
    with pytest.raises(ValueError, match="not a PIVlab MAT export"):
        piv.read_pivlab(tmp_path / "other.mat")


# A MATLAB v7.3 writer in the layout MATLAB uses (not a library API: there is no well-kept writer
# of it in Python), to test the reader against files like a real PIVlab export: an HDF5 file
# behind a 512-byte text header, one dataset per variable with a MATLAB_class attribute, numeric
# arrays stored transposed (MATLAB is column-major), char as uint16 codes, cell arrays as arrays
# of object references to datasets in the group '#refs#', empty arrays as their dimensions with
# MATLAB_empty = 1.
def _write_mat73(path, variables):
    import h5py

    with h5py.File(path, "w", userblock_size=512) as fh:
        refs = fh.create_group("#refs#")
        counter = iter(range(10**6))

        def put(group, name, value):
            if isinstance(value, str):
                ds = group.create_dataset(name, data=np.array([[ord(c)] for c in value],
                                                              dtype=np.uint16))
                ds.attrs["MATLAB_class"] = np.bytes_("char")
                return ds
            value = np.asarray(value)
            if value.dtype == object:
                ref = np.empty(value.shape[::-1], dtype=h5py.ref_dtype)
                for idx in np.ndindex(value.shape):
                    ref[idx[::-1]] = put(refs, f"r{next(counter)}", value[idx]).ref
                ds = group.create_dataset(name, data=ref)
                ds.attrs["MATLAB_class"] = np.bytes_("cell")
                return ds
            if value.size == 0:
                ds = group.create_dataset(name, data=np.array(value.shape, dtype=np.uint64))
                ds.attrs["MATLAB_class"] = np.bytes_("double")
                ds.attrs["MATLAB_empty"] = np.uint8(1)
                return ds
            ds = group.create_dataset(name, data=np.atleast_2d(value.astype(float)).T)
            ds.attrs["MATLAB_class"] = np.bytes_("double")
            return ds

        for name, value in variables.items():
            put(fh, name, value)
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Dec 17 05:00:00 2026 HDF5"
    with open(path, "r+b") as fh:
        fh.write(header.ljust(116) + b"\0" * 8 + b"\x00\x02IM")


def _cell(arrays, shape=None):
    """A MATLAB cell array of matrices, (n x 1) unless ``shape`` is given."""
    out = np.empty((len(arrays), 1) if shape is None else shape, dtype=object)
    for k, arr in enumerate(arrays):
        out.flat[k] = arr
    return out


def _pivlab_variables():
    """A two-frame PIVlab export, calibrated, and a session holding the same frames in px."""
    f1, f2 = _field(), _field()
    f2 = f2.replace(u=2 * f2.u)
    types = np.ones(f1.shape)
    types[0, 0] = 0
    types2 = types.copy()
    types2[1, 1] = 2
    calxy, calu = 1e-6, 1e-6 / 0.01  # 1 µm per px, 10 ms between frames
    export = {
        "x": _cell([f1.x * calxy, f2.x * calxy]), "y": _cell([f1.y * calxy, f2.y * calxy]),
        "u_original": _cell([f1.u * calu, f2.u * calu]),
        "v_original": _cell([f1.v * calu, f2.v * calu]),
        "typevector_original": _cell([types, types]),
        "u_filtered": _cell([f1.u * calu, f2.u * calu]),
        "v_filtered": _cell([f1.v * calu, f2.v * calu]),
        "typevector_filtered": _cell([types, types2]),
        "u_smoothed": _cell([np.zeros((0, 0))] * 2), "v_smoothed": _cell([np.zeros((0, 0))] * 2),
        "calxy": calxy, "calu": calu, "calv": calu, "units": "[m] respectively [m/s]",
    }
    empty = np.zeros((0, 0))
    rows = [[f.x, f.y, f.u, f.v, types, empty, f.u, f.v, t, empty, empty]
            for f, t in ((f1, types), (f2, types2))]
    session = {"resultslist": _cell([r[i] for i in range(11) for r in rows], shape=(11, 2)),
               "calxy": calxy, "calu": calu, "calv": calu}
    return (f1, f2), (types, types2), export, session


def _same_fields(a, b):
    assert len(a) == len(b)
    for f, g in zip(a, b):
        assert f.unit == g.unit
        for name in ("x", "y", "u", "v", "flags"):
            np.testing.assert_array_equal(getattr(f, name), getattr(g, name))


def test_read_pivlab_mat_v73_equals_v5(tmp_path):
    """MATLAB v7.3 (HDF5) exports and sessions read like the same data saved as v5 by scipy."""
    from scipy.io import savemat

    (f1, f2), (t1, t2), export, session = _pivlab_variables()
    for name, variables in (("export", export), ("session", session)):
        savemat(tmp_path / f"{name}_v5.mat", variables)
        _write_mat73(tmp_path / f"{name}_v73.mat", variables)
        v5 = piv.read_pivlab(tmp_path / f"{name}_v5.mat")
        v73 = piv.read_pivlab(tmp_path / f"{name}_v73.mat")
        _same_fields(v5, v73)
    # calibrated export: metres and m/s as PIVlab wrote them; the session in pixels
    exp = piv.read_pivlab(tmp_path / "export_v73.mat")
    assert [f.unit for f in exp] == ["m", "m"]
    np.testing.assert_allclose(exp[1].u, f2.u * 100e-6)
    np.testing.assert_allclose(exp[0].y, f1.y * 1e-6)
    assert exp[0].flags[0, 0] == FLAG_MASKED and exp[1].flags[1, 1] == FLAG_REPLACED
    ses = piv.read_pivlab(tmp_path / "session_v73.mat")
    assert [f.unit for f in ses] == ["px", "px"]
    np.testing.assert_allclose(ses[1].u, f2.u)
    np.testing.assert_allclose(ses[0].x, f1.x)
    assert ses[1].flags[1, 1] == FLAG_REPLACED and ses[1].flags[2, 2] == FLAG_VALID
    # a single frame is exported as plain matrices, uncalibrated
    single = {k: (v[0, 0] if isinstance(v, np.ndarray) and v.dtype == object else v)
              for k, v in export.items()}
    single["units"] = "[px] respectively [px/frame]"
    savemat(tmp_path / "single_v5.mat", single)
    _write_mat73(tmp_path / "single_v73.mat", single)
    (one,) = piv.read_pivlab(tmp_path / "single_v73.mat")
    _same_fields([one], piv.read_pivlab(tmp_path / "single_v5.mat"))
    assert one.unit == "px" and one.u.shape == f1.shape
    np.testing.assert_allclose(one.u, f1.u * 100e-6)


def test_read_pivlab_mat_numbered_frames(tmp_path):
    """Frames as numbered variables (u_0, v_0, typevector_0, x_0, y_0, ...), v7.3 and v5 alike,
    in frame-number order (not the files' variable order)."""
    from scipy.io import savemat

    (f1, f2), (t1, t2), export, _ = _pivlab_variables()
    numbered = {"calxy": 1.0, "units": "[px] respectively [px/frame]"}
    for k, (f, t) in zip((10, 2), ((f2, t2), (f1, t1))):
        numbered.update({f"x_{k}": f.x, f"y_{k}": f.y, f"u_{k}": f.u, f"v_{k}": f.v,
                         f"typevector_{k}": t})
    savemat(tmp_path / "numbered_v5.mat", numbered)
    _write_mat73(tmp_path / "numbered_v73.mat", numbered)
    got = piv.read_pivlab(tmp_path / "numbered_v73.mat")
    _same_fields(got, piv.read_pivlab(tmp_path / "numbered_v5.mat"))
    assert [g.unit for g in got] == ["px", "px"]
    np.testing.assert_allclose(got[0].u, f1.u)  # frame 2 before frame 10
    np.testing.assert_allclose(got[1].u, f2.u)
    assert got[1].flags[1, 1] == FLAG_REPLACED and got[0].flags[0, 0] == FLAG_MASKED
    del numbered["v_10"]
    _write_mat73(tmp_path / "no_v.mat", numbered)
    with pytest.raises(ValueError, match="frame 10 has u_10 but no v_10"):
        piv.read_pivlab(tmp_path / "no_v.mat")


def test_read_pivlab_mat_errors(tmp_path):
    (f1, _), _, export, session = _pivlab_variables()
    displacement = dict(export, units="[m] respectively [m/frame]")
    _write_mat73(tmp_path / "disp.mat", displacement)
    with pytest.raises(ValueError, match="time step"):
        piv.read_pivlab(tmp_path / "disp.mat")
    rl = session["resultslist"].copy()
    rl[0, 1] = rl[2, 1] = np.zeros((0, 0))
    _write_mat73(tmp_path / "partial.mat", dict(session, resultslist=rl))
    with pytest.raises(ValueError, match=r"frame\(s\) \[2\].*not analysed"):
        piv.read_pivlab(tmp_path / "partial.mat")
    _write_mat73(tmp_path / "other.mat", {"a": np.zeros(3)})
    with pytest.raises(ValueError, match="not a PIVlab MAT export"):
        piv.read_pivlab(tmp_path / "other.mat")
    (tmp_path / "broken.mat").write_bytes(b"MATLAB 5.0" + b"\0" * 50)
    with pytest.raises(ValueError, match="cannot read MAT file"):
        piv.read_pivlab(tmp_path / "broken.mat")


# ------------------------------------------------------------------------------------------
# OpenPIV
# ------------------------------------------------------------------------------------------


def test_read_openpiv_text(tmp_path):
    pytest.importorskip("openpiv")
    from openpiv import pyprocess, tools

    # a known field in OpenPIV's image convention, on OpenPIV's own grid
    x, y = pyprocess.get_coordinates((128, 160), 32, 16)
    u = 0.02 * x + 1.0
    v = 0.03 * y - 0.5  # image convention: v > 0 down
    flags = np.zeros(x.shape, int)
    flags[1, 2] = 1
    mask = np.zeros(x.shape, int)
    mask[3, 4] = 1
    xt, yt, ut, vt = tools.transform_coordinates(x.copy(), y.copy(), u.copy(), v.copy())
    tools.save(tmp_path / "field.txt", xt, yt, ut, vt, flags, mask)
    f = piv.read_openpiv(tmp_path / "field.txt")
    assert f.unit == "px" and f.shape == x.shape
    # our convention: pixel-centre origin (half a pixel less), y and v down
    np.testing.assert_allclose(f.x, x - 0.5, atol=1e-3)
    np.testing.assert_allclose(f.y, y - 0.5, atol=1e-3)
    ok = f.flags != FLAG_MASKED
    np.testing.assert_allclose(f.u[ok], u[ok], rtol=1e-3)
    np.testing.assert_allclose(f.v[ok], v[ok], rtol=1e-3, atol=1e-4)
    assert f.flags[1, 2] == FLAG_REPLACED and f.flags[3, 4] == FLAG_MASKED
    assert np.isnan(f.u[3, 4])
    # without transform_coordinates the file is in the image convention already
    tools.save(tmp_path / "raw.txt", x, y, u, v)
    g = piv.read_openpiv(tmp_path / "raw.txt", transformed=False)
    np.testing.assert_allclose(g.v, v, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(g.y, y - 0.5, atol=1e-3)
    with pytest.raises(FileNotFoundError):
        piv.read_openpiv(tmp_path / "nothing.txt")


def test_read_openpiv_matches_our_correlation(tmp_path):
    """A uniform downward shift measured by OpenPIV, saved, read back: v > 0 as in piv.correlate."""
    pytest.importorskip("openpiv")
    from openpiv import pyprocess, tools

    rng = np.random.default_rng(1)
    a = rng.random((96, 96))
    b = np.roll(a, (2, 1), axis=(0, 1))  # 1 px right, 2 px down
    u, v, _ = pyprocess.extended_search_area_piv(a, b, 32, 16, search_area_size=32,
                                                 sig2noise_method=None)
    x, y = pyprocess.get_coordinates(a.shape, 32, 16)
    tools.save(tmp_path / "f.txt", *tools.transform_coordinates(x, y, u, v))
    f = piv.read_openpiv(tmp_path / "f.txt")
    ours = piv.correlate(a, b, window=32, step=16)
    np.testing.assert_allclose(np.median(f.u), np.median(ours.u), atol=0.05)
    np.testing.assert_allclose(np.median(f.v), np.median(ours.v), atol=0.05)
    assert np.median(f.v) > 1.5


# ------------------------------------------------------------------------------------------
# HDF5
# ------------------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path):
    flags = np.zeros((4, 5), np.int8)
    flags[0, 0] = FLAG_INVALID
    f = _field(flags=flags, snr=np.full((4, 5), 3.0))
    path = piv.save(tmp_path / "r.h5", f, params={"window": 48})
    g = piv.load(path)
    for name in ("x", "y", "u", "v", "flags", "snr"):
        np.testing.assert_array_equal(getattr(g, name), getattr(f, name))
    assert g.unit == "px" and g.stderr is None
    import h5py

    with h5py.File(path) as h:
        assert "piv" in h and h["piv/u"].attrs["unit"] == "px/frame" and h["piv/x"].attrs["unit"] == "px"
    # an averaged field in metres goes to /average
    avg = _field(unit="m", stderr=np.ones((2, 4, 5)), count=np.full((4, 5), 7))
    piv.save(tmp_path / "avg.h5", avg)
    with h5py.File(tmp_path / "avg.h5") as h:
        assert "average" in h and h["average/u"].attrs["unit"] == "m/s"
    back = piv.load(tmp_path / "avg.h5")
    assert back.unit == "m"
    np.testing.assert_array_equal(back.count, avg.count)
    np.testing.assert_array_equal(back.stderr, avg.stderr)
    # lists of fields, dicts of fields and dicts of arrays
    fields = [_field(), _field().replace(u=np.zeros((4, 5)))]
    piv.save(tmp_path / "list.h5", fields)
    got = piv.load(tmp_path / "list.h5")
    assert len(got) == 2 and np.all(got[1].u == 0)
    piv.save(tmp_path / "both.h5", {"piv": fields, "average": avg})
    assert len(piv.load(tmp_path / "both.h5", group="piv")) == 2
    assert piv.load(tmp_path / "both.h5", group="average").count is not None
    piv.save(tmp_path / "arr.h5", {"angles": np.arange(4.0), "mask": np.eye(3, dtype=bool)})
    arrays = piv.load(tmp_path / "arr.h5")
    np.testing.assert_array_equal(arrays["angles"], np.arange(4.0))
    # fields produced by correlate round-trip too
    rng = np.random.default_rng(0)
    a = rng.random((64, 64))
    h = piv.correlate(a, np.roll(a, 1, axis=1), window=32, step=16)
    np.testing.assert_array_equal(piv.load(piv.save(tmp_path / "c.h5", h)).u, h.u)


def test_load_schema_errors(tmp_path):
    piv.save(tmp_path / "r.h5", _field())
    with pytest.raises(SchemaError, match="/average"):
        piv.load(tmp_path / "r.h5", group="average")
    from jaxfil.io import write_hdf5

    write_hdf5(tmp_path / "broken.h5", {"piv": {"x": np.zeros(3), "attrs": {"kind": "VectorField",
                                                                          "unit": "px"}}})
    with pytest.raises(SchemaError, match=r"/piv/y.*/piv/u.*/piv/v"):
        piv.load(tmp_path / "broken.h5")
    write_hdf5(tmp_path / "fit.h5", {"fit": {"h": np.zeros(1)}})
    with pytest.raises(SchemaError, match="lacks /piv and /average"):
        piv.load(tmp_path / "fit.h5")
    with pytest.raises(FileNotFoundError):
        piv.load(tmp_path / "none.h5")
    with pytest.raises(ValueError, match="save needs"):
        piv.save(tmp_path / "x.h5", 3.0)
