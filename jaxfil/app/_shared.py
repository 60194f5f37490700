"""What the stages share, below all of them: settings, names, the model helpers, file helpers.

Every stage module (``_simulate``, ``_images``, ``_piv``, ``_average``, ``_fit``, ``_report``)
imports from here and from the library layers (:mod:`jaxfil`, :mod:`piv`, :mod:`inverse`), never
from another stage; the demo (:mod:`._demo`) and the command line (:mod:`.cli`) chain the stages
from above. Nothing here is traced by JAX.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

import jaxfil
from jaxfil._cache import exported_jit
from jaxfil._checks import host_checked
from jaxfil._flow import _velocity_inputs, uses_closed_form_near
from jaxfil.io import read_hdf5

#: The paper's filament 0 (Table 1), SI units.
FILAMENT_0 = dict(n_beads=17, length=72.4e-6, radius=2.13e-6, field=3.44e-3,
                  bending_modulus=2.7e-21, magnetization=3.3e-8, viscosity=1e-3)
#: Field frequencies (Hz) of the demo and of ``jaxfil simulate`` without arguments.
DEMO_FREQUENCIES = (1.0, 3.0, 5.0)
#: Hovering heights (m): 2.95 um at 1 Hz and 11.6 um at 3 Hz as in the paper; 5 Hz higher (chosen).
DEMO_HEIGHTS = (2.95e-6, 11.6e-6, 20.0e-6)


class StageMissing(RuntimeError):
    """A stage needs a library function that is not available (yet) in this installation."""


@dataclasses.dataclass(frozen=True)
class PivSettings:
    """PIV and averaging settings (pixels).

    **Fields:**
    - `window`, `step`: interrogation window and step (int, or tuples for multi-pass).
    - `dilation_radius`: growth of the filament mask (px).
    - `grid`, `radius`: co-rotating averaging grid spacing and averaging radius (px).
    - `polarity`, `n_beads`, `bead_diameter` (px): what is known of the filament's image
      (:func:`piv.segment_filament`).
    - `pool_beads`: without a `bead_diameter`, fit the bead chain's profile (sphere, disk,
      Gaussian blob; radius, blur) once for the whole sequence: each frame is fitted freely,
      the profile of least summed cost taken and its radius pooled (inverse-variance), then
      every frame's beads fitted with that profile held; frames whose own radius disagrees
      with the pool's by more than 5 standard errors are flagged (the chain's beads are the
      same in every frame). Costs a held refit of every frame (~0.2 s CPU each, a free fit
      ~0.45 s).
    """

    window: int | tuple = 32
    step: int | tuple = 16
    dilation_radius: int = 3
    grid: float = 16.0
    radius: float = 9.0
    polarity: str = "auto"
    n_beads: int | None = None
    bead_diameter: float | None = None
    pool_beads: bool = False

    @property
    def filament(self) -> dict:
        """The filament options of :func:`piv.rotation_angles`."""
        return {"polarity": self.polarity, "n_beads": self.n_beads,
                "bead_diameter": self.bead_diameter}


def progress_bar(iterable=None, *, desc, total=None, enabled=True):
    """A tqdm bar, shown only on a terminal (and never when ``enabled`` is False)."""
    # disable=None: bars only on a terminal, so that logs and captured stderr stay clean.
    return tqdm(iterable, desc=desc, total=total, disable=None if enabled else True, leave=False,
                dynamic_ncols=True)


def case_name(frequency: float) -> str:
    """Group / file name of one frequency: ``3Hz``, ``2.5Hz``."""
    return f"{frequency:g}Hz".replace("-", "m")


# ---------------------------------------------------------------------------------- the model
def model_filament(params: dict, n_segments: int):
    """The model :class:`jaxfil.Filament` of a parameter dict (keys of :data:`FILAMENT_0`)."""
    return jaxfil.Filament(params["length"], params["radius"], params["bending_modulus"],
                    params["magnetization"], n_segments=n_segments)


def steady(fil, field, frequency, height, viscosity, throw=True):
    """:func:`jaxfil.steady_state` with every scalar an array (one compilation for all values)."""
    # Arrays, not Python floats: steady_state's jit would otherwise compile once per value.
    return jaxfil.steady_state(fil, jnp.asarray(float(field)), jnp.asarray(float(frequency)),
                        jnp.asarray(float(height)), jnp.asarray(float(viscosity)), throw=throw)


_JITTED = {}


# Called eagerly, these check their inputs on the host and run one compiled program without host
# callbacks, which the persistent compilation cache stores; a jit here would trace their checks
# into the program as eqx.error_if callbacks, and the program would be compiled in every process.
_COMPILE_THEMSELVES = ("velocity_field", "rod_velocity")


def jitted(name):
    """``jaxfil.<name>`` under ``eqx.filter_jit``, made once (so its compilations are reused)."""
    if not hasattr(jaxfil, name):
        raise StageMissing(f"jaxfil.{name} is not available in this installation")
    if name in _COMPILE_THEMSELVES:
        return getattr(jaxfil, name)
    if name not in _JITTED:
        _JITTED[name] = eqx.filter_jit(getattr(jaxfil, name))
    return _JITTED[name]


def _velocity_function():
    return jitted("velocity_field")


def _flow_checked_on_host(state, points, viscosity, closed_form_near):
    """:func:`jaxfil.velocity_field` traced for inputs checked on the host (no callbacks)."""
    with host_checked(True):
        return _velocity_function()(state, points, viscosity, closed_form_near=closed_form_near)


# Exported (jax.export) next to the persistent compilation cache when it is enabled: a new
# process (a second `jaxfil fit`, the demo's stages) deserialises the flow's traced program
# instead of tracing it again; the same program as velocity_field's own eager one.
_exported_flow = exported_jit("velocity_field")(_flow_checked_on_host)

_CHUNK = 512  # points per velocity_field call: one compiled shape for any number of points


def flow(state, points, viscosity=None) -> np.ndarray:
    """Lab-frame fluid velocity (m/s) around a steady state at co-rotating points (P, 3) (m).

    :func:`jaxfil.velocity_field`'s values, in fixed-size chunks so that any number of points
    reuses one compiled (and exported) program.
    """
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    if n == 0:
        return np.zeros((0, 3))
    # velocity_field's own input checks, eagerly on the host (its exported program holds none)
    _velocity_inputs(state, jnp.asarray(pts), viscosity)
    if viscosity is not None:
        viscosity = jnp.asarray(viscosity, dtype=float)  # an array: no program per value
    closed = uses_closed_form_near(state.radius, state.length, state.nodes.shape[-2] - 1)

    def fn(state, chunk, viscosity):
        return _exported_flow(state, jnp.asarray(chunk), viscosity, closed)

    size = _CHUNK * int(math.ceil(n / _CHUNK))
    padded = np.empty((size, 3))
    padded[:n] = pts
    # Padding far from the filament, in the fluid: harmless values, discarded.
    padded[n:] = [10.0 * float(state.length), 0.0, 2.0 * float(state.length)]
    out = [np.asarray(fn(state, padded[k:k + _CHUNK], viscosity)) for k in range(0, size, _CHUNK)]
    return np.concatenate(out)[:n]


def flow_grid(extent: float, n: int, height: float):
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)])
    return gx, gy, pts


def circle_integrals(state, radii, height, n_points=180):
    """Exact circulation and flux (m^2/s) of the model's in-plane flow on circles at z = height."""
    phi = 2.0 * np.pi * np.arange(n_points) / n_points
    r = np.asarray(radii, float)
    pts = np.column_stack([(r[:, None] * np.cos(phi)).ravel(), (r[:, None] * np.sin(phi)).ravel(),
                           np.full(r.size * n_points, height)])
    vel = flow(state, pts).reshape(r.size, n_points, 3)
    ds = 2.0 * np.pi * r / n_points
    circ = (-vel[..., 0] * np.sin(phi) + vel[..., 1] * np.cos(phi)).sum(axis=1) * ds
    flux = (vel[..., 0] * np.cos(phi) + vel[..., 1] * np.sin(phi)).sum(axis=1) * ds
    return circ, flux



