"""Filament mask, rotation angles (Radon sinograms), registration and centre of rotation."""

import numpy as np
import pytest
from skimage.morphology import dilation, disk

import piv

L_PX = 100.0  # filament length, px
S = np.linspace(-1, 1, 101)
NODES = np.column_stack([S * L_PX / 2, 0.1 * L_PX * S**3]) * 1e-6  # S-shaped, mid-part along +x


def _swirl(q):
    r2 = q[:, 0] ** 2 + q[:, 1] ** 2
    g = 2 * np.pi * 3 * np.exp(-r2 / (40e-6) ** 2)
    return np.column_stack([-g * q[:, 1], g * q[:, 0], np.zeros(len(q))])


@pytest.fixture(scope="module", params=["below", "above"])
def sequence(request):
    return piv.rotating_sequence(_swirl, NODES, 1.0, 6.1, 12, shape=(160, 160),
                                 centre=(76.3, 82.7), drift=(0.25, -0.15), initial_angle=17.0,
                                 view=request.param, density=0.02, seed=4)


@pytest.fixture(scope="module")
def angles(sequence):
    """rotation_angles of the sequence's frames a (computed once per view)."""
    return piv.rotation_angles(sequence.frames[:, 0])


def _angle_error(a, b):
    return np.mod(np.asarray(a) - b + 90.0, 180.0) - 90.0


# ------------------------------------------------------------------------------------ mask
def test_mask_keeps_filament_and_dilates(sequence):
    img = sequence.frames[0, 0]
    core = piv.filament_mask(img, dilation_radius=0)
    mask = piv.filament_mask(img, dilation_radius=3)
    beads = NODES[:, :2] / 1e-6 * np.array([1.0, 1.0 if sequence.view == "below" else -1.0])
    t = np.deg2rad(sequence.angles[0])
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    xy = beads @ rot.T + sequence.centres[0]
    ix, iy = np.rint(xy).astype(int).T
    assert core[iy, ix].all()  # every bead centre is in the filament
    np.testing.assert_array_equal(mask, dilation(core, disk(3)))
    area = core.sum()
    assert 0.9 * L_PX * 5 < area < 1.4 * L_PX * 5  # one 5 px wide filament, tracers dropped
    assert mask.sum() > area + 2 * 3 * L_PX * 0.9


def test_mask_drops_tracers():
    img = np.full((64, 64), 0.05)
    img[30:35, 10:54] = 1.0  # filament
    img[5:8, 5:8] = 0.9  # a bright tracer far away
    mask = piv.filament_mask(img, dilation_radius=1)
    assert not mask[6, 6]
    assert mask[32, 30] and mask[29, 30] and not mask[27, 30]


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((3, 8, 8)), "2-D"),
        (np.full((16, 16), 0.3), "constant"),
        (np.where(np.eye(16) > 0, np.nan, 1.0), "NaN"),
        (np.zeros((0, 5)), "empty"),
    ],
)
def test_mask_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        piv.filament_mask(image)


def test_mask_no_component():
    img = np.zeros((32, 32))
    img[3, 3] = 1.0  # one bright pixel only
    with pytest.raises(ValueError, match="no filament"):
        piv.filament_mask(img, opening_radius=0, min_size=5)
    with pytest.raises(ValueError, match="no pixel above"):
        piv.filament_mask(img, threshold=2.0)


# ---------------------------------------------------------------------------------- angles
def test_rotation_angles_within_0p2_deg(sequence, angles):
    err = _angle_error(angles, sequence.angles)
    print(f"\n[{sequence.view}] angle error: max {np.abs(err).max():.3f} deg, "
          f"rms {np.sqrt(np.mean(err**2)):.3f} deg")
    assert np.abs(err).max() < 0.2
    assert np.all((angles >= 0) & (angles < 180))


def _with_blob(image, xy, amplitude=0.8, sigma=2.0):
    """The image with a bright Gaussian blob at ``xy`` (px), clipped at full scale."""
    rows, cols = np.indices(image.shape)
    blob = amplitude * np.exp(-((cols - xy[0]) ** 2 + (rows - xy[1]) ** 2) / (2 * sigma**2))
    return np.clip(image + blob, 0.0, 1.0)


