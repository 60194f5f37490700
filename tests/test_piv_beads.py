"""Bead-chain filaments: segmentation, centre lines, angles, the co-rotating shape, bad frames.

Truth comes from the generator (piv.rotating_sequence with n_beads): bead centres and the model's
centre line at every frame; the segmentation, tracing and angle code never sees it.
"""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

import piv
from piv._centreline import _resample
from piv._synthetic import _render_beads

L_PX = 100.0  # filament length, px (the chain is as long: end beads touch the tips)
S = np.linspace(-1, 1, 101)
S_NODES = np.column_stack([S * L_PX / 2, 0.1 * L_PX * S**3]) * 1e-6  # S-shaped, mid-part along +x
STILL = lambda q: np.zeros_like(q)  # noqa: E731  (the geometry does not need a flow)

BASE = dict(shape=(160, 160), drift=(0.25, -0.15), initial_angle=17.0, density=0.03,
            intensity=0.33, noise=0.02, n_beads=12, bead_radius=4.0, stuck_tracers=8)
CASES = {
    "touching": dict(),
    "gaps": dict(n_beads=9),  # 3.9 px gaps: half a bead diameter
    "dark": dict(polarity="dark", background=0.6, filament_intensity=0.7, density=0.01),
    "uneven": dict(illumination=0.3, bleaching=0.05),
    "small_beads": dict(n_beads=17, bead_radius=2.9),
}


def _sequence(case, seed, n_frames=4, frequency=1.0):
    opts = {**BASE, **CASES[case]}
    return piv.rotating_sequence(STILL, S_NODES, frequency, 6.1, n_frames, seed=seed, **opts), opts


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    return request.param, *_sequence(request.param, seed=3)


def _true_mask(bead_centres, radius, shape):
    rows, cols = np.indices(shape)
    inside = np.zeros(shape, dtype=bool)
    for x, y in bead_centres:
        inside |= (cols - x) ** 2 + (rows - y) ** 2 <= radius**2
    return inside


def _dense(nodes, per=20):
    return np.vstack([np.linspace(nodes[i], nodes[i + 1], per) for i in range(len(nodes) - 1)])


def _angle_error(a, b):
    return np.mod(np.asarray(a) - b + 90.0, 180.0) - 90.0


# ------------------------------------------------------------------------------ segmentation
# The issue's >= 98 % covered and <= 5 % false, in every case: the mask is the fitted bead model
# (piv/_beads.py), not the pixels above a threshold one by one. Measured over seeds 0-5 (4 frames
# each): covered >= 0.984 (gaps), 0.985 (dark), 0.991-0.992 (others); false <= 0.018


def _coverage(seq, opts, k, **given):
    truth = _true_mask(seq.bead_centres[k], opts["bead_radius"], seq.frames.shape[2:])
    mask = piv.filament_mask(seq.frames[k, 0], dilation_radius=0, **given)
    return (mask & truth).sum() / truth.sum(), (mask & ~truth).sum() / truth.sum()


def test_segmentation_finds_every_bead(case):
    # as over the seeds (next test): a frame whose bead profile the image does not determine is
    # noted and may take the larger profile (covered all the same); then the sequence's pooled
    # profile must meet the bounds in every frame (gapped seed 3, frame 2: false 0.152, noted)
    name, seq, opts = case
    noted = [bool(piv.segment_filament(f).note) for f in seq.frames[:, 0]]
    for k in range(len(seq.frames)):
        covered, false = _coverage(seq, opts, k)
        print(f"\n[{name}] frame {k}: covered {covered:.3f}, false {false:.3f}"
              f"{' (noted)' if noted[k] else ''}")
        assert covered >= 0.98
        assert noted[k] or false <= 0.05
    if any(noted):
        model = piv.pooled_bead_model(seq.frames[:, 0])[0]
        assert not model.note
        pooled = np.array([_coverage(seq, opts, k, bead_diameter=model)
                           for k in range(len(seq.frames))])
        assert pooled[:, 0].min() >= 0.98 and pooled[:, 1].max() <= 0.05


