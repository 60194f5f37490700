"""Joint fit of per-frequency heights and shared (A, M) to averaged µPIV fields, by autodiff.

Model of field k (frequency f_k): the steady co-rotating shape :func:`jaxfil.steady_state` of a
filament with bending modulus A and magnetisation M at height h_k in a field of amplitude mu0 H,
and the flow it drives, :func:`jaxfil.velocity_field`, sampled at the data's points in the
measurement plane (the filament's plane z = h_k unless given; optionally averaged over z with a
Gaussian depth-of-correlation weight, and over the PIV window and averaging disk in the plane,
:mod:`inverse._window`). Nuisance parameters per field absorb the image-alignment
convention: the data are modelled as the model field rotated by ``angle_offset`` (rad,
counter-clockwise seen from +z) about the origin and shifted by ``centre_offset`` (m).

The least-squares problem is solved in the dimensionless unconstrained coordinates of
:mod:`inverse._params` by Levenberg-Marquardt with forward-mode Jacobians through the implicit
(Newton) steady-state solve, or by an optax minimiser for robust losses. The per-item core
:func:`fit_core` is a pure function of arrays (:class:`JointProblem`) and static configuration
(:class:`JointModel`, :class:`SolveOptions`), so it can be vmapped or sharded over experiments.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxfil
import piv
from jaxfil._cache import exported_jit, module_builtin
from jaxfil._flow import uses_closed_form_near
from jaxfil._steady import differentiable_at

from . import _lsq
from ._covariance import (
    check_frames,
    correlation_profile,
    correlation_range,
    frame_deviations,
    frame_meat,
    repeated_error_record,
)
from ._data import check_field, field_data, stack_padded
from ._params import (
    KIND_BOTH,
    KIND_LOWER,
    KIND_NONE,
    KIND_UPPER,
    ParameterSpec,
    Transform,
    check_within_bounds,
    embed,
)
from ._result import FitResult, ParameterTable, ProfileLikelihood
from ._shape_data import shape_arrays, shape_residuals
from ._stats import (
    chi2_quantile_1,
    coordinate_labels,
    crossings,
    profile_interval,
    statistics,
    t_two_sided_p,
)
from ._window import check_window, point_windows, window_points

PARAMETERS = ("height", "bending_modulus", "magnetization", "field", "viscosity",
              "angle_offset", "centre_offset")
UNITS = {"height": "m", "bending_modulus": "J m", "magnetization": "A m", "field": "T",
         "viscosity": "Pa s", "angle_offset": "rad", "centre_offset": "m"}
DEFAULT_FREE = ("height", "bending_modulus", "magnetization", "angle_offset", "centre_offset")
# The material parameters that are one for all filaments by default (share= in fit).
SHARED = ("bending_modulus", "magnetization")
COVARIANCE_METHODS = ("independent", "frames")


class JointModel(eqx.Module):
    """Static configuration of the joint model (hashable; no arrays).

    - `n_segments`: (K,) discretisation of the filament of each field; fields whose filaments
      have the same ``n_segments`` are evaluated by one vmapped program, one program per value.
    - `free_index`: positions of the free components in the full parameter vector.
    - `n_fields`: number of averaged fields K.
    - `shapes`: shape of each parameter of :data:`PARAMETERS` in the full vector (bending
      modulus and magnetisation ``()`` when shared, ``(F,)`` per filament; field ``()`` or
      ``(K,)``).
    - `filament_of`: (K,) which of the F distinct filaments each field shows.
    - `depth_order`: Gauss-Hermite order of the depth-of-correlation average (0: none).
    - `window_order`: Gauss-Legendre nodes per side of the in-plane window average (0: none,
      the model is sampled at the data points).
    - `vectorize`: vmap the model over the fields (True) or evaluate them one after another
      (False: ``lax.map``, the model traced once).
    - `closed_form_near`: the flow's rule for the segments nearest to a point, known from the
      filaments (``jaxfil._flow.uses_closed_form_near``): the compiled model holds only that
      rule (half the compile time of the flow); ``None`` when the filaments differ.
    """

    n_segments: tuple = eqx.field(static=True)
    free_index: tuple = eqx.field(static=True)
    n_fields: int = eqx.field(static=True)
    depth_order: int = eqx.field(static=True, default=0)
    vectorize: bool = eqx.field(static=True, default=False)
    window_order: int = eqx.field(static=True, default=0)
    shapes: tuple = eqx.field(static=True, default=None)
    filament_of: tuple = eqx.field(static=True, default=None)
    closed_form_near: bool | None = eqx.field(static=True, default=None)


class SolveOptions(eqx.Module):
    """Static optimiser settings: see :func:`inverse._lsq.solve`."""

    method: str = eqx.field(static=True, default="lm")
    loss: str = eqx.field(static=True, default="linear")
    f_scale: float = eqx.field(static=True, default=1.0)
    max_steps: int | None = eqx.field(static=True, default=None)
    # LM stops when the step and the residual change are below 1e-6 (relative/absolute, max norm):
    # far below any standard error, and a third of the steps that 1e-8 takes on weak directions.
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    tol: float = eqx.field(static=True, default=1e-9)
    learning_rate: float = eqx.field(static=True, default=0.05)


class JointProblem(eqx.Module):
    """The arrays of one joint fit (vmappable over experiments).

    - `points`, `values`, `sigma`, `mask`: (K, P, 2) co-rotating positions (m), measured (u, v)
      (m/s), standard errors (m/s) and which components are used.
    - `frequencies`: (K,) Hz. `focal_plane`: (K,) m, NaN = the filament's plane.
    - `depth_sigma`: standard deviation of the depth-of-correlation weight (m).
    - `length`, `radius`: (K,) the filament's of each field (m).
    - `phase_lag`, `phase_lag_sigma`, `phase_lag_mask`: (K,) measured phase lag of each field
      (rad, the field ahead of the filament's mid-part, counter-clockwise positive seen from +z,
      :func:`piv.phase_lag`), its standard error (1 where none) and whether it was measured.
    - `window`: (K,) side of the square over which the model is averaged in the plane (m,
      :func:`inverse._window.effective_window`), or (K, P, 2, 2) one window shape per point
      when the fields carry their vectors' centroids and moments
      (:func:`inverse._window.point_windows`); used when ``JointModel.window_order > 0``.
    - `theta_fixed`: full coordinate vector; free components are overwritten by the optimiser.
    - `transform`: the coordinate map of the full vector.
    - `prior_mean`, `prior_weight`: (n,) Gaussian priors on the log of the values: a residual
      ``prior_weight (ln p - prior_mean)`` per component, 0 where ``prior_weight`` is 0.
    - `hold`: (n,) free components held at ``theta_fixed`` (undetermined directions, profile
      likelihoods) without a new compiled program; their Jacobian columns are zero.
    - `shape_points`, `shape_sigma`, `shape_mask`: (K, M, 2), (K, M, 2), (K, M) measured
      co-rotating centre-line points of each field (m), the standard errors of their x and y
      (m) and which are used (:mod:`inverse._shape_data`; M = 1 and all False without shapes).
    """

    points: jax.Array
    values: jax.Array
    sigma: jax.Array
    mask: jax.Array
    frequencies: jax.Array
    focal_plane: jax.Array
    depth_sigma: jax.Array
    length: jax.Array
    radius: jax.Array
    theta_fixed: jax.Array
    transform: Transform
    window: jax.Array
    prior_mean: jax.Array
    prior_weight: jax.Array
    hold: jax.Array
    phase_lag: jax.Array
    phase_lag_sigma: jax.Array
    phase_lag_mask: jax.Array
    shape_points: jax.Array
    shape_sigma: jax.Array
    shape_mask: jax.Array


def _layout(k: int, n_filaments: int = 1, shared=SHARED, per_field_amplitude=False):
    """Parameter names and shapes: A and M scalars when shared, else one per filament; the field
    amplitude a scalar, or one per field."""
    per_filament = lambda name: () if name in shared else (n_filaments,)  # noqa: E731
    return (PARAMETERS, ((k,), per_filament("bending_modulus"), per_filament("magnetization"),
                         (k,) if per_field_amplitude else (), (), (k,), (k, 2)))


def _unpack(values, model: JointModel):
    """Per-field parameter arrays from the full value vector: heights, A, M, field amplitudes
    (K,) each, viscosity (), angle offsets (K,) and centre offsets (K, 2)."""
    k = model.n_fields
    shapes = model.shapes or _layout(k)[1]
    sizes = [int(np.prod(sh, dtype=int)) for sh in shapes]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    part = [values[offsets[i]:offsets[i + 1]].reshape(sh) for i, sh in enumerate(shapes)]
    h, a_mod, m_mag, field, eta, angle, centre = part
    fil_of = np.asarray(model.filament_of if model.filament_of is not None else (0,) * k)
    # a per-filament parameter indexed by each field's filament; a shared one broadcast
    per_field = lambda x: x[fil_of] if x.ndim else jnp.broadcast_to(x, (k,))  # noqa: E731
    return h, per_field(a_mod), per_field(m_mag), jnp.broadcast_to(field, (k,)), eta, angle, \
        centre


def _rotate(v, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _depth_rule(order: int):
    x, w = np.polynomial.hermite.hermgauss(order)
    return np.sqrt(2.0) * x, w / np.sqrt(np.pi)


def _field_velocity(h, angle, centre, frequency, points, focal, window, length, radius, a_mod,
                    m_mag, field, eta, problem, model, n_segments, shape=None):
    """Model in-plane velocity (P, 2) at ``points`` for one field, whether it exists, the
    steady state's phase lag (rad), and with ``shape = (points (M, 2), sigma (M, 2), mask (M,))``
    the (M,) normalised shape residuals and signed distances (m) of the measured centre-line
    points to the model's centre line in the data's frame (:mod:`inverse._shape_data`).

    The mean over the depth rule (Gauss-Hermite in z) and the window rule (Gauss-Legendre over a
    square of side ``window`` centred on each point, in the data's frame) of
    :func:`jaxfil.velocity_field`.
    """
    valid = jaxfil.drag_law_valid(length, radius, h)
    # Outside the drag law's range (never for h > a in practice): a safe stand-in, flagged not ok.
    h_safe = jnp.where(valid, h, length)
    # Solve once without derivatives to learn whether the state exists, then attach the
    # implicit-function-theorem derivative at that root (jaxfil._steady.differentiable_at: no
    # second Newton solve in the program or at run time). Where the state does not exist the
    # derivative is taken for a harmless stand-in configuration (cm = 10, far below step-out;
    # its result discarded), so that no derivative (forward or reverse) meets a failed solve.
    sg = jax.lax.stop_gradient
    check = jaxfil.steady_state(
        jaxfil.Filament(length, radius, sg(a_mod), sg(m_mag), n_segments=n_segments),
        sg(field), frequency, sg(h_safe), sg(eta), throw=False)
    ok = valid & check.converged
    field_fb, m_fb, eta_fb = 1e-3, 1e-8, 1e-3
    a_fb = m_fb * field_fb * length**2 / 10.0
    _, zperp_fb = jaxfil.drag_coefficients(length, radius, length, eta_fb)
    f_fb = 0.01 * 12.0 * m_fb * field_fb / (2.0 * jnp.pi * zperp_fb * length**2)
    pick = lambda x, fallback: jnp.where(ok, x, fallback)  # noqa: E731
    fil = jaxfil.Filament(length, radius, pick(a_mod, a_fb), pick(m_mag, m_fb),
                          n_segments=n_segments)
    state = differentiable_at(check, fil, pick(field, field_fb), pick(frequency, f_fb),
                              pick(h_safe, length), pick(eta, eta_fb))
    ok = ok & state.converged
    sample, w_window = window_points(points, window, model.window_order)
    n_pts, n_win = sample.shape[0], sample.shape[1]
    q = _rotate(sample.reshape(-1, 2) - centre, -angle)
    z0 = jnp.where(jnp.isnan(focal), h_safe, focal)
    if model.depth_order > 0:
        nodes, weights = _depth_rule(model.depth_order)
        z = z0 + problem.depth_sigma * jnp.asarray(nodes)
        # No fluid below the wall: the weight is renormalised over the nodes above it.
        w = jnp.asarray(weights) * (z > 0)
        w = w / jnp.sum(w)
        zz = jnp.where(z > 0, z, z0)
    else:
        zz, w = z0[None], jnp.ones(1)
    n_q = q.shape[0]
    pts3 = jnp.concatenate([jnp.tile(q, (zz.shape[0], 1)),
                            jnp.repeat(zz, n_q)[:, None]], axis=1)
    u = jaxfil.velocity_field(state, pts3, eta, closed_form_near=model.closed_form_near)
    u = u[:, :2].reshape(zz.shape[0], n_pts, n_win, 2)
    u = jnp.einsum("z,w,zpwc->pc", w, jnp.asarray(w_window), u)
    if shape is None:
        return _rotate(u, angle), ok, state.phase_lag
    # The data frame is the model's turned by `angle` and shifted by `centre` (as for the flow:
    # the shape was aligned with the same frame angles and centres).
    line = _rotate(state.nodes[:, :2], angle) + centre
    r_shape, distance = shape_residuals(*shape, line)
    return _rotate(u, angle), ok, state.phase_lag, r_shape, distance


def _segment_groups(model: JointModel):
    """``((n_segments, field indices), ...)``: the fields one vmapped program evaluates."""
    n_seg = model.n_segments if isinstance(model.n_segments, tuple) else \
        (model.n_segments,) * model.n_fields
    return tuple((n, tuple(i for i, m in enumerate(n_seg) if m == n))
                 for n in dict.fromkeys(n_seg))


def model_outputs(values, problem: JointProblem, model: JointModel):
    """Model (u, v) at the data points of every field (K, P, 2) m/s, (K,) success flags and
    (K,) phase lags (rad).

    Fields are grouped by their filament's ``n_segments`` (a static shape): each group is one
    vmapped evaluation (``lax.map`` without ``model.vectorize``; a lone field is called
    directly)."""
    return _model_evaluate(values, problem, model)[:3]


# The inputs of one field's model that the fit's coordinates can move, in the order of the
# per-field input vector of :func:`_model_evaluate`: height, angle offset, centre offset (x, y),
# A, M, field amplitude, viscosity.
_LOCAL_INPUTS = ("height", "angle_offset", "centre_offset", "centre_offset", "bending_modulus",
                 "magnetization", "field", "viscosity")


def _local_free(model: JointModel) -> tuple:
    """Which of a field's :data:`_LOCAL_INPUTS` are free for some field (static): the directions
    in which one field's model must be differentiated. The coordinates map to the values element
    by element (:class:`inverse._params.Transform`), so a fixed value has no tangent."""
    k = model.n_fields
    shapes = model.shapes or _layout(k)[1]
    offsets = np.concatenate([[0], np.cumsum([int(np.prod(sh, dtype=int)) for sh in shapes])])
    free = set(int(i) for i in model.free_index)
    return tuple(j for j, name in enumerate(_LOCAL_INPUTS)
                 if free & set(range(offsets[PARAMETERS.index(name)],
                                     offsets[PARAMETERS.index(name) + 1])))


def _with_local_tangents(fn, active):
    """``fn(local, data)`` (one field's model of its (8,) :data:`_LOCAL_INPUTS` and its data)
    with a JVP that differentiates it in the ``active`` local directions only and maps the
    incoming tangent onto them: ``J_local @ d local[active]``.

    A forward-mode Jacobian in the fit's p coordinates otherwise pushes p tangents through every
    field, although each field sees only its own height and offsets and the shared A and M
    (three fields, heights, A and M free: 5 tangents where 3 carry anything). Here the field's
    Jacobian is computed once in its own directions (its primal inputs are the same for every
    tangent), and the p tangents are only its product with a (len(active), p) matrix. The data
    are constants of the fit: their tangents are not propagated."""
    active = np.asarray(active)

    @jax.custom_jvp
    def local_model(local, data):
        return fn(local, data)

    @local_model.defjvp
    def _(primals, tangents):
        local, data = primals
        d_active = tangents[0][active]

        def in_active(x):
            out = fn(local.at[active].set(x), data)
            floats = [o for o in jax.tree_util.tree_leaves(out)
                      if jnp.issubdtype(jnp.result_type(o), jnp.inexact)]
            return floats, out

        jac, out = jax.jacfwd(in_active, has_aux=True)(local[active])
        leaves, treedef = jax.tree_util.tree_flatten(out)
        columns = iter(jac)
        tangent_leaves = [next(columns) @ d_active if jnp.issubdtype(jnp.result_type(o),
                                                                      jnp.inexact)
                          else np.zeros(jnp.shape(o), jax.dtypes.float0) for o in leaves]
        return out, jax.tree_util.tree_unflatten(treedef, tangent_leaves)

    return local_model


def _model_evaluate(values, problem: JointProblem, model: JointModel):
    """:func:`model_outputs` and the (K, M) normalised shape residuals and signed distances
    (m) of the measured centre-line points (0 where none).

    With more fit coordinates than one field's model has free inputs (several fields), each
    field is differentiated in its own directions only (:func:`_with_local_tangents`)."""
    h, a_mod, m_mag, field, eta, angle, centre = _unpack(values, model)
    active = _local_free(model)
    local_tangents = len(model.free_index) > len(active)
    # per field: its (8,) _LOCAL_INPUTS and its data
    local = jnp.stack([h, angle, centre[:, 0], centre[:, 1], a_mod, m_mag, field,
                       jnp.broadcast_to(eta, h.shape)], axis=1)
    per_field = (local, problem.frequencies, problem.points, problem.focal_plane, problem.window,
                 problem.length, problem.radius, problem.shape_points, problem.shape_sigma,
                 problem.shape_mask)
    outs, order = [], []
    for n_seg, idx in _segment_groups(model):
        def of_local(xk, dk, n_seg=n_seg):
            hk, ak, cxk, cyk, amk, mmk, bk, etak = (xk[j] for j in range(8))
            fk, pk, zk, wk, lk, rk, spk, ssk, smk = dk
            return _field_velocity(hk, ak, jnp.stack([cxk, cyk]), fk, pk, zk, wk, lk, rk, amk,
                                   mmk, bk, etak, problem, model, n_seg, shape=(spk, ssk, smk))

        local_model = _with_local_tangents(of_local, active) if local_tangents else of_local

        def one(xk, *dk, local_model=local_model):
            return local_model(xk, dk)

        sel = np.asarray(idx)
        group = tuple(x[sel] for x in per_field)
        if len(idx) == 1:
            # One field: called directly. Under vmap (even of size 1) the flow's lax.cond and
            # skipped tiles can become selects that compute every branch.
            outs.append(tuple(o[None] for o in one(*(x[0] for x in group))))
        elif model.vectorize:
            outs.append(jax.vmap(one)(*group))
        else:
            # One field after another, the model traced once (a Python loop traced and
            # compiled it once per field).
            outs.append(jax.lax.map(lambda xs: one(*xs), group))
        order += list(idx)
    back = np.argsort(np.asarray(order))
    return tuple(jnp.concatenate([o[j] for o in outs])[back] for j in range(len(outs[0])))


def model_fields(values, problem: JointProblem, model: JointModel):
    """Model (u, v) at the data points of every field, (K, P, 2) m/s, and (K,) success flags."""
    u, ok, _ = model_outputs(values, problem, model)
    return u, ok


def _wrap_half_turn(angle):
    """``angle`` (rad) reduced to [-pi/2, pi/2): a filament looks the same after a half turn."""
    return angle - jnp.pi * jnp.round(angle / jnp.pi)


def phase_lag_residuals(lags, values, problem: JointProblem, model: JointModel):
    """(K,) normalised residuals of the measured phase lags; 0 where none was measured.

    The data frame of field k is the model's rotated by ``angle_offset[k]`` (the model's mid-part
    lies at that angle from the measured filament axis), so the lag the frame angles measure is
    the model's plus the offset."""
    angle = _unpack(values, model)[5]
    d = _wrap_half_turn(lags + angle - problem.phase_lag)
    return jnp.where(problem.phase_lag_mask, d / problem.phase_lag_sigma, 0.0)


def full_theta(theta_free, problem: JointProblem, model: JointModel):
    full = embed(theta_free, problem.theta_fixed, jnp.asarray(model.free_index, dtype=int))
    return jnp.where(problem.hold, problem.theta_fixed, full)


# The host side of a fit (the result's tables, the profiles' grids, the existence checks) maps
# coordinates to values with these compiled programs, one each: called op by op, every map was
# ~25 eager operations, each a program that a new process lowers and looks up in the compilation
# cache (~10-20 ms apiece on 2 cores, ~1 s of a second `jaxfil fit`). Same operations, so the
# same numbers.
@eqx.filter_jit
def _full_values(theta_free, problem: JointProblem, model: JointModel):
    """The full coordinate vector and the parameter values (SI) at the free coordinates."""
    full = full_theta(theta_free, problem, model)
    return full, problem.transform.to_value(full)


@jax.jit
def _component_value(transform, theta_full, j, t):
    """Value (SI) of component ``j`` with its coordinate set to ``t``, the others at
    ``theta_full``."""
    return transform.to_value(theta_full.at[j].set(t))[j]


@jax.jit
def _free_values_and_derivatives(transform, theta_full, free_index, t):
    """Values and d value / d theta of the free components at free coordinates ``t``."""
    full = theta_full.at[free_index].set(t)
    return transform.to_value(full)[free_index], transform.derivative(full)[free_index]


@eqx.filter_jit
def _field_inputs(values, problem: JointProblem, model: JointModel):
    """Per-field heights, A, M, field amplitudes, the viscosity and whether the drag law holds
    at each field's height, at the full value vector ``values``."""
    h, a_mod, m_mag, field, eta, *_ = _unpack(values, model)
    return h, a_mod, m_mag, field, eta, jaxfil.drag_law_valid(problem.length, problem.radius, h)


def prior_residuals(values, problem: JointProblem):
    """(n,) residuals of the Gaussian priors on ln(value); 0 where there is none."""
    w = problem.prior_weight
    log_value = jnp.log(jnp.where(w > 0, values, 1.0))
    return jnp.where(w > 0, w * (log_value - problem.prior_mean), 0.0)


def joint_residuals(theta_free, args):
    """Normalised residuals (model - data) / sigma, flattened (K P 2,), then the (K,) phase-lag
    residuals (:func:`phase_lag_residuals`), then the (K M,) shape residuals (signed distance of
    each measured centre-line point to the model's centre line over its standard error,
    :mod:`inverse._shape_data`; 0 where none), then the (n,) prior residuals
    (:func:`prior_residuals`); and ``{"ok": (K,) success per field, "model": (K, P, 2) model
    velocities, "phase_lag": (K,) model phase lags (rad), "shape_distance": (K, M) signed
    distances (m)}``."""
    problem, model = args
    values = problem.transform.to_value(full_theta(theta_free, problem, model))
    u, ok, lags, r_shape, distance = _model_evaluate(values, problem, model)
    r = jnp.where(problem.mask, (u - problem.values) / problem.sigma, 0.0)
    r_lag = phase_lag_residuals(lags, values, problem, model)
    return jnp.concatenate([r.reshape(-1), r_lag, r_shape.reshape(-1),
                            prior_residuals(values, problem)]), \
        {"ok": ok, "model": u, "phase_lag": lags, "shape_distance": distance}


def joint_loss(theta_free, problem: JointProblem, model: JointModel, loss="linear", f_scale=1.0):
    """The scalar objective 0.5 * sum rho(r^2) (what the optax path minimises)."""
    r, _ = joint_residuals(theta_free, (problem, model))
    return 0.5 * jnp.sum(_lsq.rho(r**2, loss, f_scale))


def _fit_core(theta0, problem: JointProblem, model: JointModel, options: SolveOptions):
    return _lsq.solve(joint_residuals, theta0, (problem, model), method=options.method,
                      loss=options.loss, f_scale=options.f_scale, max_steps=options.max_steps,
                      rtol=options.rtol, atol=options.atol, tol=options.tol,
                      learning_rate=options.learning_rate)


# Exported (jax.export) next to the persistent compilation cache when it is enabled: a second
# process deserialises the traced program instead of tracing the LM loop and the model again.
@exported_jit("fit_core", **module_builtin(_lsq.SolverOutcome))
def fit_core(theta0, problem: JointProblem, model: JointModel, options: SolveOptions):
    """Pure per-item core of :func:`fit`: optimise from ``theta0`` (free coordinates).

    A pure function of arrays (``theta0``, ``problem``) and static configuration (``model``,
    ``options``): ``jax.vmap(fit_core, in_axes=(0, 0, None, None))`` fits a batch of experiments.

    **Returns:** an :class:`inverse._lsq.SolverOutcome`: final coordinates, status, and at the
    final point the residuals, their forward-mode Jacobian (through the implicit steady-state
    solve) and ``aux`` = ``{"ok": (K,), "model": (K, P, 2), "phase_lag": (K,),
    "shape_distance": (K, M)}``.
    """
    return _fit_core(theta0, problem, model, options)


def _as_list(avgs):
    if isinstance(avgs, piv.VectorField):
        return [avgs]
    avgs = list(avgs)
    if not avgs:
        raise ValueError("avgs is empty: give at least one averaged field")
    return avgs


def _physical_bounds(radius):
    """Physical bounds of every parameter; ``radius`` a scalar or (K,), one per field."""
    return {"height": (radius, np.inf), "bending_modulus": (0.0, np.inf),
            "magnetization": (0.0, np.inf), "field": (0.0, np.inf), "viscosity": (0.0, np.inf),
            "angle_offset": (-np.inf, np.inf), "centre_offset": (-np.inf, np.inf)}


def _on_device(x):
    """``jnp.asarray(x)`` without an eager program: jax stages a numpy array through one compiled
    per shape (``lax.stage``), which a new process lowers and looks up in the cache."""
    if not isinstance(x, (bool, int, float, np.ndarray, np.generic, jax.Array)):
        x = np.asarray(x)  # a list; a Python scalar stays weakly typed, as jnp.asarray keeps it
    return jax.device_put(x)


def _transform(spec: ParameterSpec, initial: dict, bounds: dict, lengths) -> Transform:
    """The coordinate map; ``bounds[name]`` are scalars or arrays of the parameter's shape (the
    height's lower bound is each field's filament radius); ``lengths`` (K,) scale the offsets."""
    kinds, lows, highs, refs, scales = [], [], [], [], []
    for name, shape, size in zip(spec.names, spec.shapes, spec.sizes):
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), shape).reshape(-1)
                  for b in bounds[name])
        for lo_c, hi_c in zip(lo, hi):
            lo_f, hi_f = np.isfinite(lo_c), np.isfinite(hi_c)
            kinds.append(KIND_BOTH if lo_f and hi_f else KIND_LOWER if lo_f else
                         KIND_UPPER if hi_f else KIND_NONE)
        scale = (np.repeat(np.asarray(lengths, dtype=float), 2) if name == "centre_offset"
                 else np.ones(size))
        lows += list(lo)
        highs += list(hi)
        refs += list(np.asarray(initial[name], dtype=float).reshape(-1))
        scales += list(scale)
    return Transform(_on_device(np.asarray(kinds)), _on_device(np.asarray(lows, dtype=float)),
                     _on_device(np.asarray(highs, dtype=float)),
                     _on_device(np.asarray(refs, dtype=float)),
                     _on_device(np.asarray(scales, dtype=float)))


