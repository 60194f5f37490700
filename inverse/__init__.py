"""Parameter inference: straight-rod height fit and joint (h, A, M) fits by autodiff.

Importing inverse enables float64 in JAX. SI units throughout the public API; results carry
``NonlinearModelFit``-style parameter tables, covariances and identifiability summaries and can be
written with :func:`jaxfil.io.write_hdf5` via ``result.to_groups()``.
"""

import pkgutil as _pkgutil

import jax as _jax
import lazy_loader as _lazy

_jax.config.update("jax_enable_x64", True)

# The public API: submodule -> the names it exports. Each is imported on first use (PEP 562):
# the joint and height fits load neither diffrax (`fit_transient`) nor the design code.
_EXPORTS = {
    "_batch": ["BatchFit", "fit_batch"],
    "_design": ["Candidate", "DesignResult", "MeasuredNoise", "design", "measured_noise"],
    "_fit": ["COVARIANCE_METHODS", "DEFAULT_FREE", "JointModel", "JointProblem", "PARAMETERS",
             "Prepared", "SolveOptions", "fit", "fit_core", "prepare", "profile_likelihood",
             "weak_components"],
    "_height": ["fit_height"],
    "_propagate": ["propagate"],
    "_result": ["FitResult", "ParameterTable", "ProfileLikelihood"],
    "_stats": ["Identifiability"],
    "_transient": ["TransientFit", "fit_transient", "transient_solution"],
}
__getattr__, _lazy_names, _ = _lazy.attach(
    __name__, submodules=[m.name for m in _pkgutil.iter_modules(__path__)], submod_attrs=_EXPORTS)


def __dir__():
    return sorted(set(globals()) | set(_lazy_names()))


__all__ = sorted(name for names in _EXPORTS.values() for name in names)
