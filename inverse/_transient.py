"""Fits to transients: a time series of centre lines (relaxation after switch-off, start-up).

Model (:func:`transient_solution`): at t = 0 the filament is in its steady state in the
schedule's initial field (the field before its first change; straight along +x, at rest, when
that field is zero), turned to the lab orientation the schedule's phase at t = 0 gives; from
there :func:`jaxfil.simulate` integrates it under the schedule. The relaxation of a filament
after the field is switched off depends on A / zeta_perp(h) only, hence on A once h is known
(from the flow, :func:`inverse.fit_height`); its initial bent shape depends on A, M and h.

Residuals: the data points are at known arc-length fractions along the centre line (tip to tip,
:class:`piv.CentrelineSeries`); the model point at the same fraction is interpolated linearly
between the model's nodes, and each coordinate's difference is divided by the point's standard
error. (So the points must correspond to arc length: centre lines from images resampled
uniformly tip to tip, as :func:`piv.centreline` does; a tip cut short biases A.) Which tip is
first is decided per frame once, at the initial parameters, by the better of the two orders.

Fit: Levenberg-Marquardt in the coordinates ln A, ln M, ln(h - a), driven on the host (see
:func:`fit_transient` for why), with Jacobians by forward-mode autodiff through the steady state
and the ODE solve (``diffrax.ForwardMode``: a handful of parameters, thousands of residuals);
standard errors from the Gauss-Newton covariance, scaled by the residual variance unless
``absolute_sigma``.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

import jaxfil
import piv
from piv._relaxation import points_at_arc
from jaxfil._checks import check_plausible_length, host_checked_call, is_traced
from jaxfil._schedule import FieldSchedule, PiecewiseField

from . import _lsq
from ._params import KIND_LOWER, Transform
from ._result import ParameterTable
from ._stats import Identifiability, coordinate_labels, statistics

#: The parameters a transient fit can free, in the order of the fit vector.
TRANSIENT_PARAMETERS = ("bending_modulus", "height", "magnetization")
_UNITS = {"bending_modulus": "J m", "height": "m", "magnetization": "A m"}


def initial_field(schedule: FieldSchedule):
    """(amplitude T, frequency Hz) the filament is in the steady state of at t = 0: a piecewise
    schedule's first levels (the field before its first change), else the values at t = 0."""
    if isinstance(schedule, PiecewiseField):
        return schedule.amplitudes[0], schedule.frequencies[0]
    return schedule.amplitude(0.0), schedule.frequency(0.0)


def _rotate_xy(nodes, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, y = nodes[..., 0], nodes[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y, nodes[..., 2]], axis=-1)


def _steady_possible(schedule: FieldSchedule) -> bool:
    """Whether the schedule's initial field can hold a steady state (host-side: a concrete zero
    initial amplitude means the start-up from rest, straight along +x)."""
    b0, _ = initial_field(schedule)
    return is_traced(b0) or float(b0) != 0.0


def transient_solution(fil, schedule: FieldSchedule, height, viscosity, ts, *, initial=None,
                       drag=None, throw: bool = True, rtol: float = 1e-7, atol: float = 1e-7,
                       adjoint=None):
    """The model of :func:`fit_transient`: steady state at t = 0, then the schedule.

    **Arguments:** `fil`, `schedule` (a :class:`jaxfil.FieldSchedule`), `height` (m), `viscosity`
    (Pa s), `ts` (T,) save times (s, from 0 on), `drag`, `throw`, `rtol`, `atol`, `adjoint` as for
    :func:`jaxfil.simulate`. `initial`: (N+1, 3) nodes (m) at t = 0 instead of the steady state.

    **Returns:** ``(solution, ok)``: the :class:`jaxfil.Solution` (lab frame) and whether the
    steady state and the integration succeeded (a traced bool; with ``throw`` they raise).
    """
    if not isinstance(schedule, FieldSchedule):
        raise TypeError(f"schedule must be a jaxfil.FieldSchedule, got {type(schedule).__name__}")
    return _solution(fil, schedule, height, viscosity, ts, initial, jnp.asarray(initial is not None),
                     _steady_possible(schedule) and initial is None, drag, throw, rtol, atol,
                     adjoint)