@pytest.mark.slow
def test_segmentation_over_seeds():
    """Seeds 0-5, 4 frames each (the README's figures): the issue's bounds in every case, but
    for frames whose bead profile the image does not determine (noted: the larger radius
    taken, covered all the same; measured: gapped seed 2, frames 1 and 2, spheres of R 4.33 px
    for the disks of 4, z 1.90 and 1.19, false 0.183 and 0.147), whose sequence's pooled
    profile is determined and within the bounds in every frame."""
    for name in CASES:
        rows = []
        for seed in range(6):
            seq, opts = _sequence(name, seed)
            noted = [bool(piv.segment_filament(f).note) for f in seq.frames[:, 0]]
            rows += [(*_coverage(seq, opts, k), noted[k]) for k in range(len(seq.frames))]
            if any(noted):
                model = piv.pooled_bead_model(seq.frames[:, 0])[0]
                pooled = np.array([_coverage(seq, opts, k, bead_diameter=model)
                                   for k in range(len(seq.frames))])
                print(f"\n[{name}, seed {seed}] frames {np.flatnonzero(noted)} noted; pooled "
                      f"{model}: covered >= {pooled[:, 0].min():.3f}, false <= "
                      f"{pooled[:, 1].max():.3f}")
                assert not model.note
                assert pooled[:, 0].min() >= 0.98 and pooled[:, 1].max() <= 0.05
        covered, false, noted = np.array(rows).T
        clear = noted == 0
        print(f"\n[{name}] covered >= {covered.min():.3f} (median {np.median(covered):.3f}), "
              f"false <= {false[clear].max():.3f} (median {np.median(false):.3f}); "
              f"{int(noted.sum())} noted")
        assert covered.min() >= 0.98
        assert false[clear].max() <= 0.05


# The quick demo's look: bright touching disks drawn at full scale over the background (their
# interiors saturate), 5 % noise, tracers of 0.8; 9 beads of R 3.28 px on a chain exactly 2 n R
# long (touching), or longer by ``gap`` px between neighbours. The saturated interiors hide the
# profile: before the overlap rule of piv/_beads.py, seed 1 was fitted as spheres of R 3.588 px
# (18.3 % false pixels), as were 6 of 72 demo-like frames (seeds 0-2 at 1, 3, 5 Hz; 14-18 %);
# seeds 0-23 are disks now (false <= 3.7 %). The rule cannot fire on chains with gaps: there,
# before the censored residual of the saturated pixels, 3 px gaps seed 4 and 4 px gaps seed 6
# were spheres of R 3.60 / 3.62 px (20 % false), 2 of 36 frames (gaps 2-4 px, seeds 0-11). With
# 4 px gaps (0.61 of a diameter) the pieces lay farther apart than the regrouping's 0.75 of the
# fitted diameter: 4 of 12 frames split ("two filament-sized objects"), joined since the pieces
# are regrouped at one fitted diameter (piv/_mask.py).
SATURATED = dict(shape=(144, 144), n_beads=9, bead_radius=3.28, noise=0.05, density=0.02,
                 intensity=0.8)


def _saturated_frame(seed, gap=0.0):
    opts = dict(SATURATED, initial_angle=float(np.random.default_rng(seed).uniform(0, 180)))
    length = 2 * 9 * 3.28 + 8 * gap
    seq = piv.rotating_sequence(STILL, S_NODES * (length / L_PX), 1.0, 6.1, 1, seed=seed,
                                **opts)
    return seq.frames[0, 0], _true_mask(seq.bead_centres[0], 3.28, opts["shape"])


def _disks_within_bounds(seed, gap=0.0):
    img, truth = _saturated_frame(seed, gap)
    seg = piv.segment_filament(img)
    beads = seg.beads
    mask = piv.filament_mask(img, dilation_radius=0)  # strict: a split chain would raise
    covered, false = (mask & truth).sum() / truth.sum(), (mask & ~truth).sum() / truth.sum()
    print(f"\n[saturated, gaps {gap:g} px, seed {seed}] profile {beads.shape:g}, "
          f"R {beads.radius:.3f} px, z {beads.profile_z:.2f}, covered {covered:.3f}, "
          f"false {false:.3f}")
    assert beads.shape == 0.0 and not seg.note  # the image determines the profile
    assert abs(beads.radius - 3.28) <= 0.05
    assert covered >= 0.98 and false <= 0.05


