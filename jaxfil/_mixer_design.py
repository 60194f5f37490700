"""Mixer design by gradient: a pumping measure as a pure function of the design, and its optimum.

The measure (:func:`mixing_measure`) is the axial flux through a disk above the filament, or that
flux per dissipated power, as a differentiable function of the filament, field, frequency and
height: ``steady_state`` (implicit adjoint) followed by :func:`axial_flux`. The disk moves with the
design: its height above the filament's plane and its radius are given in units of the length L.

:func:`optimize_mixer` maximises it with optimistix's BFGS over chosen variables in a box. Each
variable is mapped to the real line through its logarithm and a logistic function, so every
iterate lies inside the box. The frequency's upper bound is, in addition, a fraction
``step_out_margin`` of the rigid-rod step-out frequency f_c = 12 mu0 M H / (2 pi zeta_perp L^2)
evaluated at the other variables' current values: the iterates never leave the synchronous regime
(the flexible filament 0 steps out at about 0.92-0.96 f_c), so no solve fails inside the search.
Should one fail anyway, the objective there is a large penalty that the line search rejects.

The BFGS loop and the gradient and Hessian at the optimum are one module-level compiled program
(:func:`_optimise`) over a pytree of every number (filament, start, box, disk, margin), with only
the choices and shapes static (:class:`_Spec`): a second call with the same variables, measure,
node counts and N reuses it.
"""

from __future__ import annotations

import dataclasses
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ._checks import check_steady_state_inputs, is_traced, jit_host_checked
from ._filament import Filament
from ._mixing import N_ANGULAR, N_RADIAL, axial_flux, dissipated_power
from ._model import model_scales, rigid_step_out_frequency
from ._steady import SteadyState, SteppedOutError, _check_configuration, steady_state

VARIABLES = ("frequency", "field", "length", "height")
MEASURES = ("axial_flux", "flux_per_power")


def _check_measure(measure):
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")


def mixing_measure(fil: Filament, field, frequency, height, viscosity, *,
                   measure: str = "axial_flux", disk_offset: float = 0.25,
                   disk_radius: float = 0.5, n_radial: int = N_RADIAL,
                   n_angular: int = N_ANGULAR, throw: bool = True
                   ) -> tuple[Float[Array, ""], SteadyState]:
    """A pumping measure of the steadily rotating filament, differentiable in every input.

    **Arguments:**
    - `fil`, `field` (T), `frequency` (Hz), `height` (m, finite), `viscosity` (Pa s): as for
      :func:`steady_state`.
    - `measure`: ``"axial_flux"``: the upward flux (m^3/s) through the disk; ``"flux_per_power"``:
      that flux divided by :func:`dissipated_power` (m^3/J), the volume pumped per energy spent.
    - `disk_offset`: the disk's height above the filament's plane, in units of L (default L/4).
    - `disk_radius`: its radius, in units of L (default L/2, about where the upward flux of the
      recirculating cell peaks for the paper's filament 0).
    - `n_radial`, `n_angular`: the disk rule (:func:`axial_flux`).
    - `throw`: passed to :func:`steady_state`; with ``throw=False`` check ``state.converged``.

    **Returns:** ``(value, state)``.
    """
    _check_measure(measure)
    state = steady_state(fil, field, frequency, height, viscosity, throw=throw)
    length = fil.length
    q = axial_flux(state, state.height + disk_offset * length, disk_radius * length,
                   n_radial=n_radial, n_angular=n_angular)
    if measure == "flux_per_power":
        q = q / dissipated_power(state)
    return q, state


