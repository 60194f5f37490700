"""Experiment design: the standard errors a candidate measurement would give, before taking it.

For a candidate condition (a filament, a field amplitude and frequency, a height guess, the flow
grid and the noise of its average, optionally the phase lag and the centre line as data) the
expected covariance of the parameters is the inverse of the Fisher information ``J^T C^-1 J`` at a
parameter guess. The flow part of ``J`` is the forward-mode Jacobian (``jax.jacfwd``, through the
implicit steady-state solve) of the very residuals :func:`inverse.fit` minimises
(:func:`inverse._fit.joint_residuals`, built by :func:`inverse.prepare` from noise-free model
fields), so the design and the fit share one flow model; the phase-lag row is the fit's as well.
The shape part is the normal displacement of the model's centre line (the nodes of
:func:`jaxfil.steady_state`, sampled at equally spaced fractions of the arc length as
:func:`piv.corotating_shape` samples the measured one) per parameter, over its standard error:
the first-order change of the distance of a measured point to the model line.

Noise of an averaged vector: the per-vector standard error of one frame over ``sqrt(frames)``
(given, a fraction of the tip speed, or measured from the frames of an average already taken,
:func:`measured_noise`). Correlated neighbouring vectors: a correlation profile measured from
frames enters as the sandwich covariance the fit itself reports
(:func:`_correlated_flow_information`); overlapping PIV windows without a measured profile as a
scalar variance inflation (:func:`noise_inflation`). Parameters are
logarithms (``ln h`` per condition, ``ln A``, ``ln M``; offsets in rad and m), so a standard error
is a relative one. Conditions are independent: the information on the shared (A, M) of a set of
conditions is the sum of each condition's Schur complement (its own height eliminated), which is
what the greedy choice adds up.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxfil
import piv

from . import _fit
from ._covariance import FrameDeviations, check_frames, correlation_profile, correlation_range

#: Parameters a design may treat as free (the others are held at the guess).
DESIGN_FREE = ("height", "bending_modulus", "magnetization", "angle_offset", "centre_offset")
#: Parameters one for all conditions (the same beads); the others are one per condition.
SHARED = ("bending_modulus", "magnetization")
DEFAULT_DESIGN_FREE = ("height", "bending_modulus", "magnetization")
#: Criteria besides the name of a shared parameter: "D", log det of the shared parameters'
#: covariance.
CRITERIA = SHARED + ("D",)
STEP_OUT = ("raise", "mark")
# Eigenvalues of the diagonally scaled Fisher matrix below this times the largest carry no
# information (round-off): their directions get an infinite variance.
_RCOND = 1e-13


@dataclasses.dataclass(frozen=True)
class MeasuredNoise:
    """The noise of one frame's vectors, measured from an average's per-frame stack
    (:func:`measured_noise`), for :class:`Candidate` ``noise=``.

    **Fields:**
    - `frame_noise`: standard error of one frame's vector at a node (m/s): ``sqrt(F)`` times the
      root-mean-square standard error of the averaged vectors, measured from the scatter of the
      F frames about the average.
    - `relative_noise`: `frame_noise` over the tip speed ``|2 pi f| L / 2`` of the measured
      condition (NaN without `frequency` and `length`).
    - `correlation`: ``(lags, rho)``: the pooled correlation of the frames' deviations against
      node separation (lags in grid spacings).
    - `n_frames`: F; `n_vectors`: components used.
    """

    frame_noise: float
    relative_noise: float
    correlation: tuple
    n_frames: int
    n_vectors: int

    def averaged_stderr(self, frames: int | None = None) -> float:
        """The root-mean-square SE of an averaged vector (m/s) of `frames` frames (default
        the measured number), before the correlation's inflation."""
        return self.frame_noise / math.sqrt(self.n_frames if frames is None else frames)


