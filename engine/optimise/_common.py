"""Helpers shared by the optimisers: argument checking, the clock, results, callbacks."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np
from scipy.optimize import Bounds, OptimizeResult

#: ``OptimizeResult.status`` codes shared by every optimiser in :mod:`engine.optimise`.
STATUS_COMPLETED = 0
STATUS_CALLBACK = 1
STATUS_TIME_LIMIT = 2

MESSAGES = {
    STATUS_COMPLETED: "maximum number of iterations reached",
    STATUS_CALLBACK: "stopped by callback",
    STATUS_TIME_LIMIT: "time limit reached",
}


def as_generator(rng: Any) -> np.random.Generator:
    """``None`` | int seed | ``SeedSequence`` | ``Generator`` → a ``numpy.random.Generator``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, np.random.RandomState):
        raise TypeError("rng: pass a numpy.random.Generator (np.random.default_rng(seed)) or an int seed, "
                        "not a legacy RandomState")
    return np.random.default_rng(rng)


def bounds_arrays(bounds: Any, dim: int | None = None, *, require_finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bound vectors from a :class:`scipy.optimize.Bounds` or a sequence of ``(low, high)``.

    Raises
    ------
    ValueError
        If the bounds are malformed, ``low > high``, not finite (when required) or of the wrong length.
    """
    if isinstance(bounds, Bounds):
        lower = np.asarray(bounds.lb, dtype=np.float64)
        upper = np.asarray(bounds.ub, dtype=np.float64)
        if dim is not None:
            lower = np.broadcast_to(lower, (dim,)).copy() if lower.ndim == 0 else lower
            upper = np.broadcast_to(upper, (dim,)).copy() if upper.ndim == 0 else upper
    else:
        try:
            pairs = np.asarray(bounds, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError("bounds: pass scipy.optimize.Bounds(lb, ub) or a sequence of (low, high) pairs") from exc
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"bounds: expected a sequence of (low, high) pairs, got an array of shape {pairs.shape}")
        lower, upper = pairs[:, 0].copy(), pairs[:, 1].copy()
    lower, upper = np.atleast_1d(lower), np.atleast_1d(upper)
    if lower.ndim != 1 or lower.shape != upper.shape:
        raise ValueError(f"bounds: lower and upper bounds must be 1-D and of equal length, got {lower.shape} and {upper.shape}")
    if dim is not None and lower.shape[0] != dim:
        raise ValueError(f"bounds: {lower.shape[0]} dimensions, but the problem has {dim}")
    if lower.shape[0] == 0:
        raise ValueError("bounds: at least one dimension is needed")
    if np.isnan(lower).any() or np.isnan(upper).any():
        raise ValueError("bounds: NaN in the bounds")
    if require_finite and not (np.isfinite(lower).all() and np.isfinite(upper).all()):
        bad = np.flatnonzero(~(np.isfinite(lower) & np.isfinite(upper)))
        raise ValueError(f"bounds: every bound must be finite (dimensions {bad[:10].tolist()} are not); "
                         "the GA samples and mutates inside the box")
    if (lower > upper).any():
        bad = np.flatnonzero(lower > upper)
        raise ValueError(f"bounds: lower > upper in dimensions {bad[:10].tolist()}")
    return lower, upper


def check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def check_probability(name: str, value: Any) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: a probability in [0, 1] is needed, got {value!r}")
    return value


def check_nonnegative(name: str, value: Any) -> float:
    value = float(value)
    if not (value >= 0.0 and np.isfinite(value)):
        raise ValueError(f"{name}: a finite number >= 0 is needed, got {value!r}")
    return value


def check_time_limit(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    if not value > 0:
        raise ValueError(f"time_limit: seconds > 0 or None, got {value!r}")
    return value


class Clock:
    """Wall time since construction and the ``time_limit`` test."""

    def __init__(self, time_limit: float | None):
        self.start = time.perf_counter()
        self.time_limit = time_limit

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start

    def expired(self) -> bool:
        return self.time_limit is not None and self.seconds >= self.time_limit


class History:
    """Per-iteration records in preallocated, doubling float64 arrays, so that handing the history so
    far to a callback after every iteration costs O(1) (views), not O(n) (list conversion)."""

    def __init__(self, keys: tuple[str, ...] | list[str], capacity: int):
        self._data = {key: np.full(max(1, min(capacity, 4096)), np.nan) for key in keys}
        self.length = 0

    def append(self, **values: float) -> None:
        if self.length == next(iter(self._data.values())).shape[0]:   # full: double (amortised O(1))
            for key, old in self._data.items():
                grown = np.full(2 * old.shape[0], np.nan)
                grown[:old.shape[0]] = old
                self._data[key] = grown
        for key, value in values.items():
            self._data[key][self.length] = value
        self.length += 1

    def last(self, key: str) -> float:
        return float(self._data[key][self.length - 1])

    def view(self) -> dict[str, np.ndarray]:
        """Read-only views of the records so far (valid until the run appends again)."""
        views = {}
        for key, values in self._data.items():
            view = values[:self.length]
            view.flags.writeable = False
            views[key] = view
        return views

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the records so far."""
        return {key: values[:self.length].copy() for key, values in self._data.items()}


def make_result(**fields: Any) -> OptimizeResult:
    status = fields.setdefault("status", STATUS_COMPLETED)
    fields.setdefault("message", MESSAGES.get(status, ""))
    fields.setdefault("success", True)
    return OptimizeResult(**fields)


def call_callback(callback: Callable[[OptimizeResult], Any] | None, intermediate: Callable[[], OptimizeResult]) -> bool:
    """Run ``callback(intermediate_result)``; True means the caller asked to stop.

    ``intermediate`` builds the result lazily so that a run without a callback pays nothing.
    ``StopIteration`` raised by the callback also stops the run, as in scipy.
    """
    if callback is None:
        return False
    try:
        return bool(callback(intermediate()))
    except StopIteration:
        return True
