"""The registration methods by name, each imported only when asked for, so that a method whose
code cannot be imported makes only that method unavailable, with a message that says so."""

from __future__ import annotations

import importlib
from collections.abc import Mapping


class RegistrationUnavailable(RuntimeError):
    """The requested registration method's implementation cannot be imported."""


class _LazyRegistry(Mapping):
    """``name -> Registration class``; each class is imported only when asked for."""

    _where = {
        "resample": ("engine.registration.resample", "PatchResampler"),
        "nricp": ("engine.registration._nricp", "NricpRegistration"),
    }

    def __getitem__(self, name: str):
        if name not in self._where:
            raise KeyError(name)
        module_name, class_name = self._where[name]
        try:
            module = importlib.import_module(module_name)
            return getattr(module, class_name)
        except (ImportError, AttributeError) as exc:
            raise RegistrationUnavailable(
                f"registration method {name!r} is not available: {module_name}.{class_name} cannot "
                f"be imported ({exc}). Use another --method (one of {sorted(self._where)}) or "
                f"install the missing part.") from exc

    def __iter__(self):
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)


#: The registration methods by name (imported lazily).
REGISTRATIONS: Mapping[str, type] = _LazyRegistry()

__all__ = ["REGISTRATIONS", "RegistrationUnavailable"]