def axial_flux_of_parameters(params: dict, fil: Filament, field, frequencies, viscosity, *,
                             disk_offset: float = 0.25, disk_radius: float = 0.5,
                             n_radial: int = N_RADIAL, n_angular: int = N_ANGULAR,
                             throw: bool = True) -> Float[Array, " F"]:
    """Predicted axial flux (m^3/s) of a fitted filament, one value per frequency.

    A pure function of the parameter dict of a fit (``inverse.fit(...).params``): keys
    ``"height"`` (one per frequency, or a scalar), and optionally ``"bending_modulus"``,
    ``"magnetization"``, ``"length"``, ``"radius"`` (otherwise `fil`'s). So the delta method
    gives its standard error: ``inverse.propagate(res, lambda p: axial_flux_of_parameters(p,
    fil, field, frequencies, viscosity, throw=False))``. The disk is that of
    :func:`mixing_measure`.

    **Arguments:**
    - `params`, `fil`, `field` (T), `frequencies` (F,) Hz, `viscosity` (Pa s): the model.
    - `disk_offset`, `disk_radius`, `n_radial`, `n_angular`: see :func:`mixing_measure`.
    - `throw`: how a missing steady state (above step-out) or a bad input is reported.
      Called eagerly (no argument traced), the inputs are checked on the host either way (a
      ``ValueError`` naming the argument) and one compiled program without host callbacks runs,
      which JAX's persistent compilation cache can store; then ``throw=True`` raises
      :class:`SteppedOutError` naming the frequencies without a steady state, ``throw=False``
      returns NaN there. Under a trace (``jit``, ``vmap``, ``grad``, ``jacfwd``, e.g. inside
      :func:`inverse.propagate`): ``throw=True`` keeps the checks as ``eqx.error_if`` inside the
      program (it raises at run time; such a program is compiled again in every process),
      ``throw=False`` traces the same callback-free program: NaN where there is no steady state,
      and the inputs are not checked (check them first: an eager call or
      :func:`check_flux_of_parameters`, then :func:`raise_if_stepped_out` on the values).

    **Returns:** (F,) m^3/s, upward positive.
    """
    fil, field, frequencies, heights, viscosity, disk_offset, disk_radius = _flux_inputs(
        params, fil, field, frequencies, viscosity, disk_offset, disk_radius)
    eager = not is_traced(fil, field, frequencies, heights, viscosity, disk_offset, disk_radius)
    if eager:
        _check_flux_inputs(fil, field, frequencies, heights, viscosity, disk_offset, disk_radius)
    # Traced with throw=True: the program keeps its eqx.error_if checks (a user's jit raises);
    # otherwise one callback-free program, NaN where there is no steady state.
    traced_throw = bool(throw) and not eager
    flux = _flux_per_frequency(fil, field, frequencies, heights, viscosity, disk_offset,
                               disk_radius, int(n_radial), int(n_angular), traced_throw,
                               checked_on_host=not traced_throw)
    if eager and throw:
        raise_if_stepped_out(frequencies, heights, flux)
    return flux


def check_flux_of_parameters(params: dict, fil: Filament, field, frequencies, viscosity, *,
                             disk_offset: float = 0.25, disk_radius: float = 0.5) -> None:
    """On the host, the input checks of an eager :func:`axial_flux_of_parameters` call, without
    running it: for a caller that evaluates it under a trace with ``throw=False`` (e.g. in
    :func:`inverse.propagate`) and then calls :func:`raise_if_stepped_out` on the values.
    Raises ``ValueError`` naming the argument."""
    _check_flux_inputs(*_flux_inputs(params, fil, field, frequencies, viscosity, disk_offset,
                                     disk_radius))


def raise_if_stepped_out(frequencies, heights, flux) -> None:
    """Raise :class:`SteppedOutError` naming the (frequency (Hz), height (m)) pairs where `flux`
    is not finite: no rigidly co-rotating state (above step-out)."""
    frequencies = np.atleast_1d(np.asarray(frequencies, dtype=float))
    heights = np.broadcast_to(np.asarray(heights, dtype=float), frequencies.shape)
    bad = ~np.isfinite(np.asarray(flux))
    if bad.any():
        raise SteppedOutError(
            "axial_flux_of_parameters: no rigidly co-rotating state at "
            + ", ".join(f"f = {f:g} Hz, h = {h:.3g} m" for f, h in
                        zip(frequencies[bad], heights[bad]))
            + " (above step-out?)")


