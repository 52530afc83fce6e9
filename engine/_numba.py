"""The numba plumbing every compiled kernel of the engine shares: availability, cache, failure.

The kernels (:mod:`engine.objective._kernel`, :mod:`engine.objective._consistency_kernel`,
:mod:`engine.pose._refine_kernel`) each keep a numpy path; they take these names from here, so that
one broken numba or LLVM switches all of them to numpy at once and none imports another's privates.
"""

from __future__ import annotations

import os
import warnings

__all__ = ["HAVE_NUMBA", "CACHE", "BROKEN", "usable", "fail", "is_compiler_error"]

try:  # numba is a dependency, but keep the engine importable without it
    import numba  # noqa: F401
    HAVE_NUMBA = True
except Exception:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

#: Whether kernels cache their machine code (``cache=CACHE``): next to their modules when the
#: package is writable, or where ``NUMBA_CACHE_DIR`` says; a read-only install compiles once per process.
CACHE = os.access(os.path.dirname(os.path.abspath(__file__)), os.W_OK) or bool(os.environ.get("NUMBA_CACHE_DIR"))

#: What broke the kernels in this process (empty: they work); appended to by :func:`fail`.
BROKEN: list[str] = []


def usable() -> bool:
    """True when the compiled kernels may be called (numba is there and none has failed)."""
    return HAVE_NUMBA and not BROKEN


def is_compiler_error(exc: BaseException) -> bool:
    """True for errors of numba/llvmlite themselves. Anything else that surfaces during a kernel
    call (a job timeout signal, KeyboardInterrupt-like exceptions) is not a broken kernel and must
    propagate, not switch the process to the numpy path."""
    while exc is not None:
        if not type(exc).__module__.startswith(("numba", "llvmlite")):
            return False
        exc = exc.__cause__ or exc.__context__
    return True


def fail(exc: BaseException) -> None:
    """Record a kernel's numba/LLVM failure (every kernel then takes its numpy path) or re-raise
    ``exc`` when it is not one."""
    if not is_compiler_error(exc):
        raise exc
    BROKEN.append(repr(exc))
    warnings.warn(f"numba kernel unavailable ({exc!r}); using the slower numpy path", RuntimeWarning)