def file_mode() -> int:
    """Permissions of a newly created file under the current umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_text(path, text):
    """Write a text file atomically (temporary file in the same folder, then renamed)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", dir=folder)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(tmp, file_mode())
    os.replace(tmp, path)


def json_list(value):
    """A list attribute as written by :func:`jaxfil.io.write_hdf5` (JSON text or an array)."""
    if value is None:
        return []
    if isinstance(value, (bytes, str)):
        text = value.decode() if isinstance(value, bytes) else value
        try:
            return list(json.loads(text))
        except json.JSONDecodeError:
            return [text]
    return [str(v) for v in np.atleast_1d(value)]



# ----------------------------------------------------------------------------- file schemas
@dataclasses.dataclass(frozen=True)
class Group:
    """One HDF5 group of a stage's file, declared once in the stage's ``SCHEMA`` table.

    **Fields:**
    - `units`: every dataset the group may hold -> its unit (stored in the ``unit`` attribute).
    - `required`: the datasets a reader needs; a missing one is a :class:`jaxfil.io.SchemaError`
      that names it.
    - `optional`: the whole group may be absent (the reader does not ask for it).
    - `meaning`: one line on what the group holds (for the documentation).
    """

    units: Mapping[str, str]
    required: tuple[str, ...] = ()
    optional: bool = False
    meaning: str = ""


