"""Parameter inference: straight-rod height fit and joint (h, A, M) fits by autodiff.

Importing inverse enables float64 in JAX. SI units throughout the public API; results carry
``NonlinearModelFit``-style parameter tables, covariances and identifiability summaries and can be
written with :func:`jaxfil.io.write_hdf5` via ``result.to_groups()``.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._batch import BatchFit as BatchFit  # noqa: E402
from ._batch import fit_batch as fit_batch  # noqa: E402
from ._design import Candidate as Candidate  # noqa: E402
from ._design import DesignResult as DesignResult  # noqa: E402
from ._design import MeasuredNoise as MeasuredNoise  # noqa: E402
from ._design import design as design  # noqa: E402
from ._design import measured_noise as measured_noise  # noqa: E402
from ._fit import COVARIANCE_METHODS as COVARIANCE_METHODS  # noqa: E402
from ._fit import DEFAULT_FREE as DEFAULT_FREE  # noqa: E402
from ._fit import PARAMETERS as PARAMETERS  # noqa: E402
from ._fit import JointModel as JointModel  # noqa: E402
from ._fit import JointProblem as JointProblem  # noqa: E402
from ._fit import Prepared as Prepared  # noqa: E402
from ._fit import SolveOptions as SolveOptions  # noqa: E402
from ._fit import fit as fit  # noqa: E402
from ._fit import fit_core as fit_core  # noqa: E402
from ._fit import prepare as prepare  # noqa: E402
from ._fit import profile_likelihood as profile_likelihood  # noqa: E402
from ._fit import weak_components as weak_components  # noqa: E402
from ._height import fit_height as fit_height  # noqa: E402
from ._propagate import propagate as propagate  # noqa: E402
from ._result import FitResult as FitResult  # noqa: E402
from ._result import ParameterTable as ParameterTable  # noqa: E402
from ._result import ProfileLikelihood as ProfileLikelihood  # noqa: E402
from ._stats import Identifiability as Identifiability  # noqa: E402
from ._transient import TransientFit as TransientFit  # noqa: E402
from ._transient import fit_transient as fit_transient  # noqa: E402
from ._transient import transient_solution as transient_solution  # noqa: E402
