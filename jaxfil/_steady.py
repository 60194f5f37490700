"""The rigidly co-rotating steady state, found directly by Newton's method.

In the frame rotating with the field the steady filament is at rest; in the lab every node moves
rigidly, v_i = omega e_z x x_i. Parametrising the planar centre line by its segment angles and
first node, q = (theta_0..theta_{N-1}, x_0), keeps every segment at length ds exactly, and the
steady state is the root of the generalised-force balance ``J(q)^T (F(x) - D v_rigid) = 0``
(J = dx/dq): the constraint forces do no work on inextensible motions, so they drop out. The tension
follows afterwards from the tridiagonal projection. ``optimistix.root_find`` with its implicit
adjoint makes the state differentiable in every parameter at the cost of one linear solve.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ._checks import check_steady_state_inputs, is_traced
from ._filament import (
    Filament,
    bending_energy,
    inextensible_projection,
    magnetic_energy,
    nodal_forces,
    node_tangents,
    node_weights,
    resistance,
)
from ._model import model_scales, rigid_step_out_frequency


class SteppedOutError(RuntimeError):
    """No rigidly co-rotating state exists (the field frequency is above step-out)."""


class SteadyState(eqx.Module):
    """A filament rotating rigidly with the field, in the co-rotating frame (SI units).

    The centre of rotation is at the origin and the filament's mid-part lies along +x; the field
    points at angle ``phase_lag`` from +x (counter-clockwise, seen from +z, for omega > 0).
    Velocities and force densities are lab-frame quantities at the instant the filament has this
    orientation.

    **Fields:**
    - `nodes`: (N+1, 3) node positions (m); z = height (0 for an unbounded fluid).
    - `velocity`: (N+1, 3) node velocities omega e_z x x (m/s).
    - `force_density`: (N+1, 3) force per length exerted on the fluid, zeta_par v_par +
      zeta_perp v_perp (N/m).
    - `tension`: (N,) segment tensions (N), positive when pulled.
    - `phase_lag`: angle by which the field leads the filament's mid-part (rad).
    - `omega`: angular velocity 2 pi f (rad/s), counter-clockwise positive.
    - `converged`: whether Newton's method found the state.
    - `height`, `radius`, `length`, `viscosity`, `field`, `zeta_par`, `zeta_perp`: the configuration.
    - `step_out_estimate`: the rigid-rod step-out frequency 12 mu0 M H / (2 pi zeta_perp L^2) (Hz).
    - `n_steps`: Newton iterations used.
    """

    nodes: Float[Array, "nodes 3"]
    velocity: Float[Array, "nodes 3"]
    force_density: Float[Array, "nodes 3"]
    tension: Float[Array, " segments"]
    phase_lag: Float[Array, ""]
    omega: Float[Array, ""]
    converged: Bool[Array, ""]
    height: Float[Array, ""]
    radius: Float[Array, ""]
    length: Float[Array, ""]
    viscosity: Float[Array, ""]
    field: Float[Array, ""]
    zeta_par: Float[Array, ""]
    zeta_perp: Float[Array, ""]
    step_out_estimate: Float[Array, ""]
    n_steps: Array
    residual: Float[Array, ""]


def _positions(q, n, ds):
    theta, x0 = q[:n], q[n:]
    steps = ds * jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
    return jnp.concatenate([x0[None], x0[None] + jnp.cumsum(steps, axis=0)], axis=0)


def _residual(q, args):
    """Generalised-force balance in the field-fixed rotating frame (field along +x)."""
    cm, omega, ratio, n = args[0], args[1], args[2], q.shape[0] - 2
    ds = 1.0 / n
    w = node_weights(n, ds)[:, None]
    field_dir = jnp.array([1.0, 0.0])

    def energy(qq):
        x = _positions(qq, n, ds)
        return bending_energy(x, ds) + magnetic_energy(x, cm, field_dir)

    x, pull_back = jax.vjp(lambda qq: _positions(qq, n, ds), q)
    v_rigid = omega * jnp.stack([-x[:, 1], x[:, 0]], axis=-1)
    drag = w * resistance(node_tangents(x), v_rigid, ratio)
    return -jax.grad(energy)(q) - pull_back(drag)[0]


def _straight_guess(n, angle):
    ds = 1.0 / n
    theta = jnp.full(n, angle)
    x0 = -0.5 * jnp.array([jnp.cos(angle), jnp.sin(angle)])
    del ds
    return jnp.concatenate([theta, x0])


def _rotate2(x, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]], axis=-1)


def _guess_from_state(state: SteadyState, n):
    """Warm start: a previous state's shape, rotated back into the field-fixed frame."""
    nodes = state.nodes[:, :2] / state.length
    x = _rotate2(nodes, -state.phase_lag)
    d = x[1:] - x[:-1]
    theta = jnp.unwrap(jnp.arctan2(d[:, 1], d[:, 0]))
    if theta.shape[0] != n:
        raise ValueError("initial state has a different n_segments")
    return jnp.concatenate([theta, x[0]])


