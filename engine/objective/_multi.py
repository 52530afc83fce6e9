"""The energy of one face seen in several photos: one :class:`Objective` per photo over one vector.

The combined parameter vector is::

    x = [α (shared identity), β (shared colour), ρ₁, e₁, ρ₂, e₂, …]

with, per photo ``p``, its 24 rendering parameters ``ρ_p`` (camera, light, colour transform) and,
when the model has an expression space, its expression coefficients ``e_p``. Photo ``p``'s own
:class:`Objective` sees the single-photo vector ``[α, e_p, β, ρ_p]`` (the expression block is
appended to the shape block, as in a single-photo fit), gathered by one index array. Photos taken
at one moment (a stereo rig, a multi-camera capture; ``FitOptions.shared_expression``) share one
expression: ``x = [α, e, β, ρ₁, ρ₂, …]``, the expression in the shared block.

``E(x) = Σ_p c_p E_p(x_p) + w_α‖α‖² + w_β‖β‖² + Σ_p w_e‖e_p‖²``

where ``E_p`` is photo ``p``'s data energy (colour + landmark term + its focal prior; its own
objective's shape and colour priors are set to 0 here so that the shared priors count once). Each
``E_p`` is already normalised for the photo's size: the colour term is the *mean* over the same
number ``K`` of sample points in every photo and the landmark term is in units of a noise scale
proportional to the face's size in that photo, so a 12 MP photo weighs as much as a 512² one.

``c_p`` is the photo's weight (``photo_weights``): with the photo term's noise estimated per photo
(``engine.fitting._noise.photo_noise``: photo ``p``'s objective is ``E_I + λ_p (…)`` with
``λ_p = 2σ_p²/N_eff,p``), ``c_p = λ/λ_p`` makes the sum ``Σ_p (λ/λ_p) E_I,p + λ (Σ_p nll_p + prior)``:
every photo's colour term divided by its own noise factor, ``λ`` times one joint negative
log-likelihood (:meth:`MultiPhotoObjective.nats`), the priors once at the common unit ``λ``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._formation import colour_jacobian, landmark_jacobian
from ._objective import Objective
from ._params import N_RHO, RHO, FreeVector, ParameterLayout

__all__ = ["MultiLayout", "MultiPhotoObjective"]


@dataclass
class MultiLayout(FreeVector):
    """Names, start values, bounds and free mask of the combined vector, and where each photo's
    single-photo vector comes from.

    Built by :meth:`from_layouts` from the photos' own :class:`ParameterLayout` (which must agree
    on the identity and colour counts); exposes the same interface the stage runners use
    (``x_init``, ``free_bounds``, ``to_full``, ``to_free``, ``clip``, ``free_index``, ``size``).
    """

    n_shape: int              # shared identity coefficients
    n_colour: int             # shared colour coefficients
    n_expression: int         # per photo
    x_init: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    free: np.ndarray
    names: list
    photo_index: list         # per photo: (D_p,) indices of its single-photo vector in the combined one
    shared_expression: int = 0  # trailing entries of the shared shape block that are one expression for all

    @classmethod
    def from_layouts(cls, layouts: list[ParameterLayout], n_identity: int,
                     shared_expression: bool = False) -> "MultiLayout":
        """The combined layout; ``shared_expression``: the photos were taken at one moment, so the
        expression entries join the shared block (``[α, e, β, ρ₁, ρ₂, …]``) instead of one per photo."""
        first = layouts[0]
        ns, nc = int(n_identity), first.n_colour
        ne = first.n_shape - ns
        if ne < 0:
            raise ValueError(f"the photos' layouts have {first.n_shape} shape entries, fewer than {ns} identity")
        shared = ne if shared_expression else 0
        ns, ne = ns + shared, ne - shared
        for i, lay in enumerate(layouts):
            if lay.n_shape != first.n_shape or lay.n_colour != nc:
                raise ValueError(f"photo {i + 1}'s layout has {lay.n_shape}/{lay.n_colour} shape/colour "
                                 f"entries, photo 1's {first.n_shape}/{nc}")
        head = np.r_[np.arange(ns), first.n_shape + np.arange(nc)]       # α, β in a photo's vector
        parts = [(first.x_init[head], first.lower[head], first.upper[head], first.free[head],
                  [first.names[i] for i in head])]
        index, offset = [], ns + nc
        for p, lay in enumerate(layouts):
            tail = np.r_[lay.rho0 + np.arange(N_RHO), ns + np.arange(ne)]   # ρ_p then e_p
            idx = np.empty(lay.size, np.int64)
            idx[:ns] = np.arange(ns)
            idx[lay.n_shape:lay.n_shape + nc] = ns + np.arange(nc)
            idx[tail] = offset + np.arange(len(tail))
            index.append(idx)
            parts.append((lay.x_init[tail], lay.lower[tail], lay.upper[tail], lay.free[tail],
                          [f"{lay.names[i]}@{p + 1}" for i in tail]))
            offset += len(tail)
        cat = lambda k: np.concatenate([part[k] for part in parts])  # noqa: E731
        names = [n for part in parts for n in part[4]]
        return cls(ns, nc, ne, cat(0).astype(np.float64), cat(1).astype(np.float64), cat(2).astype(np.float64),
                   cat(3).astype(bool), names, index, shared)

    # the interface of ParameterLayout that the stage runners use
    @property
    def size(self) -> int:
        return len(self.x_init)

    @property
    def n_photos(self) -> int:
        return len(self.photo_index)

    def photo_vector(self, x_full: np.ndarray, p: int) -> np.ndarray:
        """Photo ``p``'s single-photo vector(s) ``[α, e_p, β, ρ_p]`` of combined vector(s)."""
        return np.asarray(x_full, np.float64)[..., self.photo_index[p]]

    def rho_start(self, p: int) -> int:
        """Index of photo ``p``'s first ρ entry in the combined vector."""
        return self.n_shape + self.n_colour + p * (N_RHO + self.n_expression)

    def expression_slice(self, p: int) -> slice:
        s = self.rho_start(p) + N_RHO
        return slice(s, s + self.n_expression)

    @property
    def n_identity(self) -> int:
        """Identity coefficients at the head of the shared block (a shared expression follows them)."""
        return self.n_shape - self.shared_expression

    def photo_expression(self, x_full: np.ndarray, p: int) -> np.ndarray | None:
        """Photo ``p``'s expression coefficients in ``x_full`` (the shared ones for photos taken at one
        moment), or None without an expression space."""
        x = np.asarray(x_full, np.float64)
        if self.shared_expression:
            return x[self.n_identity:self.n_shape].copy()
        return x[self.expression_slice(p)].copy() if self.n_expression else None

    def sgd_groups(self) -> np.ndarray:
        """SGD step-size groups (free parameters only): shared shape, shared colour, then the
        groups of each photo's ρ (every photo's rotation shares one group, …); the expressions
        share the shape's group."""
        table = {"rot_x": 2, "rot_y": 2, "rot_z": 2, "trans_x": 3, "trans_y": 3, "trans_z": 4,
                 "log_focal": 5, "ambient_r": 6, "ambient_g": 6, "ambient_b": 6, "diffuse_r": 7,
                 "diffuse_g": 7, "diffuse_b": 7, "light_azimuth": 8, "light_elevation": 8,
                 "specular": 9, "shininess": 9}
        label = np.zeros(self.size, int)
        label[self.n_shape:self.n_shape + self.n_colour] = 1
        for p in range(self.n_photos):
            r0 = self.rho_start(p)
            for name, i in RHO.items():
                label[r0 + i] = table.get(name, 10)
            label[self.expression_slice(p)] = 0       # the expression steps with the shape it deforms
        _, dense = np.unique(label[self.free_index], return_inverse=True)
        return dense


