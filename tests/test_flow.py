"""The flow model: Blake's wall kernels, closed-form segment integrals, velocity_field, rod_velocity,
tracer paths. Checked against no-slip, reciprocity, the unbounded limit, independent high-order
quadrature of the autodiff-built kernels, finite differences and the paper's tracer findings."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil
from jaxfil._flow import filament_flow
from jaxfil._kernels import planar_kernel

L, A_RAD, H, ETA = 72.4e-6, 2.13e-6, 11.6e-6, 1e-3
FIELD, BEND, MAG = 3.44e-3, 2.7e-21, 3.3e-8
RNG = np.random.default_rng(20231207)


def free_stokeslet(r):
    n = np.linalg.norm(r)
    return np.eye(3) / n + np.outer(r, r) / n**3


def free_doublet(r):
    n = np.linalg.norm(r)
    return np.eye(3) / n**3 - 3 * np.outer(r, r) / n**5


@pytest.fixture(scope="module")
def stiff(fil):
    return jaxfil.steady_state(fil.replace(bending_modulus=BEND * 1e6), FIELD, 1.0, H, ETA)


def plane_grid(n, half_width, z):
    g = np.linspace(-half_width, half_width, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x, y, np.full_like(x, z)], -1).reshape(-1, 3)


# --- pointwise kernels -------------------------------------------------------------------------


def test_kernels_vanish_on_the_wall():
    y = np.column_stack([RNG.normal(size=(20, 2)), RNG.uniform(0.2, 3.0, 20)])
    x = np.column_stack([RNG.normal(size=(20, 2)) * 3, np.zeros(20)])
    s = jaxfil.wall_stokeslet(x, y)
    d = jaxfil.wall_source_doublet(x, y)
    scale_s = np.abs(jaxfil.wall_stokeslet(x + [0, 0, 0.5], y)).max()
    scale_d = np.abs(jaxfil.wall_source_doublet(x + [0, 0, 0.5], y)).max()
    # On the wall the image terms cancel the free ones: what is left is their round-off (a few
    # 1e-16 of terms as large as the scale, more or less depending on the CPU's arithmetic); a
    # wrong image system leaves O(1) of the scale.
    assert np.abs(s).max() < 1e-12 * scale_s
    assert np.abs(d).max() < 1e-12 * scale_d


def test_stokeslet_reciprocity():
    x = np.column_stack([RNG.normal(size=(30, 2)), RNG.uniform(0.1, 2.0, 30)])
    y = np.column_stack([RNG.normal(size=(30, 2)), RNG.uniform(0.1, 2.0, 30)])
    sxy = np.asarray(jaxfil.wall_stokeslet(x, y))
    syx = np.asarray(jaxfil.wall_stokeslet(y, x))
    np.testing.assert_allclose(sxy, np.swapaxes(syx, -1, -2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("h", [1e2, 1e3, 1e4])
def test_unbounded_limit_far_from_the_wall(h):
    """At distance r << h from a source high above the wall, the wall correction is O(r/h)."""
    y = np.array([0.1, -0.2, h])
    r = np.array([0.7, 0.4, -0.5])
    s = np.asarray(jaxfil.wall_stokeslet(y + r, y))
    d = np.asarray(jaxfil.wall_source_doublet(y + r, y))
    rel_s = np.abs(s - free_stokeslet(r)).max() / np.abs(free_stokeslet(r)).max()
    rel_d = np.abs(d - free_doublet(r)).max() / np.abs(free_doublet(r)).max()
    assert rel_s < 3 * np.linalg.norm(r) / h
    assert rel_d < 3 * (np.linalg.norm(r) / h) ** 3


def test_planar_form_matches_the_tensors():
    """The power-by-power form used for the closed-form integrals equals (S + eps D) f."""
    for _ in range(10):
        y = np.array([*RNG.normal(size=2), RNG.uniform(0.3, 2)])
        x = np.array([*RNG.normal(size=2), RNG.uniform(0.0, 3)])
        f = np.array([*RNG.normal(size=2), 0.0])
        eps = RNG.uniform(0.01, 0.2)
        ref = (jaxfil.wall_stokeslet(x, y) + eps * jaxfil.wall_source_doublet(x, y)) @ f
        got = planar_kernel(jnp.asarray(x), jnp.asarray(y), jnp.asarray(f), eps)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-13 * np.abs(ref).max())


# --- segment integrals against independent quadrature ------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


@jax.jit
def _kernel_times_force(x, y, f, eps):
    return (jaxfil.wall_stokeslet(x, y) + eps * jaxfil.wall_source_doublet(x, y)) @ f


_kernel_batch = jax.jit(jax.vmap(jax.vmap(_kernel_times_force, (None, 0, 0, None)),
                                 (0, None, None, None)))


def quadrature_flow(points, nodes, force, radius, panels):
    """Composite Gauss-Legendre (8 points x `panels` per segment) of the autodiff kernels."""
    s = ((np.arange(panels)[:, None] + 0.5 * (1 + _GL_X[None])) / panels).ravel()
    w = np.tile(_GL_W / (2 * panels), panels)
    ys, fs, ws = [], [], []
    for k in range(len(nodes) - 1):
        ell = np.linalg.norm(nodes[k + 1] - nodes[k])
        ys.append(nodes[k] + s[:, None] * (nodes[k + 1] - nodes[k]))
        fs.append(force[k] * (1 - s[:, None]) + force[k + 1] * s[:, None])
        ws.append(w * ell)
    ys, fs, ws = (np.concatenate(v) for v in (ys, fs, ws))
    k = np.asarray(_kernel_batch(jnp.asarray(points), jnp.asarray(ys), jnp.asarray(fs),
                                 0.5 * radius**2))
    return np.einsum("psi,s->pi", k, ws) / (8 * np.pi)


def test_closed_form_matches_quadrature_near_and_far():
    h, a = 1.0, 0.3
    t = np.linspace(-1, 1, 7)
    nodes = np.stack([t * 2.0, 0.4 * t**2 - 0.2 * t**3, np.full_like(t, h)], -1)
    force = np.stack([np.cos(3 * t), np.sin(2 * t) + 0.3, np.zeros_like(t)], -1)
    points = np.array([
        [0.1, 0.0 + a * 1.05, h],        # just outside the filament, in its plane
        [2.0 + 1.05 * a, 0.2, h],        # beyond an end, on the axis of the last segment
        [-0.5, 0.1, h + 1.2 * a],        # above the filament
        [0.3, -0.4, 0.05],               # close to the wall
        [4.0, 3.0, 0.7],                 # a few lengths away
        [30.0, -20.0, 2.0],              # far away
    ])
    got = np.asarray(filament_flow(points, nodes, force, np.zeros_like(force), a, 1.0, True))
    ref = quadrature_flow(points, nodes, force, a, panels=16)
    err = np.abs(got - ref).max(axis=1) / np.abs(ref).max(axis=1)
    assert err.max() < 1e-10, err


def _test_points(state, n_grid=9):
    """A plane grid, points just outside the filament, near the wall, above it and far away."""
    nodes = np.asarray(state.nodes)
    h = float(nodes[0, 2])
    normal = np.array([0.0, 1.0, 0.0])
    close = np.concatenate([nodes[::2] + 1.05 * A_RAD * normal, nodes[1::3] - 1.6 * A_RAD * normal,
                            nodes[::4] + [0.0, 0.0, 1.3 * A_RAD]])
    return np.concatenate([plane_grid(n_grid, 0.9 * L, h), close,
                           plane_grid(5, L, 0.2 * h), plane_grid(5, L, 3 * h),
                           [[5 * L, -3 * L, h], [0.51 * L, 0.0, h]]])


# N = 20 takes the closed-form near rule and N = 80 quadrature (test_flow_near_rule.py); N = 40
# (1.5 segment lengths 2.7 um > radius) repeats the closed-form path (17 s) and runs with -m slow.
@pytest.mark.parametrize("n_segments, wall", [
    (80, True), pytest.param(40, True, marks=pytest.mark.slow), (20, True), (80, False)])
def test_near_far_split_matches_the_closed_form(n_segments, wall):
    """The default near/far evaluation (Gauss-Legendre far away, closed form or order-6 rules
    close by) agrees with every segment in closed form. N = 40 and 20 are thinner than 1.5
    segment lengths and use the closed-form branch next to the point; N = 80 does not."""
    f = jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=n_segments)
    st = jaxfil.steady_state(f, FIELD, 2.0, H if wall else jnp.inf, ETA)
    pts = _test_points(st)
    args = (pts, st.nodes, st.force_density, st.velocity, A_RAD, ETA, wall)
    fast = np.asarray(filament_flow(*args))
    exact = np.asarray(filament_flow(*args, exact=True))
    assert np.all(np.isfinite(fast))
    err = np.abs(fast - exact).max() / np.abs(exact).max()
    assert err < 1e-9, err


def test_no_jump_where_the_nearest_segment_changes(bent):
    """The near window follows the nearest segment; its blend keeps the field continuous when the
    window moves. Without the blend (window weights all 1) the field steps by 1.6e-12 to 3.7e-12
    of its size at this point, which would show in finite differences of fits.

    Round-off-independent: the point lies on the concave side of the bend, where the two
    candidate segments' distances cross at an angle (on the convex side they tie exactly over a
    wedge around the node and round-off picks the nearest). The switch is bisected to 1e-15
    segment lengths, then the field is compared at +-delta and +-3 delta with delta = 1e-6
    segment lengths: large against the bisection's resolution and the round-off in the
    distances (which differ by ~1e-7 segment lengths there), small against the field's
    variation (its cubic term is ~1e-20 of it). For a smooth field the step across +-delta is a
    third of that across +-3 delta up to round-off (~1e-15); a jump J leaves 2/3 J."""
    from jaxfil._flow import _nearest_on_centre_line

    nearest_index = jax.jit(lambda p: _nearest_on_centre_line(p[None], bent.nodes)[1][0])

    def nearest(p):
        return int(nearest_index(jnp.asarray(p)))

    nodes = np.asarray(bent.nodes)
    k = len(nodes) // 3
    t = (nodes[k + 1] - nodes[k - 1]) / np.linalg.norm(nodes[k + 1] - nodes[k - 1])
    concave = nodes[k + 1] - 2 * nodes[k] + nodes[k - 1]  # towards the centre of curvature
    concave -= np.dot(concave, t) * t
    assert np.linalg.norm(concave[:2]) > 1e-3 * np.linalg.norm(nodes[k + 1] - nodes[k])
    base = nodes[k] + 3 * A_RAD * concave / np.linalg.norm(concave)
    ell = L / (len(nodes) - 1)
    lo, hi = base - 0.6 * ell * t, base + 0.6 * ell * t
    k_lo = nearest(lo)
    assert nearest(hi) != k_lo
    for _ in range(50):  # bisect for the point where the nearest segment changes
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if nearest(mid) == k_lo else (lo, mid)
    x0, step = 0.5 * (lo + hi), 1e-6 * ell * t
    pts = np.stack([x0 - step, x0 + step, x0 - 3 * step, x0 + 3 * step])
    assert nearest(pts[0]) == k_lo != nearest(pts[1])
    u = np.asarray(jaxfil.velocity_field(bent, pts))
    jump = np.abs((u[1] - u[0]) - (u[3] - u[2]) / 3).max() / np.abs(u).max()
    assert jump < 1e-13, jump


def test_skipped_near_tiles_change_nothing(bent):
    """Tiles of points farther than the blend from the centre line skip the near correction.
    Skipping must give exactly what computing every tile gives (the blend weights vanish there),
    on a grid where some tiles are skipped and some are not; and under vmap over states, where
    the skip becomes a select, the result is the same again."""
    from jaxfil._flow import _BLEND_END, _near_far, _nearest_on_centre_line
    from jaxfil._quadrature import TILE

    close = np.asarray(bent.nodes[::4]) + 1.6 * A_RAD * np.array([0.0, 1.0, 0.0])
    pts = jnp.asarray(np.concatenate([plane_grid(12, L, H), close]))
    dist, k, _ = _nearest_on_centre_line(pts, bent.nodes)
    ell = L / (bent.nodes.shape[0] - 1)
    n_tiles = -(-len(pts) // TILE)
    padded = np.concatenate([np.asarray(dist), np.full(n_tiles * TILE - len(pts), dist[0])])
    near_tiles = np.any(padded.reshape(n_tiles, TILE) < _BLEND_END * ell, axis=1)
    assert near_tiles.any() and not near_tiles.all(), near_tiles

    nodes, f = bent.nodes, bent.force_density
    args = (nodes[:-1], nodes[1:], f[:-1], f[1:], 0.5 * A_RAD**2, 1.0, A_RAD)
    skipping = _near_far(pts, k, dist, *args)
    every_tile = _near_far(pts, k, jnp.zeros_like(dist), *args)
    # Round-off level, not bit-exact (the sums may be ordered differently); a tile skipped while
    # its weights are not 0 would be off by ~1e-2 of the field.
    np.testing.assert_allclose(skipping, every_tile, rtol=0,
                               atol=1e-13 * float(jnp.abs(every_tile).max()))

    other = jaxfil.steady_state(jaxfil.Filament(L, A_RAD, BEND, MAG, n_segments=40), FIELD, 1.0,
                                H, ETA)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), bent, other)
    batched = jax.jit(jax.vmap(jaxfil.velocity_field, (0, None)))(both, pts)
    for state, u_batched in zip((bent, other), batched):
        u = jaxfil.velocity_field(state, pts)
        np.testing.assert_allclose(u_batched, u, rtol=0, atol=1e-13 * float(jnp.abs(u).max()))


def test_rod_velocity_matches_quadrature():
    """Single straight segment (the paper's rod) in closed form vs quadrature, near and far."""
    omega = 2 * np.pi * 3.0
    _, c_perp, _ = jaxfil._drag.drag_log_factors(L, A_RAD, H)
    points = np.array([[0.3 * L, 1.2 * A_RAD, H], [0.25 * L, 0.3 * L, H], [-0.55 * L, 0.0, H],
                       [0.1 * L, 0.2 * L, 0.3 * H], [2 * L, L, 2 * H]])
    got = np.asarray(jaxfil.rod_velocity(points, H, omega, A_RAD, L))
    nodes = np.array([[-L / 2, 0, H], [L / 2, 0, H]])
    force = 8 * np.pi * ETA * np.array([[0, -L / 2, 0], [0, L / 2, 0]]) * omega / (2 * float(c_perp))
    ref = quadrature_flow(points, nodes, force, A_RAD, panels=128) / ETA
    err = np.abs(got - ref).max(axis=1) / np.abs(ref).max(axis=1)
    assert err.max() < 1e-10, err


# --- velocity_field ----------------------------------------------------------------------------


def test_no_slip_at_the_wall(bent):
    wall = plane_grid(9, 1.5 * L, 0.0)
    u = np.asarray(jaxfil.velocity_field(bent, wall))
    u_scale = np.abs(np.asarray(jaxfil.velocity_field(bent, plane_grid(9, 1.5 * L, H)))).max()
    assert np.abs(u).max() < 1e-12 * u_scale
    u_rod = np.asarray(jaxfil.rod_velocity(wall, H, 6.0, A_RAD, L))
    assert np.abs(u_rod).max() < 1e-12 * np.abs(jaxfil.rod_velocity(wall + [0, 0, H], H, 6.0,
                                                                      A_RAD, L)).max()


def test_points_inside_move_with_the_filament(bent):
    k = 13
    mid = 0.5 * (bent.nodes[k] + bent.nodes[k + 1])
    nodes = np.asarray(bent.nodes)
    mid = np.asarray(mid)
    t0 = (nodes[1] - nodes[0]) / np.linalg.norm(nodes[1] - nodes[0])
    # Beyond the first node along the end tangent: the nearest centre-line point is that node.
    inside = np.array([mid + [0, 0, 0.5 * A_RAD], nodes[0] - 0.3 * A_RAD * t0])
    u = np.asarray(jaxfil.velocity_field(bent, inside))
    np.testing.assert_allclose(u[0], 0.5 * (bent.velocity[k] + bent.velocity[k + 1]), rtol=1e-12)
    np.testing.assert_allclose(u[1], bent.velocity[0], rtol=1e-12)
    # The flow just outside matches the filament speed to within the slender-body accuracy.
    outside = np.asarray(jaxfil.velocity_field(bent, (mid + [0, 0, 1.01 * A_RAD])[None]))[0]
    v = np.asarray(0.5 * (bent.velocity[k] + bent.velocity[k + 1]))
    assert np.linalg.norm(outside - v) < 0.5 * np.linalg.norm(v)


def test_stiff_filament_field_equals_rod_velocity(stiff):
    """A nearly rigid filament's polyline field reproduces the single closed-form rod away from it
    (same linear force density zeta_perp omega x e_y: the rod's straight-line result)."""
    pts = plane_grid(11, 1.2 * L, H)
    pts = pts[np.linalg.norm(pts[:, :2] - np.clip(pts[:, :2], [-L / 2, 0], [L / 2, 0]), axis=1)
              > 3 * A_RAD]
    u_fil = np.asarray(jaxfil.velocity_field(stiff, pts))
    u_rod = np.asarray(jaxfil.rod_velocity(pts, H, stiff.omega, A_RAD, L))
    assert float(jnp.abs(stiff.nodes[:, 1]).max()) < 1e-5 * L
    assert np.abs(u_fil - u_rod).max() < 1e-4 * np.abs(u_rod).max()


def test_unbounded_limit_of_the_rod():
    """With the wall pushed far away the rod's flow tends to the free-space one (h = inf)."""
    omega = 5.0
    rel = np.array([[0.3 * L, 0.2 * L, 0.0], [0.0, 0.6 * L, 0.1 * L], [0.7 * L, 0.0, 0.0]])
    free = np.asarray(jaxfil.rod_velocity(rel, jnp.inf, omega, A_RAD, L))
    errs = []
    for h in (1e2 * L, 1e3 * L):
        near = np.asarray(jaxfil.rod_velocity(rel + [0, 0, h], h, omega, A_RAD, L))
        errs.append(np.abs(near - free).max() / np.abs(free).max())
    assert errs[1] < errs[0] / 5 and errs[1] < 1e-2


def test_velocity_scales_with_omega_not_viscosity():
    pts = plane_grid(5, L, H)
    u1 = jaxfil.rod_velocity(pts, H, 2.0, A_RAD, L)
    u2 = jaxfil.rod_velocity(pts, H, -4.0, A_RAD, L)
    np.testing.assert_allclose(u2, -2.0 * u1, rtol=1e-12, atol=1e-25)


# slow (~60 s, its own gradient program through the steady state and the flow): the default
# suite checks the same chain's derivatives against central differences in
# test_inverse_fit::test_jacobian_and_gradient_match_central_differences (d field / d (ln h,
# ln A, ln M)), test_mechanics::test_steady_state_gradients_match_finite_differences and
# test_mixing::test_flux_of_fit_parameters_and_its_gradient.
@pytest.mark.slow
def test_gradient_of_field_loss_matches_finite_differences(fil):
    """d/d(log h, log A, log M) of a scalar of the steady flow, central differences, rel < 1e-6."""
    pts = jnp.asarray(plane_grid(5, 0.9 * L, H))

    def loss(logp):
        h, a_mod, m = jnp.exp(logp)
        f = fil.replace(bending_modulus=a_mod, magnetization=m)
        st = jaxfil.steady_state(f, FIELD, 3.0, h, ETA, throw=False)
        u = jaxfil.velocity_field(st, pts.at[:, 2].set(h))
        return jnp.sum(u[:, :2] ** 2) * 1e8

    p0 = jnp.log(jnp.array([H, BEND, MAG]))
    grad = np.asarray(jax.jit(jax.grad(loss))(p0))
    loss_jit = jax.jit(loss)
    fd = []
    for i in range(3):
        step = 1e-4
        e = jnp.zeros(3).at[i].set(step)
        # Fourth-order central difference, so truncation error stays well below 1e-6.
        fd.append((-loss_jit(p0 + 2 * e) + 8 * loss_jit(p0 + e) - 8 * loss_jit(p0 - e)
                   + loss_jit(p0 - 2 * e)) / (12 * step))
    fd = np.asarray(fd)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_jit_vmap_grad_compose(bent):
    # vmap and grad run under jit: one compiled program each instead of one per primitive
    # (eagerly they compiled ~500 small programs, 4 min on 2 busy cores); the transformations
    # and what they must equal are the same.
    pts = jnp.asarray(plane_grid(4, L, H))
    u = jaxfil.velocity_field(bent, pts)
    np.testing.assert_allclose(jax.jit(jaxfil.velocity_field)(bent, pts), u, rtol=1e-11,
                               atol=1e-12 * float(jnp.abs(u).max()))
    per_point = jax.jit(jax.vmap(lambda p: jaxfil.velocity_field(bent, p[None])[0]))(pts)
    np.testing.assert_allclose(per_point, u, rtol=1e-12, atol=1e-20)

    def rod(h):
        return jaxfil.rod_velocity(pts.at[:, 2].set(h), h, 3.0, A_RAD, L)

    heights = jnp.array([5e-6, 10e-6, 20e-6])
    rods = jax.jit(jax.vmap(rod))(heights)
    assert rods.shape == (3, pts.shape[0], 3) and bool(jnp.all(jnp.isfinite(rods)))
    np.testing.assert_allclose(rods[1], rod(10e-6), rtol=1e-12, atol=1e-20)
    g = jax.jit(jax.grad(lambda h: rod(h)[3, 1]))(H)
    step = 1e-9
    fd = (rod(H + step)[3, 1] - rod(H - step)[3, 1]) / (2 * step)
    np.testing.assert_allclose(g, fd, rtol=1e-5)
    # Gradients through points inside the filament stay finite.
    gi = jax.jit(jax.grad(lambda x: jnp.sum(jaxfil.velocity_field(bent, x))))(bent.nodes[:3] + 1e-7)
    assert bool(jnp.all(jnp.isfinite(gi)))


def test_bad_input(bent):
    with pytest.raises(ValueError, match="above the wall"):
        jaxfil.velocity_field(bent, np.array([[0.0, 0.0, -1e-6]]))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        jaxfil.velocity_field(bent, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        jaxfil.velocity_field(bent, np.array([[np.nan, 0.0, 1e-6]]))
    with pytest.raises(ValueError, match="height > radius"):
        jaxfil.rod_velocity(np.zeros((1, 3)), 1e-6, 3.0, A_RAD, L)
    with pytest.raises(eqx.EquinoxRuntimeError, match="above the wall"):
        eqx.filter_jit(jaxfil.velocity_field)(bent, jnp.array([[0.0, 0.0, -1e-6]]))


# --- tracers -----------------------------------------------------------------------------------


def test_tracers_near_a_bent_filament_rise_and_are_drawn_in(bent, stiff):
    """The paper's finding: near a bent filament a tracer is drawn towards the centre and rises
    away from the wall; near a straight rod it only oscillates about its height (reversibility)."""
    starts = jnp.array([[0.1 * L, 0.15 * L, H], [0.3 * L, 0.1 * L, H]])
    p_bent = jaxfil.tracer_paths(bent, starts, n_rotations=8, n_save=33)
    p_rod = jaxfil.tracer_paths(stiff, starts, n_rotations=8, n_save=33)
    r = lambda p: np.linalg.norm(np.asarray(p.corotating[..., :2]), axis=-1)  # noqa: E731
    z_bent = np.asarray(p_bent.corotating[..., 2]) / H
    z_rod = np.asarray(p_rod.corotating[..., 2]) / H
    assert np.all(z_bent[:, -1] > 1.5) and np.all(r(p_bent)[:, -1] < r(p_bent)[:, 0])
    # Rod: no drift. The mean height over the second half equals that over the first half.
    half = z_rod.shape[1] // 2
    np.testing.assert_allclose(z_rod[:, half:].mean(1), z_rod[:, :half].mean(1), rtol=0.05)
    assert np.all(np.abs(z_rod - 1).max(axis=1) < 0.5)
    # Lab and co-rotating frames coincide at t = 0 and differ by the rotation omega t.
    np.testing.assert_allclose(p_bent.lab[:, 0], starts, rtol=1e-12)
    angle = float(bent.omega * p_bent.ts[5])
    c, s = np.cos(angle), np.sin(angle)
    x, y = np.asarray(p_bent.corotating[0, 5, :2])
    np.testing.assert_allclose(p_bent.lab[0, 5, :2], [c * x - s * y, s * x + c * y], rtol=1e-12)


def test_far_tracer_is_nearly_at_rest_in_the_lab(bent):
    p = jaxfil.tracer_paths(bent, jnp.array([[6 * L, 0.0, H]]), n_rotations=1, n_save=11)
    drift = np.linalg.norm(np.asarray(p.lab[0, -1] - p.lab[0, 0]))
    assert drift < 1e-2 * L
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        jaxfil.tracer_paths(bent, jnp.zeros(3))