@pytest.mark.parametrize("sequence", ["below"], indirect=True)
def test_one_frames_outlier_does_not_turn_the_others(sequence, angles):
    """A tracer cluster beside the tube in one frame, grouped with the filament, turns that
    frame's own direction by ~5 deg (as frame 3 of seed 4 of the per-image noise streams did);
    the absolute offset shared by all frames must not follow it. The mean of the frames turned
    back (the composite before session 12) moved every frame by 0.24 deg (max error 0.26)."""
    k = 3
    t = np.deg2rad(sequence.angles[k])
    along, across = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
    frames = sequence.frames[:, 0].copy()
    frames[k] = _with_blob(frames[k], sequence.centres[k] + 15.0 * along + 6.0 * across)
    own = _angle_error(piv.filament_angle(frames[k]), sequence.angles[k])
    assert abs(own) > 3.0  # the outlier is there (clean frame: -0.6 deg)
    hit = piv.rotation_angles(frames, check_centreline=False)
    others = np.arange(len(frames)) != k
    moved = np.abs(_angle_error(hit, angles))[others].max()
    err = np.abs(_angle_error(hit, sequence.angles))[others].max()
    print(f"\nblob on frame {k}: its own direction {own:+.2f} deg; the others moved by "
          f"{moved:.3f} deg, max error {err:.3f} deg")
    assert moved < 0.1
    assert err < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("view", ["below", "above"])
def test_tube_angles_over_seeds(view):
    """The fixture's tube over seeds 0-15: every frame within 0.2 deg. Measured (session 12):
    max 0.17 / 0.19 deg, offset rms 0.05 / 0.06 deg ("below" / "above"; the mean composite
    before: 0.29 / 0.32 deg, 2 and 1 of 16 sequences beyond 0.2 deg, offset rms 0.08 / 0.10)."""
    worst, offsets = [], []
    for seed in range(16):
        seq = piv.rotating_sequence(_swirl, NODES, 1.0, 6.1, 12, shape=(160, 160),
                                    centre=(76.3, 82.7), drift=(0.25, -0.15),
                                    initial_angle=17.0, view=view, density=0.02, seed=seed)
        err = _angle_error(piv.rotation_angles(seq.frames[:, 0], check_centreline=False),
                           seq.angles)
        worst.append(np.abs(err).max())
        offsets.append(err.mean())
    print(f"\n[{view}] max per seed {np.round(worst, 3).tolist()}, offset rms "
          f"{np.sqrt(np.mean(np.square(offsets))):.3f} deg")
    assert max(worst) < 0.2
    assert np.sqrt(np.mean(np.square(offsets))) < 0.08


def test_robust_mean_leaves_one_outlier_out():
    """The bead chains' offset: one frame's misfit left out, modulo 180, plain mean otherwise."""
    from piv._angles import _robust_mean180

    assert _robust_mean180([10.0, 10.04, 9.96, 10.02, 9.98, 14.0]) == pytest.approx(10.0)
    assert _angle_error(_robust_mean180([179.9, 0.1, 0.0, 179.96, 0.04, 4.0]), 0.0) == (
        pytest.approx(0.0, abs=1e-9))
    # no outlier: the circular mean; two values: their mean, whatever their spread
    assert _robust_mean180([10.0, 10.1, 9.8, 10.3]) == pytest.approx(10.05)
    assert _robust_mean180([10.0, 14.0]) == pytest.approx(12.0)


def test_relative_angles(sequence):
    rel = piv.rotation_angles(sequence.frames[:, 0], reference=2, absolute=False)
    assert rel[2] == pytest.approx(0.0, abs=1e-9)
    err = _angle_error(rel, sequence.angles - sequence.angles[2])
    assert np.abs(err).max() < 0.15


