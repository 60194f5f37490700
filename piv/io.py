"""Files: image stacks, PIVlab and OpenPIV exports, and our HDF5 result files.

Readers return image-convention :class:`~piv.VectorField` objects (x right, y down, origin at the
centre of pixel (0, 0), u, v in pixels per frame) unless the file is in physical units, in which
case the values are kept as the file gives them with ``unit="m"``. Result files go through
:func:`jaxfil.io.write_hdf5` (atomic: temporary file renamed into place) and
:func:`jaxfil.io.read_hdf5` (schema check).
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Mapping, Sequence

import numpy as np

from jaxfil.io import SchemaError, read_hdf5, write_hdf5

from ._field import FLAG_INVALID, FLAG_MASKED, FLAG_REPLACED, FLAG_VALID, VectorField

__all__ = ["load", "read_images", "read_openpiv", "read_pivlab", "save"]

_TIFF = (".tif", ".tiff")
_LUMA = np.array([0.2125, 0.7154, 0.0721])  # Rec. 709 luminance, as skimage.color.rgb2gray


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------


def _expand(path_or_glob) -> list[str]:
    if isinstance(path_or_glob, (str, os.PathLike)):
        p = os.fspath(path_or_glob)
        if any(ch in p for ch in "*?["):
            files = sorted(glob.glob(p))
            if not files:
                raise FileNotFoundError(f"no image files match {p!r}")
            return files
        paths = [p]
    elif isinstance(path_or_glob, Sequence):
        paths = [os.fspath(q) for q in path_or_glob]
        if not paths:
            raise ValueError("read_images needs at least one path")
    else:
        raise ValueError(f"path_or_glob must be a path, a glob pattern or a list of paths, "
                         f"got {type(path_or_glob).__name__}")
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"no such image file: {p}")
    return paths


def _grey(arr: np.ndarray, path: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ValueError(f"{path}: unsupported pixel type {arr.dtype}")
    arr = arr.astype(np.float64)
    if arr.ndim >= 3 and arr.shape[-1] in (3, 4):
        arr = arr[..., :3] @ _LUMA  # RGB(A) -> grey, alpha dropped
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"{path}: expected a 2-D image or a stack of them, got shape {arr.shape}")
    return arr


def read_images(path_or_glob):
    """Read images into one float64 stack.

    TIFF files (single images, stacks, multi-page double-frame TIFFs) are read with
    :mod:`tifffile`, every page becoming one frame; PNG, BMP, JPEG and the rest with
    :func:`skimage.io.imread`. Colour images are converted to grey with the Rec. 709 luminance
    weights (intensities keep their scale; an alpha channel is dropped).

    Parameters
    ----------
    path_or_glob : str, path or list of them
        One file, a glob pattern (``"run/frame_*.tif"``, sorted by name) or a list of files.

    Returns
    -------
    images : ndarray, shape (n, H, W), float64
        All frames of all files, in order.

    Raises
    ------
    FileNotFoundError
        A file does not exist or the pattern matches nothing.
    ValueError
        A file cannot be decoded, or the frames differ in shape.

    Examples
    --------
    >>> import tifffile, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "pair.tif")
    >>> tifffile.imwrite(path, np.zeros((2, 16, 24), np.uint16))
    >>> read_images(path).shape
    (2, 16, 24)
    """
    frames = []
    for path in _expand(path_or_glob):
        try:
            if path.lower().endswith(_TIFF):
                import tifffile

                pages = []
                with tifffile.TiffFile(path) as tif:  # every page, also across series
                    for page in tif.pages:
                        img = page.asarray()
                        if (page.photometric == tifffile.PHOTOMETRIC.RGB and img.ndim == 3
                                and img.shape[0] in (3, 4) and img.shape[-1] not in (3, 4)):
                            img = np.moveaxis(img, 0, -1)  # planar RGB -> interleaved
                        pages.append(_grey(img, path)[0])
                if len({pg.shape for pg in pages}) != 1:
                    raise ValueError("pages differ in shape")
                arr = pages[0] if len(pages) == 1 else np.stack(pages)
            else:
                from skimage import io as skio

                arr = skio.imread(path)
        except Exception as err:  # decoders raise many kinds of errors
            raise ValueError(f"cannot read image {path}: {err}") from None
        frames.append((path, _grey(arr, path)))
    shapes = {f.shape[1:] for _, f in frames}
    if len(shapes) != 1:
        raise ValueError("images differ in shape: " +
                         ", ".join(f"{p}: {f.shape[1:]}" for p, f in frames))
    return np.concatenate([f for _, f in frames], axis=0)


# --------------------------------------------------------------------------------------------
# PIVlab
# --------------------------------------------------------------------------------------------

_PIVLAB_TYPES = {0: FLAG_MASKED, 1: FLAG_VALID, 2: FLAG_REPLACED}


def _pivlab_flags(typevector, u):
    t = np.nan_to_num(np.asarray(typevector, dtype=float), nan=-1).astype(int)
    flags = np.full(t.shape, FLAG_INVALID, dtype=np.int8)
    for k, f in _PIVLAB_TYPES.items():
        flags[t == k] = f
    flags[(flags == FLAG_VALID) & ~np.isfinite(u)] = FLAG_INVALID
    return flags


def _grid_from_columns(x, y, name):
    """Indices placing scattered (x, y) rows on the (ny, nx) grid."""
    xs, ix = np.unique(x, return_inverse=True)
    ys, iy = np.unique(y, return_inverse=True)
    if xs.size * ys.size != x.size or np.unique(iy * xs.size + ix).size != x.size:
        raise ValueError(f"{name}: the points do not form a complete rectangular grid "
                         f"({x.size} points, {xs.size} x values, {ys.size} y values)")
    return xs, ys, iy, ix


def _unit_from_header(header: str, path: str) -> str:
    m = re.search(r"x\s*\[([^\]]*)\]", header)
    if m is None:
        return "px"
    unit = m.group(1).strip()
    if unit == "px":
        return "px"
    if unit == "m":
        return "m"
    raise ValueError(f"{path}: unsupported coordinate unit [{unit}] (expected px or m)")


def _read_pivlab_txt(path):
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = fh.read().splitlines()
    if len(lines) < 4:
        raise ValueError(f"{path}: not a PIVlab ASCII export (needs 3 header lines and data)")
    header = lines[2]
    names = [n.strip() for n in header.split(",")]
    if len(names) < 4 or not names[0].lower().startswith("x") or not names[1].lower().startswith("y"):
        raise ValueError(f"{path}: third line should name the columns 'x [..],y [..],u [..],v [..]', "
                         f"got {header!r}")
    unit = _unit_from_header(header, path)
    rows = []
    for k, line in enumerate(lines[3:], start=4):
        if not line.strip():
            continue
        try:
            rows.append([float(tok) for tok in line.split(",")])
        except ValueError:
            raise ValueError(f"{path}, line {k}: cannot parse {line!r}") from None
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"{path}: rows have different numbers of columns")
    data = np.array(rows)
    xs, ys, iy, ix = _grid_from_columns(data[:, 0], data[:, 1], path)
    shape = (ys.size, xs.size)

    def grid(col):
        out = np.full(shape, np.nan)
        out[iy, ix] = col
        return out

    u, v = grid(data[:, 2]), grid(data[:, 3])
    typ = next((i for i, n in enumerate(names) if n.lower().startswith("vector type")), None)
    flags = None
    if typ is not None and typ < data.shape[1]:
        flags = _pivlab_flags(grid(data[:, typ]), u)
    x, y = np.meshgrid(xs, ys)
    return VectorField(x=x, y=y, u=u, v=v, flags=flags, unit=unit)


def _cells(value):
    """The matrices of a MATLAB cell array (one per frame), or the one matrix of a single-frame
    export (PIVlab saves plain matrices when one frame is exported)."""
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [np.asarray(c, dtype=float) for c in value.ravel()]
    return [np.asarray(value, dtype=float)]


def _mat73_value(obj, file):
    """One MATLAB v7.3 variable as scipy.io.loadmat gives it: arrays in MATLAB's shape (HDF5
    stores them transposed, MATLAB being column-major), cell arrays as object arrays whose
    elements are read through their object references (into ``#refs#``), char as str."""
    import h5py

    if isinstance(obj, h5py.Group):  # a struct: PIVlab keeps none of its fields in them
        return {k: _mat73_value(obj[k], file) for k in obj}
    cls = obj.attrs.get("MATLAB_class", b"double")
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    if obj.attrs.get("MATLAB_empty", 0):  # the data are the dimensions, not values
        return np.empty((0, 0), dtype=object if cls == "cell" else float)
    data = np.asarray(obj[()]).T
    if h5py.check_ref_dtype(obj.dtype) is not None:
        out = np.empty(data.shape, dtype=object)
        for idx in np.ndindex(data.shape):
            out[idx] = _mat73_value(file[data[idx]], file)
        return out
    if cls == "char":
        return "".join(chr(int(c)) for c in data.ravel())
    if cls == "logical":
        return data.astype(bool)
    return data.astype(float)


def _mat_variables(path) -> dict:
    """The variables of a MAT file: v4 to v7 through scipy.io.loadmat, v7.3 (an HDF5 file)
    through h5py in the same form."""
    import h5py

    if h5py.is_hdf5(path):
        try:
            with h5py.File(path, "r") as fh:
                return {k: _mat73_value(fh[k], fh) for k in fh if not k.startswith("#")}
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"cannot read MAT file {path} (MATLAB v7.3 / HDF5): {err}") from None
    from scipy.io import loadmat

    try:
        mat = loadmat(path)
    except Exception as err:
        raise ValueError(f"cannot read MAT file {path}: {err}") from None
    return {k: v for k, v in mat.items() if not k.startswith("__")}


