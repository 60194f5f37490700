"""Result objects of the fits: parameter table, fit result, profile likelihood; saving to HDF5."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ._stats import Identifiability


def _short(v) -> str:
    v = np.asarray(v, dtype=float)
    if v.ndim == 0:
        return f"{float(v):.3g}"
    return "[" + ", ".join(f"{x:.3g}" for x in v.ravel()) + "]"


def _bound_text(lower, upper, confidence) -> str:
    """A profile-likelihood interval in words, e.g. ``< 3e-21 at 95 %``."""
    pct = f"{100 * confidence:g} %"
    if lower is None and upper is None:
        return f"not bounded by the data at {pct} (profile likelihood)"
    if lower is None:
        return f"< {upper:.3g} at {pct} (profile likelihood)"
    if upper is None:
        return f"> {lower:.3g} at {pct} (profile likelihood)"
    return f"in [{lower:.3g}, {upper:.3g}] at {pct} (profile likelihood)"


def _profile_group(pr) -> dict:
    return {"values": pr.values, "chi2": pr.chi2, "delta": pr.delta,
            "converged": pr.converged.astype(np.int8),
            "attrs": {"name": pr.name, "threshold": pr.threshold, "ci_lower": pr.ci[0],
                      "ci_upper": pr.ci[1], "confidence": pr.confidence}}


@dataclasses.dataclass(frozen=True)
class ParameterTable:
    """A ``NonlinearModelFit``-style parameter table (one row per free parameter component).

    **Fields:** `names`, `estimate`, `stderr`, `t_value`, `p_value` (two-sided, t distribution with
    `dof` degrees of freedom, testing estimate = 0), `ci_lower`, `ci_upper` (at `confidence`:
    the Wald interval from `stderr`, for a held component its profile interval), `units`;
    `profile_lower`, `profile_upper`: the profile-likelihood interval of each component that has
    one (held, or profiled with ``fit(..., profile=(names...))``), NaN where none, -inf / +inf
    on an open side; None when no component has one.
    """

    names: tuple[str, ...]
    estimate: np.ndarray
    stderr: np.ndarray
    t_value: np.ndarray
    p_value: np.ndarray
    ci_lower: np.ndarray
    ci_upper: np.ndarray
    units: tuple[str, ...]
    dof: int
    confidence: float
    profile_lower: np.ndarray | None = None
    profile_upper: np.ndarray | None = None

    def row(self, name: str) -> dict[str, Any]:
        """One row as a dict (``estimate``, ``stderr``, ``t``, ``p``, ``ci``)."""
        k = self.names.index(name)
        return dict(estimate=float(self.estimate[k]), stderr=float(self.stderr[k]),
                    t=float(self.t_value[k]), p=float(self.p_value[k]),
                    ci=(float(self.ci_lower[k]), float(self.ci_upper[k])), unit=self.units[k])

    def __str__(self) -> str:
        pct = f"{100 * self.confidence:g}%"
        head = (f"{'parameter':<22}{'estimate':>13}{'std. error':>13}{'t':>10}{'p':>11}"
                f"{pct + ' CI':>29}  unit")
        profiled = self.profile_lower is not None
        if profiled:
            head = head[:-len("  unit")] + f"{'profile ' + pct + ' CI':>29}  unit"
        lines = [head]
        for k, n in enumerate(self.names):
            profile = ""
            if profiled:
                lo, hi = float(self.profile_lower[k]), float(self.profile_upper[k])
                profile = (f"{'-':>29}" if np.isnan(lo) else
                           f"  [{lo:>11.5g}, {hi:>11.5g}]".replace("inf", "   "))
            lines.append(f"{n:<22}{self.estimate[k]:>13.5g}{self.stderr[k]:>13.4g}"
                         f"{self.t_value[k]:>10.3g}{self.p_value[k]:>11.3g}"
                         f"  [{self.ci_lower[k]:>11.5g}, {self.ci_upper[k]:>11.5g}]"
                         f"{profile}  {self.units[k]}")
        lines.append(f"({self.dof} degrees of freedom)")
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class ProfileLikelihood:
    """Profile of the fit's objective along one parameter, the others re-optimised.

    **Fields:**
    - `name`: the profiled parameter component.
    - `values`: (n,) values it was held at (SI).
    - `chi2`: (n,) minimised objective (sum of rho(r^2)) at each value.
    - `delta`: (n,) ``c (chi2 - chi2_min) / s^2``, asymptotically chi-square with one degree of
      freedom; ``c`` is 1 for the independent covariance and, for ``covariance_method="frames"``,
      the median ratio of independent to correlation-aware variances of the determined
      components (correlated errors carry less information than their chi-square says).
    - `converged`: (n,) whether each constrained fit converged.
    - `threshold`: the chi-square quantile at `confidence`.
    - `ci`: (lower, upper) where `delta` crosses `threshold` (linear interpolation); +-inf when the
      profile stays below the threshold on that side of the scanned range.
    - `confidence`.
    - `fitted`: (n, p) every free component's value at each point (SI, in the order of the
      fit's ``names``; NaN where the model could not be evaluated): where the others go along
      the profile (e.g. M along the A-M ridge); None where not recorded.
    """

    name: str
    values: np.ndarray
    chi2: np.ndarray
    delta: np.ndarray
    converged: np.ndarray
    threshold: float
    ci: tuple[float, float]
    confidence: float
    fitted: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The result of :func:`inverse.fit_height` or :func:`inverse.fit`.

    **Fields:**
    - `params`: ``{name: value}`` in SI units, free and fixed; ``params["height"]`` is an array (one
      per frequency) for :func:`inverse.fit`, a float for :func:`inverse.fit_height`.
    - `stderr`: the Wald standard errors, same layout (from the covariance; 0 for fixed
      parameters, inf where undetermined), also where a profile interval replaces the Wald one
      in `ci`.
    - `ci`: ``{name: (lower, upper)}`` confidence intervals at `confidence`: Wald's (from
      `stderr`) unless the component has a profile-likelihood interval (held, or profiled with
      ``fit(..., profile=(names...))``), which it then is (an open side ends at the fit's
      bound). ``table`` shows both.
    - `table`: the :class:`ParameterTable` of the free components.
    - `names`: the free components, in the order of `covariance` and `correlation`.
    - `covariance`, `correlation`: (p, p) over the free components (SI units).
    - `residuals`: one :class:`piv.VectorField` per input field: data minus model (m/s), NaN where
      a component did not enter the fit; `stderr` holds the weights used.
    - `model`: the model field at the same points (m/s).
    - `converged`, `message`: optimiser and inner-solve status, in words.
    - `chi2`, `dof`, `residual_variance`, `n_data`: goodness of fit (normalised residuals).
    - `dropped`: per field, the counts of components left out and why.
    - `identifiability`: :class:`Identifiability` (Fisher-information eigen-directions).
    - `profile`: a :class:`ProfileLikelihood` when requested.
    - `unbounded`: (height fit) the data are indistinguishable from an unbounded fluid.
    - `lower_bound`: (height fit, when unbounded) the smallest height the data allow (m).
    - `covariance_method`: where the standard errors come from: ``"independent"`` (every
      averaged vector independent, its ``stderr`` scaled by the residual variance unless
      ``absolute_sigma``) or ``"frames"`` (correlation-aware, measured from the per-frame
      deviations: :mod:`inverse._covariance`).
    - `determined`: ``{name: bool}`` per free parameter (an array of bools, one per component,
      for per-field ones): False where the component dominates a Fisher direction without
      information; it is then held (stderr inf) and bounded by `profile_ci`.
    - `profile_ci`: ``{component: (lower, upper)}`` profile-likelihood intervals at
      `confidence` of the held components (SI; None on an open side: ``(None, 3e-21)`` reads
      "below 3e-21"), and ``{name: ...}`` of each parameter profiled with ``fit(...,
      profile=(name, ...))``: one pair for a scalar parameter, a tuple of pairs (one per
      component, like `determined`) for a per-field one (``profile_ci["height"][k]``).
      :meth:`component_profile_ci` looks either up by component.
    - `profiles`: ``{component: ProfileLikelihood}`` of the held (undetermined) and the profiled
      components, for plots (``values`` against ``delta``, ``threshold``).
    - `priors`: ``{name: (value, relative_sd)}`` of the parameters constrained by priors.
    - `frame_correlation`: with ``covariance_method="frames"``, the measured pooled correlation
      of the per-frame deviations per field (``lags`` in grid spacings, ``rho``, ``spacing`` m,
      ``n_frames``), the ``band`` (grid spacings) of the covariance estimate and
      ``stderr_independent`` (per component of `names`, the independent-vector standard errors
      for comparison); ``repeated_error`` (the residuals' sum of squares over what the frames'
      scatter predicts), ``repeated_error_scale`` (max(1, that): the factor the frames' score
      covariance was multiplied by, for the error that repeats in every frame) and
      ``residual_se_ratio`` (a diagnostic, :func:`inverse._covariance.repeated_error_record`).
    - `units`, `free`, `frequencies`, `method`, `loss`, `n_steps`, `confidence`, `kind`.
    """

    kind: str
    params: dict
    stderr: dict
    ci: dict
    table: ParameterTable
    names: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    residuals: list
    model: list
    converged: bool
    message: str
    chi2: float
    dof: int
    residual_variance: float
    n_data: int
    dropped: list
    identifiability: Identifiability
    units: dict
    free: tuple[str, ...]
    frequencies: np.ndarray
    method: str
    loss: str
    n_steps: int
    confidence: float
    profile: ProfileLikelihood | None = None
    unbounded: bool = False
    lower_bound: float | None = None
    covariance_method: str = "independent"
    determined: dict = dataclasses.field(default_factory=dict)
    profile_ci: dict = dataclasses.field(default_factory=dict)
    priors: dict = dataclasses.field(default_factory=dict)
    frame_correlation: dict | None = None
    profiles: dict = dataclasses.field(default_factory=dict)
    context: Any = dataclasses.field(default=None, repr=False, compare=False)

    def __str__(self) -> str:
        head = f"{self.kind} fit: {self.message}"
        tail = [f"chi2 = {self.chi2:.4g} on {self.dof} dof (residual variance "
                f"{self.residual_variance:.3g}), {self.n_data} data",
                f"standard errors: {self.covariance_method} covariance"
                + (f" (correlation band {self.frame_correlation['band']:g} grid spacings)"
                   if self.frame_correlation else "")]
        if self.priors:
            tail.append("constrained by priors: " + ", ".join(
                f"{n} ({_short(v)} +- {_short(100 * np.asarray(sd))} %)"
                for n, (v, sd) in self.priors.items()))
        for name in self.names:
            interval = self.component_profile_ci(name)
            if interval is not None:
                tail.append(f"{name}: {_bound_text(*interval, self.confidence)}")
        not_determined = [n for n, d in self.determined.items() if not np.all(d)]
        if not_determined:
            tail.append("not determined by the data (held): " + ", ".join(not_determined))
        if self.kind == "joint":
            tail.append(str(self.identifiability))
        return "\n".join([head, str(self.table)] + tail)

    def component_profile_ci(self, component: str):
        """The profile-likelihood interval ``(lower, upper)`` of one free component (e.g.
        ``"height[1]"``, ``"bending_modulus"``), None on an open side; None when it has none."""
        if component in self.profile_ci:
            return tuple(self.profile_ci[component])
        base = component.split("[")[0]
        if base == component or base not in self.profile_ci:
            return None
        k = [n for n in self.names if n.split("[")[0] == base].index(component)
        return tuple(self.profile_ci[base][k])

    def summary_rows(self) -> list[dict]:
        """One row per free component for summaries: ``name``, ``estimate``, ``stderr``,
        ``determined``, ``profile_ci`` (or None), ``prior`` (bool), ``unit``,
        ``covariance_method``."""
        rows = []
        for k, name in enumerate(self.table.names):
            base = name.split("[")[0]
            det = self.determined.get(base, True)
            if np.ndim(det):
                idx = tuple(int(i) for i in name[name.index("[") + 1:-1].split(","))
                det = bool(np.asarray(det)[idx])
            rows.append(dict(name=name, estimate=float(self.table.estimate[k]),
                             stderr=float(self.table.stderr[k]), determined=bool(det),
                             profile_ci=self.component_profile_ci(name), prior=base in self.priors,
                             unit=self.table.units[k],
                             covariance_method=self.covariance_method))
        return rows

    def to_groups(self) -> dict:
        """The result as ``{"fit": {...}}`` for :func:`jaxfil.io.write_hdf5`.

        Parameters, standard errors and interval ends as datasets with units; covariance,
        correlation and the Fisher eigen-decomposition as datasets; residual maps per field;
        status, message and goodness of fit as attributes.
        """

        def group(d):
            out = {k: np.asarray(v, dtype=float) for k, v in d.items()}
            out["units"] = dict(self.units)
            return out

        ident = self.identifiability
        fit: dict[str, Any] = {
            "params": group(self.params),
            "stderr": group(self.stderr),
            "ci_lower": group({k: v[0] for k, v in self.ci.items()}),
            "ci_upper": group({k: v[1] for k, v in self.ci.items()}),
            "covariance": self.covariance,
            "correlation": self.correlation,
            "frequencies": np.asarray(self.frequencies, dtype=float),
            "fisher": {"eigenvalues": ident.eigenvalues, "eigenvectors": ident.eigenvectors,
                       "sd": ident.sd,
                       "attrs": {"coordinates": list(ident.coordinates),
                                 "undetermined": list(ident.undetermined)}},
            "units": {"frequencies": "Hz"},
            "attrs": {
                "kind": self.kind, "converged": bool(self.converged), "message": self.message,
                "chi2": float(self.chi2), "dof": int(self.dof),
                "residual_variance": float(self.residual_variance), "n_data": int(self.n_data),
                "method": self.method, "loss": self.loss, "n_steps": int(self.n_steps),
                "confidence": float(self.confidence), "free": list(self.free),
                "names": list(self.names), "dropped": self.dropped,
                "unbounded": bool(self.unbounded),
                "lower_bound": np.nan if self.lower_bound is None else float(self.lower_bound),
                "covariance_method": self.covariance_method,
                "not_determined": [r["name"] for r in self.summary_rows()
                                   if not r["determined"]],
                "priors": [f"{n}: {_short(v)} +- {_short(100 * np.asarray(sd))} %"
                           for n, (v, sd) in self.priors.items()],
            },
        }
        if self.profile_ci:
            def ends(pair):
                return [np.nan if e is None else float(e) for e in pair]
            # a component's [lower, upper]; a profiled per-field parameter's flattened
            # [lower_0, upper_0, lower_1, ...] (NaN: an open side)
            fit["profile_ci"] = {"attrs": {
                n: [e for p in v for e in ends(p)] if isinstance(v[0], tuple) else ends(v)
                for n, v in self.profile_ci.items()}}
        table = self.table
        fit["table"] = {"estimate": table.estimate, "stderr": table.stderr,
                        "t_value": table.t_value, "p_value": table.p_value,
                        "ci_lower": table.ci_lower, "ci_upper": table.ci_upper,
                        **({} if table.profile_lower is None else {
                            "profile_lower": table.profile_lower,
                            "profile_upper": table.profile_upper}),
                        "attrs": {"names": list(table.names), "units": list(table.units)}}
        fit["residuals"] = {}
        for k, (res, mod) in enumerate(zip(self.residuals, self.model)):
            fit["residuals"][f"field{k}"] = {
                "x": res.x, "y": res.y, "u": res.u, "v": res.v, "model_u": mod.u,
                "model_v": mod.v, "units": {"x": "m", "y": "m", "u": "m/s", "v": "m/s",
                                            "model_u": "m/s", "model_v": "m/s"}}
        if self.profile is not None:
            fit["profile"] = _profile_group(self.profile)
        if self.profiles:
            fit["profiles"] = {name: _profile_group(pr) for name, pr in self.profiles.items()}
        return {"fit": fit}
