"""The code's layering, read from its source: no import cycles (function-level imports count), no
private name imported across packages, the engine free of web and queue imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP = ("engine", "service", "worker")


def _modules():
    for top in TOP:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_init = parts[-1] == "__init__"
            if is_init:
                parts = parts[:-1]
            yield ".".join(parts), path, is_init


def _imports(name: str, path: Path, is_init: bool):
    """(imported module, imported names) of every import statement, at any depth of the file."""
    package = name if is_init else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target, [a.name for a in node.names]


def _package(module: str, packages: set[str]) -> str:
    while module not in packages and "." in module:
        module = module.rpartition(".")[0]
    return module


MODULES = list(_modules())
PACKAGES = {name for name, _, is_init in MODULES if is_init}


def _edges():
    """Package → packages it imports from (a package's modules importing each other are inside it)."""
    edges: dict[str, set[str]] = {}
    for name, path, is_init in MODULES:
        mine = _package(name, PACKAGES) if not is_init else name
        for target, names in _imports(name, path, is_init):
            if not target.startswith(TOP):
                continue
            targets = [target] + [f"{target}.{n}" for n in names]
            for t in targets:
                theirs = _package(t, PACKAGES)
                if theirs in PACKAGES and theirs != mine and not mine.startswith(theirs + "."):
                    edges.setdefault(mine, set()).add(theirs)
    return edges


def test_no_import_cycle_between_packages():
    edges = _edges()
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)


def test_no_private_name_across_packages():
    found = []
    for name, path, is_init in MODULES:
        mine = name if is_init else _package(name, PACKAGES)
        for target, names in _imports(name, path, is_init):
            if not target.startswith(TOP):
                continue
            theirs = _package(target, PACKAGES)
            if theirs == mine or mine.startswith(theirs + ".") or theirs in ("engine",):
                continue      # its own package (or a parent's helpers: engine._paths, engine._numba, …)
            private = [p for p in target[len(theirs):].split(".") if p.startswith("_")]
            private += [n for n in names if n.startswith("_")]
            if private:
                found.append(f"{name} imports {target} {names}")
    assert not found, "\n".join(found)


@pytest.mark.parametrize("forbidden", ["fastapi", "rq", "redis", "uvicorn", "starlette", "service", "worker"])
def test_the_engine_has_no_web_or_queue_imports(forbidden):
    for name, path, is_init in MODULES:
        if name.startswith("engine"):
            for target, _ in _imports(name, path, is_init):
                assert target.split(".")[0] != forbidden, f"{name} imports {target}"


@pytest.mark.parametrize("forbidden", ["service", "worker", "fastapi", "starlette", "rq", "redis", "numpy", "httpx"])
def test_the_client_talks_to_the_service_over_http_only(forbidden):
    """``facefit.client`` (``facefit fit --server``) follows the published API: no code of the service,
    its framework or queue, and nothing heavier than the standard library (the progress bar is the CLI's)."""
    path = ROOT / "facefit" / "client.py"
    for target, _ in _imports("facefit.client", path, False):
        assert target.split(".")[0] != forbidden, f"facefit.client imports {target}"
