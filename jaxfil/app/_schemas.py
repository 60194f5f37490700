"""Every stage's file layout in one table (for the documentation and for readers of the files)."""

from . import _average, _design_stage, _fit, _mixing_stage, _piv, _simulate

#: ``{file kind: {group: Group}}``; each stage module's ``SCHEMA`` is the source.
SCHEMAS = {"simulation": _simulate.SCHEMA, "piv": _piv.SCHEMA, "average": _average.SCHEMA,
           "fit": _fit.SCHEMA, "mixing": _mixing_stage.SCHEMA, "design": _design_stage.SCHEMA}
