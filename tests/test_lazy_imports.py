"""Lazy imports (issue 16, item 1): the packages load their submodules on first use (PEP 562).

A ``jaxfil fit`` process imports the command line and the fit stage; it must not pay for diffrax
(``simulate``), the image code (scikit-image), scipy.stats or matplotlib. And every public name
of ``jaxfil``, ``piv``, ``inverse`` and ``jaxfil.app`` still resolves, as it did when the
``__init__`` imported it.
"""

import ast
import json
import pathlib
import subprocess
import sys

import pytest

import inverse
import jaxfil
import jaxfil.app
import piv

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: Loaded by a fit process only if something imports them where it should not.
NOT_FOR_A_FIT = ("diffrax", "skimage", "matplotlib", "scipy.stats", "optimistix", "optax",
                 "piv._synthetic", "piv._mask", "piv._centreline", "piv._angles",
                 "piv._correlate", "inverse._transient", "jaxfil._dynamics", "jaxfil._tracers")


def _defined_names(path: pathlib.Path) -> set[str]:
    """The names a module binds at its top level (read from its source, nothing imported)."""
    names = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


@pytest.mark.parametrize("package", [jaxfil, piv, inverse, jaxfil.app],
                         ids=lambda p: p.__name__)
def test_every_lazy_name_is_defined_where_the_table_says(package):
    """Each exported name is bound by its module (checked from the sources, without importing
    them all), is in ``__all__`` and ``dir()``."""
    exports = getattr(package, "_EXPORTS")
    folder = pathlib.Path(package.__file__).parent
    missing = [f"{module}.{name}" for module, names in exports.items() for name in names
               if name not in _defined_names(folder / f"{module}.py")]
    assert not missing
    public = {name for names in exports.values() for name in names}
    assert public <= set(package.__all__) <= set(dir(package))


def test_a_lazy_name_resolves_to_its_module_object():
    from jaxfil import velocity_field
    from jaxfil._flow import velocity_field as defined

    assert velocity_field is defined is jaxfil.velocity_field
    assert jaxfil.simulate is sys.modules["jaxfil._dynamics"].simulate
    assert piv.filament_mask is sys.modules["piv._mask"].filament_mask
    assert piv.VectorField is sys.modules["piv._field"].VectorField
    assert inverse.fit is sys.modules["inverse._fit"].fit
    assert jaxfil.app.fit_stage is sys.modules["jaxfil.app._fit"].fit_stage
    assert jaxfil._cache is sys.modules["jaxfil._cache"]  # private submodules as attributes too
    with pytest.raises(AttributeError):
        jaxfil.no_such_name  # noqa: B018


def test_a_fit_process_does_not_import_what_it_does_not_use():
    """A fresh interpreter imports the command line and the modules ``jaxfil fit`` runs (the
    stage, the height and joint fits, the line integrals, the file readers)."""
    code = f"""
import json, sys
import jaxfil.app.cli
from jaxfil.app import _average, _fit
import inverse._fit, inverse._height, piv._integrals, piv.io
print(json.dumps(sorted(m for m in {NOT_FOR_A_FIT!r} if m in sys.modules)))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []
