"""Where a node's vectors sit (issue 14): the co-rotating average returns each node's centroid
and the second moments of its vectors' positions, `to_physical` and the files carry them, and
the joint fit evaluates the model there.

References not written by the library: positions placed by hand (the centroid and moments are
computed here with plain numpy from the rotated positions), and synthetic data made by averaging
the true flow over each node's hand-placed vector positions, each over its PIV window, by a
midpoint rule (not the library's Gauss-Legendre parallelograms).
"""

import numpy as np
import pytest

import inverse
import jaxfil
import piv
from inverse._data import field_data
from inverse._window import shape_matrices
from jaxfil import app

_P = app.FILAMENT_0  # the demo's filament 0
L, RADIUS, A_TRUE, M_TRUE = (_P[k] for k in ("length", "radius", "bending_modulus",
                                             "magnetization"))
FIELD, ETA = _P["field"], _P["viscosity"]
# The demo's 1 Hz case (the flow varies on the window's scale), its 24 px window and 9 px disk
# at 0.65 um/px.
FREQ, H_TRUE, WINDOW, DISK = 1.0, app.DEMO_HEIGHTS[0], 24 * 0.65e-6, 9 * 0.65e-6
N_SEG = 16
XS = np.linspace(-1.05 * L, 1.05 * L, 8)
GX, GY = np.meshgrid(XS, XS)
FAR = (np.abs(GY) > 1.5 * WINDOW) | (np.abs(GX) > L / 2 + 1.5 * WINDOW)
FIL = jaxfil.Filament(L, RADIUS, A_TRUE, M_TRUE, n_segments=N_SEG)


def _rotated(points, angle_deg, centre):
    """Co-rotating positions of image points: shifted to the centre, turned by -angle."""
    t = np.deg2rad(angle_deg)
    q = np.asarray(points, float) - centre
    return np.column_stack([np.cos(t) * q[:, 0] + np.sin(t) * q[:, 1],
                            -np.sin(t) * q[:, 0] + np.cos(t) * q[:, 1]])


def test_centroid_and_spread_of_hand_placed_vectors():
    # Two frames at different angles and centres; scattered vectors (not a PIV grid).
    rng = np.random.default_rng(0)
    frames, angles, centres, pooled = [], [30.0, 200.0], [(40.0, 50.0), (43.0, 47.5)], []
    for ang, cen in zip(angles, centres):
        xy = rng.uniform(0, 90, size=(60, 2))
        u = rng.normal(size=60)
        frames.append(piv.VectorField(x=xy[:, 0], y=xy[:, 1], u=u, v=-u, unit="px"))
        pooled.append(_rotated(xy, ang, np.asarray(cen)))
    pooled = np.concatenate(pooled)
    grid, radius = 10.0, 7.0
    avg = piv.corotating_average(frames, angles, centres, grid=grid, radius=radius)
    n_checked = 0
    for iy, ix in np.ndindex(avg.shape):
        node = np.array([avg.x[iy, ix], avg.y[iy, ix]])
        near = pooled[np.hypot(*(pooled - node).T) <= radius]
        assert avg.count[iy, ix] == len(near)
        if len(near) == 0:
            assert np.all(np.isnan(avg.centroid[:, iy, ix]))
            continue
        c = near.mean(axis=0)
        d = near - c
        moments = [np.mean(d[:, 0] ** 2), np.mean(d[:, 1] ** 2), np.mean(d[:, 0] * d[:, 1])]
        np.testing.assert_allclose(avg.centroid[:, iy, ix], c, rtol=0, atol=1e-9)
        np.testing.assert_allclose(avg.spread[:, iy, ix], moments, rtol=0, atol=1e-9)
        n_checked += len(near) > 1
    assert n_checked > 20
    # The centroids are off the nodes (the point of returning them), by up to the radius.
    off = np.hypot(avg.centroid[0] - avg.x, avg.centroid[1] - avg.y)
    assert np.nanmax(off) > 0.3 * radius and np.nanmax(off) <= radius
    # to_physical: centroids like positions, moments like their products (the mirror of the
    # view from below keeps xy's sign, the view from above flips it); to_pixels undoes it.
    s, dt = 0.65e-6, 0.01
    for view, sign in (("below", 1.0), ("above", -1.0)):
        ph = piv.to_physical(avg, pixel_size=s, dt=dt, view=view)
        np.testing.assert_allclose(ph.centroid[0], avg.centroid[0] * s)
        np.testing.assert_allclose(ph.centroid[1], sign * avg.centroid[1] * s)
        np.testing.assert_allclose(ph.spread[:2], avg.spread[:2] * s**2)
        np.testing.assert_allclose(ph.spread[2], sign * avg.spread[2] * s**2)
        back = piv.to_pixels(ph, pixel_size=s, dt=dt, view=view)
        np.testing.assert_allclose(back.spread, avg.spread, atol=1e-9)
        np.testing.assert_allclose(back.centroid, avg.centroid, atol=1e-9)
    # The fit's data positions are the centroids (the node where a node has none).
    data = field_data(ph.replace(stderr=None))
    have = np.isfinite(ph.centroid[0]).ravel()
    np.testing.assert_array_equal(data.points[have], ph.centroid.reshape(2, -1).T[have])
    with pytest.raises(ValueError, match="spread must have shape"):
        avg.replace(spread=avg.spread[:2])


