"""End to end: synthetic µPIV images of a rotating filament -> piv -> co-rotating average -> fit.

The images are rendered by :func:`piv.rotating_sequence` from the forward model's own flow
(``jaxfil.steady_state`` + ``jaxfil.velocity_field``) with known height and magnetisation; angles
and centres are measured from the images (:func:`piv.rotation_angles`,
:func:`piv.rotation_centre`), fields by multi-pass window deformation and averaged in the
co-rotating frame. PIV measures displacements over the inter-frame time dt, during which the
flow pattern turns by omega dt, so each field is aligned with the filament's angle at mid-exposure
(the mean of the angles measured in the two frames). The joint fit of height and magnetisation
must recover the truth within two standard errors.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import inverse
import jaxfil
import piv

L, RADIUS = 72.4e-6, 2.13e-6
A_TRUE, M_TRUE, FIELD, ETA = 2.7e-21, 3.3e-8, 3.44e-3, 1e-3
FREQUENCY, H_TRUE = 3.0, 11.6e-6
PIXEL, DT = 0.5e-6, 4e-3  # 0.5 µm/px; 4 ms between frames (the pattern turns by 4.3 deg)
CHUNK = 4096


def _chunked(state):
    """The forward model's flow as a numpy function of (P, 3) points, one compiled shape."""
    vel = jax.jit(lambda p: jaxfil.velocity_field(state, p, ETA))

    def velocity(points):
        out = np.empty_like(points)
        for s in range(0, len(points), CHUNK):
            block = points[s:s + CHUNK]
            padded = np.zeros((CHUNK, 3))
            padded[:, 2] = H_TRUE
            padded[:len(block)] = block
            padded[:, 2] = np.maximum(padded[:, 2], 0.0)
            out[s:s + CHUNK] = np.asarray(vel(jnp.asarray(padded)))[:len(block)]
        return out

    return velocity


# ~2 min (rendering, multi-pass PIV of 12 pairs, a joint fit): under `slow` for the suite's time;
# tests/test_demo.py checks the same chain, images -> PIV -> average -> fit, against the truth.
@pytest.mark.slow
def test_images_to_parameters():
    fil = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=20)
    state = jaxfil.steady_state(fil, FIELD, FREQUENCY, H_TRUE, ETA)
    seq = piv.rotating_sequence(
        _chunked(state), np.asarray(state.nodes), FREQUENCY, 6.1, 12, shape=(320, 320),
        pixel_size=PIXEL, dt=DT, view="below", density=0.03, focal_plane=H_TRUE, depth=4e-6,
        depth_of_field=4e-6, noise=0.02, bead_radius=RADIUS / PIXEL, seed=3)
    angles_a = piv.rotation_angles(seq.frames[:, 0])
    angles_b = piv.rotation_angles(seq.frames[:, 1])
    turn = np.mod(angles_b - angles_a + 90.0, 180.0) - 90.0
    assert np.allclose(turn, np.rad2deg(2 * np.pi * FREQUENCY * DT), atol=0.5)
    angles = angles_a + turn / 2  # mid-exposure
    _, centres = piv.rotation_centre(seq.frames[:, 0], angles_a)
    fields = [piv.correlate(a, b, window=(64, 32, 16), step=(32, 16, 8),
                            mask=piv.filament_mask(a)) for a, b in seq.frames]
    # 11 x 11 nodes 16 µm apart; a small averaging radius (3 µm) keeps the steep near field
    avg = piv.corotating_average(fields, angles, centres, grid=32, radius=6, extent=160,
                                 out_unit="m", pixel_size=PIXEL, dt=DT, view="below")
    assert avg.shape == (11, 11) and avg.unit == "m"
    # Fit the band 12-40 µm from the filament's straight core: closer in, interrogation windows
    # straddle the masked filament; farther out, the flow is below the PIV resolution.
    distance = np.hypot(np.maximum(np.abs(avg.x) - L / 2, 0.0), avg.y)
    band = (distance > 12e-6) & (distance < 40e-6)
    avg = avg.replace(flags=np.where(band, avg.flags, piv.FLAG_MASKED))
    start = jaxfil.Filament(L, RADIUS, A_TRUE, 4.5e-8, n_segments=20)  # M 36% off
    res = inverse.fit([avg], start, FIELD, [FREQUENCY], ETA, free=("height", "magnetization"))
    print("\n" + str(res))
    assert res.converged, res.message
    h, se_h = res.params["height"][0], res.stderr["height"][0]
    m, se_m = res.params["magnetization"], res.stderr["magnetization"]
    print(f"height {h:.4g} +- {se_h:.2g} m (truth {H_TRUE}), magnetisation {m:.4g} +- "
          f"{se_m:.2g} A m (truth {M_TRUE})")
    assert abs(h - H_TRUE) < 2 * se_h
    assert abs(m - M_TRUE) < 2 * se_m
    assert se_h < 0.02 * H_TRUE and se_m < 0.15 * M_TRUE  # and the data do pin them down
    assert res.dropped[0]["flagged"] > 0 and res.n_data > 50
