"""Figures: what is drawn is the data passed in (normalised correctly); files written atomically."""

import os

import matplotlib.image as mpimg
import numpy as np
import pytest

import piv
from jaxfil.app import plot


def _swirl(n=21, half=40e-6, omega=10.0):
    xs = np.linspace(-half, half, n)
    x, y = np.meshgrid(xs, xs)
    u, v = -omega * y, omega * x
    u[n // 2, n // 2 - 2: n // 2 + 3] = np.nan  # a masked filament
    v[n // 2, n // 2 - 2: n // 2 + 3] = np.nan
    return piv.VectorField(x=x, y=y, u=u, v=v, unit="m")


def test_field_colour_is_normalised_speed_and_streamlines_are_drawn():
    f = _swirl()
    scale = 10.0 * 40e-6  # speed at the edge
    fig = plot.plot_field(f, speed_scale=scale, nodes=np.array([[-20e-6, 0], [20e-6, 0]]))
    ax = fig.axes[0]
    mesh = ax.collections[0]
    shown = np.ma.getdata(mesh.get_array()).reshape(f.shape)
    mask = np.ma.getmaskarray(mesh.get_array()).reshape(f.shape)
    expected = np.hypot(f.u, f.v) / scale
    np.testing.assert_allclose(shown[~mask], expected[~mask], rtol=1e-12)
    assert mask.sum() == 5 and np.all(np.isnan(expected[mask]))  # NaN vectors stay blank
    # streamlines (a LineCollection) and the filament line are there; axes in micrometres
    assert len(ax.collections) >= 2
    assert any(np.allclose(line.get_xdata(), [-20, 20]) for line in ax.lines)
    assert ax.get_xlim()[1] == pytest.approx(40 + 2, abs=2.5)


def test_model_vs_measured_difference_panel():
    measured = _swirl()
    model = measured.replace(u=measured.u * 0.9, v=measured.v * 0.9)
    fig = plot.plot_model_vs_measured(measured, model, speed_scale=4e-4)
    assert len([a for a in fig.axes if a.get_title()]) == 3
    # the third panel shows |measured - model| / scale = 0.1 |u| / scale
    titles = [a.get_title() for a in fig.axes]
    k = titles.index("measured − model")
    shown = fig.axes[k].collections[0].get_array()
    expected = 0.1 * np.hypot(measured.u, measured.v) / 4e-4
    ok = np.isfinite(expected)
    np.testing.assert_allclose(np.ma.getdata(shown).reshape(expected.shape)[ok], expected[ok],
                               rtol=1e-9)
    with pytest.raises(ValueError, match="same points"):
        plot.plot_model_vs_measured(measured, piv.VectorField(x=np.zeros(3), y=np.zeros(3),
                                                              u=np.zeros(3), v=np.zeros(3)))


def test_pixel_fields_are_refused():
    f = _swirl().replace(unit="px")
    with pytest.raises(ValueError, match="metres"):
        plot.plot_field(f)


def test_line_integrals_and_height_plots_hold_the_data():
    r = np.linspace(40e-6, 70e-6, 5)
    circ = np.array([r**2 * 3.0, r**2 * 5.0])
    flux = np.array([-r * 1e-5, -r * 2e-5])
    fig = plot.plot_line_integrals(r, circ, flux, model_radii=r, model_circulation=circ,
                                   model_flux=flux, labels=["1 Hz", "3 Hz"], length=72.4e-6)
    crosses = [ln for ln in fig.axes[0].lines if ln.get_marker() == "x"]
    assert len(crosses) == 2
    np.testing.assert_allclose(crosses[1].get_ydata(), circ[1] / 1e-12)
    np.testing.assert_allclose(crosses[0].get_xdata(), r / 36.2e-6)
    fig = plot.plot_height_vs_frequency([1, 3, 5], {"fit": ([3e-6, 11e-6, 20e-6],
                                                            [0.1e-6, 0.5e-6, 1e-6])},
                                        true=[2.95e-6, 11.6e-6, 20e-6])
    truth = [ln for ln in fig.axes[0].lines if ln.get_marker() == "o"][0]
    np.testing.assert_allclose(truth.get_ydata(), [2.95, 11.6, 20.0])
    lines = [dict(label="x = -L/4", x=-18e-6, y=r, v=r * 2, stderr=r * 0.1, y_model=r,
                  v_model=r * 2)]
    fig = plot.plot_height_fit(lines)
    assert any(np.allclose(ln.get_ydata(), r * 2 / 1e-6) for ln in fig.axes[0].lines)


def test_shapes_tracers_rod_fields():
    nodes = np.column_stack([np.linspace(-36e-6, 36e-6, 9), np.zeros(9), np.full(9, 5e-6)])
    fig = plot.plot_shapes([nodes, nodes * [1, 0, 1] + [0, 1e-6, 0]], ["a", "b"])
    assert len(fig.axes[0].lines) >= 2
    paths = np.random.default_rng(0).normal(size=(3, 20, 3)) * 1e-5
    fig = plot.plot_tracer_paths([paths, paths], [np.arange(20.0)] * 2, ["rod", "bent"],
                                 nodes=[nodes, nodes])
    assert len([a for a in fig.axes if a.name == "3d"]) == 2
    fig = plot.plot_rod_fields([_swirl(), _swirl()], [3e-6, 10e-6], speed_scale=4e-4,
                               length=40e-6)
    assert [a.get_title() for a in fig.axes if a.get_title()] == ["rod, h = 3 µm", "rod, h = 10 µm"]
    with pytest.raises(ValueError, match="one field per height"):
        plot.plot_rod_fields([_swirl()], [3e-6, 10e-6], speed_scale=1.0)


def test_save_figure_is_atomic_png(tmp_path):
    path = plot.save_figure(plot.plot_field(_swirl()), tmp_path / "sub" / "field.png")
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert os.listdir(tmp_path / "sub") == ["field.png"]  # no temporary file left behind