class MultiPhotoObjective:
    """The summed energy of several photos of one face, batched over a population.

    Parameters
    ----------
    objectives : list of Objective
        One per photo, built as for a single-photo fit (same model, same identity/colour counts);
        their shape and colour priors are taken over here (and set to 0 in them).
    layout : MultiLayout
        The combined vector (:meth:`MultiLayout.from_layouts` of the objectives' layouts).
    photo_weights : (n_photos,) array, optional
        ``c_p``, each photo's energy factor (default 1); the shared priors are photo 1's times ``c_1``.
    unit : float, optional
        ``λ``, the energy per nat of the joint likelihood (:meth:`nats`); default ``2 · w_α`` of
        photo 1, the single-photo fit's fixed unit.
    """

    def __init__(self, objectives: list[Objective], layout: MultiLayout, photo_weights=None,
                 unit: float | None = None) -> None:
        if not objectives:
            raise ValueError("a multi-photo objective needs at least one photo")
        self.objectives = list(objectives)
        self.layout = layout
        ns, ne = layout.n_shape, layout.n_expression
        first = self.objectives[0]
        n = len(self.objectives)
        self.photo_weights = np.ones(n) if photo_weights is None else np.asarray(photo_weights, np.float64)
        if self.photo_weights.shape != (n,) or not np.all(self.photo_weights > 0):
            raise ValueError(f"photo_weights: {n} positive factors expected, got {photo_weights!r}")
        c1 = float(self.photo_weights[0])
        # the shared priors, counted once: identity and colour from photo 1, each photo's expression
        self.shape_prior = c1 * first.shape_prior[:ns].copy()
        self.expression_prior = c1 * first.shape_prior[ns:ns + ne].copy()
        self.colour_prior = c1 * first.colour_prior.copy()
        self.unit = float(unit) if unit is not None else float(2.0 * first.shape_prior[0]) if ns else 1.0
        for obj in self.objectives:
            obj.shape_prior = np.zeros_like(obj.shape_prior)
            obj.colour_prior = np.zeros_like(obj.colour_prior)
        self.nfev = 0
        self.model = first.model
        self.consistency: list = []       # [term, (a, b), λ_ab]: photos of one moment (add_consistency)
        self.consistency_report: list = []     # what the fit measured of them (engine.fitting._one_moment)
        self.shared_albedo, self.shared_albedo_report = False, None

    def add_consistency(self, term, pair: tuple[int, int], lam: float | None) -> None:
        """Add the photo-consistency ``E_ab`` of photos ``pair = (a, b)`` (taken at one moment;
        :class:`engine.objective._consistency.PhotoConsistency`) with its noise scale ``λ_ab``: it enters
        as ``(λ/λ_ab) E_ab``, like a photo's colour term (None: measured as unusable, weight 0)."""
        self.consistency.append([term, tuple(pair), lam])

    def consistency_weight(self, i: int) -> float:
        lam = self.consistency[i][2]
        return 0.0 if lam is None or not lam > 0 else self.unit / float(lam)

    def subset(self, photos: list[int]) -> tuple["MultiPhotoObjective", np.ndarray]:
        """The objective of some of the photos (same priors, weights and unit; the photos'
        objectives are shared, not copied) and the indices of its vector in this one's."""
        lay = self.layout
        head = np.arange(lay.n_shape + lay.n_colour)
        block = N_RHO + lay.n_expression
        index = np.concatenate([head] + [lay.rho_start(p) + np.arange(block) for p in photos])
        sub = MultiLayout(lay.n_shape, lay.n_colour, lay.n_expression, lay.x_init[index].copy(),
                          lay.lower[index].copy(), lay.upper[index].copy(), lay.free[index].copy(),
                          [lay.names[i] for i in index], [], lay.shared_expression)
        for j, p in enumerate(photos):       # photo p's single-photo vector, re-pointed into the subset
            where = np.empty(self.layout.size, np.int64)
            where[index] = np.arange(len(index))
            sub.photo_index.append(where[lay.photo_index[p]])
        out = MultiPhotoObjective.__new__(MultiPhotoObjective)
        out.objectives = [self.objectives[p] for p in photos]
        out.layout, out.photo_weights, out.unit = sub, self.photo_weights[list(photos)].copy(), self.unit
        out.shape_prior, out.expression_prior = self.shape_prior, self.expression_prior
        out.colour_prior, out.nfev, out.model = self.colour_prior, 0, self.model
        out.consistency = [[term, (photos.index(a), photos.index(b)), lam]
                           for term, (a, b), lam in self.consistency if a in photos and b in photos]
        out.consistency_report, out.shared_albedo, out.shared_albedo_report = [], self.shared_albedo, None
        return out, index

    def set_noise(self, lambdas) -> None:
        """The photos' noise factors ``λ_p`` changed (each photo's objective already rescaled to its
        own, ``E_I + λ_p (…)``): the weights ``c_p = λ/λ_p`` and the unit ``λ`` (their harmonic mean)
        follow, and the shared priors, counted in ``λ``, with them."""
        lams = np.asarray(lambdas, np.float64)
        if lams.shape != (self.n_photos,) or not np.all(lams > 0):
            raise ValueError(f"set_noise: {self.n_photos} positive noise factors expected, got {lambdas!r}")
        unit = len(lams) / float(np.sum(1.0 / lams))
        f = unit / self.unit
        self.shape_prior, self.colour_prior = self.shape_prior * f, self.colour_prior * f
        self.expression_prior = self.expression_prior * f
        self.unit, self.photo_weights = unit, unit / lams

    def nats(self, energy):
        """An energy of this objective as a negative log-posterior (nats, up to a constant)."""
        return np.asarray(energy, np.float64) / self.unit

    # ------------------------------------------------------------ bookkeeping the runners use
    @property
    def n_photos(self) -> int:
        return len(self.objectives)

    @property
    def K(self) -> int:
        """Sample points of all photos together (SGD draws its points from this pool)."""
        return int(sum(obj.K for obj in self.objectives))

    @property
    def ns(self) -> int:
        return self.layout.n_shape

    @property
    def blur_sigma(self) -> float:
        return self.objectives[0].blur_sigma

    def set_blur(self, sigma: float) -> None:
        for obj in self.objectives:
            obj.set_blur(sigma)

    def resample(self, x_full: np.ndarray, n_points: int | None = None) -> int:
        """New sample points in every photo (``n_points`` per photo) on the surface visible at ``x_full``
        (and the photo-consistency terms' points among them)."""
        n = sum(obj.resample(self.layout.photo_vector(x_full, p), n_points=n_points)
                for p, obj in enumerate(self.objectives))
        self.resample_consistency(x_full)
        return n

    def resample_consistency(self, x_full: np.ndarray) -> None:
        """The photo-consistency terms' points, from their first photo's current sample points."""
        for term, (a, b), _ in self.consistency:
            term.resample(self.layout.photo_vector(x_full, a), self.layout.photo_vector(x_full, b))

    def camera_for(self, x_full: np.ndarray, p: int = 0):
        return self.objectives[p].camera_for(self.layout.photo_vector(x_full, p))

    # ------------------------------------------------------------ energies
    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Energies ``(P,)`` of free-parameter vectors ``X`` ``(P, n_free)``."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        return self.energy_full(self.layout.to_full(X))

    def _prior(self, X: np.ndarray) -> np.ndarray:
        lay = self.layout
        ns, nc = lay.n_shape, lay.n_colour
        e = X[:, :ns] ** 2 @ self.shape_prior + X[:, ns:ns + nc] ** 2 @ self.colour_prior
        if lay.n_expression:
            for p in range(self.n_photos):
                e = e + X[:, lay.expression_slice(p)] ** 2 @ self.expression_prior
        return e

    def energy_full(self, X: np.ndarray, parts: bool = False):
        """Energies of combined full vectors ``(P, D)``: one batched call per photo, summed.

        ``parts=True`` also returns ``{"photos": (n_photos, P) data energies (times c_p), "prior": (P,),
        "colour"/"landmarks": (n_photos, P)}``.
        """
        X = np.atleast_2d(np.asarray(X, np.float64))
        self.nfev += X.shape[0]
        prior = self._prior(X)
        total = prior.copy()
        per_photo, colour, marks = [], [], []
        for p, obj in enumerate(self.objectives):
            e, terms = obj.energy_full(self.layout.photo_vector(X, p), parts=True)
            e = self.photo_weights[p] * e
            total = total + e
            per_photo.append(e)
            colour.append(np.asarray(terms["colour"], np.float64))
            marks.append(np.asarray(terms["landmarks"], np.float64))
        consistency = []
        for i, (term, (a, b), _) in enumerate(self.consistency):
            c = self.consistency_weight(i)
            ec = term.energy_full(self.layout.photo_vector(X, a), self.layout.photo_vector(X, b)) if c else 0.0
            consistency.append(np.broadcast_to(c * np.asarray(ec, np.float64), total.shape))
            total = total + consistency[-1]
        total = np.where(np.isfinite(total), total, np.inf)
        if parts:
            return total, {"photos": np.array(per_photo), "prior": prior, "colour": np.array(colour),
                           "landmarks": np.array(marks),
                           "consistency": np.array(consistency).reshape(len(consistency), len(total))}
        return total

    def energy_and_gradient(self, x_full: np.ndarray, points=None):
        """``E`` and ``dE/dx`` (combined full vector) for one ``x_full``.

        ``points``: None (every sample point of every photo), indices into the pooled points of
        all photos (photo 1's first), or a list with one index array per photo.
        """
        x = np.asarray(x_full, np.float64)
        lay = self.layout
        ns, nc = lay.n_shape, lay.n_colour
        per_photo = self._split_points(points)
        grad = np.zeros(lay.size)
        e = 0.0
        for p, obj in enumerate(self.objectives):
            idx = per_photo[p]
            if idx is not None and len(idx) == 0:
                raise ValueError(f"photo {p + 1} has no sample point in this batch")
            ep, gp = obj.energy_and_gradient(lay.photo_vector(x, p), idx)
            e += self.photo_weights[p] * ep
            grad[lay.photo_index[p]] += self.photo_weights[p] * gp
        for i, (term, (a, b), _) in enumerate(self.consistency):
            c = self.consistency_weight(i)
            if c == 0.0 or term.M == 0:
                continue
            pts = None
            if points is not None and per_photo[a] is not None:   # a batch: as many of its points as photo a's
                pts = term.rng.choice(term.M, size=min(term.M, len(per_photo[a])), replace=False)
            ec, gs, ga, gb = term.energy_and_gradient(lay.photo_vector(x, a), lay.photo_vector(x, b), pts)
            e += c * ec
            ia, ib = lay.photo_index[a], lay.photo_index[b]
            ra, rb = self.objectives[a].layout.rho0, self.objectives[b].layout.rho0
            grad[ia[:term.ns]] += c * gs
            grad[ia[ra:ra + N_RHO]] += c * ga
            grad[ib[rb:rb + N_RHO]] += c * gb
        e += float(x[:ns] ** 2 @ self.shape_prior + x[ns:ns + nc] ** 2 @ self.colour_prior)
        grad[:ns] += 2 * self.shape_prior * x[:ns]
        grad[ns:ns + nc] += 2 * self.colour_prior * x[ns:ns + nc]
        if lay.n_expression:
            for p in range(self.n_photos):
                s = lay.expression_slice(p)
                e += float(x[s] ** 2 @ self.expression_prior)
                grad[s] += 2 * self.expression_prior * x[s]
        return e, grad

    # ------------------------------------------------------------ local quadratic models (nats)
    def prior_precision(self) -> np.ndarray:
        """The priors' curvature in nats per entry of the combined vector (diagonal; 0 off the
        coefficients): ``2 w / λ`` of each identity, colour and expression coefficient."""
        lay = self.layout
        out = np.zeros(lay.size)
        out[:lay.n_shape] = 2 * self.shape_prior / self.unit
        out[lay.n_shape:lay.n_shape + lay.n_colour] = 2 * self.colour_prior / self.unit
        for p in range(self.n_photos if lay.n_expression else 0):
            out[lay.expression_slice(p)] = 2 * self.expression_prior / self.unit
        return out

    def photo_nats(self, X: np.ndarray, p: int) -> np.ndarray:
        """Photo ``p``'s negative log-likelihood in nats at combined full vectors ``X`` ``(P, D)``:
        its colour term over its noise ``λ_p``, its landmarks, focal prior and expression prior
        (the shared priors not; one batched call)."""
        lay = self.layout
        X = np.atleast_2d(np.asarray(X, np.float64))
        e = self.objectives[p].energy_full(lay.photo_vector(X, p)) * self.photo_weights[p] / self.unit
        if lay.n_expression:
            s = lay.expression_slice(p)
            e = e + X[:, s] ** 2 @ self.expression_prior / self.unit
        return e

    def shared_prior_nats(self, X: np.ndarray) -> np.ndarray:
        """The identity and colour priors in nats at combined full vectors ``X`` ``(P, D)``."""
        lay = self.layout
        X = np.atleast_2d(np.asarray(X, np.float64))
        ns, nc = lay.n_shape, lay.n_colour
        return (X[:, :ns] ** 2 @ self.shape_prior + X[:, ns:ns + nc] ** 2 @ self.colour_prior) / self.unit

    def photo_quadratic(self, x_full: np.ndarray, p: int, colour_scale: float = 1.0):
        """Photo ``p``'s negative log-likelihood in nats around ``x_full`` — its colour term in its own
        noise units (``E_I / λ_p``), its landmarks, its focal prior and its expression prior — as a
        Gauss–Newton quadratic: ``(index, g, H)`` over the combined free entries it depends on
        (``index``), ``g`` the exact gradient, ``H`` the Gauss–Newton Hessian (the landmarks' with
        their IRLS weights). The shared identity and colour priors are not in it. ``colour_scale``
        multiplies the colour term (another estimate of its noise: ``λ_p / λ'_p``). A shared expression
        (photos of one moment) is in it with its prior, as a photo's own is.
        """
        lay, obj = self.layout, self.objectives[p]
        idx = lay.photo_index[p]
        xp = np.asarray(x_full, np.float64)[idx]
        cols = np.flatnonzero(lay.free[idx])
        lam_p = self.unit / self.photo_weights[p]
        res, valid, J = colour_jacobian(obj, xp, cols)
        scale = 2.0 * colour_scale / (lam_p * obj.K)    # d²/dx² of Σ|r|² / (K λ_p), Gauss–Newton
        Jf = J.reshape(-1, len(cols))
        g = scale * ((res * valid).reshape(-1) @ Jf)
        H = scale * (Jf.T @ Jf)
        if obj.landmarks2d is not None and obj.landmark_weight > 0:
            d, Jl = landmark_jacobian(obj, xp, cols)
            q = np.sum(d * d, 1) * obj.lm_inv_s2
            nu = obj.lm_nu
            # dρ/dq of ρ(q) = q/2 (Gaussian) or (ν+2)/2 log(1 + q/ν), times dq/d(d²), in nats
            w = 2.0 * obj.lm_inv_s2 * (0.5 * (nu + 2) / (nu + q) if nu > 0 else 0.5) * obj.landmark_weight / lam_p
            Jw = (Jl * np.sqrt(w)[:, None, None]).reshape(-1, len(cols))
            g += (d * w[:, None]).reshape(-1) @ Jl.reshape(-1, len(cols))
            H += Jw.T @ Jw
        j = obj.layout.rho0 + RHO["log_focal"]
        if obj.focal_prior is not None and lay.free[idx[j]]:
            mu, sd, wf = obj.focal_prior
            i = int(np.searchsorted(cols, j))
            g[i] += wf / lam_p * (np.log(obj.f0) + xp[j] - mu) / sd ** 2
            H[i, i] += wf / lam_p / sd ** 2
        if lay.n_expression or lay.shared_expression:   # this photo's (or the shared) expression prior
            prec = self.prior_precision()[idx[cols]]
            where = (lay.expression_slice(p) if lay.n_expression
                     else slice(lay.n_identity, lay.n_shape))
            own = np.isin(idx[cols], np.arange(lay.size)[where])
            g[own] += prec[own] * xp[cols[own]]
            H[own, own] += prec[own]
        return idx[cols], g, H

    def _split_points(self, points):
        if points is None:
            return [None] * self.n_photos
        if isinstance(points, (list, tuple)):
            if len(points) != self.n_photos:
                raise ValueError(f"points: one index array per photo ({self.n_photos}), got {len(points)}")
            return [np.asarray(q, np.int64) for q in points]
        idx = np.asarray(points, np.int64)
        out, start = [], 0
        for obj in self.objectives:
            sel = idx[(idx >= start) & (idx < start + obj.K)] - start
            out.append(sel)
            start += obj.K
        return out
