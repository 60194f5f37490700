"""Synthetic µPIV images: density, particle photometry, displacement truth, seeding, rotation."""

import numpy as np
import pytest

import piv
from piv._synthetic import _render_particles


def _uniform(vx, vy, vz=0.0):
    return lambda p: np.tile([vx, vy, vz], (len(p), 1))


def _fft_shift(a, b):
    """Displacement of b relative to a by plain FFT cross-correlation + 3-point Gaussian fit."""
    fa, fb = np.fft.fft2(a - a.mean()), np.fft.fft2(b - b.mean())
    c = np.fft.fftshift(np.fft.ifft2(np.conj(fa) * fb).real)
    iy, ix = np.unravel_index(np.argmax(c), c.shape)

    def gauss(cm, c0, cp):
        lm, l0, lp = np.log(cm), np.log(c0), np.log(cp)
        return 0.5 * (lm - lp) / (lm - 2 * l0 + lp)

    dx = ix + gauss(c[iy, ix - 1], c[iy, ix], c[iy, ix + 1]) - c.shape[1] // 2
    dy = iy + gauss(c[iy - 1, ix], c[iy, ix], c[iy + 1, ix]) - c.shape[0] // 2
    return dx, dy


def test_particle_count_matches_density():
    pair = piv.synthetic_pair(_uniform(0, 0), (128, 128), density=0.02, seed=3)
    x, y = pair.positions_a.T
    inside = np.sum((x >= -0.5) & (x < 127.5) & (y >= -0.5) & (y < 127.5))
    expected = 0.02 * 128 * 128
    assert abs(inside - expected) < 5 * np.sqrt(expected)
    assert len(pair.points_a) >= inside  # seeded in a padded domain


def test_particle_image_integral_and_peak():
    sigma = 3.0 / 4.0
    img = _render_particles(np.array([[10.3, 11.7]]), np.array([0.8]), (24, 24), sigma)
    # exact pixel integration: the sum is the analytic integral peak * 2 pi sigma^2 (up to the
    # tails beyond the rendering patch)
    assert img.sum() == pytest.approx(0.8 * 2 * np.pi * sigma**2, rel=1e-6)  # patch +-5 sigma
    # the centroid is the particle position
    rows, cols = np.indices(img.shape)
    assert (img * cols).sum() / img.sum() == pytest.approx(10.3, abs=1e-4)
    assert (img * rows).sum() / img.sum() == pytest.approx(11.7, abs=1e-4)
    # a particle on a pixel centre: that pixel holds peak * (sqrt(2 pi) sigma erf(1/(2 sqrt2 s)))^2
    from scipy.special import erf

    one = _render_particles(np.array([[5.0, 5.0]]), np.array([1.0]), (11, 11), sigma)
    side = np.sqrt(2 * np.pi) * sigma * erf(0.5 / (np.sqrt(2) * sigma))
    assert one[5, 5] == pytest.approx(side**2, rel=1e-12)


@pytest.mark.parametrize("view, sign", [("below", 1.0), ("above", -1.0)])
def test_uniform_displacement_is_rendered(view, sign):
    # 2.3 px right and 1.4 px "down" in physical +Y: +1.4 px in the image from below, -1.4 above
    pair = piv.synthetic_pair(_uniform(2.3e-3, 1.4e-3), (128, 128), pixel_size=1e-6, dt=1e-3,
                              view=view, noise=0.02, seed=5)
    u, v = pair.displacement(np.array([20.0, 80.0]), np.array([30.0, 90.0]))
    np.testing.assert_allclose(u, 2.3, atol=1e-12)
    np.testing.assert_allclose(v, sign * 1.4, atol=1e-12)
    np.testing.assert_allclose(pair.positions_b - pair.positions_a,
                               np.tile([2.3, sign * 1.4], (len(pair.positions_a), 1)), atol=1e-9)
    dx, dy = _fft_shift(pair.frame_a, pair.frame_b)
    assert dx == pytest.approx(2.3, abs=0.05)
    assert dy == pytest.approx(sign * 1.4, abs=0.05)


