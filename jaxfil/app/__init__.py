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

import importlib as _importlib

# Loaded on first use (PEP 562), so that ``jaxfil --help`` does not wait for piv, inverse and
# matplotlib: public name -> (module, name in it).
_EXPORTS = {
    "average_stage": ("_average", "average_stage"),
    "default_radii": ("_average", "default_radii"),
    "read_average": ("_average", "read_average"),
    "write_average": ("_average", "write_average"),
    "demo_settings": ("_demo", "demo_settings"),
    "run_demo": ("_demo", "run_demo"),
    "estimate": ("_fit", "estimate"),
    "exclude_near_filament": ("_fit", "exclude_near_filament"),
    "fit_stage": ("_fit", "fit_stage"),
    "height_lines": ("_fit", "height_lines"),
    "near_cutoff": ("_fit", "near_cutoff"),
    "read_fit": ("_fit", "read_fit"),
    "read_phase_lag": ("_fit", "read_phase_lag"),
    "write_fit": ("_fit", "write_fit"),
    "Imaging": ("_images", "Imaging"),
    "read_images": ("_images", "read_images"),
    "synthesize": ("_images", "synthesize"),
    "write_images": ("_images", "write_images"),
    "fitted_flux": ("_mixing_stage", "fitted_flux"),
    "mixing_stage": ("_mixing_stage", "mixing_stage"),
    "read_fitted_flux": ("_mixing_stage", "read_fitted_flux"),
    "read_mixing": ("_mixing_stage", "read_mixing"),
    "write_fitted_flux": ("_mixing_stage", "write_fitted_flux"),
    "write_mixing": ("_mixing_stage", "write_mixing"),
    "piv_stage": ("_piv", "piv_stage"),
    "read_piv": ("_piv", "read_piv"),
    "write_piv": ("_piv", "write_piv"),
    "report_stage": ("_report", "report_stage"),
    "summary_text": ("_report", "summary_text"),
    "DEMO_FREQUENCIES": ("_shared", "DEMO_FREQUENCIES"),
    "DEMO_HEIGHTS": ("_shared", "DEMO_HEIGHTS"),
    "FILAMENT_0": ("_shared", "FILAMENT_0"),
    "Group": ("_shared", "Group"),
    "PivSettings": ("_shared", "PivSettings"),
    "StageMissing": ("_shared", "StageMissing"),
    "circle_integrals": ("_shared", "circle_integrals"),
    "flow": ("_shared", "flow"),
    "read_simulation": ("_simulate", "read_simulation"),
    "write_simulation": ("_simulate", "write_simulation"),
    "simulate_stage": ("_simulate", "simulate_stage"),
    "simulation_figures": ("_simulate", "simulation_figures"),
    "SCHEMAS": ("_schemas", "SCHEMAS"),
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxfil.app' has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    value = getattr(_importlib.import_module(f"{__name__}.{module}"), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