def _solution(fil, schedule, height, viscosity, ts, given, use_given, steady, drag, throw, rtol,
              atol, adjoint):
    """As :func:`transient_solution`, with the start chosen by a traced switch ``use_given``
    (``given`` nodes, else the steady state where ``steady``, else straight along +x), so that
    one compiled program serves both starts."""
    n = fil.n_segments
    straight = jnp.stack([jnp.linspace(-0.5, 0.5, n + 1) * fil.length, jnp.zeros(n + 1),
                          jnp.full(n + 1, height)], -1)
    start, ok = straight, jnp.asarray(True)
    if steady:
        b0, f0 = initial_field(schedule)
        st = jaxfil.steady_state(fil, b0, f0, height, viscosity, drag, throw=throw)
        # SteadyState: the field at phase_lag from +x; in the lab at t = 0 it is at phase(0).
        start = _rotate_xy(st.nodes, schedule.phase(0.0) - st.phase_lag)
        ok = st.converged | use_given
    if given is not None:
        start = jnp.where(use_given, jnp.asarray(given, dtype=float), start)
    sol = jaxfil.simulate(fil, schedule, None, height, viscosity, ts=ts, initial=start,
                          drag=drag, throw=throw, rtol=rtol, atol=atol, adjoint=adjoint)
    return sol, ok & (sol.result == diffrax.RESULTS.successful)


class TransientProblem(eqx.Module):
    """The model of one transient fit (a pytree: :func:`trajectory_and_jacobian` compiles once per
    shape, whichever parameters are free). Build it with :func:`transient_problem`."""

    times: jax.Array  # (T,) s
    values: jax.Array  # (3,) start values of A, h, M (theta = 0)
    transform: Transform  # all three: ln A, ln(h - a), ln M
    fil: jaxfil.Filament
    schedule: FieldSchedule
    viscosity: jax.Array
    initial: jax.Array  # (N+1, 3) m, the start when use_initial
    use_initial: jax.Array  # bool: start from `initial`, not the steady state
    steady: bool = eqx.field(static=True, default=True)
    rtol: float = eqx.field(static=True, default=1e-7)
    atol: float = eqx.field(static=True, default=1e-7)


def _model_nodes(theta, problem: TransientProblem, adjoint):
    """(T, N+1, 2) lab-frame node positions (m) at coordinates theta (3,), and ok."""
    bending, height, magnetization = problem.transform.to_value(theta)
    fil = problem.fil.replace(bending_modulus=bending, magnetization=magnetization)
    valid = jaxfil.drag_law_valid(fil.length, fil.radius, height)
    height = jnp.where(valid, height, fil.length)  # a harmless stand-in, flagged not ok
    sol, ok = _solution(fil, problem.schedule, height, problem.viscosity, problem.times,
                        problem.initial, problem.use_initial, problem.steady, None, False,
                        problem.rtol, problem.atol, adjoint)
    return sol.nodes[..., :2], ok & valid


@eqx.filter_jit
@host_checked_call
def trajectory_and_jacobian(problem: TransientProblem, theta):
    """Model nodes (T, N+1, 2) m, their Jacobian d nodes / d theta (T, N+1, 2, 3) by forward-mode
    autodiff through the ODE solve (``diffrax.ForwardMode``), and whether the model exists.

    The one compiled program of a transient fit: the optimiser's loop runs on the host (see
    :func:`fit_transient` for why).
    """
    def nodes_of(th):
        nodes, ok = _model_nodes(th, problem, diffrax.ForwardMode())
        return nodes, (nodes, ok)

    jac, (nodes, ok) = jax.jacfwd(nodes_of, has_aux=True)(theta)
    return nodes, jac, ok


def _arc_matrix(arc, n):
    """(K, N+1) linear interpolation of node values at arc fractions (rows sum to 1)."""
    return points_at_arc(np.eye(n + 1)[:, :, None], arc)[..., 0].T