def _empty(a) -> bool:
    return a is None or np.size(a) == 0


def _pivlab_units(mat, path) -> str:
    """'px' or 'm' from PIVlab's ``units`` ('[px] respectively [px/frame]', '[m] respectively
    [m/s]'); PIVlab writes no ``units`` when it did not calibrate."""
    if "units" not in mat:
        return "px"
    text = " ".join(str(s) for s in np.ravel(mat["units"]))
    if "px" in text:
        return "px"
    if "m/frame" in text:
        raise ValueError(f"{path}: velocities in m/frame (PIVlab was calibrated without a time "
                         "step); set the time step in PIVlab's calibration, or export in pixels")
    return "m" if re.search(r"\bm\b", text) else "px"


def _pivlab_session(mat, path):
    """Fields from a PIVlab session's ``resultslist`` (rows: 1 x, 2 y, 3 u, 4 v, 5 type,
    7 u_filtered, 8 v_filtered, 9 type_filtered; one column per frame), in pixels."""
    rl = np.asarray(mat["resultslist"], dtype=object)
    if rl.ndim != 2 or rl.shape[0] < 5:
        raise ValueError(f"{path}: resultslist should be a cell array with at least 5 rows "
                         f"(x, y, u, v, typevector), got shape {rl.shape}")
    filtered = rl.shape[0] >= 9
    missing = [k + 1 for k in range(rl.shape[1]) if _empty(rl[0, k]) or _empty(rl[2, k])]
    if missing:
        raise ValueError(f"{path}: frame(s) {missing} of resultslist have no vectors (not analysed "
                         "in PIVlab); analyse all frames, or export the analysed ones")
    out = []
    for k in range(rl.shape[1]):
        rows = (6, 7, 8) if filtered and not _empty(rl[6, k]) else (2, 3, 4)
        u, v = (np.asarray(rl[r, k], dtype=float) for r in rows[:2])
        t = rl[rows[2], k]
        flags = None if _empty(t) else _pivlab_flags(t, u)
        out.append(VectorField(x=np.asarray(rl[0, k], dtype=float),
                               y=np.asarray(rl[1, k], dtype=float), u=u, v=v, flags=flags,
                               unit="px"))
    return out


