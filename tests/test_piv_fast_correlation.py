"""The fast paths of piv.correlate (issue 16) against the reference computations they replace.

- Unmasked normalised planes (:func:`piv._correlate._planes_unmasked`: only frame a loses its
  mean, normalisation and centring applied to the spectrum) against the general
  :func:`piv._correlate._planes_core`, on windows cut independently with numpy.
- The window grid split into strips computed concurrently (one per core) against one call over
  the whole grid, single pass and window deformation (both frames resampled concurrently).

Tolerances: planes 1e-10 (normalised planes are <= 1 in magnitude), displacements 1e-9 px (far
above round-off, far below any effect on a measurement).
"""

import warnings

import numpy as np
import pytest
from scipy import ndimage

import piv
from piv import _correlate

TOL_PX = 1e-9


def smooth_noise(shape, seed):
    rng = np.random.default_rng(seed)
    return ndimage.gaussian_filter(rng.random(shape), 1.0)


@pytest.fixture(scope="module")
def pair():
    """A random pattern and its copy moved by (2.4, -1.3) px (Fourier shift, periodic)."""
    a = smooth_noise((160, 144), 0)
    b = ndimage.fourier_shift(np.fft.fft2(a), (-1.3, 2.4))
    return a, np.real(np.fft.ifft2(b))


def reference_planes(a, b, window, step, search):
    """Planes of the general path, windows cut by numpy (sliding_window_view)."""
    wa = _correlate._windows(a, search, step)
    wb = _correlate._windows(b, search, step)
    ny, nx = wa.shape[:2]
    ones = np.ones((1, search, search))
    planes, blank = _correlate._planes_core(
        wa.reshape(-1, search, search), wb.reshape(-1, search, search), ones, ones,
        window=window, linear=False, normalize=True)
    return (np.asarray(planes).reshape(ny, nx, search, search),
            np.asarray(blank).reshape(ny, nx))


@pytest.mark.parametrize("window, step, search", [(32, 16, 32), (33, 11, 33), (24, 16, 36)],
                         ids=["even", "odd", "search-area"])
def test_unmasked_planes_equal_the_general_path(pair, window, step, search):
    a, b = pair
    _, _, planes, _ = piv.correlation_planes(a, b, window, step, search=search)
    ref, blank = reference_planes(a, b, window, step, search)
    assert not blank.any()
    assert np.abs(ref).max() > 0.5  # a real correlation peak, not an empty comparison
    np.testing.assert_allclose(planes, ref, rtol=0, atol=1e-10)


def test_unmasked_planes_flag_blank_windows_as_the_general_path():
    """Constant, zero and nearly constant windows: the same blank flags; zero planes (the
    general path leaves rounding noise over a tiny norm where a window is constant to rounding)."""
    rng = np.random.default_rng(3)
    size = 16
    wa = rng.random((5, size, size))
    wb = rng.random((5, size, size))
    wa[0] = 0.7  # constant a
    wb[1] = 0.0  # empty b
    wa[2] = 0.0
    wb[2] = 0.0  # both empty
    wa[3] = 1.0 + 1e-13 * rng.random((size, size))  # constant to rounding
    ones = np.ones((1, size, size))
    ref, ref_blank = _correlate._planes_core(wa, wb, ones, ones, window=size, linear=False,
                                             normalize=True)
    fast, fast_blank = _correlate._planes_unmasked(wa, wb, window=size)
    np.testing.assert_array_equal(np.asarray(fast_blank), np.asarray(ref_blank))
    assert np.asarray(ref_blank)[:4].all() and not np.asarray(ref_blank)[4]
    np.testing.assert_array_equal(np.asarray(fast)[:4], 0.0)  # nothing for an ensemble sum
    np.testing.assert_allclose(np.asarray(fast)[[0, 1, 2, 4]], np.asarray(ref)[[0, 1, 2, 4]],
                               rtol=0, atol=1e-10)


def test_single_pass_equals_the_peaks_of_the_reference_planes(pair):
    a, b = pair
    f = piv.correlate(a, b, window=32, step=16, validate=False)
    ref, _ = reference_planes(a, b, 32, 16, 32)
    dx, dy, snr = piv.peak_displacement(ref)
    assert np.isfinite(f.u).all()
    np.testing.assert_allclose(f.u, dx, rtol=0, atol=TOL_PX)
    np.testing.assert_allclose(f.v, dy, rtol=0, atol=TOL_PX)
    np.testing.assert_allclose(f.snr, snr, rtol=1e-9)
    assert abs(np.median(f.u) - 2.4) < 0.1 and abs(np.median(f.v) + 1.3) < 0.1


@pytest.mark.parametrize("kwargs", [dict(window=32, step=16),
                                    dict(window=(64, 32, 32), step=(32, 16, 16))],
                         ids=["single", "multi-pass"])
def test_strips_on_threads_equal_one_call(pair, monkeypatch, kwargs):
    """1 strip (one call over the grid) against 3 strips (rows 9 of the 32 px grid: strips of
    3 rows starting at 0, 3 and 6; the 64 px grid's 4 rows: starts 0, 2 and 2, one repeated)."""
    a, b = pair
    mask = np.zeros(a.shape, dtype=bool)
    mask[56:100, 40:84] = True  # the masked path (fluid weights) is split as well
    fields = {}
    for workers in (1, 3):
        monkeypatch.setattr(_correlate, "_n_strips", lambda workers=workers: workers)
        monkeypatch.setattr(_correlate, "_in_parallel", lambda workers=workers: workers > 1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no blank windows here
            fields[workers] = (piv.correlate(a, b, **kwargs),
                               piv.correlate(a, b, mask=mask, **kwargs))
    for one, three in zip(fields[1], fields[3]):
        np.testing.assert_array_equal(one.flags, three.flags)
        np.testing.assert_allclose(three.u, one.u, rtol=0, atol=TOL_PX)
        np.testing.assert_allclose(three.v, one.v, rtol=0, atol=TOL_PX)
        np.testing.assert_allclose(three.snr, one.snr, rtol=1e-9)
    assert (fields[1][1].flags == piv.FLAG_MASKED).any()