@dataclasses.dataclass(frozen=True)
class TransientFit:
    """The result of :func:`fit_transient`.

    **Fields:**
    - `params`: ``{name: value}`` (SI) of A (``bending_modulus``, J m), ``height`` (m) and
      ``magnetization`` (A m), free and fixed.
    - `stderr`: standard errors (0 for fixed parameters); `ci`: ``{name: (lower, upper)}`` at
      `confidence` (taken in the fit coordinates, so asymmetric).
    - `table`: :class:`inverse.ParameterTable` of the free ones; `names`, `covariance`,
      `correlation` over them (SI).
    - `model`: (T, K, 2) model points at the fit (m); `residuals`: data minus model (T, K, 2) m.
    - `flipped`: (T,) frames whose points were reversed to match the model's tip order.
    - `converged`, `message`, `n_steps`; `chi2`, `dof`, `residual_variance`, `n_data`;
      `identifiability`; `free`, `units`, `confidence`.
    """

    params: dict
    stderr: dict
    ci: dict
    table: ParameterTable
    names: tuple
    covariance: np.ndarray
    correlation: np.ndarray
    model: np.ndarray
    residuals: np.ndarray
    flipped: np.ndarray
    converged: bool
    message: str
    n_steps: int
    chi2: float
    dof: int
    residual_variance: float
    n_data: int
    identifiability: Identifiability
    free: tuple
    units: dict
    confidence: float

    def __str__(self) -> str:
        return (f"transient fit: {self.message}\n{self.table}\nchi2 = {self.chi2:.4g} on "
                f"{self.dof} dof (residual variance {self.residual_variance:.3g})")


def _as_series(series) -> piv.CentrelineSeries:
    if isinstance(series, piv.CentrelineSeries):
        return series
    if isinstance(series, (tuple, list)) and len(series) in (3, 4):
        times, points, stderr = series[:3]
        points = np.asarray(points, dtype=float)
        arc = series[3] if len(series) == 4 else np.linspace(0.0, 1.0, points.shape[1]
                                                               if points.ndim == 3 else 2)
        return piv.CentrelineSeries(times=times, points=points, stderr=stderr, arc=arc)
    raise TypeError("series must be a piv.CentrelineSeries or a tuple (times (T,) s, points "
                    f"(T, K, 2) m, stderr (T, K) m[, arc (K,)]), got {type(series).__name__}")


def transient_problem(fil, schedule: FieldSchedule, times, *, height, viscosity, initial=None,
                      initial_shape=None, rtol: float = 1e-7,
                      atol: float = 1e-7) -> TransientProblem:
    """The model of :func:`fit_transient` at save times ``times`` (s), checked; the arguments
    as there. ``trajectory_and_jacobian(problem, zeros(3))`` evaluates it (and its derivatives
    in ln A, ln(h - a), ln M) at the start values: synthetic data, benchmarks."""
    if not isinstance(schedule, FieldSchedule):
        raise TypeError("schedule must be a jaxfil.FieldSchedule (e.g. FieldSchedule.switch_off("
                        f"field, frequency, t_off)), got {type(schedule).__name__}")
    schedule.check("fit_transient: ")
    values = {"bending_modulus": float(fil.bending_modulus), "height": float(height),
              "magnetization": float(fil.magnetization)}
    for name, v in (initial or {}).items():
        if name not in values:
            raise ValueError(f"initial: unknown parameter {name!r} (one of {TRANSIENT_PARAMETERS})")
        values[name] = float(v)
    radius = float(fil.radius)
    for name, v in values.items():
        if not (np.isfinite(v) and v > (radius if name == "height" else 0.0)):
            raise ValueError(f"{name} must be finite and positive (height above the radius "
                             f"{radius:g} m), got {v}")
    check_plausible_length("height", values["height"], "fit_transient: ")
    if not (np.isfinite(viscosity) and viscosity > 0):
        raise ValueError(f"viscosity must be positive (Pa s), got {viscosity}")
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or times.size < 1 or not np.all(np.isfinite(times)) or times[0] < 0 \
            or np.any(np.diff(times) < 0):
        raise ValueError("times must be a non-empty, finite, non-decreasing (T,) array from 0 on "
                         "(s)")
    n = fil.n_segments
    if initial_shape is None:
        shape, use = np.zeros((n + 1, 3)), False
    else:
        shape, use = np.asarray(initial_shape, dtype=float), True
        if shape.shape != (n + 1, 3) or not np.all(np.isfinite(shape)):
            raise ValueError(f"initial_shape must be finite nodes of shape ({n + 1}, 3) (m), got "
                             f"{shape.shape}")
    vector = jnp.asarray([values[k] for k in TRANSIENT_PARAMETERS])
    transform = Transform(kind=jnp.full(3, KIND_LOWER), lower=jnp.asarray([0.0, radius, 0.0]),
                          upper=jnp.full(3, np.inf), reference=vector, scale=jnp.ones(3))
    return TransientProblem(jnp.asarray(times), vector, transform, fil, schedule,
                            jnp.asarray(float(viscosity)), jnp.asarray(shape), jnp.asarray(use),
                            _steady_possible(schedule), float(rtol), float(atol))


