"""Identity and expression fitted together: the model as the fit sees it.

The fit's shape block is ``[α (identity, n_shape), e (expression, n_expression)]``, both in σ
units with their N(0, 1) priors, so every step written for identity alone — the landmark MAP fit,
the batched objective's GEMMs and gradient, the GA's bounds — handles the expression too, through
a view of the model whose shape basis is the two bases stacked. The result splits them again.
The expression's N(0, 1) prior is centred on the model's neutral expression (the mouth closed):
the view's mean is the model's mean with it, and the fit's expression coefficients are relative
to it (``split`` adds it back).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ShapeWithExpression", "IdentityOnly", "fit_view"]


class ShapeWithExpression:
    """A :class:`~engine.model.MorphableModel` whose shape basis is ``[identity[:ns], expression[:ne]]``.

    Everything but the shape basis and mean (triangles, landmarks, colour, UVs, provenance) is the
    model's own. The fit's expression coefficients are relative to ``centre`` (the prior's mean), so the
    view's mean is the model's mean with that expression.
    """

    def __init__(self, model, n_identity: int, n_expression: int, centre: np.ndarray | None = None) -> None:
        self._model = model
        self.n_identity = int(n_identity)
        self.n_expression_fitted = ne = int(n_expression)
        self.shape_basis = np.concatenate([model.shape_basis[:self.n_identity], model.expression_basis[:ne]])
        self.shape_std = np.concatenate([model.shape_std[:self.n_identity],
                                         model.expression_std[:ne]]).astype(np.float32)
        self.expression_centre = np.zeros(ne) if centre is None else np.asarray(centre, np.float64)[:ne].copy()
        self.shape_mean = model.shape_mean
        if np.any(self.expression_centre):
            self.shape_mean = (model.shape_mean + model.expression_displacement(self.expression_centre)
                               ).astype(np.float32)

    @property
    def n_shape(self) -> int:
        return self.n_identity + self.n_expression_fitted

    def split(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(α, e)`` from the stacked shape block, ``e`` in the model's coefficients."""
        c = np.asarray(coefficients, np.float64)
        return c[:self.n_identity].copy(), self.model_expression(c[self.n_identity:self.n_shape])

    def model_expression(self, fitted: np.ndarray) -> np.ndarray:
        """The model's expression coefficients for the fit's (relative to the centre)."""
        return np.asarray(fitted, np.float64) + self.expression_centre

    def fitted_expression(self, expression: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`model_expression`."""
        return np.asarray(expression, np.float64) - self.expression_centre

    def shape(self, coefficients: np.ndarray | None = None, expression=None) -> np.ndarray:
        """Vertices for the stacked coefficients (identity + expression)."""
        if coefficients is None:
            return self._model.shape()
        a, e = self.split(coefficients)
        return self._model.shape(a, e if len(e) else None)

    def landmark_positions(self, coefficients: np.ndarray | None = None) -> np.ndarray:
        return self.shape(coefficients)[self._model.landmarks]

    def __getattr__(self, name):
        return getattr(self._model, name)


class IdentityOnly:
    """A model's view with its identity cut to ``n_identity`` components and no expression."""

    def __init__(self, model, n_identity: int) -> None:
        self._model = model
        self.shape_basis = model.shape_basis[:n_identity]
        self.shape_std = model.shape_std[:n_identity]
        self.n_identity = int(n_identity)
        self.n_shape = int(n_identity)
        self.n_expression_fitted = 0

    def split(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(coefficients, np.float64)[:self.n_identity].copy(), np.zeros(0)

    def model_expression(self, fitted: np.ndarray) -> np.ndarray:
        return np.zeros(0)

    def fitted_expression(self, expression: np.ndarray) -> np.ndarray:
        return np.zeros(0)

    def __getattr__(self, name):
        return getattr(self._model, name)


def fit_view(model, n_identity: int | None, use_expressions: bool):
    """The model as the fit sees it: the identity's first ``n_identity`` components (None: all) and,
    with ``use_expressions`` and a model that has them, the expression space stacked after them, its
    N(0, 1) prior centred on the model's neutral expression (the mouth closed:
    :meth:`~engine.model.MorphableModel.neutral_expression`; the scans' mean has it open)."""
    k = model.n_shape if n_identity is None else min(int(n_identity), model.n_shape)
    ne = model.n_expression if use_expressions and getattr(model, "n_expression", 0) else 0
    if ne == 0:
        return IdentityOnly(model, k)
    return ShapeWithExpression(model, k, ne, model.neutral_expression())
