"""Lazily loaded package attributes (PEP 562), as scikit-image's ``lazy_loader.attach`` does.

A package lists its public names and the module each comes from; a name is imported on first
use, so importing the package stays cheap. The package's ``__init__.pyi`` lists the same names
for type checkers (``tests/test_public_api.py`` checks that both agree and every name resolves).
"""

from __future__ import annotations

import importlib
import sys


def attach(package: str, where: dict[str, str], eager: tuple[str, ...] = ()):
    """``__getattr__, __dir__, __all__`` for ``package``.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    where : dict
        Public name → the module that defines it (absolute, or relative to ``package``).
    eager : tuple of str
        Names the package imports itself; they are listed in ``__all__`` too.
    """
    names = sorted(set(where) | set(eager))

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return list(names)

    return __getattr__, __dir__, list(names)


__all__ = ["attach"]
