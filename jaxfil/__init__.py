"""jaxfil: flexible ferromagnetic filaments in a rotating field above a no-slip wall, in JAX.

Importing jaxfil enables float64 in JAX (the stiff filament model needs it). SI units throughout the
public API; positive frequencies and angular velocities are counter-clockwise seen from +z.
"""

import os as _os

# BLAS threads fight JAX's own thread pool on small CPUs (a diffrax Kvaerno5 solve ran ~46x slower
# on 2 cores); one thread unless the user chose otherwise. Must precede the numpy/jax import.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from ._cache import enable_compilation_cache as enable_compilation_cache  # noqa: E402
from ._drag import drag_coefficients as drag_coefficients  # noqa: E402
from ._drag import drag_law_valid as drag_law_valid  # noqa: E402
from ._dynamics import Solution as Solution  # noqa: E402
from ._dynamics import simulate as simulate  # noqa: E402
from ._filament import Filament as Filament  # noqa: E402
from ._schedule import FieldSchedule as FieldSchedule  # noqa: E402
from ._flow import rod_velocity as rod_velocity  # noqa: E402
from ._flow import velocity_field as velocity_field  # noqa: E402
from ._kernels import wall_source_doublet as wall_source_doublet  # noqa: E402
from ._kernels import wall_stokeslet as wall_stokeslet  # noqa: E402
from ._filament import inextensible_projection as inextensible_projection  # noqa: E402
from ._steady import SteadyState as SteadyState  # noqa: E402
from ._tracers import TracerPaths as TracerPaths  # noqa: E402
from ._tracers import tracer_paths as tracer_paths  # noqa: E402
from ._steady import SteppedOutError as SteppedOutError  # noqa: E402
from ._steady import steady_state as steady_state  # noqa: E402
from ._sweep import Sweep as Sweep  # noqa: E402
from ._sweep import frequency_sweep as frequency_sweep  # noqa: E402
from ._mixer_design import MixerDesign as MixerDesign  # noqa: E402
from ._mixer_design import axial_flux_of_parameters as axial_flux_of_parameters  # noqa: E402
from ._mixer_design import mixing_measure as mixing_measure  # noqa: E402
from ._mixer_design import optimize_mixer as optimize_mixer  # noqa: E402
from ._mixing import TracerMixing as TracerMixing  # noqa: E402
from ._mixing import axial_flux as axial_flux  # noqa: E402
from ._mixing import circle_integrals as circle_integrals  # noqa: E402
from ._mixing import cylinder_outflow as cylinder_outflow  # noqa: E402
from ._mixing import dissipated_power as dissipated_power  # noqa: E402
from ._mixing import tracer_mixing as tracer_mixing  # noqa: E402

__version__ = "0.1.0"