def _initial_heights(fields, frequencies, lengths, radii, lines):
    from ._height import fit_height

    heights, notes = [], []
    for f, freq, length, radius in zip(fields, frequencies, lengths, radii):
        try:
            res = fit_height(f, length, radius, 2 * np.pi * freq, lines=lines)
            h = res.params["height"]
            if not np.isfinite(h):
                # Only a lower bound is known: start well above the wall, never below the bound.
                h = max(res.lower_bound if res.lower_bound is not None else 0.0, 0.5 * length)
                notes.append(f"{freq:g} Hz: rod fit unbounded, started at {h:.3g} m")
        except ValueError as err:
            h = radius + 0.5 * length
            notes.append(f"{freq:g} Hz: rod fit impossible ({err}); started at {h:.3g} m")
        heights.append(max(float(h), radius * 1.05))
    return np.asarray(heights), notes


def _parse_free(free):
    free = (free,) if isinstance(free, str) else tuple(free)
    unknown = [n for n in free if n not in PARAMETERS]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} in free; choose from {PARAMETERS}")
    if not free:
        raise ValueError("free is empty: nothing to fit")
    return tuple(n for n in PARAMETERS if n in free)


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A joint fit ready to run: ``fit_core(theta0, problem, model, options)``.

    Built by :func:`prepare` (validation, data extraction, initial heights, coordinates). The
    arrays are `theta0` and the pytree `problem`; `model` and `options` are static. The
    host-side fields (`spec`, `datas`, `fields`, `frequencies`, `notes`) are what :func:`fit`
    needs afterwards to assemble the result.
    """

    theta0: jax.Array
    problem: JointProblem
    model: JointModel
    options: SolveOptions
    spec: ParameterSpec
    datas: tuple
    fields: tuple
    frequencies: tuple
    notes: tuple
    priors: dict = dataclasses.field(default_factory=dict)


_POSITIVE = ("height", "bending_modulus", "magnetization", "field", "viscosity")


def _prior_arrays(priors, spec: ParameterSpec):
    """Validated priors ``{name: (value, relative_sd)}`` as full-vector arrays (ln mean, 1/sd)."""
    mean, weight, used = np.zeros(spec.size), np.zeros(spec.size), {}
    for name, prior in (priors or {}).items():
        if name not in PARAMETERS:
            raise ValueError(f"priors: unknown parameter {name!r}; choose from {PARAMETERS}")
        if name not in spec.free:
            raise ValueError(f"priors: {name!r} is not free (it is held at its initial value); "
                             f"add it to free or drop its prior")
        if name not in _POSITIVE:
            raise ValueError(f"priors: {name!r} is not a positive parameter; priors are "
                             f"Gaussian on the log of one of {_POSITIVE}")
        try:
            value, rel_sd = prior
        except (TypeError, ValueError):
            raise ValueError(f"priors[{name!r}] must be a pair (value, relative_sd), "
                             f"got {prior!r}") from None
        shape = spec.shapes[spec.names.index(name)]
        value = np.asarray(value, dtype=float)
        rel_sd = np.asarray(rel_sd, dtype=float)
        try:
            value = np.broadcast_to(value, shape).copy()
            rel_sd = np.broadcast_to(rel_sd, shape).copy()
        except ValueError:
            raise ValueError(f"priors[{name!r}]: value and relative_sd must be scalars or have "
                             f"shape {shape}") from None
        if not np.all(np.isfinite(value) & (value > 0)):
            raise ValueError(f"priors[{name!r}]: the value must be positive and finite (SI), "
                             f"got {value}")
        if not np.all(np.isfinite(rel_sd) & (rel_sd > 0)):
            raise ValueError(f"priors[{name!r}]: relative_sd must be positive and finite (e.g. "
                             f"0.1 for 10 %), got {rel_sd}")
        sl = spec.slice(name)
        mean[sl], weight[sl] = np.log(value).ravel(), 1.0 / rel_sd.ravel()
        used[name] = (value if value.ndim else float(value), rel_sd if rel_sd.ndim
                      else float(rel_sd))
    return mean, weight, used


def _filaments(fil, k: int):
    """One :class:`jaxfil.Filament` per field, the distinct ones (equal filaments count as one),
    and which of them each field shows."""
    if isinstance(fil, jaxfil.Filament):
        fils = [fil] * k
    elif isinstance(fil, (list, tuple)):
        fils = list(fil)
        if len(fils) != k:
            raise ValueError(f"fil has {len(fils)} filaments for {k} averaged fields (avgs): "
                             "give one jaxfil.Filament, or one per averaged field")
        for i, f in enumerate(fils):
            if not isinstance(f, jaxfil.Filament):
                raise ValueError(f"fil[{i}] must be a jaxfil.Filament, got {type(f).__name__}")
    else:
        raise ValueError(f"fil must be a jaxfil.Filament or a list of them, got "
                         f"{type(fil).__name__}")
    keys = [(float(f.length), float(f.radius), float(f.bending_modulus),
             float(f.magnetization), int(f.n_segments)) for f in fils]
    distinct = list(dict.fromkeys(keys))
    return fils, [fils[keys.index(key)] for key in distinct], tuple(distinct.index(key)
                                                                    for key in keys)


def _per_field(value, k: int, name: str, unit: str):
    """``value`` as a scalar, or as (K,) when given one per averaged field; ValueError naming
    ``name`` for another length."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return float(arr)
    arr = arr.reshape(-1)
    if arr.shape != (k,):
        raise ValueError(f"{name} has {arr.size} entries for {k} averaged fields (avgs): give "
                         f"one value ({unit}) or one per averaged field")
    return arr


