"""The bead_diameter prior on beads whose profile the bead model does not assume.

The beads are drawn here (a sphere's projected thickness, pixel-integrated, Gaussian PSF of 1 px),
not by piv/_synthetic.py, whose uniform disks under a 2-D PSF are the model's own profile. Their
half-maximum contour lies well inside the physical bead, and with gaps the half-maximum pieces lie
farther apart than the default grouping distance; the given diameter fixes both.
"""

import numpy as np
import pytest
from scipy import ndimage

import piv

DIAMETER, N_BEADS, GAP = 8.0, 10, 3.0  # px
SHAPE = (120, 140)


def _sphere_chain(polarity, seed):
    """Image of a bent chain of sphere-thickness beads with gaps among tracers; true centres."""
    rng = np.random.default_rng(seed)
    r = DIAMETER / 2
    s = (np.arange(N_BEADS) - (N_BEADS - 1) / 2) * (DIAMETER + GAP)
    bend = 0.004 * s**2  # a gentle arc, so that the chain is not axis-aligned
    a = np.deg2rad(25.0)
    centres = np.column_stack([70 + s * np.cos(a) - bend * np.sin(a),
                               60 + s * np.sin(a) + bend * np.cos(a)])
    sup = 4  # sub-pixels per pixel side
    ys, xs = np.mgrid[0:SHAPE[0] * sup, 0:SHAPE[1] * sup]
    xs, ys = (xs + 0.5) / sup - 0.5, (ys + 0.5) / sup - 0.5
    thick = np.zeros(xs.shape)
    for x, y in centres:
        thick = np.maximum(thick, np.sqrt(np.clip(r**2 - (xs - x) ** 2 - (ys - y) ** 2, 0, None)))
    beads = ndimage.gaussian_filter(thick.reshape(SHAPE[0], sup, SHAPE[1], sup).mean(axis=(1, 3)),
                                    1.0) / r
    beads /= beads.max()
    tracers = np.zeros(SHAPE)
    n = rng.poisson(0.02 * SHAPE[0] * SHAPE[1])
    tracers[rng.integers(0, SHAPE[0], n), rng.integers(0, SHAPE[1], n)] = 1.0
    tracers = ndimage.gaussian_filter(tracers, 0.75)
    tracers *= (0.8 / 3) / ndimage.gaussian_filter(np.pad([[1.0]], 3), 0.75).max()
    if polarity == "bright":
        img = 0.05 + 0.8 * beads + tracers
    else:  # absorbs 70 % at the bead's centre; tracers in front of the beads are hidden
        img = 0.6 * (1 - 0.7 * beads) + tracers * (beads < 0.05)
    return img + 0.02 * rng.standard_normal(SHAPE), centres


@pytest.mark.parametrize("polarity", ["bright", "dark"])
def test_bead_diameter_prior_on_sphere_beads_with_gaps(polarity):
    img, centres = _sphere_chain(polarity, seed=3)
    rows, cols = np.indices(SHAPE)
    truth = np.zeros(SHAPE, dtype=bool)
    for x, y in centres:
        truth |= (cols - x) ** 2 + (rows - y) ** 2 <= (DIAMETER / 2) ** 2
    seg = piv.segment_filament(img, bead_diameter=DIAMETER, n_beads=N_BEADS)
    assert seg.ok, seg.reason  # one object, of the length the priors predict
    covered = (seg.core & truth).sum() / truth.sum()
    false = (seg.core & ~truth).sum() / truth.sum()
    # The 98 % is not reached on every frame: centre errors of 0.1-0.26 px (tracers in
    # the centroid) cost 2-4 % of a disk of 4 px radius (10 frames, seeds 0-4, bright and dark:
    # covered 0.964 min, 0.987 median; false <= 0.028). Without the prior: 0.4-0.85 covered.
    assert covered >= 0.96 and false <= 0.05, (covered, false)
    # every bead of the gapped chain is in the one object, each found near its centre
    assert len(seg.beads.centres) == N_BEADS
    off = np.hypot(*(seg.beads.centres[:, None] - centres[None]).T).min(axis=0)
    assert off.max() < 0.5, off