def _pivlab_numbered(mat, path, numbers):
    """Fields from frames stored as numbered variables (``u_0``, ``v_0``, ``typevector_0``,
    ``x_0``, ``y_0``, ... one set per frame; ``x``/``y`` shared when a frame has none)."""
    unit = _pivlab_units(mat, path)
    out = []
    for k in numbers:
        grid = []
        for comp in ("x", "y"):
            key = f"{comp}_{k}" if f"{comp}_{k}" in mat else comp
            if key not in mat:
                raise ValueError(f"{path}: frame {k} has u_{k} but neither {comp}_{k} nor a shared "
                                 f"{comp}; export the grid with the frames")
            grid.append(np.asarray(mat[key], dtype=float))
        if f"v_{k}" not in mat:
            raise ValueError(f"{path}: frame {k} has u_{k} but no v_{k}")
        u, v = (np.asarray(mat[f"{c}_{k}"], dtype=float) for c in ("u", "v"))
        t = mat.get(f"typevector_{k}")
        flags = None if _empty(t) else _pivlab_flags(t, u)
        out.append(VectorField(x=grid[0], y=grid[1], u=u, v=v, flags=flags, unit=unit))
    return out


def _read_pivlab_mat(path):
    mat = _mat_variables(path)
    numbers = sorted(int(m.group(1)) for key in mat if (m := re.fullmatch(r"u_(\d+)", key)))
    if numbers:
        return _pivlab_numbered(mat, path, numbers)
    if "resultslist" in mat and "x" not in mat:
        return _pivlab_session(mat, path)
    missing = [k for k in ("x", "y") if k not in mat]
    for comp in ("u", "v"):
        if f"{comp}_filtered" not in mat and f"{comp}_original" not in mat:
            missing.append(f"{comp}_original or {comp}_filtered")
    if missing:
        raise ValueError(f"{path}: not a PIVlab MAT export (nor a session with resultslist), "
                         f"lacks {', '.join(missing)}")

    def pick(comp):
        for key in (f"{comp}_filtered", f"{comp}_original"):
            if key in mat:
                cells = _cells(mat[key])
                if all(c.size for c in cells):
                    return cells, key.split("_")[1]
        raise ValueError(f"{path}: {comp}_filtered and {comp}_original are empty")

    us, which = pick("u")
    vs, _ = pick("v")
    xs, ys = _cells(mat["x"]), _cells(mat["y"])
    tkey = f"typevector_{which}"
    ts = _cells(mat[tkey]) if tkey in mat else [None] * len(us)
    unit = _pivlab_units(mat, path)
    n = len(us)
    if len(xs) == 1:
        xs, ys = xs * n, ys * n
    if len(ts) == 1 and n > 1:
        ts = ts * n
    if not (len(xs) == len(ys) == len(vs) == len(ts) == n):
        raise ValueError(f"{path}: x, y, u, v and typevector hold different numbers of frames "
                         f"({len(xs)}, {len(ys)}, {n}, {len(vs)}, {len(ts)})")
    out = []
    for k in range(n):
        flags = None if ts[k] is None or ts[k].size == 0 else _pivlab_flags(ts[k], us[k])
        out.append(VectorField(x=xs[k], y=ys[k], u=us[k], v=vs[k], flags=flags, unit=unit))
    return out