def _phase_lag_arrays(phase_lags, k: int):
    """(K,) measured lags (rad), standard errors (1 where none) and mask from ``phase_lags``:
    None, or one ``(value, stderr)`` (or a :class:`piv.PhaseLag`, or None) per averaged field."""
    lag, sigma, mask = np.zeros(k), np.ones(k), np.zeros(k, dtype=bool)
    if phase_lags is None:
        return lag, sigma, mask
    items = [phase_lags] if isinstance(phase_lags, piv.PhaseLag) else list(phase_lags)
    if len(items) != k:
        raise ValueError(f"phase_lags has {len(items)} entries for {k} averaged fields (avgs): "
                         "give one (value, stderr) in rad, or None, per averaged field")
    for i, item in enumerate(items):
        if item is None:
            continue
        try:
            value, se = (item.value, item.stderr) if isinstance(item, piv.PhaseLag) else item
            value, se = float(value), float(se)
        except (TypeError, ValueError):
            raise ValueError(f"phase_lags[{i}] must be (value, stderr) in rad or None, got "
                             f"{item!r}") from None
        if not (np.isfinite(value) and abs(value) < 0.5 * np.pi):
            raise ValueError(f"phase_lags[{i}]: the lag must be finite and within (-pi/2, pi/2) "
                             f"rad (a steadily rotating filament), got {value}")
        if not (np.isfinite(se) and se > 0):
            raise ValueError(f"phase_lags[{i}]: the standard error must be positive and finite "
                             f"(rad), got {se}")
        lag[i], sigma[i], mask[i] = value, se, True
    return lag, sigma, mask


def prepare(avgs, fil, field=3.44e-3, frequencies=(1.0,), viscosity=1e-3, *, free=DEFAULT_FREE,
            initial=None, bounds=None, priors=None, focal_plane=None, depth_of_correlation=None,
            depth_order: int = 5, window=None, averaging_radius=None, window_order: int = 3,
            components=(0, 1), method: str = "lm", loss: str = "linear",
            f_scale: float = 1.0, max_steps: int | None = None, vectorize: bool = False,
            height_lines=(-0.25, 0.25), share=SHARED, phase_lags=None,
            shapes=None) -> Prepared:
    """Validate the input of :func:`fit` and build the arrays of its per-item core.

    Same arguments as :func:`fit` (those that define the problem). Raises ``ValueError`` for bad
    input. Experiments prepared with the same grid shapes, number of fields, filament
    discretisations, parameter layout, free set and options share one compiled
    :func:`fit_core` and can be stacked and vmapped.
    """
    fields = _as_list(avgs)
    for i, f in enumerate(fields):
        check_field(f, f"avgs[{i}]")
    k = len(fields)
    freqs = np.atleast_1d(np.asarray(frequencies, dtype=float))
    if freqs.shape != (k,):
        raise ValueError(f"frequencies must have one entry per field ({k}), got {freqs.shape}")
    if not np.all(np.isfinite(freqs)) or np.any(freqs == 0):
        raise ValueError(f"frequencies must be finite and non-zero, got {freqs}")
    fils, distinct, filament_of = _filaments(fil, k)
    field = _per_field(field, k, "field", "T")
    # (`shapes` is reused below for the parameter layout)
    shape_points, shape_sigma, shape_mask, _ = shape_arrays(shapes, k)
    share = (share,) if isinstance(share, str) else tuple(share)
    if any(n not in SHARED for n in share):
        raise ValueError(f"share must name parameters among {SHARED}, got {share}")
    _lsq.check_method(method)
    _lsq.check_loss(loss, f_scale)
    free = _parse_free(free)
    lengths = np.asarray([float(f.length) for f in fils])
    radii = np.asarray([float(f.radius) for f in fils])
    names, shapes = _layout(k, len(distinct), share, np.ndim(field) == 1)

    datas = [field_data(f, components=components, what=f"avgs[{i}]")
             for i, f in enumerate(fields)]
    points, values, sigma, mask = stack_padded(datas)
    lag, lag_sigma, lag_mask = _phase_lag_arrays(phase_lags, k)

    phys = _physical_bounds(radii)
    bnds = dict(phys)
    for name, (lo, hi) in (bounds or {}).items():
        if name not in PARAMETERS:
            raise ValueError(f"unknown parameter {name!r} in bounds")
        plo, phi = phys[name]
        lo = plo if lo is None else float(lo)
        hi = phi if hi is None else float(hi)
        if np.any(lo < plo) or np.any(hi > phi) or not np.all(lo < hi):
            raise ValueError(f"bounds for {name} ({lo}, {hi}) must lie within the physical "
                             f"bounds ({np.max(plo)}, {phi}) and be increasing")
        bnds[name] = (lo, hi)

    per_filament = lambda attr: np.asarray([float(getattr(f, attr)) for f in distinct])  # noqa: E731
    init = {"bending_modulus": per_filament("bending_modulus"),
            "magnetization": per_filament("magnetization"), "field": field,
            "viscosity": viscosity, "angle_offset": np.zeros(k), "centre_offset": np.zeros((k, 2))}
    for name in share:  # a shared parameter starts at the first filament's value
        init[name] = init[name][0]
    user = dict(initial or {})
    unknown = [n for n in user if n not in PARAMETERS]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} in initial")
    init.update({n: v for n, v in user.items() if n != "height"})
    notes = []
    if "height" in user:
        init["height"] = np.broadcast_to(np.asarray(user["height"], dtype=float), (k,)).copy()
    else:
        init["height"], notes = _initial_heights(fields, freqs, lengths, radii, height_lines)
        lo, hi = bnds["height"]  # the rod fits know nothing of user bounds: start inside them
        init["height"] = np.clip(init["height"], lo + 0.05 * (np.minimum(hi, 2 * lo) - lo),
                                 hi - 0.05 * (hi - lo) if np.isfinite(hi) else np.inf)
    for name, shape in zip(names, shapes):
        v = np.asarray(init[name], dtype=float)
        try:
            init[name] = np.broadcast_to(v, shape).copy()
        except ValueError:
            raise ValueError(f"initial {name} must have shape {shape}, got {v.shape}") from None
        lo, hi = bnds[name]
        what = {"height": "the filament must stay above the wall, height > radius"}.get(
            name, "physical bounds")
        check_within_bounds(f"initial {name}", init[name], lo, hi, what)
    if focal_plane is None:
        focal = np.full(k, np.nan)
    else:
        focal = np.broadcast_to(np.asarray(focal_plane, dtype=float), (k,)).copy()
        if not np.all(np.isfinite(focal) & (focal > 0)):
            raise ValueError(f"focal_plane must be positive heights (m), got {focal_plane}")
    if depth_of_correlation is None:
        order, depth = 0, 0.0
    else:
        depth = float(depth_of_correlation)
        if not (np.isfinite(depth) and depth > 0):
            raise ValueError(f"depth_of_correlation must be a positive length (m), got {depth}")
        order = int(depth_order)
        if order < 1:
            raise ValueError(f"depth_order must be >= 1, got {depth_order}")
    side, w_order = check_window(window, averaging_radius, window_order, k)
    side = point_windows(side, window, w_order, datas)  # per node with the vectors' moments

    spec = ParameterSpec(names, shapes, tuple(UNITS[n] for n in names), free)
    transform = _transform(spec, init, bnds, lengths)
    free_index = tuple(int(i) for i in spec.free_index)
    prior_mean, prior_weight, used_priors = _prior_arrays(priors, spec)
    if set(share) == set(SHARED):  # nothing per filament: one compiled program for any list
        filament_of = (0,) * k
    near_rules = {uses_closed_form_near(f.radius, f.length, f.n_segments) for f in fils}
    model = JointModel(tuple(int(f.n_segments) for f in fils), free_index, k, order,
                       bool(vectorize), w_order, tuple(shapes), filament_of,
                       near_rules.pop() if len(near_rules) == 1 else None)
    d = _on_device
    problem = JointProblem(
        d(points), d(values), d(sigma), d(mask), d(freqs), d(focal), d(depth), d(lengths),
        d(radii), d(np.zeros(spec.size)), transform, d(side), d(prior_mean), d(prior_weight),
        d(np.zeros(spec.size, dtype=bool)), d(lag), d(lag_sigma), d(lag_mask), d(shape_points),
        d(shape_sigma), d(shape_mask))
    options = SolveOptions(method, loss, float(f_scale), max_steps)
    theta0 = d(np.zeros(len(free_index)))
    return Prepared(theta0, problem, model, options, spec, tuple(datas), tuple(fields),
                    tuple(float(f) for f in freqs), tuple(notes), used_priors)


