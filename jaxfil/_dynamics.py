"""Time integration of the filament in the lab frame (diffrax, implicit stiff solver).

The state is the node positions in units of L; the right-hand side is the inextensible projection
(:func:`~jaxfil.inextensible_projection`) of the resistive-force-theory velocities under the elastic
and magnetic forces in the rotating field B(t) = mu0 H(t) (cos phi(t), sin phi(t), 0): constant
(phi = 2 pi f t) or a :class:`jaxfil.FieldSchedule` (switch-off, start-up, steps; the phase in
closed form, see :mod:`jaxfil._schedule`). The clock is the bending time zeta_perp L^4 / A, which
stays finite when the field is switched off (relaxation has no magnetic time scale). Bending makes the system
stiff (eigenvalues ~ 16 N^4 in units of 1/tau), so an L-stable implicit Runge-Kutta method
(Kvaerno5, ESDIRK) with a PID step-size controller is used.

Four choices make this fast and accurate while it stays the full lab-frame model (measured on the
paper's filament 0 at 3 Hz, N = 80, 2-core Xeon; ``benchmarks/forward.py``). The first version
(one autodiff Jacobian per Newton iteration, the position tolerances rtol = 1e-8, atol = 1e-10
reused for the stage equations) needed 235 steps (87 rejected, 121 ms each) for the first 0.02
field periods, i.e. hours for 10 periods; now 10 periods take ~580 steps of ~6 ms (3.5 s):

- **A Jacobian per stage, not per step.** In the lab frame the filament turns by omega*dt during a
  step and the stiff Jacobian turns with it. With Kvaerno5's default (one Jacobian per step, reused
  by the chord iteration of every stage) the iteration's contraction factor, measured at N = 80, is
  0.17 / 0.5 / 1.5 at omega*dt = 0.005 / 0.01 / 0.02 (it grows like N^2, and faster than linearly
  in omega*dt), so steps were cut to keep it converging. Linearising afresh in each stage
  (``CalculateJacobian.every_stage`` with diffrax's chord solver) leaves the step size to the error
  control: omega*dt ~ 0.1 at rtol = 1e-7. (Newton's method, re-linearising every iteration, also
  converges, at two to three dense Jacobians and LU factorisations per stage instead of one.)
- **Stage tolerances in velocity units.** The stage equations are solved for velocities (L/tau);
  diffrax's default copies the position tolerances (L) onto them. atol = 1e-10 L/tau is below the
  velocities' round-off at N = 80 (~1e-8: bending forces ~ x/ds^4 cancel), so the iteration could
  not meet it and steps were rejected. The stage velocities are resolved to 10 atol * rate, with
  ``rate`` the rate of the motion (field rotation, magnetic relaxation, or the initial shape's
  relaxation, in 1/tau).
- **Length-drift correction.** Segment lengths are invariants of the projected motion, but the
  integrator's local errors change them and nothing restores them, so the drift grew by ~600 atol
  over 10 periods (6e-6 at atol = 1e-8) and dominated the error of the shape. The projection now
  prescribes the extension rate -10 rate (|d_k| - L/N) (Baumgarte stabilisation; exactly the plain
  projection on the constraint manifold), which keeps drift ~4 atol and the shape error ~2 atol: the
  default rtol = atol = 1e-7 agrees with ``steady_state`` to ~1e-7 L.
- **A structured Jacobian.** The velocity of node i depends on nodes i-2..i+2 only, except through
  the tension, which solves a tridiagonal system. The custom JVP below differentiates the local
  parts with 6 colours per coordinate (12 or 18 JVPs instead of 2(N+1) or 3(N+1)) and the tension
  through that tridiagonal system (implicit function theorem); a dense Jacobian at N = 80 costs
  ~0.7 ms instead of ~2.5 ms (unloaded machine), comparable to its LU factorisation.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float

from ._checks import check, is_traced
from ._filament import (
    Filament,
    inextensible_projection,
    mobility,
    nodal_forces,
    node_tangents,
    node_weights,
    segment_tangents,
)
from ._model import model_scales
from ._schedule import FieldSchedule, as_schedule

# The velocity of node i depends on nodes i-2..i+2; the extension rate of segment k on nodes
# k-2..k+3. Columns (nodes) six apart therefore never meet in one row: six colours suffice.
_COLOURS = 6


class Solution(eqx.Module):
    """A lab-frame trajectory.

    **Fields:**
    - `ts`: (n_save,) save times (s).
    - `nodes`: (n_save, N+1, 3) node positions (m); z = height for a filament near the wall.
    - `tension`: (n_save, N) segment tensions (N).
    - `result`: diffrax's result code (``diffrax.RESULTS.successful`` when the solve succeeded).
    - `stats`: diffrax's solver statistics (number of steps, ...).
    """

    ts: Float[Array, " save"]
    nodes: Float[Array, "save nodes 3"]
    tension: Float[Array, "save segments"]
    result: diffrax.RESULTS
    stats: dict


def _field_direction(t, omega, dim):
    b = jnp.array([jnp.cos(omega * t), jnp.sin(omega * t)])
    return b if dim == 2 else jnp.concatenate([b, jnp.zeros(1)])


def _forces(x, end_force):
    """Elastic + magnetic nodal forces; ``end_force`` = cm * field direction (model units)."""
    n = x.shape[0] - 1
    return nodal_forces(x, 1.0 / n, 1.0, end_force)


def _length_error(x):
    """Segment lengths minus their nominal length 1/N (units of L)."""
    n = x.shape[0] - 1
    return jnp.linalg.norm(x[1:] - x[:-1], axis=-1) - 1.0 / n


def _projected_velocity(x, params):
    """Inextensible velocities and tension of the filament at x (model units).

    ``params = (end_force, ratio, relaxation)``: segments whose length drifted by e relax back at
    the rate d e/dt = -relaxation * e (zero on the constraint manifold, where the motion is the
    plain inextensible projection).
    """
    end_force, ratio, relaxation = params
    n = x.shape[0] - 1
    return inextensible_projection(x, _forces(x, end_force), node_weights(n, 1.0 / n), ratio, 1.0,
                                   extension_rate=-relaxation * _length_error(x))


def _constrained_velocity(x, tension, params):
    """Velocities under given segment tensions, and the residual of the length constraint.

    With the tension of :func:`_projected_velocity` the velocities are the projected ones and
    the residuals vanish; this is the implicit equation the tension's derivative follows from.
    """
    end_force, ratio, relaxation = params
    n = x.shape[0] - 1
    tau, t = node_tangents(x), segment_tangents(x)
    w = node_weights(n, 1.0 / n)[:, None]
    pull = tension[:, None] * t
    zero = jnp.zeros_like(pull[:1])
    f = _forces(x, end_force) + jnp.concatenate([pull, zero]) - jnp.concatenate([zero, pull])
    v = mobility(tau, f / w, ratio)
    return v, jnp.sum(t * (v[1:] - v[:-1]), axis=-1) + relaxation * _length_error(x)


def _window_columns(n_rows, n_nodes):
    """For each colour c and row r, the one node j = c (mod 6) in the window r-2..r+3
    (``n_nodes``, pointing at a zero pad, where that node does not exist)."""
    start = np.arange(n_rows)[None, :] - 2
    j = start + np.mod(np.arange(_COLOURS)[:, None] - start, _COLOURS)
    return np.where((j >= 0) & (j < n_nodes), j, n_nodes)


@jax.custom_jvp
def _velocity(x, params):
    """Projected lab-frame velocities (model units), with a structured derivative in x."""
    return _projected_velocity(x, params)[0]


def _velocity_jvp(primals, tangents):
    x, params = primals
    dx, d_params = tangents
    n_nodes, dim = x.shape
    n_seg = n_nodes - 1
    v, tension = _projected_velocity(x, params)
    dv = jnp.zeros_like(v)
    if not isinstance(dx, SymbolicZero):
        # Compressed derivatives of the local parts (velocities and constraint residuals at fixed
        # tension) by coloured JVPs; they depend on the primal only, so under jacfwd / vmap they
        # are computed once and only the cheap contraction below is batched.
        seeds = np.zeros((_COLOURS, dim, n_nodes, dim))
        for c in range(_COLOURS):
            for d in range(dim):
                seeds[c, d, np.arange(n_nodes) % _COLOURS == c, d] = 1.0
        def at_x(y):
            return _constrained_velocity(y, tension, params)

        dv_dx, dc_dx = jax.vmap(lambda s: jax.jvp(at_x, (x,), (s,))[1])(
            jnp.asarray(seeds.reshape(_COLOURS * dim, n_nodes, dim)))
        dv_dx = dv_dx.reshape(_COLOURS, dim, n_nodes, dim)
        dc_dx = dc_dx.reshape(_COLOURS, dim, n_seg)
        # d(residual)/d(tension) is tridiagonal: three colours give its diagonals.
        def at_tension(s):
            return _constrained_velocity(x, s, params)

        k = np.arange(n_seg)
        t_seeds = jnp.asarray((k[None, :] % 3 == np.arange(3)[:, None]).astype(float))
        dc_dt = jax.vmap(lambda s: jax.jvp(at_tension, (tension,), (s,))[1][1])(t_seeds)
        diag = dc_dt[k % 3, k]
        upper = jnp.where(k < n_seg - 1, dc_dt[(k + 1) % 3, k], 0.0)
        lower = jnp.where(k > 0, dc_dt[(k - 1) % 3, k], 0.0)
        padded = jnp.concatenate([dx, jnp.zeros_like(dx[:1])])
        dv_local = jnp.einsum("cdie,cid->ie", dv_dx, padded[_window_columns(n_nodes, n_nodes)])
        dc_local = jnp.einsum("cdk,ckd->k", dc_dx, padded[_window_columns(n_seg, n_nodes)])
        # The tension keeps every residual zero: dc/dx dx + dc/dT dT = 0.
        d_tension = -jax.lax.linalg.tridiagonal_solve(lower, diag, upper, dc_local[:, None])[:, 0]
        dv = dv + dv_local + jax.jvp(lambda s: at_tension(s)[0], (tension,), (d_tension,))[1]
    d_leaves = jax.tree_util.tree_leaves(d_params, is_leaf=lambda a: isinstance(a, SymbolicZero))
    if not all(isinstance(d, SymbolicZero) for d in d_leaves):
        d_params = jax.tree_util.tree_map(
            lambda d, p: jnp.zeros_like(p) if isinstance(d, SymbolicZero) else d, d_params, params,
            is_leaf=lambda a: isinstance(a, SymbolicZero))
        dv = dv + jax.jvp(lambda p: _projected_velocity(x, p)[0], (params,), (d_params,))[1]
    return v, dv


_velocity.defjvp(_velocity_jvp, symbolic_zeros=True)


def _end_force(t, schedule, cm_per_tesla, time, dim):
    """cm(t) * field direction at model time t (the field's amplitude and phase at t * time s)."""
    t_si = t * time
    phi = schedule.phase(t_si)
    b = jnp.array([jnp.cos(phi), jnp.sin(phi)])
    b = b if dim == 2 else jnp.concatenate([b, jnp.zeros(1)])
    return cm_per_tesla * schedule.amplitude(t_si) * b


def _vector_field(t, x, args):
    cm_per_tesla, schedule, time, ratio, relaxation, speed = args
    end_force = _end_force(t, schedule, cm_per_tesla, time, x.shape[-1])
    return speed * _velocity(x, (end_force, ratio, relaxation))


class _Kvaerno5(diffrax.Kvaerno5):
    """Kvaerno5 linearising in every stage (see the module docstring for why)."""

    calculate_jacobian = diffrax.CalculateJacobian.every_stage


def simulate(fil: Filament, field, frequency=None, height=None, viscosity=None, t1=None,
             n_save: int = 101, initial=None, drag=None, throw: bool = True, *, ts=None,
             rtol: float = 1e-7, atol: float = 1e-7, max_steps: int = 100_000,
             adjoint: diffrax.AbstractAdjoint | None = None) -> Solution:
    """Integrate the filament's motion in the rotating field, in the lab frame.

    **Arguments:**
    - `fil`, `height` (m), `viscosity` (Pa s), `drag`: as for :func:`steady_state`. With a
      concrete ``height=inf`` the motion is free in 3-D (a traced height is taken as finite);
      otherwise it is planar at z = height.
    - `field`, `frequency`: a constant field, mu0 H (T) rotating at `frequency` (Hz); or `field` a
      :class:`jaxfil.FieldSchedule` (amplitude and frequency as functions of time: switch-off,
      start-up, steps, ...) and ``frequency=None``.
    - `t1`: end time (s); default 10 field periods of a constant field (a schedule needs `t1`
      or `ts`).
    - `n_save`: number of equally spaced save times in [0, t1] (ignored when `ts` is given).
    - `ts`: explicit save times (s), non-decreasing, from 0 or later; the integration ends at
      ``ts[-1]`` (then `t1` and `n_save` are ignored).
    - `initial`: (N+1, 3) initial node positions (m), equally spaced (L/N apart) along the centre
      line; default straight along +x (along a constant field at t = 0), centred on the origin.
      Near a wall only x and y are used (z = height).
    - `throw`: raise if the solver fails; with ``throw=False`` check ``sol.result``.
    - `rtol`, `atol`: relative / absolute error tolerances per step on the node positions
      (absolute in units of L). The shape's global error is ~2 atol L (the default 1e-7 agrees with
      :func:`steady_state` to ~1e-7 L) and the length drift ~4 atol.
    - `max_steps`: the most time steps allowed.
    - `adjoint`: how derivatives go through the solve: diffrax's default
      ``RecursiveCheckpointAdjoint()`` (reverse mode, ``jax.grad``: backpropagation through the
      solver's own steps with checkpointing, so the gradient is that of the discrete solution and
      matches finite differences), or ``diffrax.ForwardMode()`` for ``jax.jacfwd`` (cheaper for
      few parameters and many outputs: the fits of :func:`inverse.fit_transient`).

    Units inside: length L, time tau = zeta_perp L^4 / A (the bending time, finite whatever the
    field does, also when it is switched off), force A / L^2.

    **Returns:** a :class:`Solution`.
    """
    if height is None or viscosity is None:
        raise ValueError("simulate: give height (m) and viscosity (Pa s)")
    schedule = as_schedule(field, frequency)
    n = fil.n_segments
    free_3d = (not is_traced(height)) and bool(jnp.all(jnp.isinf(jnp.asarray(height))))
    dim = 3 if free_3d else 2
    # Scales at 1 T: sc.cm is mu0 M L^2 / A per tesla; the time scale is the bending time.
    sc = model_scales(fil, 1.0, height, viscosity, drag)
    z = 0.0 if free_3d else jnp.asarray(height, dtype=float)
    if initial is None:
        x0 = jnp.stack([jnp.linspace(-0.5, 0.5, n + 1)] + [jnp.zeros(n + 1)] * (dim - 1), -1)
    else:
        initial = jnp.asarray(initial, dtype=float)
        if initial.shape != (n + 1, 3):
            raise ValueError(f"initial must have shape ({n + 1}, 3), got {initial.shape}")
        x0 = initial[:, :dim] / fil.length
        lengths = jnp.linalg.norm(x0[1:] - x0[:-1], axis=-1) * n
        x0 = check(x0, ~jnp.all(jnp.abs(lengths - 1.0) < 1e-6),
                   "initial nodes must be equally spaced, L/n_segments apart (to 1e-6)")
    if ts is None:
        if t1 is None:
            if isinstance(field, FieldSchedule):
                raise ValueError("simulate: give t1 or ts with a FieldSchedule")
            if is_traced(frequency) or not math.isfinite(float(jnp.max(jnp.abs(frequency)))):
                raise ValueError("give t1 explicitly when frequency is traced")
            f_max = float(jnp.max(jnp.abs(jnp.asarray(frequency))))
            if f_max == 0.0:
                raise ValueError("give t1 explicitly for a static field (frequency 0)")
            t1 = 10.0 / f_max
        if not is_traced(t1) and not float(t1) > 0:
            raise ValueError(f"t1 must be positive, got {t1}")
        ts = jnp.linspace(0.0, t1, n_save)
    ts = jnp.asarray(ts, dtype=float)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError("ts must be a non-empty 1-D array of save times")
    if not is_traced(ts) and (bool(jnp.any(ts < 0)) or bool(jnp.any(jnp.diff(ts) < 0))):
        raise ValueError("ts must be non-decreasing and non-negative")
    eager = not is_traced(x0, ts, sc, schedule, z)
    if adjoint is None:
        adjoint = diffrax.RecursiveCheckpointAdjoint()
    # Eagerly, the solver's status is checked here on the host rather than by diffrax's
    # ``eqx.error_if`` inside the program: a program with a host callback is never stored in the
    # persistent compilation cache. Under jit/vmap diffrax's own check stays.
    sol = _integrate(x0, ts, sc, schedule, z, dim, rtol, atol, max_steps, throw and not eager,
                     adjoint)
    if throw and eager and not bool(sol.result == diffrax.RESULTS.successful):
        # The exception type diffrax raises, with its message.
        raise eqx.EquinoxRuntimeError(f"simulate: {diffrax.RESULTS[sol.result]}")
    return sol


@eqx.filter_jit
def _integrate(x0, ts, sc, schedule, z, dim, rtol, atol, max_steps, throw, adjoint):
    # The solver's clock runs in units of the bending time tau = zeta_perp L^4 / A taken as a
    # constant (stop_gradient), and the velocities are scaled by time / tau (1, with the
    # derivative): save and switching times in the solver's units then do not depend on the
    # parameters, so a step of the schedule at a fixed time (s) stays at a fixed solver time and
    # the derivatives are those of the physical solution (with t / tau as the clock, d/dA missed
    # the motion of a switch's solver time: 7e-4 relative at N = 16).
    time = jax.lax.stop_gradient(sc.time)
    speed = time / sc.time
    ts_nd = ts / time
    args0 = (sc.cm, schedule, time, sc.ratio, 0.0, speed)
    # Rate of the motion in units of 1/tau: the field's rotation, magnetic relaxation
    # (mu0 M H L^2 / A, at the schedule's largest amplitude) or the initial shape's relaxation
    # (the rate a field switched off leaves). Segment lengths that drifted relax back
    # 10x faster, and the velocities of the implicit stages are resolved to 10 atol rate (units
    # L/tau), i.e. atol L over a tenth of the time 1/rate (by the end of a Newton iteration the
    # remaining error is ~ kappa = 1e-2 of that).
    peak_field, peak_frequency = schedule.peaks(ts[-1])
    initial_speed = jnp.max(jnp.abs(_vector_field(0.0, x0, args0)))
    rate = jnp.maximum(jnp.maximum(2.0 * jnp.pi * peak_frequency * time,
                                   jnp.abs(sc.cm * peak_field)), initial_speed)
    rate = jax.lax.stop_gradient(jnp.maximum(rate, 1e-12))
    args = (sc.cm, schedule, time, sc.ratio, 10.0 * rate, speed)
    solver = _Kvaerno5(root_finder=diffrax.VeryChord(rtol=rtol, atol=10.0 * atol * rate))
    controller = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.3, icoeff=0.4)
    jumps = schedule.jumps()
    if jumps is not None:
        # Step onto the schedule's switching times (the right-hand side jumps or kinks there).
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps / time)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field), solver, t0=0.0, t1=ts_nd[-1], dt0=1e-3 / rate, y0=x0,
        args=args, saveat=diffrax.SaveAt(ts=ts_nd), stepsize_controller=controller,
        max_steps=max_steps, throw=throw, adjoint=adjoint)
    xs = sol.ys

    def tension(t, x):
        params = (_end_force(t, schedule, sc.cm, time, dim), sc.ratio, args[4])
        return _projected_velocity(x, params)[1]

    nodes = xs * sc.length
    if dim == 2:
        nodes = jnp.concatenate([nodes, jnp.full(nodes.shape[:-1] + (1,), z)], axis=-1)
    else:
        nodes = nodes.at[..., 2].add(z)
    return Solution(ts=ts, nodes=nodes, tension=jax.vmap(tension)(ts_nd, xs) * sc.force,
                    result=sol.result, stats=sol.stats)