def test_angles_are_modulo_180(sequence):
    img = sequence.frames[3, 0]
    turned = img[::-1, ::-1]  # a half turn of the whole image
    a = piv.rotation_angles(np.stack([img, turned]), absolute=False)
    assert abs(_angle_error(a[1], 0.0)) < 0.05
    assert abs(_angle_error(piv.filament_angle(turned), piv.filament_angle(img))) < 1e-6
    # a quarter turn: +90 deg (np.rot90 turns +x onto -y, i.e. by -90 in the image frame)
    q = piv.rotation_angles(np.stack([img, np.rot90(img)]), absolute=False)
    assert abs(_angle_error(q[1], -90.0)) < 0.05


def test_filament_angle_of_a_straight_bar():
    img = np.zeros((96, 96))
    rr, cc = np.indices(img.shape)
    t = np.deg2rad(30.0)
    along = (cc - 48) * np.cos(t) + (rr - 48) * np.sin(t)
    across = -(cc - 48) * np.sin(t) + (rr - 48) * np.cos(t)
    img[(np.abs(along) < 35) & (np.abs(across) < 2.5)] = 1.0
    assert piv.filament_angle(img) == pytest.approx(30.0, abs=0.3)


# ------------------------------------------------------------------------ shifts and centre
def test_frame_shifts_measure_drift(sequence, angles):
    _, groups = piv.frame_shifts(sequence.frames[:, 0], angles, tol=1.0)
    assert len(np.unique(groups)) == 12  # 1 Hz at 6.1 Hz: no repeats within 1 deg in 12 frames
    # 1 Hz at 6 Hz: three angles, each repeated; same-angle frames are shifted by the drift
    seq = piv.rotating_sequence(_swirl, NODES, 1.0, 6.0, 7, shape=(160, 160), drift=(0.3, -0.2),
                                initial_angle=17.0, view=sequence.view, seed=1)
    shifts, groups = piv.frame_shifts(seq.frames[:, 0], seq.angles, tol=0.5)
    np.testing.assert_array_equal(groups, [0, 1, 2, 0, 1, 2, 0])
    first = np.array([0, 1, 2, 0, 1, 2, 0])
    np.testing.assert_allclose(shifts, seq.centres - seq.centres[first], atol=0.2)


@pytest.mark.parametrize("drift", ["linear", "free"])
def test_rotation_centre_within_half_pixel(sequence, angles, drift):
    common, centres = piv.rotation_centre(sequence.frames[:, 0], angles, drift=drift)
    err = np.abs(centres - sequence.centres).max()
    print(f"\n[{sequence.view}, {drift}] centre error: max {err:.3f} px")
    assert err < 0.5
    np.testing.assert_allclose(common, centres.mean(axis=0))
    if drift == "linear":
        v = np.diff(centres, axis=0).mean(axis=0)
        np.testing.assert_allclose(v, [0.25, -0.15], atol=0.05)


def test_rotation_centre_of_known_bar():
    img = np.zeros((64, 64))
    img[30:34, 12:52] = 1.0
    moved = np.roll(img, (2, -3), axis=(0, 1))
    common, centres = piv.rotation_centre(np.stack([img, moved]), [0.0, 0.0], drift="free")
    np.testing.assert_allclose(centres, [[31.5, 31.5], [28.5, 33.5]], atol=0.06)


def test_geometry_bad_inputs():
    img = np.zeros((32, 32))
    img[14:18, 4:28] = 1.0
    stack = np.stack([img, img])
    with pytest.raises(ValueError, match="stack"):
        piv.rotation_angles(img)
    with pytest.raises(ValueError, match="empty"):
        piv.rotation_angles(np.zeros((0, 8, 8)))
    bad = stack.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        piv.rotation_angles(bad)
    with pytest.raises(ValueError, match="constant"):
        piv.rotation_angles(np.stack([img, np.ones_like(img)]))
    with pytest.raises(ValueError, match="angles must have shape"):
        piv.frame_shifts(stack, [0.0])
    with pytest.raises(ValueError, match="angles must have shape"):
        piv.rotation_centre(stack, [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="drift"):
        piv.rotation_centre(stack, [0.0, 0.0], drift="quadratic")
    with pytest.raises(ValueError, match="reference"):
        piv.rotation_angles(stack, reference=5)