def test_nodes_seen_by_few_frames_are_masked():
    # Frame 0 covers x in [0, 40], frame 1 only [0, 20]: nodes beyond 20 are seen by one frame.
    y, x = np.mgrid[0:41:4, 0:41:4].astype(float)
    f0 = piv.VectorField(x=x, y=y, u=np.ones_like(x), v=np.zeros_like(x), unit="px")
    part = x <= 20
    f1 = piv.VectorField(x=x[part], y=y[part], u=np.ones(part.sum()), v=np.zeros(part.sum()),
                         unit="px")
    kw = dict(angles=[0.0, 0.0], centres=[(0.0, 0.0)] * 2, grid=4, radius=2.5)
    avg, frames = piv.corotating_average([f0, f1], per_frame=True, min_frames=2, **kw)
    seen = np.sum(frames.count > 0, axis=0)
    np.testing.assert_array_equal(np.isfinite(avg.u), seen >= 2)
    assert np.any(seen == 1) and np.all(avg.flags[seen == 1] == piv.FLAG_MASKED)
    plain = piv.corotating_average([f0, f1], **kw)
    assert np.all(np.isfinite(plain.u[seen >= 1]))
    np.testing.assert_array_equal(piv.corotating_average([f0, f1], min_frames=2, **kw).u, avg.u)
    with pytest.raises(ValueError, match="min_frames"):
        piv.corotating_average([f0, f1], min_frames=0, **kw)


def test_centroid_and_spread_survive_the_average_file(tmp_path):
    f = piv.VectorField(x=np.arange(6.0).reshape(2, 3), y=np.ones((2, 3)), u=np.ones((2, 3)),
                        v=np.zeros((2, 3)), count=np.ones((2, 3)), unit="m",
                        centroid=np.full((2, 2, 3), 0.5), spread=np.full((3, 2, 3), 0.25))
    back = piv.load(piv.save(tmp_path / "avg.h5", f), group="average")
    np.testing.assert_array_equal(back.centroid, f.centroid)
    np.testing.assert_array_equal(back.spread, f.spread)


def test_shape_matrices_have_the_window_and_position_moments():
    c = np.array([[4.0, 1.0, 1.5], [0.0, 0.0, 0.0]]) * 1e-12
    s = shape_matrices(2e-6, c)
    for k in range(2):
        want = (2e-6) ** 2 / 12 * np.eye(2) + np.array([[c[k, 0], c[k, 2]], [c[k, 2], c[k, 1]]])
        np.testing.assert_allclose(s[k] @ s[k].T / 12, want, rtol=1e-12)
        np.testing.assert_allclose(s[k], s[k].T)


# ---- the fit at the centroids --------------------------------------------------------------