def read_pivlab(path):
    """Read a PIVlab export.

    * ASCII (``.txt``/``.csv``, "Export > ASCII file"): three header lines, the third naming the
      columns ``x [px],y [px],u [px/frame],v [px/frame],vector type [-],...`` (or ``[m]``,
      ``[m/s]`` after calibration), then comma-separated rows with y varying fastest. The rows are
      placed on the (ny, nx) grid (rows = y, columns = x), whatever their order; ``NaN`` tokens are
      read as NaN.
    * MAT (``.mat``, "Export > MAT file"): cell arrays ``x``, ``y``, ``u_original``/``u_filtered``,
      ``v_*``, ``typevector_*`` with one (ny, nx) matrix per frame (plain matrices for a single
      frame); the filtered data are used when present and not empty. ``units`` says whether
      PIVlab calibrated them ('[m] respectively [m/s]': ``unit="m"``, PIVlab's calibration with
      ``calxy`` m/px and ``calu``, ``calv`` applied) or not ('[px] respectively [px/frame]').
      A saved session (``resultslist``: one column per frame, rows x, y, u, v, type, ...,
      u_filtered, v_filtered, type_filtered) gives the fields in pixels, as PIVlab stores them;
      calibrate with :func:`piv.to_physical` (``pixel_size`` = the session's ``calxy``).
      Frames stored as numbered variables (``u_0``, ``v_0``, ``typevector_0``, ``x_0``,
      ``y_0``, ..., or a shared ``x``, ``y``) are read in frame-number order.
      MATLAB v5/v7 files are read with scipy, v7.3 files (HDF5, the default for large variables)
      with h5py; both give the same result.

    PIVlab's vector types map to our flags: 1 valid -> ``FLAG_VALID``, 2 interpolated ->
    ``FLAG_REPLACED``, 0 masked -> ``FLAG_MASKED``, anything else (and a valid type with NaN u) ->
    ``FLAG_INVALID``. In pixel units PIVlab uses the image convention (y down, v > 0 down), like
    ours; PIVlab's own origin is pixel (1, 1), which is kept as it is in the file. Calibrated
    files (``unit="m"``) are returned with the file's values.

    Parameters
    ----------
    path : str or path

    Returns
    -------
    VectorField (ASCII) or list of VectorField (MAT, one per frame)

    Examples
    --------
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "PIVlab_0001.txt")
    >>> with open(path, "w") as fh:
    ...     _ = fh.write("PIVlab\\nFRAME: 1\\nx [px],y [px],u [px/frame],v [px/frame],vector type [-]\\n"
    ...                  "16,16,1,0,1\\n16,32,NaN,NaN,0\\n32,16,1,0.5,2\\n32,32,1,0,1\\n")
    >>> f = read_pivlab(path)
    >>> f.u.shape, f.flags.tolist()
    ((2, 2), [[0, 1], [2, 0]])
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such PIVlab file: {path}")
    if path.lower().endswith(".mat"):
        return _read_pivlab_mat(path)
    return _read_pivlab_txt(path)


# --------------------------------------------------------------------------------------------
# OpenPIV
# --------------------------------------------------------------------------------------------


def read_openpiv(path, *, transformed=True, unit="px"):
    """Read a vector file written by ``openpiv.tools.save``.

    The file has one header line (``# x y u v flags mask``) and tab- (or space-) separated columns
    ``x y u v flags mask`` of the flattened (ny, nx) arrays.

    Conventions assumed (OpenPIV 0.26):

    * ``transformed=True`` (the usual OpenPIV workflow: ``tools.transform_coordinates`` before
      ``tools.save``, as in ``windef``): the y coordinates were reversed (y grows upwards) and
      ``v`` was negated (v > 0 upwards). We undo both: ``y_image = y.min() + y.max() - y`` and
      ``v_image = -v``. With ``transformed=False`` the file holds the image convention of
      ``openpiv.pyprocess`` (y, v down) and only the grid is rebuilt.
    * OpenPIV measures coordinates from the pixel *corner* (a window over pixels 0..w-1 has its
      centre at w/2), we from the centre of pixel (0, 0): for ``unit="px"`` half a pixel is
      subtracted from x and y.
    * ``flags`` (1 = outlier, replaced in ``windef``) become ``FLAG_REPLACED`` (``FLAG_INVALID``
      where u or v is not finite), ``mask`` (1 = masked) becomes ``FLAG_MASKED`` with NaN u, v.

    With ``unit="m"`` (a file scaled with ``openpiv.scaling``) only the grid is rebuilt and the
    values are returned as the file gives them (OpenPIV's physical frame, y up, as seen from above
    when ``transformed``).

    Parameters
    ----------
    path : str or path
    transformed : bool
        Whether ``transform_coordinates`` was applied before saving (see above).
    unit : {"px", "m"}
        Unit of the file's values.

    Returns
    -------
    VectorField
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such OpenPIV file: {path}")
    if unit not in ("px", "m"):
        raise ValueError(f"unit must be 'px' or 'm', got {unit!r}")
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: not an OpenPIV text file ({err})") from None
    if data.shape[1] < 4:
        raise ValueError(f"{path}: expected columns x y u v [flags mask], got {data.shape[1]}")
    x, y = data[:, 0], data[:, 1]
    xs, ys, iy, ix = _grid_from_columns(x, y, path)
    shape = (ys.size, xs.size)

    def grid(col):
        out = np.zeros(shape)
        out[iy, ix] = col
        return out

    u, v = grid(data[:, 2]), grid(data[:, 3])
    flag_col = grid(data[:, 4]) if data.shape[1] > 4 else np.zeros(shape)
    mask_col = grid(data[:, 5]) if data.shape[1] > 5 else np.zeros(shape)
    xg, yg = np.meshgrid(xs, ys)
    if unit == "px":
        if transformed:
            # y grows upwards in the file; rows of our grid go down the image
            yg = (ys.min() + ys.max() - yg)[::-1]
            u, v = u[::-1], -v[::-1]
            flag_col, mask_col = flag_col[::-1], mask_col[::-1]
        xg, yg = xg - 0.5, yg - 0.5
    flags = np.full(shape, FLAG_VALID, dtype=np.int8)
    flags[flag_col != 0] = FLAG_REPLACED
    flags[~(np.isfinite(u) & np.isfinite(v))] = FLAG_INVALID
    masked = mask_col != 0
    flags[masked] = FLAG_MASKED
    u = np.where(masked, np.nan, u)
    v = np.where(masked, np.nan, v)
    return VectorField(x=xg, y=yg, u=u, v=v, flags=flags, unit=unit)


# --------------------------------------------------------------------------------------------
# HDF5 results
# --------------------------------------------------------------------------------------------

_FIELD_ARRAYS = ("x", "y", "u", "v", "stderr", "count", "flags", "snr", "centroid", "spread")
_REQUIRED = ("x", "y", "u", "v")


def _units(unit):
    vel = "px/frame" if unit == "px" else "m/s"
    return {"x": unit, "y": unit, "u": vel, "v": vel, "stderr": vel, "count": "1", "flags": "1",
            "snr": "1", "centroid": unit, "spread": f"{unit}^2"}


def _field_group(field: VectorField) -> dict:
    content = {k: np.asarray(getattr(field, k)) for k in _FIELD_ARRAYS
               if getattr(field, k) is not None}
    content["units"] = _units(field.unit)
    content["attrs"] = {"kind": "VectorField", "unit": field.unit}
    return content


def _default_group(field: VectorField) -> str:
    return "average" if field.count is not None or field.stderr is not None else "piv"


def save(path, obj, *, group=None, params=None):
    """Save PIV results to an HDF5 result file (atomically).

    Layout: one group per stage, ``/piv`` for raw fields and ``/average`` for averaged ones
    (chosen automatically: a field with ``count`` or ``stderr`` is an average), holding datasets
    ``x, y, u, v`` (and ``flags, snr, stderr, count, centroid, spread`` when present) with their
    unit in the ``unit`` attribute (``px``, ``px/frame`` or ``m``, ``m/s``); the group's ``kind``
    attribute says what it holds. A list of fields is stored as subgroups ``00000``, ``00001``,
    ... A dict of arrays is stored as datasets of ``group`` (default ``"piv"``); a dict whose
    values are fields or lists of fields stores each under its key as group name.

    Parameters
    ----------
    path : str or path
        Destination; replaced atomically (temporary file in the same folder, then renamed).
    obj : VectorField, list of VectorField, or dict
    group : str, optional
        Group name instead of the automatic choice.
    params : dict, optional
        Parameters stored as root attributes (see :func:`jaxfil.io.write_hdf5`).

    Returns
    -------
    str
        The path written.

    Examples
    --------
    >>> import tempfile, os, piv
    >>> f = piv.VectorField(x=np.zeros((2, 3)), y=np.zeros((2, 3)), u=np.ones((2, 3)),
    ...                     v=np.zeros((2, 3)), unit="px")
    >>> path = save(os.path.join(tempfile.mkdtemp(), "run.h5"), f)
    >>> load(path).u.shape
    (2, 3)
    """
    return write_hdf5(path, _groups(obj, group), params=params)


def _groups(obj, group):
    if isinstance(obj, VectorField):
        return {group or _default_group(obj): _field_group(obj)}
    if isinstance(obj, (list, tuple)):
        if not obj or not all(isinstance(f, VectorField) for f in obj):
            raise ValueError("a list to save must be a non-empty list of VectorField")
        content = {f"{k:05d}": _field_group(f) for k, f in enumerate(obj)}
        content["attrs"] = {"kind": "VectorFieldList", "length": len(obj)}
        return {group or _default_group(obj[0]): content}
    if isinstance(obj, Mapping):
        if obj and all(isinstance(v, (VectorField, list, tuple)) for v in obj.values()):
            out = {}
            for name, value in obj.items():
                out.update(_groups(value, str(name)))
            return out
        content = {}
        for name, value in obj.items():
            arr = np.asarray(value)
            if arr.dtype == object:
                raise ValueError(f"cannot save {name!r}: not an array ({type(value).__name__})")
            content[str(name)] = arr
        content["attrs"] = {"kind": "arrays"}
        return {group or "piv": content}
    raise ValueError(f"save needs a VectorField, a list of them or a dict of arrays, "
                     f"got {type(obj).__name__}")


def _field_from(content, where, path):
    missing = [f"{where}/{k}" for k in _REQUIRED if k not in content]
    if missing:
        raise SchemaError(f"{path} lacks {', '.join(missing)}")
    unit = content["attrs"].get("unit")
    if unit is None:
        unit = content["units"].get("x")
    unit = unit.decode() if isinstance(unit, bytes) else str(unit)
    if unit not in ("px", "m"):
        raise SchemaError(f"{path}: {where} has no valid unit attribute (got {unit!r})")
    return VectorField(unit=unit, **{k: content[k] for k in _FIELD_ARRAYS if k in content})


def load(path, group=None):
    """Load what :func:`save` wrote.

    Parameters
    ----------
    path : str or path
    group : str, optional
        The group to read; default ``"piv"`` if present, else ``"average"``.

    Returns
    -------
    VectorField, list of VectorField or dict of arrays, as saved.

    Raises
    ------
    FileNotFoundError
        No such file.
    jaxfil.io.SchemaError
        The file lacks the group or one of the datasets ``x, y, u, v``; the message names them.
    """
    if group is None:
        groups, _ = read_hdf5(path)
        candidates = [g for g in ("piv", "average") if g in groups]
        if not candidates:
            raise SchemaError(f"{path} lacks /piv and /average (has {sorted(groups) or 'no groups'})")
        group = candidates[0]
        content = groups[group]
    else:
        groups, _ = read_hdf5(path, required={group: []})
        content = groups[group]
    kind = content["attrs"].get("kind", "VectorField")
    kind = kind.decode() if isinstance(kind, bytes) else str(kind)
    if kind == "VectorField":
        return _field_from(content, f"/{group}", path)
    if kind == "VectorFieldList":
        n = int(content["attrs"].get("length", 0))
        names = [f"{k:05d}" for k in range(n)]
        missing = [f"/{group}/{nm}" for nm in names if nm not in content]
        if missing:
            raise SchemaError(f"{path} lacks {', '.join(missing)}")
        return [_field_from(content[nm], f"/{group}/{nm}", path) for nm in names]
    if kind == "arrays":
        return {k: v for k, v in content.items() if k not in ("attrs", "units")}
    raise SchemaError(f"{path}: /{group} has unknown kind {kind!r}")
