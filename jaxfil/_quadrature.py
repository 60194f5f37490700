"""Gauss-Legendre quadrature of the planar wall kernel, for segments that are not close to a point.

The integral of ``(S + a^2/2 D) f`` along a straight segment is analytic in the field point away
from the segment, so an order-q Gauss-Legendre rule converges like ``rho^(-2q)``, where
``rho ~ 4 d / l`` for a point at distance d from a segment of length l (the Bernstein ellipse of
the nearest singularity). At d = 3 l, order 4 is already at ~1e-9 of the segment's share; the
closed form (:mod:`jaxfil._segments`) is only needed for the few segments next to the point.

Every source lies in the plane z = h parallel to the wall and carries a force parallel to it, so
the free and image parts share the in-plane separation and the kernel's coefficients depend only
on the field point's height (:func:`jaxfil._kernels.planar_kernel_terms`).

Speed on a CPU: the sum over sources is one variadic reduction (:func:`_sum_sources`), which XLA
fuses with every per-pair expression into a single loop that it splits over the cores, instead of
writing a dozen (points x sources) intermediates to memory (1.4x faster for ``velocity_field``,
``benchmarks/forward.py``). It runs over tiles of field points, rematerialised in reverse mode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._kernels import planar_kernel_terms

# Field points per tile. 32 against 128: the forward pass the same, reverse mode ~15 % slower, but
# forward-mode Jacobians of a model vmapped over frequencies (the joint fits) 1.6x faster; and
# skipping near-window tiles is finer grained.
TILE = 32


def _unit_rule(order: int):
    """Gauss-Legendre nodes and weights on [0, 1] (numpy: constants under jit)."""
    x, w = np.polynomial.legendre.leggauss(order)
    return 0.5 * (x + 1.0), 0.5 * w


def gauss_sources(start, end, f_start, f_end, order: int):
    """Gauss-Legendre nodes of each segment and the force they carry, weight and length included.

    **Arguments:** segment ends ``start``, ``end`` (..., D) (m) and force densities ``f_start``,
    ``f_end`` (..., D) (N/m) at them, D = 3, or 2 for in-plane segments of a planar centre line;
    ``order`` nodes per segment.

    **Returns:** node positions (..., order, D) (m) and forces (..., order, D) (N).
    """
    t, w = _unit_rule(order)
    seg = end - start
    ell = jnp.linalg.norm(seg, axis=-1)
    pos = start[..., None, :] + t[:, None] * seg[..., None, :]
    force = f_start[..., None, :] + t[:, None] * (f_end - f_start)[..., None, :]
    return pos, force * (w * ell[..., None])[..., None]


def _coefficients(z, h, eps, wall):
    """The 12 kernel coefficients at heights ``z`` (any shape): free alpha1, alpha3, beta3,
    beta5; image alpha1, alpha3, alpha5, beta3, beta5, beta7, gamma3, gamma5 (times ``wall``)."""
    free, image = planar_kernel_terms(z, h, eps)
    cols = [free[1][0], free[3][0], free[3][1], free[5][1]]
    return cols + [wall * c for c in (image[1][0], image[3][0], image[5][0], image[3][1],
                                      image[5][1], image[7][1], image[3][2], image[5][2])]


@jax.custom_jvp
def _sum_sources(ux, uy, uz):
    """``(sum(ux, -1), sum(uy, -1), sum(uz, -1))`` as one variadic reduction.

    XLA:CPU then fuses every per-pair expression into a single loop over the (points x sources)
    pairs (see the module docstring). JAX differentiates a general variadic reduction only
    through a slow tree of pads, so the tangents are given here: the sum is linear, and ordinary
    sums of the tangents (products with ones) are what JAX can transpose for reverse mode.
    """
    zero = jnp.zeros((), ux.dtype)
    return jax.lax.reduce((ux, uy, uz), (zero, zero, zero),
                          lambda a, b: (a[0] + b[0], a[1] + b[1], a[2] + b[2]),
                          (ux.ndim - 1,))


@_sum_sources.defjvp
def _sum_sources_jvp(primals, tangents):
    # The tangents' sums as products with a vector of ones: XLA:CPU then computes the per-pair
    # tangents in a vectorised elementwise loop and sums them in a matrix-vector product, instead
    # of a reduction loop with the tangent expression inside (forward-mode Jacobian of the flow
    # with 3 tangents: 1.9x faster, benchmarks/forward.py). Transposable for reverse mode.
    return _sum_sources(*primals), tuple(t @ jnp.ones(t.shape[-1], t.dtype) for t in tangents)


def _tile_sum(points, h, eps, wall, src, force):
    """Velocity (T, 3) (unit of force / m) at ``points`` (T, 3) of in-plane point forces ``force``
    (T | 1, M, 2) at in-plane positions ``src`` (T | 1, M, 2) in the plane z = h."""
    # The coefficients are formed here, per point of the tile, rather than passed in: XLA then
    # folds the constant ones (the forward pass is a few per cent faster).
    c = _coefficients(points[:, 2:3], h, eps, wall)
    dx = points[:, 0:1] - src[..., 0]
    dy = points[:, 1:2] - src[..., 1]
    fx, fy = force[..., 0], force[..., 1]
    dz = points[:, 2:3] - h
    big_dz = points[:, 2:3] + h
    rho2 = dx * dx + dy * dy
    ir = jax.lax.rsqrt(rho2 + dz * dz)
    big_ir = jax.lax.rsqrt(rho2 + big_dz * big_dz)
    ir2, big_ir2 = ir * ir, big_ir * big_ir
    ir3, big_ir3 = ir * ir2, big_ir * big_ir2
    ir5, big_ir5 = ir3 * ir2, big_ir3 * big_ir2
    big_ir7 = big_ir5 * big_ir2
    alpha = (c[0] * ir + c[1] * ir3 + c[4] * big_ir + c[5] * big_ir3 + c[6] * big_ir5)
    beta_free = c[2] * ir3 + c[3] * ir5
    beta_image = c[7] * big_ir3 + c[8] * big_ir5 + c[9] * big_ir7
    gamma = c[10] * big_ir3 + c[11] * big_ir5
    d_dot_f = dx * fx + dy * fy
    b = (beta_free + beta_image) * d_dot_f
    u = _sum_sources(alpha * fx + b * dx, alpha * fy + b * dy,
                     (beta_free * dz + beta_image * big_dz + gamma) * d_dot_f)
    return jnp.stack(u, axis=-1)


def map_tiles(fn, *per_point, active=None):
    """``fn`` over tiles of TILE points: arrays with a leading points axis in, (P, 3) out.

    ``active``: optional (P,) booleans; a tile with no active point is skipped (zeros), so ``fn``
    must give exactly zero for inactive points. Under ``vmap`` the skip becomes a select and every
    tile is computed.
    """
    n_pts = per_point[0].shape[0]
    pad = (-n_pts) % TILE
    if active is not None:
        per_point = per_point + (active,)
    if pad:
        # Padding rows repeat the first point: finite, computed and dropped.
        rows = jnp.concatenate([jnp.arange(n_pts), jnp.zeros(pad, dtype=int)])
        per_point = tuple(a[rows] for a in per_point)
    tiles = tuple(a.reshape((-1, TILE) + a.shape[1:]) for a in per_point)
    # Rematerialised per tile: reverse mode recomputes the tile instead of storing its (tile x
    # sources) intermediates, which made the gradient ~12x the forward cost (memory-bound).
    fn = jax.checkpoint(fn)
    if active is None:
        body = lambda t: fn(*t)  # noqa: E731
    else:
        def body(t):
            return jax.lax.cond(jnp.any(t[-1]), lambda a: fn(*a),
                                lambda a: jnp.zeros((TILE, 3), a[0].dtype), t[:-1])
    return jax.lax.map(body, tiles).reshape(-1, 3)[:n_pts]


def point_force_sum(points, h, eps, wall, src, force):
    """``sum_j (S + eps D)(x_i, y_j) F_j`` for in-plane forces at in-plane positions in z = h.

    **Arguments:**
    - `points`: (P, 3) field points (m).
    - `h`: height of the source plane (m); `eps` = a^2/2 (m^2); `wall`: 1.0 with the wall's
      images, 0.0 without.
    - `src`, `force`: (M, 2) in-plane positions (m) and forces (N) shared by every point.

    **Returns:** (P, 3), in N/m (divide by 8 pi eta for a velocity).
    """
    return map_tiles(lambda p: _tile_sum(p, h, eps, wall, src[None], force[None]), points)


def window_sum(points, h, eps, wall, start, end, f_start, f_end, weights):
    """Gauss-Legendre sums over a separate set of segments for every point of one tile.

    **Arguments:**
    - `points`: (T, 3) field points (m); `h`, `eps`, `wall` as in :func:`point_force_sum`.
    - `start`, `end`, `f_start`, `f_end`: (T, K, 2) in-plane segment ends (m) and force
      densities (N/m) at them.
    - `weights`: dict ``{order: (T, K) weight}``: each segment is integrated at every order given,
      its result multiplied by the weight (orders may cancel each other: weights of any sign).

    **Returns:** (T, 3), in N/m. The nodes are built here, per tile, so that only the segment
    ends travel through memory.
    """
    src, frc = [], []
    for order in sorted(weights):
        pos, force = gauss_sources(start, end, f_start, f_end, order)
        src.append(pos.reshape(points.shape[0], -1, 2))
        frc.append((force * weights[order][..., None, None]).reshape(points.shape[0], -1, 2))
    return _tile_sum(points, h, eps, wall, jnp.concatenate(src, axis=1),
                     jnp.concatenate(frc, axis=1))
