"""An expression space for a morphable model, from the ICT-FaceKit expression shapes.

ICT-FaceKit (``../shared/models/ict-facekit``, MIT) has 53 ARKit-style blendshapes ``Eⱼ`` on its
neutral face (cm; weights in [0, 1]). They are carried to a model's vertices in two ways:

* **correspondence** (the NICP model): its vertices *are* template vertices — the ICT face area with
  the eye openings filled, cropped (:mod:`engine.registration._nricp`) — so each model vertex takes
  its template vertex's displacement. The eye-fill vertices have no ICT counterpart; their
  displacements are the harmonic interpolation (Laplace equation on the template mesh) of the
  lid rim's. The crop's vertex map is recorded by the registration at build time, and recovered
  from the triangles for a model file built before that (:func:`recover_template_ids`).
* **surface** (any other model, e.g. the resampled one): the model mean is aligned to the template
  (similarity from the 68 landmarks, refined by trimmed similarity ICP) and every model vertex takes
  the barycentric interpolation of the displacements at its closest template surface point.

The displacements are rotated and scaled into the model frame (``Rᵀ d / s`` of the similarity
model → template). The basis is then the **PCA of the transferred shapes under a prior over
blendshape weights** (:func:`sample_ict_weights`: sparse, mostly symmetric activations, ``mouthClose``
only with ``jawOpen``, gaze left out), centred on that prior's mean expression: coefficients in σ
units with a N(0, 1) prior and ±3 bounds like identity, the components orthogonal, ``e = 0`` the
model's own mean expression (which for the scans' model has the mouth open), so negative
coefficients along the jaw component close the mouth. ``docs/model.md`` ("Expressions") has the
figures behind the choices.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.sparse.linalg import spsolve

from engine._paths import shared_dir
from engine.metrics import SurfaceQuery, umeyama

from ._format import MorphableModel

#: default number of expression components: 98.9 % of the prior's variance on the NICP model (docs/model.md)
DEFAULT_COMPONENTS = 20
#: gaze shapes are left out: they move the lids a little with the (absent) eyeballs, no landmark sees them
EXCLUDED = ("eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
            "eyeLookUp_L", "eyeLookUp_R")
#: probability that a shape (or an L/R pair) is active in a sampled expression
ACTIVE_PROBABILITY = 0.15
#: jawOpen is active more often: speech and smiles open the jaw; 153 of 180 scans have the mouth open
JAW_OPEN_PROBABILITY = 0.4
#: probability that an L/R pair is symmetric (one weight for both sides), else each side on its own
SYMMETRIC_PROBABILITY = 0.75
#: probability of mouthClose (lips together with the jaw open; a corrective, never without jawOpen)
MOUTH_CLOSE_PROBABILITY = 0.3
#: samples of the weight prior; its covariance is what the PCA needs (error of σ about 1 %)
N_SAMPLES = 20000
SEED = 0


def _ict_path(folder: str | Path | None) -> Path:
    folder = Path(folder) if folder is not None else shared_dir() / "models" / "ict-facekit"
    path = folder / "ict_face_light.npz"
    if not path.exists():
        raise FileNotFoundError(f"ICT-FaceKit arrays not found at {path}")
    return path


def ict_expression_template(folder: str | Path | None = None, area: str = "full"):
    """The NICP template (:func:`engine.registration.ict_template`) with the 53 ICT expression
    shapes on its vertices (mm), eye-fill vertices harmonically interpolated.

    Returns
    -------
    vertices (Nt, 3), triangles (Ft, 3), landmarks (68,), shapes (53, Nt, 3) float64 mm, names (53,) str,
    n_ict: the first ``n_ict`` template vertices are ICT vertices, the rest fill the eye openings
    """
    from engine.registration import graph_laplacian, ict_template

    vertices, triangles, landmarks = ict_template(_ict_path(folder).parent, area)
    with np.load(_ict_path(folder), allow_pickle=False) as data:
        names = [str(x) for x in data["expression_names"]]
        n_ict = int(data["face_area_count"]) if area == "full" else int(data["narrow_face_count"])
        modes = data["expression_modes"][:, :n_ict].astype(np.float64) * 10.0  # cm -> mm
    n = len(vertices)
    shapes = np.zeros((len(names), n, 3))
    shapes[:, :n_ict] = modes
    if n > n_ict:  # Laplace equation on the fill: L_uu x_u = -L_uk x_k for every shape and axis
        lap = graph_laplacian(triangles, n).tocsc()
        unknown = np.arange(n_ict, n)
        known = np.arange(n_ict)
        rhs = -(lap[unknown][:, known] @ modes.transpose(1, 0, 2).reshape(n_ict, -1))
        solved = spsolve(lap[unknown][:, unknown].tocsc(), rhs)
        shapes[:, n_ict:] = np.asarray(solved).reshape(len(unknown), len(names), 3).transpose(1, 0, 2)
    return vertices, triangles, landmarks, shapes, names, n_ict


def recover_template_ids(model: MorphableModel, template_vertices: np.ndarray,
                         template_triangles: np.ndarray, template_landmarks: np.ndarray) -> np.ndarray:
    """The template vertex of every vertex of an NICP model, from the triangles alone.

    The NICP crop keeps template triangles in order and renumbers the kept vertices in order, so a
    model triangle ``(a, b, c)`` is a template triangle ``(m[a], m[b], m[c])`` with the same corner
    order. From a seed triangle at the nose tip (candidates: template triangles near it after a
    landmark similarity), the map is propagated across shared edges; it is accepted only if every
    triangle maps consistently, the map is one-to-one and both the vertex and the triangle maps
    increase (the crop's order), which a wrong seed does not give.

    Raises
    ------
    ValueError
        No seed gives a consistent map: the model is not an NICP crop of this template.
    """
    tm = np.asarray(model.triangles, np.int64)
    tt = np.asarray(template_triangles, np.int64)
    tedge = {}
    for t, tri in enumerate(tt.tolist()):
        for p in range(3):
            tedge[(tri[p], tri[(p + 1) % 3])] = (t, p)
    medge = {}
    mtris = tm.tolist()
    for t, tri in enumerate(mtris):
        for p in range(3):
            medge[(tri[p], tri[(p + 1) % 3])] = (t, p)
    ttris = tt.tolist()
    trusted = np.arange(27, 68)  # nose, eyes, mouth agree within 2-3 mm; jaw and brows do not
    s, r, t = umeyama(model.shape_mean[model.landmarks[trusted]].astype(np.float64),
                      template_vertices[template_landmarks[trusted]])
    aligned = s * model.shape_mean.astype(np.float64) @ r.T + t
    seed = int(np.flatnonzero(np.any(tm == model.landmarks[30], axis=1))[0])
    centroids = template_vertices[tt].mean(1)
    dist = np.linalg.norm(centroids - aligned[tm[seed]].mean(0), axis=1)
    n_m, n_t = model.n_vertices, len(template_vertices)
    for k0 in np.argsort(dist)[:64].tolist():
        ids = _propagate(seed, k0, mtris, ttris, medge, tedge, n_m, n_t)
        if ids is not None:
            return ids
    raise ValueError("the model's triangles are not an in-order crop of the NICP template "
                     "(was it built with --method nricp from this ICT-FaceKit folder?)")


def _propagate(seed, k0, mtris, ttris, medge, tedge, n_m, n_t):
    mp = [-1] * n_m
    inv = [-1] * n_t
    tmap = [-1] * len(mtris)

    def assign(mv, tv):
        if mp[mv] == -1:
            if inv[tv] != -1:
                return False
            mp[mv], inv[tv] = tv, mv
            return True
        return mp[mv] == tv

    tmap[seed] = k0
    if not all(assign(a, b) for a, b in zip(mtris[seed], ttris[k0])):
        return None
    queue = [seed]
    while queue:
        j = queue.pop()
        tri = mtris[j]
        for p in range(3):
            a, b = tri[p], tri[(p + 1) % 3]
            across = medge.get((b, a))
            if across is None:
                continue  # the model's border
            j2, p2 = across
            hit = tedge.get((mp[b], mp[a]))
            if hit is None:
                return None
            k2, q2 = hit
            if tmap[j2] != -1:
                if tmap[j2] != k2:
                    return None
                continue
            tmap[j2] = k2
            if not assign(mtris[j2][(p2 + 2) % 3], ttris[k2][(q2 + 2) % 3]):
                return None
            queue.append(j2)
    ids = np.array(mp)
    tri_ids = np.array(tmap)
    if np.any(ids < 0) or np.any(tri_ids < 0) or np.any(np.diff(ids) <= 0) or np.any(np.diff(tri_ids) <= 0):
        return None
    return ids


def _similarity_icp(source, template_vertices, template_triangles, source_lm, target_lm, iterations=40,
                    tolerance=1e-4):
    """Similarity ``target ≈ s R source + t``: landmarks, then trimmed ICP on the template surface
    (until the trimmed mean distance improves by less than ``tolerance`` mm; ICP creeps, 5 rounds
    left 0.36 mm on a mesh that is the template itself)."""
    s, r, t = umeyama(source_lm, target_lm)
    query = SurfaceQuery(template_vertices, template_triangles)
    previous = np.inf
    for _ in range(iterations):
        y = s * source @ r.T + t
        closest, dist, _, _ = query.query(y)
        keep = dist <= np.quantile(dist, 0.9)  # the worst 10 %: beyond the template or in the mouth
        s, r, t = umeyama(source[keep], closest[keep])
        current = float(dist[keep].mean())
        if previous - current < tolerance:
            break
        previous = current
    return s, r, t, query


def transfer_ict_shapes(model: MorphableModel, folder: str | Path | None = None,
                        template_ids: np.ndarray | None = None, method: str | None = None):
    """The 53 ICT expression shapes as displacements of ``model``'s vertices, in its frame (mm).

    Parameters
    ----------
    model : MorphableModel
    folder : path, optional
        ICT-FaceKit folder (default ``<shared>/models/ict-facekit``).
    template_ids : (N,) int array, optional
        NICP models: the template vertex of every model vertex (recovered when not given).
    method : {"correspondence", "surface"}, optional
        Default: ``"correspondence"`` for a model whose provenance says ``method: nricp``, else
        ``"surface"``.

    Returns
    -------
    shapes (53, N, 3) float64, names (53,) list, info dict (method, alignment, timings)
    """
    prov = model.provenance
    area = (prov.get("parameters") or {}).get("area", "full") if prov.get("method") == "nricp" else "full"
    tv, tt, tl, tshapes, names, n_ict = ict_expression_template(folder, area)
    if method is None:
        method = "correspondence" if prov.get("method") == "nricp" else "surface"
    mean = model.shape_mean.astype(np.float64)
    info: dict = {"method": method}
    if method == "correspondence":
        if template_ids is None:
            template_ids = recover_template_ids(model, tv, tt, tl)
            info["template_ids"] = "recovered from the triangles"
        else:
            info["template_ids"] = "recorded by the registration"
        template_ids = np.asarray(template_ids, np.int64)
        if template_ids.shape != (model.n_vertices,) or template_ids.min() < 0 or template_ids.max() >= len(tv):
            raise ValueError(f"template_ids must be {model.n_vertices} ids into the {len(tv)}-vertex template")
        s, r, t = umeyama(mean, tv[template_ids])
        shapes = tshapes[:, template_ids]
        info["eye_fill_vertices"] = int(np.sum(template_ids >= n_ict))
    elif method == "surface":
        s, r, t, query = _similarity_icp(mean, tv, tt, mean[model.landmarks], tv[tl])
        closest, dist, tri, bary = query.query(s * mean @ r.T + t)
        shapes = np.einsum("mk,ekmc->emc", bary, tshapes[:, tt[tri]].transpose(0, 2, 1, 3))
        info["closest_distance_mm"] = {"median": round(float(np.median(dist)), 3),
                                       "p90": round(float(np.quantile(dist, 0.9)), 3),
                                       "max": round(float(dist.max()), 3)}
    else:
        raise ValueError(f"method must be 'correspondence' or 'surface', got {method!r}")
    info["similarity_scale"] = round(float(s), 5)
    shapes = shapes @ r / s  # template-frame displacement d -> model frame Rᵀ d / s (row vectors: d R)
    return shapes, names, info


def sample_ict_weights(names, n: int = N_SAMPLES, rng=SEED) -> np.ndarray:
    """Blendshape weights ``(n, len(names))`` in [0, 1] from a plausible prior over expressions.

    Each shape (an L/R pair counted once) is active with probability :data:`ACTIVE_PROBABILITY`
    (``jawOpen``: :data:`JAW_OPEN_PROBABILITY`) with a weight uniform in [0, 1]; an L/R pair is
    symmetric (one weight for both sides) with probability :data:`SYMMETRIC_PROBABILITY`, else its
    two sides are independent shapes; ``jawLeft``/``jawRight``
    and ``mouthLeft``/``mouthRight`` exclude each other; ``mouthClose`` comes only with ``jawOpen``
    (weight ≤ jawOpen's, probability :data:`MOUTH_CLOSE_PROBABILITY`); gaze (:data:`EXCLUDED`) is 0.
    """
    rng = np.random.default_rng(rng)
    names = list(names)
    index = {nm: i for i, nm in enumerate(names)}
    w = np.zeros((n, len(names)))
    done = set(EXCLUDED) | {"mouthClose"}

    def uniform_active(p):
        return rng.uniform(0, 1, n) * (rng.uniform(0, 1, n) < p)

    for name in names:
        if name in done:
            continue
        if name.endswith("_L") and name[:-2] + "_R" in index:
            right = name[:-2] + "_R"
            shared = uniform_active(ACTIVE_PROBABILITY)
            symmetric = rng.uniform(0, 1, n) < SYMMETRIC_PROBABILITY
            w[:, index[name]] = np.where(symmetric, shared, uniform_active(ACTIVE_PROBABILITY))
            w[:, index[right]] = np.where(symmetric, shared, uniform_active(ACTIVE_PROBABILITY))
            done |= {name, right}
        elif name in ("jawLeft", "mouthLeft"):
            other = name.replace("Left", "Right")
            side = rng.uniform(0, 1, n) < 0.5
            value = uniform_active(ACTIVE_PROBABILITY)
            w[:, index[name]] = np.where(side, value, 0.0)
            w[:, index[other]] = np.where(side, 0.0, value)
            done |= {name, other}
        elif name not in ("jawRight", "mouthRight") and not name.endswith("_R"):
            p = JAW_OPEN_PROBABILITY if name == "jawOpen" else ACTIVE_PROBABILITY
            w[:, index[name]] = uniform_active(p)
            done.add(name)
    if "mouthClose" in index and "jawOpen" in index:
        w[:, index["mouthClose"]] = w[:, index["jawOpen"]] * uniform_active(MOUTH_CLOSE_PROBABILITY)
    return w


def expression_pca(shapes: np.ndarray, weights: np.ndarray, n_components: int = DEFAULT_COMPONENTS):
    """PCA of the displacements ``(w − w̄) E`` for weights ``w`` drawn from the prior.

    Computed exactly from the weights' covariance ``C = V Λ Vᵀ``: the displacement covariance is
    ``GᵀG`` with ``G = Λ^½ Vᵀ E``, so the SVD ``G = U S Wᵀ`` gives the basis (rows of ``Wᵀ``) and σ (``S``).

    Returns
    -------
    basis (k, N, 3), std (k,), ict_weights (k, 53): the blendshape weights of +1σ of each component
    (relative to the prior's mean), explained (k,): cumulative fraction of the prior's variance
    """
    e, n, _ = shapes.shape
    flat = shapes.reshape(e, -1)
    cov = np.cov(weights, rowvar=False)
    lam, v = np.linalg.eigh(cov)
    lam = np.clip(lam, 0.0, None)
    g = (np.sqrt(lam)[:, None] * v.T) @ flat
    u, sing, wt = np.linalg.svd(g, full_matrices=False)
    k = int(min(n_components, np.sum(sing > 1e-6 * sing[0])))
    if k < 1:
        raise ValueError("the expression shapes have no variance under the prior")
    ict_weights = (v * np.sqrt(lam)) @ u[:, :k]  # (53, k): weights of +1σ along each component
    # a deterministic sign: the larger-magnitude end of each component's ICT weights is positive
    flip = np.sign(ict_weights[np.argmax(np.abs(ict_weights), axis=0), np.arange(k)])
    flip = np.where(flip == 0, 1.0, flip)
    basis = (wt[:k] * flip[:, None]).reshape(k, n, 3)
    explained = np.cumsum(sing ** 2)[:k] / np.sum(sing ** 2)
    return basis, sing[:k], (ict_weights * flip).T, explained


def component_names(ict_weights: np.ndarray, names) -> list[str]:
    """``pc01_jawOpen``-style names: the component's index and its largest ICT blendshape weight."""
    out = []
    for k, row in enumerate(ict_weights):
        top = names[int(np.argmax(np.abs(row)))]
        out.append(f"pc{k + 1:02d}_{top}")
    return out


def add_ict_expressions(model: MorphableModel, folder: str | Path | None = None, *,
                        n_components: int = DEFAULT_COMPONENTS, template_ids: np.ndarray | None = None,
                        method: str | None = None) -> MorphableModel:
    """A copy of ``model`` with the ICT-FaceKit expression space (its identity arrays unchanged).

    Parameters
    ----------
    model : MorphableModel
    folder : path, optional
        ICT-FaceKit folder (default ``<shared>/models/ict-facekit``).
    n_components : int
        Expression components to keep (the GA optimises every one: keep it modest).
    template_ids, method
        As :func:`transfer_ict_shapes`.
    """
    if n_components < 1:
        raise ValueError(f"n_components must be at least 1, got {n_components}")
    start = time.perf_counter()
    shapes, names, info = transfer_ict_shapes(model, folder, template_ids=template_ids, method=method)
    weights = sample_ict_weights(names)
    basis, std, ict_weights, explained = expression_pca(shapes, weights, n_components)
    labels = component_names(ict_weights, names)
    prov = dict(model.provenance)
    prov["expressions"] = {
        "source": "ICT-FaceKit 53 expression shapes (MIT, Copyright (c) 2020 USC Institute for Creative "
                  "Technologies), " + str(_ict_path(folder)),
        "transfer": info,
        "basis": "PCA of the transferred shapes under a blendshape-weight prior, centred on its mean; "
                 "coefficients in sigma units, N(0, 1), bounds [-3, 3]; 0 = the model's mean expression",
        "prior": {"active_probability": ACTIVE_PROBABILITY, "jaw_open_probability": JAW_OPEN_PROBABILITY,
                  "symmetric_probability": SYMMETRIC_PROBABILITY,
                  "mouth_close_probability": MOUTH_CLOSE_PROBABILITY, "excluded": list(EXCLUDED),
                  "samples": N_SAMPLES, "seed": SEED, "mean_weights": dict(zip(names, np.round(
                      weights.mean(0), 4).tolist()))},
        "components": len(labels),
        "variance_explained": [round(float(x), 4) for x in explained],
        "ict_names": names,
        "ict_weights_per_sigma": np.round(ict_weights, 4).tolist(),
        "seconds": round(time.perf_counter() - start, 2),
    }
    return model.with_expressions(basis, std, labels, provenance=prov)


def neutralise_scans(model: MorphableModel, shapes: np.ndarray, folder: str | Path | None = None, *,
                     template_ids: np.ndarray | None = None, n_expression: int = DEFAULT_COMPONENTS):
    """The scans ``shapes (n, N, 3)`` (after Procrustes, in ``model``'s frame) with their expressions removed.

    ``model`` is the model of the scans as they are; its expression space (the ICT shapes transferred
    to it, as :func:`add_ict_expressions` makes it) measures every scan's expression
    (:func:`engine.model._neutralise.scan_expressions`), and ``x − d̄ − X e`` is the scan at rest.

    Returns
    -------
    neutral shapes (n, N, 3) float64, and a record for the provenance (coefficients' spread, noise level).
    """
    from ._neutralise import REST_GAP_SD_MM, lip_gaps, scan_expressions

    start = time.perf_counter()
    ict, names, _ = transfer_ict_shapes(model, folder, template_ids=template_ids)
    weights = sample_ict_weights(names)
    basis, std, _, _ = expression_pca(ict, weights, n_expression)
    X = basis * std[:, None, None]
    mean_displacement = np.tensordot(weights.mean(0), ict, axes=1)               # d̄ = w̄ E
    coeffs, record = scan_expressions(shapes, model.landmarks, X, mean_displacement)
    neutral = np.asarray(shapes, np.float64) - mean_displacement - np.tensordot(coeffs, X, axes=1)
    before = lip_gaps(shapes, model.landmarks).mean(-1)
    after = lip_gaps(neutral, model.landmarks).mean(-1)
    record.update({
        "method": "MAP expression per scan (dense isotropic noise, EM on its level) with the lips at rest "
                  f"(rest gap sd {REST_GAP_SD_MM} mm); removed with the prior's mean expression",
        "expression_components": int(len(X)),
        "coefficient_rms": np.round(np.sqrt(np.mean(coeffs ** 2, 0)), 3).tolist(),
        "scan_lip_gap_mm": {"before_median": round(float(np.median(before)), 3),
                            "before_max": round(float(before.max()), 3),
                            "after_median": round(float(np.median(after)), 3),
                            "after_max_abs": round(float(np.abs(after).max()), 3)},
        "removed_rms_mm": round(float(np.sqrt(np.mean((np.asarray(shapes) - neutral) ** 2))), 3),
        "seconds": round(time.perf_counter() - start, 2)})
    return neutral, record


__all__ = ["add_ict_expressions", "neutralise_scans", "transfer_ict_shapes", "ict_expression_template", "recover_template_ids",
           "sample_ict_weights", "expression_pca", "component_names", "DEFAULT_COMPONENTS"]