def fit(avgs, fil, field=3.44e-3, frequencies=(1.0,), viscosity=1e-3, *, free=DEFAULT_FREE,
        initial=None, bounds=None, priors=None, frames=None, covariance=None,
        focal_plane=None, depth_of_correlation=None,
        depth_order: int = 5, window=None, averaging_radius=None, window_order: int = 3,
        components=(0, 1), method: str = "lm", loss: str = "linear",
        f_scale: float = 1.0, max_steps: int | None = None, absolute_sigma: bool = False,
        confidence: float = 0.95, profile=None, vectorize: bool = False,
        height_lines=(-0.25, 0.25), identifiability_threshold: float = 1.0,
        undetermined: str = "hold", profile_span: float = 6.0,
        profile_step: float = 1.5, share=SHARED, phase_lags=None, shapes=None) -> FitResult:
    """Fit per-field heights and shared bending modulus and magnetisation to averaged fields.

    Each averaged field is one condition: a filament (``fil``), a field amplitude (``field``) and
    a frequency. A and M are shared by all conditions (the same beads), heights are one per
    condition; conditions at several amplitudes, or of several filaments, separate A from M,
    which one flow field alone hardly does (README, "Determining A and M").

    **Arguments:**
    - `avgs`: one :class:`piv.VectorField` per condition (metres, co-rotating frame: centre of
      rotation at the origin, filament's mid-part along +x), with ``stderr`` as weights.
    - `fil`: a :class:`jaxfil.Filament`, or a list of one per averaged field (lengths, radii and
      ``n_segments`` may differ; equal filaments count as one): lengths and radii are fixed,
      bending modulus and magnetisation are the initial values (of a shared one: the first
      filament's), ``n_segments`` the discretisation. Fields are evaluated in one vmapped
      program per distinct ``n_segments``.
    - `field`: mu0 H (T), one value for all fields (then one parameter ``field``) or one per
      averaged field (then ``field`` has shape (K,)); `frequencies`: one per field (Hz,
      counter-clockwise positive); `viscosity`: eta (Pa s). Initial values when free.
    - `share`: which of ``"bending_modulus"``, ``"magnetization"`` are one for all filaments
      (default both); one left out gets one value per distinct filament (shape (F,), in the order
      the filaments first appear in `fil`).
    - `phase_lags`: None, or per averaged field ``(value, stderr)`` in rad (or a
      :class:`piv.PhaseLag`, or None where not measured): the measured angle by which the field
      leads the filament's mid-part (:func:`piv.phase_lag`, counter-clockwise positive seen from
      +z, the convention of :attr:`jaxfil.SteadyState.phase_lag`). Each adds the residual
      ``(model lag + angle_offset - value) / stderr`` (mod a half turn); ``angle_offset`` enters
      because the measured lag refers to the filament axis of the frame angles the average was
      aligned with. Its standard error is taken at face value, like a prior's (not scaled by the
      residual variance of the flow, not in the frames' score covariance).
    - `shapes`: None, or per averaged field the measured co-rotating centre line: a
      :class:`piv.CorotatingShape` in metres (``piv.corotating_shape(..., out_unit="m")``, the
      average stage's ``shape``), a pair ``(points (M, 2) m, stderr (M,) or (M, 2) m)`` in the
      co-rotating frame, or None. Each point adds the residual (signed distance to the model's
      centre line, the steady state's nodes turned by ``angle_offset`` and shifted by
      ``centre_offset`` like the flow) / (its standard error along the line's normal),
      :mod:`inverse._shape_data`. Away from the ends the shape, like the flow, depends on A and
      M nearly only through ``zeta_perp omega L^2 / (mu0 M H)``, but its ends bend over the
      elastic length ``sqrt(A / (mu0 M H))``, which the shape resolves far better than the flow
      does: it separates A from M (tests/test_inverse_shape.py). Its standard errors are
      taken at face value like the phase lag's (not scaled by the flow's residual variance; in
      ``covariance="frames"`` added to the frames' flow score covariance as independent
      measurements); the points are treated as independent, so give points no closer than the
      centre line's correlation length (a bead diameter for ``piv.centreline``'s spline), or
      the information is overstated. ``result.context["shape"]`` holds the residuals and their
      chi-square; the message says shape data were used.
    - `free`: names of the parameters to fit, from ``"height"`` (one per field),
      ``"bending_modulus"``, ``"magnetization"``, ``"field"``, ``"viscosity"``,
      ``"angle_offset"`` (rad, one per field), ``"centre_offset"`` (m, (x, y) per field).
      The others are held at their initial values.
    - `initial`: ``{name: value}`` overriding initial values; heights default to
      :func:`inverse.fit_height` of each field, offsets to 0.
    - `bounds`: ``{name: (lower, upper)}`` within the physical ones (height > radius, moduli > 0).
    - `priors`: ``{name: (value, relative_sd)}``: a Gaussian prior on ``ln(name)`` with mean
      ``ln(value)`` and standard deviation `relative_sd` (0.1 for a 10 % prior) for a free
      positive parameter (height, bending_modulus, magnetization, field, viscosity; value and sd
      scalars or one per field). The estimate is then the MAP one and the covariance includes
      the prior; ``result.priors`` lists them.
    - `frames`: the per-frame stacks of the averaged fields, one per field, from
      ``piv.corotating_average(..., per_frame=True)`` converted like the averages: the standard
      errors are then correlation-aware (``covariance="frames"``, :mod:`inverse._covariance`).
    - `covariance`: ``"independent"`` (every averaged vector an independent measurement with
      its ``stderr``, scaled by the residual variance unless `absolute_sigma`; the default
      without `frames`) or ``"frames"`` (the sandwich covariance with the score covariance
      measured from the frames; the default with them). ``result.covariance_method`` says which.
    - `focal_plane`: height(s) of the measurement plane (m); default the filament's plane z = h.
    - `depth_of_correlation`: standard deviation (m) of a Gaussian weight in z around the focal
      plane over which the model velocity is averaged (µPIV does not measure a single plane);
      `depth_order` Gauss-Hermite nodes, those below the wall dropped and the weights of the
      others renormalised (a crude truncation: keep the focal plane a few sd above the wall).
    - `window`: side (m) of the PIV interrogation window (the last pass's), one or one per
      field: the model velocity at a data point is then its mean over a square centred there
      (a PIV vector is the mean over its window, and the flow varies within a window close to
      the filament), by a `window_order` x `window_order` Gauss-Legendre rule. None: the model
      is sampled at the points.
    - `averaging_radius`: radius (m) of the disk over which the co-rotating average pooled the
      vectors (``piv.corotating_average``'s ``radius`` times the pixel size), one or one per
      field; averaged over as well. The square's side is ``sqrt(window**2 +
      3 averaging_radius**2)``, which has the second moment of the window convolved with the
      disk (see :mod:`inverse._window`). When the fields carry ``centroid`` and ``spread``
      (``piv.corotating_average`` returns them) the data points are the centroids and the
      measured moments of the node's vectors take the disk's place.
    - `window_order`: Gauss-Legendre nodes per side (the cost of the model grows as its square).
      On the demo's full fields (15.6 um window, 5.85 um disk, nodes >= 23 um from the
      filament) the rules differ from a 10 x 10 one by, in standard errors rms (max): order 1
      (the point) 0.16 (1.4), 2: 0.009 (0.08), 3: 0.0002 (0.003).
    - `components`: velocity components fitted (0 = u, 1 = v).
    - `method`: ``"lm"`` (Levenberg-Marquardt), ``"lbfgs"`` or ``"adam"`` (optax, scalar loss).
    - `loss`, `f_scale`: ``"linear"``, ``"huber"`` or ``"cauchy"`` with scale f_scale (in standard
      errors) against outliers.
    - `max_steps`: iteration limit (default 100 for LM, 500 otherwise).
    - `absolute_sigma`: take the standard errors at face value instead of scaling the covariance by
      the residual variance (``NonlinearModelFit``'s default).
    - `confidence`: level of the intervals.
    - `profile`: a tuple of parameter names (e.g. ``("height",)``): each determined component
      of them gets its profile-likelihood interval at `confidence` in ``result.profile_ci[name]``
      (a pair for a scalar parameter, one pair per component for a per-field one; None on an
      open side), walked by held fits that re-fit the other free components (held ones stay
      held) on the fit's compiled program, from the Wald ends by a secant search on the signed
      root (about two fits a side where the profile is near quadratic), its chi-square scaled
      by the component's own independent / correlation-aware variance ratio (exactly the Wald
      interval for a linear-Gaussian model). ``result.ci`` then holds the profile interval,
      ``result.stderr`` and ``result.table.ci_lower`` / ``ci_upper`` stay Wald's, the table's
      ``profile_lower`` / ``profile_upper`` show the profile's next to them; the walked points
      are in ``result.profiles``. Use it where the model is not linear over the interval (the
      1 Hz height 0.8 µm above the wall: Wald's 95 % interval covered 0.80 over 41 seeds, the
      profile's 0.95; README "Uncertainties of the fits"). An unknown or fixed name is an
      error. Or: one component (e.g. ``"magnetization"``, ``"height[0]"``) whose profile on a
      grid to compute (``result.profile``), or a dict of :func:`profile_likelihood` arguments
      with ``name``.
    - `vectorize`: vmap the model over the fields (True) or evaluate them one after another
      (False, the default, ``lax.map``: the model traced once; for 1, 3, 5 Hz at N = 80 it
      compiled in 0.81x the time and ran 2.1x faster per LM step, ``benchmarks/lm_choice.py``).
    - `height_lines`: lines x / L used by the initial height fits.
    - `identifiability_threshold`: sd along a Fisher eigen-direction above which it is reported
      as not determined (in the dimensionless fit coordinates).
    - `undetermined`: ``"hold"``: a component that dominates a direction without information
      (``result.determined[name]`` False) is held while the others are re-fitted, at the point
      of its profile likelihood with the smallest chi-square; its standard error is then inf
      and ``result.profile_ci`` gives its (possibly one-sided) profile-likelihood interval. The
      profile is walked from where the unconstrained fit ended in steps of `profile_step` in
      the fit coordinate (e.g. ln A), at most `profile_span` from the initial value, each side
      stopping one step past the interval's end, which one more fit then refines (typically
      5-9 fits). The others' standard errors and covariance are marginal over the held one
      (the conditional covariance plus the likelihood-weighted second moment of their re-fitted
      values along its profile, flat in its fit coordinate over the walked span), their
      intervals the union of their conditional intervals along its profile interval; neither
      is conditional on the held value (``result.context["marginal"]`` keeps the conditional
      SEs and the union's). ``"report"``: only say so (the earlier behaviour).

    **Returns:** a :class:`FitResult`. A failed inner solve never aborts the fit: the trial step
    is rejected; if the model cannot be evaluated at the initial values the result says so
    (``converged=False``) and the estimates are the initial values.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if undetermined not in ("hold", "report"):
        raise ValueError(f"undetermined must be 'hold' or 'report', got {undetermined!r}")
    prep = prepare(avgs, fil, field, frequencies, viscosity, free=free, initial=initial,
                   bounds=bounds, priors=priors, focal_plane=focal_plane,
                   depth_of_correlation=depth_of_correlation, depth_order=depth_order,
                   window=window, averaging_radius=averaging_radius, window_order=window_order,
                   components=components, method=method, loss=loss, f_scale=f_scale,
                   max_steps=max_steps, vectorize=vectorize, height_lines=height_lines,
                   share=share, phase_lags=phase_lags, shapes=shapes)
    frames = _check_covariance(covariance, frames, prep, loss)
    profiled = () if profile is None or isinstance(profile, (str, dict)) else _check_profiled(
        profile, prep.spec)
    common = dict(frames=frames, priors=prep.priors)
    args = (prep.model, prep.options, prep.spec, list(prep.datas), list(prep.fields),
            np.asarray(prep.frequencies), absolute_sigma, confidence, identifiability_threshold,
            list(prep.notes))
    out = fit_core(prep.theta0, prep.problem, prep.model, prep.options)
    result = _assemble(out, prep.problem, *args, **common)
    weak = weak_components(result.identifiability) if int(out.code) != 3 else []
    scale = _profile_scale(result, weak)
    problem, profile_ci, profiles, ridge, n_fits = prep.problem, {}, {}, None, 0
    if undetermined == "hold" and weak:
        problem, out, profile_ci, profiles, ridge, n_fits = _hold_weak(
            out, prep, weak, float(profile_span), float(profile_step), confidence,
            absolute_sigma, scale)
        result = _assemble(out, problem, *args, identifiability=result.identifiability,
                           held=weak, profile_ci=profile_ci, ridge=ridge, **common)
    # A fit that ends where the steady state stops existing (M at step-out) has no Gaussian
    # standard error there: M is bounded by its own profile, the step-out limit below.
    bound = None if undetermined != "hold" or int(out.code) == 3 else _step_out_bound(
        out, problem, prep, tuple(weak), float(profile_span), confidence, absolute_sigma,
        scale)
    gaussian = {}
    if bound is not None:
        # what a Gaussian reading would have said there (for comparison; the result's is inf)
        gaussian = {result.names[j]: (float(result.table.estimate[j]),
                                      float(result.table.stderr[j])) for j in bound[2]}
        problem, out, at_step_out, m_ci, m_profiles, m_ridge, _ = bound
        profile_ci, profiles = {**profile_ci, **m_ci}, {**profiles, **m_profiles}
        ridge = _join_ridges(ridge, m_ridge)
        result = _assemble(out, problem, *args, identifiability=result.identifiability,
                           held=tuple(sorted(set(weak) | set(at_step_out))),
                           profile_ci=profile_ci, ridge=ridge, at_step_out=at_step_out,
                           **common)
    if profiles:
        result = _replace(result, profiles=profiles)
    if weak and undetermined == "hold":
        result.context["profile_fits"] = n_fits  # the held components' profile walks
    result.context["at_step_out"] = () if bound is None else tuple(
        result.names[j] for j in bound[2])
    result.context["step_out_fits"] = 0 if bound is None else bound[-1]  # M's profile walk
    result.context["at_step_out_gaussian"] = gaussian
    result.context["profile_scale"] = scale
    if profiled:
        result = _profile_determined(result, profiled, confidence, absolute_sigma, scale)
    elif isinstance(profile, (str, dict)):
        kwargs = {"name": profile} if isinstance(profile, str) else dict(profile)
        pr = profile_likelihood(result, **kwargs)
        result = _replace(result, profile=pr)
    return result


def _check_covariance(covariance, frames, prep: Prepared, loss: str):
    """The validated per-frame stacks (one per field) for ``covariance="frames"``, else None."""
    if covariance is None:
        covariance = "independent" if frames is None else "frames"
    if covariance not in COVARIANCE_METHODS:
        raise ValueError(f"covariance must be one of {COVARIANCE_METHODS}, got {covariance!r}")
    if covariance == "independent":
        return None
    if frames is None:
        raise ValueError("covariance='frames' needs frames: the per-frame stacks of the averages "
                         "from piv.corotating_average(..., per_frame=True)")
    if loss != "linear":
        raise ValueError("covariance='frames' needs loss='linear' (the sandwich is that of "
                         "least squares)")
    frames = [frames] if isinstance(frames, piv.VectorField) else list(frames)
    if len(frames) != len(prep.fields):
        raise ValueError(f"frames must have one stack per averaged field ({len(prep.fields)}), "
                         f"got {len(frames)}")
    for i, (fr, avg) in enumerate(zip(frames, prep.fields)):
        check_frames(fr, avg, f"frames[{i}]")
    return frames


def weak_components(ident) -> list[int]:
    """Free components (positions in ``result.names``) that dominate an undetermined direction:
    the largest weight of each Fisher eigen-direction whose sd exceeds the threshold."""
    out = []
    for k in range(len(ident.sd)):
        if not ident.sd[k] <= ident.threshold:
            j = int(np.argmax(np.abs(ident.eigenvectors[:, k])))
            if j not in out:
                out.append(j)
    return sorted(out)


def _objective(residuals, options) -> float:
    """The minimised sum of rho(r^2) over data and prior rows."""
    r = np.asarray(residuals)
    return float(np.sum(np.asarray(_lsq.rho(r**2, options.loss, options.f_scale))))


def _held_fit(problem, model, options, full_j, t, starts):
    """Fit with full component ``full_j`` held at ``t`` (fit coordinate).

    Tries ``starts`` (free coordinates) in turn while the model cannot be evaluated at the start
    (code 3: e.g. a start past step-out once the held value changed), so one bad warm start does
    not lose the point.

    **Returns:** ``(outcome, problem with the component held, fits run)``.
    """
    fixed = jnp.asarray(problem.theta_fixed).at[full_j].set(t)
    hold = jnp.asarray(problem.hold).at[full_j].set(True)
    prob = eqx.tree_at(lambda p: (p.theta_fixed, p.hold), problem, (fixed, hold))
    out, tried = None, []
    for start in starts:
        start = np.asarray(start, dtype=float)
        if any(np.array_equal(start, s) for s in tried):
            continue
        tried.append(start)
        out = fit_core(jnp.asarray(start), prob, model, options)
        if int(out.code) != 3:
            break
    return out, prob, len(tried)


def _add_held_point(points, problem, model, options, full_j, t, starts) -> int:
    """:func:`_held_fit` at ``t``, stored as ``points[t] = (outcome, problem, objective)``
    (objective NaN where the model could not be evaluated); returns the fits run."""
    out, prob, n = _held_fit(problem, model, options, full_j, t, starts)
    points[float(t)] = (out, prob, _objective(out.residuals, options)
                        if int(out.code) != 3 else np.nan)
    return n


def _scan(problem, model, options, theta_start, full_j, thetas, centre):
    """Fits with component ``full_j`` held at each of ``thetas`` (fit coordinates), walking
    outward from ``centre`` on each side, each warm-started from the previous converged one
    (``theta_start`` where there is none or the model fails there).

    **Returns:** ``(outs, objective (n,), converged (n,))``."""
    thetas = np.asarray(thetas, dtype=float)
    outs = [None] * len(thetas)
    chi2 = np.full(len(thetas), np.nan)
    conv = np.zeros(len(thetas), dtype=bool)
    for side in (thetas >= centre, thetas < centre):
        start = np.asarray(theta_start)
        for idx in np.flatnonzero(side)[np.argsort(np.abs(thetas[side] - centre))]:
            out, prob, _ = _held_fit(problem, model, options, full_j, thetas[idx],
                                     [start, theta_start])
            outs[idx] = (out, prob)
            chi2[idx] = _objective(out.residuals, options) if int(out.code) != 3 else np.nan
            conv[idx] = bool(out.success)
            if conv[idx]:
                start = np.asarray(out.theta)
    return outs, chi2, conv


def _walk_profile(problem, model, options, theta_start, full_j, start, limits, step, chi2_stop,
                  slope, fallback, max_step=None):
    """Profile of full component ``full_j`` by held fits walking outward from ``start`` (fit
    coordinate, where the unconstrained fit ended) in steps of ``step`` on each side, until the
    objective exceeds its running minimum by ``chi2_stop`` (that point is kept: it brackets the
    crossing) or the side reaches ``limits``.

    The others move along the ridge of the weak direction, and left behind they can put the
    model past step-out. So each fit starts from the ridge's prediction: the linear
    extrapolation of the two previous fits on its side, else ``slope`` (the others' shift per
    unit of the held coordinate, from the unconstrained fit's Jacobian) from the previous one;
    then the previous one itself, ``theta_start`` and ``fallback``. Where the model cannot be
    evaluated from any of them the step is halved (down to ``step / 8``) before the side ends;
    where the objective rose by less than a quarter of ``chi2_stop`` over a step (a flat, open
    side) the next step is doubled (up to ``max_step``, default ``2 step``): a crossing it
    overshoots is still bracketed, and refined by the caller.

    **Returns:** ``(points, n_fits)``; points ``{t: (outcome, problem, objective)}``, objective
    NaN where the model could not be evaluated.
    """
    points, n_fits = {}, 0

    def add(t, starts):
        nonlocal n_fits
        out, prob, n = _held_fit(problem, model, options, full_j, t, starts)
        n_fits += n
        chi2 = _objective(out.residuals, options) if int(out.code) != 3 else np.nan
        points[float(t)] = (out, prob, chi2)
        return out, chi2

    add(start, [theta_start, fallback])
    for sign, limit in ((1.0, limits[1]), (-1.0, limits[0])):
        path = [(start, np.asarray(points[float(start)][0].theta))]
        t, h = start, step
        while sign * (limit - t) > 1e-9 * step:
            t_next = limit if sign * (limit - t) < 1.5 * h else t + sign * h
            (t1, x1) = path[-1]
            if len(path) >= 2:
                t0, x0 = path[-2]
                predicted = x1 + (x1 - x0) * (t_next - t1) / (t1 - t0)
            else:
                predicted = x1 + slope * (t_next - t1)
            out, chi2 = add(t_next, [predicted, x1, theta_start, fallback])
            if not np.isfinite(chi2):
                if h > step / 8:
                    del points[float(t_next)]
                    h /= 2
                    continue
                break  # the model does not exist there (e.g. past step-out): the side ends
            chi2_prev = points[float(t)][2]
            if bool(out.success):
                path.append((t_next, np.asarray(out.theta)))
            chi2_min = np.nanmin([p[2] for p in points.values()])
            if chi2 - chi2_min > chi2_stop:
                break
            if chi2 - chi2_prev < chi2_stop / 4:  # a flat stretch (an open side): longer steps
                h = min(2 * h, 2 * step if max_step is None else max_step)
            t = t_next
    return points, n_fits


def _signed_root_cross(delta_in, delta_out, q):
    """Fraction of the way from an inside point to an outside one where the profile crosses
    ``q``: linear in sqrt(delta), exact for a quadratic profile."""
    r_in, r_out = np.sqrt(max(delta_in, 0.0)), np.sqrt(max(delta_out, 0.0))
    return float(np.clip((np.sqrt(q) - r_in) / (r_out - r_in), 0.0, 1.0))


def _profile_scale(result, weak) -> float:
    """Factor on chi-square differences that makes a profile likelihood agree with the
    correlation-aware covariance: the median over the determined components of
    ``var_independent / var_frames`` (1 for the independent covariance). Correlated errors carry
    less information than the chi-square of independent ones says (cf. Chandler & Bate 2007)."""
    if result.frame_correlation is None:
        return 1.0
    se_ind = np.asarray(result.frame_correlation["stderr_independent"], dtype=float)
    se = np.asarray(result.table.stderr, dtype=float)
    keep = np.ones(len(se), dtype=bool)
    keep[list(weak)] = False
    keep &= np.isfinite(se) & np.isfinite(se_ind) & (se > 0)
    return float(np.median((se_ind[keep] / se[keep]) ** 2)) if keep.any() else 1.0


def _hold_weak(out, prep: Prepared, weak, span, step, confidence, absolute_sigma, scale):
    """Hold the undetermined components, each at the best point of its profile likelihood.

    Each profile is walked (:func:`_walk_profile`) from where the unconstrained fit ended,
    within +-`span` of the initial value (fit coordinates, e.g. ln A), in steps of `step`,
    stopping a side one point past the confidence threshold; the crossing on each closed side
    is then refined by one more fit at its signed-root interpolate.

    **Returns:** ``(problem, outcome, profile_ci, profiles, ridge, n_fits)``: the problem with
    them held, the fit of the others there, per held component ``(lower, upper)`` (SI, None on
    an open side) and its :class:`ProfileLikelihood`, the ridge ``(delta (n,), values (n, p),
    profiles)``: the re-fitted free values (SI) at the profile points inside the interval and at
    its ends, and per held component its whole walked profile (:class:`RidgeProfile`), for the
    others' marginal uncertainty (:func:`_marginal`), and the number of fits run.
    """
    problem, model, options = prep.problem, prep.model, prep.options
    free_index = np.asarray(model.free_index, dtype=int)
    names = prep.spec.component_names(free_only=True)
    tr = problem.transform
    n_data = int(np.asarray(problem.mask).sum())
    q = chi2_quantile_1(confidence)
    dof = max(n_data - (len(free_index) - len(weak)), 1)

    def residual_variance(outcome):
        if absolute_sigma:
            return 1.0
        r_all = np.asarray(outcome.residuals)
        z = r_all[:problem.mask.size] ** 2  # flow rows only (not shape, phase-lag, prior)
        return max(float(np.sum(np.asarray(_lsq.rho_prime(z, options.loss, options.f_scale))
                                * z)) / dof, 1e-300)

    def free_values(outcome, prob):
        return np.asarray(_full_values(outcome.theta, prob, model)[1])[free_index]

    # The walk starts where the unconstrained fit ended (on the weak direction's ridge: holding
    # the weak component anywhere else with the others left there can put the start past
    # step-out), within +-span of the initial values.
    theta = np.asarray(out.theta).copy()
    initial = np.asarray(problem.theta_fixed)[free_index]
    limits = {j: (initial[j] - span, initial[j] + span) for j in weak}
    starts = {j: float(np.clip(theta[j], *limits[j])) for j in weak}
    fixed = jnp.asarray(problem.theta_fixed).at[free_index[weak]].set(
        jnp.asarray([starts[j] for j in weak]))
    hold = jnp.asarray(problem.hold).at[free_index[weak]].set(True)
    problem = eqx.tree_at(lambda p: (p.theta_fixed, p.hold), problem, (fixed, hold))
    chi2_stop = q * residual_variance(out) / scale
    jac = np.asarray(out.jacobian)
    best, profile_ci, profiles = None, {}, {}
    ridge_delta, ridge_values, ridge_profiles, n_fits = [], [], [], 0
    for j in weak:
        full_j = int(free_index[j])
        # the others' shift along the ridge per unit of the held coordinate (regression of
        # their columns on its column of the unconstrained fit's Jacobian)
        others = [k for k in range(len(free_index)) if k not in weak]
        slope = np.zeros(len(free_index))
        if others:
            slope[others] = -np.linalg.lstsq(jac[:, others], jac[:, j], rcond=None)[0]
        points, n = _walk_profile(problem, model, options, theta, full_j, starts[j], limits[j],
                                  step, chi2_stop, slope, np.asarray(prep.theta0))
        n_fits += n

        def table():
            ts = np.asarray(sorted(points))
            chi2 = np.asarray([points[t][2] for t in ts])
            conv = np.asarray([bool(points[t][0].success) for t in ts])
            ok = conv & np.isfinite(chi2)
            if not ok.any():
                ok = np.isfinite(chi2)
            k_best = int(np.flatnonzero(ok)[np.argmin(chi2[ok])]) if ok.any() else 0
            s2 = residual_variance(points[ts[k_best]][0])
            delta = np.where(ok, scale * (chi2 - np.nanmin(np.where(ok, chi2, np.nan))) / s2,
                             np.nan)
            return ts, chi2, conv, ok, k_best, delta

        def brackets(ts, ok, k_best, delta):
            """(inside, outside) index pairs where the profile first crosses q on each side."""
            pairs = []
            for order in (np.arange(k_best, len(ts)), np.arange(k_best, -1, -1)):
                order = [k for k in order if ok[k]]
                for k_in, k_out in zip(order[:-1], order[1:]):
                    if delta[k_in] <= q < delta[k_out]:
                        pairs.append((k_in, k_out))
                        break
            return pairs

        ts, chi2, conv, ok, k_best, delta = table()
        for k_in, k_out in brackets(ts, ok, k_best, delta):  # refine each crossing: one fit
            t_c = ts[k_in] + _signed_root_cross(delta[k_in], delta[k_out], q) * (
                ts[k_out] - ts[k_in])
            if min(abs(t_c - ts[k_in]), abs(t_c - ts[k_out])) > 0.05 * step:
                n_fits += _add_held_point(points, problem, model, options, full_j, t_c,
                                          [points[ts[k_in]][0].theta, theta])
        ts, chi2, conv, ok, k_best, delta = table()
        best, problem = points[ts[k_best]][:2]
        theta = np.asarray(best.theta)
        ends = crossings(ts, delta, q, ts[k_best])
        ends = [float(_component_value(tr, problem.theta_fixed, full_j, t))
                if np.isfinite(t) else None for t in ends]
        if tr.kind[full_j] == KIND_UPPER:  # a decreasing map: the ends swap
            ends = ends[::-1]
        profile_ci[names[j]] = tuple(ends)
        # Where the held component may lie (inside its profile interval) the others take other
        # values: the re-fitted ones there, and at the interval's ends (interpolated), bound
        # their marginal uncertainty.
        values = {k: free_values(*points[ts[k]][:2]) for k in np.flatnonzero(ok)}
        for k in np.flatnonzero(ok & (delta <= q)):
            ridge_delta.append(float(delta[k]))
            ridge_values.append(values[k])
        for k_in, k_out in brackets(ts, ok, k_best, delta):
            f = _signed_root_cross(delta[k_in], delta[k_out], q)
            ridge_delta.append(q)
            ridge_values.append(values[k_in] + f * (values[k_out] - values[k_in]))
        # the whole walked profile, for the others' likelihood-weighted marginal: a side walked
        # past the threshold continues beyond its last point, a side that ended at the span
        # limit (an open side) ends there
        k_ok = np.flatnonzero(ok)
        if len(k_ok) >= 2:
            ridge_profiles.append(RidgeProfile(
                ts[k_ok], delta[k_ok], np.asarray([values[k] for k in k_ok]),
                bool(delta[k_ok[0]] > q), bool(delta[k_ok[-1]] > q)))
        held_values = np.asarray([float(_component_value(tr, problem.theta_fixed, full_j, t))
                                  for t in ts])
        fitted = np.asarray([values[k] if k in values else np.full(len(free_index), np.nan)
                             for k in range(len(ts))])
        profiles[names[j]] = ProfileLikelihood(
            names[j], held_values, chi2, delta, conv, q,
            tuple(-np.inf if e is None and i == 0 else np.inf if e is None else e
                  for i, e in enumerate(ends)), confidence, fitted)
    ridge = (np.asarray(ridge_delta), np.asarray(ridge_values), ridge_profiles)
    return problem, best, profile_ci, profiles, ridge, n_fits


def _check_profiled(profile, spec) -> tuple:
    """The parameter names of ``fit(..., profile=(names...))``, validated (known, free)."""
    names = tuple(profile)
    for name in names:
        if name not in PARAMETERS:
            raise ValueError(f"profile: unknown parameter {name!r}; choose from {PARAMETERS}")
        if name not in spec.free:
            raise ValueError(f"profile: {name!r} is fixed (not in free={spec.free}); only a "
                             "free parameter has a profile likelihood")
    return names


def _profile_determined(result, names, confidence, absolute_sigma, scale):
    """Profile-likelihood intervals of every determined component of the parameters ``names``.

    Each component is held at points found by :func:`inverse._stats.profile_interval` (a
    secant search on the signed root from the Wald ends) while the other free components are
    re-fitted (the held ones stay held), through ``problem.hold``: the fit's own compiled
    program. The profile is scaled like the held components' (``delta = c (chi2 - chi2_min) /
    s^2``, :func:`_profile_scale`), with the component's own ratio ``c = var_independent /
    var_frames`` (a held component has no variance of its own, hence their median there):
    for a linear-Gaussian model the interval is then exactly the Wald one of the
    correlation-aware covariance, whereas the median ratio would make it narrower or wider by
    the component's ratio to the median (0.82 x the Wald half-width for h in a 3 Hz test fit).
    A held component keeps the interval of its own profile walk.

    **Returns:** the result with ``profile_ci[name]`` (a ``(lower, upper)`` pair for a scalar
    parameter, a tuple of pairs, one per component, for a per-field one; None on an open side),
    ``ci`` and the table's ``profile_lower`` / ``profile_upper`` set from them, the walked
    profiles in ``profiles`` and ``context["profiled_fits"]``.
    """
    ctx = result.context
    problem, model, options = ctx["problem"], ctx["model"], ctx["options"]
    free_index = np.asarray(model.free_index, dtype=int)
    held = np.asarray(problem.hold)
    tr = problem.transform
    theta_full, theta_hat = np.asarray(ctx["theta_full"]), np.asarray(ctx["theta"])
    base = eqx.tree_at(lambda p: p.theta_fixed, problem, jnp.asarray(theta_full))
    q = chi2_quantile_1(confidence)
    s2 = 1.0 if absolute_sigma else float(result.residual_variance)
    se_independent = None if result.frame_correlation is None else np.asarray(
        result.frame_correlation["stderr_independent"], dtype=float)
    cov_theta = np.asarray(ctx["covariance_theta"])
    lower_si = np.asarray(tr.lower)[free_index]
    upper_si = np.asarray(tr.upper)[free_index]
    table = result.table
    p_lo = np.full(len(result.names), np.nan) if table.profile_lower is None else np.array(
        table.profile_lower, dtype=float)
    p_hi = np.full(len(result.names), np.nan) if table.profile_upper is None else np.array(
        table.profile_upper, dtype=float)
    for j, comp in enumerate(result.names):  # the held components' own profiles
        if comp in result.profile_ci:
            lo, hi = result.profile_ci[comp]
            p_lo[j] = -np.inf if lo is None else lo
            p_hi[j] = np.inf if hi is None else hi
    profile_ci, profiles = dict(result.profile_ci), dict(result.profiles)
    ci = {n: tuple(np.array(e, dtype=float) if np.ndim(e) else float(e) for e in v)
          for n, v in result.ci.items()}
    n_fits, scales = 0, {}
    for name in names:
        pairs = []
        for k, j in enumerate(i for i, c in enumerate(result.names)
                              if c.split("[")[0] == name):
            comp, full_j = result.names[j], int(free_index[j])
            if held[full_j]:
                pairs.append(result.profile_ci.get(comp, (None, None)))
                continue
            t_hat = float(theta_full[full_j])
            path = {1.0: [(t_hat, theta_hat)], -1.0: [(t_hat, theta_hat)]}
            records = {}

            def objective(t, full_j=full_j, t_hat=t_hat, path=path, records=records):
                nonlocal n_fits
                trail = path[1.0 if t > t_hat else -1.0]
                (t1, x1) = trail[-1]
                starts = [x1, theta_hat]
                if len(trail) >= 2:  # the others' linear extrapolation along the profile
                    t0, x0 = trail[-2]
                    starts.insert(0, x1 + (x1 - x0) * (t - t1) / (t1 - t0))
                n_fits += _add_held_point(records, base, model, options, full_j, t, starts)
                out, _, value = records[float(t)]
                if bool(out.success) and np.isfinite(value):
                    trail.append((t, np.asarray(out.theta)))
                return value

            sd = float(np.sqrt(max(cov_theta[j, j], 0.0)))
            if not (np.isfinite(sd) and sd > 0):
                pairs.append((None, None))
                continue
            c = scale
            if se_independent is not None:  # the component's own independent / frames ratio
                own = (se_independent[j] / float(table.stderr[j])) ** 2
                c = own if np.isfinite(own) and own > 0 else scale
            scales[comp] = c
            lo_t, hi_t, points = profile_interval(objective, t_hat, float(ctx["objective"]),
                                                  np.sqrt(q) * sd, q * s2 / c)

            def to_value(t, full_j=full_j):
                return float(_component_value(tr, theta_full, full_j, t))

            ends = [to_value(t) if np.isfinite(t) else None for t in (lo_t, hi_t)]
            if tr.kind[full_j] == KIND_UPPER:  # a decreasing map: the ends swap
                ends = ends[::-1]
            pairs.append(tuple(ends))
            p_lo[j] = -np.inf if ends[0] is None else ends[0]
            p_hi[j] = np.inf if ends[1] is None else ends[1]
            ts = np.asarray(sorted(points))
            chi2 = np.asarray([points[t] for t in ts])
            conv = np.asarray([t == t_hat or (t in records and bool(records[t][0].success))
                               for t in ts])
            delta = c * (chi2 - np.nanmin(chi2)) / s2
            fitted = np.asarray([
                np.asarray(_full_values(records[t][0].theta, records[t][1], model)[1])[
                    free_index] if t in records and np.isfinite(records[t][2]) else
                np.asarray(_full_values(theta_hat, base, model)[1])[free_index] if t == t_hat
                else np.full(len(free_index), np.nan) for t in ts])
            profiles[comp] = ProfileLikelihood(
                comp, np.asarray([to_value(t) for t in ts]), chi2, delta, conv, q,
                (-np.inf if ends[0] is None else ends[0], np.inf if ends[1] is None else ends[1]),
                confidence, fitted)
            # the result's interval: the profile's (an open side ends at the fit's bound)
            lo_c, hi_c = ci[name]
            lo_v = lower_si[j] if ends[0] is None else ends[0]
            hi_v = upper_si[j] if ends[1] is None else ends[1]
            if np.ndim(lo_c):
                lo_c.reshape(-1)[k], hi_c.reshape(-1)[k] = lo_v, hi_v
            else:
                ci[name] = (lo_v, hi_v)
        per_field = dict(zip(ctx["spec"].names, ctx["spec"].shapes))[name] != ()
        profile_ci[name] = tuple(pairs) if per_field else pairs[0]
    table = dataclasses.replace(table, profile_lower=p_lo, profile_upper=p_hi)
    context = dict(ctx, profiled_fits=n_fits, profiled=tuple(names), profiled_scale=scales)
    return _replace(result, ci=ci, table=table, profile_ci=profile_ci, profiles=profiles,
                    context=context)


# Relative decrease of M below which a fit counts as ending at step-out: where the steady state
# no longer exists at (1 - this) M the fit stopped at the existence boundary (LM rejects the
# steps past it), where the state's shape changes like sqrt(M - M_c) (a saddle-node): the
# Jacobian diverges there and a Gaussian standard error means nothing.
STEP_OUT_MARGIN = 0.01
# Walk of M's own profile from the step-out limit (steps in ln M): the interval spans ~1 in
# ln M in the image-level seeds (0.39 to ~1.2 x the truth), so ~5 fits.
STEP_OUT_PROFILE_STEP = 0.25


def _states_exist(problem, model, values) -> bool:
    """Whether every field's steady state exists at the full value vector ``values`` (host)."""
    h, a_mod, m_mag, field, eta, drag_ok = (np.asarray(x) for x in _field_inputs(
        np.asarray(values, dtype=float), problem, model))
    lengths, radii = np.asarray(problem.length), np.asarray(problem.radius)
    for i in range(model.n_fields):
        fil = jaxfil.Filament(lengths[i], radii[i], a_mod[i], m_mag[i],
                              n_segments=model.n_segments[i])
        if not (bool(drag_ok[i]) and bool(
                jaxfil.steady_state(fil, field[i], float(problem.frequencies[i]), h[i], eta,
                                    throw=False).converged)):
            return False
    return True


