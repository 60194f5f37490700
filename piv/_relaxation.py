"""Time series of filament centre lines: the data of a relaxation or start-up measurement.

A :class:`CentrelineSeries` holds, per camera frame, the centre line as K points tip to tip at
known arc-length fractions, in metres in the lab frame, with a standard error per point.
:func:`relaxation_sequence` makes a synthetic one from a simulated trajectory (any object with
``ts`` (T,) s and ``nodes`` (T, N+1, 3) m, e.g. :func:`jaxfil.simulate`'s solution or
:func:`inverse.transient_solution`'s): the points are taken on the model centre line at the
camera's times, with isotropic Gaussian noise. ``piv`` does not import the model, so the
trajectory is the caller's.

Images are not rendered here: the points are sampled from the centre line directly (a series
from real images comes from :func:`piv.centreline` per frame and :func:`piv.points_to_physical`).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CentrelineSeries:
    """Centre lines of one filament at a series of times.

    **Fields:**
    - `times`: (T,) s, non-decreasing, from the model's t = 0 (the schedule's origin) on.
    - `points`: (T, K, 2) m, lab frame (x, y in the filament plane, centre of rotation at the
      origin), each frame's points ordered tip to tip, from the end that is node 0 of the model.
    - `stderr`: (T, K) m, standard error of each point (isotropic: the same in x and y).
    - `arc`: (K,) arc-length fraction of each point along the filament, 0 at the first tip, 1 at
      the other.
    - `truth`: the noise-free points (T, K, 2) m of a synthetic series, else None.
    """

    times: np.ndarray
    points: np.ndarray
    stderr: np.ndarray
    arc: np.ndarray
    truth: np.ndarray | None = None

    def __post_init__(self):
        times = np.asarray(self.times, dtype=float)
        points = np.asarray(self.points, dtype=float)
        if times.ndim != 1 or times.size < 1:
            raise ValueError(f"series times must be a non-empty (T,) array (s), got shape "
                             f"{times.shape}")
        if points.ndim != 3 or points.shape[0] != times.size or points.shape[2] != 2:
            raise ValueError(f"series points must have shape (T, K, 2) = ({times.size}, K, 2) "
                             f"(m), got {points.shape}")
        k = points.shape[1]
        if k < 2:
            raise ValueError(f"series points need at least 2 points per frame, got {k}")
        try:
            stderr = np.broadcast_to(np.asarray(self.stderr, dtype=float), points.shape[:2])
        except ValueError:
            raise ValueError(f"series stderr must be a scalar or broadcast to (T, K) = "
                             f"{points.shape[:2]} (m), got shape {np.shape(self.stderr)}") from None
        arc = np.asarray(self.arc, dtype=float)
        if arc.shape != (k,):
            raise ValueError(f"series arc must have shape (K,) = ({k},), got {arc.shape}")
        for name, v in (("times", times), ("points", points), ("stderr", stderr), ("arc", arc)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"series {name} contain NaN or inf; drop those frames or points")
        if np.any(np.diff(times) < 0) or times[0] < 0:
            raise ValueError("series times must be non-decreasing and non-negative (s)")
        if np.any(stderr <= 0):
            raise ValueError("series stderr must be positive (m)")
        if np.any(arc < 0) or np.any(arc > 1) or np.any(np.diff(arc) < 0):
            raise ValueError("series arc fractions must be non-decreasing in [0, 1]")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "stderr", np.array(stderr))
        object.__setattr__(self, "arc", arc)


def points_at_arc(nodes, arc):
    """Points at arc-length fractions ``arc`` (K,) on centre lines ``nodes`` (..., N+1, d) of
    equal segments, by linear interpolation between nodes (numpy)."""
    nodes = np.asarray(nodes, dtype=float)
    n = nodes.shape[-2] - 1
    s = np.clip(np.asarray(arc, dtype=float) * n, 0.0, n)
    k = np.minimum(np.floor(s).astype(int), n - 1)
    w = (s - k)[:, None]
    return (1.0 - w) * nodes[..., k, :] + w * nodes[..., k + 1, :]


def relaxation_sequence(trajectory, *, n_points: int = 25, noise: float = 0.2e-6, seed: int = 0,
                        frames=None) -> CentrelineSeries:
    """Synthetic centre lines of a simulated relaxation (or any transient) with noise.

    **Arguments:**
    - `trajectory`: an object with ``ts`` (T,) s and ``nodes`` (T, N+1, 3) m in the lab frame,
      saved at the camera's times (e.g. ``jaxfil.simulate(..., ts=camera_times)``).
    - `n_points`: K, points per frame, equally spaced in arc length tip to tip.
    - `noise`: standard deviation of the Gaussian noise on each coordinate of each point (m); it
      is also the series' stderr.
    - `seed`: random seed.
    - `frames`: optional indices of the saved times to keep (default all).

    **Returns:** a :class:`CentrelineSeries` (``truth`` holds the noise-free points).
    """
    ts = np.asarray(trajectory.ts, dtype=float)
    nodes = np.asarray(trajectory.nodes, dtype=float)
    if nodes.ndim != 3 or nodes.shape[0] != ts.size or nodes.shape[2] < 2:
        raise ValueError(f"trajectory nodes must have shape (T, N+1, 3) with T = {ts.size}, got "
                         f"{nodes.shape}")
    if not (int(n_points) >= 2):
        raise ValueError(f"n_points must be at least 2, got {n_points}")
    if not (np.isfinite(noise) and noise > 0):
        raise ValueError(f"noise must be a positive standard deviation (m), got {noise}")
    if frames is not None:
        ts, nodes = ts[np.asarray(frames)], nodes[np.asarray(frames)]
    arc = np.linspace(0.0, 1.0, int(n_points))
    truth = points_at_arc(nodes[..., :2], arc)
    rng = np.random.default_rng(seed)
    points = truth + noise * rng.standard_normal(truth.shape)
    return CentrelineSeries(times=ts, points=points, stderr=np.full(points.shape[:2], noise),
                            arc=arc, truth=truth)