def _positions(rng):
    """1-4 vector positions per far node, up to a disk radius off it (as at 3 Hz with nearly
    one orientation per rotation), all drawn to one side so the centroids are off the nodes."""
    out = []
    for x, y in zip(GX[FAR], GY[FAR]):
        n = rng.integers(1, 5)
        r = DISK * np.sqrt(rng.uniform(0.3, 1.0, n))
        phi = rng.uniform(-0.6, 0.6, n) + rng.uniform(0, 2 * np.pi)
        out.append(np.column_stack([x + r * np.cos(phi), y + r * np.sin(phi)]))
    return out


def _window_mean(state, pts, n=8):
    """Mean over the positions of the flow averaged over each one's PIV window (n x n midpoint
    rule), by plain numpy from jaxfil's flow."""
    t = (np.arange(n) + 0.5) / n - 0.5
    sq = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2) * WINDOW
    q = (pts[:, None, :] + sq[None]).reshape(-1, 2)
    uv = app.flow(state, np.column_stack([q, np.full(len(q), H_TRUE)]), ETA)[:, :2]
    return uv.reshape(len(pts), len(sq), 2).mean(axis=(0, 1))


@pytest.fixture(scope="module")
def offset_data():
    """A field whose node values are the windowed true flow averaged over hand-placed vector
    positions off the nodes, with 0.2 % noise; with its centroids and moments."""
    rng = np.random.default_rng(7)
    state = jaxfil.steady_state(FIL, FIELD, FREQ, H_TRUE, ETA)
    positions = _positions(rng)
    uv = np.array([_window_mean(state, p) for p in positions])
    sigma = 0.002 * np.abs(uv).max()
    uv = uv + rng.normal(0, sigma, uv.shape)
    centroid = np.full((2,) + GX.shape, np.nan)
    spread = np.full((3,) + GX.shape, np.nan)
    u, v = np.full(GX.shape, np.nan), np.full(GX.shape, np.nan)
    u[FAR], v[FAR] = uv[:, 0], uv[:, 1]
    for k, p in enumerate(positions):
        iy, ix = np.argwhere(FAR)[k]
        centroid[:, iy, ix] = p.mean(axis=0)
        d = p - p.mean(axis=0)
        spread[:, iy, ix] = [np.mean(d[:, 0]**2), np.mean(d[:, 1]**2), np.mean(d[:, 0] * d[:, 1])]
    field = piv.VectorField(x=GX, y=GY, u=u, v=v, stderr=np.full((2,) + GX.shape, sigma),
                            unit="m", centroid=centroid, spread=spread)
    # The fit before issue 14: the model at the nodes over the window convolved with the
    # uniform disk, as the same compiled program (moments R^2/4 at the nodes).
    at_nodes = field.replace(centroid=np.stack([GX, GY]),
                             spread=np.stack([np.full(GX.shape, DISK**2 / 4)] * 2
                                             + [np.zeros(GX.shape)]))
    return field, at_nodes


@pytest.mark.slow  # ~60 s idle (two joint fits, one compilation): the rod fit below is the fast one
def test_joint_fit_at_the_centroids_removes_a_position_bias(offset_data):
    field, at_nodes = offset_data
    fits = {}
    for label, f in (("centroids", field), ("nodes", at_nodes)):
        fits[label] = inverse.fit([f], FIL, FIELD, [FREQ], ETA, free=("height", "magnetization"),
                                  initial={"height": 1.2 * H_TRUE, "magnetization": 0.9 * M_TRUE},
                                  absolute_sigma=True, window=WINDOW, averaging_radius=DISK,
                                  window_order=3)
    z = {k: [(r.params["height"][0] - H_TRUE) / r.stderr["height"][0],
             (r.params["magnetization"] - M_TRUE) / r.stderr["magnetization"]]
         for k, r in fits.items()}
    chi2 = {k: r.chi2 / r.n_data for k, r in fits.items()}
    print("\nz (h, M):", z, "chi2 / n:", chi2)
    assert fits["centroids"].converged and fits["nodes"].converged
    assert np.all(np.abs(z["centroids"]) < 2.5)
    assert np.max(np.abs(z["nodes"])) > 4  # at the nodes the offsets bias h and M
    assert chi2["centroids"] < 2.0 < chi2["nodes"]
    # The data positions the fit used are the centroids.
    prep = inverse.prepare([field], FIL, FIELD, [FREQ], ETA, free=("height",),
                           initial={"height": H_TRUE}, window=WINDOW, averaging_radius=DISK)
    used = np.asarray(prep.problem.mask[0]).any(axis=1)
    np.testing.assert_allclose(np.asarray(prep.problem.points[0])[used],
                               field.centroid.reshape(2, -1).T[used])
    assert np.shape(prep.problem.window) == (1, GX.size, 2, 2)


