"""The demo's fitted-flux program is storable in the persistent compilation cache.

Before, :func:`jaxfil.app._mixing_stage.fitted_flux` went through
:func:`jaxfil.axial_flux_of_parameters`, whose steady state keeps its ``eqx.error_if`` checks
under ``jit``; JAX refused to store the program ("Not writing persistent cache entry ... host
callbacks") and every ``jaxfil demo`` compiled it again (30 s of a 124 s second run). Now it
is one program without callbacks (checked here in its lowered StableHLO, the value and the
forward-mode Jacobian that ``inverse.propagate`` runs), with the same values as the library
path (slow test) and a clear error where the library path would have raised.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfil
from jaxfil.app import _mixing_stage
from jaxfil.app._shared import FILAMENT_0, model_filament

PARAMS = dict(FILAMENT_0)
FREQS = np.array([1.0, 3.0])
HEIGHTS = np.array([3.0e-6, 11.6e-6])
RULE = dict(n_radial=4, n_angular=8)  # the rule does not matter here: small and quick to trace


def _callbacks(lowered) -> int:
    """Host-callback custom calls in a lowered program's StableHLO."""
    return sum("custom_call @" in line and "callback" in line
               for line in lowered.as_text().splitlines())


def test_fitted_flux_program_and_its_jacobian_hold_no_callback():
    fil = model_filament(PARAMS, 16)
    flux = _mixing_stage._flux_function(fil, PARAMS["field"], FREQS, PARAMS["viscosity"],
                                        RULE["n_radial"], RULE["n_angular"])
    x0 = {"height": jnp.asarray(HEIGHTS), "bending_modulus": jnp.asarray(2.5e-21),
          "magnetization": jnp.asarray(3.4e-8)}
    value = jax.jit(flux).lower(x0)
    jacobian = jax.jit(jax.jacfwd(flux)).lower(x0)  # what inverse.propagate differentiates
    assert _callbacks(value) == 0 and _callbacks(jacobian) == 0
    # The library function under the same jit keeps its checks (what the cache refused): the
    # count above is not zero for want of a way to see callbacks.
    library = jax.jit(lambda p: jaxfil.axial_flux_of_parameters(
        p, fil, PARAMS["field"], FREQS, PARAMS["viscosity"], **RULE))
    assert _callbacks(library.lower(x0)) >= 1


def test_fitted_flux_checks_its_inputs_on_the_host():
    fil = model_filament(PARAMS, 16)
    with pytest.raises(ValueError, match="heights"):
        _mixing_stage._check_flux_inputs(fil, PARAMS["field"], FREQS, PARAMS["viscosity"],
                                         [3e-6, 1e-6], "fit")  # below the radius
    with pytest.raises(ValueError, match="implausible"):
        _mixing_stage._check_flux_inputs(fil, 3.44, FREQS, PARAMS["viscosity"], HEIGHTS, "fit")
    with pytest.raises(jaxfil.SteppedOutError, match="f = 300 Hz"):
        _mixing_stage._finite_flux([1e-15, np.nan], np.array([1.0, 300.0]), HEIGHTS, "fit")


def _fit_result(heights, bending, magnetization, relative_se=0.02):
    """A joint-fit result with a diagonal covariance (what fitted_flux reads of one)."""
    import inverse

    names = ("height[0]", "height[1]", "bending_modulus", "magnetization")
    values = np.array([*heights, bending, magnetization])
    return inverse.FitResult(
        kind="joint", params={"height": np.asarray(heights), "bending_modulus": bending,
                              "magnetization": magnetization},
        stderr={}, ci={}, table=None, names=names,
        covariance=np.diag((relative_se * values) ** 2), correlation=np.eye(4), residuals=[],
        model=[], converged=True, message="", chi2=0.0, dof=1, residual_variance=1.0,
        n_data=1, dropped=[], identifiability=None, units={},
        free=("height", "bending_modulus", "magnetization"), frequencies=FREQS,
        method="lm", loss="linear", n_steps=1, confidence=0.95)


@pytest.mark.slow
def test_fitted_flux_equals_the_library_path():
    import inverse

    fil = model_filament(PARAMS, 16)
    res = _fit_result(HEIGHTS, 2.5e-21, 3.4e-8)
    true_heights = HEIGHTS * 1.05
    got = _mixing_stage.fitted_flux(res, PARAMS, FREQS, 16, true_heights=true_heights, **RULE)

    def library(p):
        return jaxfil.axial_flux_of_parameters(p, fil, PARAMS["field"], FREQS,
                                               PARAMS["viscosity"], **RULE)

    value, se = inverse.propagate(res, library)
    rod = library({"height": jnp.asarray(HEIGHTS),
                   "bending_modulus": _mixing_stage.RIGID_FACTOR * 2.5e-21})
    true = library({"height": jnp.asarray(true_heights)})
    for mine, ref in ((got["flux"], value), (got["stderr"], se), (got["rod_flux"], rod),
                      (got["true_flux"], true)):
        np.testing.assert_allclose(mine, np.asarray(ref), rtol=1e-10, atol=0)
    assert np.all(got["stderr"] > 0)
    # Above step-out the library raises inside the program; here a clear error after it.
    with pytest.raises(jaxfil.SteppedOutError, match="300 Hz"):
        _mixing_stage.fitted_flux(res, PARAMS, np.array([1.0, 300.0]), 16, **RULE)