def _flux_inputs(params, fil, field, frequencies, viscosity, disk_offset, disk_radius):
    """The arguments of the flux program from a fit's params dict: float arrays, the heights
    broadcast to the frequencies, the fitted entries in the filament."""
    # Other entries of a fit (e.g. nuisance angle offsets) do not change the flow: ignored.
    if "height" not in params:
        raise ValueError("params must contain 'height' (m), one per frequency or a scalar")
    frequencies = jnp.atleast_1d(jnp.asarray(frequencies, dtype=float))
    heights = jnp.broadcast_to(jnp.asarray(params["height"], dtype=float), frequencies.shape)
    changes = {k: params[k] for k in _FIT_PARAMETERS if k in params}
    fil = fil.replace(**{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})
    fil = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), fil)
    field, viscosity, disk_offset, disk_radius = (
        jnp.asarray(v, dtype=float) for v in (field, viscosity, disk_offset, disk_radius))
    return fil, field, frequencies, heights, viscosity, disk_offset, disk_radius


#: The entries of a fit's parameter dict that change the filament (besides the heights).
_FIT_PARAMETERS = ("bending_modulus", "magnetization", "length", "radius")


def _check_flux_inputs(fil, field, frequencies, heights, viscosity, disk_offset, disk_radius):
    """On the host, what the traced checks of the flux program would check: plausible units, a
    rotating field, a valid drag law at every height, a disk of positive radius clear of the
    filament."""
    where = "axial_flux_of_parameters: "
    heights = np.asarray(heights)
    check_steady_state_inputs(field, np.asarray(frequencies), heights, where=where)
    if not np.all(np.isfinite(heights)):
        raise ValueError(f"{where}heights must be finite (m), got {heights}: the disk is placed "
                         "relative to the filament")
    _check_configuration(fil, heights, viscosity, None)
    if not float(disk_radius) > 0:
        raise ValueError(f"{where}disk_radius must be positive (units of L), got "
                         f"{float(disk_radius)}")
    if not abs(float(disk_offset) * float(fil.length)) > float(fil.radius):
        raise ValueError(f"{where}the disk {float(disk_offset)} L above the filament cuts through "
                         f"it (radius {float(fil.radius):g} m, length {float(fil.length):g} m)")
    if np.any(heights + float(disk_offset) * float(fil.length) < 0):
        raise ValueError(f"{where}the disk {float(disk_offset)} L above the filament lies below "
                         f"the wall at heights {heights} m")


def _flux_per_frequency_traced(fil, field, frequencies, heights, viscosity, disk_offset,
                               disk_radius, n_radial, n_angular, throw):
    """The flux at each (frequency, height), one vmapped solve; NaN where there is no steady
    state (``throw=False``) or an ``eqx.error_if`` there (``throw=True``)."""
    def one(f, h):
        q, state = mixing_measure(fil, field, f, h, viscosity, disk_offset=disk_offset,
                                  disk_radius=disk_radius, n_radial=n_radial,
                                  n_angular=n_angular, throw=throw)
        return jnp.where(state.converged, q, jnp.nan)
    return jax.vmap(one)(frequencies, heights)


# Compiled once per shape and mode: `checked_on_host=True` (an eager call that checked its
# inputs, or throw=False) holds no eqx.error_if, so JAX's persistent cache stores it; with the
# callbacks it was refused and every `jaxfil demo` compiled it again (~30 s on 2 cores).
_flux_per_frequency = jit_host_checked(_flux_per_frequency_traced, default=False)


class MixerDesign(eqx.Module):
    """The result of :func:`optimize_mixer` (SI units).

    **Fields:**
    - `variables`: the names optimised over, in order.
    - `optimum`: dict name -> value at the optimum.
    - `value`: the measure there; `start_value`: at the starting design.
    - `gradient`: dict name -> d value / d variable at the optimum (zero at an interior optimum,
      pointing out of the box where the optimum is on a bound).
    - `elasticity`: dict name -> d ln(value) / d ln(variable): the relative sensitivity.
    - `hessian`: (k, k) second derivatives d^2 value / d ln x_i d ln x_j at the optimum (central
      differences of the autodiff gradient); negative definite at an interior maximum.
    - `at_bound`: dict name -> whether the variable ended within 0.1 % (in log) of a bound
      (for the frequency: of its box or of the step-out bound).
    - `frequency_bound`: the step-out bound ``step_out_margin * f_c`` at the optimum (Hz).
    - `state`: the :class:`SteadyState` at the optimum.
    - `converged`: BFGS succeeded and the state at the optimum converged.
    - `n_steps`: BFGS iterations.
    """

    variables: tuple[str, ...] = eqx.field(static=True)
    optimum: dict
    value: Float[Array, ""]
    start_value: Float[Array, ""]
    gradient: dict
    elasticity: dict
    hessian: Float[Array, "k k"]
    at_bound: dict
    frequency_bound: Float[Array, ""]
    state: SteadyState
    converged: Bool[Array, ""]
    n_steps: Array