def group_content(schema: Mapping[str, Group], name: str, values: Mapping, attrs=None) -> dict:
    """A :func:`jaxfil.io.write_hdf5` group from ``values`` with the units of ``schema[name]``.

    Arrays that are None are left out; nested dicts are subgroups (written as they are). An array
    the schema does not list is an error, so that the table stays the whole truth about the file.
    """
    declared = schema[name].units
    content = {k: v for k, v in values.items() if v is not None}
    unknown = [k for k, v in content.items() if not isinstance(v, Mapping) and k not in declared]
    if unknown:
        raise KeyError(f"/{name}: {', '.join(unknown)} not declared in the stage's SCHEMA")
    content["units"] = {k: declared[k] for k in content if k in declared}
    if attrs:
        content["attrs"] = dict(attrs)
    return content


def required(schema: Mapping[str, Group]) -> dict[str, list[str]]:
    """``{group: [dataset, ...]}`` a reader checks: the non-optional top-level groups."""
    return {name: list(g.required) for name, g in schema.items()
            if not g.optional and "/" not in name}


def read_optional(path, required_groups=None):
    """``read_hdf5(path)``, or ``(None, {})`` when the file does not exist."""
    if not os.path.exists(path):
        return None, {}
    return read_hdf5(path, required=required_groups)


def read_average_shape(path):
    """The ``/shape`` group of an average file as a :class:`piv.CorotatingShape` in metres (with
    its ``covariance`` and ``scatter_stderr`` where the file has them), or None without one."""
    import piv

    groups, _ = read_hdf5(path)
    g = groups.get("shape")
    if not g or "points" not in g or "stderr" not in g:
        return None
    points = np.asarray(g["points"], float)
    count = int(np.asarray(g.get("count", 0)))
    used = (np.asarray(g["used"]).astype(bool) if "used" in g
            else np.ones(count, dtype=bool))  # files written before it: every line used
    covariance = np.asarray(g["covariance"], float) if "covariance" in g else None
    if covariance is not None and covariance.shape != (2 * len(points),) * 2:
        raise ValueError(f"{path}: /shape/covariance has shape {covariance.shape}, expected "
                         f"{(2 * len(points),) * 2} for {len(points)} points")
    scatter = np.asarray(g["scatter_stderr"], float) if "scatter_stderr" in g else None
    return piv.CorotatingShape(points, np.asarray(g["stderr"], float),
                               float(np.asarray(g.get("length", np.nan))),
                               float(np.asarray(g.get("length_stderr", np.nan))), count, used,
                               "m", covariance=covariance, scatter_stderr=scatter)
