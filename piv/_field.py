"""The vector-field container shared by ``piv`` and ``inverse``."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

# Per-vector type flags (PIVlab's typevector, renumbered so that 0 means an ordinary valid vector).
FLAG_VALID = 0  #: measured and passed validation
FLAG_REPLACED = 1  #: rejected by validation and replaced by local interpolation
FLAG_MASKED = 2  #: window covered by the mask beyond the chosen fraction; u, v are NaN
FLAG_INVALID = 3  #: rejected and not replaceable (no valid neighbours); u, v are NaN

UNITS = ("px", "m")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class VectorField:
    """A 2-D vector field on a grid of points.

    Parameters
    ----------
    x, y : array, shape (ny, nx)
        Point coordinates. In ``unit="px"``: image coordinates, x along columns (right), y along
        rows (down), origin at the centre of pixel (0, 0). In ``unit="m"``: metres in a right-handed
        frame whose z axis points up into the fluid (see :func:`piv.to_physical`).
    u, v : array, shape (ny, nx)
        Velocity components: pixels per frame (``"px"``) or metres per second (``"m"``).
        NaN where no vector exists (masked or invalid).
    stderr : array, shape (2, ny, nx), optional
        Standard error of (u, v) per point, same unit as u, v (averaged fields).
    count : array, shape (ny, nx), optional
        Number of samples that went into each averaged vector.
    flags : int array, shape (ny, nx), optional
        ``FLAG_VALID``, ``FLAG_REPLACED``, ``FLAG_MASKED`` or ``FLAG_INVALID`` per vector.
    snr : array, shape (ny, nx), optional
        Correlation peak ratio (first / second peak) per vector.
    unit : {"px", "m"}
    centroid : array, shape (2, ny, nx), optional
        Mean position (x, y) of the samples averaged into each vector (same unit as x, y; NaN
        where none), from :func:`piv.corotating_average`; a node's value is the mean of the PIV
        vectors near it, so it stands for the flow about this point, not about (x, y).
    spread : array, shape (3, ny, nx), optional
        Second central moments (xx, yy, xy) of those sample positions about the centroid
        (unit squared; 0 for a single sample).
    """

    x: Any
    y: Any
    u: Any
    v: Any
    stderr: Any = None
    count: Any = None
    flags: Any = None
    snr: Any = None
    unit: str = dataclasses.field(default="m", metadata=dict(static=True))
    centroid: Any = None
    spread: Any = None

    def __post_init__(self):
        if self.unit not in UNITS:
            raise ValueError(f"unit must be one of {UNITS}, got {self.unit!r}")
        shapes = {np.shape(a) for a in (self.x, self.y, self.u, self.v)}
        if len(shapes) != 1:
            raise ValueError(f"x, y, u, v must share one shape, got {sorted(shapes)}")
        # Only arrays are checked, and only their sizes: pytree machinery (vmap's in_axes, equinox
        # filters) rebuilds the field with scalar or placeholder leaves, and a stack of fields
        # (tree_map of np.stack) has stderr (B, 2, ny, nx); both must pass.
        shape, size = np.shape(self.u), int(np.prod(np.shape(self.u)))
        if not shape:  # a placeholder (e.g. eqx.partition), or a single point: nothing to compare
            return
        if np.ndim(self.stderr) > 0 and np.size(self.stderr) != 2 * size:
            hint = (" (one standard error per vector: give it for both components, "
                    "stderr=np.stack([s, s]))" if np.shape(self.stderr) == shape else "")
            raise ValueError(f"stderr must have shape (2, *u.shape) = {(2, *shape)}, the standard "
                             f"errors of u and of v, got {np.shape(self.stderr)}{hint}")
        for name, n_comp in (("centroid", 2), ("spread", 3)):
            value = getattr(self, name)
            if np.ndim(value) > 0 and np.size(value) != n_comp * size:
                raise ValueError(f"{name} must have shape ({n_comp}, *u.shape) = "
                                 f"{(n_comp, *shape)}, got {np.shape(value)}")
        for name in ("count", "flags", "snr"):
            value = getattr(self, name)
            if np.ndim(value) > 0 and np.size(value) != size:
                raise ValueError(f"{name} must have the shape of u, {shape}, got {np.shape(value)}")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.u))

    def replace(self, **changes) -> VectorField:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)