def test_saturated_touching_disks_are_not_taken_for_spheres():
    _disks_within_bounds(seed=1)


def test_saturated_disks_with_gaps_are_not_taken_for_spheres():
    _disks_within_bounds(seed=4, gap=3.0)


def test_saturated_chain_with_gaps_of_0_6_diameters_is_one_filament():
    """Seed 1 with 4 px gaps: split into 4 and 5 beads before the regrouping at one fitted
    diameter ("two filament-sized objects", covered 0.445)."""
    _disks_within_bounds(seed=1, gap=4.0)


@pytest.mark.slow
def test_saturated_touching_disks_over_seeds():
    for seed in range(24):
        _disks_within_bounds(seed)


@pytest.mark.slow
def test_saturated_disks_with_gaps_over_seeds():
    """Gaps of 2, 3 and 4 px, seeds 0-11: the issue's bounds, the profile determined."""
    for gap in (2.0, 3.0, 4.0):
        for seed in range(12):
            _disks_within_bounds(seed, gap)


def _chain_image(polarity, noisy, seed=1):
    """One frame of a wavy chain of 10 beads of radius 3.7 px (1.1 px gaps), its truth."""
    t = np.linspace(0.0, 1.0, 41)
    nodes = np.column_stack([20.0 + 80.0 * t, 40.0 + 6.0 * np.sin(2.0 * np.pi * t)])
    look = (dict(polarity="dark", background=0.6, filament_intensity=0.7) if polarity == "dark"
            else dict(filament_intensity=0.8))
    grain = (dict(noise=0.02, density=0.03, intensity=0.33, stuck_tracers=6) if noisy
             else dict(noise=0.0, bit_depth=None, density=0.0))
    return piv.synthetic_pair(STILL, (80, 120), filament_nodes=nodes, n_beads=10,
                              bead_radius=3.7, seed=seed, **look, **grain)


@pytest.mark.parametrize("polarity", ["bright", "dark"])
def test_bead_model_recovers_centres_and_radius(polarity):
    """The fitted bead model (segment_filament's .beads): exact on a noise-free chain; under 2 %
    noise with 6 stuck tracers the centres within 0.2 px (measured 0.05 bright, 0.10 dark) and
    the radius within 0.05 px (measured -0.0004, -0.0055)."""
    for noisy, centre_tol, radius_tol in [(False, 0.01, 0.01), (True, 0.2, 0.05)]:
        pair = _chain_image(polarity, noisy)
        beads = piv.segment_filament(pair.frame_a).beads
        assert beads is not None and len(beads.centres) == 10
        off, _ = cKDTree(pair.bead_centres).query(beads.centres)
        print(f"\n[{polarity}, noisy={noisy}] centres within {off.max():.4f} px, radius "
              f"{beads.radius - 3.7:+.4f} px, robust rms {beads.rms:.2f} sigma")
        assert off.max() <= centre_tol
        assert abs(beads.radius - 3.7) <= radius_tol
        np.testing.assert_array_equal(beads.mask, _true_mask(beads.centres, beads.radius,
                                                             pair.frame_a.shape))


def test_a_tube_has_no_bead_model():
    """A Gaussian tube is not a bead chain: no bead model, the threshold mask as before."""
    nodes = np.column_stack([np.linspace(20.0, 100.0, 41), np.full(41, 40.0)])
    pair = piv.synthetic_pair(STILL, (80, 120), filament_nodes=nodes, bead_radius=3.0,
                              density=0.0, noise=0.0, bit_depth=None, seed=0)
    seg = piv.segment_filament(pair.frame_a)
    assert seg.ok and seg.beads is None


