"""The flow around the filament: wall-corrected slender-body integrals along the centre line.

``u_i(x) = 1/(8 pi eta) * int (S_ij + a^2/2 D_ij) f_j dl`` with Blake's wall Stokeslet S, the wall
source doublet D and the force density f exerted on the fluid, linear along each straight segment.
The segments next to a field point are integrated in closed form (:mod:`jaxfil._segments`) or,
for a filament thicker than 1.5 segment lengths, by an order-6 Gauss-Legendre rule that is as exact
there; all other segments by order-4 Gauss-Legendre (:mod:`jaxfil._quadrature`), whose error
falls like (4 d / l)^-8 with the distance d. Together they agree with the all-closed-form sum
(``exact=True``) to 3e-10 of the field, ~4x faster warm and in reverse mode. Points
closer than the radius a to the centre line lie inside the filament and get its own velocity.
The centre line lies in a plane z = const (always so for :class:`SteadyState`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check, is_traced, jit_host_checked
from ._drag import drag_log_factors
from ._kernels import planar_kernel_terms
from ._quadrature import gauss_sources, map_tiles, point_force_sum, window_sum
from ._segments import segment_moments
from ._steady import SteadyState

_EZ = np.array([0.0, 0.0, 1.0])


def _pair_integrals(points, start, end, f_start, f_end, eps, wall):
    """Closed-form ``int (S + eps D)(x, y) f(y) dl`` over each segment, free part and images.

    points (P, 3); start, end, f_start, f_end (1 | P, K, 3): K segments shared by every point or
    one set per point, each parallel to the wall (start_z = end_z = h), f parallel to the wall;
    ``wall`` scales the image terms (1 or 0). Returns the per-segment (P, K, 3) contributions.
    """
    n_seg = start.shape[-2]
    seg = end - start
    ell = jnp.linalg.norm(seg, axis=-1)
    e = seg / ell[..., None]
    g = (f_end - f_start) / ell[..., None]  # force density gradient along the segment
    # Sources: the segments themselves, then their mirror images below the wall (2K in all).
    src = jnp.concatenate([start, start * np.array([1.0, 1.0, -1.0])], axis=-2)
    e2, g2, f2 = (jnp.concatenate([v, v], axis=-2) for v in (e, g, f_start))
    ell2 = jnp.concatenate([ell, ell], axis=-1)
    d0 = points[:, None, :] - src  # (P, 2K, 3)
    c = jnp.sum(d0 * e2, axis=-1)  # foot of the perpendicular, arc length from start
    d_perp = d0 - c[..., None] * e2
    b = jnp.sum(d_perp**2, axis=-1)
    moments = segment_moments(-c, ell2 - c, b)
    f_a = f2 + c[..., None] * g2  # force density at the foot
    eg = jnp.sum(e2 * g2, axis=-1)
    p0 = jnp.sum(d_perp * f_a, axis=-1)
    p1 = jnp.sum(d_perp * g2, axis=-1) - jnp.sum(e2 * f2, axis=-1) - c * eg
    p2 = -eg
    free, image = planar_kernel_terms(points[:, None, 2], start[..., 2], eps)
    zero = jnp.zeros_like(free[1][0])
    # Sum the powers of 1/rho first, so that the (P, 2K, 3) vector work is done once.
    a0 = a1 = b_perp = b_along = g_z = 0.0
    for m in (1, 3, 5, 7):
        alpha, beta, gamma = (jnp.concatenate([fr, wall * im], axis=-1) for fr, im in zip(
            free.get(m, (zero, zero, zero)), image[m]))
        j0, j1, j2, j3 = moments[m]
        scalar = p0 * j0 + p1 * j1 + p2 * j2  # int (d . f) / rho^m
        a0 = a0 + alpha * j0
        a1 = a1 + alpha * j1
        b_perp = b_perp + beta * scalar
        b_along = b_along + beta * (p0 * j1 + p1 * j2 + p2 * j3)
        g_z = g_z + gamma * scalar
    vec = (f_a * a0[..., None] + g2 * a1[..., None] + d_perp * b_perp[..., None]
           - e2 * b_along[..., None])
    vec = vec + _EZ * g_z[..., None]
    return vec[..., :n_seg, :] + vec[..., n_seg:, :]


def _closed_form_all(points, start, end, f_start, f_end, eps, wall):
    """Every segment in closed form, (P, 3); scanned over chunks of segments so that the
    (P, chunk) intermediates stay in cache (about 2x faster than one pass on a CPU)."""
    n_seg = start.shape[0]
    chunk = min(n_seg, 4)
    pad = (-n_seg) % chunk
    if pad:
        # Padding repeats the first segment with zero force density: it contributes exactly 0.
        rows = jnp.concatenate([jnp.arange(n_seg), jnp.zeros(pad, dtype=int)])
        start, end = start[rows], end[rows]
        keep = (jnp.arange(n_seg + pad) < n_seg)[:, None]
        f_start, f_end = f_start[rows] * keep, f_end[rows] * keep
    parts = tuple(v.reshape(-1, 1, chunk, 3) for v in (start, end, f_start, f_end))

    @jax.checkpoint  # reverse mode recomputes a chunk rather than storing its intermediates
    def chunk_sum(seg):
        return jnp.sum(_pair_integrals(points, *seg, eps, wall), axis=1)

    def step(total, seg):
        return total + chunk_sum(seg), None

    return jax.lax.scan(step, jnp.zeros_like(points), parts)[0]


# Near/far split (lengths in units of the local segment length l):
# - far: every segment by Gauss-Legendre of order 4 (error ~ (4 d / l)^-8 of a segment's share);
# - near: the window of 2 * _HALF_WINDOW + 1 segments around the nearest one is re-done at order
#   6, blended smoothly from weight 1 (midpoint closer than _BLEND_START) to 0 (beyond
#   _BLEND_END), so that the result is a smooth function of the shape even when the window moves;
# - closest: when the filament is thicker than 1.5 l, no point outside it comes closer than
#   1.5 l to the centre line and order 6 is exact to ~1e-11 there; for thinner (coarser)
#   filaments the nearest segment and its two neighbours are done in closed form (a hard switch
#   as the nearest segment changes, measured to step the field by < 1e-12).
# Measured against every segment in closed form: < 3e-10 of the field's maximum (N = 20...80).
_FAR_ORDER, _NEAR_ORDER = 4, 6
_HALF_WINDOW, _BLEND_START, _BLEND_END = 4, 3.0, 4.0
_CLOSED_FORM_BELOW = 1.5  # radius / segment length


def _blend(d):
    """1 for d <= _BLEND_START, 0 for d >= _BLEND_END, C2-smooth in between."""
    t = jnp.clip((_BLEND_END - d) / (_BLEND_END - _BLEND_START), 0.0, 1.0)
    return t**3 * (10.0 - 15.0 * t + 6.0 * t * t)


def _near_far(points, nearest, dist, start, end, f_start, f_end, eps, wall, radius,
              closest=None):
    """The near/far evaluation, (P, 3) in N/m; ``nearest`` (P,) the nearest segment's index and
    ``dist`` (P,) the distance to the centre line (m). ``closest``: whether the nearest segments
    are done in closed form (see :func:`uses_closed_form_near`), ``None`` to decide at run time."""
    n_seg = start.shape[0]
    width = 2 * _HALF_WINDOW + 1
    h = start[0, 2]
    ell = jnp.linalg.norm(end - start, axis=-1)
    pos, force = gauss_sources(start, end, f_start, f_end, _FAR_ORDER)
    far = point_force_sum(points, h, eps, wall, pos[..., :2].reshape(-1, 2),
                          force[..., :2].reshape(-1, 2))

    # One gather of all the per-segment data (its reverse is one scatter-add, not six).
    segments = jnp.concatenate([start, end, f_start, f_end], axis=-1)
    coarse = radius < _CLOSED_FORM_BELOW * jnp.max(ell) if closest is None else closest

    def pick(p, idx):
        rows = segments[idx]
        ends = tuple(rows[..., 3 * i:3 * i + 3] for i in range(4))
        d = jnp.linalg.norm(p[:, None, :] - 0.5 * (ends[0] + ends[1]), axis=-1)
        return ends, _blend(d / jnp.linalg.norm(ends[1] - ends[0], axis=-1))

    def window(k):
        first = jnp.clip(k - _HALF_WINDOW, 0, n_seg - width)
        return first[:, None] + jnp.arange(width)[None]  # (T, width)

    def centre(k):
        return jnp.clip(k, 1, n_seg - 2)  # the closed-form triple stays inside the filament

    def near_tile(p, k):
        idx = window(k)
        ends, weight = pick(p, idx)
        in_triple = coarse & (jnp.abs(idx - centre(k)[:, None]) <= 1)
        fine_weight = jnp.where(in_triple, 0.0, weight)
        return window_sum(p, h, eps, wall, *(v[..., :2] for v in ends),
                          {_NEAR_ORDER: fine_weight, _FAR_ORDER: -weight})

    # Every blend weight is exactly 0 beyond _BLEND_END segment lengths from the centre line
    # (a midpoint is never nearer than the line), so tiles without such a point are skipped: on
    # the benchmark's 37 x 37 field of view only 6 of 43 tiles are computed.
    active = dist < _BLEND_END * jnp.max(ell)
    near = map_tiles(near_tile, points, nearest, active=active)

    def closed_form(_):
        triple, w = pick(points, centre(nearest)[:, None] + jnp.arange(-1, 2)[None])
        # Same blend weights as the quadrature they replace.
        return jnp.sum(_pair_integrals(points, *triple, eps, wall) * w[..., None], axis=1)

    if closest is False:
        return far + near
    if closest is True:
        return far + near + closed_form(None)
    # Decided at run time: both branches are compiled (the closed form was half of the compile
    # time of the flow and of its forward-mode Jacobian, benchmarks/forward.py). Outside the
    # tiles: under vmap over states `coarse` is batched, the cond becomes a select, and XLA:CPU
    # runs such elementwise work ~3x faster outside a loop body than inside one.
    exact = jax.lax.cond(coarse, closed_form, jnp.zeros_like, points)
    return far + near + exact


def uses_closed_form_near(radius, length, n_segments) -> bool:
    """Whether :func:`velocity_field` integrates the segments nearest to a point in closed form
    (a filament thinner than 1.5 segment lengths) rather than by order-6 Gauss-Legendre, for
    concrete ``radius`` and ``length`` (m): the static choice that spares a compiled program the
    branch it does not take (``velocity_field(..., closed_form_near=...)``)."""
    return bool(np.any(np.asarray(radius) < _CLOSED_FORM_BELOW * np.asarray(length) / n_segments))


def _nearest_on_centre_line(points, nodes):
    """Distance from each point to the polyline (in the plane z = nodes_z), with the segment index
    and fraction along it. In-plane arithmetic: the height difference is the same for every
    segment, so it does not change which one is nearest."""
    seg = nodes[1:, :2] - nodes[:-1, :2]
    dx = points[:, 0:1] - nodes[None, :-1, 0]
    dy = points[:, 1:2] - nodes[None, :-1, 1]
    s = jnp.clip((dx * seg[:, 0] + dy * seg[:, 1]) / jnp.sum(seg**2, axis=-1), 0.0, 1.0)
    ex, ey = dx - s * seg[:, 0], dy - s * seg[:, 1]
    dist2 = ex * ex + ey * ey
    k = jnp.argmin(dist2, axis=1)
    rows = jnp.arange(points.shape[0])
    dz = points[:, 2] - nodes[0, 2]
    return jnp.sqrt(dist2[rows, k] + dz * dz), k, s[rows, k]


def filament_flow(points, nodes, force_density, node_velocity, radius, viscosity, wall,
                  exact=False, closest=None):
    """Velocity (m/s) at ``points`` (P, 3) around a centre line ``nodes`` (N+1, 3) parallel to the
    wall carrying ``force_density`` (N+1, 3) (N/m, on the fluid), linear between nodes.

    ``wall``: a boolean scalar, whether the no-slip wall z = 0 is present (the centre line then lies
    at z = height > radius). Points within ``radius`` of the centre line get ``node_velocity``
    interpolated to the nearest point of the centre line. ``exact``: every segment in closed form
    (~4x slower) instead of the near/far split, which agrees with it to 3e-10 of the field.
    ``closest``: static choice of the nearest segments' rule (:func:`uses_closed_form_near`;
    ``None``: decided at run time, both compiled).
    """
    points = jnp.asarray(points, dtype=float)
    dist, k, s = _nearest_on_centre_line(points, nodes)
    inside = dist < radius
    # Points inside the filament are moved far away for the integrals (no singular evaluations, no
    # NaN in gradients); their velocity is replaced below.
    # stop_gradient: the stand-in position is a constant, so reverse mode computes no cotangents
    # for the field points unless the caller differentiates with respect to them.
    far = jax.lax.stop_gradient(
        nodes[0] + jnp.array([0.0, 0.0, 1.0e3]) * jnp.max(jnp.abs(nodes[-1] - nodes[0])))
    safe = jnp.where(inside[:, None], far, points)
    eps = 0.5 * radius**2
    start, end = nodes[:-1], nodes[1:]
    f_start, f_end = force_density[:-1], force_density[1:]
    wall = jnp.where(wall, 1.0, 0.0)
    if exact or start.shape[0] <= 2 * _HALF_WINDOW + 1:
        u = _closed_form_all(safe, start, end, f_start, f_end, eps, wall)
    else:
        u = _near_far(safe, k, jnp.where(inside, jnp.inf, dist), start, end, f_start, f_end,
                      eps, wall, radius, closest)
    u = u / (8.0 * jnp.pi * viscosity)
    v_inside = node_velocity[k] * (1.0 - s[:, None]) + node_velocity[k + 1] * s[:, None]
    return jnp.where(inside[:, None], v_inside, u)


def _check_points(points, wall):
    points = jnp.asarray(points, dtype=float)
    if points.ndim == 0 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    flat = points.reshape(-1, 3)
    bad = ~jnp.all(jnp.isfinite(flat)) | (wall & jnp.any(flat[:, 2] < 0.0))
    flat = check(flat, bad, "points must be finite and above the wall (z >= 0)")
    return flat, points.shape[:-1]


def velocity_field(state: SteadyState, points: Float[Array, "... 3"], viscosity=None, *,
                   exact: bool = False, closed_form_near: bool | None = None
                   ) -> Float[Array, "... 3"]:
    """Fluid velocity around a steadily rotating filament.

    **Arguments:**
    - `state`: a :class:`SteadyState` (co-rotating frame: centre of rotation at the origin,
      mid-part along +x, the filament at z = height).
    - `points`: field points (m), shape (..., 3), z >= 0 when there is a wall.
    - `viscosity`: eta (Pa s); default the state's own. The force densities scale with it, so
      a different value rescales the flow.
    - `exact`: integrate every segment in closed form (the reference, ~4x slower warm and in
      reverse mode) instead of only those next to each point (the default; 3e-10 of the field
      away from it).
    - `closed_form_near`: how the segments nearest to a point are integrated, in closed form
      (filaments thinner than 1.5 segment lengths) or by order-6 Gauss-Legendre (thicker ones);
      ``None`` (default) chooses by that rule, on the host when called eagerly, at run time under
      ``jit`` (then both rules are compiled, twice the compile time). Under ``jit`` pass
      ``jaxfil._flow.uses_closed_form_near(radius, length, n_segments)`` if they are known.

    **Returns:** the lab-frame fluid velocity (m/s) at the points, shape (..., 3), expressed in the
    co-rotating axes at the instant the filament has the state's orientation. Points closer than
    the radius to the centre line get the filament's velocity.
    """
    viscosity = None if viscosity is None else jnp.asarray(viscosity, dtype=float)
    if closed_form_near is not None:
        closed_form_near = bool(closed_form_near)
    if is_traced(state, points, viscosity):
        return _velocity(state, points, viscosity, exact, closed_form_near)
    # Eagerly: the checks raise here, and one compiled program without host callbacks (which
    # the persistent compilation cache stores) computes the flow.
    _velocity_inputs(state, points, viscosity)
    if closed_form_near is None:
        nodes = np.asarray(state.nodes)
        ell = np.linalg.norm(np.diff(nodes, axis=-2), axis=-1)
        closed_form_near = bool(np.any(np.asarray(state.radius)[..., None]
                                       < _CLOSED_FORM_BELOW * ell))
    return _velocity_checked_on_host(state, jnp.asarray(points, dtype=float), viscosity, exact,
                                     closed_form_near)


def _velocity_inputs(state, points, viscosity):
    wall = jnp.isfinite(state.height)
    flat, shape = _check_points(points, wall)
    eta = state.viscosity if viscosity is None else viscosity
    eta = check(eta, eta <= 0, "velocity_field: viscosity must be positive")
    return wall, flat, shape, eta


def _velocity(state, points, viscosity, exact, closest=None):
    wall, flat, shape, eta = _velocity_inputs(state, points, viscosity)
    force = state.force_density * (eta / state.viscosity)
    u = filament_flow(flat, state.nodes, force, state.velocity, state.radius, eta, wall,
                      exact=exact, closest=closest)
    return u.reshape(shape + (3,))


def rod_velocity(points: Float[Array, "... 3"], height, omega, radius, length
                 ) -> Float[Array, "... 3"]:
    """Flow around a straight rigid rod rotating about its midpoint parallel to the wall.

    The rod lies along x from -L/2 to L/2 at height h (the instant it passes the x axis) and
    rotates with angular velocity omega about the z axis; its force density on the fluid is
    ``f = zeta_perp * omega * x * e_y`` (resistive-force theory, perpendicular drag only), integrated
    in closed form. The velocity does not depend on the viscosity. The paper writes
    ``f = -zeta_perp omega x e_y`` with a clockwise-positive omega: pass ``omega = -omega_paper``.

    **Arguments:**
    - `points`: (..., 3) field points (m), z >= 0.
    - `height`: h (m), > radius; ``jnp.inf`` for an unbounded fluid.
    - `omega`: angular velocity (rad/s), counter-clockwise seen from +z positive.
    - `radius`: a (m). `length`: L (m).

    **Returns:** velocity (m/s), shape (..., 3).
    """
    height, omega, radius, length = (jnp.asarray(v, dtype=float)
                                     for v in (height, omega, radius, length))
    if is_traced(points, height, omega, radius, length):
        return _rod(points, height, omega, radius, length)
    # Eagerly: the checks raise here; the compiled program holds no host callback (see above).
    _rod_inputs(points, height, radius, length)
    return _rod_checked_on_host(jnp.asarray(points, dtype=float), height, omega, radius, length)


def _rod_inputs(points, height, radius, length):
    _, c_perp, valid = drag_log_factors(length, radius, height)
    c_perp = check(c_perp, ~valid, "rod_velocity: need height > radius > 0 and length > 0 with a "
                   "slender rod")
    wall = jnp.isfinite(height)
    flat, shape = _check_points(points, wall)
    return c_perp, wall, flat, shape


def _rod(points, height, omega, radius, length):
    c_perp, wall, flat, shape = _rod_inputs(points, height, radius, length)
    z = jnp.where(wall, height, 0.0)
    ends = jnp.stack([jnp.array([-0.5, 0.0, 0.0]) * length, jnp.array([0.5, 0.0, 0.0]) * length])
    ends = ends.at[:, 2].set(z)
    # zeta_perp / (8 pi eta) = 1 / (2 c_perp): pass the force density in units of 8 pi eta.
    f = jnp.array([[0.0, -0.5, 0.0], [0.0, 0.5, 0.0]]) * length * omega / (2.0 * c_perp)
    v = omega * jnp.array([[0.0, -0.5, 0.0], [0.0, 0.5, 0.0]]) * length
    u = filament_flow(flat, ends, f, v, radius, 1.0 / (8.0 * jnp.pi), wall)
    return u.reshape(shape + (3,))


# The eager entry points' compiled programs: inputs checked on the host, no callbacks inside.
_velocity_checked_on_host = jit_host_checked(_velocity)
_rod_checked_on_host = jit_host_checked(_rod)