def fit_transient(series, fil, schedule: FieldSchedule, *, height, viscosity,
                  free=("bending_modulus",), initial=None, initial_shape=None,
                  absolute_sigma: bool = False,
                  confidence: float = 0.95, rtol: float = 1e-7, atol: float = 1e-7,
                  max_steps: int = 100, xtol: float = 1e-8) -> TransientFit:
    """Fit A (and h, M) to a time series of centre lines through :func:`jaxfil.simulate`.

    **Arguments:**
    - `series`: a :class:`piv.CentrelineSeries` (times (T,) s from the schedule's t = 0, points
      (T, K, 2) m in the lab frame at arc fractions ``arc``, stderr (T, K) m), or a tuple
      ``(times, points, stderr[, arc])`` (arc default: K points equally spaced tip to tip).
    - `fil`: the :class:`jaxfil.Filament` (length, radius, N; its A and M are the start values of
      free ones and the values of fixed ones).
    - `schedule`: the :class:`jaxfil.FieldSchedule` of the measurement, e.g.
      ``FieldSchedule.switch_off(field, frequency, t_off)``; the filament is in the steady state of
      its initial field at t = 0 (see :func:`transient_solution`), in the lab orientation its phase
      gives.
    - `height` (m): the known height (e.g. from :func:`inverse.fit_height`) or the start value when
      ``"height"`` is free; `viscosity` (Pa s).
    - `free`: names from ``("bending_modulus", "height", "magnetization")``.
    - `initial`: ``{name: start value}`` overriding the values of `fil` / `height`.
    - `initial_shape`: (N+1, 3) nodes (m) at t = 0 instead of the steady state (e.g. a known
      bent shape); default the steady state of the schedule's initial field.
    - `absolute_sigma`, `confidence`: as for :func:`inverse.fit`.
    - `rtol`, `atol`: the simulation's tolerances; `max_steps`: most model evaluations;
      `xtol`: relative change of the parameters (and of the loss) at which LM stops.

    Optimiser: Levenberg-Marquardt (MINPACK, ``scipy.optimize.least_squares``) on the host,
    each evaluation one call of the compiled :func:`trajectory_and_jacobian`. Not optimistix's LM
    in one program as :func:`inverse.fit` does: that traces the ODE solve three to four times
    (primal, the linearisation inside the loop, the final Jacobian) and compiled for ~200 s at
    N = 16 (2 cores at load 8) against ~60 s for the one Jacobian program; the loop's own cost
    is nothing next to a solve.

    **Returns:** a :class:`TransientFit`.
    """
    series = _as_series(series)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    free = (free,) if isinstance(free, str) else tuple(free)
    if not free or len(set(free)) != len(free) or any(n not in TRANSIENT_PARAMETERS for n in free):
        raise ValueError(f"free must be distinct names from {TRANSIENT_PARAMETERS}, got {free}")
    problem = transient_problem(fil, schedule, series.times, height=height, viscosity=viscosity,
                                initial=initial, initial_shape=initial_shape, rtol=rtol,
                                atol=atol)
    if series.points.shape[0] != problem.times.shape[0]:
        raise ValueError("series points and times disagree in length")
    index = np.array(sorted(TRANSIENT_PARAMETERS.index(n) for n in free))
    names = tuple(TRANSIENT_PARAMETERS[i] for i in index)
    n_free = len(names)
    lower = np.asarray(problem.transform.lower)[index]

    def full(theta):
        """The (3,) coordinates: the free ones from theta, the fixed ones at their values."""
        out = np.zeros(3)
        out[index] = theta
        return out
    interp = _arc_matrix(series.arc, fil.n_segments)
    pts, se = np.array(series.points), np.array(series.stderr)
    cache = {}

    def evaluate(theta):
        key = tuple(np.asarray(theta, dtype=float))
        if key not in cache:
            cache.clear()
            nodes, jac, ok = trajectory_and_jacobian(problem, jnp.asarray(full(key)))
            model = np.einsum("kn,tnd->tkd", interp, np.asarray(nodes))
            d_model = np.einsum("kn,tndp->tkdp", interp, np.asarray(jac)[..., index])
            ok = bool(ok) and np.all(np.isfinite(model)) and np.all(np.isfinite(d_model))
            cache[key] = (model, d_model, ok)
        return cache[key]

    # Which tip comes first, per frame, at the start values (reversing the points).
    start, _, ok = evaluate(np.zeros(n_free))
    if not ok:
        raise ValueError("fit_transient: the model cannot be evaluated at the start values (no "
                         "steady state in the schedule's initial field, or the solver failed)")
    forward = np.sum((start - pts) ** 2, axis=(1, 2))
    backward = np.sum((start[:, ::-1] - pts) ** 2, axis=(1, 2))
    flipped = backward < forward
    if np.any(flipped) and not np.allclose(series.arc, 1.0 - series.arc[::-1]):
        raise ValueError("fit_transient: frames run from the other tip, and the arc fractions are "
                         "not symmetric; order every frame from the same tip")
    pts[flipped] = pts[flipped, ::-1]
    se[flipped] = se[flipped, ::-1]

    def residuals(theta):
        model, _, ok = evaluate(theta)
        if not ok:  # a trial step where the model has no solution: rejected by the trust region
            return np.full(pts.size, _lsq.FAILED_RESIDUAL)
        return ((model - pts) / se[..., None]).ravel()

    def jacobian(theta):
        _, d_model, ok = evaluate(theta)
        return (d_model / se[..., None, None]).reshape(pts.size, n_free) if ok else \
            np.zeros((pts.size, n_free))

    out = least_squares(residuals, np.zeros(n_free), jacobian, method="lm", xtol=xtol,
                        ftol=xtol, gtol=1e-10, max_nfev=max_steps)
    theta = out.x
    model, _, ok = evaluate(theta)
    r, jac = residuals(theta), jacobian(theta)
    converged = bool(out.success and ok)
    message = (f"converged in {out.nfev} evaluations ({out.message})" if converged
               else f"transient fit did not converge: {out.message}"
               + ("" if ok else " (the model failed at the last point)"))
    n_steps = int(out.nfev)

    def transform_of(t):
        t = jnp.asarray(full(np.asarray(t)))
        return (problem.transform.to_value(t)[index],
                problem.transform.derivative(t)[index])

    labels = coordinate_labels(names, [KIND_LOWER] * n_free,
                               ["gap" if n == "height" else "" for n in names])
    st = statistics(jac, r, theta, transform_of, names, labels, (lower, np.full(n_free, np.inf)),
                    n_data=r.size, absolute_sigma=absolute_sigma, confidence=confidence)
    fitted = np.asarray(problem.transform.to_value(jnp.asarray(full(theta))))
    params = dict(zip(TRANSIENT_PARAMETERS, (float(v) for v in fitted)))
    stderr = {n: 0.0 for n in TRANSIENT_PARAMETERS}
    ci = {n: (params[n], params[n]) for n in TRANSIENT_PARAMETERS}
    for k, n in enumerate(names):
        stderr[n] = float(st.stderr[k])
        ci[n] = (float(st.ci_lower[k]), float(st.ci_upper[k]))
    table = ParameterTable(names, np.asarray(st.estimate), np.asarray(st.stderr),
                           np.asarray(st.t_value), np.asarray(st.p_value),
                           np.asarray(st.ci_lower), np.asarray(st.ci_upper),
                           tuple(_UNITS[n] for n in names), st.dof, confidence)
    return TransientFit(params=params, stderr=stderr, ci=ci, table=table, names=names,
                        covariance=np.asarray(st.covariance), correlation=np.asarray(st.correlation),
                        model=model, residuals=pts - model, flipped=flipped, converged=converged,
                        message=message, n_steps=n_steps, chi2=float(st.chi2),
                        dof=int(st.dof), residual_variance=float(st.residual_variance),
                        n_data=int(r.size), identifiability=st.identifiability, free=names,
                        units=dict(_UNITS), confidence=confidence)