@eqx.filter_jit
def _solve(fil: Filament, field, frequency, height, viscosity, drag, q0, rtol, atol, max_steps):
    n = fil.n_segments
    sc = model_scales(fil, field, height, viscosity, drag)
    omega = 2.0 * jnp.pi * jnp.asarray(frequency, dtype=float)
    omega_nd = omega * sc.time
    f_c = rigid_step_out_frequency(fil, field, sc.zeta_perp)
    if q0 is None:
        # Straight rod at the rigid-rod phase lag sin(phi) = f / f_c, capped below step-out.
        sin_phi = jnp.clip(jnp.asarray(frequency, dtype=float) / f_c, -0.9, 0.9)
        q0 = _straight_guess(n, -jnp.arcsin(sin_phi))
    args = (sc.cm, omega_nd, sc.ratio)
    # Round-off in the Newton update grows like N^2 (the bending stiffness in angle coordinates);
    # keep the step tolerance above it. Convergence is still judged by the residual below.
    solver = optx.Newton(rtol=rtol, atol=atol * max(1.0, (n / 80) ** 2))
    sol = optx.root_find(_residual, solver, q0, args, max_steps=max_steps, throw=False)
    q = sol.value
    ds = 1.0 / n
    res = _residual(q, args)
    scale = 1.0 + jnp.abs(sc.cm) + jnp.abs(omega_nd)
    residual = jnp.max(jnp.abs(res)) / scale
    x = _positions(q, n, ds)
    # Mid-part tangent: the middle segment (N odd) or the mean of the two middle ones (N even).
    theta = q[:n]
    theta_mid = theta[n // 2] if n % 2 else 0.5 * (theta[n // 2 - 1] + theta[n // 2])
    phase_lag = -theta_mid
    converged = (sol.result == optx.RESULTS.successful) & (residual < 1e-8) & jnp.all(
        jnp.isfinite(q)) & (jnp.abs(phase_lag) < 0.5 * jnp.pi)
    x = _rotate2(x, phase_lag)
    # SI quantities in the co-rotating frame.
    nodes2 = x * fil.length
    v2 = omega * jnp.stack([-nodes2[:, 1], nodes2[:, 0]], axis=-1)
    tau = node_tangents(x)
    f2 = sc.zeta_perp * resistance(tau, v2, sc.ratio)
    # Tension from projecting the elastic + magnetic forces (model units in, SI tension out).
    field_dir = jnp.array([jnp.cos(phase_lag), jnp.sin(phase_lag)])
    forces = nodal_forces(x, ds, sc.cm, field_dir)
    _, tension = inextensible_projection(x, forces, node_weights(n, ds), sc.ratio, 1.0)
    tension = tension * sc.force
    h = jnp.asarray(height, dtype=float)
    z = jnp.where(jnp.isfinite(h), h, 0.0)

    def lift(a, fill):
        return jnp.concatenate([a, jnp.full(a.shape[:-1] + (1,), fill)], axis=-1)

    return SteadyState(
        nodes=lift(nodes2, z), velocity=lift(v2, 0.0), force_density=lift(f2, 0.0),
        tension=tension, phase_lag=phase_lag, omega=omega, converged=converged, height=h,
        radius=fil.radius, length=fil.length, viscosity=jnp.asarray(viscosity, dtype=float),
        field=jnp.asarray(field, dtype=float), zeta_par=sc.zeta_par, zeta_perp=sc.zeta_perp,
        step_out_estimate=f_c, n_steps=sol.stats["num_steps"], residual=residual)


def _check_configuration(fil, height, viscosity, drag):
    """Eager ValueErrors for a bad wall distance, viscosity or drag override (inside jit the same
    conditions are caught by ``eqx.error_if`` in :func:`drag_coefficients`)."""
    if np.any(np.asarray(height) <= np.asarray(fil.radius)):
        raise ValueError(f"height must exceed the radius (got height={height}, radius="
                         f"{fil.radius}); the filament would touch or cross the wall")
    if np.any(~(np.asarray(viscosity) > 0)):
        raise ValueError(f"viscosity must be positive, got {viscosity}")
    if drag is not None and (np.any(~(np.asarray(drag[0]) > 0)) or
                             np.any(~(np.asarray(drag[1]) > 0))):
        raise ValueError(f"drag=(zeta_par, zeta_perp) must be positive, got {drag}")


def steady_state(fil: Filament, field, frequency, height, viscosity, drag=None, *, initial=None,
                 throw: bool = True, rtol: float = 1e-11, atol: float = 1e-11,
                 max_steps: int = 64) -> SteadyState:
    """The shape of a filament rotating synchronously with the field, found directly.

    **Arguments:**
    - `fil`: the :class:`Filament`.
    - `field`: amplitude mu0 H of the rotating field B(t) = mu0 H (cos wt, sin wt, 0) (T).
    - `frequency`: field frequency f (Hz); positive = counter-clockwise seen from +z.
    - `height`: height h of the filament plane above the wall (m); ``jnp.inf`` for no wall.
    - `viscosity`: eta (Pa s).
    - `drag`: optional ``(zeta_par, zeta_perp)`` (Pa s) overriding :func:`drag_coefficients`.
    - `initial`: optional :class:`SteadyState` to start Newton's method from (continuation).
    - `throw`: raise :class:`SteppedOutError` if no state is found (default). With ``throw=False``
      (needed under ``vmap``) check ``state.converged`` instead.

    **Returns:** a :class:`SteadyState` in the co-rotating frame. Differentiable in every
    floating-point input by the implicit function theorem.
    """
    n = fil.n_segments
    # Arrays, not Python floats: eqx.filter_jit treats Python scalars as static, which compiled a
    # new solver for every distinct frequency / height / field value.
    field, frequency, height, viscosity = (jnp.asarray(v, dtype=float)
                                           for v in (field, frequency, height, viscosity))
    if drag is not None:
        drag = tuple(jnp.asarray(d, dtype=float) for d in drag)
    if not is_traced(fil, field, frequency, height, viscosity, drag):
        check_steady_state_inputs(field, frequency, height)
        _check_configuration(fil, height, viscosity, drag)
    q0 = None if initial is None else _guess_from_state(initial, n)
    state = _solve(fil, field, frequency, height, viscosity, drag, q0, rtol, atol, max_steps)
    if throw:
        if is_traced(state):
            message = ("steady_state found no rigidly co-rotating state: the frequency is probably "
                       "above step-out (rigid-rod estimate f_c = 12 mu0 M H / (2 pi zeta_perp L^2)); "
                       "use throw=False to get converged=False instead")
            state = eqx.error_if(state, ~state.converged, message)
        elif not bool(jnp.all(state.converged)):
            f_c = jnp.asarray(state.step_out_estimate)
            raise SteppedOutError(
                f"steady_state: no rigidly co-rotating state at f = {frequency} Hz (Newton residual "
                f"{float(jnp.max(state.residual)):.2e}). The field frequency is probably above "
                f"step-out; the rigid-rod estimate is f_c = 12 mu0 M H / (2 pi zeta_perp L^2) = "
                f"{float(jnp.min(f_c)):.3g} Hz. Use throw=False to get converged=False instead.")
    return state