def test_polarity_is_detected(case):
    name, seq, opts = case
    seg = piv.segment_filament(seq.frames[0, 0])
    assert seg.polarity == opts.get("polarity", "bright")
    assert seg.ok, seg.reason
    assert seg.bead_diameter == pytest.approx(2 * opts["bead_radius"], rel=0.25)


# ------------------------------------------------------------------------------ centre lines
def test_centreline_rms_and_length(case):
    name, seq, _ = case
    length = np.hypot(*np.diff(seq.filament_nodes[0], axis=0).T).sum()
    for k in range(len(seq.frames)):
        cl = piv.centreline(seq.frames[k, 0])
        assert cl.ok, cl.reason
        rms = np.sqrt(np.mean(cKDTree(_dense(seq.filament_nodes[k])).query(cl.points)[0] ** 2))
        tips = np.sort([np.hypot(*(cl.points[0] - seq.filament_nodes[k][j])) for j in (0, -1)])
        print(f"\n[{name}] frame {k}: rms {rms:.3f} px, length {cl.length / length - 1:+.4f}")
        assert rms <= 0.3
        assert abs(cl.length / length - 1) <= 0.02
        assert tips[0] <= 1.0  # it runs from one true tip ...
        assert np.diff(cl.points, axis=0).shape == (50, 2)


def test_orient_centrelines_runs_every_line_from_minus_x():
    seq, _ = _sequence("touching", seed=5, n_frames=3)
    lines = [piv.centreline(f).reversed() if k % 2 else piv.centreline(f)
             for k, f in enumerate(seq.frames[:, 0])]
    for cl, a in zip(piv.orient_centrelines(lines, seq.angles), seq.angles):
        t = np.deg2rad(a)
        assert (cl.points[-1] - cl.points[0]) @ [np.cos(t), np.sin(t)] > 0
    chained = piv.orient_centrelines(lines)
    assert (chained[1].points[-1] - chained[1].points[0]) @ (
        chained[0].points[-1] - chained[0].points[0]) > 0


# ------------------------------------------------------------------------- angles and centre
@pytest.mark.parametrize("name", ["touching", pytest.param("small_beads", marks=pytest.mark.slow),
                                  pytest.param("uneven", marks=pytest.mark.slow)])
def test_angles_and_centre_on_bead_chains(name):
    seq, _ = _sequence(name, seed=4, n_frames=6, frequency=0.5)  # 6 orientations per turn
    res = piv.rotation_angles(seq.frames[:, 0], full_output=True)
    assert not res.flags.any(), res.reasons
    err = _angle_error(res.angles, seq.angles)
    _, centres = piv.rotation_centre(seq.frames[:, 0], res.angles)
    c_err = np.abs(centres - seq.centres).max()
    print(f"\n[{name}] angle error max {np.abs(err).max():.3f} deg, centre {c_err:.3f} px")
    assert np.abs(err).max() <= 0.2
    assert c_err <= 0.5


def test_angles_of_a_chain_with_gaps():
    """Gaps of half a diameter: relative angles as good; the absolute one within 0.2 deg."""
    seq, _ = _sequence("gaps", seed=4, n_frames=6)
    rel = piv.rotation_angles(seq.frames[:, 0], absolute=False, check_centreline=False)
    assert np.abs(_angle_error(rel, seq.angles - seq.angles[0])).max() <= 0.05
    err = _angle_error(piv.rotation_angles(seq.frames[:, 0], check_centreline=False), seq.angles)
    print(f"\n[gaps] absolute angle error max {np.abs(err).max():.3f} deg")
    # measured 0.049 (before the bead-centre offset: 0.154); over seeds 0-7 at 0.5 Hz <= 0.080
    assert np.abs(err).max() <= 0.2


# ---------------------------------------------------------------------------- measured shape
SHAPE_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def shapes():
    """(sequence, angle result, centres, shape) of 6 frames (0.5 Hz: 6 orientations) per seed."""
    out = {}
    for seed in SHAPE_SEEDS:
        seq, _ = _sequence("touching", seed=seed, n_frames=6, frequency=0.5)
        res = piv.rotation_angles(seq.frames[:, 0], full_output=True)
        _, centres = piv.rotation_centre(seq.frames[:, 0], res.angles)
        out[seed] = seq, res, centres, piv.corotating_shape(res.centrelines, res.angles, centres)
    return out