def _join_ridges(a, b):
    """Two ridges ``(delta (n,), values (n, p), profiles)`` as one (either may be None)."""
    parts = [r for r in (a, b) if r is not None]
    if len(parts) < 2:
        return parts[0] if parts else None
    points = [r for r in parts if len(r[0])]
    delta = np.concatenate([r[0] for r in points]) if points else parts[0][0]
    values = np.concatenate([r[1] for r in points]) if points else parts[0][1]
    return (delta, values, [p for r in parts for p in r[2]])


def _step_out_bound(out, problem, prep: Prepared, held, span, confidence, absolute_sigma,
                    scale):
    """M's profile likelihood when the fit ended at the step-out limit of the steady state.

    Along the A-M ridge (A not determined) the data may prefer a stiffer filament with an M
    below what makes the state exist: the fit then stops on that boundary (at M_c, within
    :data:`STEP_OUT_MARGIN`), whatever its start, with M's Jacobian column diverging. There M
    has no Gaussian standard error; it is bounded below by step-out and above by its own
    profile: M held at values walked up from the boundary in steps of
    :data:`STEP_OUT_PROFILE_STEP` in ln M, every other free component re-fitted (the held ones
    freed: A moves back along the ridge as M grows), until the profile crosses its threshold.
    M is then held at its profile's best point, like an undetermined component.

    **Returns:** None when no magnetisation component ended at step-out; else ``(problem,
    outcome, at_step_out (positions in the free names), profile_ci, profiles, ridge,
    n_fits)`` as :func:`_hold_weak`, the problem with the held components and M held.
    """
    model, options = prep.model, prep.options
    free_index = np.asarray(model.free_index, dtype=int)
    names = prep.spec.component_names(free_only=True)
    tr = problem.transform
    theta_full, values = (np.asarray(x) for x in _full_values(out.theta, problem, model))
    candidates = [j for j, n in enumerate(names)
                  if n.split("[")[0] == "magnetization" and j not in held]
    at = []
    for j in candidates:
        lowered = values.copy()
        lowered[free_index[j]] *= 1.0 - STEP_OUT_MARGIN
        if not _states_exist(problem, model, lowered):
            at.append(j)
    if not at or not _states_exist(problem, model, values):
        return None
    q = chi2_quantile_1(confidence)
    n_data = int(np.asarray(problem.mask).sum())
    dof = max(n_data - (len(free_index) - len(held)), 1)

    def residual_variance(outcome):
        if absolute_sigma:
            return 1.0
        z = np.asarray(outcome.residuals)[:problem.mask.size] ** 2  # flow rows only
        return max(float(np.sum(np.asarray(_lsq.rho_prime(z, options.loss, options.f_scale))
                                * z)) / dof, 1e-300)

    # the held components freed (their free coordinates set to the held values): along M's
    # profile they move back along the ridge
    start_theta = theta_full[free_index]
    free_problem = eqx.tree_at(lambda p: (p.theta_fixed, p.hold), problem,
                               (jnp.asarray(theta_full), jnp.asarray(prep.problem.hold)))
    chi2_stop = q * residual_variance(out) / scale
    profile_ci, profiles, ridge_delta, ridge_values, n_fits = {}, {}, [], [], 0
    ridge_profiles = []
    best_prob, best_out = None, None
    for j in at:
        full_j = int(free_index[j])
        t0 = float(theta_full[full_j])
        limits = (t0, max(t0 + 2 * STEP_OUT_PROFILE_STEP, span))
        points, n = _walk_profile(free_problem, model, options, start_theta, full_j, t0, limits,
                                  STEP_OUT_PROFILE_STEP, chi2_stop,
                                  np.zeros(len(free_index)), np.asarray(prep.theta0),
                                  max_step=STEP_OUT_PROFILE_STEP)
        n_fits += n

        def table():
            ts = np.asarray(sorted(points))
            chi2 = np.asarray([points[t][2] for t in ts])
            conv = np.asarray([bool(points[t][0].success) for t in ts])
            # A fit that did not converge (A running off to 0 on the flat floppy end) still
            # bounds the profile from above there.
            ok = np.isfinite(chi2)
            if not ok.any():
                return ts, chi2, conv, ok, 0, chi2
            k_best = int(np.flatnonzero(ok)[np.argmin(chi2[ok])])
            s2 = residual_variance(points[ts[k_best]][0])
            delta = np.where(ok, scale * (chi2 - np.nanmin(np.where(ok, chi2, np.nan))) / s2,
                             np.nan)
            return ts, chi2, conv, ok, k_best, delta

        # The profile is far from quadratic in ln M (flat next to step-out, steep where A has
        # run back to 0): the crossing is refined by fits at the signed-root interpolate, or
        # at the midpoint where the outside fit did not converge (A run off towards 0: its
        # objective only bounds the profile from above, often far above).
        for _ in range(5):
            ts, chi2, conv, ok, k_best, delta = table()
            up = [k for k in range(k_best, len(ts)) if ok[k]]
            pair = next(((a, b) for a, b in zip(up[:-1], up[1:]) if delta[a] <= q < delta[b]),
                        None)
            if pair is None or ts[pair[1]] - ts[pair[0]] <= 0.02:
                break
            k_in, k_out = pair
            f = _signed_root_cross(delta[k_in], delta[k_out], q) if conv[k_out] else 0.5
            t_c = ts[k_in] + min(max(f, 0.1), 0.9) * (ts[k_out] - ts[k_in])
            n_fits += _add_held_point(points, free_problem, model, options, full_j, t_c,
                                      [points[ts[k_in]][0].theta, start_theta])
        ts, chi2, conv, ok, k_best, delta = table()
        if not ok.any():
            continue
        lo_t, hi_t = crossings(ts, delta, q, ts[k_best])
        to_value = lambda t: float(_component_value(tr, theta_full, full_j, t))  # noqa: E731
        lower = to_value(lo_t) if np.isfinite(lo_t) else to_value(ts[0])  # step-out below
        profile_ci[names[j]] = (lower, to_value(hi_t) if np.isfinite(hi_t) else None)
        free_vals = {k: np.asarray(_full_values(points[ts[k]][0].theta, points[ts[k]][1],
                                                model)[1])[free_index]
                     for k in np.flatnonzero(ok)}
        for k in np.flatnonzero(ok & (delta <= q)):
            ridge_delta.append(float(delta[k]))
            ridge_values.append(free_vals[k])
        inside = [k for k in np.flatnonzero(ok) if delta[k] <= q]
        if np.isfinite(hi_t) and inside and inside[-1] + 1 < len(ts) and ok[inside[-1] + 1]:
            k_in = inside[-1]
            f = _signed_root_cross(delta[k_in], delta[k_in + 1], q)
            ridge_delta.append(q)
            ridge_values.append(free_vals[k_in] + f * (free_vals[k_in + 1] - free_vals[k_in]))
        # the whole profile for the weighted marginal: below M_c no state (the side ends)
        k_ok = np.flatnonzero(ok)
        if len(k_ok) >= 2:
            ridge_profiles.append(RidgeProfile(ts[k_ok], delta[k_ok],
                                               np.asarray([free_vals[k] for k in k_ok]), False,
                                               bool(delta[k_ok[-1]] > q)))
        held_values = np.asarray([to_value(t) for t in ts])
        fitted = np.asarray([free_vals[k] if k in free_vals else np.full(len(free_index), np.nan)
                             for k in range(len(ts))])
        profiles[names[j]] = ProfileLikelihood(
            names[j], held_values, chi2, delta, conv, q,
            (lower, to_value(hi_t) if np.isfinite(hi_t) else np.inf), confidence, fitted)
        best_out, best_prob = points[ts[k_best]][:2]
    if best_out is None:
        return None
    # Hold M (and the components held before) at M's best profile point and re-fit the rest.
    best_full = np.asarray(_full_values(best_out.theta, best_prob, model)[0])
    hold = jnp.asarray(prep.problem.hold).at[free_index[sorted(set(held) | set(at))]].set(True)
    final_problem = eqx.tree_at(lambda p: (p.theta_fixed, p.hold), problem,
                                (jnp.asarray(best_full), hold))
    final = fit_core(jnp.asarray(best_full[free_index]), final_problem, model, options)
    n_fits += 1
    ridge = (np.asarray(ridge_delta), np.asarray(ridge_values).reshape(len(ridge_delta), -1),
             ridge_profiles)
    return final_problem, final, tuple(at), profile_ci, profiles, ridge, n_fits