def _design(base, names, x):
    """The full design dict from the base values and the optimised ones (x in order of names)."""
    design = dict(base)
    design.update(zip(names, x))
    return design


def _gradient_and_value(fn):
    """``x -> (grad fn(x)[0], fn(x))`` for ``fn`` returning ``(scalar, aux)``."""
    def wrapped(x):
        (value, aux), grad = jax.value_and_grad(fn, has_aux=True)(x)
        return grad, (value, aux)
    return wrapped


def _step_out_bound(fil, design, viscosity, margin):
    f = fil.replace(length=design["length"])
    sc = model_scales(f, design["field"], design["height"], viscosity)
    return margin * rigid_step_out_frequency(f, design["field"], sc.zeta_perp)


@dataclasses.dataclass(frozen=True)
class _Spec:
    """The static part of an optimisation (choices and shapes): one compilation per value."""

    variables: tuple[str, ...]
    measure: str
    n_radial: int
    n_angular: int
    rtol: float
    atol: float
    max_steps: int

    @property
    def others(self):
        return tuple(v for v in self.variables if v != "frequency")


# Everything numeric (the filament, the base design, the box in log, the disk, the margin, the
# objective's scale) travels in one pytree of arrays `data`, so that a repeated call with other
# values but the same _Spec and shapes reuses the compiled programs below.
def _to_design(spec, data, theta):
    """Design dict from the unconstrained variables: log-logistic in each box, the frequency's
    upper end the step-out bound at the other variables' current values."""
    design = dict(data["base"])
    for i, name in enumerate(spec.others):
        lo, hi = data["log_lo"][i], data["log_hi"][i]
        design[name] = jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(theta[spec.variables.index(name)]))
    if "frequency" in spec.variables:
        f_lo = data["f_lo"]
        bound = _step_out_bound(data["fil"], design, data["viscosity"], data["margin"])
        upper = jnp.maximum(jnp.minimum(data["f_hi"], bound), f_lo * (1.0 + 1e-9))
        s = jax.nn.sigmoid(theta[spec.variables.index("frequency")])
        design["frequency"] = jnp.exp(jnp.log(f_lo) + (jnp.log(upper) - jnp.log(f_lo)) * s)
    return design


def _measure_of(spec, data, design):
    return mixing_measure(data["fil"].replace(length=design["length"]), design["field"],
                          design["frequency"], design["height"], data["viscosity"],
                          measure=spec.measure, disk_offset=data["disk_offset"],
                          disk_radius=data["disk_radius"], n_radial=spec.n_radial,
                          n_angular=spec.n_angular, throw=False)


@eqx.filter_jit
def _start(spec, data, theta):
    return _measure_of(spec, data, _to_design(spec, data, theta))


def _objective(theta, args):
    spec, data = args
    value, state = _measure_of(spec, data, _to_design(spec, data, theta))
    # A failed solve (not expected below the margin) is a high value the line search rejects.
    return jnp.where(state.converged, -value / data["scale"], 10.0)


@eqx.filter_jit
def _optimise(spec, data, theta0):
    """BFGS from theta0, then the autodiff gradient at the optimum and at +-1e-3 in each log
    variable (for the Hessian by central differences of the gradient), vmapped."""
    solver = optx.BFGS(rtol=spec.rtol, atol=spec.atol)
    sol = optx.minimise(_objective, solver, theta0, args=(spec, data),
                        max_steps=spec.max_steps, throw=False)
    best = _to_design(spec, data, sol.value)
    log_best = jnp.log(jnp.stack([best[v] for v in spec.variables]))

    def value_of_log(log_x):
        return _measure_of(spec, data, _design(data["base"], spec.variables, jnp.exp(log_x)))

    k = len(spec.variables)
    shifts = jnp.concatenate([jnp.zeros((1, k)), _HESSIAN_STEP * jnp.eye(k),
                              -_HESSIAN_STEP * jnp.eye(k)])
    grads, (values, states) = jax.vmap(_gradient_and_value(value_of_log))(log_best + shifts)
    return sol.result, sol.stats["num_steps"], log_best, grads, values, states


