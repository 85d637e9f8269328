"""Geographic K-fold cross-validation: `afford split --folds --into` and `afford pool-folds`."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.cli import main
from afford.dataset.reader import read_views
from afford.dataset.split import SplitConfig, assign_splits, split_dataset
from afford.dataset.synthetic import make_toy_dataset
from afford.evaluate import EvaluateConfig, evaluate
from afford.evaluate.crossval import PoolConfig, pool_folds
from afford.evaluate.report import compare_runs
from afford.geo import LocalFrame

# --------------------------------------------------------------------------- the folds


def _grid(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return 37.77 + rng.uniform(0, 0.02, n), -122.42 + rng.uniform(0, 0.03, n)


@pytest.mark.parametrize("by", ["longitude", "latitude", "block", "random"])
def test_the_test_folds_partition_the_panoramas(by):
    lat, lon = _grid()
    k = 4
    sides = [assign_splits(lat, lon, SplitConfig(by=by, folds=k, fold=i, val_fraction=0.1, buffer_m=40, block_m=400))
             for i in range(k)]
    test = np.stack([s == "test" for s in sides])
    assert (test.sum(axis=0) == 1).all()  # every panorama is a test panorama of exactly one fold (test is never buffered)
    assert all(abs(t.sum() - len(lat) / k) <= (len(lat) / k) * (0.35 if by == "block" else 0.01) for t in test)
    frame = LocalFrame.around(lat, lon)
    x, y = frame.to_xy(lat, lon)
    d = np.hypot(x[:, None] - x[None], y[:, None] - y[None])
    for s in sides:
        assert {"train", "val", "test"} <= set(s)
        for a, b in (("train", "test"), ("train", "val"), ("val", "test")):
            assert d[np.ix_(s == a, s == b)].min() >= 40  # the buffer holds in every fold


def test_fold_zero_of_five_strips_is_the_default_split():
    lat, lon = _grid(757, seed=1)
    default = assign_splits(lat, lon, SplitConfig(by="longitude", test_fraction=0.2, val_fraction=0.1))
    fold0 = assign_splits(lat, lon, SplitConfig(by="longitude", folds=5, fold=0, val_fraction=0.1))
    assert (default == fold0).all()
    # the western-most strip takes its val strip from the east side of it (there is nothing west of it)
    last = assign_splits(lat, lon, SplitConfig(by="longitude", folds=5, fold=4, val_fraction=0.1, buffer_m=0))
    assert lon[last == "val"].min() > lon[last == "test"].max()
    assert lon[last == "train"].min() > lon[last == "val"].max()


@pytest.mark.parametrize("kwargs", [dict(folds=1), dict(folds=-2), dict(folds=3, fold=3), dict(folds=0, fold=1),
                                    dict(folds=2, val_fraction=0.5)])
def test_bad_fold_settings_are_refused(kwargs):
    with pytest.raises(InputError):
        SplitConfig(**kwargs)


def test_the_unused_test_fraction_does_not_limit_the_folds():
    assert SplitConfig(folds=5, test_fraction=0.95, val_fraction=0.1).test_share == 0.2


def test_too_few_blocks_for_the_folds_is_one_clear_error():
    lat, lon = _grid(50)
    with pytest.raises(InputError, match="too few for 8 folds"):
        assign_splits(lat, lon, SplitConfig(by="block", block_m=5000, folds=8))


def test_split_into_a_light_copy_leaves_the_dataset_alone(tmp_path):
    ds = make_toy_dataset(tmp_path / "ds", 60, seed=1, size=32)
    before = (ds / "views.parquet").read_bytes()
    counts = split_dataset(ds, SplitConfig(folds=3, fold=1, buffer_m=0), into=tmp_path / "f1")
    assert (ds / "views.parquet").read_bytes() == before
    copy = tmp_path / "f1"
    assert (copy / "images").is_symlink() and (copy / "images").resolve() == (ds / "images").resolve()
    assert json.loads((copy / "split.json").read_text())["config"]["copy_of"] == str(ds.resolve())
    assert (copy / "dataset.json").read_bytes() == (ds / "dataset.json").read_bytes()
    views = read_views(copy)  # a dataset like any other: every image found through the link
    assert views["split"].value_counts().to_dict() == counts["views"]
    assert not (ds / ".cache").exists()
    # again into the same copy: its split is replaced; a folder that is not a copy of ds is refused
    split_dataset(ds, SplitConfig(folds=3, fold=2, buffer_m=0), into=copy)
    assert json.loads((copy / "split.json").read_text())["config"]["fold"] == 2
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a split copy"):
        split_dataset(ds, SplitConfig(folds=3, fold=0), into=tmp_path / "other")
    with pytest.raises(InputError, match="the dataset itself"):
        split_dataset(ds, SplitConfig(folds=3, fold=0), into=ds)


def test_cli_split_folds_into(tmp_path, capsys):
    ds = make_toy_dataset(tmp_path / "ds", 60, seed=2, size=32)
    assert main(["split", str(ds), "--folds", "3", "--fold", "2", "--buffer-m", "0", "--into", str(tmp_path / "f2")]) == 0
    assert "fold 2 of 3" in " ".join(capsys.readouterr().out.split())  # the table title wraps
    assert main(["split", str(ds), "--folds", "3", "--like", str(tmp_path / "f2")]) != 0
    assert "--folds and --like" in capsys.readouterr().err


# --------------------------------------------------------------------------- pooling


@pytest.fixture(scope="module")
def folds(tmp_path_factory):
    """Two folds of a toy dataset, a tiny afford-net run trained and evaluated on each."""
    from afford.train import TrainConfig, train

    root = tmp_path_factory.mktemp("cv")
    ds = make_toy_dataset(root / "ds", 300, seed=4, size=48)
    reports = []
    for i in range(2):
        split_dataset(ds, SplitConfig(by="longitude", folds=2, fold=i, val_fraction=0.15, buffer_m=0), into=root / f"f{i}")
        config = TrainConfig(model="afford-net", input_size=48, epochs=2, batch_size=32, lr=3e-3, augment="none",
                             seed=i, device="cpu", checkpoint_minutes=0)
        train(root / f"f{i}", config, root / f"run{i}", progress=False)
        evaluate(root / f"run{i}", root / f"f{i}", out=root / f"rep{i}",
                 config=EvaluateConfig(n_resamples=1000, figures=False, threshold="val"))
        reports.append(root / f"rep{i}")
    return root, reports


def test_pooled_scores_are_each_views_own_fold_scores(folds, tmp_path):
    root, reports = folds
    for name in (".metrics.json.k1ll3d.tmp", "figures/.x.png.k1ll3d.tmp"):  # a killed earlier pool's: removed
        (tmp_path / "cv" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "cv" / name).write_bytes(b"partial")
    pooled = pool_folds(reports, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    assert not list((tmp_path / "cv").rglob(".*.tmp"))
    per = [json.loads((r / "metrics.json").read_text()) for r in reports]
    assert per[0]["thresholds"] != per[1]["thresholds"]  # so the per-fold thresholds are exercised
    for task, res in pooled["tasks"].items():
        n = [p["tasks"][task]["n_evaluated"] for p in per]
        assert res["n_evaluated"] == sum(n)
        # means over views (MAE, plain accuracy) pool as the view-weighted mean of the folds' own values:
        # the model with each fold's threshold, the baseline with each fold's own constant
        metric = {"heading_angle": "mae_deg", "distance_to_intersection": "mae_m",
                  "num_lanes": "mae_lanes"}.get(task, "accuracy")
        for who in ("model", "baseline"):
            want = sum(k * p["tasks"][task]["metrics"][metric][who]["value"] for k, p in zip(n, per, strict=True)) / sum(n)
            assert res["metrics"][metric][who]["value"] == pytest.approx(want, rel=1e-9, abs=1e-12)
        assert res["bootstrap"] == "pano" and res["metrics"][metric]["model"]["ci"] is not None
        assert [f["fold"] for f in res["per_fold"]] == ["rep0", "rep1"]
        assert res["baseline"]["values"] == [p["tasks"][task]["baseline"]["value"] for p in per]
    assert pooled["fold_check"]["checked"] and pooled["fold_check"]["missing"] == []
    table = pd.read_parquet(tmp_path / "cv" / "predictions.parquet")
    assert len(table) == sum(len(pd.read_parquet(r / "predictions.parquet")) for r in reports)
    assert set(table["fold"]) == {"rep0", "rep1"}
    text = (tmp_path / "cv" / "report.md").read_text()
    assert "2 of the 2" in text and "every panorama outside the buffers is scored once" in text
    assert "baselines: each fold's own" in text and "Per fold" in text
    for fig in ("folds", "accuracy_bars"):  # the per-fold forest plot and the pooled accuracy bars
        assert (tmp_path / "cv" / "figures" / f"{fig}.png").stat().st_size > 10_000 and f"figures/{fig}.png" in text
    assert "afford-net" in compare_runs([tmp_path / "cv", *reports])  # a pooled report compares like any other


def test_pooling_refuses_what_is_not_disjoint_folds(folds, tmp_path):
    root, reports = folds
    with pytest.raises(InputError, match="at least two"):
        pool_folds(reports[:1], out=tmp_path / "a")
    with pytest.raises(InputError, match="named twice"):
        pool_folds([reports[0], reports[0]], out=tmp_path / "a")
    dup = tmp_path / "rep0_again"
    shutil.copytree(reports[0], dup)
    with pytest.raises(InputError, match="more than one report"):
        pool_folds([reports[0], dup], out=tmp_path / "a")
    pool_folds(reports, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    with pytest.raises(InputError, match="pooled report already"):
        pool_folds([tmp_path / "cv", reports[1]], out=tmp_path / "a")
    gone = tmp_path / "no_preds"
    shutil.copytree(reports[1], gone)
    (gone / "predictions.parquet").unlink()
    with pytest.raises(DataNotFoundError, match="no predictions.parquet"):
        pool_folds([reports[0], gone], out=tmp_path / "a")
    other = tmp_path / "other_model"
    shutil.copytree(reports[1], other)
    m = json.loads((other / "metrics.json").read_text())
    m["run"]["config"]["model"] = "paper"
    (other / "metrics.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match="different models"):
        pool_folds([reports[0], other], out=tmp_path / "a")
    assert not (tmp_path / "a").exists()  # nothing written by a refused pooling


def _edited_copy(report, to, edit):
    shutil.copytree(report, to)
    m = json.loads((to / "metrics.json").read_text())
    edit(m)
    (to / "metrics.json").write_text(json.dumps(m))
    return to


def test_missing_folds_and_foreign_splits_are_named(folds, tmp_path):
    _, reports = folds
    per = [json.loads((r / "metrics.json").read_text()) for r in reports]
    assert [p["dataset"]["split_config"]["fold"] for p in per] == [0, 1]  # recorded when evaluated
    three = [_edited_copy(r, tmp_path / f"r{i}", lambda m: m["dataset"]["split_config"].update(folds=3))
             for i, r in enumerate(reports)]
    pooled = pool_folds(three, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    assert pooled["fold_check"]["missing"] == [2]
    assert "missing folds [2]" in (tmp_path / "cv" / "report.md").read_text()
    other = _edited_copy(three[1], tmp_path / "r1_seed", lambda m: m["dataset"]["split_config"].update(seed=7))
    with pytest.raises(InputError, match="different splits .*seed"):
        pool_folds([three[0], other], out=tmp_path / "cv2")
    again = _edited_copy(three[1], tmp_path / "r1_fold0", lambda m: m["dataset"]["split_config"].update(fold=0))
    with pytest.raises(InputError, match=r"fold\(s\) \[0\] appear in more than one report"):
        pool_folds([three[0], again], out=tmp_path / "cv3")


def test_reports_without_a_recorded_split_read_split_json_only_while_it_is_the_evaluated_one(folds, tmp_path):
    root, reports = folds
    data = tmp_path / "f1"
    shutil.copytree(root / "f1", data, symlinks=True)

    def old_format(m):  # a report from before evaluate recorded its split, on a dataset folder of its own
        del m["dataset"]["split_config"]
        m["dataset"]["path"] = str(data)

    old = [_edited_copy(reports[0], tmp_path / "r0", lambda m: m["dataset"].pop("split_config")),
           _edited_copy(reports[1], tmp_path / "r1", old_format)]
    assert pool_folds(old, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))["fold_check"]["checked"]
    split_dataset(data, SplitConfig(by="longitude", folds=2, fold=0, val_fraction=0.15, buffer_m=0))  # re-split
    check = pool_folds(old, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))["fold_check"]
    assert not check["checked"] and "r1" in check["note"]


def test_cli_pool_folds(folds, tmp_path, capsys):
    _, reports = folds
    assert main(["pool-folds", *map(str, reports), "--out", str(tmp_path / "cv"), "--resamples", "1000"]) == 0
    err = capsys.readouterr().err
    assert "heading_angle: mae_deg model" in err and "report:" in err
    assert main(["pool-folds", str(reports[0]), "--out", str(tmp_path / "x")]) != 0
    assert "at least two folds" in capsys.readouterr().err


def test_folds_figure_takes_a_value_outside_its_percentile_interval(tmp_path):
    # a percentile interval need not contain the point estimate (small, skewed folds): no negative whisker
    from afford.evaluate.figures import folds_forest

    path = folds_forest([("IA: balanced accuracy", [("fold 0", 0.5, [0.55, 0.7], 0.5), ("pooled", 0.6, [0.5, 0.58], 0.5)])],
                        tmp_path / "folds.png", title="per fold and pooled")
    assert path.stat().st_size > 1000


def test_pooling_into_one_of_its_reports_is_refused(folds, tmp_path):
    _, reports = folds
    copies = [shutil.copytree(r, tmp_path / f"r{i}") for i, r in enumerate(reports)]
    before = (copies[0] / "metrics.json").read_bytes()
    with pytest.raises(InputError, match="--out names one of the reports"):
        pool_folds(copies, out=copies[0], config=PoolConfig(n_resamples=1000))
    assert (copies[0] / "metrics.json").read_bytes() == before  # the fold's own report is left as it was


def test_reports_with_one_folder_name_stay_apart(folds, tmp_path):
    # runs/f0/eval, runs/f1/eval: the folds must not be told apart by the last path part alone
    _, reports = folds
    a, b = shutil.copytree(reports[0], tmp_path / "a" / "rep"), shutil.copytree(reports[1], tmp_path / "b" / "rep")
    preds = pd.read_parquet(b / "predictions.parquet")
    preds.drop(columns=["heading_angle_true", "heading_angle_pred"]).to_parquet(b / "predictions.parquet", index=False)
    pooled = pool_folds([a, b], out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    table = pd.read_parquet(tmp_path / "cv" / "predictions.parquet")
    assert table["fold"].nunique() == 2
    assert len({f["fold"] for f in pooled["tasks"]["wrong_way"]["per_fold"]}) == 2
    assert "skipped" in pooled["tasks"]["heading_angle"] and str(b) in pooled["tasks"]["heading_angle"]["skipped"]


def test_a_report_without_a_tasks_prediction_column_leaves_that_task_out(folds, tmp_path):
    _, reports = folds
    a, b = shutil.copytree(reports[0], tmp_path / "r0"), shutil.copytree(reports[1], tmp_path / "r1")
    for r, named in ((a, "in r0"), (b, "in r0, r1")):  # in one report, then in every report
        preds = pd.read_parquet(r / "predictions.parquet")
        preds.drop(columns=["heading_angle_pred"]).to_parquet(r / "predictions.parquet", index=False)
        res = pool_folds([a, b], out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))["tasks"]["heading_angle"]
        assert res.get("skipped", "").endswith(named)


def test_pooled_rows_are_the_rows_each_fold_evaluated(folds, tmp_path):
    # predictions.parquet holds a view's label as the dataset has it: a distance where no intersection lies
    # ahead (a hand-made dataset) was not evaluated by its fold and must not be pooled either
    _, reports = folds
    copies = [shutil.copytree(r, tmp_path / f"r{i}") for i, r in enumerate(reports)]
    for r in copies:
        preds = pd.read_parquet(r / "predictions.parquet")
        preds.loc[preds["intersection_ahead_true"] == 0, "distance_to_intersection_true"] = 10.0
        preds.to_parquet(r / "predictions.parquet", index=False)
    res = pool_folds(copies, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))["tasks"]["distance_to_intersection"]
    assert res["n_evaluated"] == sum(f["n"] for f in res["per_fold"])
    # a predictions.parquet that does not hold the rows its metrics.json scored is refused by name
    preds = pd.read_parquet(copies[1] / "predictions.parquet")
    preds.loc[preds.index[:3], "heading_angle_true"] = np.nan
    preds.to_parquet(copies[1] / "predictions.parquet", index=False)
    with pytest.raises(InputError, match=r"r1: predictions.parquet holds \d+ labelled heading_angle rows"):
        pool_folds(copies, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))


def test_per_fold_intervals_of_another_level_are_labelled(folds, tmp_path):
    # each fold's interval (and ✓) is the report's own: at its own level, which need not be the pooled one
    _, reports = folds
    a = shutil.copytree(reports[0], tmp_path / "r0")
    b = _edited_copy(reports[1], tmp_path / "r1", lambda m: m["config"].update(confidence=0.8))
    pooled = pool_folds([a, b], out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    assert [f["confidence"] for f in pooled["folds"]] == [0.95, 0.8]
    text = (tmp_path / "cv" / "report.md").read_text()
    assert "| fold 0 (95% CI) | fold 1 (80% CI) |" in text
    same = pool_folds([a, shutil.copytree(reports[1], tmp_path / "s1")], out=tmp_path / "cv2",
                      config=PoolConfig(n_resamples=1000))
    assert "| fold 0 | fold 1 |" in (tmp_path / "cv2" / "report.md").read_text() and same["folds"][1]["confidence"] == 0.95


def test_folds_are_labelled_by_their_split_fold_not_the_argument_order(folds, tmp_path):
    _, reports = folds
    pooled = pool_folds([reports[1], reports[0]], out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    assert [f["fold"] for f in pooled["folds"]] == [1, 0]
    text = (tmp_path / "cv" / "report.md").read_text()
    assert f"| 1 | `{reports[1]}` |" in text and f"| 0 | `{reports[0]}` |" in text
    assert "| affordance | fold 1 | fold 0 | mean ± sd over folds |" in text


def test_split_into_a_file_names_the_into_option(tmp_path, capsys):
    ds = make_toy_dataset(tmp_path / "ds", 30, seed=3, size=32)
    (tmp_path / "f0").write_text("not a folder")
    with pytest.raises(InputError, match="--into names a file"):
        split_dataset(ds, SplitConfig(folds=2, fold=0, buffer_m=0), into=tmp_path / "f0")
    assert main(["split", str(ds), "--folds", "2", "--into", str(tmp_path / "f0" / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--into cannot be created below" in err


def test_split_into_again_after_a_crash_before_the_images_link(tmp_path):
    # a crash between making the link's temporary name and renaming it left only that behind
    ds = make_toy_dataset(tmp_path / "ds", 30, seed=3, size=32)
    (tmp_path / "f0").mkdir()
    (tmp_path / "f0" / ".images.link.tmp").symlink_to((ds / "images").resolve(), target_is_directory=True)
    split_dataset(ds, SplitConfig(folds=2, fold=0, buffer_m=0), into=tmp_path / "f0")
    assert (tmp_path / "f0" / "images").is_symlink() and not (tmp_path / "f0" / ".images.link.tmp").exists()


def test_a_one_class_folds_number_is_left_out_of_the_mean_over_folds(folds, tmp_path):
    # a fold whose views all hold one class scores nothing (its balanced accuracy is that class's recall)
    _, reports = folds

    def one_class(m):
        m["tasks"]["wrong_way"]["unscoreable"] = "every evaluated view is class 0: the split cannot score this task"
        m["tasks"]["wrong_way"]["metrics"]["balanced_accuracy"]["model"]["value"] = 1.0

    a = shutil.copytree(reports[0], tmp_path / "r0")
    b = _edited_copy(reports[1], tmp_path / "r1", one_class)
    pooled = pool_folds([a, b], out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    row = next(line for line in (tmp_path / "cv" / "report.md").read_text().splitlines() if line.startswith("| wrong_way |")
               and "(one class)" in line)
    assert row.endswith("| - |")  # one scoreable fold: no mean ± sd
    summary = next(line for line in (tmp_path / "cv" / "report.md").read_text().splitlines()
                   if line.startswith("| wrong_way |") and "balanced accuracy" in line)
    assert summary.endswith(" of 1 |")  # folds beating their baseline: of the folds that could score it
    assert pooled["tasks"]["wrong_way"]["per_fold"][1]["unscoreable"]