def _replace(result, **changes):
    return dataclasses.replace(result, **changes)


def _step_out_hint(problem, model, values, ok_fields, freqs):
    """Which conditions have no steady state, each named (avgs[i], frequency, field, length)
    with its rigid-rod step-out estimate."""
    if np.all(np.asarray(ok_fields)):
        return ""
    h, a_mod, m_mag, field, eta, drag_ok = (np.asarray(x) for x in _field_inputs(
        np.asarray(values, dtype=float), problem, model))
    lengths, radii = np.asarray(problem.length), np.asarray(problem.radius)
    # One failed field fails the whole evaluation (inverse._lsq), so ask each field on its own.
    bad = []
    for i in range(model.n_fields):
        fil = jaxfil.Filament(lengths[i], radii[i], a_mod[i], m_mag[i],
                              n_segments=model.n_segments[i])
        if not (bool(drag_ok[i]) and bool(jaxfil.steady_state(
                fil, field[i], float(freqs[i]), h[i], eta, throw=False).converged)):
            bad.append(i)
    if not bad:
        return ""
    hints = []
    for i in bad:
        _, zperp = jaxfil.drag_coefficients(float(lengths[i]), float(radii[i]), float(h[i]),
                                            float(eta))
        fc = 12 * m_mag[i] * field[i] / (2 * np.pi * float(zperp) * float(lengths[i]) ** 2)
        hints.append(f"avgs[{i}] ({float(freqs[i]):g} Hz, {1e3 * field[i]:.3g} mT, L = "
                     f"{1e6 * lengths[i]:.3g} um; rigid-rod step-out estimate {fc:.3g} Hz)")
    return ("; no steady state for " + ", ".join(hints) +
            " -- the frequency is probably above step-out")