def _shape_error(shape):
    truth = _resample(S_NODES[:, :2] / 1e-6, len(shape.points))  # view below: y not mirrored
    return shape.points - truth


def test_corotating_shape_matches_the_model(shapes):
    for seed, (_, _, _, shape) in shapes.items():
        err = np.hypot(*_shape_error(shape).T)
        print(f"\n[seed {seed}] shape error: max {err.max():.3f} px, "
              f"rms {np.sqrt(np.mean(err**2)):.3f} px, median SE {np.median(shape.stderr):.3f} px")
        assert shape.count == 6 and shape.used.all()
        assert err.max() <= 0.45 and np.sqrt(np.mean(err**2)) <= 0.25  # measured <= 0.29 / 0.15
        assert shape.length == pytest.approx(L_PX * 1.0344, rel=0.02)  # arc length of the S
    _, res, centres, shape = shapes[2]
    metres = piv.corotating_shape(res.centrelines, res.angles, centres, out_unit="m",
                                  pixel_size=0.5e-6, view="above")
    np.testing.assert_allclose(metres.points, piv.points_to_physical(shape.points, 0.5e-6,
                                                                     view="above"))
    np.testing.assert_allclose(metres.stderr, shape.stderr * 0.5e-6)
    with pytest.raises(ValueError, match="usable"):
        piv.corotating_shape(res.centrelines[:1], res.angles[:1], centres[:1])


def _within_two_se(shape):
    return np.mean(np.abs(_shape_error(shape)) <= 2.0 * shape.stderr)


def test_corotating_shape_within_two_standard_errors(shapes):
    """The SEs hold the errors all frames share (angle offset, centre, centre line), not only
    the frame-to-frame scatter (~0.01 px), which alone had 5-68 % of the coordinates within 2 SE.
    """
    within = [_within_two_se(shape) for *_, shape in shapes.values()]
    print(f"\nfraction of coordinates within 2 SE, per seed: {np.round(within, 2)}")
    assert min(within) >= 0.5  # "at most points"; measured 0.66, 1.0, 1.0
    for *_, shape in shapes.values():  # an honest SE, not an inflated one: below 0.2 px
        assert np.all(shape.stderr >= shape.scatter_stderr) and np.median(shape.stderr) < 0.2


@pytest.mark.slow
def test_corotating_shape_standard_errors_are_calibrated():
    """20 seeds the defaults of the shared errors were not measured on (those: seeds 0-23)."""
    within, z = [], []
    for seed in range(100, 120):
        seq, _ = _sequence("touching", seed=seed, n_frames=6, frequency=0.5)
        res = piv.rotation_angles(seq.frames[:, 0], full_output=True)
        _, centres = piv.rotation_centre(seq.frames[:, 0], res.angles)
        shape = piv.corotating_shape(res.centrelines, res.angles, centres)
        within.append(_within_two_se(shape))
        z.append(_shape_error(shape) / shape.stderr)
    z = np.array(z)
    print(f"\nwithin 2 SE per seed: {np.round(within, 2)}; pooled "
          f"{np.mean(np.abs(z) <= 2):.3f}; rms z {np.sqrt(np.mean(z**2)):.3f}")
    assert np.mean(np.abs(z) <= 2) >= 0.9  # nominal 0.95
    assert 0.5 <= np.sqrt(np.mean(z**2)) <= 1.3  # neither missing errors nor inflated
    assert min(within) >= 0.5