def measured_noise(frames, avg=None, *, frequency=None, length=None, mask=None) -> MeasuredNoise:
    """One frame's vector noise and its spatial correlation, measured from the per-frame stack of
    a co-rotating average (``piv.corotating_average(..., per_frame=True)``, in metres).

    At node i frame f contributes its mean ``m_fi`` with weight ``w_fi`` (its share of the
    node's vectors); the averaged vector ``y_i = sum_f w_fi m_fi`` has the variance
    ``n_i / (n_i - 1) sum_f w_fi^2 (m_fi - y_i)^2`` (n_i frames at the node), the frames being
    independent. `frame_noise` is ``sqrt(F)`` times the root mean square of those SEs over the
    used nodes and both components, so that ``frame_noise / sqrt(F)`` is the typical SE of an
    averaged vector, as :class:`Candidate` models it; the correlation of neighbouring nodes is
    :func:`inverse._covariance.correlation_profile` of the same deviations.

    **Arguments:**
    - `frames`: the per-frame stack (a :class:`piv.VectorField` of shape (F, ny, nx) with
      ``count``).
    - `avg`: optional averaged field on the same grid: nodes where its u or v is NaN (no
      vector, or left out of the fit, e.g. :func:`jaxfil.app.exclude_near_filament`) are not
      used.
    - `frequency` (Hz), `length` (m): the measured condition, for `relative_noise`.
    - `mask`: optional (ny, nx) bool, the nodes to use.

    **Returns:** a :class:`MeasuredNoise`.
    """
    if not isinstance(frames, piv.VectorField) or np.ndim(frames.u) != 3:
        raise ValueError("frames must be the per-frame stack of piv.corotating_average(..., "
                         "per_frame=True): a piv.VectorField of shape (n_frames, ny, nx)")
    grid = tuple(np.shape(frames.u)[1:])
    if avg is not None:
        check_frames(frames, avg, "frames")
    elif frames.count is None or np.shape(frames.count) != np.shape(frames.u) or \
            frames.unit != "m":
        raise ValueError("frames needs per-frame counts and metres (piv.to_physical of "
                         "piv.corotating_average(..., per_frame=True))")
    count = np.asarray(frames.count, dtype=float).reshape(len(frames.count), -1)
    m = np.stack([np.asarray(frames.u, dtype=float).reshape(count.shape),
                  np.asarray(frames.v, dtype=float).reshape(count.shape)], axis=-1)
    has = (count > 0)[..., None] & np.isfinite(m)
    total = np.sum(np.where(has, count[..., None], 0.0), axis=0)  # (P, 2)
    w = np.where(has, count[..., None] / np.where(total > 0, total, 1.0)[None], 0.0)
    m = np.where(has, m, 0.0)
    y = np.sum(w * m, axis=0)
    dev = np.where(has, m - y[None], 0.0)
    n_i = has.sum(axis=0)
    use = n_i >= 2
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != grid:
            raise ValueError(f"mask must have the grid's shape {grid}, got {mask.shape}")
        use &= mask.reshape(-1)[:, None]
    if avg is not None:
        use &= np.stack([np.isfinite(np.asarray(avg.u, float)).reshape(-1),
                         np.isfinite(np.asarray(avg.v, float)).reshape(-1)], axis=-1)
    if use.sum() < 2:
        raise ValueError("measured_noise: fewer than 2 vector components with at least 2 frames "
                         "each among the nodes used")
    with np.errstate(invalid="ignore", divide="ignore"):
        var = n_i / np.maximum(n_i - 1, 1) * np.sum(w**2 * dev**2, axis=0)
    n_frames = int(np.sum(np.any(count > 0, axis=1)))
    frame_noise = float(math.sqrt(n_frames * np.mean(var[use])))
    relative = math.nan
    if frequency is not None and length is not None:
        tip = abs(2.0 * math.pi * float(frequency)) * float(length) / 2.0
        if not (math.isfinite(tip) and tip > 0):
            raise ValueError(f"frequency and length must give a positive tip speed, got "
                             f"{frequency!r} Hz, {length!r} m")
        relative = frame_noise / tip
    x = np.asarray(frames.x, float)
    yy = np.asarray(frames.y, float)
    x, yy = (x[0], yy[0]) if x.ndim == 3 else (x, yy)
    points = np.column_stack([x.ravel(), yy.ravel()])
    lags, rho, _ = correlation_profile(FrameDeviations(np.where(use[None], w * dev, 0.0),
                                                       points, n_frames))
    return MeasuredNoise(frame_noise, relative, (lags, rho), n_frames, int(use.sum()))


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One candidate measurement (a condition), SI units.

    **Fields:**
    - `field`: mu0 H (T). `frequency`: field frequency (Hz, counter-clockwise positive).
    - `height`: guess of the filament's height above the wall (m).
    - `fil`: the :class:`jaxfil.Filament` (length, radius, ``n_segments``; its A and M are
      replaced by the design's guess); None: the design's `fil`.
    - `frames`: frames averaged. `frame_noise`: standard error of one vector of one frame (m/s);
      None: `relative_noise` times the tip speed ``|omega| L / 2``. The averaged vector's is
      ``frame_noise / sqrt(frames)``, times ``sqrt(noise_inflation(...))`` for `piv_window`.
    - `phase_se`: standard error of the measured phase lag (rad); None: no phase data.
    - `shape_se`: standard error of the measured centre line's points (m, normal to the line);
      None: no shape data. `shape_points`: points of the measured line, equally spaced in arc
      length; default one per bead diameter, ``round(L / 2a) + 1``.
    - `extent`: half-width of the square flow grid (m), default 0.9 L; `spacing`: its node
      spacing (m), default ``2 extent / 24`` (25 x 25 nodes), rounded to fit the extent.
    - `piv_window`: side of the PIV interrogation window (m), for the correlation of
      neighbouring vectors; `correlation`: instead, a measured ``(lags, rho)`` profile (lags in
      grid spacings, :func:`inverse._covariance.correlation_profile`), which enters as the
      fit's sandwich covariance does (:func:`_correlated_flow_information`). None for both:
      independent vectors.
    - `noise`: instead of `frame_noise` and `correlation`, the :class:`MeasuredNoise` of an
      average already taken (:func:`measured_noise`): one frame's vector noise is its
      ``relative_noise`` times this candidate's tip speed (PIV errors in pixels are about
      constant, and the inter-frame time is set for a fixed tip displacement; its
      ``frame_noise`` when it has no relative value), and the correlation its profile.
    - `exclude`: nodes closer than this to the model centre line carry no vector (m; default the
      radius a, where the model is the filament itself).
    - `label`: name in the table; default from the condition.
    """

    field: float
    frequency: float
    height: float
    fil: jaxfil.Filament | None = None
    frames: int = 100
    frame_noise: float | None = None
    relative_noise: float = 0.3
    phase_se: float | None = None
    shape_se: float | None = None
    shape_points: int | None = None
    extent: float | None = None
    spacing: float | None = None
    piv_window: float | None = None
    correlation: tuple | None = None
    exclude: float | None = None
    label: str | None = None
    noise: MeasuredNoise | None = None

    def replace(self, **changes) -> Candidate:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def name(self, fil) -> str:
        """``label``, or e.g. ``L=46.9um 3.44mT 2Hz +phase +shape``."""
        if self.label:
            return self.label
        f = self.fil if self.fil is not None else fil
        text = (f"L={1e6 * float(f.length):.3g}um {1e3 * self.field:.3g}mT "
                f"{self.frequency:g}Hz")
        return text + (" +phase" if self.phase_se is not None else "") + \
            (" +shape" if self.shape_se is not None else "")


@dataclasses.dataclass(frozen=True)
class DesignRow:
    """One candidate in a :class:`DesignResult`.

    **Fields:**
    - `index`, `label`, `candidate`.
    - `feasible`: False for a candidate above step-out (``step_out="mark"``); its SEs are inf.
    - `alone`: SEs of the candidate measured alone: ``{name: value}`` (SE of ln h, ln A, ln M;
      offsets in rad and m).
    - `added`: SEs of the shared parameters with the candidate added to the base (step 1).
    - `criterion`: the criterion with the candidate added to the base (the first greedy step).
    - `chosen`: the greedy step (1, 2, ...) at which it was chosen; 0 if not.
    """

    index: int
    label: str
    candidate: Candidate
    feasible: bool
    alone: dict
    added: dict
    criterion: float
    chosen: int


@dataclasses.dataclass(frozen=True)
class DesignStep:
    """One greedy step: the candidate chosen, the criterion and the SEs of the set so far
    (``{name: SE}``; ``height`` one per condition, base first)."""

    index: int
    criterion: float
    stderr: dict


@dataclasses.dataclass(frozen=True)
class ConditionInformation:
    """Fisher information of one condition in log coordinates.

    **Fields:**
    - `names`: its free components (``height``, ``bending_modulus``, ...).
    - `fisher`: (n, n) information; `shared`, `own`: positions of the shared and per-condition
      components.
    - `flow`, `phase`, `shape`: the parts (each (n, n)); they add up to `fisher`.
    - `sigma`: standard error of an averaged vector (m/s, inflation included); `inflation`: the
      scalar variance inflation of overlapping windows (1 with a measured correlation, which is
      in `flow` itself); `n_vectors`: components used.
    - `values`: the parameter values at the guess (SI); `phase_lag`: the model's (rad).
    """

    names: tuple
    fisher: np.ndarray
    shared: tuple
    own: tuple
    flow: np.ndarray
    phase: np.ndarray
    shape: np.ndarray
    sigma: float
    inflation: float
    n_vectors: int
    values: np.ndarray
    phase_lag: float

    def schur(self):
        """Information on the shared components with the own ones eliminated, and the pieces
        the own components' covariance needs: ``(S, F_oo^+, F_oo^+ F_os)``."""
        f, s, o = self.fisher, list(self.shared), list(self.own)
        f_oo_inv = _pinv(f[np.ix_(o, o)])[0]
        b = f_oo_inv @ f[np.ix_(o, s)]
        return f[np.ix_(s, s)] - f[np.ix_(s, o)] @ b, f_oo_inv, b


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """Result of :func:`design`; ``print(result)`` shows the table.

    **Fields:**
    - `rows`: one :class:`DesignRow` per candidate.
    - `steps`: the greedy steps (:class:`DesignStep`), `chosen`: their candidate indices.
    - `criterion`: its name; `base_stderr`: SEs of the base alone (None without a base);
      `base_criterion`: the criterion of the base alone (inf without one).
    - `information`: per candidate its :class:`ConditionInformation` (None where infeasible);
      `base_information`: the base's.
    - `shared`: names of the shared parameters; `free`: the free parameters.
    """

    rows: tuple
    steps: tuple
    chosen: tuple
    criterion: str
    base_stderr: dict | None
    base_criterion: float
    information: tuple
    base_information: tuple
    shared: tuple
    free: tuple

    def stderr_of(self, indices, with_base: bool = True) -> dict:
        """SEs (log parameters) of the candidates ``indices`` measured together (with the base):
        ``{name: SE}``, ``height`` one per condition (base first)."""
        infos = (list(self.base_information) if with_base else []) + \
            [self.information[i] for i in indices]
        if any(info is None for info in infos):
            raise ValueError("an infeasible candidate (above step-out) has no information")
        return combined_stderr(infos, self.shared)

    def table(self) -> str:
        """The rows as a text table."""
        shared_cols = [f"SE(ln {_SHORT[n]})" for n in self.shared]
        head = ["#", "condition", "SE(ln h)"] + shared_cols + \
            [f"+base {c}" for c in shared_cols] + [f"crit {self.criterion}", "chosen"]
        body = []
        for r in self.rows:
            cells = [str(r.index), r.label, _num(r.alone.get("height", math.nan))]
            cells += [_num(r.alone[n]) for n in self.shared]
            cells += [_num(r.added[n]) for n in self.shared]
            cells += [_num(r.criterion), (f"step {r.chosen}" if r.chosen else
                                          ("infeasible" if not r.feasible else ""))]
            body.append(cells)
        widths = [max(len(x) for x in col) for col in zip(head, *body)]
        fmt = lambda cells: "  ".join(c.ljust(w) if j == 1 else c.rjust(w)  # noqa: E731
                                      for j, (c, w) in enumerate(zip(cells, widths)))
        lines = [fmt(head), fmt(["-" * w for w in widths])] + [fmt(c) for c in body]
        if self.base_stderr is not None:
            lines.append("base alone: " + ", ".join(
                f"SE(ln {_SHORT[n]}) {_num(self.base_stderr[n])}" for n in self.shared)
                + f", criterion {_num(self.base_criterion)}")
        for k, st in enumerate(self.steps, 1):
            lines.append(f"step {k}: add #{st.index} ({self.rows[st.index].label}): " +
                         ", ".join(f"SE(ln {_SHORT[n]}) {_num(st.stderr[n])}"
                                   for n in self.shared) + f", criterion {_num(st.criterion)}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


_SHORT = {"bending_modulus": "A", "magnetization": "M"}


def _num(x) -> str:
    x = float(x)
    if not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    return f"{x:.3g}"


# --------------------------------------------------------------------------------- linear algebra
def _pinv(f):
    """Pseudo-inverse of a symmetric information matrix, the directions without information
    (eigenvalue of the diagonally scaled matrix below :data:`_RCOND` times the largest) left
    out; and which components such a direction touches."""
    f = 0.5 * (np.asarray(f, dtype=float) + np.asarray(f, dtype=float).T)
    if f.size == 0:
        return np.zeros_like(f), np.zeros(len(f), dtype=bool)
    d = np.sqrt(np.clip(np.diag(f), 1e-300, None))
    evals, evecs = np.linalg.eigh(f / np.outer(d, d))
    good = evals > _RCOND * max(evals.max(), 1e-300)
    inv = ((evecs[:, good] / evals[good]) @ evecs[:, good].T) / np.outer(d, d)
    blind = np.any(np.abs(evecs[:, ~good]) > 1e-6, axis=1) | (np.diag(f) <= 0)
    return inv, blind


def covariance(fisher):
    """Covariance from an information matrix: its inverse, with an infinite variance (and NaN
    covariances) for every component touched by a direction without information."""
    cov, blind = _pinv(fisher)
    cov[blind, :] = np.nan
    cov[:, blind] = np.nan
    cov[blind, blind] = np.inf
    return cov


def criterion_value(info_shared, shared, criterion: str) -> float:
    """The criterion of an information matrix on the shared parameters: the variance of the
    named one, or for ``"D"`` log det of their covariance (inf without information)."""
    cov = covariance(info_shared)
    if criterion == "D":
        evals = np.linalg.eigvalsh(0.5 * (info_shared + info_shared.T))
        if np.any(~np.isfinite(np.diag(cov))) or np.any(evals <= 0):
            return math.inf
        return float(-np.sum(np.log(evals)))
    return float(cov[shared.index(criterion), shared.index(criterion)])


def combined_stderr(infos, shared) -> dict:
    """SEs (log parameters) of conditions measured together: ``{name: SE}``; the shared ones
    from the summed Schur complements, per-condition ones (``height`` ...) one per condition."""
    parts = [info.schur() for info in infos]
    total = sum(p[0] for p in parts) if parts else np.zeros((len(shared),) * 2)
    cov_s = covariance(total)
    out = {n: float(np.sqrt(cov_s[j, j])) for j, n in enumerate(shared)}
    own = {}
    for info, (_, f_oo_inv, b) in zip(infos, parts):
        cov_o = f_oo_inv + b @ np.where(np.isfinite(cov_s), cov_s, 0.0) @ b.T
        se = np.sqrt(np.abs(np.diag(cov_o)))
        # an own component coupled to an undetermined shared one is undetermined as well
        blind = ~np.isfinite(np.diag(cov_s))
        se = np.where(np.any((np.abs(b) > 0) & blind[None, :], axis=1), np.inf, se)
        se = np.where(np.diag(f_oo_inv) > 0, se, np.inf)
        for j, pos in enumerate(info.own):
            own.setdefault(_owner(info.names[pos]), []).append(se[j])
    out.update({n: np.asarray(v) for n, v in own.items()})
    return out


def _owner(component: str) -> str:
    return component.split("[")[0]


# ------------------------------------------------------------------------------------ the noise
def noise_inflation(spacing: float, window=None, correlation=None) -> float:
    """Variance inflation of correlated neighbouring vectors: ``sum_d rho(d)`` over the grid
    offsets d, the factor by which the information of smooth features (what parameters are)
    falls short of that of independent vectors.

    **Arguments:**
    - `spacing`: node spacing of the grid (m).
    - `window`: PIV interrogation window (m): vectors are means over overlapping windows,
      ``rho = (1 - |dx|/W)(1 - |dy|/W)`` (their overlap), so the factor is ``(W/spacing)^2``
      for W a multiple of the spacing ((W/s)^2 fewer independent samples), 1 for W <= spacing.
    - `correlation`: instead, a measured ``(lags, rho)`` (lags in grid spacings, e.g.
      :func:`inverse._covariance.correlation_profile`), cut at the range where it falls below
      :data:`inverse._covariance.RANGE_CORRELATION` (as the fit's banded estimate is).

    **Returns:** the factor (>= 1 up to the noise of a measured profile; dimensionless).
    """
    if correlation is not None:
        lags, rho = (np.asarray(a, dtype=float) for a in correlation[:2])
        band = int(correlation_range([(lags.astype(int), rho, spacing)]))
        n = band + 1
        off = np.arange(-n, n + 1)
        dist = np.rint(np.hypot(*np.meshgrid(off, off))).astype(int)
        table = dict(zip(lags.astype(int), rho))
        total = sum(table.get(int(k), 0.0) for k in dist.ravel() if k < band)
        return float(max(total, 1.0))
    if window is None or window <= spacing:
        return 1.0
    m = int(math.ceil(window / spacing))
    tri = np.clip(1.0 - np.abs(np.arange(-m, m + 1)) * spacing / window, 0.0, None)
    return float(tri.sum() ** 2)


# ---------------------------------------------------------------------------- one condition
def _grid(c: Candidate, length: float):
    extent = 0.9 * length if c.extent is None else float(c.extent)
    spacing = 2.0 * extent / 24 if c.spacing is None else float(c.spacing)
    n = int(round(2.0 * extent / spacing)) + 1
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs)
    return gx, gy, (xs[1] - xs[0]) if n > 1 else spacing