_HESSIAN_STEP = 1e-3


def optimize_mixer(fil: Filament, field, frequency, height, viscosity, *,
                   variables=("frequency",), bounds: dict | None = None,
                   measure: str = "axial_flux", disk_offset: float = 0.25,
                   disk_radius: float = 0.5, step_out_margin: float = 0.85,
                   rtol: float = 1e-7, atol: float = 1e-7, max_steps: int = 60,
                   n_radial: int = N_RADIAL, n_angular: int = N_ANGULAR) -> MixerDesign:
    """Maximise a pumping measure over chosen design variables, below step-out.

    **Arguments:**
    - `fil`, `field` (T), `frequency` (Hz), `height` (m), `viscosity` (Pa s): the starting design;
      the variables not optimised keep these values.
    - `variables`: names among ``"frequency"``, ``"field"``, ``"length"``, ``"height"``.
    - `bounds`: dict name -> ``(low, high)`` (SI, both > 0) for every variable; the frequency's
      may be left out (then 1e-3 f_c ... the step-out bound). A start outside its box is moved
      just inside it.
    - `measure`, `disk_offset`, `disk_radius`, `n_radial`, `n_angular`: see
      :func:`mixing_measure`.
    - `step_out_margin`: the frequency stays below this fraction of the rigid-rod step-out
      frequency at the current field, length and height.
    - `rtol`, `atol`, `max_steps`: optimistix BFGS's tolerances (on the normalised objective and
      the unconstrained variables) and iteration limit.

    **Returns:** a :class:`MixerDesign` (the optimum, the measure, its gradient, elasticities and
    Hessian there).

    **Raises:** ``ValueError`` for an unknown variable or measure, a missing or empty box, or
    a frequency box entirely above the step-out bound (or, with the frequency fixed, a box of the
    other variables that takes the frequency above it somewhere).
    """
    _check_measure(measure)
    variables = tuple(variables)
    bad = [v for v in variables if v not in VARIABLES]
    if bad or not variables or len(set(variables)) != len(variables):
        raise ValueError(f"variables must be distinct names among {VARIABLES}, got {variables}")
    if not 0.0 < step_out_margin < 1.0:
        raise ValueError(f"step_out_margin must lie in (0, 1), got {step_out_margin}")
    if is_traced(fil, field, frequency, height, viscosity):
        raise ValueError("optimize_mixer runs an optimisation loop; call it outside jit/vmap")
    bounds = dict(bounds or {})
    base = {"frequency": jnp.asarray(frequency, dtype=float), "field": jnp.asarray(field, float),
            "length": jnp.asarray(fil.length, dtype=float),
            "height": jnp.asarray(height, dtype=float)}
    if not bool(jnp.isfinite(base["height"])):
        raise ValueError("height must be finite: the disk is placed relative to the filament")
    for name in variables:
        if name == "frequency" and name not in bounds:
            continue
        if name not in bounds:
            raise ValueError(f"bounds must give (low, high) for the variable {name!r}")
        lo, hi = (float(v) for v in bounds[name])
        if not (0 < lo < hi < np.inf):
            raise ValueError(f"bounds[{name!r}] must be 0 < low < high < inf, got {bounds[name]}")
    if "height" in variables and bounds["height"][0] <= float(fil.radius):
        raise ValueError(f"bounds['height'] must lie above the radius {float(fil.radius)} m")
    eta = jnp.asarray(viscosity, dtype=float)

    # The step-out frequency is monotonic in field, length and height: its extremes over the box
    # are at the corners.
    others = [v for v in variables if v != "frequency"]
    corners = [_step_out_bound(fil, _design(base, others, jnp.asarray(c, dtype=float)), eta,
                               step_out_margin)
               for c in itertools.product(*[bounds[v] for v in others])] if others else [
        _step_out_bound(fil, base, eta, step_out_margin)]
    f_min, f_max = float(min(corners)), float(max(corners))
    if "frequency" in variables:
        f_lo, f_hi = (float(v) for v in bounds.get("frequency", (1e-3 * f_max, np.inf)))
        if f_lo >= f_max:
            raise ValueError(
                f"the frequency box starts at {f_lo} Hz, above the step-out bound everywhere in "
                f"the box of the other variables (at most {step_out_margin} x f_c = {f_max:.4g} "
                "Hz, f_c the rigid-rod step-out frequency): lower the frequency bounds")
    elif float(base["frequency"]) >= f_min:
        raise ValueError(
            f"the fixed frequency {float(base['frequency'])} Hz is above the step-out bound "
            f"({step_out_margin} x f_c = {f_min:.4g} Hz) somewhere in the box of {others}: "
            "lower the frequency or narrow the box")

    spec = _Spec(variables=variables, measure=measure, n_radial=int(n_radial),
                 n_angular=int(n_angular), rtol=float(rtol), atol=float(atol),
                 max_steps=int(max_steps))
    box = [tuple(np.log(float(v)) for v in bounds[name]) for name in others]
    data = {"fil": jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), fil),
            "base": base, "viscosity": eta,
            "log_lo": jnp.asarray([lo for lo, _ in box], dtype=float).reshape(len(others)),
            "log_hi": jnp.asarray([hi for _, hi in box], dtype=float).reshape(len(others)),
            "f_lo": jnp.asarray(f_lo if "frequency" in variables else 1.0, dtype=float),
            "f_hi": jnp.asarray(f_hi if "frequency" in variables else np.inf, dtype=float),
            "margin": jnp.asarray(step_out_margin, dtype=float),
            "disk_offset": jnp.asarray(disk_offset, dtype=float),
            "disk_radius": jnp.asarray(disk_radius, dtype=float),
            "scale": jnp.asarray(1.0)}

    # Starting point inside the box (logit of the fractional log position).
    def logit_of(value, lo, hi):
        frac = (np.log(value) - np.log(lo)) / (np.log(hi) - np.log(lo))
        frac = float(np.clip(frac, 1e-3, 1.0 - 1e-3))
        return np.log(frac / (1.0 - frac))

    theta0 = np.zeros(len(variables))
    for name in others:
        theta0[variables.index(name)] = logit_of(float(base[name]), *bounds[name])
    if "frequency" in variables:
        start = _to_design(spec, data, jnp.asarray(theta0))
        upper = min(f_hi, float(_step_out_bound(fil, start, eta, step_out_margin)))
        theta0[variables.index("frequency")] = logit_of(float(base["frequency"]), f_lo, upper)
    theta0 = jnp.asarray(theta0)
    start_value, start_state = _start(spec, data, theta0)
    if not bool(start_state.converged):
        raise ValueError("the starting design has no steady state; start at a lower frequency")
    data["scale"] = jnp.abs(start_value)

    result, n_steps, log_best, grads, values, states = _optimise(spec, data, theta0)
    k = len(variables)
    g = grads[0]
    value = values[0]
    state = jax.tree_util.tree_map(lambda leaf: leaf[0], states)
    hessian = (grads[1:k + 1] - grads[k + 1:]) / (2 * _HESSIAN_STEP)
    hessian = 0.5 * (hessian + hessian.T)
    x_best = jnp.exp(log_best)
    best = _design(base, variables, x_best)
    f_bound = _step_out_bound(fil, best, eta, step_out_margin)
    at_bound = {}
    for name in variables:
        if name == "frequency":
            upper = min(f_hi, float(f_bound))
            lo, hi = np.log(f_lo), np.log(upper)
        else:
            lo, hi = (np.log(float(v)) for v in bounds[name])
        x = np.log(float(best[name]))
        at_bound[name] = bool(min(x - lo, hi - x) < 1e-3 * (hi - lo))
    return MixerDesign(
        variables=variables, optimum={v: best[v] for v in variables}, value=value,
        start_value=start_value, gradient={v: g[i] / x_best[i] for i, v in enumerate(variables)},
        elasticity={v: g[i] / value for i, v in enumerate(variables)}, hessian=hessian,
        at_bound=at_bound, frequency_bound=f_bound,
        state=state, converged=(result == optx.RESULTS.successful) & state.converged,
        n_steps=n_steps)
