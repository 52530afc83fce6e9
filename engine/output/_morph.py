"""The model's expression components as glTF morph targets of ``mesh.glb``, and the directions of the page's sliders.

``mesh.glb`` stores the fitted identity at the model's mean expression (``e = 0``) as its base positions,
one morph target per expression component (its +1σ displacement, ``σⱼ xⱼ``) and the fitted coefficients as
the mesh's default weights, so ``base + Σ eⱼ · targetⱼ`` is the fitted face: a viewer shows what it showed
before, and can animate the expression.

The sliders (``mesh.extras.controls``) are directions in the weights: how much each weight changes for one
unit of "smile", "jaw" or "brows". For a model whose expression space was built from ICT-FaceKit
(``provenance["expressions"]["ict_weights_per_sigma"]``: the ICT blendshape weights of +1σ of each
component) a unit is one full activation of the named blendshapes (e.g. ``mouthSmile_L`` = ``mouthSmile_R``
= 1), the least-squares combination of components whose blendshape weights come closest to it; for another
model, +1σ of the first component whose name says it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: slider → the ICT-FaceKit blendshapes one unit of it activates (weight 1 each)
CONTROLS = {
    "smile": ("mouthSmile_L", "mouthSmile_R"),
    "jaw": ("jawOpen",),
    "brows": ("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),
}
#: slider → the word a component's name contains, for a model without ICT provenance (case and '_' ignored)
CONTROL_WORDS = {"smile": "smile", "jaw": "jawopen", "brows": "brow"}


@dataclass(frozen=True)
class MorphTargets:
    """What :func:`write_glb` stores as morph targets: the base, one displacement per target, the default weights.

    ``base + Σ weights[j] · deltas[j]`` must be the mesh's vertices (checked when written).
    """

    names: tuple[str, ...]
    base: np.ndarray          # (N, 3) mm
    deltas: np.ndarray        # (T, N, 3) mm
    weights: np.ndarray       # (T,)
    extras: dict = field(default_factory=dict)   # JSON-serialisable, added to the mesh's extras


def expression_controls(model) -> dict[str, list[float]]:
    """The slider directions ``{name: (E,) weight change per unit}`` of ``model``'s expression space.

    Sliders the model cannot express (no such blendshape or component name) are left out; ``{}`` for a model
    without expressions.
    """
    n = int(getattr(model, "n_expression", 0))
    if n == 0:
        return {}
    record = (getattr(model, "provenance", None) or {}).get("expressions") or {}
    ict_names = list(record.get("ict_names") or [])
    per_sigma = np.asarray(record.get("ict_weights_per_sigma") or [], np.float64)
    out = {}
    if per_sigma.shape == (n, len(ict_names)) and ict_names:
        for control, shapes in CONTROLS.items():
            if not all(s in ict_names for s in shapes):
                continue
            target = np.zeros(len(ict_names))
            target[[ict_names.index(s) for s in shapes]] = 1.0
            # the weights whose blendshape weights (per_sigma.T @ d) come closest to the target's
            d = np.linalg.lstsq(per_sigma.T, target, rcond=None)[0]
            out[control] = [round(float(x), 5) for x in d]
        return out
    names = [str(x).lower().replace("_", "") for x in model.expression_names]
    for control, word in CONTROL_WORDS.items():
        hit = next((j for j, name in enumerate(names) if word in name), None)
        if hit is not None:
            out[control] = [1.0 if j == hit else 0.0 for j in range(n)]
    return out


def expression_morph_targets(result, model) -> MorphTargets | None:
    """``result``'s face (the first photo's) as the identity plus one morph target per expression component,
    weighted by the fitted coefficients; None for a model without an expression space."""
    n = int(getattr(model, "n_expression", 0))
    if n == 0:
        return None
    fitted = np.zeros(n)
    e = np.asarray(getattr(result, "expression", np.zeros(0)), np.float64).reshape(-1)
    fitted[:len(e)] = e                                  # a fit of fewer components left the others at 0
    deltas = np.asarray(model.expression_basis, np.float64) * np.asarray(model.expression_std, np.float64)[:, None, None]
    base = np.asarray(model.shape(result.alpha), np.float64)
    neutral = model.neutral_expression()
    extras = {"controls": expression_controls(model),
              "neutralWeights": [round(float(x), 6) for x in neutral]}
    return MorphTargets(tuple(model.expression_names), base, deltas, fitted, extras)


__all__ = ["MorphTargets", "expression_morph_targets", "expression_controls", "CONTROLS", "CONTROL_WORDS"]
