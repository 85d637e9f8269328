"""afford.evaluate.metrics against hand-computed values on tiny arrays."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.evaluate import metrics as M
from afford.evaluate.metrics import Baseline, BootstrapConfig, evaluate_task, fit_baseline

BOOT = BootstrapConfig(n_resamples=1000, seed=0)


def _point(score_fn, n):
    return {k: float(v[0]) for k, v in score_fn(np.ones((1, n))).items()}


# --------------------------------------------------------------------------- angles


def test_heading_mae_is_on_the_circle_across_the_seam():
    true = np.array([179.0, -179.0, 170.0])
    pred = np.array([-179.0, 179.0, -170.0])  # 2, 2 and 20 degrees off across +-180
    np.testing.assert_allclose(M.angular_error_deg(pred, true), [2, 2, 20])
    p = _point(M._angle_scorer(true, pred), 3)
    assert p["mae_deg"] == pytest.approx(8.0)
    assert p["median_ae_deg"] == pytest.approx(2.0)
    assert p["within_5_deg"] == pytest.approx(2 / 3)
    flipped = _point(M._angle_scorer(np.array([10.0]), np.array([-175.0])), 1)  # 175 off, 5 off the axis
    assert (flipped["mae_deg"], flipped["mae_axis_deg"]) == pytest.approx((175.0, 5.0))
    assert p["within_22p5_deg"] == pytest.approx(1.0)


def test_circular_mean_straddles_the_seam():
    mean, r = M.circular_mean_deg(np.array([170.0, -170.0, 180.0]))
    assert abs(M.angular_error_deg(mean, 180.0)) < 1e-9  # the arithmetic mean would say 60
    assert 0.9 < r <= 1.0
    assert M.circular_mean_deg(np.array([10.0, -10.0]))[0] == pytest.approx(0.0, abs=1e-12)


def test_heading_baseline_is_the_train_circular_mean():
    train = pd.DataFrame({"heading_angle_deg": [170.0, -170.0, 175.0, None]})
    b = fit_baseline(train, "heading_angle")
    assert b.description == "train circular mean" and b.n_train == 3
    assert abs(M.angular_error_deg(b.value, 178.33)) < 0.05


# --------------------------------------------------------------------------- regressions and classes


def test_distance_mae_rmse_median():
    true = np.array([10.0, 20.0, 30.0])
    pred = np.array([12.0, 18.0, 36.0])
    p = _point(M._distance_scorer(true, pred), 3)
    assert p["mae_m"] == pytest.approx(10 / 3)
    assert p["rmse_m"] == pytest.approx(np.sqrt(44 / 3))
    assert p["median_ae_m"] == pytest.approx(2.0)
    assert p["within_5_m"] == pytest.approx(2 / 3)


def test_weighted_median_matches_numpy_and_respects_weights():
    rng = np.random.default_rng(1)
    for n in (1, 4, 7):
        x = np.sort(rng.normal(size=n))
        order = np.arange(n)
        assert M._wmedian(np.ones((1, n)), x, order)[0] == pytest.approx(np.median(x))
    x = np.array([1.0, 2.0, 10.0])
    # weights 1, 0, 1 -> the median of {1, 10}; weights 0, 3, 1 -> 2
    np.testing.assert_allclose(M._wmedian(np.array([[1.0, 0, 1], [0, 3, 1]]), x, np.arange(3)), [5.5, 2.0])


def test_binary_metrics_by_hand():
    y = np.array([0, 0, 0, 1])
    proba = np.array([0.1, 0.2, 0.9, 0.7])  # class 1 at >= 0.5: predicts 0, 0, 1, 1
    p = _point(M._binary_scorer(y, proba, 0.5), 4)
    assert p["accuracy"] == pytest.approx(3 / 4)
    assert p["balanced_accuracy"] == pytest.approx((2 / 3 + 1) / 2)
    assert p["precision"] == pytest.approx(1 / 2)
    assert p["recall"] == pytest.approx(1.0)
    assert p["f1"] == pytest.approx(2 / 3)
    assert p["roc_auc"] == pytest.approx(2 / 3)  # the positive outranks 2 of the 3 negatives


def test_roc_auc_textbook_example_and_ties():
    auc = M._wauc(np.ones((1, 4)), np.array([0.0, 0, 1, 1]), np.array([0.1, 0.4, 0.35, 0.8]))
    assert auc[0] == pytest.approx(0.75)
    assert M._wauc(np.ones((1, 2)), np.array([0.0, 1]), np.array([0.5, 0.5]))[0] == pytest.approx(0.5)
    assert np.isnan(M._wauc(np.ones((1, 2)), np.array([1.0, 1]), np.array([0.2, 0.5]))[0])


def test_majority_baseline_has_balanced_accuracy_one_half():
    train = pd.DataFrame({"wrong_way": pd.array([0, 0, 1, None], dtype="Int8")})
    b = fit_baseline(train, "wrong_way")
    assert (b.value, b.description, b.n_train) == (0.0, "train majority class", 3)
    y = np.tile([0, 1, 1, 0, 1], 8)  # 40 views: no resample misses a class
    res = evaluate_task("wrong_way", y, np.full(40, 0.9), b, boot=BOOT)
    base = res["metrics"]["balanced_accuracy"]["baseline"]
    assert base["value"] == pytest.approx(0.5) and base["ci"] == [0.5, 0.5]
    assert res["metrics"]["roc_auc"]["baseline"]["value"] == pytest.approx(0.5)
    assert res["metrics"]["accuracy"]["baseline"]["value"] == pytest.approx(2 / 5)
    assert res["metrics"]["precision"]["baseline"]["value"] is None  # never predicts 1: undefined, not 0
    assert res["class_balance"] == {"0": 16, "1": 24}
    assert b.class_counts == {"0": 2, "1": 1}
    assert res["class_shift"] == pytest.approx(abs(2 / 3 - 16 / 40), abs=1e-4)  # total variation distance of the shares
    assert res["confusion_matrix"]["model"] == [[0, 16], [0, 24]]
    assert res["confusion_matrix"]["baseline"] == [[16, 0], [24, 0]]


def test_a_resample_that_misses_a_class_leaves_balanced_accuracy_undefined():
    # 30 panoramas of 4 views, wrong way in 3 of them (as rare as on real SF): 5 % of the panorama
    # resamples draw none. Their balanced accuracy is undefined, not the recall of the one class left
    # (that scored the constant baseline 1.0 there, stretched its CI to [0.5, 1.0] and the difference's
    # to [-0.14, 0.33], so a model at 0.80 against 0.5 was "not better").
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(30), 4)
    true = np.zeros(120)
    true[:12] = 1
    proba = np.clip(0.3 * true + rng.uniform(0, 0.6, 120), 0, 1)
    b = Baseline("wrong_way", "binary", 0.0, "train majority class", 100, 0.9, class_counts={"0": 90, "1": 10})
    res = evaluate_task("wrong_way", true, proba, b, groups=groups, boot=BOOT)
    bal = res["metrics"]["balanced_accuracy"]
    assert bal["baseline"]["ci"] == [0.5, 0.5]
    assert bal["difference"]["ci"][0] > 0 and res["beats_baseline"]
    # lanes: a constant scores 1/K in every resample too, with 3 lanes rare
    lanes = Baseline("num_lanes", "ordinal", 2.0, "train median class", 100, 0.5, class_value=2.0)
    y = np.repeat([1.0, 2.0, 3.0], [50, 62, 8])
    res = evaluate_task("num_lanes", y, np.full(120, 2.0), lanes, groups=groups, boot=BOOT)
    assert res["metrics"]["balanced_accuracy"]["baseline"]["ci"] == pytest.approx([1 / 3, 1 / 3])


def test_the_baseline_is_not_cut_at_the_models_threshold():
    # A tuned threshold can be "never 1" (just above 1.0) or 0.0; the majority class stays itself.
    b = Baseline("drivable_heading", "binary", 1.0, "train majority class", 100, 0.9, class_counts={"0": 10, "1": 90})
    true = np.r_[np.ones(90), np.zeros(10)]
    proba = np.r_[np.full(90, 0.9), np.full(10, 0.1)]
    for th in (np.nextafter(1.0, 2.0), 0.0, 0.5):
        res = evaluate_task("drivable_heading", true, proba, b, threshold=th, boot=BOOT)
        assert res["metrics"]["accuracy"]["baseline"]["value"] == pytest.approx(0.9)
        assert res["metrics"]["recall"]["baseline"]["value"] == pytest.approx(1.0)
        assert res["confusion_matrix"]["baseline"] == [[0, 10], [0, 90]]
    zero = Baseline("drivable_heading", "binary", 0.0, "train majority class", 100, 0.9)
    res = evaluate_task("drivable_heading", true, proba, zero, threshold=0.0, boot=BOOT)
    assert res["confusion_matrix"]["baseline"] == [[10, 0], [90, 0]]


def test_a_binary_task_with_one_class_is_not_scoreable(tmp_path):
    # As bike lane on real SF: no view has one, and balanced accuracy would read 1.0 for everyone.
    from afford.evaluate.report import compare_runs

    b = fit_baseline(pd.DataFrame({"bike_lane": pd.array([0, 0, 0], dtype="Int8")}), "bike_lane")
    res = evaluate_task("bike_lane", np.zeros(30), np.full(30, 0.1), b, boot=BOOT)
    assert res["metrics"]["balanced_accuracy"]["model"]["value"] == pytest.approx(1.0)
    assert res["unscoreable"].startswith("every evaluated view is class 0")
    assert "unscoreable" not in evaluate_task("bike_lane", np.tile([0, 1], 15), np.full(30, 0.1), b, boot=BOOT)
    # nothing in metrics.json claims a verdict (b predicts 1, so its balanced accuracy here is 0)
    one = fit_baseline(pd.DataFrame({"bike_lane": pd.array([1, 1, 0], dtype="Int8")}), "bike_lane")
    res1 = evaluate_task("bike_lane", np.zeros(30), np.full(30, 0.1), one, boot=BOOT)
    assert res1["metrics"]["balanced_accuracy"]["baseline"]["value"] == 0.0
    assert not res1["beats_baseline"]
    assert not any(m["beats_baseline"] or m["worse_than_baseline"] for m in res1["metrics"].values())
    metrics = {"run": {"path": "r", "config": {"model": "m"}}, "split": "test", "tasks": {"bike_lane": res}}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert compare_runs([tmp_path]).splitlines()[2].endswith("| n/a (one class) |")


def test_a_model_that_answers_one_value_is_reported_as_collapsed(tmp_path):
    # The paper network on real SF before its BatchNorm statistics were recomputed: 102 +- 0.5 deg
    # for every view. The spread diagnostic must say so, and must not flag a model that varies.
    from afford.evaluate.report import _task_section, compare_runs

    rng = np.random.default_rng(0)
    true = rng.uniform(-120, 120, 60)
    b = fit_baseline(pd.DataFrame({"heading_angle_deg": true}), "heading_angle")
    flat = evaluate_task("heading_angle", true, 102 + rng.normal(0, 0.5, 60), b, boot=BOOT)
    sp = flat["prediction_spread"]
    assert sp["collapsed"] and sp["model"] < 1.0 and sp["labels"] > 50  # circular std, degrees
    # across the +-180 seam a constant is still one answer (a plain std would read ~180 deg)
    assert evaluate_task("heading_angle", true, np.tile([179.8, -179.8], 30), b, boot=BOOT)["prediction_spread"]["collapsed"]
    # labels spread evenly round the circle (R = 0): a finite, JSON-safe spread, and a spread model is fine
    even = np.arange(60) * 6.0 - 177.0
    sp_even = evaluate_task("heading_angle", even, even + 3, b, boot=BOOT)["prediction_spread"]
    assert np.isfinite(sp_even["labels"]) and not sp_even["collapsed"]
    good = evaluate_task("heading_angle", true, true + rng.normal(0, 10, 60), b, boot=BOOT)
    assert not good["prediction_spread"]["collapsed"]
    assert good["prediction_spread"]["model"] == pytest.approx(good["prediction_spread"]["labels"], rel=0.2)

    lanes = np.repeat([1.0, 2.0, 3.0], [20, 30, 10])
    bl = fit_baseline(pd.DataFrame({"num_lanes": lanes}), "num_lanes")
    two = evaluate_task("num_lanes", lanes, np.full(60, 2.0), bl, boot=BOOT)["prediction_spread"]
    assert two == {"measure": "share of views given the most common class", "model": 1.0, "labels": 0.5,
                   "most_common": 2, "collapsed": True}
    assert not evaluate_task("num_lanes", lanes, lanes, bl, boot=BOOT)["prediction_spread"]["collapsed"]
    # one-class labels are "unscoreable", not a collapse of the model
    bb = fit_baseline(pd.DataFrame({"bike_lane": pd.array([0, 0], dtype="Int8")}), "bike_lane")
    assert not evaluate_task("bike_lane", np.zeros(30), np.full(30, 0.1), bb, boot=BOOT)["prediction_spread"]["collapsed"]
    dist = rng.uniform(5, 30, 60)
    bd = Baseline("distance_to_intersection", "regression", 17.0, "train mean", 60, 7.0)
    assert evaluate_task("distance_to_intersection", dist, np.full(60, 12.0), bd, boot=BOOT)["prediction_spread"]["collapsed"]

    metrics = {"run": {"path": "r", "config": {"model": "paper"}}, "split": "test", "tasks": {"heading_angle": flat}}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert compare_runs([tmp_path]).splitlines()[2].endswith("(collapsed) |")
    text = "\n".join(_task_section({**flat, "n_unknown": 0}, {}))
    assert "**predictions collapsed**" in text and "circular std (deg): model 0." in text
    assert "collapsed" not in "\n".join(_task_section({**good, "n_unknown": 0}, {}))

    # binary: a rare class that ranks well but never reaches 0.5 is a threshold problem, not a
    # collapse (wrong way on SF); probabilities that barely vary are a collapse at any threshold
    y = (rng.random(200) < 0.1).astype(float)
    bw = fit_baseline(pd.DataFrame({"wrong_way": pd.array(y.astype(int), dtype="Int8")}), "wrong_way")
    ranks = evaluate_task("wrong_way", y, np.clip(0.05 + 0.3 * y + rng.normal(0, 0.03, 200), 0, 1), bw, boot=BOOT)
    sp = ranks["prediction_spread"]
    assert sp["one_class_at_threshold"] and not sp["collapsed"] and ranks["metrics"]["roc_auc"]["model"]["value"] > 0.95
    text = "\n".join(_task_section({**ranks, "n_unknown": 0}, {}))
    assert "a threshold problem, not a collapse" in text and "**predictions collapsed**" not in text
    flat_b = evaluate_task("wrong_way", y, 0.3 + rng.normal(0, 1e-4, 200), bw, boot=BOOT)["prediction_spread"]
    assert flat_b["collapsed"] and flat_b["probability_std"] < 0.05 * flat_b["labels_std"]
    # a narrow band that a tuned threshold still splits: answers that vary (and beat the baseline),
    # not a constant predictor; it was flagged "collapsed ... can at best tie the baseline" beside "yes"
    narrow = 0.3 + 0.002 * y + rng.normal(0, 1e-4, 200)
    split = evaluate_task("wrong_way", y, narrow, bw, boot=BOOT, threshold=0.301)
    assert split["beats_baseline"] and not split["prediction_spread"]["collapsed"]
    assert split["prediction_spread"]["probability_std"] < 0.05 * split["prediction_spread"]["labels_std"]


def test_majority_class_ties_go_to_the_smaller_class():
    train = pd.DataFrame({"num_lanes": pd.array([3, 2, 3, 2, 1], dtype="Int8")})
    assert fit_baseline(train, "num_lanes").value == 2.0
    assert fit_baseline(pd.DataFrame({"wrong_way": pd.array([1, 0], dtype="Int8")}), "wrong_way").value == 0.0


def test_lanes_baseline_is_the_median_for_mae_and_the_majority_for_accuracy():
    # The demo's train counts: 1 lane is the most common class, yet 2 lanes has the lower MAE. A
    # constant "2" model must not beat the baseline on MAE; the accuracies score the majority class.
    train = pd.DataFrame({"num_lanes": np.repeat([1.0, 2.0, 3.0], [1488, 1428, 396])})
    b = fit_baseline(train, "num_lanes")
    assert (b.value, b.class_value, b.description) == (2.0, 1.0, "train median class")
    y = train["num_lanes"].to_numpy()
    assert np.abs(y - b.value).mean() < np.abs(y - b.class_value).mean()
    true = np.repeat([1.0, 2.0, 3.0], [39, 46, 19])
    res = evaluate_task("num_lanes", true, np.full(len(true), 2.0), b, boot=BOOT)
    mae = res["metrics"]["mae_lanes"]
    assert mae["model"]["value"] == mae["baseline"]["value"] and not res["beats_baseline"]
    assert res["metrics"]["accuracy"]["baseline"]["value"] == pytest.approx(39 / 104)  # all "1"
    assert res["confusion_matrix"]["baseline"] == [[39, 0, 0], [46, 0, 0], [19, 0, 0]]
    two = fit_baseline(pd.DataFrame({"num_lanes": np.repeat([1.0, 2.0, 3.0], [2, 5, 1])}), "num_lanes")
    assert (two.value, two.class_value, two.description) == (2.0, 2.0, "train median = majority class")
    from afford.evaluate.report import _task_section

    text = "\n".join(_task_section({**res, "n_unknown": 0}, {}))
    assert "train median class = 2 lanes" in text and "accuracies score the majority class 1" in text


def test_too_few_panoramas_give_no_interval_and_no_verdict():
    # One panorama: every resample equals the point estimate, a zero-width "interval".
    b = Baseline("heading_angle", "angle", 0.0, "train circular mean", 10, 0.5)
    true = np.linspace(-40, 40, 27)
    for k in (1, 2, 9):
        groups = np.arange(27) % k
        res = evaluate_task("heading_angle", true, true * 0.1, b, groups=groups, boot=BOOT)
        assert res["n_clusters"] == k and "no_interval" in res and not res["beats_baseline"]
        assert res["metrics"]["mae_deg"]["difference"]["ci"] is None
        assert res["metrics"]["mae_deg"]["model"]["value"] == pytest.approx(np.abs(true * 0.9).mean())
    res = evaluate_task("heading_angle", true, true * 0.1, b, groups=np.arange(27) % 10, boot=BOOT)
    assert "no_interval" not in res and res["beats_baseline"]
    from afford.evaluate.report import _task_section

    few = evaluate_task("heading_angle", true, true * 0.1, b, groups=np.zeros(27), boot=BOOT)
    text = "\n".join(_task_section({**few, "n_unknown": 0}, {}))
    assert "**too few to judge**: only 1 resampling units" in text and "| undefined |" in text


def test_num_lanes_mae_accuracy_balanced_confusion():
    true = np.array([1, 2, 3, 2])
    pred = np.array([1, 3, 3, 1])
    p = _point(M._lanes_scorer(true, pred), 4)
    assert p["mae_lanes"] == pytest.approx(0.5)
    assert p["accuracy"] == pytest.approx(0.5)
    assert p["balanced_accuracy"] == pytest.approx((1 + 0 + 1) / 3)
    assert M.confusion_matrix(true, pred, (1, 2, 3)) == [[1, 0, 0], [1, 0, 1], [0, 0, 1]]


def test_distance_rows_only_where_intersection_ahead():
    df = pd.DataFrame({
        "status": ["ok", "ok", "ok", "no_road", "ok"],
        "intersection_ahead": pd.array([1, 1, 0, None, None], dtype="Int8"),
        "distance_to_intersection_m": [12.0, None, None, None, None],
    })
    mask, n_unknown, n_na = M.task_rows(df, "distance_to_intersection")
    assert mask.tolist() == [True, False, False, False, False]
    assert (n_unknown, n_na) == (3, 1)  # IA == 0 does not apply; IA unknown or no_road is unknown
    mask, n_unknown, n_na = M.task_rows(df, "intersection_ahead")
    assert mask.tolist() == [True, True, True, False, False] and (n_unknown, n_na) == (2, 0)


# --------------------------------------------------------------------------- bootstrap


def test_bootstrap_weights_are_counts_seeded_and_cluster_shared():
    w = np.concatenate(list(M.bootstrap_weights(7, n_resamples=1200, seed=3)))
    assert w.shape == (1200, 7) and np.all(w.sum(axis=1) == 7)
    w2 = np.concatenate(list(M.bootstrap_weights(7, n_resamples=1200, seed=3)))
    np.testing.assert_array_equal(w, w2)
    groups = np.array(["a", "a", "b", "c", "c", "c"])
    wc = np.concatenate(list(M.bootstrap_weights(6, groups=groups, n_resamples=1000, seed=0)))
    assert np.all(wc[:, 0] == wc[:, 1]) and np.all(wc[:, 3] == wc[:, 5])
    # three panoramas drawn per resample: the counts of a, b, c sum to 3
    np.testing.assert_array_equal(wc[:, 0] + wc[:, 2] + wc[:, 3], 3)


def _noisy(rng, n, sd):
    true = rng.uniform(5, 60, n)
    return true, true + rng.normal(0, sd, n)


def test_ci_contains_point_and_clearly_better_model_beats_baseline():
    rng = np.random.default_rng(0)
    true, pred = _noisy(rng, 200, 2.0)
    b = Baseline("distance_to_intersection", "regression", 30.0, "train mean", 100, 10.0)
    res = evaluate_task("distance_to_intersection", true, pred, b, boot=BOOT)
    for name, m in res["metrics"].items():
        for who in ("model", "baseline", "difference"):
            lo, hi = m[who]["ci"]
            assert lo <= m[who]["value"] <= hi, (name, who)
    mae = res["metrics"]["mae_m"]
    assert mae["difference"]["ci"][1] < 0 and mae["beats_baseline"] and res["beats_baseline"]
    assert res["primary_metric"] == "mae_m" and res["bootstrap"] == "view"


def test_copy_of_the_baseline_does_not_beat_it():
    rng = np.random.default_rng(0)
    true = rng.uniform(5, 60, 100)
    b = Baseline("distance_to_intersection", "regression", 30.0, "train mean", 100, 10.0)
    res = evaluate_task("distance_to_intersection", true, np.full(100, 30.0), b, boot=BOOT)
    for m in res["metrics"].values():
        lo, hi = m["difference"]["ci"]
        assert lo <= 0 <= hi and not m["beats_baseline"]


def test_paired_difference_ci_includes_zero_for_an_equally_good_model():
    rng = np.random.default_rng(5)
    true = rng.uniform(5, 60, 300)
    a = M._distance_scorer(true, true + rng.normal(0, 3, 300))
    b = M._distance_scorer(true, true + rng.normal(0, 3, 300))
    out = M.compare(a, b, 300, groups=None, boot=BOOT, seed=0)
    lo, hi = out["mae_m"]["difference"]["ci"]
    assert lo < 0 < hi and not out["mae_m"]["beats_baseline"]


def test_cluster_bootstrap_widens_the_ci_when_views_of_a_panorama_agree():
    rng = np.random.default_rng(2)
    per_pano = rng.normal(0, 5, 30)
    true = np.full(300, 20.0)
    pred = true + np.repeat(per_pano, 10)  # 10 views per panorama share one error
    groups = np.repeat([f"p{i}" for i in range(30)], 10)
    b = Baseline("distance_to_intersection", "regression", 20.0, "train mean", 10, 1.0)
    by_view = evaluate_task("distance_to_intersection", true, pred, b, boot=BOOT)
    by_pano = evaluate_task("distance_to_intersection", true, pred, b, groups=groups, boot=BOOT)
    width = lambda r: np.diff(r["metrics"]["mae_m"]["model"]["ci"])[0]  # noqa: E731
    assert by_pano["bootstrap"] == "pano" and by_pano["n_clusters"] == 30
    assert width(by_pano) > 2 * width(by_view)
    none = evaluate_task("distance_to_intersection", true, pred, b, groups=groups,
                         boot=BootstrapConfig(n_resamples=1000, cluster="none"))
    assert none["bootstrap"] == "view"


def test_same_seed_same_cis_other_seed_other_cis():
    rng = np.random.default_rng(0)
    true, pred = _noisy(rng, 50, 3.0)
    b = Baseline("distance_to_intersection", "regression", 30.0, "train mean", 100, 10.0)
    r1 = evaluate_task("distance_to_intersection", true, pred, b, boot=BOOT)
    r2 = evaluate_task("distance_to_intersection", true, pred, b, boot=BOOT)
    r3 = evaluate_task("distance_to_intersection", true, pred, b, boot=BootstrapConfig(n_resamples=1000, seed=1))
    assert r1 == r2
    assert r1["metrics"]["mae_m"]["model"]["ci"] != r3["metrics"]["mae_m"]["model"]["ci"]


# --------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_one_clear_error():
    b = Baseline("wrong_way", "binary", 0.0, "train majority class", 3, 0.6)
    with pytest.raises(InputError, match="n_resamples must be >= 1000"):
        BootstrapConfig(n_resamples=100)
    with pytest.raises(InputError, match="cluster must be"):
        BootstrapConfig(cluster="maybe")
    with pytest.raises(InputError, match="seed must be a non-negative integer"):
        BootstrapConfig(seed=-1)
    with pytest.raises(InputError, match="must be probabilities"):
        evaluate_task("wrong_way", np.array([0, 1]), np.array([0.5, 1.5]), b, boot=BOOT)
    with pytest.raises(InputError, match="not finite"):
        evaluate_task("wrong_way", np.array([0, 1]), np.array([0.5, np.nan]), b, boot=BOOT)
    with pytest.raises(InputError, match="3 predictions for 2 labels"):
        evaluate_task("wrong_way", np.array([0, 1]), np.array([0.5, 0.1, 0.2]), b, boot=BOOT)
    lanes = Baseline("num_lanes", "ordinal", 2.0, "train majority class", 3, 0.6)
    with pytest.raises(InputError, match=r"must be one of \(1, 2, 3\)"):
        evaluate_task("num_lanes", np.array([1, 2]), np.array([1, 4]), lanes, boot=BOOT)
    with pytest.raises(InputError, match="no train-split view has a known 'bike_lane'"):
        fit_baseline(pd.DataFrame({"bike_lane": pd.array([None], dtype="Int8")}), "bike_lane")
    with pytest.raises(InputError, match="needs a pano_id"):
        evaluate_task("wrong_way", np.array([0, 1]), np.array([0.5, 0.1]), b,
                      boot=BootstrapConfig(n_resamples=1000, cluster="pano"))


def test_the_report_says_when_class_shares_shift_between_train_and_test():
    from afford.evaluate.report import _task_section

    train = pd.DataFrame({"num_lanes": pd.array([1] * 50 + [2] * 40 + [3] * 10, dtype="Int8")})
    b = fit_baseline(train, "num_lanes")

    def section(y):
        res = evaluate_task("num_lanes", y, y.astype(float), b, boot=BOOT)
        res.update(n_evaluated=len(y), n_unknown=0, n_not_applicable=0)  # as evaluate() adds them
        return "\n".join(_task_section(res, {}))

    y_far = np.tile([1, 2, 2, 2, 2, 2, 2, 3, 3, 3], 6)  # 10 / 60 / 30 %: TV distance 0.40
    text = section(y_far)
    assert "class shares (%, 1 / 2 / 3): train 50 / 40 / 10, this split 10 / 60 / 30" in text
    assert "the shares differ" in text
    y_near = np.tile([1, 1, 1, 1, 1, 2, 2, 2, 2, 3], 6)
    text = section(y_near)
    assert "total variation distance 0.00" in text and "the shares differ" not in text
