"""Standard errors of derived quantities of a fit by the delta method (``jax.jacfwd``)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from ._result import FitResult


def _free_layout(params, free, names):
    """Per free parameter: its shape and the positions of its components in ``names``."""
    layout = {}
    for name in free:
        value = np.asarray(params[name], dtype=float)
        idx = [k for k, n in enumerate(names) if n.split("[")[0] == name]
        layout[name] = (value.shape, idx)
    return layout


def _from_file(group):
    """``(params, free, names, covariance)`` of a fit group read back from a file (the
    :meth:`FitResult.to_groups` layout, ``read_hdf5(...)[0]["fit"]``)."""
    missing = [k for k in ("params", "covariance", "attrs") if k not in group]
    if missing:
        raise ValueError(f"result: a stored fit group needs {', '.join(missing)} (the "
                         "FitResult.to_groups layout)")
    attrs = group["attrs"]
    names, free = (json.loads(a) if isinstance(a, str) else [str(v) for v in np.atleast_1d(a)]
                   for a in (attrs.get("names", "[]"), attrs.get("free", "[]")))
    params = {k: v for k, v in group["params"].items() if k not in ("attrs", "units")}
    return params, tuple(free), tuple(names), np.asarray(group["covariance"], dtype=float)


def propagate(result: FitResult | dict, fn, *, held: str = "nan"):
    """Value and standard error of ``fn(params)`` by the delta method.

    ``se^2 = g^T C g`` with ``g = d fn / d p`` (``jax.jacfwd``, in SI units) at the estimate and
    ``C = result.covariance`` (the covariance the fit reports, ``result.covariance_method``).
    A component held because the data do not determine it (``result.determined`` False) has no
    finite variance: where ``fn`` depends on it the standard error is NaN (``held="nan"``), or
    conditional on its held value (``held="conditional"``: right for what the data themselves
    constrain, e.g. the flow in the measured plane, which by definition barely depends on it).

    **Arguments:**
    - `result`: a :class:`FitResult` of :func:`inverse.fit` or :func:`inverse.fit_height`, or
      its ``to_groups()["fit"]`` group as read back from a file (``read_hdf5``): params,
      covariance and the ``names``/``free`` attributes are what it uses.
    - `fn`: ``fn(params) -> array``, params a dict like ``result.params`` (SI, jax arrays);
      differentiable with ``jax.jacfwd`` (e.g. :func:`jaxfil.steady_state` and
      :func:`jaxfil.velocity_field` of the fitted filament).
    - `held`: ``"nan"`` or ``"conditional"``, see above.

    **Returns:** ``(value, se)``, numpy arrays of fn's output shape.
    """
    if isinstance(result, FitResult):
        params, free, names = result.params, result.free, result.names
        covariance = np.asarray(result.covariance, dtype=float)
    elif isinstance(result, dict):
        params, free, names, covariance = _from_file(result)
    else:
        raise ValueError(f"result must be an inverse.FitResult or its stored fit group, got "
                         f"{type(result).__name__}")
    if held not in ("nan", "conditional"):
        raise ValueError(f"held must be 'nan' or 'conditional', got {held!r}")
    if not callable(fn):
        raise ValueError("fn must be a function of a params dict, e.g. lambda p: p['height']")
    layout = _free_layout(params, free, names)
    n = len(names)
    if covariance.shape != (n, n):
        raise ValueError(f"result: covariance of shape {covariance.shape} for {n} free "
                         "components")
    x0 = np.zeros(n)
    for name, (shape, idx) in layout.items():
        x0[idx] = np.asarray(params[name], dtype=float).ravel()
    fixed = {k: jnp.asarray(v, dtype=float) for k, v in params.items()}

    def of_vector(x):
        params = dict(fixed)
        for name, (shape, idx) in layout.items():
            params[name] = x[jnp.asarray(idx)].reshape(shape)
        return jnp.asarray(fn(params))

    # Differentiate in relative coordinates (x = x0 (1 + e)), where the components are O(1),
    # then scale back: parameters span 30 orders of magnitude (A ~ 1e-21 J m).
    scale = np.where(x0 != 0, np.abs(x0), 1.0)

    def relative(e):
        out = of_vector(jnp.asarray(x0) + scale * e)
        return out, out

    # One evaluation for value and Jacobian (fn may be a steady-state solve).
    jac, value = jax.jacfwd(relative, has_aux=True)(jnp.zeros(n))
    value = np.asarray(value)
    jac = np.asarray(jac).reshape(-1, n)
    with np.errstate(invalid="ignore"):
        rel_cov = covariance / np.outer(scale, scale)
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
