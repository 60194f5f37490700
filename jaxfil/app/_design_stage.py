"""The design stage (``jaxfil design``): expected standard errors of candidate measurements and
the greedy choice of the next ones (:func:`inverse.design`).

Candidates are every combination of the given field amplitudes, frequencies and filament
lengths (heights one for all or one per frequency), each with the same noise, grid and extra data
(phase lag, centre line); a candidate above step-out is kept as an infeasible row. Its file:
``/design`` (:data:`SCHEMA`), one entry per candidate, and ``/design/steps``.
"""

from __future__ import annotations

import itertools

import numpy as np

import inverse
from jaxfil.io import write_hdf5

from ._shared import Group, group_content, read_hdf5, required

__all__ = ["SCHEMA", "candidates_from", "design_stage", "write_design", "read_design"]

_PER_CANDIDATE = {
    "field": "T", "frequency": "Hz", "length": "m", "height": "m", "frames": "1",
    "phase_se": "rad", "shape_se": "m", "feasible": "1", "chosen_step": "1", "criterion": "1",
    "stderr_height": "1", "stderr_bending_modulus": "1", "stderr_magnetization": "1",
    "stderr_added_bending_modulus": "1", "stderr_added_magnetization": "1",
    "vector_stderr": "m/s", "inflation": "1", "measured_noise": "1"}

SCHEMA = {
    "design": Group(_PER_CANDIDATE, required=("field", "frequency", "length", "height",
                                              "chosen_step", "criterion"),
                    meaning="one entry per candidate: the condition, SEs of ln h, ln A, ln M "
                            "measured alone and of ln A, ln M added to the base, the criterion "
                            "added to the base, the greedy step that chose it (0: not); NaN "
                            "phase_se / shape_se: no such data; vector_stderr: the averaged "
                            "vector's SE the design assumed (correlation inflation included), "
                            "measured_noise: whether it came from measured frames (attrs: "
                            "criterion, k, labels, table, base_stderr_*)"),
    "design/steps": Group({"index": "1", "criterion": "1", "stderr_bending_modulus": "1",
                           "stderr_magnetization": "1"},
                          required=("index", "criterion"),
                          meaning="the greedy steps: candidate chosen and the SEs of the set"),
}


def candidates_from(fields, frequencies, lengths, heights, *, fil, **common):
    """Candidates for every (field, frequency, length); ``heights`` one or one per frequency.

    **Arguments:** lists of amplitudes (T), frequencies (Hz), lengths (m) and height guesses (m);
    ``fil``: the :class:`jaxfil.Filament` whose length each candidate changes; ``common``: the
    other fields of :class:`inverse.Candidate` (frames, noise, phase_se, shape_se, extent,
    spacing, ...).

    **Returns:** a list of :class:`inverse.Candidate`.
    """
    heights = list(heights)
    if len(heights) not in (1, len(frequencies)):
        raise ValueError(f"give one height or one per frequency ({len(frequencies)}), got "
                         f"{len(heights)}")
    out = []
    for field, (j, freq), length in itertools.product(fields, enumerate(frequencies), lengths):
        out.append(inverse.Candidate(float(field), float(freq),
                                     float(heights[j if len(heights) > 1 else 0]),
                                     fil=fil.replace(length=float(length)), **common))
    return out


def design_stage(candidates, base=(), *, fil, viscosity=1e-3, criterion="bending_modulus", k=1):
    """Run :func:`inverse.design` (infeasible candidates marked) and build the ``/design`` group.

    **Arguments:**
    - `candidates`, `base`: lists of :class:`inverse.Candidate`.
    - `fil`: the filament with the guessed A and M; `viscosity` (Pa s).
    - `criterion`, `k`: as in :func:`inverse.design`.

    **Returns:** ``(result, group)``: the :class:`inverse.DesignResult` and the group
    (:data:`SCHEMA`).
    """
    res = inverse.design(fil, list(candidates), {"viscosity": viscosity},
                         criterion=criterion, k=k, base=list(base) or None, step_out="mark")
    rows = res.rows
    nan = float("nan")

    def column(fn):
        return np.asarray([fn(r) for r in rows], dtype=float)

    values = {
        "field": column(lambda r: r.candidate.field),
        "frequency": column(lambda r: r.candidate.frequency),
        "length": column(lambda r: float(r.candidate.fil.length)),
        "height": column(lambda r: r.candidate.height),
        "frames": column(lambda r: r.candidate.frames),
        "phase_se": column(lambda r: nan if r.candidate.phase_se is None
                           else r.candidate.phase_se),
        "shape_se": column(lambda r: nan if r.candidate.shape_se is None
                           else r.candidate.shape_se),
        "feasible": np.asarray([r.feasible for r in rows]),
        "chosen_step": np.asarray([r.chosen for r in rows], dtype=int),
        "criterion": column(lambda r: r.criterion),
        "stderr_height": column(lambda r: r.alone["height"]),
        "vector_stderr": np.asarray([nan if info is None else info.sigma
                                     for info in res.information], dtype=float),
        "inflation": np.asarray([nan if info is None else info.inflation
                                 for info in res.information], dtype=float),
        "measured_noise": np.asarray([r.candidate.noise is not None for r in rows]),
    }
    for name in res.shared:
        values[f"stderr_{name}"] = column(lambda r, n=name: r.alone[n])
        values[f"stderr_added_{name}"] = column(lambda r, n=name: r.added[n])
    steps = {"index": np.asarray([s.index for s in res.steps], dtype=int),
             "criterion": np.asarray([s.criterion for s in res.steps], dtype=float)}
    for name in res.shared:
        steps[f"stderr_{name}"] = np.asarray([s.stderr[name] for s in res.steps], dtype=float)
    attrs = {"criterion": criterion, "k": int(k), "labels": [r.label for r in rows],
             "table": res.table()}
    for name, se in (res.base_stderr or {}).items():
        if name in res.shared:
            attrs[f"base_stderr_{name}"] = float(se)
    group = group_content(SCHEMA, "design", values, attrs=attrs)
    group["steps"] = group_content(SCHEMA, "design/steps", steps)
    return res, group


def write_design(path, group, params):
    """Write the ``/design`` group atomically; returns the path."""
    return write_hdf5(path, {"design": group}, params=params)


def read_design(path):
    """``(design group, params)`` of a ``design.h5``, its layout checked (:data:`SCHEMA`)."""
    groups, params = read_hdf5(path, required=required(SCHEMA))
    return groups["design"], params
