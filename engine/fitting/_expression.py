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

__all__ = ["ShapeWithExpression", "fit_view"]


class ShapeWithExpression:
    """A :class:`~engine.model.MorphableModel` whose shape basis is ``[identity[:ns], expression[:ne]]``.

    Everything but the shape basis (mean, triangles, landmarks, colour, UVs, provenance) is the
    model's own.
    """

    def __init__(self, model, n_identity: int, n_expression: int, centre: np.ndarray | None = None,
                 scale: float = 1.0) -> None:
        self._model = model
        self.n_identity = int(n_identity)
        # the prior's s.d. relative to the model's (FitOptions.expression_scale); 0 fixes the
        # expression at ``centre``: no expression columns, the view's mean carries it
        self.expression_scale = float(scale)
        n_expression = int(n_expression)
        self.n_expression_fitted = ne = n_expression if self.expression_scale > 0 else 0
        self.shape_basis = np.concatenate([model.shape_basis[:self.n_identity],
                                           model.expression_basis[:ne]])
        self.shape_std = np.concatenate([model.shape_std[:self.n_identity],
                                         model.expression_std[:ne] * self.expression_scale]).astype(np.float32)
        # the fit's expression coefficients are relative to ``centre`` (its prior's mean) in units of
        # the prior's s.d.: the view's mean is the model's mean with that expression, and split() gives
        # the model's coefficients
        self.expression_centre = (np.zeros(n_expression) if centre is None
                                  else np.asarray(centre, np.float64)[:n_expression].copy())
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
        """The model's expression coefficients for the fit's (relative to the centre, in prior s.d.)."""
        if not self.n_expression_fitted:
            return self.expression_centre.copy()
        return np.asarray(fitted, np.float64) * self.expression_scale + self.expression_centre

    def fitted_expression(self, expression: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`model_expression` (empty when the expression is fixed)."""
        if not self.n_expression_fitted:
            return np.zeros(0)
        return (np.asarray(expression, np.float64) - self.expression_centre) / self.expression_scale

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


def fit_view(model, n_shape: int, use_expressions: bool, prior: str, scale: float = 1.0):
    """The model as the fit sees it: ``model`` itself, or identity + expression stacked, the
    expression's prior centred on the model's neutral expression (``prior="neutral"``:
    :meth:`~engine.model.MorphableModel.neutral_expression`, the mouth closed) or on its mean
    (``"mean"``: ``e = 0``, the scans' own), its s.d. ``scale`` times the model's (0: the expression
    fixed at that centre)."""
    ne = model.n_expression if use_expressions and getattr(model, "n_expression", 0) else 0
    if ne == 0:
        return model
    return ShapeWithExpression(model, n_shape, ne, model.neutral_expression() if prior == "neutral" else None,
                               scale=scale)
