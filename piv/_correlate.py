"""FFT cross-correlation PIV: window grid, batched correlation planes, peak search, multi-pass.

The numeric core is jitted JAX: one compiled call per pass cuts the interrogation windows, FFT
correlates them and searches the peaks, one row of the window grid at a time (batched ``jnp.fft``
over the windows of a row), so that no stack of correlation planes is ever materialised; on the
CPU the grid is split into strips of rows, one per core, run on threads when cores are idle. The
image deformation between passes resamples both frames with B-splines (quintic by default) in
jitted JAX (:mod:`piv._deform`, equal to :func:`scipy.ndimage.map_coordinates`, which does the
even orders), and validation is plain numpy (:mod:`piv._validate`).

Conventions: x along columns (right), y along rows (down), origin at the centre of pixel (0, 0),
u > 0 when the pattern moves right in ``frame_b``, v > 0 when it moves down (increasing row).
"""

from __future__ import annotations

import functools
import os
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy import ndimage

from . import _deform
from ._field import FLAG_INVALID, FLAG_MASKED, FLAG_REPLACED, FLAG_VALID, VectorField
from ._validate import (
    global_std_filter,
    normalized_median_test,
    replace_outliers,
    snr_filter,
)

jax.config.update("jax_enable_x64", True)

__all__ = ["correlate", "correlation_planes", "peak_displacement", "window_centres"]

_CORRELATIONS = ("circular", "linear")
_SUBPIXEL = ("gauss", "parabolic")
_EXCLUSION = 2  # half width of the zone around the first peak excluded from the second-peak search


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def _as_frame(frame, name: str) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.ndim != 2:
        colour = arr.ndim == 3 and arr.shape[-1] in (3, 4)
        hint = ("; it looks like a colour image: convert it to grey (piv.read_images does, or "
                "skimage.color.rgb2gray)" if colour else "")
        raise ValueError(f"{name} must be a 2-D image, got shape {arr.shape}{hint}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise ValueError(f"{name} must be real, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        n = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name} contains {n} NaN or infinite pixels; PIV needs finite images")
    return arr


def _check_pair(frame_a, frame_b) -> tuple[np.ndarray, np.ndarray]:
    a = _as_frame(frame_a, "frame_a")
    b = _as_frame(frame_b, "frame_b")
    if a.shape != b.shape:
        raise ValueError(f"frame_a and frame_b must have the same shape, got {a.shape} and "
                         f"{b.shape}")
    return a, b


def _check_mask(mask, shape) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"mask must have the image shape {tuple(shape)}, got {m.shape}")
    if m.dtype != bool:
        if not np.all(np.isin(m, (0, 1))):
            raise ValueError("mask must be boolean (True = masked, no fluid)")
        m = m.astype(bool)
    if m.all():
        raise ValueError("mask covers the whole image (all True): there is no fluid to correlate")
    return m


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        if minimum == 1:
            raise ValueError(f"{name} must be positive, got {value}")
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_grid(shape, window, step, search=None) -> tuple[int, int, int]:
    window = _check_int(window, "window", 4)
    step = _check_int(step, "step", 1)
    if step > window:  # windows would leave image strips between them unused: a swap?
        raise ValueError(f"step ({step} px) must not exceed window ({window} px); window is the "
                         f"interrogation window's size, step the grid spacing, e.g. window={step}, "
                         f"step={window}")
    search = window if search is None else _check_int(search, "search", 4)
    if search < window:
        raise ValueError(f"search ({search}) must be >= window ({window})")
    if (search - window) % 2:
        raise ValueError(f"search - window must be even, got search={search}, window={window}")
    if search > min(shape):
        what = "window" if search == window else "search area"
        raise ValueError(f"{what} ({search} px) is larger than the image {tuple(shape)}")
    return window, step, search


# --------------------------------------------------------------------------------------------
# window grid
# --------------------------------------------------------------------------------------------


def _grid_1d(n: int, size: int, step: int) -> tuple[int, int]:
    """Number of windows along one axis and the first window's start (grid centred on the image)."""
    count = (n - size) // step + 1
    start = (n - ((count - 1) * step + size)) // 2
    return count, start


def window_centres(shape, window, step):
    """Centres of the interrogation windows of an image.

    Windows of ``window x window`` pixels are placed every ``step`` pixels, as many as fit, and the
    whole grid is centred on the image (the left-over pixels are split between both sides, the extra
    one on the far side). Window ``(i, j)`` covers rows ``y0 + i*step ... y0 + i*step + window - 1``
    and the same for columns, so its centre lies at ``y0 + i*step + (window - 1)/2``: a half-integer
    for even windows, with the origin at the centre of pixel (0, 0).

    Parameters
    ----------
    shape : tuple of int
        Image shape ``(rows, columns)``.
    window : int
        Window size in pixels (>= 4).
    step : int
        Grid spacing in pixels (> 0).

    Returns
    -------
    x, y : ndarray, shape (ny, nx)
        Column and row coordinates of the window centres, pixels.

    Examples
    --------
    >>> x, y = window_centres((64, 80), window=32, step=16)
    >>> x[0]
    array([15.5, 31.5, 47.5, 63.5])
    >>> y[:, 0]
    array([15.5, 31.5, 47.5])
    """
    if len(tuple(shape)) != 2:
        raise ValueError(f"shape must be (rows, columns), got {shape!r}")
    window, step, _ = _check_grid(tuple(shape), window, step)
    return _centres(tuple(shape), window, step)


def _centres(shape, size, step):
    ny, y0 = _grid_1d(shape[0], size, step)
    nx, x0 = _grid_1d(shape[1], size, step)
    xc = x0 + step * np.arange(nx) + (size - 1) / 2
    yc = y0 + step * np.arange(ny) + (size - 1) / 2
    return np.meshgrid(xc, yc)


def _windows(image: np.ndarray, size: int, step: int) -> np.ndarray:
    """All ``size x size`` windows on the centred grid, shape (ny, nx, size, size), a copy."""
    ny, y0 = _grid_1d(image.shape[0], size, step)
    nx, x0 = _grid_1d(image.shape[1], size, step)
    view = np.lib.stride_tricks.sliding_window_view(image, (size, size))
    return np.ascontiguousarray(view[y0::step, x0::step][:ny, :nx])


