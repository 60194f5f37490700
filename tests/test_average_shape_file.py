"""The average file's /shape group keeps the co-rotating shape's covariance (issue 13)."""

import h5py
import numpy as np
import pytest

import piv
from jaxfil.app._average import read_average_shape, write_average


def _field():
    gx, gy = np.meshgrid(np.linspace(-4e-5, 4e-5, 5), np.linspace(-4e-5, 4e-5, 5))
    return piv.VectorField(x=gx, y=gy, u=np.zeros(gx.shape), v=np.zeros(gx.shape), unit="m")


def test_shape_covariance_is_written_and_read_back(tmp_path):
    rng = np.random.default_rng(0)
    line = np.column_stack([np.linspace(-40.0, 40.0, 9), np.zeros(9)])
    lines = [line + 0.05 * rng.standard_normal(line.shape) for _ in range(4)]
    shape = piv.corotating_shape(lines, [0.0] * 4, [[0.0, 0.0]] * 4, out_unit="m",
                                 pixel_size=0.5e-6, view="below")
    # the shared turn anti-correlates the two tips' y: the covariance is not diagonal
    assert shape.covariance[1, -1] < -0.2 * shape.covariance[1, 1]
    path = tmp_path / "average_3Hz.h5"
    field = _field()
    write_average(path, {"average": field, "average_px": field, "shape": shape}, {})
    back = read_average_shape(path)
    assert back.unit == "m" and back.count == 4 and back.used.all()
    np.testing.assert_allclose(back.points, shape.points, rtol=1e-12)
    np.testing.assert_allclose(back.covariance, shape.covariance, rtol=1e-12)
    np.testing.assert_allclose(back.scatter_stderr, shape.scatter_stderr, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(back.covariance)).reshape(-1, 2), back.stderr,
                               rtol=1e-12)
    with h5py.File(path, "r") as f:
        assert f["shape/covariance"].attrs["unit"] == "m^2"

    older = tmp_path / "average_1Hz.h5"  # a file written before the covariance existed
    write_average(older, {"average": field, "average_px": field, "shape": piv.CorotatingShape(
        shape.points, shape.stderr, shape.length, shape.length_stderr, 4, shape.used, "m")}, {})
    old = read_average_shape(older)
    assert old.covariance is None and old.scatter_stderr is None
    np.testing.assert_allclose(old.stderr, shape.stderr)
    write_average(tmp_path / "none.h5", {"average": field, "average_px": field}, {})
    assert read_average_shape(tmp_path / "none.h5") is None
    with h5py.File(path, "r+") as f:  # a covariance that does not fit the points
        del f["shape/covariance"]
        f["shape/covariance"] = np.eye(4)
    with pytest.raises(ValueError, match="covariance"):
        read_average_shape(path)
