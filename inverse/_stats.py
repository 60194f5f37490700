"""Uncertainties of a fit: Gauss-Newton covariance, parameter table, Fisher-information analysis.

Host-side numpy on the Jacobian of the normalised residuals at the optimum, in the unconstrained
coordinates of :mod:`inverse._params`. As in Mathematica's ``NonlinearModelFit`` the covariance
``(J^T W J)^-1`` is by default scaled by the residual variance ``s^2 = sum w r^2 / (n - p)``
(``absolute_sigma=False``); with ``absolute_sigma=True`` the standard errors of the data are taken
at face value. ``W`` holds the iteratively-reweighted-least-squares weights ``rho'(r^2)`` of a
robust loss (all 1 for the ordinary least squares).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import special

# The few quantiles the tables need, from scipy.special: the same functions scipy.stats calls
# (chi2.ppf -> 2 gammaincinv(df/2, q), t.sf -> stdtr(df, -x), t.ppf -> stdtrit(df, q)), without
# importing scipy.stats (0.8-1.4 s of a `jaxfil fit` process's start on 2 cores at load 4-7).


def chi2_quantile_1(confidence: float) -> float:
    """The ``confidence`` quantile of the chi-square distribution with one degree of freedom
    (``scipy.stats.chi2.ppf(confidence, 1)``): a profile's threshold of Delta chi^2."""
    return float(2.0 * special.gammaincinv(0.5, confidence))


def t_two_sided_p(t, dof):
    """Two-sided p-value of the t statistics ``t`` with ``dof`` degrees of freedom
    (``2 scipy.stats.t.sf(|t|, dof)``)."""
    return 2.0 * special.stdtr(dof, -np.abs(t))


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """Which parameter combinations the data determine: eigen-directions of the Fisher information.

    The Fisher information ``F = J^T W J / s^2`` is taken in the dimensionless fit coordinates
    (changes of ``ln p`` for positive parameters, of ``ln(h - a)`` for heights, radians for angle
    offsets, lengths L for centre offsets), so its eigenvalues compare across parameters.

    **Fields:**
    - `coordinates`: label of each coordinate, e.g. ``ln(bending_modulus)``.
    - `eigenvalues`: (p,) ascending.
    - `eigenvectors`: (p, p), column k belongs to eigenvalue k.
    - `sd`: (p,) standard deviation along each eigen-direction, ``1 / sqrt(eigenvalue)``.
    - `threshold`: sd above which a direction counts as not determined.
    - `condition_number`: largest / smallest eigenvalue.
    """

    coordinates: tuple[str, ...]
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    sd: np.ndarray
    threshold: float
    condition_number: float

    def describe(self, k: int, n_terms: int = 4) -> str:
        """Direction ``k`` as a readable combination of the largest coordinate weights."""
        v = self.eigenvectors[:, k]
        v = v * np.sign(v[np.argmax(np.abs(v))])
        order = np.argsort(-np.abs(v))[:n_terms]
        terms = [f"{v[i]:+.2f} {self.coordinates[i]}" for i in order if abs(v[i]) >= 0.05]
        return " ".join(terms)

    @property
    def undetermined(self) -> list[str]:
        """Descriptions of the directions whose sd exceeds the threshold."""
        return [f"{self.describe(k)} (sd {self.sd[k]:.3g})" for k in range(len(self.sd))
                if not self.sd[k] <= self.threshold]

    def __str__(self) -> str:
        lines = [f"Fisher information: condition number {self.condition_number:.3g}"]
        for k in range(len(self.sd)):
            flag = "  <- not determined" if not self.sd[k] <= self.threshold else ""
            lines.append(f"  sd {self.sd[k]:10.3g} along {self.describe(k)}{flag}")
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class Statistics:
    """Estimates and uncertainties of the free parameter components (physical units)."""

    names: tuple[str, ...]
    estimate: np.ndarray
    stderr: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    t_value: np.ndarray
    p_value: np.ndarray
    ci_lower: np.ndarray
    ci_upper: np.ndarray
    covariance_theta: np.ndarray
    chi2: float
    residual_variance: float
    n_data: int
    dof: int
    identifiability: Identifiability


