"""Non-dimensionalisation shared by the steady-state and time-dependent solvers.

Units inside the solvers: length L, force A / L^2, drag per length zeta_perp, time
tau = zeta_perp L^4 / A. Two numbers then describe a run: the magnetoelastic number
``cm = mu0 M H L^2 / A`` and the dimensionless angular velocity ``omega * tau``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check_plausible_field, check_plausible_length
from ._drag import drag_coefficients
from ._filament import Filament, check_drag_pair


class ModelScales(eqx.Module):
    """SI scales and dimensionless groups of one (filament, field, wall, fluid) configuration."""

    length: Float[Array, ""]
    force: Float[Array, ""]  # A / L^2 (N)
    time: Float[Array, ""]  # zeta_perp L^4 / A (s)
    zeta_par: Float[Array, ""]
    zeta_perp: Float[Array, ""]
    cm: Float[Array, ""]

    @property
    def ratio(self):
        return self.zeta_par / self.zeta_perp


def model_scales(fil: Filament, field, height, viscosity, drag=None) -> ModelScales:
    """Scales for filament ``fil`` in a field of amplitude ``field`` = mu0 H (T) at ``height`` (m)."""
    check_plausible_length("height", height)  # eager calls only (simulate); no-op under jit
    check_plausible_field(field)
    if drag is None:
        zpar, zperp = drag_coefficients(fil.length, fil.radius, height, viscosity)
    else:
        zpar, zperp = check_drag_pair(drag)
    field = jnp.asarray(field, dtype=float)
    force = fil.bending_modulus / fil.length**2
    time = zperp * fil.length**4 / fil.bending_modulus
    cm = fil.magnetization * field * fil.length**2 / fil.bending_modulus
    return ModelScales(fil.length, force, time, zpar, zperp, cm)


def rigid_step_out_frequency(fil: Filament, field, zeta_perp):
    """Step-out frequency of a rigid rod, f_c = 12 mu0 M H / (2 pi zeta_perp L^2) (Hz)."""
    return 12.0 * fil.magnetization * field / (2.0 * jnp.pi * zeta_perp * fil.length**2)
