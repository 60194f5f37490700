"""The optimisers: Levenberg-Marquardt (optimistix) and scalar-loss paths (optax), robust losses.

Both work on a residual function ``fn(theta, args) -> (r, aux)`` returning normalised residuals
``r`` (model minus data over standard error, 0 where a component is not used) and a dict ``aux``
whose ``aux["ok"]`` says whether every inner solve (steady state, drag law) succeeded. Where
``ok`` is false the residuals are replaced by a huge constant: a trial step into a region where
the model has no solution then looks like a catastrophic increase of the loss and is rejected by
the trust region (LM) or the line search (L-BFGS), instead of aborting the fit with NaN.

For the same reason the model is traced without the input checks' ``eqx.error_if`` callbacks
(:func:`jaxfil._checks.host_checked`), and the optimisers run with ``throw=False``: a failure is a
status code checked on the host, and the compiled fit holds no host callback, so JAX's persistent
compilation cache can store it (a second process loads it instead of compiling again).

Everything here is a pure function of arrays, so a fit can be vmapped over independent items.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxfil._checks import host_checked_call

LOSSES = ("linear", "huber", "cauchy")
METHODS = ("lm", "lbfgs", "adam")

# Residual used for a failed inner solve: big enough that any trial step into it is rejected, small
# enough that 0.5 * n * BIG**2 stays finite for any realistic number of residuals.
FAILED_RESIDUAL = 1e8


def check_loss(loss: str, f_scale: float) -> None:
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not (float(f_scale) > 0 and jnp.isfinite(f_scale)):
        raise ValueError(f"f_scale must be positive, got {f_scale!r}")


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def rho(z, loss: str, c):
    """Robust loss of squared residuals z = r^2 (units of sigma^2), ``rho(z) ~ z`` for small z.

    ``linear``: z. ``huber``: z inside |r| <= c, 2 c |r| - c^2 outside. ``cauchy``:
    c^2 ln(1 + z / c^2).
    """
    if loss == "linear":
        return z
    if loss == "huber":
        safe = jnp.where(z > c**2, z, c**2)
        return jnp.where(z <= c**2, z, 2.0 * c * jnp.sqrt(safe) - c**2)
    return c**2 * jnp.log1p(z / c**2)


def rho_prime(z, loss: str, c):
    """d rho / d z: the iteratively-reweighted-least-squares weight of each residual."""
    if loss == "linear":
        return jnp.ones_like(z)
    if loss == "huber":
        safe = jnp.where(z > c**2, z, c**2)
        return jnp.where(z <= c**2, 1.0, c / jnp.sqrt(safe))
    return 1.0 / (1.0 + z / c**2)


def robust_residuals(r, loss: str, c):
    """Residuals g with ``g^2 = rho(r^2)`` and ``g ~ r`` near 0 (smooth), for least squares."""
    if loss == "linear":
        return r
    z = r**2
    small = z < 1e-12 * c**2
    zs = jnp.where(small, 1.0, z)
    ratio = jnp.where(small, 1.0 - 0.5 * z / c**2 * (loss == "cauchy"), rho(zs, loss, c) / zs)
    return r * jnp.sqrt(ratio)


def guarded(fn):
    """``fn`` with failed evaluations replaced by :data:`FAILED_RESIDUAL` residuals.

    ``fn(theta, args) -> (r, aux)`` with ``aux["ok"]`` a boolean array (one flag per inner solve);
    the wrapped function returns ``(r_guarded, aux)`` with ``aux["ok"]`` also false where ``r``
    is not finite.
    """

    def wrapped(theta, args):
        r, aux = fn(theta, args)
        ok = jnp.all(aux["ok"]) & jnp.all(jnp.isfinite(r))
        aux = dict(aux, ok=jnp.asarray(aux["ok"]) & ok)
        return jnp.where(ok, r, FAILED_RESIDUAL), aux

    return wrapped


class SolverOutcome(eqx.Module):
    """What an optimiser returns (arrays only, so it can be vmapped and jitted).

    - `theta`: final unconstrained coordinates (the last accepted point).
    - `residuals`: (n,) normalised residuals there (not robustified).
    - `jacobian`: (n, p) their forward-mode Jacobian there.
    - `aux`: the residual function's auxiliary output there (``aux["ok"]``: inner solves).
    - `success`: the optimiser reached its tolerance and the model exists at `theta`.
    - `n_steps`: iterations taken.
    - `code`: 0 success, 1 max steps reached, 2 other optimiser failure, 3 model failed.
    """

    theta: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    aux: dict
    success: jax.Array
    n_steps: jax.Array
    code: jax.Array


def _finish(safe, theta, args):
    """Residuals, Jacobian and aux at the final point, from one forward-mode pass."""
    def both(th):
        r, aux = safe(th, args)
        return r, (r, aux)

    jac, (r, aux) = jax.jacfwd(both, has_aux=True)(theta)
    return r, jac, aux


def lm_solve(fn, theta0, args, *, loss="linear", f_scale=1.0, rtol=1e-8, atol=1e-8,
             max_steps=100) -> SolverOutcome:
    """Levenberg-Marquardt (``optimistix.LevenbergMarquardt``) with forward-mode Jacobians, the
    model traced once.

    **Arguments:**
    - `fn`: ``fn(theta, args) -> (residuals (n,), aux)`` with ``aux["ok"]`` the inner-solve flags.
    - `theta0`: (p,) start.
    - `args`: pytree passed to ``fn``.
    - `loss`, `f_scale`: robust loss (``rho`` applied through :func:`robust_residuals`).
    - `rtol`, `atol`: optimistix's Cauchy termination tolerances (step and residual change).
    - `max_steps`: iteration limit (optimistix's steps, rejected trials included).

    **Returns:** a :class:`SolverOutcome`. A model that fails at ``theta0`` makes every residual
    :data:`FAILED_RESIDUAL` with zero Jacobian, so LM stays at ``theta0`` and reports code 3.

    optimistix linearises the residual function (``jax.linearize``); the custom JVP below hands
    it the materialised forward-mode Jacobian (``p`` tangents in one batched pass, primal
    included) and carries the raw residuals, their Jacobian and the model's aux as outputs
    without tangents, so the solver's state at the last accepted point already holds everything
    the outcome needs: the model appears once in the compiled program. (The previous version,
    :func:`lm_solve_reference`, evaluated the final Jacobian in a second forward-mode pass, a
    second copy of the model in the program.) The model is also *traced* once: optimistix
    traces the residual function's primal and then its JVP rule, and both evaluate one jaxpr of
    the model and its Jacobian (:func:`jax.closure_convert`; tracing it twice was ~4 of the ~13 s
    of tracing a first joint fit at load ~4). Measured against the hand-written LM in one
    ``lax.while_loop`` that replaced this for a while (``benchmarks/lm_choice.py``, README
    "Fits: compile and warm time"): the same compile time and warm time within noise, so the
    library's solver is used.

    The model is traced inside :func:`jaxfil._checks.host_checked` (see the module docstring).
    """
    return _lm_solve(fn, theta0, args, loss, f_scale, rtol, atol, max_steps)


@host_checked_call
def _lm_solve(fn, theta0, args, loss, f_scale, rtol, atol, max_steps):
    # Imported when a fit is traced: a process that loads its fits' exported programs (a second
    # `jaxfil fit`) never traces one and so skips optimistix's import.
    import optimistix as optx

    safe = guarded(fn)

    def evaluate(theta):
        def both(th):
            r, aux = safe(th, args)
            g = robust_residuals(r, loss, f_scale)
            return (g, r), (g, r, aux)

        (jg, jr), (g, r, aux) = jax.jacfwd(both, has_aux=True)(theta)
        return g, jg, (r, jr, aux)

    # Traced once: optimistix traces the residual function's primal (closure conversion) and
    # then, under `linearize`, its JVP rule; both evaluate this one jaxpr instead of tracing the
    # model (and its forward-mode Jacobian) twice. The same operations, so the same program.
    evaluate_traced, consts = jax.closure_convert(evaluate, theta0)

    # (See the docstring.) The state's aux is that of its last accepted point.
    @jax.custom_jvp
    def residuals(theta):
        g, _, extra = evaluate_traced(theta, *consts)
        return g, extra

    @residuals.defjvp
    def _(primals, tangents):
        (theta,), (t,) = primals, tangents
        g, jg, extra = evaluate_traced(theta, *consts)
        return (g, extra), (jg @ t, jax.tree_util.tree_map(_zero_tangent, extra))

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(lambda theta, _: residuals(theta), solver, theta0, None,
                             has_aux=True, options={"jac": "fwd"}, max_steps=max_steps,
                             throw=False)
    r, jac, aux = sol.state.aux
    ok = jnp.all(aux["ok"])
    success = (sol.result == optx.RESULTS.successful) & ok
    max_reached = sol.result == optx.RESULTS.nonlinear_max_steps_reached
    code = jnp.where(~ok, 3, jnp.where(success, 0, jnp.where(max_reached, 1, 2)))
    return SolverOutcome(sol.value, r, jac, aux, success, sol.stats["num_steps"], code)


def _zero_tangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


def lm_solve_reference(fn, theta0, args, *, loss="linear", f_scale=1.0, rtol=1e-8, atol=1e-8,
                       max_steps=100) -> SolverOutcome:
    """:func:`lm_solve` with the final residuals, Jacobian and aux from a second forward-mode
    pass at the solution (the implementation before issue 16; the model traced twice): the
    reference the tests compare :func:`lm_solve` with. Same arguments and outcome."""
    return _lm_solve_optimistix(fn, theta0, args, loss, f_scale, rtol, atol, max_steps)


@host_checked_call
def _lm_solve_optimistix(fn, theta0, args, loss, f_scale, rtol, atol, max_steps):
    import optimistix as optx  # when traced (see _lm_solve)

    safe = guarded(fn)

    def robust(theta):
        return robust_residuals(safe(theta, args)[0], loss, f_scale)

    # optimistix linearises the residual function and, on its first step, applies that linear map
    # to zero-filled placeholder data; a linearised implicit solve (the steady state) then raises
    # inside lineax. Giving the residuals a JVP through the materialised forward-mode Jacobian
    # (p JVPs in one batched pass, primal included) keeps the linear map a plain matrix product.
    @jax.custom_jvp
    def residuals(theta):
        return robust(theta)

    @residuals.defjvp
    def _(primals, tangents):
        (theta,), (t,) = primals, tangents

        def both(th):
            g = robust(th)
            return g, g

        jac, g = jax.jacfwd(both, has_aux=True)(theta)
        return g, jac @ t

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(lambda theta, _: residuals(theta), solver, theta0, None,
                             options={"jac": "fwd"}, max_steps=max_steps, throw=False)
    r, jac, aux = _finish(safe, sol.value, args)
    ok = jnp.all(aux["ok"])
    success = (sol.result == optx.RESULTS.successful) & ok
    max_reached = sol.result == optx.RESULTS.nonlinear_max_steps_reached
    code = jnp.where(~ok, 3, jnp.where(success, 0, jnp.where(max_reached, 1, 2)))
    return SolverOutcome(sol.value, r, jac, aux, success, sol.stats["num_steps"], code)


def scalar_solve(fn, theta0, args, *, method="lbfgs", loss="linear", f_scale=1.0, tol=1e-9,
                 max_steps=500, learning_rate=0.05) -> SolverOutcome:
    """Minimise ``0.5 * sum rho(r^2)`` with optax: L-BFGS with a zoom line search, or Adam.

    **Arguments:**
    - `fn`: ``fn(theta, args) -> (residuals (n,), aux)`` with ``aux["ok"]``.
    - `theta0`: (p,) start.
    - `args`: pytree passed to ``fn``.
    - `method`: ``"lbfgs"`` or ``"adam"``.
    - `loss`, `f_scale`: the robust loss.
    - `tol`: stop when ``max |grad| <= tol * (1 + loss)``.
    - `max_steps`: iteration limit.
    - `learning_rate`: Adam's step (in the unconstrained coordinates, which are O(1)).

    **Returns:** a :class:`SolverOutcome`. The model is traced inside
    :func:`jaxfil._checks.host_checked` (see the module docstring).
    """
    return _scalar_solve(fn, theta0, args, method, loss, f_scale, tol, max_steps, learning_rate)


@host_checked_call
def _scalar_solve(fn, theta0, args, method, loss, f_scale, tol, max_steps, learning_rate):
    import optax  # when traced (see _lm_solve)
    import optax.tree_utils as otu

    safe = guarded(fn)

    def value(theta):
        r, _ = safe(theta, args)
        return 0.5 * jnp.sum(rho(r**2, loss, f_scale))

    def small(v, g):
        return jnp.max(jnp.abs(g)) <= tol * (1.0 + v)

    if method == "lbfgs":
        opt = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=30))
        value_and_grad = optax.value_and_grad_from_state(value)

        def step(carry):
            theta, state = carry
            v, g = value_and_grad(theta, state=state)
            updates, state = opt.update(g, state, theta, value=v, grad=g, value_fn=value)
            return optax.apply_updates(theta, updates), state

        def going(carry):
            _, state = carry
            k = otu.tree_get(state, "count")
            v, g = otu.tree_get(state, "value"), otu.tree_get(state, "grad")
            return (k == 0) | ((k < max_steps) & ~small(v, g))

        theta, state = jax.lax.while_loop(going, step, (theta0, opt.init(theta0)))
        n_steps = otu.tree_get(state, "count")
        converged = small(otu.tree_get(state, "value"), otu.tree_get(state, "grad"))
    else:
        opt = optax.adam(learning_rate)
        grad_fn = jax.value_and_grad(value)

        def step(carry):
            theta, state, k, best, best_v, _ = carry
            v, g = grad_fn(theta)
            better = v < best_v
            best, best_v = jnp.where(better, theta, best), jnp.where(better, v, best_v)
            updates, state = opt.update(g, state, theta)
            return optax.apply_updates(theta, updates), state, k + 1, best, best_v, small(v, g)

        def going(carry):
            k, done = carry[2], carry[5]
            return (k < max_steps) & ~done

        init = (theta0, opt.init(theta0), jnp.array(0), theta0, jnp.array(jnp.inf),
                jnp.array(False))
        _, _, n_steps, theta, _, converged = jax.lax.while_loop(going, step, init)
    r, jac, aux = _finish(safe, theta, args)
    ok = jnp.all(aux["ok"])
    success = converged & ok
    code = jnp.where(~ok, 3, jnp.where(success, 0, jnp.where(n_steps >= max_steps, 1, 2)))
    return SolverOutcome(theta, r, jac, aux, success, n_steps, code)


def solve(fn, theta0, args, *, method="lm", loss="linear", f_scale=1.0, max_steps=None,
          rtol=1e-8, atol=1e-8, tol=1e-9, learning_rate=0.05) -> SolverOutcome:
    """Dispatch to :func:`lm_solve` or :func:`scalar_solve` (pure; jit/vmap-able)."""
    if method == "lm":
        return lm_solve(fn, theta0, args, loss=loss, f_scale=f_scale, rtol=rtol, atol=atol,
                        max_steps=100 if max_steps is None else max_steps)
    return scalar_solve(fn, theta0, args, method=method, loss=loss, f_scale=f_scale, tol=tol,
                        max_steps=500 if max_steps is None else max_steps,
                        learning_rate=learning_rate)


MESSAGES = {
    0: "converged",
    1: "stopped at the iteration limit before converging (increase max_steps)",
    2: "the optimiser failed (no step reduced the loss; the problem may be ill-conditioned)",
    3: "the model could not be evaluated at the initial parameters (no steady state or invalid "
       "drag law there)",
}