# --------------------------------------------------------------------------------------------
# jitted cores
# --------------------------------------------------------------------------------------------


def _window_rows(n: int, size: int, step: int) -> np.ndarray:
    """Pixel indices (count, size) of the windows along one axis."""
    count, start = _grid_1d(n, size, step)
    return start + step * np.arange(count)[:, None] + np.arange(size)[None]


def _cut_window_row(img, first_row, cols, size):
    """The windows of one row of the grid, (nx, size, size): rows ``first_row ...
    first_row + size - 1`` of ``img``, columns ``cols`` (nx, size).

    A gather of the columns: cutting with strided slices instead was cheaper alone, but XLA
    fuses the slices into every consumer (means, energies, FFT operands) and the whole kernel
    took ~10 % longer (1024x1024, 48/16, CPU)."""
    strip = lax.dynamic_slice_in_dim(img, first_row, size, axis=0)
    return jnp.transpose(strip[:, cols], (1, 0, 2))


def _over_window_rows(per_row, images, size, step, first_row=0, n_rows=None):
    """``per_row(*windows)`` for rows ``first_row ... first_row + n_rows - 1`` of the window grid
    (all rows by default), results stacked as (n_rows, ...).

    One row of windows at a time (a compiled loop) instead of all windows at once: the working set
    of one row (a few MB) stays in cache and the temporaries are small, where the stack of every
    window (hundreds of MB at 1024x1024) cost more in memory traffic and page faults than the FFTs.
    ``None`` images are passed through as ``None``; ``first_row`` may be traced.
    """
    ny, y0 = _grid_1d(images[0].shape[0], size, step)
    n_rows = ny if n_rows is None else n_rows
    cols = _window_rows(images[0].shape[1], size, step)

    def body(i):
        first = y0 + (first_row + i) * step
        return per_row(*[None if img is None else _cut_window_row(img, first, cols, size)
                         for img in images])

    return lax.map(body, jnp.arange(n_rows))


def _row_planes(wa, wb, fa, fb, *, window, linear, normalize):
    if fa is None and normalize and not linear:
        return _planes_unmasked(wa, wb, window=window)
    if fa is None:
        fa = fb = jnp.ones((1,) + wa.shape[1:])
    return _planes_core(wa, wb, fa, fb, window=window, linear=linear, normalize=normalize)


def _planes_unmasked(wa, wb, *, window):
    """Normalised circular correlation planes of windows without a mask, as
    :func:`_planes_core` computes them, with fewer passes over memory.

    - Only ``a`` loses its mean: the correlation of a zero-mean ``a'`` with a constant is zero,
      so ``corr(a', b) = corr(a', b - mean(b))``, and ``b`` enters the FFT as it is.
    - Without a search area (``window`` = the windows' size) ``a`` enters the FFT as it is too:
      its mean is its spectrum's zero-frequency bin, which is set to zero, and both windows'
      energies about their means come from their spectra (Parseval: the sum of ``|F_k|^2`` over
      the other bins, over the window's pixel count), so the windows are read once, by the FFTs
      (1024x1024, 48/16: the correlation kernel ~25 % less CPU time). With a search area the
      window of ``a`` is its central part, zero-padded, and loses its mean before the FFT.
    - The normalisation ``1/sqrt(E_a E_b)`` (a scalar per window) and, for even sizes, the shift
      of zero displacement to the plane's centre (``(-1)^(k_y + k_x)``: a shift by half the
      period) are applied to the spectrum product, so the inverse FFT returns the final plane.
    - Blank windows (see :func:`_planes_core`) get a zero plane.

    Equal to :func:`_planes_core` to ~1e-15 (tests/test_piv_fast_correlation.py).
    """
    size = wa.shape[-1]
    n_b = size * size
    pad = (size - window) // 2
    ky = jnp.arange(size)[:, None]
    kx = jnp.arange(size // 2 + 1)[None, :]
    zero_frequency = (ky == 0) & (kx == 0)
    if pad:
        inner = wa[..., pad:size - pad, pad:size - pad]
        mean_a = jnp.mean(inner, axis=(-2, -1))
        dev_a = inner - mean_a[..., None, None]
        energy_a = jnp.sum(dev_a * dev_a, axis=(-2, -1))
        spectrum_a = jnp.fft.rfft2(jnp.pad(dev_a, ((0, 0), (pad, pad), (pad, pad))))
    else:
        spectrum_a = jnp.fft.rfft2(wa)
        mean_a = spectrum_a[..., 0, 0].real / n_b
    spectrum_b = jnp.fft.rfft2(wb)
    mean_b = spectrum_b[..., 0, 0].real / n_b
    # Parseval over the half spectrum of rfft2: the columns 0 < k_x < size/2 stand for two
    # (k_x and its mirror image), the zero-frequency bin (the mean) is left out
    paired = (kx > 0) & (2 * kx != size)
    parseval = jnp.where(zero_frequency, 0.0, jnp.where(paired, 2.0, 1.0)) / n_b

    def energy(spectrum):
        return jnp.sum(parseval * (spectrum.real ** 2 + spectrum.imag ** 2), axis=(-2, -1))

    if not pad:
        energy_a = energy(spectrum_a)
    energy_b = energy(spectrum_b)
    blank_a = energy_a / (window * window) <= 1e-20 * mean_a ** 2 + 1e-300
    blank_b = energy_b / n_b <= 1e-20 * mean_b ** 2 + 1e-300
    blank = blank_a | blank_b
    # a blank window's plane is zero (not its rounding noise over a tiny norm), so that it adds
    # nothing to an ensemble sum of planes
    denom = jnp.sqrt(energy_a * energy_b)
    scale = jnp.where(blank | (denom <= 0), 0.0, 1.0 / jnp.where(denom > 0, denom, 1.0))
    # a's mean removed: its zero-frequency bin (zero already when a was centred beforehand)
    spectrum = jnp.where(zero_frequency, 0.0, jnp.conj(spectrum_a) * spectrum_b)
    if size % 2 == 0:
        scale = scale[..., None, None] * (1 - 2 * ((ky + kx) % 2))
        corr = jnp.fft.irfft2(spectrum * scale, s=(size, size))
    else:
        corr = jnp.fft.irfft2(spectrum, s=(size, size)) * scale[..., None, None]
        corr = jnp.fft.fftshift(corr, axes=(-2, -1))
    return corr, blank


@functools.partial(jax.jit, static_argnames=("size", "step", "window", "linear", "normalize"))
def _planes_from_images(a, b, fluid_a, fluid_b, *, size, step, window, linear, normalize):
    """Correlation planes (ny, nx, S, S) and blank flags (ny, nx) straight from the frames: the
    windows are cut inside the compiled code, one row of the grid at a time."""
    per_row = functools.partial(_row_planes, window=window, linear=linear, normalize=normalize)
    return _over_window_rows(per_row, (a, b, fluid_a, fluid_b), size, step)


@functools.partial(jax.jit, static_argnames=("size", "step", "window", "linear", "normalize",
                                             "gauss", "width", "n_rows"))
def _displacements_from_images(a, b, fluid_a, fluid_b, first_row=0, *, size, step, window, linear,
                               normalize, gauss, width, n_rows=None):
    """Peak displacement dx, dy, peak ratio and blank flags (each (n_rows, nx)) straight from the
    frames, for the rows ``first_row ...`` of the window grid (all by default): correlation and
    peak search fused per row of windows, so no plane leaves the cache."""

    def per_row(wa, wb, fa, fb):
        planes, blank = _row_planes(wa, wb, fa, fb, window=window, linear=linear,
                                    normalize=normalize)
        return _peak_search(planes, gauss=gauss, width=width) + (blank,)

    return _over_window_rows(per_row, (a, b, fluid_a, fluid_b), size, step, first_row, n_rows)


# --------------------------------------------------------------------------------------------
# both cores: strips of the window grid on threads
# --------------------------------------------------------------------------------------------

_MAX_STRIPS = 8  # at most this many concurrent strips, however many cores
_POOL: list[ThreadPoolExecutor] = []


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _n_strips() -> int:
    """Strips of grid rows per pass: one per core of this process on the CPU backend (at most
    8), one elsewhere (a GPU runs a whole pass at once). Fixed for the process, so that the
    compiled kernels do not change with the machine's load."""
    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(_cores(), _MAX_STRIPS))