def _frames_meat(jac, n_fields, datas, frames, r=None):
    """Score covariance measured from the frames (:mod:`inverse._covariance`) and a record of the
    measured correlation (lags in grid spacings, pooled correlation, band) and, with the
    residuals ``r``, of the error that repeats in every frame (:func:`repeated_error`, and
    ``residual_se_ratio``: the SEs of the residuals' own meat over the frames' one)."""
    p = jac.shape[1]
    n_rows = n_fields * 2 * max(len(d.points) for d in datas)
    blocks = np.asarray(jac)[:n_rows].reshape(n_fields, -1, 2, p)
    devs = [frame_deviations(fr, d) for fr, d in zip(frames, datas)]
    profiles = [correlation_profile(dv) for dv in devs]
    band = correlation_range(profiles)
    meat = frame_meat(list(blocks), devs, band)
    record = {"band": band, "lags": [pr[0] for pr in profiles], "rho": [pr[1] for pr in profiles],
              "spacing": [pr[2] for pr in profiles], "n_frames": [dv.n_frames for dv in devs]}
    if r is not None:  # the error that repeats in every frame, from the residuals' excess
        record.update(repeated_error_record(jac, blocks, np.asarray(r)[:n_rows].reshape(
            n_fields, -1, 2), devs, band, meat))
        meat = meat * record["repeated_error_scale"]
    return meat, record


class RidgeProfile(NamedTuple):
    """One held component's walked profile, for the others' marginal uncertainty.

    ``t`` (n,) the held fit coordinate (e.g. ln A), ``delta`` (n,) its profile (chi-square,
    frames-scaled), ``values`` (n, p) every free component re-fitted there (SI);
    ``extend_lower`` / ``extend_upper``: whether the side was walked past the threshold (the
    profile goes on beyond its last point) rather than ending at the span limit or at step-out.
    """

    t: np.ndarray
    delta: np.ndarray
    values: np.ndarray
    extend_lower: bool
    extend_upper: bool


# The weighted marginal integrates a profile out to this signed root of delta (5: e^-12.5).
RIDGE_ROOT_MAX = 5.0
RIDGE_GRID = 801


def _linear(x, xp, fp):
    """Piecewise-linear ``fp(xp)`` at ``x``, continued linearly past both ends (fp (n,) or
    (n, p))."""
    fp = np.asarray(fp, dtype=float)
    flat = fp.reshape(len(xp), -1)
    out = np.stack([np.interp(x, xp, col) for col in flat.T], axis=-1)
    for side, (i, j) in ((x < xp[0], (0, 1)), (x > xp[-1], (-1, -2))):
        if side.any():
            slope = (flat[i] - flat[j]) / (xp[i] - xp[j])
            out[side] = flat[i] + (x[side, None] - xp[i]) * slope
    return out.reshape((len(x),) + fp.shape[1:])


def _ridge_second_moment(profile: RidgeProfile, estimate):
    """``E_w[(v - estimate)(v - estimate)^T]`` of the re-fitted values ``v`` along one held
    component's profile, weighted by its likelihood ``exp(-delta / 2)`` and uniform in its fit
    coordinate over the walked range (the walk's span is the prior's support); a side walked past
    the threshold is continued (signed root and values linear in ``t`` from its last two points)
    to the signed root :data:`RIDGE_ROOT_MAX`. None with fewer than two usable points."""
    t, delta, values = (np.asarray(x, dtype=float) for x in profile[:3])
    keep = np.isfinite(t) & np.isfinite(delta) & np.all(np.isfinite(values), axis=1)
    t, delta, values = t[keep], delta[keep], values[keep]
    order = np.argsort(t)
    t, root, values = t[order], np.sqrt(np.clip(delta[order], 0.0, None)), values[order]
    if len(t) < 2 or t[-1] <= t[0]:
        return None
    lo, hi = t[0], t[-1]
    if profile.extend_lower and root[0] > root[1]:
        lo = t[0] - max(RIDGE_ROOT_MAX - root[0], 0.0) * (t[1] - t[0]) / (root[0] - root[1])
    if profile.extend_upper and root[-1] > root[-2]:
        hi = t[-1] + max(RIDGE_ROOT_MAX - root[-1], 0.0) * (t[-1] - t[-2]) / (root[-1]
                                                                             - root[-2])
    grid = np.linspace(lo, hi, RIDGE_GRID)
    w = np.exp(-0.5 * _linear(grid, t, root) ** 2)
    w /= w.sum()
    d = _linear(grid, t, values) - np.asarray(estimate, dtype=float)[None]
    return (w[:, None] * d).T @ d


