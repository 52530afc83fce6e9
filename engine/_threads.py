"""How many threads a fit may use: two when two CPUs are free now, else one (``facefit fit``, workers).

A fit's population is evaluated on one thread or shared with a helper
(:func:`engine.objective._objective.set_population_threads`); the results are the same bits either
way, so this decides the wall time only.
"""

from __future__ import annotations

import os

__all__ = ["free_cpus", "runnable_others", "thread_limits"]


def free_cpus(own: int = 1) -> int:
    """2 when this process may use two CPUs that others are not keeping busy, else 1.

    ``own``: runnable tasks of this fit (this process, a landmark child still detecting). Others are
    counted now (the kernel's runnable count), not by the 1-minute load average, which still holds
    this user's previous fit for a minute after it ended; the load average is the fallback.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    if cpus < 2:
        return 1
    others = runnable_others(own)
    if others is None:
        try:
            others = os.getloadavg()[0]
        except OSError:  # pragma: no cover - no load average on this platform
            others = 0.0
    return 2 if others < cpus - 1.5 else 1


def runnable_others(own: int, samples: int = 9) -> float | None:
    """Runnable tasks besides ``own``: the median of a few readings of ``/proc/loadavg``'s running
    count, 1 ms apart (one reading catches a shell's or a daemon's blip); None where it is missing."""
    import time

    counts = []
    try:
        for i in range(samples):
            with open("/proc/loadavg") as fh:
                counts.append(int(fh.read().split()[3].split("/")[0]))
            if i + 1 < samples:
                time.sleep(0.001)
    except (OSError, ValueError, IndexError):
        return None
    return max(0.0, float(sorted(counts)[len(counts) // 2]) - own)


class thread_limits:
    """Limit BLAS (threadpoolctl) and numba threads for the duration of a fit."""

    def __init__(self, n: int) -> None:
        self.n = int(n)

    def __enter__(self):
        self._blas = None
        self._numba = None
        try:
            from threadpoolctl import threadpool_limits
            self._blas = threadpool_limits(limits=self.n)
        except Exception:  # pragma: no cover - threadpoolctl missing
            pass
        try:
            import numba
            self._numba = numba.get_num_threads()
            numba.set_num_threads(max(1, min(self.n, numba.config.NUMBA_NUM_THREADS)))
        except Exception:  # pragma: no cover - numba missing
            pass
        return self

    def __exit__(self, *exc):
        if self._blas is not None:
            self._blas.restore_original_limits()
        if self._numba is not None:
            import numba
            numba.set_num_threads(self._numba)
        return False