def test_rk2_follows_curved_paths():
    # solid-body rotation about the origin: RK2 error O((omega dt)^3) per step
    omega = 50.0

    def spin(p):
        return np.column_stack([-omega * p[:, 1], omega * p[:, 0], np.zeros(len(p))])

    pair = piv.synthetic_pair(spin, (64, 64), pixel_size=1e-6, dt=1e-3, density=0.01, seed=0)
    r_a = np.hypot(*pair.points_a[:, :2].T)
    r_b = np.hypot(*pair.points_b[:, :2].T)
    np.testing.assert_allclose(r_b, r_a, rtol=(omega * 1e-3) ** 2)


def test_seed_reproducibility():
    a = piv.synthetic_pair(_uniform(1e-3, 0), (64, 64), seed=11)
    b = piv.synthetic_pair(_uniform(1e-3, 0), (64, 64), seed=11)
    c = piv.synthetic_pair(_uniform(1e-3, 0), (64, 64), seed=12)
    np.testing.assert_array_equal(a.frame_a, b.frame_a)
    np.testing.assert_array_equal(a.frame_b, b.frame_b)
    assert not np.array_equal(a.frame_a, c.frame_a)


def _peak_coefficient(a, b):
    a, b = a - a.mean(), b - b.mean()
    c = np.fft.ifft2(np.conj(np.fft.fft2(a)) * np.fft.fft2(b)).real
    return c.max() / np.sqrt((a * a).sum() * (b * b).sum())


def test_out_of_plane_motion_reduces_correlation():
    opts = dict(shape=(128, 128), depth=10e-6, depth_of_field=5e-6, noise=0.0, bit_depth=None,
                seed=2)
    still = piv.synthetic_pair(_uniform(0, 0, 0), **opts)
    lifted = piv.synthetic_pair(_uniform(0, 0, 3e-3), **opts)  # 3 µm up over dt = 1 ms
    assert np.all(lifted.points_b[:, 2] - lifted.points_a[:, 2] == pytest.approx(3e-6))
    c_still = _peak_coefficient(still.frame_a, still.frame_b)
    c_lift = _peak_coefficient(lifted.frame_a, lifted.frame_b)
    assert c_still == pytest.approx(1.0, abs=1e-9)
    assert c_lift < 0.8 * c_still


def test_filament_beads_are_drawn():
    nodes = np.column_stack([np.linspace(20, 44, 25), np.full(25, 32.0)])
    pair = piv.synthetic_pair(_uniform(0, 0), (64, 64), filament_nodes=nodes, density=0.0,
                              noise=0.0, bit_depth=None, seed=0)
    assert pair.frame_a[32, 22:43].min() > 0.95  # ridge at 1 above the background
    assert pair.frame_a[20, 32] == pytest.approx(0.05)  # background away from it


@pytest.mark.parametrize(
    "f, F, n_distinct", [(1.0, 6.0, 3), (3.05, 6.1, 1), (1.5, 6.0, 2), (0.5, 6.0, 6)]
)
def test_rotating_sequence_distinct_angles(f, F, n_distinct):
    nodes = np.column_stack([np.linspace(-20e-6, 20e-6, 41), np.zeros(41)])
    seq = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, f, F, 12, shape=(64, 64),
                                density=0.0, seed=0)
    assert seq.frames.shape == (12, 2, 64, 64)
    assert len(np.unique(np.round(seq.angles, 6))) == n_distinct
    assert np.all((seq.angles >= 0) & (seq.angles < 180))


def test_rotating_sequence_sense_of_rotation_and_drift():
    nodes = np.column_stack([np.linspace(-20e-6, 20e-6, 41), np.zeros(41)])
    kw = dict(frequency=1.0, frame_rate=36.0, n_frames=3, shape=(64, 64), density=0.0, seed=0)
    below = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, view="below", **kw)
    above = piv.rotating_sequence(lambda q: np.zeros_like(q), nodes, view="above",
                                  drift=(0.5, -0.25), **kw)
    # counter-clockwise seen from +z: +10 deg per frame in the mirrored view from below, -10 above
    np.testing.assert_allclose(below.angles, [0, 10, 20], atol=1e-9)
    np.testing.assert_allclose(above.angles, [0, 170, 160], atol=1e-9)
    np.testing.assert_allclose(above.centres - above.centres[0],
                               [[0, 0], [0.5, -0.25], [1.0, -0.5]], atol=1e-12)