def test_height_fit_at_the_centroids_removes_a_position_bias():
    """The straight-rod height fit (closed-form flow, cheap) on rod data averaged over
    hand-placed vector positions off the nodes, each over its PIV window."""
    import jax

    omega = 2 * np.pi * FREQ
    rod = jax.jit(jaxfil.rod_velocity)
    xs = np.array([-0.25, 0.25]) * L
    ys = np.linspace(-0.8 * L, 0.8 * L, 25)
    gx, gy = np.meshgrid(xs, ys)
    keep = np.abs(gy) > 1.5 * WINDOW  # off the rod
    rng = np.random.default_rng(11)
    t = (np.arange(8) + 0.5) / 8 - 0.5
    sq = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2) * WINDOW
    v = np.full(gx.shape, np.nan)
    centroid = np.full((2,) + gx.shape, np.nan)
    spread = np.full((3,) + gx.shape, np.nan)
    nodes, positions = np.argwhere(keep), []
    for iy, ix in nodes:
        n = rng.integers(1, 5)
        r = DISK * np.sqrt(rng.uniform(0.3, 1.0, n))
        phi = rng.uniform(-0.6, 0.6, n) + rng.uniform(0, 2 * np.pi)
        p = np.column_stack([gx[iy, ix] + r * np.cos(phi), gy[iy, ix] + r * np.sin(phi)])
        positions.append(p)
        d = p - p.mean(axis=0)
        centroid[:, iy, ix] = p.mean(axis=0)
        spread[:, iy, ix] = [np.mean(d[:, 0]**2), np.mean(d[:, 1]**2), np.mean(d[:, 0] * d[:, 1])]
    # One evaluation of the rod's flow at every window sample of every position.
    q = (np.concatenate(positions)[:, None, :] + sq[None]).reshape(-1, 2)
    vq = np.asarray(rod(np.column_stack([q, np.full(len(q), H_TRUE)]), H_TRUE, omega, RADIUS,
                        L))[:, 1].reshape(-1, len(sq)).mean(axis=1)  # per position
    owner = np.repeat(np.arange(len(nodes)), [len(p) for p in positions])
    v[tuple(nodes.T)] = np.bincount(owner, vq) / np.bincount(owner)
    sigma = 0.002 * np.nanmax(np.abs(v))
    v = v + rng.normal(0, sigma, v.shape)
    field = piv.VectorField(x=gx, y=gy, u=np.zeros_like(v), v=v,
                            stderr=np.full((2,) + gx.shape, sigma), unit="m",
                            centroid=centroid, spread=spread)
    # The fit before issue 14 as the same compiled program: the disk's uniform moments R^2 / 4
    # at the nodes (S = sqrt(window^2 + 3 R^2) I, the effective square).
    at_nodes = field.replace(centroid=np.stack([gx, gy]), spread=np.stack(
        [np.full(gx.shape, DISK**2 / 4)] * 2 + [np.zeros(gx.shape)]))
    fit = lambda f: inverse.fit_height(f, L, RADIUS, omega, window=WINDOW,  # noqa: E731
                                       averaging_radius=DISK, absolute_sigma=True)
    z = {k: (r.params["height"] - H_TRUE) / r.stderr["height"]
         for k, r in (("centroids", fit(field)), ("nodes", fit(at_nodes)))}
    print(f"\nrod fit: z at the centroids {z['centroids']:+.2f}, at the nodes {z['nodes']:+.2f}")
    assert abs(z["centroids"]) < 2.5
    assert abs(z["nodes"]) > 4
