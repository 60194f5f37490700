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
def found(sequence):
    """rotation_angles of the sequence's frames a, full output (computed once per view)."""
    return piv.rotation_angles(sequence.frames[:, 0], full_output=True)


@pytest.fixture(scope="module")
def angles(found):
    return found.angles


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
    hit = piv.rotation_angles(frames, check_centreline=False, full_output=True)
    others = np.arange(len(frames)) != k
    moved = np.abs(_angle_error(hit.angles, angles))[others].max()
    err = np.abs(_angle_error(hit.angles, sequence.angles))[others].max()
    own_err = _angle_error(hit.angles[k], sequence.angles[k])
    print(f"\nblob on frame {k}: its own direction {own:+.2f} deg; the others moved by "
          f"{moved:.3f} deg, max error {err:.3f} deg; its sinogram angle {own_err:+.3f} deg")
    assert moved < 0.1
    assert err < 0.2
    # its own sinogram angle: the blob's pixels taken from the template of the other frames
    # (session 13: +0.235 deg without that pass, +0.162 with it); and the frame flagged
    assert abs(own_err) < 0.2
    assert np.flatnonzero(hit.flags).tolist() == [k] and "mask_angle_tol" in hit.reasons[k]


def test_cluster_frame_flagged(sequence, found):
    """Frame 3 of the "below" fixture has a tracer cluster grouped into its mask (its own
    direction +3.4 deg off, its centre line 0.4 deg): flagged; no other frame of either view
    (own direction within 2.05 deg of the sinogram angle; README "Filament images", session 13)."""
    mask_off = np.abs(_angle_error(found.mask_angles, found.angles))
    print(f"\n[{sequence.view}] own direction less sinogram angle: {np.round(mask_off, 2)}")
    expected = [3] if sequence.view == "below" else []
    assert np.flatnonzero(found.flags).tolist() == expected
    assert all("mask_angle_tol" in found.reasons[k] for k in expected)
    assert np.abs(_angle_error(found.angles, sequence.angles))[expected].max(initial=0) < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("view", ["below", "above"])
def test_tube_angles_over_seeds(view):
    """The fixture's tube over seeds 0-15: every frame within 0.2 deg; the frames whose mask's own
    direction is more than 3 deg off the truth (a tracer cluster grouped in) flagged, none within
    2.5 deg. Measured (session 13, with the template pass): max 0.168 / 0.130 deg, offset rms
    0.060 / 0.050 deg ("below" / "above"; session 12, without it: 0.196 / 0.175); flagged: seed 0
    frame 4 and seed 4 frame 3 ("below"; own direction +4.4 / +3.3 deg), the other 382 frames'
    own direction within 2.03 deg of the sinogram angle."""
    worst, offsets, flagged = [], [], []
    for seed in range(16):
        seq = piv.rotating_sequence(_swirl, NODES, 1.0, 6.1, 12, shape=(160, 160),
                                    centre=(76.3, 82.7), drift=(0.25, -0.15),
                                    initial_angle=17.0, view=view, density=0.02, seed=seed)
        res = piv.rotation_angles(seq.frames[:, 0], check_centreline=False, full_output=True)
        err = _angle_error(res.angles, seq.angles)
        worst.append(np.abs(err).max())
        offsets.append(err.mean())
        own = np.abs(_angle_error(res.mask_angles, seq.angles))
        assert res.flags[own > 3.0].all()
        assert not res.flags[own < 2.5].any()
        flagged += [(seed, int(k)) for k in np.flatnonzero(res.flags)]
    print(f"\n[{view}] max per seed {np.round(worst, 3).tolist()}, offset rms "
          f"{np.sqrt(np.mean(np.square(offsets))):.3f} deg; flagged (seed, frame) {flagged}")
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
    # six frames are enough for the template pass (its second sinograms are the cost)
    rel = piv.rotation_angles(sequence.frames[:6, 0], reference=2, absolute=False,
                              check_centreline=False)
    assert rel[2] == pytest.approx(0.0, abs=1e-9)
    err = _angle_error(rel, sequence.angles[:6] - sequence.angles[2])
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


def _bar_weights(angle_deg, shape=(96, 96), half_length=34.0, sigma=1.5):
    """Filament-like weights: a Gaussian ridge along ``angle_deg`` through the centre, cut to
    zero below 5 % (as the sinograms' weights are zero off the mask)."""
    rows, cols = np.indices(shape, dtype=float)
    t = np.deg2rad(angle_deg)
    x, y = cols - 47.3, rows - 48.1
    along, across = x * np.cos(t) + y * np.sin(t), -x * np.sin(t) + y * np.cos(t)
    w = np.exp(-(across**2) / (2 * sigma**2)) / (1 + np.exp((np.abs(along) - half_length) / 0.7))
    return np.where(w > 0.05, w, 0.0)


def test_template_pass_removes_one_frames_excess_only():
    """Excess over the median template is taken off the frame that has it (a blob beside one
    bar), the other frames keep their pixels, and a flagged frame is neither in the template nor
    changed (a wrong template must not pull it)."""
    from piv._angles import _relative_angles, _without_excess

    truth = np.array([0.0, 25.0, 50.0, 75.0])
    clean = [_bar_weights(a) for a in truth]
    rows, cols = np.indices(clean[0].shape)
    t = np.deg2rad(truth[1])
    bx, by = 47.3 + 15 * np.cos(t) - 5 * np.sin(t), 48.1 + 15 * np.sin(t) + 5 * np.cos(t)
    blob = 0.8 * np.exp(-((cols - bx) ** 2 + (rows - by) ** 2) / (2 * 2.0**2))
    weights = list(clean)
    weights[1] = np.where(blob > 0.05, np.maximum(clean[1], blob), clean[1])
    rel = _relative_angles(weights, 0.5, 0, 16)
    out = _without_excess(weights, rel, [0, 1, 2, 3])
    removed = (weights[1] - out[1]).sum() / (weights[1] - clean[1]).sum()
    kept = max(np.abs(out[k] - clean[k]).sum() / clean[k].sum() for k in (0, 2, 3))
    again = _relative_angles(out, 0.5, 0, 16)
    before, after = _angle_error(rel[1], truth[1]), _angle_error(again[1], truth[1])
    print(f"\nblob removed {removed:.3f}, other frames changed {kept:.4f}; frame 1's relative "
          f"angle error {before:+.3f} -> {after:+.3f}")
    assert removed > 0.9
    assert kept < 0.01
    assert abs(after) < 0.05 < abs(before)  # measured +0.214 -> +0.027 deg
    flagged = _without_excess(weights, rel, [0, 2, 3])
    assert flagged[1] is weights[1]
