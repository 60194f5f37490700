"""From averaged fields (piv.VectorField in metres) to the flat arrays a fit works on.

Host-side (numpy) and done once per fit: which vectors count, their weights, and how many were
dropped and why. A component enters the fit when its position and value are finite, its flag (if
any) is valid or replaced, and its standard error (if the field has one) is finite and positive.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import piv
from piv import FLAG_REPLACED, FLAG_VALID


@dataclasses.dataclass(frozen=True)
class FieldData:
    """The usable vectors of one averaged field.

    **Fields:**
    - `points`: (P, 2) positions (m), co-rotating frame; every grid node is kept (P = grid
      size, so fields on one grid share compiled shapes whatever their masks), nodes without a
      finite position are put on a finite one and never used.
    - `values`: (P, 2) measured (u, v) (m/s); 0 where unused.
    - `sigma`: (P, 2) standard errors (m/s); 1 where unused or where the field has none.
    - `mask`: (P, 2) which components enter the fit.
    - `index`: (P,) flat index of each point in the field's grid (for residual maps).
    - `shape`: grid shape of the field.
    - `dropped`: counts of components left out, by reason.
    - `has_stderr`: whether the weights are the field's standard errors.
    - `spread`: (P, 3) second central moments (xx, yy, xy, m^2) of the positions of the
      vectors averaged at each point, when the field has ``centroid`` and ``spread`` (then
      `points` are the centroids); None otherwise.
    """

    points: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    mask: np.ndarray
    index: np.ndarray
    shape: tuple[int, ...]
    dropped: dict
    has_stderr: bool
    spread: np.ndarray | None = None

    @property
    def n_used(self) -> int:
        return int(self.mask.sum())


def check_field(field, what: str = "field") -> None:
    if not isinstance(field, piv.VectorField):
        raise ValueError(f"{what} must be a piv.VectorField, got {type(field).__name__}")
    if field.unit != "m":
        raise ValueError(f"{what} has unit {field.unit!r}; the fit needs metres and m/s "
                         "(convert with piv.to_physical)")
    if np.size(field.u) == 0:
        raise ValueError(f"{what} is empty: no vectors to fit")


def field_data(field, components=(0, 1), use_stderr: bool = True, select=None,
               what: str = "field") -> FieldData:
    """Extract the usable vectors of ``field``.

    **Arguments:**
    - `field`: a :class:`piv.VectorField` in metres; with ``centroid`` and ``spread`` (from
      :func:`piv.corotating_average`) the points are the centroids (the grid node where a
      node has none) and their moments go into the window model.
    - `components`: which velocity components to fit (0 = u, 1 = v).
    - `use_stderr`: weight by the field's standard errors when it has them.
    - `select`: optional boolean array of the grid's shape restricting the points.
    - `what`: name used in error messages.

    **Returns:** a :class:`FieldData`. Raises ``ValueError`` when nothing usable is left.
    """
    check_field(field, what)
    x, y = (np.asarray(a, dtype=float).ravel() for a in (field.x, field.y))
    spread = None
    if field.centroid is not None and field.spread is not None:
        # The node's value is the mean flow about its vectors' centroid: the data position.
        c = np.asarray(field.centroid, dtype=float).reshape(2, -1)
        have = np.isfinite(c).all(axis=0)
        x, y = np.where(have, c[0], x), np.where(have, c[1], y)
        m = np.asarray(field.spread, dtype=float).reshape(3, -1).T
        spread = np.where(np.isfinite(m).all(axis=1)[:, None] & have[:, None], m, 0.0)
    uv = np.stack([np.asarray(field.u, dtype=float).ravel(),
                   np.asarray(field.v, dtype=float).ravel()], axis=-1)
    n = x.size
    base = np.ones(n, dtype=bool) if select is None else np.asarray(select, bool).ravel().copy()
    if base.size != n:
        raise ValueError(f"select must have the field's shape {field.shape}")
    dropped = dict(outside_selection=int(2 * np.sum(~base)), non_finite_position=0, flagged=0,
                   nan_vector=0, no_stderr=0, component_not_fitted=0)
    pos_ok = np.isfinite(x) & np.isfinite(y)
    dropped["non_finite_position"] = int(2 * np.sum(base & ~pos_ok))
    ok = base & pos_ok
    if field.flags is not None:
        f = np.asarray(field.flags).ravel()
        flag_ok = (f == FLAG_VALID) | (f == FLAG_REPLACED)
        dropped["flagged"] = int(2 * np.sum(ok & ~flag_ok))
        ok &= flag_ok
    mask = np.repeat(ok[:, None], 2, axis=1)
    finite = np.isfinite(uv)
    dropped["nan_vector"] = int(np.sum(mask & ~finite))
    mask &= finite
    has_stderr = use_stderr and field.stderr is not None
    sigma = np.ones_like(uv)
    if has_stderr:
        se = np.asarray(field.stderr, dtype=float).reshape(2, -1).T
        se_ok = np.isfinite(se) & (se > 0)
        dropped["no_stderr"] = int(np.sum(mask & ~se_ok))
        mask &= se_ok
        sigma = np.where(mask, se, 1.0)
    wanted = np.zeros(2, dtype=bool)
    wanted[list(components)] = True
    dropped["component_not_fitted"] = int(np.sum(mask & ~wanted[None, :]))
    mask &= wanted[None, :]
    if not mask.any():
        detail = ", ".join(f"{k}: {v}" for k, v in dropped.items() if v)
        raise ValueError(f"{what} has no usable vectors (all masked, NaN or without a standard "
                         f"error; dropped components: {detail or 'none'})")
    anchor = np.flatnonzero(pos_ok)[0]
    px = np.where(pos_ok, x, x[anchor])
    py = np.where(pos_ok, y, y[anchor])
    return FieldData(
        points=np.column_stack([px, py]), values=np.where(mask, uv, 0.0), sigma=sigma,
        mask=mask, index=np.arange(n), shape=field.shape, dropped=dropped,
        has_stderr=has_stderr, spread=spread)


def stack_padded(datas):
    """Pad a list of :class:`FieldData` to one length: arrays (K, P, 2) and masks.

    Padding points sit at a harmless position (the first real point) with mask False, so the model
    can be evaluated on all of them and vmapped over the K fields.
    """
    p = max(len(d.points) for d in datas)

    def pad(a, fill):
        extra = p - a.shape[0]
        if extra == 0:
            return a
        block = np.broadcast_to(fill, (extra,) + a.shape[1:])
        return np.concatenate([a, block], axis=0)

    points = np.stack([pad(d.points, d.points[0]) for d in datas])
    values = np.stack([pad(d.values, 0.0) for d in datas])
    sigma = np.stack([pad(d.sigma, 1.0) for d in datas])
    mask = np.stack([pad(d.mask, False) for d in datas])
    return points, values, sigma, mask
