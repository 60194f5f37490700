"""The application layer: the pipeline's stages, the demo, the command line, figures, config.

Above the three library layers (the model :mod:`jaxfil`, the measurement :mod:`piv`, the inference
:mod:`inverse`); nothing below imports it, and ``import jaxfil`` does not load it. One module per
stage, each a function from arrays or files to a result plus ``write_*`` / ``read_*`` for its HDF5
file, whose layout is the stage's ``SCHEMA`` table:

========================  =======================================  ==============================
stage (``jaxfil ...``)    function                                 file, reader
========================  =======================================  ==============================
simulate                  :func:`simulate_stage`                   ``simulation.h5``,
                                                                   :func:`write_simulation`,
                                                                   :func:`read_simulation`
images (demo only)        :func:`synthesize`                       ``images_<f>Hz.tif``,
                                                                   :func:`write_images` /
                                                                   :func:`read_images`
piv                       :func:`piv_stage`                        ``piv.h5``, :func:`write_piv` /
                                                                   :func:`read_piv`
average                   :func:`average_stage`                    ``average_<f>Hz.h5``,
                                                                   :func:`write_average` /
                                                                   :func:`read_average`
fit                       :func:`fit_stage`                        ``fit.h5``, :func:`write_fit` /
                                                                   :func:`read_fit`
mixing                    :func:`mixing_stage`                     ``mixing.h5``,
                                                                   :func:`write_mixing` /
                                                                   :func:`read_mixing`
report                    :func:`report_stage`                     ``summary.md``, PNG figures
demo                      :func:`run_demo` (all of the above)      the report folder
========================  =======================================  ==============================

The pieces the stages share (settings, case names, the chunked model flow, the schema helpers)
are in ``_shared``, below every stage; the demo and :mod:`jaxfil.app.cli` chain the stages from
above. See ``docs/architecture.md``.
"""

import pkgutil as _pkgutil

import lazy_loader as _lazy

# Loaded on first use (PEP 562), so that ``jaxfil --help`` does not wait for piv, inverse and
# matplotlib: stage module -> the public names it exports.
_EXPORTS = {
    "_average": ["average_stage", "default_radii", "read_average", "write_average"],
    "_demo": ["demo_settings", "run_demo"],
    "_fit": ["estimate", "exclude_near_filament", "fit_stage", "height_lines", "near_cutoff",
             "read_fit", "read_phase_lag", "write_fit"],
    "_images": ["Imaging", "read_images", "synthesize", "write_images"],
    "_mixing_stage": ["fitted_flux", "mixing_stage", "read_fitted_flux", "read_mixing",
                      "write_fitted_flux", "write_mixing"],
    "_piv": ["piv_stage", "read_piv", "write_piv"],
    "_report": ["report_stage", "summary_text"],
    "_shared": ["DEMO_FREQUENCIES", "DEMO_HEIGHTS", "FILAMENT_0", "Group", "PivSettings",
                "StageMissing", "circle_integrals", "flow"],
    "_simulate": ["read_simulation", "simulate_stage", "simulation_figures", "write_simulation"],
    "_schemas": ["SCHEMAS"],
}
__getattr__, _lazy_names, _ = _lazy.attach(
    __name__, submodules=[m.name for m in _pkgutil.iter_modules(__path__)], submod_attrs=_EXPORTS)


def __dir__():
    return sorted(set(globals()) | set(_lazy_names()))


__all__ = sorted(name for names in _EXPORTS.values() for name in names)
