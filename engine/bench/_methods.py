"""The benches' method names: the engines' own, and the published baselines exactly, as option sets."""

from __future__ import annotations

#: Bench name -> (engine method, the options it sets); every bench accepts these beside ``ga`` and ``sgd``.
VARIANTS = {
    # the paper's GA exactly: no ES step on the elite, C_max from the first generation, one point count
    "ga-paper": ("ga", {"ga": {"strategy": "paper", "c_max": "initial", "coarse_points": None}}),
    # Blanz & Vetter's plain gradient steps (the fit preconditions them by default)
    "sgd-plain": ("sgd", {"sgd": {"metric": None}}),
}

METHODS = ("ga", "sgd", *VARIANTS)


def engine_method(method: str, options: dict | None) -> tuple[str, dict]:
    """``(engine method, options)`` for a bench method name: a variant's settings, under the user's own."""
    opts = dict(options or {})
    if method not in VARIANTS:
        return method, opts
    base, settings = VARIANTS[method]
    for key, values in settings.items():
        opts[key] = {**values, **opts.get(key, {})}
    return base, opts


__all__ = ["VARIANTS", "METHODS", "engine_method"]