#: (wall, CPU) times of this process at import and at recent calls of :func:`_in_parallel` (s)
_OWN_CPU: list[tuple[float, float]] = [(time.monotonic(), time.process_time())]
_OWN_WINDOW = 60.0  # s, the span of the 1-minute load average


def _own_load() -> float:
    """This process's mean number of busy cores (all its threads) over about the last minute:
    its own share of the load average, from the process CPU clock between calls."""
    now, cpu = time.monotonic(), time.process_time()
    _OWN_CPU.append((now, cpu))
    while len(_OWN_CPU) > 2 and now - _OWN_CPU[1][0] >= _OWN_WINDOW:
        _OWN_CPU.pop(0)
    then, cpu_then = _OWN_CPU[0]
    return (cpu - cpu_then) / (now - then) if now - then > 1.0 else 0.0


def _in_parallel() -> bool:
    """Whether to run the strips (and the two frames of a deformation) concurrently on threads:
    unless the other processes' load (the 1-minute load average less this process's own busy
    cores, :func:`_own_load`) is at least twice the cores.

    XLA's CPU FFT and the compiled row loop each run on one core, and two executables called
    from two threads do run at the same time (both XLA worker threads busy in 90 % of 10 ms
    samples), where two independent loops in one program ran one after the other. Two threads
    also win a larger share of cores that other processes keep busy (2 cores, others' load
    2.2-2.5: the multi-pass 1.37x faster by minima on threads than in turn, 3.2-4.3: 1.8x;
    session 12). On a saturated machine the threads are a lottery (2 cores at load average 7,
    1024x1024: one run 1.42x faster than one strip, another 1.17x slower for a single pass and
    1.34x for the multi-pass: the strips wait for each other's time slices; 6.3-7.2: the same
    within the noise), so there they run in turn. The load average counts this process's own
    threads too: a rule on the raw load average turned the threads off against the process's
    own earlier passes (a 2-core machine with nothing else running, load average 2.3 from the
    benchmark itself: the multi-pass 1.87x slower in turn than on threads, benchmarks/piv.py).
    """
    if _n_strips() < 2:
        return False
    own = _own_load()
    try:
        others = max(0.0, os.getloadavg()[0] - own)
    except (AttributeError, OSError):  # no load average on this system
        return True
    return others < 2 * _cores()


def _run_concurrently(calls, while_waiting=None):
    """Results of the thunks ``calls``, each run on a thread of a shared pool until its arrays
    are ready; ``while_waiting()`` runs on the calling thread meanwhile."""
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=_MAX_STRIPS, thread_name_prefix="piv"))
    futures = [_POOL[0].submit(lambda call=call: jax.block_until_ready(call())) for call in calls]
    if while_waiting is not None:
        while_waiting()
    return [future.result() for future in futures]


