"""Pumping and mixing measures of a steadily rotating filament: fluxes, line integrals, power.

A bent filament rotating above the wall draws fluid in along its plane and ejects it along the
rotation axis; a straight rod only stirs in circles. The measures here quantify that from the
3-D flow of :func:`velocity_field`:

- :func:`axial_flux`: the volume flux through a horizontal disk centred on the axis. The flow of a
  steadily rotating state is the state's field turned by omega t, and the disk is invariant under
  that turn, so the instantaneous flux is constant in time and equals the flux of the
  time-averaged (axisymmetric) flow. For a straight rod the time-averaged forcing is a purely
  azimuthal ring, whose Stokes flow (free or above Blake's wall) is purely azimuthal: its axial
  flux vanishes.
- :func:`circle_integrals`: circulation and outward flux on circles in a horizontal plane (the
  paper's line integrals), the filament's own velocity where the circle crosses it.
- :func:`dissipated_power`: the power the filament delivers to the fluid, int f . v dl = torque
  times omega (W).

Quadrature of the disk: Gauss-Legendre in r (the integrand u_z r is smooth in r) times the
trapezoid rule in the angle, which converges geometrically for a periodic integrand. Both rules'
errors are set by the disk's distance d to the filament's centre line: the flow varies on the
scale d there. The defaults (32 x 256 nodes) were chosen by a convergence study on the paper's
filament 0 (README, section Mixing): relative error below 1e-6 for d >= L / 16.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check
from ._flow import velocity_field
from ._quadrature import _unit_rule
from ._steady import SteadyState
from ._tracers import TracerPaths, tracer_paths

N_RADIAL, N_ANGULAR = 32, 256


def _disk_rule(height, radius, n_radial, n_angular):
    """Nodes (n_r * n_phi, 3) and area weights (n_r * n_phi,) (m^2) of a horizontal disk centred on
    the z axis: Gauss-Legendre in r, the trapezoid rule in the angle."""
    t, w = _unit_rule(n_radial)
    phi = 2.0 * np.pi * np.arange(n_angular) / n_angular
    r = radius * jnp.asarray(t)
    x = (r[:, None] * np.cos(phi)[None]).ravel()
    y = (r[:, None] * np.sin(phi)[None]).ravel()
    z = jnp.broadcast_to(height, x.shape)
    weights = (radius * jnp.asarray(w) * r)[:, None] * jnp.full(n_angular, 2.0 * np.pi / n_angular)
    return jnp.stack([x, y, z], axis=-1), weights.ravel()


def _check_orders(**orders):
    for name, value in orders.items():
        if int(value) != value or value < 2:
            raise ValueError(f"{name} must be an integer >= 2, got {value}")


def _check_disk(state, height, radius):
    """Clear errors for a disk below the wall, through the filament or of non-positive radius."""
    height = jnp.asarray(height, dtype=float)
    radius = jnp.asarray(radius, dtype=float)
    wall = jnp.isfinite(state.height)
    plane = jnp.where(wall, state.height, 0.0)
    radius = check(radius, ~(radius > 0), f"radius must be positive, got {radius}")
    height = check(height, ~jnp.isfinite(height) | (wall & (height < 0)),
                   f"height must be finite and at or above the wall (z >= 0), got {height}")
    # The mid-part of every steady state passes through the axis, so any axis-centred disk within
    # a radius of the filament's plane cuts through the filament.
    height = check(height, jnp.abs(height - plane) <= state.radius,
                   f"the disk at height {height} cuts through the filament (its plane is at "
                   f"{plane}, radius {state.radius}); put the disk more than a radius above or "
                   "below the filament's plane")
    return height, radius


def axial_flux(state: SteadyState, height, radius, *, n_radial: int = N_RADIAL,
               n_angular: int = N_ANGULAR) -> Float[Array, ""]:
    """Volume flux through a horizontal disk centred on the rotation axis, upward positive.

    **Arguments:**
    - `state`: a :class:`SteadyState`.
    - `height`: the disk's height above the wall (m), >= 0 and more than the filament's radius
      above or below the filament's plane.
    - `radius`: the disk's radius (m), > 0.
    - `n_radial`, `n_angular`: Gauss-Legendre nodes in r and trapezoid nodes in the angle.
      The defaults give a relative error below 1e-6 when the disk is at least L/16 from the
      filament's plane (README, Mixing); closer disks need more nodes.

    **Returns:** the flux (m^3/s). Constant in time for a steady state (rotation invariance), so it
    is also the time-averaged flux. Differentiable in the state, the height and the radius.
    """
    _check_orders(n_radial=n_radial, n_angular=n_angular)
    height, radius = _check_disk(state, height, radius)
    return _disk_flux(state, height, radius, int(n_radial), int(n_angular))


@eqx.filter_jit
def _disk_flux(state, height, radius, n_radial, n_angular):
    points, weights = _disk_rule(height, radius, n_radial, n_angular)
    u = velocity_field(state, points)
    return jnp.sum(weights * u[:, 2])


def cylinder_outflow(state: SteadyState, top, radius, *, n_radial: int = N_RADIAL,
                     n_angular: int = N_ANGULAR, n_vertical: int = 48) -> Float[Array, ""]:
    """Net volume flux out of the closed cylinder r <= radius, 0 <= z <= top standing on the wall.

    The flow is incompressible and vanishes on the wall, so this is zero up to quadrature error:
    a check of the flow and of :func:`axial_flux` (top disk) together with the side wall
    (Gauss-Legendre in z, trapezoid in the angle).

    **Arguments:** `top` (m) above the filament's plane by more than its radius; `radius` (m),
    beyond the filament's tips; the node counts of each rule.

    **Returns:** the net outflow (m^3/s).
    """
    _check_orders(n_vertical=n_vertical, n_angular=n_angular)
    q_top = axial_flux(state, top, radius, n_radial=n_radial, n_angular=n_angular)
    radius = jnp.asarray(radius, dtype=float)
    t, w = _unit_rule(int(n_vertical))
    phi = 2.0 * np.pi * np.arange(int(n_angular)) / int(n_angular)
    z = jnp.asarray(top, dtype=float) * jnp.asarray(t)
    c, s = np.cos(phi), np.sin(phi)
    points = jnp.stack([jnp.broadcast_to(radius * c, (z.size, c.size)),
                        jnp.broadcast_to(radius * s, (z.size, c.size)),
                        jnp.broadcast_to(z[:, None], (z.size, c.size))], axis=-1).reshape(-1, 3)
    u = velocity_field(state, points).reshape(z.size, c.size, 3)
    u_r = u[..., 0] * c + u[..., 1] * s
    side = jnp.sum((top * jnp.asarray(w))[:, None] * u_r) * radius * 2.0 * np.pi / phi.size
    return q_top + side


#: Circle rule: fixed breakpoints (equal arcs), at most this many filament-surface crossings, and
#: Gauss-Legendre nodes per arc between consecutive breakpoints.
N_ARCS, MAX_CROSSINGS, N_PER_ARC = 16, 16, 16


def _surface_crossings(nodes, radius_eff, r):
    """Angles (M,) at which the circle |x| = r (in the filament's plane) crosses the surface of
    the filament's tube (in-plane distance ``radius_eff`` from the centre-line polygon) or,
    inside it, the bisector of a joint; a mask of which entries are real; their number.

    The tube's boundary is made of the segments' two offset lines and circles about the nodes;
    every crossing of the circle with one of them is a candidate (closed form: a quadratic and a
    two-circle intersection), and it is a crossing of the surface when no other part of the tube
    contains it (its distance to the polygon is not below ``radius_eff``). Extra breakpoints
    would be harmless; a missing one would not: all candidates are tested.
    """
    xy = nodes[:, :2]
    p0, p1 = xy[:-1], xy[1:]
    d = p1 - p0
    length = jnp.sqrt(jnp.sum(d * d, axis=-1))
    normal = jnp.stack([-d[:, 1], d[:, 0]], -1) / length[:, None]
    angles, ok = [], []
    for sign in (1.0, -1.0):  # the two offset lines of every segment
        q = p0 + sign * radius_eff * normal
        a2, b = jnp.sum(d * d, -1), jnp.sum(q * d, -1)
        c = jnp.sum(q * q, -1) - r * r
        disc = b * b - a2 * c
        root = jnp.sqrt(jnp.where(disc > 0, disc, 1.0))
        for s in ((-b - root) / a2, (-b + root) / a2):
            x = q + s[:, None] * d
            angles.append(jnp.arctan2(x[:, 1], x[:, 0]))
            ok.append((disc > 0) & (s >= 0) & (s <= 1))
    # The circles of radius_eff about the nodes (the joints and the end caps).
    dist = jnp.sqrt(jnp.sum(xy * xy, -1))
    safe = jnp.where(dist > 0, dist, 1.0)
    along = (r * r - radius_eff**2 + dist**2) / (2 * safe)
    h2 = r * r - along**2
    across = jnp.sqrt(jnp.where(h2 > 0, h2, 1.0))
    unit = xy / safe[:, None]
    perp = jnp.stack([-unit[:, 1], unit[:, 0]], -1)
    for sign in (1.0, -1.0):
        x = along[:, None] * unit + sign * across[:, None] * perp
        angles.append(jnp.arctan2(x[:, 1], x[:, 0]))
        ok.append((h2 > 0) & (dist > 0))
    angles = jnp.concatenate(angles) % (2 * jnp.pi)
    ok = jnp.concatenate(ok) & (radius_eff > 0) & (r > 0)
    # On the surface, not inside another part of the tube (tolerance: round-off of the formulas).
    pts = jnp.stack([r * jnp.cos(angles), r * jnp.sin(angles)], -1)
    dx = pts[:, None, :] - p0[None]
    s = jnp.clip(jnp.sum(dx * d[None], -1) / (length**2)[None], 0.0, 1.0)
    gap = jnp.min(jnp.sum((dx - s[..., None] * d[None]) ** 2, -1), axis=1)
    ok = ok & (gap >= (radius_eff * (1.0 - 1e-9)) ** 2)
    # Inside, the filament's velocity is interpolated at the nearest centre-line point, which
    # jumps from one segment to the next on the bisector of each interior joint: split there too
    # (the bisector's chord of length 2 radius_eff through the node).
    bisector = normal[:-1] + normal[1:]
    bisector = bisector / jnp.sqrt(jnp.sum(bisector**2, -1, keepdims=True))
    node = xy[1:-1]
    b, c = jnp.sum(node * bisector, -1), jnp.sum(node * node, -1) - r * r
    disc = b * b - c
    root = jnp.sqrt(jnp.where(disc > 0, disc, 1.0))
    joints, joint_ok = [], []
    for t in (-b - root, -b + root):
        x = node + t[:, None] * bisector
        joints.append(jnp.arctan2(x[:, 1], x[:, 0]) % (2 * jnp.pi))
        joint_ok.append((disc > 0) & (jnp.abs(t) < radius_eff) & (r > 0))
    joints, joint_ok = jnp.concatenate(joints), jnp.concatenate(joint_ok)
    # The surface first (where the integrand jumps most), then the joints, by angle.
    key = jnp.concatenate([jnp.where(ok, angles, jnp.inf),
                           jnp.where(joint_ok, joints + 8.0, jnp.inf)])
    everything = jnp.concatenate([angles, joints])
    order = jnp.argsort(key)[:MAX_CROSSINGS]
    surface = jnp.concatenate([ok, jnp.zeros_like(joint_ok)])[order]
    return everything[order], jnp.isfinite(key[order]), surface


def _circle_rule(nodes, radius, radius_eff, r, n_arcs, n_per_arc):
    """Angles (K,) and weights (K,) (rad) of a quadrature on [0, 2 pi) that is Gauss-Legendre on
    each arc between consecutive breakpoints: ``n_arcs`` equal arcs, split further at every
    crossing of the filament's surface, where the integrand (the filament's own velocity inside,
    the flow outside) jumps. Each piece is smooth, so the rule converges fast and its value is
    continuous in r (no node ever steps across the surface)."""
    crossings, ok, surface = _surface_crossings(nodes, radius_eff, r)
    fixed = 2 * np.pi * np.arange(n_arcs + 1) / n_arcs
    # Next to the surface (above all at the tips) the outside flow varies on the scale of the
    # radius: breakpoints 2 radii to either side grade the nodes there.
    width = 2.0 * radius_eff / jnp.where(r > 0, r, 1.0)
    graded = [jnp.where(surface, (crossings + side * width) % (2 * np.pi), 0.0)
              for side in (-1.0, 1.0)]
    # A circle passing just outside a tip sees the end of the line of forces: grade there too.
    tips = nodes[jnp.array([0, -1]), :2]
    tip_angle = jnp.arctan2(tips[:, 1], tips[:, 0])
    near_tip = jnp.abs(jnp.sqrt(jnp.sum(tips**2, -1)) - r) < 4.0 * radius
    tip_width = 2.0 * radius / jnp.where(r > 0, r, 1.0)
    graded += [jnp.where(near_tip & (r > 0), (tip_angle + side * tip_width) % (2 * np.pi), 0.0)
               for side in (-1.0, 0.0, 1.0)]
    breaks = jnp.sort(jnp.concatenate([jnp.asarray(fixed), jnp.where(ok, crossings, 0.0),
                                       *graded]))
    lo, hi = breaks[:-1], breaks[1:]
    t, w = _unit_rule(n_per_arc)
    phi = (lo[:, None] + (hi - lo)[:, None] * t[None]).ravel()
    return phi, ((hi - lo)[:, None] * w[None]).ravel()


def circle_integrals(state: SteadyState, radii: Float[Array, " R"], height=None, *,
                     n_arcs: int = N_ARCS, n_per_arc: int = N_PER_ARC
                     ) -> tuple[Float[Array, " R"], Float[Array, " R"]]:
    """Circulation and outward flux of the horizontal flow on circles about the rotation axis.

    The paper's line integrals of the flow in the filament's plane: on the circle of radius r at
    the given height, ``circulation = int u . t ds`` (t counter-clockwise seen from +z, the sense
    of positive frequency) and ``flux = int u . n ds`` (n outward; the radial inflow is -flux).
    Where a circle crosses the filament, the filament's own velocity is used (as the paper does and
    as :func:`velocity_field` gives). The integrand jumps at the filament's surface, so the angle
    integral is split there: the crossing angles of the circle with the surface of the tube of
    radius a about the centre-line polygon (the points :func:`velocity_field` counts as inside)
    are found in closed form, and each arc between them (and between ``n_arcs`` equal
    breakpoints, and graded ones two radii to either side of each crossing and of a tip the
    circle passes close to) gets a Gauss-Legendre rule. The result is continuous in r through
    the filament; at the defaults it is within 4e-8 of the maximum of a rule 3x finer and
    independent of the filament's orientation to 1e-13 (paper's filament 0, N = 40, 3 Hz;
    tests/test_mixing.py).

    **Arguments:**
    - `state`: a :class:`SteadyState`.
    - `radii`: (R,) circle radii (m), >= 0 (0 gives zeros).
    - `height`: the plane's height (m); default the filament's plane.
    - `n_arcs`, `n_per_arc`: equal arcs before the split at the filament, and Gauss-Legendre
      nodes per arc (the rule has ``(n_arcs + 54) * n_per_arc`` nodes per circle; a circle that
      crosses the filament's surface (and its joints' bisectors inside it) more than 16 times,
      which a steady state's does not, would be split only at the first 16).

    **Returns:** ``(circulation, flux)``, each (R,) in m^2/s (a 2-D flux: per unit depth), the
    conventions of ``piv.line_integrals`` for a field in metres.
    """
    _check_orders(n_arcs=n_arcs, n_per_arc=n_per_arc)
    radii = jnp.atleast_1d(jnp.asarray(radii, dtype=float))
    if radii.ndim != 1:
        raise ValueError(f"radii must be a 1-D array, got shape {radii.shape}")
    radii = check(radii, ~jnp.all(jnp.isfinite(radii) & (radii >= 0)),
                  "radii must be finite and >= 0")
    plane = jnp.where(jnp.isfinite(state.height), state.height, 0.0)
    height = plane if height is None else jnp.asarray(height, dtype=float)
    return _circle_integrals(state, radii, height, int(n_arcs), int(n_per_arc))


@eqx.filter_jit
def _circle_integrals(state, radii, height, n_arcs, n_per_arc):
    # The tube's cross-section with the plane: in-plane radius sqrt(a^2 - dz^2).
    dz = height - state.nodes[0, 2]
    radius_eff = jnp.sqrt(jnp.maximum(state.radius**2 - dz**2, 0.0))
    phi, w = jax.vmap(lambda r: _circle_rule(state.nodes, state.radius, radius_eff, r, n_arcs,
                                              n_per_arc))(
        radii)
    c, s = jnp.cos(phi), jnp.sin(phi)
    points = jnp.stack([radii[:, None] * c, radii[:, None] * s,
                        jnp.broadcast_to(height, phi.shape)], axis=-1)
    u = velocity_field(state, points.reshape(-1, 3)).reshape(phi.shape + (3,))
    circulation = jnp.sum(w * (-u[..., 0] * s + u[..., 1] * c), axis=1) * radii
    flux = jnp.sum(w * (u[..., 0] * c + u[..., 1] * s), axis=1) * radii
    return circulation, flux


def dissipated_power(state: SteadyState) -> Float[Array, ""]:
    """Power the filament delivers to the fluid, int f . v dl = the drag torque times omega (W).

    In Stokes flow it is all dissipated; it is what the field has to supply. Exact for the force
    density and velocity linear between the nodes (each segment's product is a quadratic)."""
    f, v = state.force_density, state.velocity
    ds = state.length / (f.shape[0] - 1)
    dot = lambda a, b: jnp.sum(a * b, axis=-1)  # noqa: E731
    per_segment = (2 * dot(f[:-1], v[:-1]) + dot(f[:-1], v[1:]) + dot(f[1:], v[:-1])
                   + 2 * dot(f[1:], v[1:]))
    return jnp.sum(per_segment) * ds / 6.0


class TracerMixing(eqx.Module):
    """Lagrangian mixing measures of a tracer cloud (see :func:`tracer_mixing`).

    **Fields:**
    - `lifted_fraction`: fraction of the tracers above `above` after the run.
    - `rise`: (P,) height gained by each tracer, z(T) - z(0) (m).
    - `stretching_rate`: (P,) finite-time stretching rate ln(sigma_max) / T of each tracer's
      deformation gradient dX(T)/dX(0) (1/s), sigma_max its largest singular value.
    - `paths`: the :class:`TracerPaths` of the cloud itself.
    """

    lifted_fraction: Float[Array, ""]
    rise: Float[Array, " P"]
    stretching_rate: Float[Array, " P"]
    paths: TracerPaths


def tracer_mixing(state: SteadyState, starts: Float[Array, "P 3"], above, n_rotations: float = 30,
                  *, separation=None, n_save: int | None = None, rtol: float = 1e-7,
                  throw: bool = True) -> TracerMixing:
    """How a tracer cloud is lifted and stretched by the steadily rotating filament.

    Each tracer is integrated with :func:`tracer_paths` together with three companions displaced by
    `separation` along x, y and z; their separations after the run give the deformation gradient
    (a forward difference), whose largest singular value sets the stretching rate. Frame
    independent: the lab and co-rotating maps differ by a rotation. Batch over states or
    parameters with ``jax.vmap`` (``throw=False`` there).

    **Arguments:**
    - `state`: a :class:`SteadyState`.
    - `starts`: (P, 3) initial positions (m), e.g. in the filament's plane around it.
    - `above`: the height (m) a tracer must exceed at the end to count as lifted.
    - `n_rotations`: duration in field periods.
    - `separation`: companion offset (m); default 1e-5 L.
    - `n_save`, `rtol`, `throw`: passed to :func:`tracer_paths`.

    **Returns:** a :class:`TracerMixing`.
    """
    starts = jnp.asarray(starts, dtype=float)
    if starts.ndim != 2 or starts.shape[1] != 3:
        raise ValueError(f"starts must have shape (P, 3), got {starts.shape}")
    delta = 1e-5 * state.length if separation is None else jnp.asarray(separation, dtype=float)
    delta = check(delta, ~(delta > 0), "separation must be positive")
    n = starts.shape[0]
    cloud = jnp.concatenate([starts] + [starts + delta * np.eye(3)[k] for k in range(3)])
    paths = tracer_paths(state, cloud, n_rotations, n_save, rtol=rtol, throw=throw)
    end = paths.lab[:, -1]
    base = end[:n]
    gradient = jnp.stack([(end[(k + 1) * n:(k + 2) * n] - base) / delta for k in range(3)], -1)
    sigma = jnp.linalg.svd(gradient, compute_uv=False)[:, 0]
    duration = paths.ts[-1]
    rise = base[:, 2] - starts[:, 2]
    main = TracerPaths(ts=paths.ts, lab=paths.lab[:n], corotating=paths.corotating[:n],
                       result=paths.result)
    return TracerMixing(lifted_fraction=jnp.mean(base[:, 2] > above), rise=rise,
                        stretching_rate=jnp.log(sigma) / duration, paths=main)
