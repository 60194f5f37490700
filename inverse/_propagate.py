"""Standard errors of derived quantities of a fit by the delta method (``jax.jacfwd``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._result import FitResult


def _free_layout(result: FitResult):
    """Per free parameter: its shape and the positions of its components in ``result.names``."""
    layout = {}
    for name in result.free:
        value = np.asarray(result.params[name], dtype=float)
        idx = [k for k, n in enumerate(result.names) if n.split("[")[0] == name]
        layout[name] = (value.shape, idx)
    return layout


def propagate(result: FitResult, fn, *, held: str = "nan"):
    """Value and standard error of ``fn(params)`` by the delta method.

    ``se^2 = g^T C g`` with ``g = d fn / d p`` (``jax.jacfwd``, in SI units) at the estimate and
    ``C = result.covariance`` (the covariance the fit reports, ``result.covariance_method``).
    A component held because the data do not determine it (``result.determined`` False) has no
    finite variance: where ``fn`` depends on it the standard error is NaN (``held="nan"``), or
    conditional on its held value (``held="conditional"``: right for what the data themselves
    constrain, e.g. the flow in the measured plane, which by definition barely depends on it).

    **Arguments:**
    - `result`: a :class:`FitResult` of :func:`inverse.fit` or :func:`inverse.fit_height`.
    - `fn`: ``fn(params) -> array``, params a dict like ``result.params`` (SI, jax arrays);
      differentiable with ``jax.jacfwd`` (e.g. :func:`jaxfil.steady_state` and
      :func:`jaxfil.velocity_field` of the fitted filament).
    - `held`: ``"nan"`` or ``"conditional"``, see above.

    **Returns:** ``(value, se)``, numpy arrays of fn's output shape.
    """
    if not isinstance(result, FitResult):
        raise ValueError(f"result must be an inverse.FitResult, got {type(result).__name__}")
    if held not in ("nan", "conditional"):
        raise ValueError(f"held must be 'nan' or 'conditional', got {held!r}")
    if not callable(fn):
        raise ValueError("fn must be a function of a params dict, e.g. lambda p: p['height']")
    layout = _free_layout(result)
    n = len(result.names)
    x0 = np.zeros(n)
    for name, (shape, idx) in layout.items():
        x0[idx] = np.asarray(result.params[name], dtype=float).ravel()
    fixed = {k: jnp.asarray(v, dtype=float) for k, v in result.params.items()}

    def of_vector(x):
        params = dict(fixed)
        for name, (shape, idx) in layout.items():
            params[name] = x[jnp.asarray(idx)].reshape(shape)
        return jnp.asarray(fn(params))

    # Differentiate in relative coordinates (x = x0 (1 + e)), where the components are O(1),
    # then scale back: parameters span 30 orders of magnitude (A ~ 1e-21 J m).
    scale = np.where(x0 != 0, np.abs(x0), 1.0)
    value = np.asarray(of_vector(jnp.asarray(x0)))
    jac = np.asarray(jax.jacfwd(lambda e: of_vector(jnp.asarray(x0) + scale * e))(
        jnp.zeros(n))).reshape(-1, n)
    cov = np.asarray(result.covariance, dtype=float)
    with np.errstate(invalid="ignore"):
        rel_cov = cov / np.outer(scale, scale)
    uncertain = ~np.isfinite(np.diag(rel_cov))
    depends = np.any(jac[:, uncertain] != 0, axis=1) if uncertain.any() else np.zeros(
        len(jac), dtype=bool)
    j_ok = jac[:, ~uncertain]
    c_ok = rel_cov[np.ix_(~uncertain, ~uncertain)]
    var = np.einsum("ip,pq,iq->i", j_ok, c_ok, j_ok)
    se = np.sqrt(np.clip(var, 0.0, None))
    if held == "nan":
        se = np.where(depends, np.nan, se)
    return value, se.reshape(value.shape)