def _displacements(a, b, fluid_a, fluid_b, *, size, step, while_waiting=None, **options):
    """:func:`_displacements_from_images` over the whole window grid as numpy arrays (ny, nx),
    split into equal strips of grid rows, one per core, computed concurrently when cores are
    idle (:func:`_in_parallel`), in turn otherwise.

    Every strip has the same number of rows (the last one starts early and repeats a few rows of
    its neighbour), so one compiled kernel serves them all; each row is computed by the same code
    as in a single call, so the result does not depend on the number of strips.
    """
    ny, _ = _grid_1d(a.shape[0], size, step)
    n_strips = min(_n_strips(), ny)
    if n_strips == 1:
        out = _displacements_from_images(a, b, fluid_a, fluid_b, size=size, step=step, **options)
        if while_waiting is not None:  # the call was dispatched asynchronously
            while_waiting()
        return [np.asarray(o) for o in out]
    rows = -(-ny // n_strips)
    starts = sorted({min(k * rows, ny - rows) for k in range(n_strips)})
    images = jax.device_put((a, b, fluid_a, fluid_b))  # once, not once per strip

    def strip(first):
        return lambda: _displacements_from_images(*images, first, size=size, step=step,
                                                  n_rows=rows, **options)

    calls = [strip(first) for first in starts]
    if _in_parallel():
        parts = _run_concurrently(calls, while_waiting)
    else:  # in turn, dispatched asynchronously
        parts = [call() for call in calls]
        if while_waiting is not None:
            while_waiting()
    out = [np.empty((ny,) + part.shape[1:], part.dtype) for part in parts[0]]
    for first, part in zip(starts, parts):
        for whole, piece in zip(out, part):
            whole[first:first + rows] = piece
    return out


def _planes_core(wa, wb, fluid_a, fluid_b, *, window, linear, normalize):
    """Correlation planes of stacks of windows (N, S, S); zero displacement at [S//2, S//2]."""
    size = wa.shape[-1]
    pad = (size - window) // 2
    box = jnp.zeros((size, size)).at[pad:size - pad, pad:size - pad].set(1.0)
    wgt_a = fluid_a * box
    wgt_b = fluid_b

    def prepare(w, wgt, region):
        n = jnp.sum(wgt, axis=(-2, -1), keepdims=True)
        mean = jnp.sum(wgt * w, axis=(-2, -1), keepdims=True) / jnp.maximum(n, 1.0)
        dev = wgt * (w - mean)
        var = jnp.sum(dev * dev, axis=(-2, -1)) / jnp.maximum(n[..., 0, 0], 1.0)
        if normalize:
            filled = dev
        else:
            filled = region * jnp.where(wgt > 0, w, mean)
        blank = (n[..., 0, 0] < 1) | (var <= 1e-20 * mean[..., 0, 0] ** 2 + 1e-300)
        return filled, jnp.sum(dev * dev, axis=(-2, -1)), blank

    a, ea, blank_a = prepare(wa, wgt_a, box)
    b, eb, blank_b = prepare(wb, wgt_b, 1.0)
    if linear:
        shape = (2 * size, 2 * size)
        fa = jnp.fft.rfft2(a, s=shape)
        fb = jnp.fft.rfft2(b, s=shape)
        corr = jnp.fft.irfft2(jnp.conj(fa) * fb, s=shape)
        corr = jnp.fft.fftshift(corr, axes=(-2, -1))
        lo = size - size // 2
        corr = corr[..., lo:lo + size, lo:lo + size]
    else:
        fa = jnp.fft.rfft2(a)
        fb = jnp.fft.rfft2(b)
        corr = jnp.fft.irfft2(jnp.conj(fa) * fb, s=(size, size))
        corr = jnp.fft.fftshift(corr, axes=(-2, -1))
    if normalize:
        denom = jnp.sqrt(ea * eb)[..., None, None]
        corr = jnp.where(denom > 0, corr / jnp.where(denom > 0, denom, 1.0), 0.0)
    return corr, blank_a | blank_b


@functools.partial(jax.jit, static_argnames=("gauss", "width"))
def _peak_core(planes, *, gauss, width):
    return _peak_search(planes, gauss=gauss, width=width)


def _peak_search(planes, *, gauss, width):
    """Sub-pixel peak and peak ratio of planes (N, H, W); see :func:`peak_displacement`."""
    h, w = planes.shape[-2:]
    flat = planes.reshape(-1, h * w)
    # first index of the maximum, as jnp.argmax gives it, from two plain reductions: XLA's CPU
    # argmax (a variadic reduction) is several times slower than max followed by a masked min
    top = jnp.max(flat, axis=-1, keepdims=True)
    idx = jnp.min(jnp.where(flat == top, jnp.arange(h * w), h * w), axis=-1)
    i, j = idx // w, idx % w
    rows = jnp.arange(flat.shape[0])

    def at(di, dj):
        return flat[rows, jnp.clip(i + di, 0, h - 1) * w + jnp.clip(j + dj, 0, w - 1)]

    c = at(0, 0)

    def offset(cm, cp):
        den_p = 2 * cm - 4 * c + 2 * cp
        para = jnp.where(den_p != 0, (cm - cp) / jnp.where(den_p != 0, den_p, 1.0), 0.0)
        if not gauss:
            return para
        ok = (cm > 0) & (c > 0) & (cp > 0)
        lm = jnp.log(jnp.where(ok, cm, 1.0))
        l0 = jnp.log(jnp.where(ok, c, 1.0))
        lp = jnp.log(jnp.where(ok, cp, 1.0))
        den_g = 2 * lm - 4 * l0 + 2 * lp
        gau = jnp.where(den_g != 0, (lm - lp) / jnp.where(den_g != 0, den_g, 1.0), 0.0)
        return jnp.where(ok, gau, para)

    border = (i == 0) | (i == h - 1) | (j == 0) | (j == w - 1)
    dy = jnp.where(border, jnp.nan, i + offset(at(-1, 0), at(1, 0)) - h // 2)
    dx = jnp.where(border, jnp.nan, j + offset(at(0, -1), at(0, 1)) - w // 2)
    ii = jnp.arange(h)[None, :, None]
    jj = jnp.arange(w)[None, None, :]
    excluded = (jnp.abs(ii - i[:, None, None]) <= width) & (jnp.abs(jj - j[:, None, None]) <= width)
    second = jnp.max(jnp.where(excluded, -jnp.inf, flat.reshape(-1, h, w)), axis=(-2, -1))
    snr = jnp.where(second > 0, c / jnp.where(second > 0, second, 1.0), jnp.inf)
    snr = jnp.where(c > 0, snr, 0.0)
    return dx, dy, snr


# --------------------------------------------------------------------------------------------
# public building blocks
# --------------------------------------------------------------------------------------------


def _interpolate_predictor(predictor: VectorField, xq, yq) -> tuple[np.ndarray, np.ndarray]:
    """A field on a regular grid evaluated at points (xq, yq) by a cubic spline.

    Beyond the outermost grid points the field is continued linearly (odd reflection of two rows
    and columns), so a uniform gradient stays uniform up to the image edges; further out it is held.
    """
    if not isinstance(predictor, VectorField):
        raise ValueError(f"predictor must be a VectorField, got {type(predictor).__name__}")
    if predictor.unit != "px":
        raise ValueError(f"predictor must be in pixels (unit='px'), got unit={predictor.unit!r}")
    x = np.asarray(predictor.x, dtype=float)
    y = np.asarray(predictor.y, dtype=float)
    u = np.asarray(predictor.u, dtype=float)
    v = np.asarray(predictor.v, dtype=float)
    if u.ndim != 2:
        raise ValueError(f"predictor must be a 2-D grid, got shape {u.shape}")
    u, v = _fill_nan(u, v)
    xs, ys = x[0], y[:, 0]
    dxs = xs[1] - xs[0] if xs.size > 1 else 1.0
    dys = ys[1] - ys[0] if ys.size > 1 else 1.0
    pad = 2 if min(u.shape) >= 3 else 0
    coords = [(yq - ys[0]) / dys + pad, (xq - xs[0]) / dxs + pad]
    order = 3 if min(u.shape) >= 4 else 1
    out = []
    for comp in (u, v):
        if pad:
            comp = np.pad(comp, pad, mode="reflect", reflect_type="odd")
        out.append(ndimage.map_coordinates(comp, coords, order=order, mode="nearest"))
    return out[0], out[1]


def _pixel_factors(shape, predictor: VectorField):
    """The predictor at every pixel as ``(W_rows @ u @ W_cols^T, W_rows @ v @ W_cols^T)``: the
    factors ``(W_rows, u, v, W_cols)`` (NaNs of u, v filled), or None for a grid smaller than
    4 x 4 (not a cubic spline, see :func:`_interpolate_predictor`).

    The same cubic spline as :func:`_interpolate_predictor`, evaluated separably: the tensor-product
    spline on a tensor-product set of points is ``W_rows @ field @ W_cols^T``, with the 1-D
    interpolation weights W obtained by interpolating unit vectors (map_coordinates is linear).
    """
    if not isinstance(predictor, VectorField) or np.ndim(predictor.u) != 2 or min(
            np.shape(predictor.u)) < 4:
        return None
    _interpolate_predictor(predictor, np.zeros(1), np.zeros(1))  # validates the predictor
    x = np.asarray(predictor.x, dtype=float)[0]
    y = np.asarray(predictor.y, dtype=float)[:, 0]
    u, v = _fill_nan(np.asarray(predictor.u, dtype=float), np.asarray(predictor.v, dtype=float))
    pad = 2

    def weights(grid, n_out):
        coords = (np.arange(n_out, dtype=float) - grid[0]) / (grid[1] - grid[0]) + pad
        n = grid.size + 2 * pad
        # Odd reflection of the padding is linear in the data: build it as a matrix too.
        padding = np.pad(np.eye(grid.size), ((pad, pad), (0, 0)), mode="reflect",
                         reflect_type="odd")
        # Row j of the identity interpolated at every coordinate, all rows in one call: at the
        # integer row j the spline along the rows reproduces row j (an interpolating spline).
        unit, at = np.meshgrid(np.arange(n, dtype=float), coords, indexing="ij")
        basis = ndimage.map_coordinates(np.eye(n), [unit, at], order=3, mode="nearest").T
        return basis @ padding  # (n_out, grid.size)

    return weights(y, shape[0]), u, v, weights(x, shape[1])


def _pixel_displacement(shape, predictor: VectorField) -> tuple[np.ndarray, np.ndarray]:
    """The predictor at every pixel (numpy arrays of ``shape``; see :func:`_pixel_factors`)."""
    factors = _pixel_factors(shape, predictor)
    if factors is None:
        rows, cols = np.indices(shape, dtype=float)
        return _interpolate_predictor(predictor, cols, rows)
    w_rows, u, v, w_cols = factors
    return w_rows @ u @ w_cols.T, w_rows @ v @ w_cols.T


@jax.jit
def _half_shifts(w_rows, u, v, w_cols):
    """The shifts of the two frames' samples, minus and plus half the predictor at every pixel
    (rows and columns of frame a, rows and columns of frame b), from :func:`_pixel_factors`:
    computed where the deformation runs, so no image-sized array crosses from the host."""
    du = w_rows @ u @ w_cols.T
    dv = w_rows @ v @ w_cols.T
    return -0.5 * dv, -0.5 * du, 0.5 * dv, 0.5 * du


def _fill_nan(u, v):
    """Fill NaNs from valid neighbours (for a predictor); what cannot be filled becomes 0."""
    bad = np.isnan(u) | np.isnan(v)
    if bad.any():
        if bad.all():
            return np.zeros_like(u), np.zeros_like(v)
        u, v = replace_outliers(u, v, bad)
        u = np.nan_to_num(u)
        v = np.nan_to_num(v)
    return u, v


class _Pair:
    """An image pair with its spline coefficients, so that each pass interpolates without
    filtering again."""

    def __init__(self, a, b, mask, order=5):
        self.a, self.b, self.mask, self.order = a, b, mask, order
        self._coef = None

    def prefilter(self):
        """Compute the B-spline coefficients of both frames (once; on the device for the orders
        :mod:`piv._deform` resamples, so that every pass uses them without a copy)."""
        if self._coef is None:
            order = self.order
            if order in _deform.ORDERS:
                self._coef = [jax.device_put(_deform.spline_coefficients(f, order))
                              for f in (self.a, self.b)]
            else:
                self._coef = [ndimage.spline_filter(f, order=order, mode="mirror")
                              for f in (self.a, self.b)]

    def deformed(self, predictor):
        """Frames sampled at p -+ d/2 (a at p - d/2, b at p + d/2) with d the predictor at every
        pixel, and the deformed masks."""
        order = self.order
        self.prefilter()
        signs = (-0.5, 0.5)
        masks = [None, None]
        factors = _pixel_factors(self.a.shape, predictor)
        if factors is not None:  # built where the deformation runs: no image-sized host copy
            half = _half_shifts(*factors)
            shifts = [half[:2], half[2:]]
        else:
            du, dv = _pixel_displacement(self.a.shape, predictor)
            shifts = [(sign * dv, sign * du) for sign in signs]

        def sampled_at(shift):
            """The pixel coordinates (rows, cols) shifted by ``shift`` = (rows, cols), on the host:
            the masks and the non-spline orders are resampled by scipy (the same shifts as the
            frames: the predictor at every pixel is evaluated once)."""
            rows, cols = np.indices(self.a.shape, dtype=float)
            return np.stack([rows + np.asarray(shift[0]), cols + np.asarray(shift[1])])

        def deform_masks():
            if self.mask is not None:
                masks[:] = [ndimage.map_coordinates(self.mask.astype(float), sampled_at(shift),
                                                    order=1, mode="nearest") > 0.5
                            for shift in shifts]

        if order not in _deform.ORDERS:
            frames = [ndimage.map_coordinates(coef, sampled_at(shift), order=order, mode="mirror",
                                              prefilter=False)
                      for coef, shift in zip(self._coef, shifts)]
            deform_masks()
            return frames[0], masks[0], frames[1], masks[1]
        calls = [functools.partial(_deform.resample, coef, shift_y, shift_x, order=order)
                 for coef, (shift_y, shift_x) in zip(self._coef, shifts)]
        if _in_parallel():  # both frames at once, one core each; the masks meanwhile
            frames = _run_concurrently(calls, while_waiting=deform_masks)
        else:  # dispatched asynchronously; the masks meanwhile
            frames = [call() for call in calls]
            deform_masks()
        return frames[0], masks[0], frames[1], masks[1]


def _pass_inputs(pair: _Pair, window, step, search, predictor):
    """Frames (deformed by the predictor, if any), fluid weights (None without a mask) and the
    masked fraction (ny, nx) of every interrogation window, for one pass."""
    a, b, mask = pair.a, pair.b, pair.mask
    mask_a = mask_b = mask
    if predictor is not None:
        a, mask_a, b, mask_b = pair.deformed(predictor)
    ny, _ = _grid_1d(a.shape[0], search, step)
    nx, _ = _grid_1d(a.shape[1], search, step)
    pad = (search - window) // 2
    if mask is None:
        fluid_a = fluid_b = None
        masked = np.zeros((ny, nx))
    else:
        inner = _windows(mask, search, step)[..., pad:search - pad, pad:search - pad]
        masked = inner.mean(axis=(-2, -1))
        fluid_a = (~mask_a).astype(float)
        fluid_b = (~mask_b).astype(float)
    return a, b, fluid_a, fluid_b, masked  # float64 numpy arrays, or JAX arrays once deformed


def _planes(pair: _Pair, window, step, search, correlation, normalize, predictor):
    a, b, fluid_a, fluid_b, masked = _pass_inputs(pair, window, step, search, predictor)
    corr, blank = _planes_from_images(
        a, b, fluid_a, fluid_b, size=search, step=step, window=window,
        linear=correlation == "linear", normalize=bool(normalize))
    xc, yc = _centres(a.shape, search, step)
    return xc, yc, corr, masked, np.asarray(blank)


def correlation_planes(frame_a, frame_b, window, step, *, mask=None, correlation="circular",
                       normalize=True, predictor=None, search=None, deformation_order=5):
    """Cross-correlation planes of every interrogation window of an image pair.

    The building block of :func:`correlate`, exposed so that planes of many image pairs can be
    summed (ensemble correlation) before :func:`peak_displacement` searches the peak.

    Contract: plane ``(i, j)`` belongs to the window centred at ``(x[i, j], y[i, j])`` (see
    :func:`window_centres`); its element ``[H//2 + dy, W//2 + dx]`` is the correlation at the
    integer displacement ``(dx, dy)`` of ``frame_b`` relative to ``frame_a`` (dx right, dy down), so
    zero displacement sits at index ``[H//2, W//2]``. With ``normalize=True`` each plane is divided
    by the product of the two windows' norms (after mean subtraction), so a perfect match at an
    integer shift gives 1 and planes of different pairs carry equal weight when summed. Masked
    pixels (``mask`` True) are set to the window mean, so they do not contribute. When a
    ``predictor`` is given, both frames are first deformed by minus/plus half of the predicted
    displacement (per pixel, B-spline of order ``deformation_order``), so the planes measure the
    *residual* displacement about the predictor; add the predictor at the window centres to get
    the total.

    Parameters
    ----------
    frame_a, frame_b : array, shape (H, W)
        The two frames, finite, same shape.
    window : int
        Interrogation window size in pixels (>= 4).
    step : int
        Grid spacing in pixels (> 0).
    mask : bool array, shape (H, W), optional
        True where there is no fluid (e.g. the filament).
    correlation : {"circular", "linear"}
        ``"circular"``: FFT of the windows as they are (periodic wrap-around).
        ``"linear"``: windows zero-padded to twice their size (no wrap-around), cropped back to
        ``H x W`` around zero displacement.
    normalize : bool
        Subtract each window's mean and normalise the plane (see above).
    predictor : VectorField, optional
        A displacement field in pixels on a regular grid (e.g. the previous pass), interpolated to
        every pixel to deform the frames. NaNs are filled from neighbours first.
    search : int, optional
        Search-area size in ``frame_b`` (>= window, same parity). The window of ``frame_a`` is
        zero-padded to this size; the grid is laid out for the search area. Default: ``window``.
    deformation_order : int in 1..5
        Order of the B-spline that resamples the frames when a ``predictor`` is given (as
        :func:`scipy.ndimage.map_coordinates` with ``mode="mirror"``). The default 5 (quintic)
        keeps the interpolation's phase error below ~0.003 px for 3 px particles; 3 (cubic)
        leaves a ~0.01 px over-estimate.

    Returns
    -------
    x, y : ndarray, shape (ny, nx)
        Window centres, pixels.
    planes : ndarray, shape (ny, nx, S, S), float64
        Correlation planes, ``S = search`` (``window`` by default).
    masked_fraction : ndarray, shape (ny, nx)
        Fraction of each interrogation window covered by the mask (0 without a mask).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = rng.random((64, 64))
    >>> b = np.roll(a, (2, 3), axis=(0, 1))      # pattern moved 3 px right, 2 px down
    >>> x, y, planes, frac = correlation_planes(a, b, window=32, step=16)
    >>> planes.shape
    (3, 3, 32, 32)
    >>> np.unravel_index(planes[1, 1].argmax(), (32, 32))   # [16 + dy, 16 + dx]
    (np.int64(18), np.int64(19))
    """
    a, b = _check_pair(frame_a, frame_b)
    m = _check_mask(mask, a.shape)
    window, step, search = _check_grid(a.shape, window, step, search)
    _check_choice(correlation, "correlation", _CORRELATIONS)
    _check_choice(deformation_order, "deformation_order", (1, 2, 3, 4, 5))
    xc, yc, planes, masked, _ = _planes(_Pair(a, b, m, deformation_order), window, step, search,
                                        correlation, normalize, predictor)
    return xc, yc, np.asarray(planes), masked


def _check_choice(value, name, choices):
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def peak_displacement(planes, subpixel="gauss"):
    """Displacement and peak ratio from correlation planes.

    Finds the highest element of each plane and refines it with a three-point estimator along each
    axis: ``"gauss"`` fits a Gaussian through the peak and its two neighbours (falling back to a
    parabola when any of the three is <= 0), ``"parabolic"`` always fits a parabola. A peak on the
    plane's border cannot be refined and gives NaN. The peak ratio is the first peak over the
    highest value outside a (2*2 + 1)^2 exclusion zone around it (``inf`` when that is <= 0, ``0``
    when the first peak is <= 0, e.g. a blank window).

    Parameters
    ----------
    planes : array, shape (..., H, W)
        Correlation planes with zero displacement at ``[H//2, W//2]`` (as returned by
        :func:`correlation_planes`, possibly summed over many image pairs). Must be finite.
    subpixel : {"gauss", "parabolic"}

    Returns
    -------
    dx, dy : ndarray, shape (...)
        Displacement in pixels, dx to the right (columns), dy down (rows).
    snr : ndarray, shape (...)
        Peak ratio (first / second peak).

    Examples
    --------
    >>> yy, xx = np.mgrid[:32, :32]
    >>> plane = np.exp(-((xx - 16.3) ** 2 + (yy - 14.8) ** 2) / 4.0)
    >>> dx, dy, snr = peak_displacement(plane)
    >>> print(f"{float(dx):.2f} {float(dy):.2f}")
    0.30 -1.20
    """
    p = np.asarray(planes, dtype=np.float64)
    if p.ndim < 2 or min(p.shape[-2:]) < 3:
        raise ValueError(f"planes must have shape (..., H, W) with H, W >= 3, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("planes contain NaN or infinite values")
    _check_choice(subpixel, "subpixel", _SUBPIXEL)
    lead = p.shape[:-2]
    dx, dy, snr = _peak_core(p.reshape(-1, *p.shape[-2:]), gauss=subpixel == "gauss",
                             width=_EXCLUSION)
    return (np.asarray(dx).reshape(lead), np.asarray(dy).reshape(lead),
            np.asarray(snr).reshape(lead))


# --------------------------------------------------------------------------------------------
# correlate
# --------------------------------------------------------------------------------------------


def _as_passes(window, step, search):
    if isinstance(window, (Sequence, np.ndarray)) and not isinstance(window, str):
        windows = list(window)
        if not windows:
            raise ValueError("window must be an int or a non-empty tuple of ints")
    else:
        windows = [window]
    n = len(windows)

    def expand(value, name):
        if isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, str):
            values = list(value)
            if len(values) != n:
                raise ValueError(f"{name} has {len(values)} entries but window has {n} passes")
            return values
        return [value] * n

    return windows, expand(step, "step"), expand(search, "search")


def _validate_field(u, v, snr, usable, *, median_threshold, median_eps, std_threshold,
                    snr_threshold):
    """Outliers among the usable vectors (not masked, finite)."""
    uu = np.where(usable, u, np.nan)
    vv = np.where(usable, v, np.nan)
    bad = np.zeros(u.shape, dtype=bool)
    if median_threshold is not None:
        bad |= normalized_median_test(uu, vv, threshold=median_threshold, eps=median_eps)
    if std_threshold is not None:
        bad |= global_std_filter(uu, vv, std_threshold)
    if snr_threshold is not None:
        bad |= snr_filter(snr, snr_threshold)
    return bad & usable


def _one_pass(pair, window, step, search, predictor, *, correlation, normalize, subpixel,
              mask_fraction, validate, replace, vopts, while_waiting=None):
    a, b, fluid_a, fluid_b, masked = _pass_inputs(pair, window, step, search, predictor)
    # the host work of while_waiting overlaps the compiled pass
    u, v, snr, blank = _displacements(
        a, b, fluid_a, fluid_b, size=search, step=step, window=window,
        linear=correlation == "linear", normalize=bool(normalize), gauss=subpixel == "gauss",
        width=_EXCLUSION, while_waiting=while_waiting)
    xc, yc = _centres(a.shape, search, step)
    shape = xc.shape
    if predictor is not None:
        pu, pv = _interpolate_predictor(predictor, xc, yc)
        u = u + pu
        v = v + pv
    is_masked = (masked > mask_fraction) | (masked >= 1.0)  # no fluid at all: always masked
    blank = blank & ~is_masked
    flags = np.full(shape, FLAG_VALID, dtype=np.int8)
    failed = (~np.isfinite(u) | ~np.isfinite(v) | blank) & ~is_masked
    usable = ~is_masked & ~failed
    if validate:
        bad = _validate_field(u, v, snr, usable, **vopts) | failed
    else:
        bad = failed
    u = np.where(is_masked | bad, np.nan, u)
    v = np.where(is_masked | bad, np.nan, v)
    snr = np.where(is_masked, np.nan, np.where(blank, 0.0, snr))
    if replace and bad.any():
        u, v = replace_outliers(u, v, bad)
        filled = bad & np.isfinite(u)
        flags[filled] = FLAG_REPLACED
        flags[bad & ~filled] = FLAG_INVALID
    else:
        flags[bad] = FLAG_INVALID
    flags[is_masked] = FLAG_MASKED
    field = VectorField(x=xc, y=yc, u=u, v=v, flags=flags, snr=snr, unit="px")
    return field, int(blank.sum())


def correlate(frame_a, frame_b, window=48, step=16, mask=None, *, correlation="circular",
              normalize=True, subpixel="gauss", mask_fraction=0.5, validate=True,
              median_threshold=2.0, median_eps=0.1, std_threshold=None, snr_threshold=None,
              replace=True, search=None, deformation_order=5):
    """Particle image velocimetry of one image pair by FFT cross-correlation.

    With an int ``window`` this is a single pass: every interrogation window of ``frame_a`` is
    correlated with the same window of ``frame_b`` (batched FFTs in one compiled call) and the
    peak is located to sub-pixel precision. With tuples, e.g.
    ``window=(96, 48, 48), step=(32, 16, 16)``, it is multi-pass window deformation: each pass
    interpolates the previous pass's validated and replaced field to every pixel (cubic spline),
    deforms *both* frames symmetrically by minus/plus half that displacement (B-spline of order
    ``deformation_order``, quintic by default, as :func:`scipy.ndimage.map_coordinates` with
    ``mode="mirror"``), correlates and adds the residual to the predictor. Validation and
    replacement run after every pass. Each pass is one compiled correlation call (and one
    deformation call per frame) whose shapes depend only on the image shape, window, step and
    search, so passes with equal settings and later calls on images of the same shape reuse the
    compiled code. Window deformation removes the sub-pixel bias of single-pass FFT PIV (its peak
    is pulled towards zero displacement by the loss of particle pairs, up to ~0.1 px) and resolves
    velocity gradients.

    Parameters
    ----------
    frame_a, frame_b : array, shape (H, W)
        First and second frame, finite, same shape (any real dtype; computed in float64).
    window : int or tuple of int
        Interrogation window size in pixels per pass (>= 4).
    step : int or tuple of int
        Grid spacing per pass in pixels (> 0); an int applies to every pass.
    mask : bool array, shape (H, W), optional
        True where there is no fluid (e.g. the filament). Windows whose masked fraction exceeds
        ``mask_fraction`` (and windows without any fluid) get ``FLAG_MASKED`` and NaN u, v; masked
        pixels of the other windows are set to the window mean so they do not contribute to the
        correlation.
    correlation : {"circular", "linear"}
        Plain FFT correlation or zero-padded (linear) correlation, see :func:`correlation_planes`.
    normalize : bool
        Mean subtraction and normalisation of every window.
    subpixel : {"gauss", "parabolic"}
        Three-point peak estimator; ``"gauss"`` falls back to a parabola where a neighbour is <= 0.
    mask_fraction : float in [0, 1]
        Largest masked fraction of a window that still gives a vector.
    validate : bool
        Run the normalised median test (and the optional filters below) on the final pass.
        Between passes validation always runs.
    median_threshold, median_eps : float
        Threshold and noise level of :func:`normalized_median_test` (``None`` switches it off).
    std_threshold : float, optional
        Reject vectors further than this many standard deviations from the mean
        (:func:`global_std_filter`).
    snr_threshold : float, optional
        Reject vectors whose peak ratio is below this (:func:`snr_filter`).
    replace : bool
        Replace rejected vectors of the final pass by local interpolation
        (:func:`replace_outliers`, ``FLAG_REPLACED``); otherwise they are NaN with ``FLAG_INVALID``.
    search : int or tuple of int, optional
        Search-area size in ``frame_b`` per pass (>= window). Default: the window size.
    deformation_order : int in 1..5
        B-spline order of the image deformation (passes after the first). Quintic by default:
        cubic (the default of ``openpiv.windef``, ``interpolation_order=3``) over-estimates
        displacements of small (3 px) particles by ~0.01 px through its phase error (up to
        0.014 px bias in the sub-pixel sweep of the tests, beyond the 0.01 px target), quintic by
        < 0.003 px. Cubic saves ~10 % of the time of a 1024x1024 three-pass run.

    Returns
    -------
    VectorField
        ``unit="px"``: x, y the window centres in pixels, u, v in pixels per frame (u right,
        v down), ``flags`` (``FLAG_VALID``, ``FLAG_REPLACED``, ``FLAG_MASKED``, ``FLAG_INVALID``)
        and ``snr`` (peak ratio of the last pass; NaN for masked windows).

    Warns
    -----
    RuntimeWarning
        When some windows are blank (constant, e.g. empty or saturated): their vectors are invalid.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> a = ndimage.gaussian_filter(rng.random((128, 128)), 1.0)
    >>> b = np.roll(a, (1, 2), axis=(0, 1))        # pattern moved 2 px right, 1 px down
    >>> f = correlate(a, b, window=32, step=16)    # one pass: pulled towards zero (loss of pairs)
    >>> print(f"{np.median(f.u):.2f} {np.median(f.v):.2f}")
    1.94 0.94
    >>> f = correlate(a, b, window=(64, 32, 32), step=16)   # window deformation removes the bias
    >>> print(f"{np.median(f.u):.2f} {np.median(f.v):.2f}")
    2.00 1.00
    """
    a, b = _check_pair(frame_a, frame_b)
    m = _check_mask(mask, a.shape)
    _check_choice(correlation, "correlation", _CORRELATIONS)
    _check_choice(subpixel, "subpixel", _SUBPIXEL)
    _check_choice(deformation_order, "deformation_order", (1, 2, 3, 4, 5))
    if not 0.0 <= float(mask_fraction) <= 1.0:
        raise ValueError(f"mask_fraction must lie in [0, 1], got {mask_fraction}")
    for name, val in (("median_threshold", median_threshold), ("std_threshold", std_threshold),
                      ("snr_threshold", snr_threshold)):
        if val is not None and not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive number or None, got {val!r}")
    windows, steps, searches = _as_passes(window, step, search)
    grids = [_check_grid(a.shape, w, s, q) for w, s, q in zip(windows, steps, searches)]
    vopts = dict(median_threshold=median_threshold, median_eps=median_eps,
                 std_threshold=std_threshold, snr_threshold=snr_threshold)
    pair = _Pair(a, b, m, deformation_order)
    field = None
    n_blank = 0
    for k, (w, s, q) in enumerate(grids):
        last = k == len(grids) - 1
        field, n_blank = _one_pass(
            pair, w, s, q, field, correlation=correlation, normalize=normalize,
            subpixel=subpixel, mask_fraction=mask_fraction,
            validate=validate if last else True, replace=replace if last else True,
            vopts=vopts if last or median_threshold is not None else
            dict(vopts, median_threshold=2.0),
            # the spline prefilter of the frames runs while the first pass computes
            while_waiting=pair.prefilter if k == 0 and len(grids) > 1 else None)
    if n_blank:
        warnings.warn(f"{n_blank} interrogation window(s) are blank (constant intensity, e.g. "
                      "empty or saturated); their vectors are flagged invalid", RuntimeWarning,
                      stacklevel=2)
    return field