def test_corotating_truth_of_a_rigid_rotation():
    # the fluid turning with the filament: in the co-rotating frame a tracer at (x, y) moves by
    # omega dt x (-y, x) in the image from below (rotation by +phi in the image)
    omega = 2 * np.pi * 2.0
    nodes = np.column_stack([np.linspace(-20e-6, 20e-6, 41), np.zeros(41)])

    def w(q):
        return np.column_stack([-omega * q[:, 1], omega * q[:, 0], np.zeros(len(q))])

    seq = piv.rotating_sequence(w, nodes, 2.0, 6.0, 2, shape=(64, 64), dt=1e-2, density=0.0,
                                initial_angle=30.0, seed=0)
    u, v = seq.corotating_displacement(np.array([10.0]), np.array([0.0]), frame=1)
    a = omega * 1e-2
    # the midpoint RK2 step exactly, and the exact rotation within its O(a^3) error
    assert u[0] == pytest.approx(-5 * a**2, abs=1e-9)
    assert v[0] == pytest.approx(10 * a, abs=1e-9)
    assert u[0] == pytest.approx(10 * (np.cos(a) - 1), abs=10 * a**3)
    assert v[0] == pytest.approx(10 * np.sin(a), abs=10 * a**3)


def test_rotating_sequence_noise_is_drawn_per_image():
    # each image's noise has its own stream: drawn with and without the filament (the same
    # tracers), an image's noise agrees exactly up to the first pixel (in numpy's order) where the
    # noiseless images differ, for frame b as for frame a (with one stream per double frame,
    # frame b's noise followed frame a's image, filament included)
    nodes = np.column_stack([np.linspace(-20e-6, 20e-6, 41), np.zeros(41)])
    kw = dict(frequency=1.0, frame_rate=6.0, n_frames=2, shape=(64, 64), centre=(32.0, 44.0),
              density=0.05, noise=0.05, seed=4)
    spin = _uniform(1e-3, 0.0)
    drawn, bare = (piv.rotating_sequence(spin, nodes, filament_intensity=f, **kw).frames
                   for f in (1.0, 0.0))
    clean, clean_bare = (piv.rotating_sequence(spin, nodes, filament_intensity=f,
                                               **dict(kw, noise=0.0, bit_depth=None)).frames
                         for f in (1.0, 0.0))
    for k in range(2):
        for j in range(2):
            first = np.flatnonzero(clean[k, j].ravel() != clean_bare[k, j].ravel())[0]
            assert first > 1000  # the filament lies in the lower half
            np.testing.assert_array_equal(drawn[k, j].ravel()[:first],
                                          bare[k, j].ravel()[:first])
            assert not np.array_equal(drawn[k, j], clean[k, j])  # noise was drawn


def test_bad_inputs():
    with pytest.raises(ValueError, match="velocity_fn"):
        piv.synthetic_pair(lambda p: np.zeros((len(p), 2)), (32, 32))
    with pytest.raises(ValueError, match="view"):
        piv.synthetic_pair(_uniform(0, 0), (32, 32), view="side")
    with pytest.raises(ValueError, match="shape"):
        piv.synthetic_pair(_uniform(0, 0), (4, 32))
    with pytest.raises(ValueError, match="density"):
        piv.synthetic_pair(_uniform(0, 0), (32, 32), density=-1.0)
    with pytest.raises(ValueError, match="filament_nodes"):
        piv.synthetic_pair(_uniform(0, 0), (32, 32), filament_nodes=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="nodes_corotating"):
        piv.rotating_sequence(_uniform(0, 0), np.zeros(5), 1.0, 6.0, 2)
    with pytest.raises(ValueError, match="n_frames"):
        piv.rotating_sequence(_uniform(0, 0), np.zeros((5, 2)), 1.0, 6.0, 0)