def _marginal(st, ridge, held, bounds, confidence):
    """Statistics of the others when components are held: their uncertainty marginal over the
    held ones, not the one conditional on the held values.

    Covariance (law of total variance): the conditional one at the held values plus the
    likelihood-weighted second moment of the re-fitted values about the estimates along each
    held component's profile (:func:`_ridge_second_moment`; a flat prior in the held fit
    coordinate over the walked span, several profiles averaged): the posterior mean square
    distance of the estimate from the parameter. Where the data prefer one end of a ridge the
    far end, reached only at the edge of the profile interval, gets the weight its likelihood
    gives it, not the whole budget.

    The interval stays the union over the ridge points (the profile points inside the
    interval and its ends) of each conditional interval shrunk to the profile's budget,
    ``value_k -+ sqrt(q - delta_k) se``: for a profile quadratic in that component given the
    held ones this is its own profile-likelihood interval (it may be asymmetric and wider than
    ``estimate -+ sqrt(q) SE``).
    """
    deltas, values, profiles = ridge
    q = chi2_quantile_1(confidence)
    se_c = np.asarray(st.stderr, dtype=float)
    free = np.ones(len(se_c), dtype=bool)
    free[list(held)] = False
    free &= np.isfinite(se_c)
    est = np.asarray(st.estimate, dtype=float)
    moments = [m for m in (_ridge_second_moment(p, est) for p in profiles) if m is not None]
    if not moments or not free.any():
        return st, None
    spread = np.mean(moments, axis=0) * np.outer(free, free)
    cov_c = np.where(np.isfinite(st.covariance), st.covariance, 0.0)
    cov = np.where(np.isfinite(st.covariance), cov_c + spread, st.covariance)
    se = np.where(free, np.sqrt(np.abs(np.diag(cov))), se_c)
    lo, hi = np.array(st.ci_lower, dtype=float), np.array(st.ci_upper, dtype=float)
    if len(deltas) >= 2:
        half = np.sqrt(np.clip(q - deltas, 0.0, None))[:, None] * np.where(free, se_c, 0.0)[None]
        lo = np.where(free, np.maximum(np.minimum(np.min(values - half, axis=0), lo),
                                       bounds[0]), lo)
        hi = np.where(free, np.minimum(np.maximum(np.max(values + half, axis=0), hi),
                                       bounds[1]), hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
        t = est / se
    pval = t_two_sided_p(t, st.dof) if st.dof > 0 else np.full(len(se), np.nan)
    # for comparison: the SE conditional on the held values, and the union's larger half-width
    # over sqrt(q) (the SE reported before, conservative where a ridge is curved)
    record = {"stderr_conditional": se_c,
              "stderr_union": np.where(free, np.maximum(hi - est, est - lo) / np.sqrt(q), se_c)}
    return dataclasses.replace(st, stderr=se, covariance=cov, correlation=corr, t_value=t,
                               p_value=pval, ci_lower=lo, ci_upper=hi), record


def _shape_summary(residuals, problem, aux):
    """The shape rows at the optimum: ``{"n_points": (K,), "chi2": sum of squares,
    "residuals": (K, M) normalised, "distance": (K, M) m, "mask": (K, M)}``; None without
    shapes. Their standard errors are absolute (not scaled by the flow's residual variance),
    so chi2 / n_points near 1 says they are honest."""
    mask = np.asarray(problem.shape_mask)
    if not mask.any():
        return None
    start = int(np.asarray(problem.mask).size) + mask.shape[0]  # after the flow and lag rows
    rows = np.asarray(residuals)[start:start + mask.size].reshape(mask.shape)
    return {"n_points": mask.sum(axis=1), "chi2": float(np.sum(rows[mask] ** 2)),
            "residuals": np.where(mask, rows, np.nan),
            "distance": np.where(mask, np.asarray(aux["shape_distance"]), np.nan), "mask": mask}


def _determined(spec, weak):
    """``{name: bool}`` (an array of bools for per-field parameters) over the free parameters."""
    flags = np.ones(len(spec.free_index), dtype=bool)
    flags[list(weak)] = False
    full = np.ones(spec.size, dtype=bool)
    full[spec.free_index] = flags
    out = {}
    for name in spec.free:
        v = full[spec.slice(name)].reshape(spec.shapes[spec.names.index(name)])
        out[name] = bool(v) if v.ndim == 0 else v
    return out


def _assemble(out, problem, model, options, spec, datas, fields, freqs, absolute_sigma,
              confidence, threshold, notes, *, frames=None, priors=None, identifiability=None,
              held=(), profile_ci=None, ridge=None, at_step_out=()):
    r, jac = out.residuals, out.jacobian
    meat, frame_record = (None, None) if frames is None else _frames_meat(
        jac, model.n_fields, datas, frames, r)
    ok_fields = np.asarray(out.aux["ok"])
    free_index = np.asarray(model.free_index, dtype=int)
    theta_full, values = (np.asarray(x) for x in _full_values(out.theta, problem, model))
    tr = problem.transform

    def transform_of(t):
        return _free_values_and_derivatives(tr, theta_full, free_index, np.asarray(t, float))

    comp_names = spec.component_names(free_only=True)
    kinds = np.asarray(tr.kind)[free_index]
    owner = [n.split("[")[0] for n in comp_names]
    scale_labels = ["gap" if o == "height" else ("L" if o == "centre_offset" else "rad")
                    for o in owner]
    labels = coordinate_labels(comp_names, kinds, scale_labels)
    lower, upper = np.asarray(tr.lower)[free_index], np.asarray(tr.upper)[free_index]
    n_data = int(np.asarray(problem.mask).sum())
    # The phase-lag rows (K), the shape rows (K M) and the prior rows are measurements with
    # their own, absolute standard errors: statistics adds their information unscaled.
    n_prior = spec.size + model.n_fields + problem.shape_mask.size
    st = statistics(np.asarray(jac), np.asarray(r), np.asarray(out.theta), transform_of,
                    comp_names, labels, (lower, upper), loss=options.loss,
                    f_scale=options.f_scale, n_data=n_data, absolute_sigma=absolute_sigma,
                    confidence=confidence, threshold=threshold, n_prior=n_prior, meat=meat)
    if frame_record is not None:  # the cheap covariance too, to show what the correlation adds
        st_ind = statistics(np.asarray(jac), np.asarray(r), np.asarray(out.theta), transform_of,
                            comp_names, labels, (lower, upper), n_data=n_data,
                            absolute_sigma=absolute_sigma, confidence=confidence,
                            threshold=threshold, n_prior=n_prior)
        frame_record["stderr_independent"] = st_ind.stderr
    ident = st.identifiability if identifiability is None else identifiability
    profile_ci = dict(profile_ci or {})
    ci_lower, ci_upper = np.array(st.ci_lower), np.array(st.ci_upper)
    marginal_record = None
    if ridge is not None and held:
        st, marginal_record = _marginal(st, ridge, held, (lower, upper), confidence)
        ci_lower, ci_upper = np.array(st.ci_lower), np.array(st.ci_upper)
    for j in held:  # a held component: its interval is that of its profile likelihood
        lo_j, hi_j = profile_ci.get(comp_names[j], (None, None))
        ci_lower[j] = lower[j] if lo_j is None else lo_j
        ci_upper[j] = upper[j] if hi_j is None else hi_j
    params = spec.unflatten(values)
    se_full = np.zeros(spec.size)
    lo_full, hi_full = values.copy(), values.copy()
    se_full[free_index] = st.stderr
    lo_full[free_index], hi_full[free_index] = ci_lower, ci_upper
    stderr = spec.unflatten(se_full)
    lo_d, hi_d = spec.unflatten(lo_full), spec.unflatten(hi_full)

    def tidy(d):
        return {n: (float(v) if np.ndim(v) == 0 else np.asarray(v)) for n, v in d.items()}

    params, stderr = tidy(params), tidy(stderr)
    lo_d, hi_d = tidy(lo_d), tidy(hi_d)
    ci = {n: (lo_d[n], hi_d[n]) for n in spec.names}
    units = [UNITS[o] for o in owner]
    table = ParameterTable(tuple(comp_names), st.estimate, st.stderr, st.t_value, st.p_value,
                           ci_lower, ci_upper, tuple(units), st.dof, confidence)
    # Residual maps and model fields on each input grid.
    u_model = np.asarray(out.aux["model"])
    residual_maps, model_maps = [], []
    for i, (d, f) in enumerate(zip(datas, fields)):
        n_grid = int(np.prod(f.shape))
        mod = np.full((n_grid, 2), np.nan)
        res = np.full((n_grid, 2), np.nan)
        se = np.full((n_grid, 2), np.nan)
        m = d.mask
        pm = u_model[i, : len(d.points)]
        mod[d.index] = np.where(m, pm, np.nan)
        res[d.index] = np.where(m, d.values - pm, np.nan)
        se[d.index] = np.where(m, d.sigma, np.nan)
        shape = f.shape
        x, y = np.asarray(f.x), np.asarray(f.y)
        residual_maps.append(piv.VectorField(x=x, y=y, u=res[:, 0].reshape(shape),
                                             v=res[:, 1].reshape(shape),
                                             stderr=np.stack([se[:, 0].reshape(shape),
                                                              se[:, 1].reshape(shape)]),
                                             unit="m"))
        model_maps.append(piv.VectorField(x=x, y=y, u=mod[:, 0].reshape(shape),
                                          v=mod[:, 1].reshape(shape), unit="m"))
    code = int(out.code)
    converged = bool(out.success) and bool(np.all(np.asarray(ok_fields)))
    msg = _lsq.MESSAGES[code]
    if not np.all(ok_fields):
        msg += _step_out_hint(problem, model, values, ok_fields, freqs)
    if converged:
        msg = f"converged in {int(out.n_steps)} steps"
    undetermined = ident.undetermined if code != 3 else []
    weak = sorted(set(weak_components(ident) if code != 3 else []) | set(held))
    if undetermined:
        msg += "; not determined by the data: " + "; ".join(undetermined)
    if held:
        bounds_txt = []
        for j in (j for j in held if j not in at_step_out):
            lo_j, hi_j = profile_ci.get(comp_names[j], (None, None))
            bounds_txt.append(f"{comp_names[j]} in [{'-' if lo_j is None else f'{lo_j:.3g}'}, "
                              f"{'-' if hi_j is None else f'{hi_j:.3g}'}] {units[j]}")
        if bounds_txt:
            msg += (f"; held at its profile-likelihood optimum, {100 * confidence:g}% profile "
                    "interval: " + "; ".join(bounds_txt))
        for j in at_step_out:
            lo_j, hi_j = profile_ci.get(comp_names[j], (None, None))
            msg += (f"; {comp_names[j]} at the step-out limit of the fitted state (no steady "
                    f"state {100 * STEP_OUT_MARGIN:g}% below; no Gaussian standard error there): "
                    f"{100 * confidence:g}% profile interval [{lo_j:.3g} (step-out), "
                    f"{'-' if hi_j is None else f'{hi_j:.3g}'}] {units[j]}, held at its best "
                    "point")
    if notes:
        msg += "; initial heights: " + "; ".join(notes)
    shape = _shape_summary(r, problem, out.aux)
    if shape is not None:
        msg += (f"; shape data: {int(np.sum(shape['n_points'] > 0))} centre line(s), "
                f"{int(shape['n_points'].sum())} points, chi2 = {shape['chi2']:.4g}")
    context = dict(problem=problem, model=model, options=options, spec=spec,
                   theta=np.asarray(out.theta), theta_full=theta_full,
                   absolute_sigma=absolute_sigma, covariance_theta=st.covariance_theta,
                   objective=_objective(r, options), held=tuple(held),
                   phase_lag=np.asarray(out.aux["phase_lag"]), shape=shape,
                   marginal=marginal_record)
    return FitResult(
        kind="joint", params=params, stderr=stderr, ci=ci, table=table, names=tuple(comp_names),
        covariance=st.covariance, correlation=st.correlation, residuals=residual_maps,
        model=model_maps, converged=converged, message=msg, chi2=st.chi2, dof=st.dof,
        residual_variance=st.residual_variance, n_data=st.n_data,
        dropped=[d.dropped for d in datas], identifiability=ident,
        units=dict(UNITS), free=spec.free, frequencies=freqs, method=options.method,
        loss=options.loss, n_steps=int(out.n_steps), confidence=confidence,
        covariance_method="independent" if frames is None else "frames",
        determined=_determined(spec, weak), profile_ci=profile_ci, priors=dict(priors or {}),
        frame_correlation=frame_record, context=context)


def profile_likelihood(result: FitResult, name: str, values=None, *, n_points: int = 9,
                       span: float = 3.0, confidence: float | None = None) -> ProfileLikelihood:
    """Profile likelihood of one parameter component of a joint fit.

    The component is held at each of `values` while all other free parameters are re-optimised
    (Levenberg-Marquardt, warm-started from the neighbouring point, outward from the optimum).
    Useful where the covariance is a poor guide, e.g. for strongly correlated h and M.

    **Arguments:**
    - `result`: a :class:`FitResult` of :func:`fit`.
    - `name`: the component, as in ``result.names`` (``"magnetization"``, ``"height[0]"``, ...).
    - `values`: values to hold it at (SI); default `n_points` spread over +-`span` standard
      deviations in the fit coordinates around the estimate.
    - `confidence`: level of the profile interval (default the result's).

    **Returns:** a :class:`ProfileLikelihood`.
    """
    ctx = result.context
    if result.kind != "joint" or ctx is None:
        raise ValueError("profile_likelihood needs a result of inverse.fit")
    if name not in result.names:
        raise ValueError(f"{name!r} is not a free parameter component; choose from "
                         f"{list(result.names)}")
    confidence = result.confidence if confidence is None else float(confidence)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    problem, model, options = ctx["problem"], ctx["model"], ctx["options"]
    free_index = list(model.free_index)
    j = result.names.index(name)
    full_j = free_index[j]
    held = np.asarray(problem.hold)
    rest = tuple(i for i in free_index if i != full_j and not held[i])
    if not rest:
        raise ValueError("profile_likelihood needs at least one other free parameter")
    tr = problem.transform
    theta_hat = np.asarray(ctx["theta_full"])
    centre = theta_hat[full_j]
    if values is None:
        sd = float(np.sqrt(np.abs(ctx["covariance_theta"][j, j])))
        if not (np.isfinite(sd) and sd > 0):
            sd = 0.1
        thetas = centre + np.linspace(-span, span, int(n_points)) * sd
    else:
        vals = np.asarray(values, dtype=float).reshape(-1)
        check_within_bounds(f"profile values of {name}", vals, float(tr.lower[full_j]),
                            float(tr.upper[full_j]), "bounds of the fit")
        one = lambda v: jnp.asarray(theta_hat).at[full_j].set(v)  # noqa: E731
        thetas = np.asarray([float(tr.to_theta(one(v))[full_j]) for v in vals])
    lm = SolveOptions("lm", options.loss, options.f_scale, options.max_steps)
    # The component is held through problem.hold: the fit's own compiled program serves.
    base = eqx.tree_at(lambda p: p.theta_fixed, problem, jnp.asarray(theta_hat))
    _, chi2, conv = _scan(base, model, lm, ctx["theta"], full_j, thetas, centre)
    s2 = 1.0 if ctx["absolute_sigma"] else result.residual_variance
    chi2_min = min(ctx["objective"], float(np.nanmin(chi2)))
    delta = ctx.get("profile_scale", 1.0) * (chi2 - chi2_min) / s2
    q = chi2_quantile_1(confidence)
    grid = np.asarray([float(_component_value(tr, theta_hat, full_j, t)) for t in thetas])
    ci = crossings(grid, delta, q, float(result.table.estimate[j]))
    return ProfileLikelihood(name, grid, chi2, delta, conv, q, ci, confidence)
