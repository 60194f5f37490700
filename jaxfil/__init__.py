"""jaxfil: flexible ferromagnetic filaments in a rotating field above a no-slip wall, in JAX.

Importing jaxfil enables float64 in JAX (the stiff filament model needs it). SI units throughout the
public API; positive frequencies and angular velocities are counter-clockwise seen from +z.
"""

import os as _os

# BLAS threads fight JAX's own thread pool on small CPUs (a diffrax Kvaerno5 solve ran ~46x slower
# on 2 cores); one thread unless the user chose otherwise. Must precede the numpy/jax import.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pkgutil as _pkgutil  # noqa: E402

import jax as _jax  # noqa: E402
import lazy_loader as _lazy  # noqa: E402

_jax.config.update("jax_enable_x64", True)

# The public API: submodule -> the names it exports. Each is imported on first use (PEP 562), so
# that a process pays only for what it touches: `jaxfil fit` never loads diffrax (`simulate`,
# `tracer_paths`) or optimistix (`optimize_mixer`). Private submodules (`jaxfil._steady`) and
# `io`, `distributed` resolve as attributes on first use too; `app` does not (the model layer
# never loads the application, not even with lazy_loader's EAGER_IMPORT=1).
_EXPORTS = {
    "_cache": ["enable_compilation_cache"],
    "_drag": ["drag_coefficients", "drag_law_valid"],
    "_dynamics": ["Solution", "simulate"],
    "_filament": ["Filament", "inextensible_projection"],
    "_flow": ["rod_velocity", "velocity_field"],
    "_kernels": ["wall_source_doublet", "wall_stokeslet"],
    "_mixer_design": ["MixerDesign", "axial_flux_of_parameters", "mixing_measure",
                      "optimize_mixer"],
    "_mixing": ["TracerMixing", "axial_flux", "circle_integrals", "cylinder_outflow",
                "dissipated_power", "tracer_mixing"],
    "_schedule": ["FieldSchedule"],
    "_steady": ["SteadyState", "SteppedOutError", "steady_state"],
    "_sweep": ["Sweep", "frequency_sweep"],
    "_tracers": ["TracerPaths", "tracer_paths"],
}
__getattr__, _lazy_names, _ = _lazy.attach(
    __name__, submodules=[m.name for m in _pkgutil.iter_modules(__path__) if m.name != "app"],
    submod_attrs=_EXPORTS)


def __dir__():
    return sorted(set(globals()) | set(_lazy_names()))


__all__ = sorted(name for names in _EXPORTS.values() for name in names)

__version__ = "0.1.0"
