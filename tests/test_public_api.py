"""The packages' public API: what the ``__init__.pyi`` stubs tell type checkers is what the lazy
``__init__.py`` gives at run time, and every listed name resolves; the layout rules of ``engine/``,
``worker/`` and ``service/`` (no folder named like a build output, no function over 150 lines, private
``_name.py`` modules in ``engine/``)."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STUBBED = ["engine", "engine.registration", "engine.model"]
PLAIN = ["engine.registration.resample", "engine.io"]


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


#: Source trees the layout rules cover; benchmarks aside (they print tables and are run by hand).
SOURCE = ("engine", "worker", "service")
BENCHMARKS = ("engine/bench",)
#: Modules of ``engine`` that are public by design, and why; every other module there is ``_name.py``.
PUBLIC_MODULES = {
    "engine/cli.py": "the `facefit fit`/`facefit bench` registration that facefit/cli.py imports by name",
    "engine/metrics.py": "the benchmark metric, a contract of its own (docs/INTERFACES.md section 2)",
}


def source_files():
    for top in SOURCE:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if "node_modules" not in path.parts and not rel.startswith(tuple(b + "/" for b in BENCHMARKS)):
                yield rel, path


def test_the_layout_rules_cover_every_source_folder():
    files = [rel for rel, _ in source_files()]
    for top in SOURCE:
        assert any(rel.startswith(top + "/") for rel in files), top
    assert not any(rel.startswith("engine/bench/") for rel in files)
    assert "engine/fitting/_pipeline.py" in files and "service/routes/fits.py" in files


def test_no_function_is_over_150_lines():
    """``engine/fitting.py`` ``_fit`` and ``service/app.py`` ``create_app`` were 235-line closures."""
    long = []
    for rel, path in source_files():
        for node in ast.walk(ast.parse(path.read_text(), filename=rel)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > 150:
                    long.append(f"{rel}:{node.lineno} {node.name} ({length} lines)")
    assert not long, "functions over 150 lines:\n" + "\n".join(long)


def test_engine_modules_are_private():
    public = []
    for rel, path in source_files():
        if rel.startswith("engine/") and path.name != "__init__.py" and not path.name.startswith("_"):
            if rel not in PUBLIC_MODULES:
                public.append(rel)
    assert not public, f"a private module is _name.py, its public names re-exported by __init__: {public}"
    for rel in PUBLIC_MODULES:
        assert (ROOT / rel).is_file(), f"{rel} is listed as public but is gone"