def coordinate_labels(names, kinds, scale_labels) -> tuple[str, ...]:
    from ._params import KIND_BOTH, KIND_LOWER, KIND_UPPER

    out = []
    for name, kind, unit in zip(names, kinds, scale_labels):
        if kind == KIND_LOWER:
            out.append(f"ln({name} - lower)" if unit == "gap" else f"ln({name})")
        elif kind == KIND_UPPER:
            out.append(f"ln(upper - {name})")
        elif kind == KIND_BOTH:
            out.append(f"logit({name})")
        else:
            out.append(f"{name}/{unit}")
    return tuple(out)


def statistics(jacobian, residuals, theta, transform_of, names, labels, bounds, *,
               loss="linear", f_scale=1.0, n_data=None, absolute_sigma=False, confidence=0.95,
               threshold=1.0, n_prior=0, meat=None) -> Statistics:
    """Covariance, standard errors, t and p values and confidence intervals.

    **Arguments:**
    - `jacobian`: (n, p) d residual / d theta at the optimum (residuals normalised by sigma).
    - `residuals`: (n,) normalised residuals at the optimum (0 for unused components).
    - `theta`: (p,) optimum in the fit coordinates.
    - `transform_of`: callable ``theta -> (values, dvalue/dtheta)`` for the free components.
    - `names`: (p,) component names; `labels`: (p,) coordinate labels (for identifiability).
    - `bounds`: ``(lower (p,), upper (p,))``, the interval ends where theta is unbounded.
    - `loss`, `f_scale`: robust loss (IRLS weights).
    - `n_data`: number of residuals that enter the fit (the used components).
    - `absolute_sigma`: if False scale the covariance by the residual variance.
    - `confidence`: level of the intervals.
    - `threshold`: sd along a Fisher eigen-direction above which it counts as undetermined.
    - `n_prior`: the last `n_prior` rows are Gaussian prior terms ``(ln p - ln p0) / sd``: their
      information ``J_p^T J_p`` is added unscaled, and they are not data (chi2, s^2, dof).
    - `meat`: (p, p) covariance of the data score ``J^T r`` measured otherwise (e.g. from the
      frames, :func:`inverse._covariance.frame_meat`): the covariance is then the sandwich
      ``H^-1 (meat + J_p^T J_p) H^-1`` with ``H = J^T J + J_p^T J_p``, not scaled by s^2.

    **Returns:** :class:`Statistics`. Intervals are taken in the fit coordinates and mapped back
    (so they respect bounds and are asymmetric for log-parameters); the standard errors are the
    delta-method ones, ``|dp/dtheta| sd(theta)``.
    """
    from ._lsq import rho, rho_prime

    jac = np.asarray(jacobian, dtype=float)
    r = np.asarray(residuals, dtype=float)
    n_rows = jac.shape[0] - int(n_prior)
    jac_p = jac[n_rows:]
    jac, r = jac[:n_rows], r[:n_rows]
    prior_info = jac_p.T @ jac_p
    theta = np.asarray(theta, dtype=float)
    p = jac.shape[1]
    n = int(np.count_nonzero(np.any(jac != 0, axis=1) | (r != 0))) if n_data is None else n_data
    dof = max(n - p, 0)
    z = r**2
    w = np.asarray(rho_prime(z, loss, f_scale), dtype=float)
    chi2 = float(np.sum(np.asarray(rho(z, loss, f_scale))))
    s2 = float(np.sum(w * z) / dof) if dof > 0 else np.nan
    jw = jac * np.sqrt(w)[:, None]
    info = jw.T @ jw
    scale = 1.0 if (absolute_sigma or meat is not None) else s2
    # Eigen-decomposition gives both the (pseudo-)inverse and the identifiability analysis; a
    # direction with no information gets infinite variance instead of a silent pseudo-inverse.
    evals, evecs = np.linalg.eigh(info / scale + prior_info)
    tiny = max(evals.max(initial=0.0), 0.0) * 1e-14 * max(p, 1)
    with np.errstate(divide="ignore"):
        inv = np.where(evals > tiny, 1.0 / np.where(evals > tiny, evals, 1.0), np.inf)
    h_inv = (evecs * np.where(np.isfinite(inv), inv, 0.0)) @ evecs.T
    if meat is not None:
        h_inv = h_inv @ (np.asarray(meat, dtype=float) + prior_info) @ h_inv
    cov_theta = h_inv
    if not np.all(np.isfinite(inv)):
        undetermined = (evecs[:, ~np.isfinite(inv)] ** 2).sum(axis=1) > 1e-12
        cov_theta[undetermined, :] = np.nan
        cov_theta[:, undetermined] = np.nan
        cov_theta[undetermined, undetermined] = np.inf
    values, deriv = (np.asarray(a, dtype=float) for a in transform_of(theta))
    cov = cov_theta * deriv[:, None] * deriv[None, :]
    var = np.diag(cov).copy()
    se = np.sqrt(np.abs(var))
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
        t = values / se
    if dof > 0:
        pval = t_two_sided_p(t, dof)
        q = special.stdtrit(dof, 0.5 + confidence / 2.0)  # scipy.stats.t.ppf
    else:
        pval = np.full(p, np.nan)
        q = np.inf
    sd_theta = np.sqrt(np.abs(np.diag(cov_theta)))
    lo_t, hi_t = theta - q * sd_theta, theta + q * sd_theta
    finite = np.isfinite(lo_t) & np.isfinite(hi_t) & (np.abs(lo_t) < 25) & (np.abs(hi_t) < 25)
    a = np.asarray(transform_of(np.where(finite, lo_t, theta))[0], dtype=float)
    b = np.asarray(transform_of(np.where(finite, hi_t, theta))[0], dtype=float)
    # Monotone maps: an interval reaching beyond the coordinate range ends at the bounds.
    lower, upper = (np.asarray(x, dtype=float) for x in bounds)
    lo = np.where(finite, np.minimum(a, b), lower)
    hi = np.where(finite, np.maximum(a, b), upper)
    fisher = info / (1.0 if absolute_sigma else s2) + prior_info
    if meat is not None:
        # The information the sandwich covariance implies (its inverse on the directions the
        # data inform), so that "undetermined" agrees with the standard errors.
        finite = np.where(np.isfinite(cov_theta), cov_theta, 0.0)
        c_evals, c_evecs = np.linalg.eigh(0.5 * (finite + finite.T))
        keep = c_evals > max(c_evals.max(initial=0.0), 0.0) * 1e-14
        fisher = (c_evecs[:, keep] / c_evals[keep]) @ c_evecs[:, keep].T
    f_evals, f_evecs = np.linalg.eigh(fisher)
    f_tiny = max(f_evals.max(initial=0.0), 0.0) * 1e-14 * max(p, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sd = np.where(f_evals > f_tiny, 1.0 / np.sqrt(np.abs(f_evals)), np.inf)
        cond = float(f_evals.max() / f_evals.min()) if f_evals.min() > f_tiny else np.inf
    ident = Identifiability(tuple(labels), f_evals, f_evecs, sd, float(threshold), cond)
    return Statistics(tuple(names), values, se, cov, corr, t, pval, lo, hi, cov_theta, chi2,
                      s2, n, dof, ident)


def crossings(x, delta, q, x_hat):
    """Where a profile ``delta(x)`` first rises above ``q`` on each side of ``x_hat``.

    Linear interpolation of the signed root ``sqrt(delta)`` between the bracketing grid points
    (exact for a quadratic profile, so a coarse grid serves); -inf / +inf when the profile stays
    below ``q`` to the end of the grid on that side.
    """
    x, delta = np.asarray(x, dtype=float), np.asarray(delta, dtype=float)
    order = np.argsort(x)
    x, delta = x[order], delta[order]
    ok = np.isfinite(delta) & np.isfinite(x)
    x, root = x[ok], np.sqrt(np.clip(delta[ok], 0.0, None))
    r_q = np.sqrt(q)

    def between(i_in, i_out):
        return x[i_in] + (r_q - root[i_in]) * (x[i_out] - x[i_in]) / (root[i_out] - root[i_in])

    lo, hi = -np.inf, np.inf
    for i in np.flatnonzero(x <= x_hat)[::-1]:
        if i > 0 and root[i] <= r_q < root[i - 1]:
            lo = between(i, i - 1)
            break
    for i in np.flatnonzero(x >= x_hat):
        if i + 1 < len(x) and root[i] <= r_q < root[i + 1]:
            hi = between(i, i + 1)
            break
    return (float(lo), float(hi))


def profile_interval(objective, t_hat, objective_hat, half_width, threshold, *, tol=0.01,
                     max_evaluations=8, span=10.0):
    """Where a profile's objective first rises by ``threshold`` above its minimum on each side of
    the estimate: the ends of a profile-likelihood interval, by a safeguarded secant search on
    the signed root.

    The signed root ``r(t) = sqrt((objective(t) - min) / threshold)`` is linear in ``t`` for a
    quadratic profile (a linear-Gaussian model), so the search starts at the Wald end
    ``t_hat -+ half_width`` (for a quadratic profile with that curvature already the answer),
    extrapolates ``r`` linearly from the two outermost points while it stays below 1 (at most
    4x the distance a step) and, once 1 is bracketed, interpolates ``r`` linearly between the
    bracketing points (regula falsi). A side ends when ``|r - 1| <= tol`` (the end is that
    point), when the evaluations are spent (the interpolate in the bracket), or open (inf)
    when ``r`` stays below 1 out to ``span`` half-widths. Where `objective` is not finite (the
    model cannot be evaluated there) the step is halved back towards the last finite point, up
    to three times, before the side counts as open.

    **Arguments:**
    - `objective`: ``t -> `` the minimised objective with the parameter held at ``t`` (fit
      coordinate); NaN where it cannot be evaluated. Called once per point, outward from the
      estimate on each side (the upper side first), so it may warm-start from its last call.
    - `t_hat`, `objective_hat`: the estimate and the objective there (the unconstrained
      minimum; a held point below it becomes the minimum).
    - `half_width`: the Wald half-width in ``t`` at the same confidence (> 0).
    - `threshold`: the rise of the objective at the interval's ends (> 0), e.g.
      ``chi2_quantile_1(0.95) s^2 / c``.
    - `tol`: tolerance on the signed root at an end (0.01: 1 % of a quadratic half-width).
    - `max_evaluations`: per side.

    **Returns:** ``(lower, upper, points)``: the ends in ``t`` (-inf / +inf on an open side) and
    ``{t: objective}`` of every evaluation.
    """
    if not (np.isfinite(half_width) and half_width > 0):
        raise ValueError(f"half_width must be positive and finite, got {half_width}")
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be positive and finite, got {threshold}")
    points = {float(t_hat): float(objective_hat)}

    def side_roots(sign):
        """(distance from t_hat, signed root) of this side's finite points, by distance."""
        low = min(v for v in points.values() if np.isfinite(v))
        return sorted((sign * (t - t_hat), np.sqrt(max(v - low, 0.0) / threshold))
                      for t, v in points.items() if sign * (t - t_hat) >= 0 and np.isfinite(v))

    def cross(a, b):  # where the signed root is 1, linear between a and b
        (d0, r0), (d1, r1) = a, b
        return d0 + (1.0 - r0) * (d1 - d0) / (r1 - r0)

    ends = []
    for sign in (1.0, -1.0):
        d, failures, end = half_width, 0, sign * np.inf
        for _ in range(int(max_evaluations)):
            t = float(t_hat + sign * d)
            points[t] = float(objective(t))
            side = side_roots(sign)
            inside = [p for p in side if p[1] < 1.0] or [(0.0, 0.0)]
            outside = [p for p in side if p[1] >= 1.0]
            if not np.isfinite(points[t]):
                failures += 1
                if failures > 3:
                    break
                d = 0.5 * (inside[-1][0] + d)
                continue
            r = dict(side)[sign * (t - t_hat)]
            if abs(r - 1.0) <= tol:
                end = t
                break
            if outside:  # bracketed: interpolate between the last inside and first outside point
                d = cross(inside[-1], outside[0])
                end = float(t_hat + sign * d)
            elif d >= span * half_width:
                break  # the profile stays below the threshold: open on this side
            else:  # extrapolate the signed root from the two outermost points
                a, b = side[-2], side[-1]
                slope = (b[1] - a[1]) / (b[0] - a[0])
                ahead = (1.0 - b[1]) / slope if slope > 0 else 3.0 * b[0]
                d = min(b[0] + float(np.clip(ahead, 0.25 * half_width, 3.0 * b[0])),
                        span * half_width)
        ends.append(end)
    return float(ends[1]), float(ends[0]), points
