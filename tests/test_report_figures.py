"""Review s21d: the figures and report.md that ``afford evaluate`` writes, judged as paper figures.

One real (1-epoch, 32 px) afford-net run on a toy dataset; its predictions are replaced by hand-made
ones (``_predict_split`` patched) so every case below is known exactly, and the figure functions are
wrapped to record what they were asked to draw.
"""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

import afford.evaluate as E
from afford.dataset.synthetic import make_toy_dataset
from afford.evaluate import EvaluateConfig, evaluate
from afford.evaluate import figures as F
from afford.label.affordances import BY_NAME

pytestmark = pytest.mark.usefixtures("one_torch_thread")

THRESHOLD = 0.2
N_POS_WW = 6


def _wrap(a):
    return (np.asarray(a, np.float64) + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def case(trained, tmp_path_factory):
    """Evaluate the run on a 120-view toy dataset whose test labels and predictions are set by hand."""
    _, run = trained
    root = tmp_path_factory.mktemp("s21d")
    ds = make_toy_dataset(root / "ds", 120, seed=5, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    test = (views["split"] == "test") & (views["status"] == "ok")
    idx = np.flatnonzero(test.to_numpy())
    assert len(idx) >= 20
    # heading: half of the test views straddle +-180 (true 179, predicted -179: a 2 deg error)
    ha = views["heading_angle_deg"].astype("Float64").copy()
    ha.iloc[idx[: len(idx) // 2]] = 179.0
    views["heading_angle_deg"] = ha
    # wrong way: rare in train and test; bike lane: one class on test (not scoreable)
    ww = views["wrong_way"].copy()
    ww[:] = 0
    train_idx = np.flatnonzero((views["split"] == "train").to_numpy())
    ww.iloc[train_idx[:2]] = 1
    ww.iloc[idx[:N_POS_WW]] = 1
    views["wrong_way"] = ww
    bl = views["bike_lane"].copy()
    bl.iloc[idx] = 0
    views["bike_lane"] = bl
    dh = views["drivable_heading"].copy()
    dh.iloc[idx] = (np.arange(len(idx)) % 2).astype(int)
    views["drivable_heading"] = dh
    views.to_parquet(ds / "views.parquet", index=False)

    def fake_predict(run_, rows, dataset, out, *, key, batch_size, partial_name=".partial"):
        n = len(rows)
        by_id = views.set_index("view_id")
        sub = by_id.loc[rows["view_id"].astype(str)]

        def col(name, fill=0.0):
            return sub[name].astype("Float64").fillna(fill).to_numpy(dtype=np.float64)

        ww_true = col("wrong_way")
        neg = np.flatnonzero(ww_true == 0)
        ww_p = np.where(ww_true == 1, 0.9, 0.1)
        ww_p[neg[::2]] = 0.9  # every positive found, half the negatives flagged: accuracy down, balanced up
        dh_true = col("drivable_heading")
        lanes = np.clip(col("num_lanes", 2), 1, 3)
        proba = np.full((n, 3), 0.1)
        proba[np.arange(n), lanes.astype(int) - 1] = 0.8
        return {
            "heading_angle": _wrap(col("heading_angle_deg") + 2.0),
            "drivable_heading": np.where(dh_true == 1, 0.3, 0.05),  # all right at THRESHOLD 0.2
            "intersection_ahead": np.where(col("intersection_ahead") == 1, 0.7, 0.1),
            "distance_to_intersection": col("distance_to_intersection_m", 10.0) + 1.0,
            "num_lanes": lanes,
            "num_lanes_proba": proba,
            "wrong_way": ww_p,
            "bike_lane": np.full(n, 0.05),
        }

    calls: dict[str, list] = {"bars": [], "grid": [], "figs": {}}
    orig_bars, orig_grid, orig_save = F.accuracy_bars, F.examples_grid, F._save

    def bars(groups, bars_, path, **kw):
        calls["bars"].append((list(groups), {k: list(v) for k, v in bars_.items()}, kw))
        return orig_bars(groups, bars_, path, **kw)

    def grid(rows, path, **kw):
        calls["grid"].append((path.name, rows))
        return orig_grid(rows, path, **kw)

    def save(fig, path):
        calls["figs"][path.name] = fig
        return orig_save(fig, path)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(E, "_predict_split", fake_predict)
        mp.setattr(F, "accuracy_bars", bars)
        mp.setattr(F, "examples_grid", grid)
        mp.setattr(F, "_save", save)
        out = root / "report"
        metrics = evaluate(run, ds, out=out, config=EvaluateConfig(n_resamples=1000, threshold=THRESHOLD,
                                                                   n_examples=4))
    return {"metrics": metrics, "out": out, "calls": calls}


def _bar_group(case, task):
    groups, bars, kw = case["calls"]["bars"][-1]
    abbrev = BY_NAME[task].abbrev
    hits = [i for i, g in enumerate(groups) if g.split("\n")[0] == abbrev]
    return groups, bars, kw, (hits[0] if hits else None)


def test_the_toy_case_is_what_the_tests_below_assume(case):
    tasks = case["metrics"]["tasks"]
    assert "unscoreable" in tasks["bike_lane"]
    ww = tasks["wrong_way"]["metrics"]
    assert tasks["wrong_way"]["primary_metric"] == "balanced_accuracy"
    assert ww["balanced_accuracy"]["beats_baseline"]
    assert ww["accuracy"]["model"]["value"] < ww["accuracy"]["baseline"]["value"]


def test_accuracy_bars_do_not_draw_an_unscoreable_task_as_scored(case):
    """bike_lane whose test views are all class 0 is 'not scoreable' in report.md, yet the bar chart
    draws model 1.0 and baseline 1.0 as for any other task, with nothing on the chart saying so."""
    groups, bars, _, i = _bar_group(case, "bike_lane")
    if i is None:
        return  # left out: fine
    label = groups[i].lower()
    drawn = [name for name, vals in bars.items() if vals[i][0] is not None]
    assert not drawn or "scoreable" in label or "n/a" in label, (
        f"unscoreable bike_lane drawn as scored: group {groups[i]!r}, "
        f"values { {k: v[i] for k, v in bars.items()} }")


def test_accuracy_bars_do_not_silently_contradict_the_binary_verdict(case):
    """The report's verdict for a binary task is balanced accuracy (primary). The overview chart, embedded
    right under the summary table, plots plain accuracy, so wrong_way's model bar stands below the
    baseline's while the summary says **yes**, and neither the chart nor the report says why."""
    groups, bars, kw, i = _bar_group(case, "wrong_way")
    assert i is not None
    model, base = bars["model"][i][0], bars["baseline"][i][0]
    text = " ".join([kw.get("title", ""), kw.get("ylabel", ""), groups[i]]).lower()
    report = (case["out"] / "report.md").read_text(encoding="utf-8")
    before_fig = report.split("![accuracy_bars]")[0].split("## Summary")[1]
    told = "balanced" in text or re.search(r"(bars|chart|figure)[^\n]*balanced|balanced[^\n]*(bars|chart|figure)",
                                           before_fig + report.split("![accuracy_bars]")[1].split("\n## ")[0])
    assert model >= base or told, (
        f"chart: WW model {model:.3f} < baseline {base:.3f}; summary verdict: beats baseline "
        f"(balanced accuracy); chart text {text!r} does not say the bars are not the verdict metric")


def test_binary_example_captions_name_the_predicted_class(case):
    """A binary example's caption prints the probability as 'pred 0.30' beside 'true 1.00'; at the
    report's threshold (0.2 here) that view is predicted class 1, i.e. right, yet it is shown in the
    'worst' row reading like a miss. The caption must name the class the threshold gives."""
    (name, rows), = [(n, r) for n, r in case["calls"]["grid"] if n == "drivable_heading_examples.png"]
    captions = [cap for _, items in rows for _, cap in items]
    probs = [float(m.group(1)) for c in captions if (m := re.search(r"pred (\d\.\d+)", c))]
    assert any(THRESHOLD <= p < 0.5 for p in probs) or not probs  # the misleading case is present
    for cap in captions:
        m = re.search(r"pred (\d\.\d+)\s*$", cap)
        if m and THRESHOLD <= float(m.group(1)) < 0.5:
            assert re.search(r"pred(?:icted)?(?: class)?[ :=]+1(?![.\d])", cap), (
                f"caption {cap!r}: probability {m.group(1)} >= threshold {THRESHOLD} is class 1, "
                "but the caption reads as a 0")


def test_heading_scatter_keeps_a_small_error_across_180_near_the_diagonal(case):
    """true 179 deg, predicted -179 deg is a 2 deg error (the histogram and the MAE say so), but the
    scatter plots it at (179, -179), the far corner from the identity line, like a 358 deg miss."""
    fig = case["calls"]["figs"]["heading_angle_scatter.png"]
    ax = fig.axes[0]
    pts = np.concatenate([c.get_offsets() for c in ax.collections if len(c.get_offsets())])
    at = pts[np.isclose(pts[:, 0], 179.0)]
    assert len(at)
    ys = at[:, 1]
    assert np.all(np.abs(ys - 179.0) <= 10.0), (
        f"points with true 179 and a 2 deg error plotted at predicted {sorted(set(np.round(ys, 1)))}")


def test_confusion_figure_does_not_print_a_share_for_a_class_with_no_views(tmp_path, monkeypatch):
    """bike_lane on real SF: no view of class 1. The figure writes '0\\n0%' in both cells of that row
    (and colours them as a 0 % recall), a share of nothing; report.md's table only gives the counts."""
    figs = {}
    orig = F._save
    monkeypatch.setattr(F, "_save", lambda fig, path: (figs.__setitem__(path.name, fig), orig(fig, path))[1])
    F.confusion_figure([[1764, 0], [0, 0]], [0, 1], tmp_path / "c.png", title="bike_lane")
    ax = figs["c.png"].axes[0]
    empty_row = [t.get_text() for t in ax.texts if round(t.get_position()[1]) == 1]
    assert empty_row and not any("%" in t for t in empty_row), empty_row
