"""The four layers: model (jaxfil) < measurement (piv) < inference (inverse) < application.

Checked two ways: what ``import jaxfil`` loads (in a fresh interpreter), and what every module of
each layer imports, read from its source (so a function-local import counts too).
"""

import ast
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
APP = "jaxfil.app"

# What each layer may import from the project (anything else of ours is a higher layer).
ALLOWED = {
    "model": ("jaxfil",),
    "measurement": ("piv", "jaxfil.io"),
    "inference": ("inverse", "jaxfil", "piv"),
}


def _layer(module: str) -> str:
    if module == APP or module.startswith(APP + "."):
        return "application"
    return {"jaxfil": "model", "piv": "measurement", "inverse": "inference"}[module.split(".")[0]]


def _modules():
    """(dotted name, path) of every module of the three packages."""
    for package in ("jaxfil", "piv", "inverse"):
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            yield ".".join(parts), path


def _imports(module: str, path: pathlib.Path):
    """The project modules ``module`` imports anywhere in its source (absolute names)."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module
            # `from . import x` may import a submodule x: count both the package and stem.x
            names = [stem] + [f"{stem}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in ("jaxfil", "piv", "inverse"):
                yield name


def _ours(name: str) -> bool:
    """Whether the dotted name is a module of ours (not an attribute like jaxfil.Filament)."""
    parts = name.split(".")
    path = ROOT.joinpath(*parts)
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


MODULES = list(_modules())


def test_the_application_is_a_package_of_its_own():
    names = {m for m, _ in MODULES}
    assert APP in names
    for stage in ("_simulate", "_images", "_piv", "_average", "_fit", "_mixing_stage", "_report",
                  "_demo"):
        assert f"{APP}.{stage}" in names  # one module per stage
    for edge in ("cli", "config", "plot"):
        assert f"{APP}.{edge}" in names and f"jaxfil.{edge}" not in names


@pytest.mark.parametrize("module, path", MODULES, ids=[m for m, _ in MODULES])
def test_no_module_imports_a_higher_layer(module, path):
    layer = _layer(module)
    if layer == "application":
        return
    bad = []
    for name in _imports(module, path):
        if not _ours(name):
            continue
        if _layer(name) == "application" or not any(
                name == a or name.startswith(a + ".") for a in ALLOWED[layer]):
            bad.append(name)
    assert not bad, f"{module} ({layer} layer) imports {sorted(set(bad))}"


def test_stages_do_not_import_each_other():
    """Each stage module imports only _shared (and the library layers): the stages are leaves;
    the report reads the others' files with their readers, the demo and cli chain them."""
    stages = {f"{APP}.{s}" for s in ("_simulate", "_images", "_piv", "_average", "_fit",
                                     "_mixing_stage")}
    for module, path in MODULES:
        if module in stages:
            others = {n for n in _imports(module, path) if n.rsplit(".", 1)[0] in stages
                      or n in stages}
            assert not others - {module}, f"{module} imports {sorted(others)}"


def test_import_jaxfil_loads_no_higher_layer():
    code = ("import json, sys, jaxfil; print(json.dumps(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('piv', 'inverse') or m.startswith('jaxfil.app') "
            "or m in ('matplotlib', 'tqdm'))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, check=True)
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []


def test_the_check_sees_a_violation(tmp_path):
    """The source check is not vacuous: a function-local upward import is found."""
    fake = tmp_path / "x.py"
    fake.write_text("def f():\n    from .app import _demo\n    import inverse\n")
    found = set(_imports("jaxfil._x", fake))
    assert {"jaxfil.app", "jaxfil.app._demo", "inverse"} <= found
    assert _layer("jaxfil.app._demo") == "application" and _ours("jaxfil.app._demo")