def test_corotating_shape_covariance_of_the_shared_errors():
    """Identical straight lines (no scatter): the SEs are the shared errors alone, analytic."""
    line = np.column_stack([np.linspace(-40.0, 40.0, 9), np.zeros(9)])
    shape = piv.corotating_shape([line, line], [0.0, 0.0], [[0.0, 0.0]] * 2, angle_sd=0.5,
                                 scale_sd=0.01, centre_sd=0.1, line_sd=0.2)
    np.testing.assert_allclose(shape.scatter_stderr, 0.0, atol=1e-12)
    turn = np.deg2rad(0.5) * line[:, 0]  # a turn moves the points across the line only
    stretch = 0.01 * line[:, 0]  # a stretch along it
    np.testing.assert_allclose(shape.stderr[:, 0], np.sqrt(stretch**2 + 0.1**2 + 0.2**2),
                               rtol=1e-9)
    np.testing.assert_allclose(shape.stderr[:, 1], np.sqrt(turn**2 + 0.1**2 + 0.2**2), rtol=1e-9)
    cov_y = shape.covariance[1::2, 1::2]  # the tips' y errors: anti-correlated by the turn
    assert cov_y[0, -1] == pytest.approx(-turn[-1] ** 2 + 0.1**2, rel=1e-9)
    assert shape.length_stderr == pytest.approx(0.01 * 80.0, rel=1e-9)
    args = [line, line], [0.0, 0.0], [[0.0, 0.0]] * 2
    px = piv.corotating_shape(*args, angle_sd=0.5)
    metres = piv.corotating_shape(*args, angle_sd=0.5, out_unit="m", pixel_size=1e-6,
                                  view="above")  # the physical y is minus the image y
    flip = np.tile([1.0, -1.0], 9)
    np.testing.assert_allclose(metres.covariance, px.covariance * 1e-12 * np.outer(flip, flip))
    np.testing.assert_allclose(metres.stderr, px.stderr * 1e-6)
    with pytest.raises(ValueError, match="angle_sd"):
        piv.corotating_shape([line, line], [0.0, 0.0], [[0.0, 0.0]] * 2, angle_sd=-1.0)


# -------------------------------------------------------------------------------- bad frames
def _frame(seed=0, **kw):
    opts = {**BASE, **kw}
    opts.pop("drift")
    return piv.rotating_sequence(STILL, S_NODES, 1.0, 6.1, 1, seed=seed, **opts).frames[0, 0]


def test_bad_frames_are_flagged_or_refused():
    tracers_only = _frame(filament_intensity=1e-9)
    cl = piv.centreline(tracers_only)
    assert not cl.ok and "filament" in cl.reason
    with pytest.raises(ValueError, match="filament"):
        piv.filament_mask(tracers_only)

    one = _frame(seed=1, centre=(80.0, 52.0), initial_angle=0.0)
    other = _frame(seed=1, centre=(80.0, 110.0), initial_angle=0.0)
    two = np.maximum(one, other)
    assert "two filament" in piv.centreline(two).reason
    with pytest.raises(ValueError, match="two filament"):
        piv.filament_mask(two)

    leaving = _frame(seed=2, centre=(20.0, 80.0), initial_angle=0.0)
    assert "border" in piv.centreline(leaving).reason

    black = np.zeros((160, 160))
    assert not piv.centreline(black).ok
    with pytest.raises(ValueError, match="constant"):
        piv.filament_mask(black)
    good = _frame(seed=3)
    with pytest.raises(ValueError, match=r"images\[1\]"):
        piv.rotation_angles(np.stack([good, black]))

    res = piv.rotation_angles(np.stack([good, two, leaving]), full_output=True)
    np.testing.assert_array_equal(res.flags, [False, True, True])
    with pytest.warns(UserWarning, match="flagged 2 frame"):
        piv.rotation_angles(np.stack([good, two, leaving]))


def test_priors_flag_a_wrong_length():
    img = _frame(seed=4)
    assert piv.centreline(img, n_beads=12, bead_diameter=8.0).ok
    assert piv.centreline(img, length=L_PX * 1.0344).ok
    flagged = piv.centreline(img, n_beads=16, bead_diameter=8.0)
    assert not flagged.ok and "16 beads" in flagged.reason
    assert not piv.centreline(img, length=80.0).ok
    with pytest.raises(ValueError, match="length"):
        piv.filament_mask(img, length=80.0)
    assert piv.filament_mask(img, length=80.0, strict=False).any()
    with pytest.raises(ValueError, match="bead_diameter"):
        piv.centreline(img, n_beads=12)
    with pytest.raises(ValueError, match="polarity"):
        piv.filament_mask(img, polarity="grey")


# ------------------------------------------------------------------------- synthetic beads
def test_bead_chain_rendering():
    nodes = np.column_stack([np.linspace(20.0, 100.0, 41), np.full(41, 40.0)])
    opts = dict(density=0.0, noise=0.0, bit_depth=None, filament_nodes=nodes, n_beads=10,
                bead_radius=4.0, filament_intensity=0.8, seed=0)
    pair = piv.synthetic_pair(STILL, (80, 120), **opts)
    np.testing.assert_allclose(pair.bead_centres[[0, -1], 0], [24.0, 96.0])  # ends at the tips
    img = pair.frame_a - 0.05
    assert img[40, 24] == pytest.approx(0.8, abs=1e-6)  # a bead's centre
    # one bead against a brute-force microscope: the disk's indicator on an 80 x 80 sub-pixel
    # grid, a Gaussian PSF of 0.4 px there, then the pixels' means (converges as 1/80 px to it)
    sup, c, radius = 80, np.array([6.3, 6.7]), 3.7
    ys, xs = (np.indices((14 * sup, 14 * sup)) + 0.5) / sup - 0.5
    disk = ((xs - c[0]) ** 2 + (ys - c[1]) ** 2 <= radius**2).astype(float)
    brute = ndimage.gaussian_filter(disk, 0.4 * sup, mode="constant", truncate=6.0)
    brute = brute.reshape(14, sup, 14, sup).mean(axis=(1, 3))
    one = _render_beads(c[None], radius, (14, 14), psf_sigma=0.4)
    assert np.abs(one - brute).max() < 5e-4
    # the rim of a bead (pixel centre on it): below half (the disk's curvature), and where two
    # beads touch (pitch 8 px) their images add: the blurred union of the two disks
    rim = _render_beads(np.array([[0.0, 0.0]]), 4.0, (9, 9))[0, 4]
    assert 0.45 < rim < 0.5
    assert img[40, 28] == pytest.approx(0.8 * 2 * rim, abs=1e-4)
    assert img[35, 28] < 0.01  # beside the contact of two touching beads
    with pytest.raises(ValueError, match="psf_sigma"):
        piv.synthetic_pair(STILL, (32, 32), psf_sigma=0.0)
    dark = piv.synthetic_pair(STILL, (80, 120), polarity="dark", background=0.6,
                              **{**opts, "filament_intensity": 0.7})
    assert dark.frame_a[40, 24] == pytest.approx(0.6 * 0.3, abs=1e-6)
    stuck = piv.synthetic_pair(STILL, (80, 120), stuck_tracers=5, **opts)
    assert (stuck.frame_a > pair.frame_a + 0.1).sum() >= 5
    tilted = piv.synthetic_pair(STILL, (80, 120), illumination=0.2, **opts)
    assert tilted.frame_a[0, 0] < pair.frame_a[0, 0] < tilted.frame_a[-1, -1]
    seq = piv.rotating_sequence(STILL, S_NODES, 1.0, 6.1, 3, shape=(128, 128), density=0.0,
                                noise=0.0, n_beads=12, bead_radius=4.0, bleaching=0.1,
                                filament_intensity=0.95, seed=0)
    peaks = seq.frames[:, 0].max(axis=(1, 2)) - 0.05
    np.testing.assert_allclose(peaks, 0.95 * np.exp(-0.1 * np.arange(3)), rtol=2e-3)
    with pytest.raises(ValueError, match="n_beads"):
        piv.synthetic_pair(STILL, (32, 32), n_beads=0)
    with pytest.raises(ValueError, match="absorption"):
        piv.synthetic_pair(STILL, (32, 32), polarity="dark", filament_intensity=2.0)
