"""The packages' public API: what the ``__init__.pyi`` stubs tell type checkers is what the lazy
``__init__.py`` gives at run time, and every listed name resolves; the layout rules of the model
and registration packages."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STUBBED = ["engine", "engine.registration"]
PLAIN = ["engine.model", "engine.registration.resample", "engine.io"]


def stub_names(package: str) -> tuple[dict[str, str], list[str]]:
    """``{name: absolute module}`` of the stub's ``from X import name as name`` lines, and its ``__all__``."""
    path = ROOT.joinpath(*package.split(".")) / "__init__.pyi"
    tree = ast.parse(path.read_text())
    imported, listed = {}, []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            module = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
            for alias in node.names:
                assert alias.asname == alias.name, f"{path}: re-export {alias.name} as itself"
                imported[alias.name] = module
        elif isinstance(node, ast.Assign) and node.targets[0].id == "__all__":
            listed = ast.literal_eval(node.value)
    return imported, listed


@pytest.mark.parametrize("package", STUBBED)
def test_stub_lists_what_the_package_exports(package):
    imported, listed = stub_names(package)
    module = importlib.import_module(package)
    assert sorted(listed) == sorted(imported) == sorted(module.__all__) == sorted(dir(module))
    # a name that is also a sub-module would be replaced by the module once that is imported
    shadowing = [name for name in listed if importlib.util.find_spec(f"{package}.{name}") is not None]
    assert not shadowing, shadowing


@pytest.mark.parametrize("package", STUBBED)
def test_every_stub_name_resolves_to_its_definition(package):
    imported, _ = stub_names(package)
    module = importlib.import_module(package)
    for name, source in imported.items():
        assert getattr(module, name) is getattr(importlib.import_module(source), name), name
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        module.no_such_name


@pytest.mark.parametrize("package", PLAIN)
def test_every_public_name_resolves(package):
    module = importlib.import_module(package)
    assert module.__all__
    for name in module.__all__:
        assert getattr(module, name) is not None, name


def test_no_source_folder_is_named_like_a_build_output():
    # pytest, ruff, black and the usual .gitignore skip these names (installed npm packages aside)
    bad = []
    for top in ("engine", "service", "worker", "facefit", "tests"):
        for folder, subfolders, _ in os.walk(ROOT / top):
            subfolders[:] = [d for d in subfolders if d not in ("node_modules", "vendor", "__pycache__")]
            bad += [os.path.join(folder, d) for d in subfolders if d in ("build", "dist")]
    assert not bad, bad


@pytest.mark.parametrize("package", ["engine/model", "engine/registration"])
def test_modules_are_private_and_functions_short(package):
    for path in (ROOT / package).rglob("*.py"):
        if path.name != "__init__.py":
            assert path.name.startswith("_"), f"{path}: a private module is _name.py (public names via __init__)"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                assert length <= 150, f"{path}:{node.lineno} {node.name} has {length} lines"
