"""Many independent joint fits (N experiments x K frequencies) as one vmapped, sharded job.

Each experiment is what :func:`inverse.fit` takes: K averaged fields of one filament at K
frequencies. Each experiment is prepared on the host by :func:`inverse.prepare`, as ``fit``
prepares one (validation, initial heights, parameter coordinates), padded to a common number of
data points and stacked. :func:`inverse._fit.fit_core` is then vmapped over them inside one
jitted program whose batch axis is sharded over all devices (and hosts, after
:func:`jaxfil.distributed.initialize`). Each experiment's result is assembled as ``fit``
assembles it. A failed model evaluation in one experiment rejects that experiment's trial steps
only, so one failing experiment never stops the batch; its status is in ``BatchFit.code``.
tests/test_batch_fit.py checks that every item equals a separate ``fit`` of it.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from jaxfil.distributed import BATCH_AXIS, batch_mesh, gather_to_all, place_global

from ._fit import (
    DEFAULT_FREE,
    SHARED,
    JointProblem,
    Prepared,
    _assemble,
    _parse_free,
    fit_core,
    prepare,
)


@dataclasses.dataclass(frozen=True)
class BatchFit:
    """The results of :func:`fit_batch`, one per experiment, with the statuses as arrays.

    **Fields:**
    - `results`: list of N :class:`FitResult`, as :func:`inverse.fit` returns them.
    - `converged`: (N,) whether each fit converged with every inner solve succeeding.
    - `code`: (N,) optimiser status: 0 converged, 1 iteration limit, 2 optimiser failure,
      3 model could not be evaluated (e.g. a frequency above step-out).
    - `n_steps`: (N,) iterations taken.
    - `messages`: list of N status messages in words.
    """

    results: list
    converged: np.ndarray
    code: np.ndarray
    n_steps: np.ndarray
    messages: list

    def params(self, name: str) -> np.ndarray:
        """One parameter over the batch: shape (N,) + its shape in one fit (e.g. (N, K) heights)."""
        return np.stack([np.asarray(r.params[name]) for r in self.results])

    def stderr(self, name: str) -> np.ndarray:
        """Standard errors of one parameter over the batch, laid out as :meth:`params`."""
        return np.stack([np.asarray(r.stderr[name]) for r in self.results])

    def __len__(self) -> int:
        return len(self.results)


def _prepare(avgs, fil, field, frequencies, viscosity, *, what, **options) -> Prepared:
    """One experiment's arrays, built by :func:`inverse.prepare` itself (host side); a bad input
    raises ``ValueError`` naming the experiment."""
    try:
        return prepare(avgs, fil, field, frequencies, viscosity, **options)
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from None


def _pad_points(problem: JointProblem, n_points: int) -> JointProblem:
    """Pad the data-point axis to ``n_points`` with unused points (mask False), as stack_padded
    does within one experiment, so that experiments on different grids stack."""
    extra = n_points - problem.points.shape[1]
    if extra == 0:
        return problem

    def pad(a, fill):
        block = jnp.broadcast_to(fill, (a.shape[0], extra) + a.shape[2:])
        return jnp.concatenate([a, block.astype(a.dtype)], axis=1)

    return eqx.tree_at(
        lambda p: (p.points, p.values, p.sigma, p.mask), problem,
        (pad(problem.points, problem.points[:, :1]), pad(problem.values, 0.0),
         pad(problem.sigma, 1.0), pad(problem.mask, False)))


def _pad_shape(problem: JointProblem, n_points: int) -> JointProblem:
    """Pad the shape-point axis to ``n_points`` with unused points (mask False)."""
    extra = n_points - problem.shape_mask.shape[1]
    if extra == 0:
        return problem

    def pad(a, fill):
        block = jnp.full((a.shape[0], extra) + a.shape[2:], fill, dtype=a.dtype)
        return jnp.concatenate([a, block], axis=1)

    return eqx.tree_at(lambda p: (p.shape_points, p.shape_sigma, p.shape_mask), problem,
                       (pad(problem.shape_points, 0.0), pad(problem.shape_sigma, 1.0),
                        pad(problem.shape_mask, False)))


@functools.lru_cache(maxsize=16)
def _batched_fit_core(mesh, model, options):
    """``jit(vmap(fit_core))`` with the experiment axis sharded over ``mesh`` (cached)."""
    batch = NamedSharding(mesh, P(BATCH_AXIS))

    def constrain(tree):
        return jax.lax.with_sharding_constraint(tree, batch)

    def run(theta0, problem):
        theta0, problem = constrain((theta0, problem))
        out = jax.vmap(lambda t, p: fit_core(t, p, model, options))(theta0, problem)
        return constrain(out)

    return jax.jit(run)


def _per_item(value, n, name, item_ndim=None):
    """``value`` for each of the n experiments: given per experiment (a list of n objects, or an
    array with one more dimension than one experiment's ``item_ndim``), or shared by all."""
    if item_ndim is None:
        per_item = isinstance(value, (list, tuple))
    else:
        try:
            ndim = np.ndim(value)
        except ValueError:  # ragged: a list of per-experiment sequences of different lengths
            ndim = item_ndim + 1 if isinstance(value, (list, tuple)) else 0
        per_item = ndim == item_ndim + 1
    if not per_item:
        return [value] * n
    if len(value) != n:
        raise ValueError(f"{name} has {len(value)} entries for {n} experiments")
    return list(value)


def _depth(value) -> int:
    """Nesting depth of a (possibly ragged) list of numbers: 0 for a number."""
    if isinstance(value, (list, tuple)):
        return 1 + max((_depth(v) for v in value), default=0)
    return np.ndim(value)


def fit_batch(experiments, fil, field=3.44e-3, frequencies=(1.0,), viscosity=1e-3, *,
              free=DEFAULT_FREE, initial=None, bounds=None, priors=None, components=(0, 1),
              focal_plane=None, depth_of_correlation=None, depth_order: int = 5, window=None,
              averaging_radius=None, window_order: int = 3, method: str = "lm",
              loss: str = "linear", f_scale: float = 1.0,
              max_steps: int | None = None, absolute_sigma: bool = False,
              confidence: float = 0.95, height_lines=(-0.25, 0.25),
              identifiability_threshold: float = 1.0, devices=None, share=SHARED,
              phase_lags=None, shapes=None) -> BatchFit:
    """Fit N independent experiments (each K fields at K frequencies) in one sharded job.

    Every experiment is fitted as :func:`inverse.fit` would fit it alone, with the same result,
    but all of them run in one jitted program, vmapped over the experiments and sharded over
    ``devices``. Use it for designs of experiments, or for many filaments measured the same way.

    **Arguments:**
    - `experiments`: a list of N experiments, each one :class:`piv.VectorField` or a list of K of
      them (metres, co-rotating frame), as ``avgs`` of :func:`inverse.fit`. All experiments need
      the same K.
    - `fil`: a :class:`jaxfil.Filament`, or a list of N, each a filament or a list of K (one
      per condition, as ``fil`` of :func:`inverse.fit`; the same ``n_segments`` pattern in every
      experiment): length and radius fixed, bending modulus and magnetisation the initial values.
    - `field` (T): one value; a list of N values (one per experiment); or a list of N lists of
      K (one per condition of each experiment: ``[amplitudes] * N`` for the same ones).
    - `viscosity` (Pa s): one value, or a list of N.
    - `phase_lags`: None, or a list of N, each what ``phase_lags`` of :func:`inverse.fit` takes.
    - `shapes`: None, or a list of N, each what ``shapes`` of :func:`inverse.fit` takes (the
      numbers of points may differ: they are padded).
    - `frequencies`: (K,) Hz shared by all experiments, or a list of N such sequences.
    - `initial`, `bounds`: as in :func:`inverse.fit`; one dict, or a list of N dicts.
    - `free`, `priors`, `share`, `components`, `focal_plane`, `depth_of_correlation`, `depth_order`,
      `window`, `averaging_radius`, `window_order`, `method`, `loss`, `f_scale`, `max_steps`,
      `absolute_sigma`, `confidence`, `height_lines`, `identifiability_threshold`: as in
      :func:`inverse.fit`, the same for all experiments.
    - `devices`: devices to shard over; default all (``jax.devices()``).

    Undetermined components are reported (``result.determined``) but not held and profiled as
    :func:`inverse.fit` does (``undetermined="report"``); refit such an experiment with
    :func:`inverse.fit` for its profile interval. Priors apply as in :func:`inverse.fit`.

    **Returns:** a :class:`BatchFit` with a :class:`FitResult` per experiment and (N,) status
    arrays. Bad input raises ``ValueError`` naming the experiment; a fit that fails numerically is
    reported in its status and never stops the others.
    """
    experiments = list(experiments)
    n = len(experiments)
    if n == 0:
        raise ValueError("experiments is empty: give at least one experiment")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    free = _parse_free(free)
    fils = _per_item(fil, n, "fil")
    # one amplitude per experiment (scalars), or per experiment one per condition (lists)
    fields_ = _per_item(field, n, "field", 1 if _depth(field) == 2 else 0)
    viscosities = _per_item(viscosity, n, "viscosity", 0)
    freq_lists = _per_item(frequencies, n, "frequencies", 1)
    initials = _per_item(initial, n, "initial")
    bounds_ = _per_item(bounds, n, "bounds")
    lags = _per_item(phase_lags, n, "phase_lags") if phase_lags is not None else [None] * n
    shapes_ = _per_item(shapes, n, "shapes") if shapes is not None else [None] * n
    options = dict(free=free, priors=priors, share=share, components=components,
                   focal_plane=focal_plane,
                   depth_of_correlation=depth_of_correlation, depth_order=depth_order,
                   window=window, averaging_radius=averaging_radius, window_order=window_order,
                   method=method, loss=loss, f_scale=f_scale, max_steps=max_steps,
                   height_lines=height_lines)
    prepared = [
        _prepare(experiments[i], fils[i], fields_[i], freq_lists[i], viscosities[i],
                 initial=initials[i], bounds=bounds_[i], phase_lags=lags[i], shapes=shapes_[i],
                 what=f"experiments[{i}]", **options)
        for i in range(n)]
    model = prepared[0].model
    for i, item in enumerate(prepared):
        if item.model != model:
            raise ValueError(
                f"experiments[{i}] differs in structure from experiments[0] (number of fields "
                f"{item.model.n_fields} vs {model.n_fields}, n_segments {item.model.n_segments} "
                f"vs {model.n_segments}, parameter shapes {item.spec.shapes} vs "
                f"{prepared[0].spec.shapes}): a batch needs the same K, n_segments and "
                "parameter layout throughout")
    options = prepared[0].options

    mesh = batch_mesh(devices)
    padded = -(-n // mesh.size) * mesh.size
    n_points = max(item.problem.points.shape[1] for item in prepared)
    n_shape = max(item.problem.shape_mask.shape[1] for item in prepared)
    problems = [_pad_shape(_pad_points(item.problem, n_points), n_shape) for item in prepared]
    # Pad the batch with copies of the last experiment (a valid fit; results dropped).
    problems += [problems[-1]] * (padded - n)
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                                     *problems)
    theta0 = np.zeros((padded, len(model.free_index)))
    batch = NamedSharding(mesh, P(BATCH_AXIS))
    out = _batched_fit_core(mesh, model, options)(*place_global((theta0, stacked), batch))
    if jax.process_count() > 1:
        out = gather_to_all(out, mesh)
    out = jax.tree_util.tree_map(np.asarray, out)

    results = []
    for i, item in enumerate(prepared):
        out_i = jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i]), out)
        # The padded points carry mask False, so item i of the stack is its own problem.
        problem_i = jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i]), stacked)
        results.append(_assemble(out_i, problem_i, model, options, item.spec, item.datas,
                                 item.fields, np.asarray(item.frequencies), absolute_sigma,
                                 confidence, identifiability_threshold, item.notes,
                                 priors=item.priors))
    return BatchFit(results=results,
                    converged=np.array([r.converged for r in results]),
                    code=np.asarray(out.code[:n]).astype(int),
                    n_steps=np.asarray(out.n_steps[:n]).astype(int),
                    messages=[r.message for r in results])

