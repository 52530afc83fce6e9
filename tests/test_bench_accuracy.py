"""The accuracy bench's bookkeeping over seeds and against an earlier run (engine.bench.accuracy).

The fits are the bench's business; these check the figures it derives from their records: the
mean over seeds with its standard error, the worst photo over every seed, and the paired
per-photo difference against an earlier run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.bench import accuracy


def _record(photo, seed, fit_mm, mean_mm=2.0, condition="frontal", source="detected", method="ga", set_="xpop"):
    return {"set": set_, "photo": photo, "condition": condition, "source": source, "method": method,
            "seed": seed, "fit_mm": fit_mm, "mean_face_mm": mean_mm, "ratio": fit_mm / mean_mm, "seconds": 1.0}


def test_seeds_parse_ranges_lists_and_mixes():
    assert accuracy.parse_seeds("1-6") == [1, 2, 3, 4, 5, 6]
    assert accuracy.parse_seeds("1,3,5") == [1, 3, 5]
    assert accuracy.parse_seeds("2-3, 7, 3") == [2, 3, 7]          # each once, in order
    for bad in ("a", "3-1", "1-", ""):
        with pytest.raises(ValueError, match="bad seeds"):
            accuracy.parse_seeds(bad)


def test_summary_over_seeds_gives_the_seed_means_spread_and_the_worst_photo_with_its_seed():
    fits = {("a", 1): 1.0, ("b", 1): 1.4, ("a", 2): 1.2, ("b", 2): 2.2, ("a", 3): 0.8, ("b", 3): 1.6}
    records = [_record(p, s, v) for (p, s), v in fits.items()]
    records.append({"set": "xpop", "photo": "c", "condition": "frontal", "source": "detected", "method": "ga",
                    "seed": 1, "error": "no face detected"})                 # a failed fit is not averaged
    (row,) = accuracy.summarise(records)
    seed_means = np.array([1.2, 1.7, 1.2])
    assert row["n"] == 6 and row["seeds"] == 3
    assert row["fit_mm"] == pytest.approx(np.mean(list(fits.values())))
    assert row["fit_mm_se"] == pytest.approx(seed_means.std(ddof=1) / np.sqrt(3))
    assert row["ratio"] == pytest.approx(row["fit_mm"] / 2.0)
    assert (row["worst_photo"], row["worst_seed"], row["worst_ratio"]) == ("b", 2, pytest.approx(1.1))
    table = accuracy.markdown([row])
    assert "6 (3)" in table and f"± {row['fit_mm_se']:.3f}" in table and "b (1.100, 2)" in table


def test_one_seed_has_no_standard_error():
    (row,) = accuracy.summarise([_record("a", 1, 1.0), _record("b", 1, 1.2)])
    assert row["seeds"] == 1 and row["fit_mm_se"] is None
    assert "±" not in accuracy.markdown([row])


def test_comparison_pairs_photo_and_seed_and_averages_each_photo_over_its_seeds():
    before = [_record(p, s, 1.0) for p in "abc" for s in (1, 2)]
    after = [_record("a", 1, 0.8), _record("a", 2, 1.0),        # a: −0.1 on average
             _record("b", 1, 1.3), _record("b", 2, 1.1),        # b: +0.2
             _record("c", 1, 0.7), _record("c", 2, 0.9),        # c: −0.2
             _record("a", 3, 5.0),                              # seed 3 has no partner
             _record("a", 1, 9.0, source="given")]              # nor another landmark source
    (row,) = accuracy.compare(after, before)
    d = np.array([-0.1, 0.2, -0.2])
    assert (row["photos"], row["fits"], row["better"], row["se_over"]) == (3, 6, 2, "photos")
    assert row["diff_mm"] == pytest.approx(d.mean())
    assert row["diff_mm_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert "2 of 3" in accuracy.compare_markdown([row])


def test_comparison_of_one_photo_takes_its_spread_over_the_seeds():
    before = [_record("james_left", s, 1.1, set_="james", condition="left") for s in (1, 2, 3)]
    after = [_record("james_left", s, v, set_="james", condition="left") for s, v in ((1, 1.0), (2, 1.1), (3, 0.9))]
    (row,) = accuracy.compare(after, before)
    assert row["photos"] == 1 and row["se_over"] == "seeds"
    assert row["diff_mm"] == pytest.approx(-0.1)
    assert row["diff_mm_se"] == pytest.approx(np.std([-0.1, 0.0, -0.2], ddof=1) / np.sqrt(3))


def test_command_line_rejects_bad_seeds_and_a_file_that_is_not_its_output(tmp_path, capsys):
    with pytest.raises(SystemExit):
        accuracy.main(["--seeds", "5-1"])
    assert "runs backwards" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit):
        accuracy.main(["--compare", str(other)])
    assert "not an output of this bench" in capsys.readouterr().err


def test_bench_method_names_map_to_the_engines_with_their_settings_under_the_users():
    from engine.bench._methods import METHODS, engine_method
    from engine.fitting import FitOptions

    assert set(METHODS) >= {"ga", "sgd", "ga-paper", "sgd-plain"}
    assert engine_method("sgd", {"iterations": 10}) == ("sgd", {"iterations": 10})
    method, opts = engine_method("sgd-plain", {"sgd": {"step_safety": 0.25}, "iterations": 10})
    assert method == "sgd" and opts == {"sgd": {"metric": None, "step_safety": 0.25}, "iterations": 10}
    assert FitOptions.from_dict(opts).sgd_settings()["metric"] is None
    method, opts = engine_method("ga-paper", {"ga": {"c_max": "generation"}})
    assert method == "ga" and opts["ga"] == {"strategy": "paper", "c_max": "generation", "coarse_points": None}
    FitOptions.from_dict(opts)      # every key a real option


def test_the_identity_table_counts_each_role_and_pairs_a_stranger_with_the_fit_without_it():
    """``--identity``'s rows: per set and role the doubtful and left-out photos, D / E0 over its cut and
    over its strong threshold; a stranger fit's first-photo error beside the same seed's fit without
    the stranger (all of them, and those where the stranger was kept)."""
    from engine.bench._identity import identity_markdown, identity_rows

    def photo(decision, ratio, stranger=False):
        return {"name": "p", "stranger": stranger, "decision": decision, "ratio": ratio, "cut": 1.0, "strong": 1.6}

    def fit(kind, name, seed, photos, fit_mm):
        return {"kind": kind, "group": "dev", "photo": name, "source": "detected", "method": "ga", "seed": seed,
                "photos": photos, "fit_mm": fit_mm}

    records = [fit("same", "a+b", 1, [photo("same", 0.4), photo("doubtful", 1.02)], 0.50),
               fit("same", "a+b", 2, [photo("same", 0.5), photo("same", 0.6)], 0.48),
               fit("stranger", "a+b+c", 1, [photo("same", 0.7), photo("same", 0.5), photo("doubtful", 1.3, True)],
                   0.70),
               fit("stranger", "a+b+c", 2, [photo("same", 0.4), photo("same", 0.3), photo("left_out", 2.4, True)],
                   0.48),
               {"kind": "same", "group": "dev", "photo": "d+e", "seed": 1, "error": "no face detected"}]
    same, beside, stranger = identity_rows(records)
    assert (same["role"], same["photos"], same["fits"], same["seeds"]) == ("same person", 4, 2, 2)
    assert (same["doubtful"], same["left_out"]) == (1, 0) and same["to_cut_max"] == pytest.approx(1.02)
    assert (beside["photos"], beside["doubtful"], beside["left_out"]) == (4, 0, 0)
    assert (stranger["photos"], stranger["doubtful"], stranger["left_out"]) == (2, 1, 1)
    assert stranger["to_cut_min"] == pytest.approx(1.3) and stranger["to_strong_max"] == pytest.approx(1.5)
    assert stranger["error_change_mm"] == pytest.approx(0.10)
    assert stranger["error_change_kept_mm"] == pytest.approx(0.20)
    assert "+0.100 / +0.200" in identity_markdown([same, beside, stranger])