def _distance_to_line(points, line):
    """Distance (P,) of points (P, 2) to a polyline (K, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pkc,kc->pk", points[:, None] - a[None], ab) /
                np.sum(ab**2, axis=1)[None], 0.0, 1.0)
    near = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - near, axis=-1), axis=1)


@eqx.filter_jit
def _shape_jacobian(theta, problem, model, index, weight, n_segments):
    """Points (S, 2) of the model centre line in the data's frame (the steady state's nodes
    rotated by the angle offset and shifted by the centre offset, interpolated at equally spaced
    arc lengths) and their Jacobian (S, 2, n) in the free coordinates."""
    def points(t):
        values = problem.transform.to_value(_fit.full_theta(t, problem, model))
        h, a_mod, m_mag, field, eta, angle, centre = _fit._unpack(values, model)
        fil = jaxfil.Filament(problem.length[0], problem.radius[0], a_mod[0], m_mag[0],
                              n_segments=n_segments)
        st = jaxfil.steady_state(fil, field[0], problem.frequencies[0], h[0], eta, throw=False)
        xy = _fit._rotate(st.nodes[:, :2], angle[0]) + centre[0]
        return xy[index] * (1.0 - weight[:, None]) + xy[index + 1] * weight[:, None]
    return points(theta), jax.jacfwd(points)(theta)


def _arclength_samples(n_segments: int, n_points: int):
    """Node index and interpolation weight of ``n_points`` equally spaced arc-length fractions."""
    s = np.linspace(0.0, n_segments, n_points)
    index = np.minimum(np.floor(s).astype(int), n_segments - 1)
    return index, s - index


def _check_candidate(c, what: str, fil):
    """ValueError naming ``what`` (``candidates[i]``) for a bad candidate; its filament."""
    if not isinstance(c, Candidate):
        raise ValueError(f"{what} must be an inverse.Candidate or a dict of its fields, got "
                         f"{type(c).__name__}")
    f = c.fil if c.fil is not None else fil
    if not isinstance(f, jaxfil.Filament):
        raise ValueError(f"{what}.fil must be a jaxfil.Filament, got {type(f).__name__}")
    positive = dict(field=("T", c.field), height=("m", c.height), frames=("", c.frames),
                    relative_noise=("of the tip speed", c.relative_noise),
                    frame_noise=("m/s", c.frame_noise), phase_se=("rad", c.phase_se),
                    shape_se=("m", c.shape_se), extent=("m", c.extent),
                    spacing=("m", c.spacing), piv_window=("m", c.piv_window))
    for name, (unit, value) in positive.items():
        if value is None:
            continue
        if not (isinstance(value, (int, float, np.floating, np.integer))
                and math.isfinite(value) and value > 0):
            raise ValueError(f"{what}.{name} must be positive and finite ({unit}), got "
                             f"{value!r}")
    if not (math.isfinite(c.frequency) and c.frequency != 0):
        raise ValueError(f"{what}.frequency must be finite and non-zero (Hz), got "
                         f"{c.frequency!r}")
    if not c.height > float(f.radius):
        raise ValueError(f"{what}.height = {c.height:g} m must exceed the filament radius "
                         f"{float(f.radius):g} m (the filament would touch the wall)")
    if c.exclude is not None and not (math.isfinite(c.exclude) and c.exclude >= 0):
        raise ValueError(f"{what}.exclude must be a length >= 0 (m), got {c.exclude!r}")
    if c.shape_points is not None and int(c.shape_points) < 3:
        raise ValueError(f"{what}.shape_points must be at least 3, got {c.shape_points!r}")
    if c.piv_window is not None and c.correlation is not None:
        raise ValueError(f"{what}: give piv_window or correlation, not both")
    if c.noise is not None:
        if not isinstance(c.noise, MeasuredNoise):
            raise ValueError(f"{what}.noise must be an inverse.MeasuredNoise (from "
                             f"inverse.measured_noise), got {type(c.noise).__name__}")
        clash = [n for n in ("frame_noise", "correlation", "piv_window")
                 if getattr(c, n) is not None]
        if clash:
            raise ValueError(f"{what}: noise (measured) replaces {', '.join(clash)}; give one")
    length = float(f.length)
    gx, _, spacing = _grid(c, length)
    if gx.shape[0] < 2:
        raise ValueError(f"{what}: the flow grid has one node (spacing {spacing:g} m over "
                         f"extent {c.extent!r} m)")
    return f


#: Candidates are evaluated this many at a time, as the fields of one joint problem: the fit's
#: own compiled program (:func:`inverse.fit_core`) for that many fields serves them all.
FIELDS_PER_PROGRAM = 2


def _noise_free_jacobian(prep):
    """Jacobian of the fit's residuals at the initial values for noise-free data, from the
    fit's own compiled program: first every component held (the program only evaluates the
    model: its residuals against zero data give the model field, its aux the model phase lags
    and whether the state exists), then the fit from the initial values to data equal to the
    model there, which stops where it starts, and its final Jacobian is that of
    :func:`inverse.fit`'s covariance at the truth.

    **Returns:** ``(jacobian (rows, p), ok (K,), phase_lag (K,))``.
    """
    problem, model = prep.problem, prep.model
    free_index = jnp.asarray(model.free_index)
    held = eqx.tree_at(lambda p: (p.values, p.hold), problem,
                       (jnp.zeros_like(problem.values),
                        jnp.zeros_like(problem.hold).at[free_index].set(True)))
    out = _fit.fit_core(prep.theta0, held, model, prep.options)
    ok = np.asarray(out.aux["ok"])
    lag = np.asarray(out.aux["phase_lag"])
    if not ok.all():
        return None, ok, lag
    clean = eqx.tree_at(lambda p: (p.values, p.phase_lag), problem,
                        (jnp.where(problem.mask, out.aux["model"], 0.0), jnp.asarray(lag)))
    out = _fit.fit_core(prep.theta0, clean, model, prep.options)
    return np.asarray(out.jacobian), np.asarray(out.aux["ok"]), lag


def _measured_correlation(c: Candidate):
    """The candidate's measured ``(lags, rho)`` correlation profile, or None."""
    if c.noise is not None:
        return c.noise.correlation
    return None if c.correlation is None else tuple(c.correlation[:2])


def _correlated_flow_information(j_flow, points, spacing, correlation):
    """Information of the flow rows when neighbouring vectors are correlated as measured.

    The fit weights vectors as independent and takes the sandwich covariance ``H^-1 M H^-1``
    (``H = J^T J``, ``M = J^T C J``, C the correlation of the rows: ``rho`` of the rounded node
    separation within the measured range, between equal components, as the fit's banded
    estimate); its inverse, ``H M^+ H``, is the information that covariance corresponds to.
    With ``C = s I`` it is ``H / s``, the scalar inflation; in general it is larger than
    ``H / sum(rho)``: the parameters' features are not smooth on the scale of the grid.
    """
    lags, rho = (np.asarray(a, dtype=float) for a in correlation)
    band = int(correlation_range([(lags.astype(int), rho, spacing)]))
    table = np.zeros(band)
    for lag, r in zip(lags.astype(int), rho):
        if 0 <= lag < band and math.isfinite(r):
            table[lag] = r
    table[0] = 1.0
    dist = np.rint(np.hypot(*(points[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
                   / spacing).astype(int)
    near = np.where(dist < band, table[np.minimum(dist, band - 1)], 0.0)
    jac = j_flow.reshape(len(points), 2, -1)
    h = j_flow.T @ j_flow
    m = np.einsum("icq,ij,jcr->qr", jac, near, jac)
    # a banded correlation need not be positive semi-definite: clip, as the fit does
    evals, evecs = np.linalg.eigh(0.5 * (m + m.T))
    m = (evecs * np.clip(evals, 0.0, None)) @ evecs.T
    return h @ _pinv(m)[0] @ h


def _flow_field(c: Candidate, fil, eta):
    """The candidate's grid as a VectorField of zeros (NaN where no vector) with its standard
    errors, the averaged vector's standard error (m/s) and the inflation; None above step-out
    (no steady state at the guess)."""
    length, radius = float(fil.length), float(fil.radius)
    state = jaxfil.steady_state(fil, c.field, c.frequency, c.height, eta, throw=False)
    if not bool(state.converged):
        return None
    gx, gy, spacing = _grid(c, length)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    exclude = radius if c.exclude is None else float(c.exclude)
    keep = _distance_to_line(pts, np.asarray(state.nodes)[:, :2]) >= exclude
    tip_speed = abs(2.0 * np.pi * c.frequency) * length / 2.0
    if c.noise is not None:
        frame_noise = c.noise.relative_noise * tip_speed \
            if math.isfinite(c.noise.relative_noise) else c.noise.frame_noise
    else:
        frame_noise = c.relative_noise * tip_speed if c.frame_noise is None else c.frame_noise
    # A measured correlation enters the information exactly (_correlated_flow_information);
    # overlapping windows as the scalar inflation.
    inflation = 1.0 if _measured_correlation(c) is not None else \
        noise_inflation(spacing, c.piv_window, None)
    sigma = frame_noise / math.sqrt(c.frames) * math.sqrt(inflation)
    u = np.where(keep, 0.0, np.nan).reshape(gx.shape)
    avg = piv.VectorField(x=gx, y=gy, u=u, v=u.copy(),
                          stderr=np.full((2,) + gx.shape, sigma), unit="m")
    return avg, sigma, inflation


def condition_informations(cands, fils, params: dict, *, free=DEFAULT_DESIGN_FREE,
                           model_options=None):
    """:class:`ConditionInformation` of every candidate at the guess ``params`` (None for one
    that steps out there: no steady state).

    Candidates of the same discretisation and grid size are evaluated
    :data:`FIELDS_PER_PROGRAM` at a time as the fields of one joint problem (the last group
    padded with a copy of its last candidate): every field's rows depend only on its own
    height (and offsets) and the shared A and M, so each candidate's information is its own
    block of the joint Jacobian.

    **Arguments:**
    - `cands`, `fils`: the :class:`Candidate` s and their filaments (lengths, radii,
      ``n_segments``).
    - `params`: ``{"bending_modulus", "magnetization", "viscosity"}`` (SI), the guess.
    - `free`: the free parameters (a subset of :data:`DESIGN_FREE`).
    - `model_options`: more keyword arguments of :func:`inverse.prepare` for the flow model
      (``window``, ``averaging_radius``, ``window_order``, ``depth_of_correlation``, ...).
    """
    a_mod, m_mag, eta = (float(params[k]) for k in ("bending_modulus", "magnetization",
                                                       "viscosity"))
    fils = [jaxfil.Filament(f.length, f.radius, a_mod, m_mag, n_segments=f.n_segments)
            for f in fils]
    fields = [_flow_field(c, f, eta) for c, f in zip(cands, fils)]
    out = [None] * len(cands)
    groups = {}
    for i, fld in enumerate(fields):
        if fld is not None:
            groups.setdefault((fils[i].n_segments, fld[0].shape), []).append(i)
    for members in groups.values():
        for start in range(0, len(members), FIELDS_PER_PROGRAM):
            chunk = members[start:start + FIELDS_PER_PROGRAM]
            padded = chunk + [chunk[-1]] * (FIELDS_PER_PROGRAM - len(chunk))
            infos = _chunk_informations([cands[i] for i in padded], [fils[i] for i in padded],
                                        [fields[i] for i in padded], eta, free,
                                        model_options)
            for i, info in zip(chunk, infos):
                out[i] = info
    return out


def _log_coordinates(prep):
    """The free components of a prepared fit, their values at the initial point (SI) and the
    factors ``d theta / d ln p`` (``p / (dp/dtheta)`` for positive parameters, ``1 /
    (dp/dtheta)`` for offsets, which stay in rad and m) that turn Jacobian columns in the fit's
    coordinates into log ones."""
    free_index = np.asarray(prep.model.free_index)
    tr = prep.problem.transform
    values = np.asarray(tr.to_value(prep.problem.theta_fixed))[free_index]
    dvalue = np.asarray(tr.derivative(prep.problem.theta_fixed))[free_index]
    names = tuple(prep.spec.component_names(free_only=True))
    positive = np.array([_owner(n) in ("height",) + SHARED for n in names])
    return names, values, np.where(positive, values, 1.0) / dvalue


def _chunk_informations(cands, fils, fields, eta, free, model_options):
    """The informations of the candidates of one joint problem (see
    :func:`condition_informations`); None for one whose model fails."""
    k = len(cands)
    lags = [None if c.phase_se is None else (0.0, c.phase_se) for c in cands]
    prep = _fit.prepare([f[0] for f in fields], fils, field=[c.field for c in cands],
                        frequencies=[c.frequency for c in cands], viscosity=eta, free=free,
                        initial={"height": [c.height for c in cands]},
                        phase_lags=lags if any(g is not None for g in lags) else None,
                        **(model_options or {}))
    problem = prep.problem
    jac, ok, lag = _noise_free_jacobian(prep)
    if jac is None:
        return [None] * k
    names, values, to_log = _log_coordinates(prep)
    jac = jac * to_log
    n_rows = int(np.prod(problem.mask.shape[1:]))  # flow rows of one field
    n_flow = k * n_rows
    shared_cols = [j for j, n in enumerate(names) if n in SHARED]
    infos = []
    for f in range(k):
        c = cands[f]
        own_cols = [j for j, n in enumerate(names) if n not in SHARED and
                    n.split("[", 1)[1].split("]")[0].split(",")[0] == str(f)]
        cols = own_cols[:1] + shared_cols + own_cols[1:]  # height, A, M, offsets
        j_flow = jac[f * n_rows:(f + 1) * n_rows][:, cols]
        measured = _measured_correlation(c)
        if measured is None:
            f_flow = j_flow.T @ j_flow
        else:
            f_flow = _correlated_flow_information(
                j_flow, np.asarray(problem.points[f]), _grid(c, float(fils[f].length))[2],
                measured)
        f_phase = np.zeros_like(f_flow)
        if c.phase_se is not None:
            row = jac[n_flow + f, cols]
            f_phase = np.outer(row, row)
        local = tuple(names[j].replace(f"[{f}", "[0") for j in cols)
        f_shape = np.zeros_like(f_flow)
        if c.shape_se is not None:
            f_shape = _shape_information(c, fils[f], eta, free, local)
        shared = tuple(j for j, n in enumerate(local) if n in SHARED)
        own = tuple(j for j, n in enumerate(local) if n not in SHARED)
        infos.append(ConditionInformation(
            names=local, fisher=f_flow + f_phase + f_shape, shared=shared, own=own,
            flow=f_flow, phase=f_phase, shape=f_shape, sigma=fields[f][1],
            inflation=fields[f][2], n_vectors=int(np.asarray(problem.mask[f]).sum()),
            values=values[cols], phase_lag=float(lag[f])))
    return infos


def _shape_information(c: Candidate, fil, eta, free, names):
    """Fisher information (in the log coordinates of ``names``) of the candidate's centre line:
    the normal displacement of the model line at its sample points per parameter, over
    ``shape_se``."""
    length, radius = float(fil.length), float(fil.radius)
    prep = _fit.prepare([_flow_field(c, fil, eta)[0]], fil, field=[c.field],
                        frequencies=[c.frequency], viscosity=eta, free=free,
                        initial={"height": [c.height]})
    problem, model = prep.problem, prep.model
    n_pts = int(c.shape_points) if c.shape_points is not None else \
        int(round(length / (2.0 * radius))) + 1
    index, weight = _arclength_samples(fil.n_segments, n_pts)
    line, dline = _shape_jacobian(prep.theta0, problem, model, jnp.asarray(index),
                                  jnp.asarray(weight), fil.n_segments)
    own_names, _, to_log = _log_coordinates(prep)
    dline = np.asarray(dline) * to_log
    line = np.asarray(line)
    # normals of the line at the guess, from the tangent by differences of its points
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    j_shape = np.einsum("sc,scq->sq", normal, dline) / c.shape_se
    j_shape = j_shape[:, [own_names.index(n) for n in names]]
    return j_shape.T @ j_shape


def _step_out_message(c: Candidate, fil, params, what: str) -> str:
    fil = jaxfil.Filament(fil.length, fil.radius, params["bending_modulus"],
                          params["magnetization"], n_segments=fil.n_segments)
    _, zperp = jaxfil.drag_coefficients(fil.length, fil.radius, c.height, params["viscosity"])
    fc = 12 * float(params["magnetization"]) * c.field / (2 * np.pi * float(zperp) *
                                                          float(fil.length) ** 2)
    return (f"{what} ({c.name(fil)}): no steady state at {c.frequency:g} Hz, "
            f"{1e3 * c.field:.3g} mT, L = {1e6 * float(fil.length):.3g} um, h = "
            f"{1e6 * c.height:.3g} um for the guessed A and M -- the frequency is above "
            f"step-out (rigid-rod estimate {fc:.3g} Hz); lower it or raise the field, or pass "
            "step_out='mark' to keep it as an infeasible row")


def _as_candidates(items, what):
    if items is None:
        return []
    if isinstance(items, (Candidate, dict)):
        items = [items]
    out = []
    for i, c in enumerate(items):
        if isinstance(c, dict):
            try:
                c = Candidate(**c)
            except TypeError as err:
                raise ValueError(f"{what}[{i}]: {err}") from None
        out.append(c)
    return out


def design(fil, candidates, params=None, *, criterion: str = "bending_modulus", k: int = 1,
           base=None, free=DEFAULT_DESIGN_FREE, step_out: str = "raise",
           model_options=None) -> DesignResult:
    """Expected standard errors of candidate measurements and a greedy choice of the next ones.

    For every candidate, its Fisher information at the guess (module docstring); then, starting
    from the `base` (conditions already measured), `k` times the candidate that, added, minimises
    the `criterion`, without repetition. A and M are shared by all conditions, heights (and
    offsets, when free) are one per condition.

    **Arguments:**
    - `fil`: the :class:`jaxfil.Filament` of candidates without their own; its bending modulus
      and magnetisation are the guess unless `params` gives them.
    - `candidates`: :class:`Candidate` s (or dicts of their fields).
    - `params`: the guess ``{"bending_modulus": J m, "magnetization": A m, "viscosity": Pa s}``
      (missing ones from `fil`, viscosity 1e-3).
    - `criterion`: ``"bending_modulus"`` or ``"magnetization"`` (minimise the variance of its
      log), or ``"D"`` (minimise log det of the covariance of (ln A, ln M); the heights are
      nuisance parameters, one per condition, so they are left out).
    - `k`: conditions to choose (at most the number of feasible candidates).
    - `base`: candidates already measured (their information is added first).
    - `free`: free parameters, among :data:`DESIGN_FREE` (``angle_offset`` and
      ``centre_offset`` as nuisance parameters of the fit, when it frees them).
    - `step_out`: ``"raise"``: a candidate without a steady state at the guess (above step-out)
      is a ``ValueError`` naming it; ``"mark"``: its row is infeasible (inf SEs), never chosen.
    - `model_options`: more arguments of :func:`inverse.prepare` for the flow model.

    **Returns:** a :class:`DesignResult`.
    """
    if not isinstance(fil, jaxfil.Filament):
        raise ValueError(f"fil must be a jaxfil.Filament, got {type(fil).__name__}")
    cands = _as_candidates(candidates, "candidates")
    if not cands:
        raise ValueError("candidates is empty: give at least one inverse.Candidate")
    base_c = _as_candidates(base, "base")
    free = (free,) if isinstance(free, str) else tuple(free)
    bad = [n for n in free if n not in DESIGN_FREE]
    if bad or "height" not in free:
        raise ValueError(f"free must include 'height' and name parameters among "
                         f"{DESIGN_FREE}, got {free}")
    shared = tuple(n for n in SHARED if n in free)
    if not shared:
        raise ValueError("free has neither bending_modulus nor magnetization: nothing shared "
                         "to design for")
    if criterion not in CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; choose from {CRITERIA}")
    if criterion != "D" and criterion not in shared:
        raise ValueError(f"criterion {criterion!r} is not free (free: {free})")
    if step_out not in STEP_OUT:
        raise ValueError(f"step_out must be one of {STEP_OUT}, got {step_out!r}")
    if isinstance(k, bool) or int(k) != k or k < 0:
        raise ValueError(f"k must be an integer >= 0, got {k!r}")
    guess = {"bending_modulus": float(fil.bending_modulus),
             "magnetization": float(fil.magnetization), "viscosity": 1e-3}
    for name, value in (params or {}).items():
        if name not in guess:
            raise ValueError(f"params: unknown parameter {name!r}; give {tuple(guess)}")
        if not (math.isfinite(float(value)) and float(value) > 0):
            raise ValueError(f"params[{name!r}] must be positive and finite (SI), got {value!r}")
        guess[name] = float(value)
    fils = [_check_candidate(c, f"candidates[{i}]", fil) for i, c in enumerate(cands)]
    base_fils = [_check_candidate(c, f"base[{i}]", fil) for i, c in enumerate(base_c)]

    base_infos = condition_informations(base_c, base_fils, guess, free=free,
                                        model_options=model_options)
    infos = condition_informations(cands, fils, guess, free=free, model_options=model_options)
    for what, items, got, fs in (("base", base_c, base_infos, base_fils),
                                 ("candidates", cands, infos, fils)):
        for i, info in enumerate(got):
            if info is None and (step_out == "raise" or what == "base"):
                raise ValueError(_step_out_message(items[i], fs[i], guess, f"{what}[{i}]"))
    base_infos, infos = tuple(base_infos), tuple(infos)
    feasible = [i for i, info in enumerate(infos) if info is not None]
    if k > len(feasible):
        raise ValueError(f"k = {k} exceeds the {len(feasible)} feasible candidates")

    schur = {i: infos[i].schur()[0] for i in feasible}
    base_total = sum((b.schur()[0] for b in base_infos), np.zeros((len(shared),) * 2))
    first = {i: criterion_value(base_total + schur[i], shared, criterion) for i in feasible}
    chosen, steps, total = [], [], base_total
    for _ in range(int(k)):
        left = [i for i in feasible if i not in chosen]
        values = {i: criterion_value(total + schur[i], shared, criterion) for i in left}
        best = min(left, key=lambda i: (values[i], i))
        chosen.append(best)
        total = total + schur[best]
        steps.append(DesignStep(best, values[best],
                                combined_stderr(list(base_infos) + [infos[i] for i in chosen],
                                                shared)))
    rows = []
    for i, (c, f) in enumerate(zip(cands, fils)):
        if infos[i] is None:
            inf = {n: math.inf for n in ("height",) + shared}
            rows.append(DesignRow(i, c.name(f), c, False, inf, dict(inf), math.inf, 0))
            continue
        alone = combined_stderr([infos[i]], shared)
        alone = {n: (float(v[0]) if np.ndim(v) else v) for n, v in alone.items()}
        added = combined_stderr(list(base_infos) + [infos[i]], shared)
        rows.append(DesignRow(i, c.name(f), c, True, alone,
                              {n: added[n] for n in shared}, first[i],
                              chosen.index(i) + 1 if i in chosen else 0))
    base_stderr = combined_stderr(list(base_infos), shared) if base_infos else None
    base_crit = criterion_value(base_total, shared, criterion) if base_infos else math.inf
    return DesignResult(tuple(rows), tuple(steps), tuple(chosen), criterion, base_stderr,
                        base_crit, infos, base_infos, shared, free)
