"""The identity check's false alarms and detections (``python -m engine.bench.accuracy --identity``).

Same-person sets: james left + right, each ``dev`` face's frontal + turned, each ``xpop`` face's
frontal + turned + expressive. Stranger sets: each of those with another face's frontal photo added
(james with ``xpop`` face i; ``dev`` and ``xpop`` face i with face i + 1 of the same set). Every fit
is the default pipeline (the identity check on); per photo the record keeps the check's account
(``PhotoFit.identity``: the decision, D / E₀, its cut and strong threshold), and per fit the first
photo's 3D error, so that a stranger kept can be paired with the same seed's fit without it.
"""

from __future__ import annotations

import time

import numpy as np

from ._sets import GroundTruth, load_set


def identity_jobs(sets, landmarks, methods, model_path, options, seed, limit=None) -> list[tuple]:
    """``(kind, group, photos, stranger, source, method, model_path, options, seed)`` per fit: ``kind``
    ``same`` or ``stranger``, ``group`` the same-person set's name, ``stranger`` the index of the
    photo of somebody else (None)."""
    groups = []
    if "james" in sets:
        james = load_set("james")
        groups.append(("james", james))
        for other in load_set("xpop", conditions=["frontal"], limit=limit):
            groups.append(("james", james + [other]))
    for name, conditions in (("dev", ("frontal", "turned")), ("xpop", ("frontal", "turned", "expressive"))):
        if name not in sets:
            continue
        by_face: dict[str, dict] = {}
        for ph in load_set(name, limit=None if limit is None else limit + 1):
            by_face.setdefault(ph.face, {})[ph.condition] = ph
        faces = sorted(f for f, d in by_face.items() if all(c in d for c in conditions))
        for i, face in enumerate(faces[:limit] if limit else faces):
            same = [by_face[face][c] for c in conditions]
            groups.append((name, same))
            groups.append((name, same + [by_face[faces[(i + 1) % len(faces)]]["frontal"]]))
    jobs = []
    for group, photos in groups:
        stranger = len(photos) - 1 if len({p.face for p in photos}) > 1 else None
        for src in landmarks:
            for m in methods:
                jobs.append(("same" if stranger is None else "stranger", group, photos, stranger, src, m,
                             model_path, options, seed))
    return jobs


def identity_job(args) -> dict:
    """One fit of :func:`identity_jobs` (a failed fit is a record with ``error``)."""
    try:
        return _identity_fit(*args)
    except Exception as exc:  # reported, not a crash
        kind, group, photos, _, source, method, *_ = args
        return {"kind": kind, "group": group, "photo": "+".join(p.name for p in photos), "source": source,
                "method": method, "seed": args[-1], "error": f"{type(exc).__name__}: {exc}"}


def _identity_fit(kind, group, photos, stranger, source, method, model_path, options, seed) -> dict:
    from engine.fitting import fit
    from engine.io import load_image, read_pts

    from .accuracy import _model, detected_landmarks
    from ._methods import engine_method

    model = _model(model_path)
    images = [load_image(p.image) for p in photos]
    if source == "given":
        lms = [read_pts(p.pts) for p in photos]
    else:
        lms = ["detect" if detected_landmarks(p, im) is not None else None for p, im in zip(photos, images)]
    engine, opts = engine_method(method, options)
    t = time.perf_counter()
    res = fit(images, model, method=engine, landmarks=lms, options=opts, rng=seed)
    seconds = time.perf_counter() - t
    return {"kind": kind, "group": group, "photo": "+".join(p.name for p in photos), "source": source,
            "method": method, "seed": seed, "seconds": seconds, "stranger": stranger,
            "photos": [{"name": p.name, "stranger": i == stranger, **v.identity}
                       for i, (p, v) in enumerate(zip(photos, res.views))],
            "warnings": list(res.warnings), "fit_mm": GroundTruth().error(model, res.vertices, photos[0]).mean}


def identity_rows(records: list[dict]) -> list[dict]:
    """Per same-person set and role (the same person's photos in same-person fits, in stranger fits,
    the strangers): photos, how many were doubtful and left out, D / E₀ over its cut (median, max;
    strangers: min, median) and over its strong threshold (max), and for the stranger fits the first
    photo's 3D error beside the same seed's fit without the stranger."""
    done = [r for r in records if "error" not in r]
    alone = {(r["group"], r["photo"], r["source"], r["method"], r["seed"]): r["fit_mm"]
             for r in done if r["kind"] == "same"}
    rows = []
    for group in dict.fromkeys(r["group"] for r in done):
        for role in ("same person", "same person beside a stranger", "stranger"):
            fits = [r for r in done if r["group"] == group and (r["kind"] == "same") == (role == "same person")]
            photos = [p for r in fits for p in r["photos"] if p["stranger"] == (role == "stranger")]
            if not photos:
                continue
            to_cut = np.array([p["ratio"] / p["cut"] for p in photos])
            to_strong = np.array([p["ratio"] / p["strong"] for p in photos])
            row = {"group": group, "role": role, "fits": len(fits), "photos": len(photos),
                   "seeds": len({r["seed"] for r in fits}),
                   "doubtful": sum(p["decision"] == "doubtful" for p in photos),
                   "left_out": sum(p["decision"] == "left_out" for p in photos),
                   "to_cut_min": float(to_cut.min()), "to_cut_median": float(np.median(to_cut)),
                   "to_cut_max": float(to_cut.max()), "to_strong_max": float(to_strong.max())}
            if role == "stranger":
                pairs = [(r["fit_mm"], alone.get((group, "+".join(r["photo"].split("+")[:-1]), r["source"],
                                                  r["method"], r["seed"]))) for r in fits]
                pairs = [(a, b) for a, b in pairs if b is not None]
                kept = [(a, b) for (a, b), r in zip(pairs, fits) if r["photos"][-1]["decision"] != "left_out"]
                row["error_change_mm"] = float(np.mean([a - b for a, b in pairs])) if pairs else None
                row["error_change_kept_mm"] = float(np.mean([a - b for a, b in kept])) if kept else None
            rows.append(row)
    return rows


def identity_markdown(rows: list[dict]) -> str:
    """The table of :func:`identity_rows`."""
    lines = ["| set | photos | n (fits, seeds) | doubtful (kept) | left out | D/E₀ ÷ cut: min / median / max "
             "| D/E₀ ÷ strong: max | first photo's error with the stranger − without (mm): all / stranger kept |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        change = "–"
        if r.get("error_change_mm") is not None:
            kept = r.get("error_change_kept_mm")
            change = f"{r['error_change_mm']:+.3f} / " + (f"{kept:+.3f}" if kept is not None else "–")
        lines.append(f"| {r['group']} | {r['role']} | {r['photos']} ({r['fits']}, {r['seeds']}) | {r['doubtful']} | "
                     f"{r['left_out']} | {r['to_cut_min']:.2f} / {r['to_cut_median']:.2f} / {r['to_cut_max']:.2f} | "
                     f"{r['to_strong_max']:.2f} | {change} |")
    return "\n".join(lines)
