"""A test helper: the joint fit's one compiled program, also evaluated with every component held
(then it returns the residuals at the given theta), for Jacobians against central differences."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import inverse


def fit_and_held_residuals(prep):
    """``(best, residuals_at)`` for a :func:`inverse.prepare` result: the converged fit from
    ``prep.theta0``, and ``residuals_at(theta, problem=prep.problem)`` -> residuals (numpy)."""
    free_index = np.asarray(prep.model.free_index)

    def fit_at(theta, problem):
        return inverse.fit_core(jnp.asarray(theta), problem, prep.model, prep.options)

    best = fit_at(prep.theta0, prep.problem)
    assert bool(best.success)
    hold = jnp.zeros_like(prep.problem.hold).at[free_index].set(True)

    def residuals_at(theta, problem=prep.problem):
        full = jnp.asarray(problem.theta_fixed).at[free_index].set(jnp.asarray(theta))
        held = eqx.tree_at(lambda p: (p.theta_fixed, p.hold), problem, (full, hold))
        return np.asarray(fit_at(theta, held).residuals)

    return best, residuals_at
