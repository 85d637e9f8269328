"""afford.evaluate end to end: toy dataset -> a few training steps -> evaluate / predict / export / compare."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.cli import main
from afford.dataset.synthetic import make_toy_dataset
from afford.evaluate import EvaluateConfig, evaluate, read_human
from afford.evaluate.report import compare_runs
from afford.label.affordances import TASK_NAMES

FAST = EvaluateConfig(n_resamples=1000, figures=False)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", 260, seed=3, size=48)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, toy):
    """A real run: afford-net at 48 px trained for two short epochs on the toy dataset."""
    from afford.train import TrainConfig, train

    out = tmp_path_factory.mktemp("run") / "run"
    config = TrainConfig(model="afford-net", input_size=48, epochs=2, batch_size=32, lr=3e-3, augment="none",
                         seed=0, device="cpu", checkpoint_minutes=0)
    train(toy, config, out, progress=False)
    return out


@pytest.fixture(scope="module")
def report(tmp_path_factory, run_dir, toy):
    out = tmp_path_factory.mktemp("report") / "rep"
    metrics = evaluate(run_dir, toy, out=out, config=EvaluateConfig(n_resamples=1000, n_examples=3))
    return out, metrics


def _test_rows(toy):
    views = pd.read_parquet(toy / "views.parquet")
    return views[(views["split"] == "test") & (views["status"] == "ok")]


# --------------------------------------------------------------------------- the report


def test_evaluate_writes_every_file_with_every_task(report, toy):
    out, metrics = report
    for name in ("metrics.json", "predictions.parquet", "report.md"):
        assert (out / name).is_file(), name
    assert not (out / ".partial").exists()
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["tasks"].keys() == set(TASK_NAMES)
    assert on_disk["dataset"]["views_sha256"] == metrics["dataset"]["views_sha256"]
    (own,) = on_disk["training_overlap"]  # no --init-from: the run's own dataset, whose test area it never trained on
    assert own["found"] and own["dataset"] == str(toy.resolve()) and own["n_evaluated_panoramas"] > 0
    assert ("**Training overlap**" in (out / "report.md").read_text()) == (own["n_near_training"] > 0)
    assert on_disk["run"]["config"]["model"] == "afford-net" and on_disk["same_dataset_as_training"] is True
    assert on_disk["bootstrap"] == "pano"
    for task, res in on_disk["tasks"].items():
        primary = res["metrics"][res["primary_metric"]]
        assert {"model", "baseline", "difference", "beats_baseline"} <= primary.keys(), task
        assert res["n_evaluated"] > 0 and res["n_unknown"] >= 0
        assert {"measure", "model", "labels", "collapsed"} <= res["prediction_spread"].keys(), task
    rows = _test_rows(toy)
    preds = pd.read_parquet(out / "predictions.parquet")
    assert len(preds) == len(rows) and set(preds["view_id"]) == set(rows["view_id"])
    for task in TASK_NAMES:
        assert {f"{task}_true", f"{task}_pred"} <= set(preds.columns)
    text = (out / "report.md").read_text()
    assert text.startswith("# Evaluation of") and "afford evaluate" in text
    for task in TASK_NAMES:
        assert f"## {task} (" in text
    assert "4.77" in text and "9.2" in text and "THEIR" in text
    assert "resampled by panorama" in text
    assert text.count("- prediction spread, ") == 2 and text.count("- predictions: ") == 5  # angle + distance; lanes + 4 binary


def test_figures_are_150_dpi_pngs(report):
    from PIL import Image

    out, metrics = report
    files = [f for group in metrics["figures"].values() for f in group]
    names = {f.split("/")[-1] for f in files}
    for expected in ("heading_angle_scatter.png", "distance_to_intersection_errors.png", "num_lanes_scatter.png",
                     "num_lanes_confusion.png", "wrong_way_confusion.png", "accuracy_bars.png",
                     "bike_lane_examples.png"):
        assert expected in names
    for f in files:
        with Image.open(out / f) as im:
            assert im.format == "PNG" and round(im.info["dpi"][0]) == 150, f
        assert f"]({f})" in (out / "report.md").read_text()


def test_report_rows_are_reproducible(report, run_dir, toy):
    out, _ = report
    again = evaluate(run_dir, toy, out=out, config=EvaluateConfig(n_resamples=1000, n_examples=3))
    assert json.loads((out / "metrics.json").read_text())["tasks"] == again["tasks"]
    from afford.train import load_run

    other = evaluate(load_run(run_dir), toy, out=out.parent / "other-seed",  # a loaded Run works as well as its folder
                     config=EvaluateConfig(n_resamples=1000, seed=7, figures=False))
    ci = lambda m: m["tasks"]["heading_angle"]["metrics"]["mae_deg"]["model"]["ci"]  # noqa: E731
    assert ci(other) != ci(again)
    assert other["tasks"]["heading_angle"]["metrics"]["mae_deg"]["model"]["value"] == \
        again["tasks"]["heading_angle"]["metrics"]["mae_deg"]["model"]["value"]


def _interrupt_prediction(monkeypatch, at_call: int) -> dict[str, int]:
    """Chunks of 8 views, and predict_arrays raising KeyboardInterrupt on its ``at_call``-th call; the
    returned counter holds the calls (set it past ``at_call`` for no more interruptions)."""
    import afford.evaluate as E
    import afford.evaluate.predict as P

    monkeypatch.setattr(E, "_CHUNK_VIEWS", 8)
    real = P.predict_arrays
    calls = {"n": 0}

    def flaky(run, images, *, batch_size=64):
        calls["n"] += 1
        if calls["n"] == at_call:
            raise KeyboardInterrupt
        return real(run, images, batch_size=batch_size)

    monkeypatch.setattr(P, "predict_arrays", flaky)
    return calls


def test_interrupted_prediction_resumes_from_its_chunks(monkeypatch, tmp_path, run_dir, toy):
    calls = _interrupt_prediction(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        evaluate(run_dir, toy, out=tmp_path / "rep", config=FAST)
    assert len(list((tmp_path / "rep" / ".partial").glob("chunk_*.npz"))) == 2
    n_chunks = -(-len(_test_rows(toy)) // 8)
    calls["n"] = 10  # no more interruptions
    resumed = evaluate(run_dir, toy, out=tmp_path / "rep", config=FAST)
    assert calls["n"] == 10 + n_chunks - 2  # the two saved chunks were not predicted again
    fresh = evaluate(run_dir, toy, out=tmp_path / "fresh", config=FAST)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "rep" / "predictions.parquet"),
                                  pd.read_parquet(tmp_path / "fresh" / "predictions.parquet"))
    assert resumed["tasks"] == fresh["tasks"]


def test_chunks_of_another_afford_version_are_predicted_again(monkeypatch, tmp_path, run_dir, toy):
    import afford

    calls = _interrupt_prediction(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        evaluate(run_dir, toy, out=tmp_path / "rep", config=FAST)
    assert len(list((tmp_path / "rep" / ".partial").glob("chunk_*.npz"))) == 1
    monkeypatch.setattr(afford, "__version__", afford.__version__ + ".post1")  # upgraded between the two runs
    calls["n"] = 10
    evaluate(run_dir, toy, out=tmp_path / "rep", config=FAST)
    assert calls["n"] == 10 + -(-len(_test_rows(toy)) // 8)  # every chunk predicted again, the saved one too


# --------------------------------------------------------------------------- human answers


def test_human_answers_are_compared_on_their_rows(tmp_path, run_dir, toy):
    rows = _test_rows(toy).iloc[::2]
    human = pd.DataFrame({
        "view_id": rows["view_id"],
        "intersection_ahead": rows["intersection_ahead"],  # a perfect human
        "num_lanes": rows["num_lanes"],
    })
    path = tmp_path / "human.csv"
    human.to_csv(path, index=False)
    metrics = evaluate(run_dir, toy, out=tmp_path / "rep", config=EvaluateConfig(n_resamples=1000, n_examples=0),
                       human=path)
    h = metrics["tasks"]["intersection_ahead"]["human"]
    assert h["n"] == int(rows["intersection_ahead"].notna().sum())
    assert h["metrics"]["accuracy"]["human"]["value"] == 1.0
    assert "human" not in metrics["tasks"]["heading_angle"]
    assert metrics["human"]["n_in_split"] == len(rows)
    assert "Human answers on" in (tmp_path / "rep" / "report.md").read_text()
    assert (tmp_path / "rep" / "figures" / "accuracy_bars.png").is_file()


def test_human_answers_are_scored_as_given_and_beside_the_documented_baseline():
    from afford.evaluate import _human_block
    from afford.evaluate.metrics import Baseline

    # a perfect human is perfect whatever threshold was tuned for the model's probabilities
    true = np.r_[np.zeros(20), np.ones(20)]
    zero = Baseline("wrong_way", "binary", 0.0, "train majority class", 10, 0.9)
    for th in (0.0, np.nextafter(1.0, 2.0), 0.3):
        h = _human_block("wrong_way", true, np.linspace(0, 1, 40), true.copy(), zero, None, FAST, th)
        assert h["metrics"]["balanced_accuracy"]["human"]["value"] == 1.0, th
    # lanes: the baseline's accuracy is the majority class's (1), its MAE the median class's (2)
    y = np.repeat([1.0, 2.0, 3.0], [45, 43, 12])
    lanes = Baseline("num_lanes", "ordinal", 2.0, "train median class", 100, 0.45, class_value=1.0)
    h = _human_block("num_lanes", y, y, y, lanes, None, FAST, 0.5)
    assert h["metrics"]["accuracy"]["baseline"] == pytest.approx(0.45)
    assert h["metrics"]["mae_lanes"]["baseline"] == pytest.approx((45 + 12) / 100)


def test_command_line_spells_out_every_setting_exactly():
    from afford.cli._evaluate import _parse_threshold
    from afford.evaluate import command_line

    config = EvaluateConfig(threshold=0.123456789, confidence=0.9)
    cmd = command_line("r", "d", "o", config)
    assert "--threshold 0.123456789" in cmd and "--confidence 0.9 " in cmd and "--batch-size 64 " in cmd
    assert _parse_threshold(cmd.split("--threshold ")[1].split()[0]) == config.threshold


def test_read_human_rejects_bad_files(tmp_path):
    p = tmp_path / "h.csv"
    p.write_text("view_id,num_lanes,wrong_way,heading_angle\na,2,0,350\nb,,1,-12.5\n")
    df = read_human(p)
    assert df.loc["a", "num_lanes"] == 2 and np.isnan(df.loc["b", "num_lanes"])
    assert df["heading_angle"].tolist() == [-10.0, -12.5]  # wrapped to (-180, 180]
    p.write_text("view_id,lanes\na,2\n")
    with pytest.raises(InputError, match=r"h.csv:1: unknown column\(s\) \['lanes'\]"):
        read_human(p)
    p.write_text("view_id,num_lanes\na,2\nb,4\n")
    with pytest.raises(InputError, match="h.csv:3: bad num_lanes value '4'"):
        read_human(p)
    p.write_text("view_id,wrong_way\na,1\na,0\n")
    with pytest.raises(InputError, match="h.csv:3: view_id 'a' appears twice"):
        read_human(p)
    with pytest.raises(DataNotFoundError, match="human-answers CSV not found"):
        read_human(tmp_path / "nope.csv")


# --------------------------------------------------------------------------- bad input


def test_bad_input_gives_one_clear_error_each(tmp_path, run_dir, toy):
    with pytest.raises(DataNotFoundError, match="no such run folder"):
        evaluate(tmp_path / "no-run", toy, out=tmp_path / "r", config=FAST)
    with pytest.raises(DataNotFoundError, match="dataset folder does not exist"):
        evaluate(run_dir, tmp_path / "no-ds", out=tmp_path / "r", config=FAST)
    with pytest.raises(InputError, match="unknown split 'tset'; choose from: train, val, test"):
        EvaluateConfig(split="tset")
    views = pd.read_parquet(toy / "views.parquet")
    no_test = tmp_path / "no-test"
    no_test.mkdir()
    (no_test / "images").symlink_to(toy / "images")
    views.assign(split=views["split"].replace("test", "val")).to_parquet(no_test / "views.parquet")
    with pytest.raises(DataNotFoundError, match=r"no views in split 'test' \(splits present: train, val\)"):
        evaluate(run_dir, no_test, out=tmp_path / "r", config=FAST)
    views.drop(columns="split").to_parquet(no_test / "views.parquet")
    with pytest.raises(InputError, match="no 'split' column"):
        evaluate(run_dir, no_test, out=tmp_path / "r", config=FAST)
    views.assign(split="test").to_parquet(no_test / "views.parquet")
    with pytest.raises(InputError, match="no 'train' views to fit the trivial baselines on; pass --baseline-dataset"):
        evaluate(run_dir, no_test, out=tmp_path / "r", config=FAST)
    res = evaluate(run_dir, no_test, out=tmp_path / "r", config=FAST, baseline_dataset=toy)
    assert res["n_baseline_train"] == int((views["split"] == "train").sum())


def test_a_run_without_its_checkpoint_or_with_another_models_gives_one_clear_error(tmp_path, run_dir, toy):
    import shutil

    no_ckpt, other = tmp_path / "no-ckpt", tmp_path / "other"
    for d in (no_ckpt, other):
        d.mkdir()
    shutil.copy(run_dir / "config.json", no_ckpt)
    with pytest.raises(DataNotFoundError, match=r"best\.pt: no such checkpoint"):
        evaluate(no_ckpt, toy, out=tmp_path / "r1", config=FAST)
    config = json.loads((run_dir / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "model": "paper"}))
    shutil.copy(run_dir / "best.pt", other)
    with pytest.raises(InputError, match="checkpoint is for model 'afford-net' but the run expects model 'paper'"):
        evaluate(other, toy, out=tmp_path / "r2", config=FAST)
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()  # no partial output


def test_a_file_given_as_the_run_says_so_in_every_command(tmp_path, toy, capsys):
    afile = tmp_path / "best.pt"  # a likely slip: the checkpoint instead of its run folder
    afile.write_bytes(b"x")
    commands = [
        ["evaluate", str(afile), "--dataset", str(toy), "--out", str(tmp_path / "r")],
        ["predict", str(afile), str(tmp_path / "view.jpg")],
        ["export", str(afile), "--onnx", str(tmp_path / "m.onnx")],
        ["kitti-heading", str(afile), str(tmp_path / "drive"), "--out", str(tmp_path / "k")],
    ]
    for args in commands:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert "best.pt: is a file, not a training run folder" in err and "\n" not in err, (args, err)
    with pytest.raises(InputError, match="is a file, not a training run folder"):
        evaluate(afile, toy, out=tmp_path / "r", config=FAST)


def test_cli_errors_are_one_line_exit_2(tmp_path, run_dir, toy, capsys):
    assert main(["evaluate", str(tmp_path / "nope"), "--dataset", str(toy), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("afford: error:") and "no such run folder" in err and "\n" not in err
    assert main(["evaluate", str(run_dir), "--dataset", str(toy), "--out", str(tmp_path / "r"), "--split", "dev"]) == 2
    assert "unknown split 'dev'" in capsys.readouterr().err
    assert main(["predict", str(run_dir), str(tmp_path / "missing.jpg")]) == 2
    assert "missing.jpg: image not found" in capsys.readouterr().err
    (tmp_path / "junk.jpg").write_bytes(b"not a jpeg")
    assert main(["predict", str(run_dir), str(tmp_path / "junk.jpg")]) == 2
    assert "junk.jpg: cannot decode image" in capsys.readouterr().err


# --------------------------------------------------------------------------- predict, export, compare


def test_predict_prints_one_json_object_per_image(run_dir, toy, capsys):
    rows = _test_rows(toy).iloc[:2]
    paths = [str(toy / p) for p in rows["image"]]
    assert main(["predict", str(run_dir), *paths]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    objs = [json.loads(line) for line in lines]
    assert [o["path"] for o in objs] == paths
    for o in objs:
        assert set(TASK_NAMES) <= o.keys()
        assert -180 < o["heading_angle"] <= 180 and o["num_lanes"] in (1, 2, 3)
        assert 0 <= o["wrong_way"] <= 1 and len(o["num_lanes_proba"]) == 3


def test_export_round_trips_through_onnxruntime(tmp_path, run_dir, toy, capsys):
    import onnx
    import onnxruntime as ort

    from afford.dataset.reader import decode_image, resize_images
    from afford.train import load_run

    path = tmp_path / "model.onnx"
    assert main(["export", str(run_dir), "--onnx", str(path)]) == 0
    assert "max abs diff" in capsys.readouterr().err
    model = onnx.load(str(path))
    assert model.opset_import[0].version >= 17
    assert {p.key for p in model.metadata_props} >= {"afford_tasks", "afford_input", "afford_train_config"}
    rows = _test_rows(toy).iloc[:5]
    images = np.stack([resize_images(decode_image(toy / p), 48) for p in rows["image"]])
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    got = dict(zip(names, session.run(None, {"image": images.astype(np.float32) / 255.0}), strict=True))
    want = load_run(run_dir).predict(images)
    for task in TASK_NAMES:
        if task == "heading_angle":
            diff = np.abs((got[task] - want[task] + 180) % 360 - 180)
        else:
            diff = np.abs(got[task].astype(np.float64) - want[task])
        assert diff.max() < 1e-3, task
    assert main(["export", str(run_dir), "--onnx", str(tmp_path / "m16.onnx"), "--opset", "16"]) == 2
    assert not (tmp_path / "m16.onnx").exists()


def test_compare_runs_makes_a_model_by_affordance_table(report, tmp_path, run_dir, toy, capsys):
    out, _ = report
    second = tmp_path / "rep2"
    evaluate(run_dir, toy, out=second, config=EvaluateConfig(split="val", n_resamples=1000, figures=False))
    table = compare_runs([out, second / "metrics.json"])
    lines = table.splitlines()
    assert lines[0].startswith("| report | run | model | split | HA MAE (deg) | DH balanced accuracy")
    body = [line for line in lines[2:] if line.startswith("|")]
    assert len(body) == 2
    assert body[0].startswith("| rep | run | afford-net | test |") and body[1].startswith("| rep2 | run | afford-net | val |")
    assert all(line.count("|") == lines[0].count("|") for line in body)
    assert main(["compare-runs", str(out), str(second)]) == 0
    assert capsys.readouterr().out.strip() == table
    with pytest.raises(DataNotFoundError, match="no metrics.json here"):
        compare_runs([tmp_path / "nothing"])


def test_predictions_line_up_with_their_views(report, run_dir, toy):
    from afford.dataset.reader import decode_image
    from afford.train import load_run

    out, _ = report
    preds = pd.read_parquet(out / "predictions.parquet").set_index("view_id")
    rows = _test_rows(toy).set_index("view_id")
    truth = rows.loc[preds.index, "heading_angle_deg"].to_numpy(dtype=np.float64, na_value=np.nan)
    np.testing.assert_array_equal(preds["heading_angle_true"].to_numpy(), truth)
    picked = preds.index[[0, len(preds) // 2, -1]]
    images = np.stack([decode_image(toy / rows.loc[v, "image"]) for v in picked])
    direct = load_run(run_dir).predict(images)
    for task in TASK_NAMES:
        # float32 through other batch sizes: a few ulps (1.5e-5 of 15.36 deg has been seen)
        np.testing.assert_allclose(preds.loc[picked, f"{task}_pred"].to_numpy(), direct[task], rtol=1e-5, atol=1e-5,
                                   err_msg=task)


def test_cli_evaluate_records_a_command_that_reproduces_it(tmp_path, run_dir, toy, capsys):
    import shlex

    out = tmp_path / "rep"
    argv = ["evaluate", str(run_dir), "--dataset", str(toy), "--out", str(out), "--resamples", "1000", "--no-figures"]
    assert main(argv) == 0
    assert "heading_angle: mae_deg model" in capsys.readouterr().err
    text = (out / "report.md").read_text()
    command = text.split("```sh\n", 1)[1].split("\n", 1)[0]
    assert command.startswith(f"afford evaluate {run_dir} --dataset {toy} --out {out} --split test --which best")
    first = json.loads((out / "metrics.json").read_text())
    assert main(shlex.split(command)[1:]) == 0
    assert json.loads((out / "metrics.json").read_text())["tasks"] == first["tasks"]
    assert (out / "report.md").read_text() == text


def test_rerun_into_the_same_folder_leaves_no_stale_figures(tmp_path, run_dir, toy):
    out = tmp_path / "rep"
    evaluate(run_dir, toy, out=out, config=EvaluateConfig(n_resamples=1000, n_examples=0))
    assert (out / "figures" / "heading_angle_scatter.png").is_file()
    metrics = evaluate(run_dir, toy, out=out, config=FAST)
    assert list((out / "figures").glob("*.png")) == [] and metrics["figures"] == {}
    assert "--no-figures" in metrics["command"] and "![" not in (out / "report.md").read_text()


def test_a_task_without_known_test_labels_is_reported_not_evaluated(tmp_path, run_dir, toy):
    views = pd.read_parquet(toy / "views.parquet")
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "images").symlink_to(toy / "images")
    views["bike_lane"] = views["bike_lane"].mask(views["split"] == "test")  # unknown on every test view
    views.to_parquet(ds / "views.parquet")
    metrics = evaluate(run_dir, ds, out=tmp_path / "rep", config=FAST)
    res = metrics["tasks"]["bike_lane"]
    assert "no view of split 'test' has a known label" in res["skipped"]
    assert res["n_unknown"] == int((views["split"] == "test").sum())
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| bike_lane | 0 | - | not evaluated (no view" in text and "Not evaluated: no view" in text
    assert compare_runs([tmp_path / "rep"]).splitlines()[2].endswith("| - |")


# --------------------------------------------------------------------------- thresholds tuned on val


def test_best_threshold_maximises_balanced_accuracy():
    from afford.evaluate import best_threshold

    rng = np.random.default_rng(0)
    true = (rng.random(400) < 0.1).astype(float)  # a rare positive class, as wrong way is
    proba = np.clip(0.05 + 0.25 * true + rng.normal(0, 0.06, 400), 0, 1)  # ranks well, never reaches 0.5
    t = best_threshold(true, proba)
    assert 0.1 < t < 0.4

    def bal(th):
        p = proba >= th
        return 0.5 * (p[true == 1].mean() + (~p[true == 0]).mean())

    grid = np.unique(np.r_[proba, proba - 1e-9, 0.5, 1.0])
    assert bal(t) == pytest.approx(max(bal(g) for g in grid))
    assert bal(t) > bal(0.5) + 0.3  # 0.5 predicts no positive at all here
    assert best_threshold(np.zeros(5), np.linspace(0, 1, 5)) == 0.5  # one class: nothing to tune
    assert best_threshold(np.array([0, 0, 1, 1.0]), np.array([0.1, 0.2, 0.8, 0.9])) == 0.5  # ties -> nearest 0.5
    # saturated probabilities (float32 sigmoid reaches exactly 1.0): "never 1" must stay never 1
    anti_true, anti_proba = np.array([1, 1, 0, 0.0]), np.array([0.0, 0.0, 1.0, 1.0])
    assert not (anti_proba >= best_threshold(anti_true, anti_proba)).any()


def test_threshold_val_is_tuned_on_val_and_applied_to_test(tmp_path, run_dir, toy, capsys):
    from afford.evaluate import best_threshold

    out = tmp_path / "rep"
    metrics = evaluate(run_dir, toy, out=out, config=EvaluateConfig(n_resamples=1000, figures=False, threshold="val"))
    val_preds = evaluate(run_dir, toy, out=tmp_path / "val", config=EvaluateConfig(n_resamples=1000, figures=False,
                                                                                  split="val"))
    table = pd.read_parquet(tmp_path / "val" / "predictions.parquet")
    for task, th in metrics["thresholds"].items():
        have = table[f"{task}_true"].notna()
        assert th == pytest.approx(best_threshold(table.loc[have, f"{task}_true"], table.loc[have, f"{task}_pred"]))
    assert val_preds["thresholds"] == {t: 0.5 for t in metrics["thresholds"]}
    test = pd.read_parquet(out / "predictions.parquet")
    task = "wrong_way"
    have = test[f"{task}_true"].notna()
    hard = test.loc[have, f"{task}_pred"] >= metrics["thresholds"][task]
    y = test.loc[have, f"{task}_true"] == 1
    expected = 0.5 * (hard[y].mean() + (~hard[~y]).mean())
    assert metrics["tasks"][task]["metrics"]["balanced_accuracy"]["model"]["value"] == pytest.approx(expected, abs=1e-9)
    assert "tuned per task for balanced accuracy on the val split" in (out / "report.md").read_text()
    assert not (out / ".partial-val").exists()
    with pytest.raises(InputError, match="val split"):
        evaluate(run_dir, toy, out=tmp_path / "bad", config=EvaluateConfig(split="val", threshold="val"))
    # the same dataset named another way, or another build of the same panoramas, is refused too
    twin = tmp_path / "twin"
    twin.mkdir()
    (twin / "images").symlink_to(toy / "images")
    (twin / "views.parquet").symlink_to(toy / "views.parquet")
    for base in (toy.resolve(), twin):
        with pytest.raises(InputError, match=r"would tune on \d+ panoramas of the evaluated split 'val'"):
            evaluate(run_dir, toy, out=tmp_path / "bad", baseline_dataset=base,
                     config=EvaluateConfig(split="val", threshold="val"))
    assert main(["evaluate", str(run_dir), "--dataset", str(toy), "--out", str(tmp_path / "c"), "--threshold",
                 "often", "--no-figures"]) == 2
    assert "--threshold must be" in capsys.readouterr().err


def test_an_out_that_cannot_be_a_folder_or_a_bad_cluster_fails_first_and_writes_nothing(tmp_path, run_dir, toy,
                                                                                         capsys):
    (tmp_path / "afile").write_text("x")
    for out in (tmp_path / "afile", tmp_path / "afile" / "rep"):
        with pytest.raises(InputError, match="--out"):
            evaluate(run_dir, toy, out=out, config=FAST)
        assert main(["evaluate", str(run_dir), "--dataset", str(toy), "--out", str(out), "--resamples", "1000"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("afford: error:") and "\n" not in err
    assert (tmp_path / "afile").read_text() == "x"
    views = pd.read_parquet(toy / "views.parquet")
    no_pano = tmp_path / "no-pano"
    no_pano.mkdir()
    (no_pano / "images").symlink_to(toy / "images")
    views.drop(columns="pano_id").to_parquet(no_pano / "views.parquet")
    with pytest.raises(InputError, match="--cluster pano needs a 'pano_id' column"):
        evaluate(run_dir, no_pano, out=tmp_path / "r", config=EvaluateConfig(n_resamples=1000, cluster="pano"))
    assert not (tmp_path / "r").exists()  # refused before any prediction or output


def test_a_dataset_without_pano_id_is_evaluated_by_view(tmp_path, run_dir, toy):
    # pano_id is optional (views without it are resampled one by one): the training-overlap check too
    views = pd.read_parquet(toy / "views.parquet")
    no_pano = tmp_path / "no-pano"
    no_pano.mkdir()
    (no_pano / "images").symlink_to(toy / "images")
    views.drop(columns="pano_id").to_parquet(no_pano / "views.parquet")
    metrics = evaluate(run_dir, no_pano, out=tmp_path / "r", config=FAST)
    assert metrics["bootstrap"] == "view"
    assert metrics["training_overlap"][0]["n_evaluated_panoramas"] == len(_test_rows(toy))


def test_compare_runs_says_when_rows_are_not_comparable_and_refuses_foreign_json(report, tmp_path, capsys):
    out, metrics = report
    other = {**metrics, "dataset": {**metrics["dataset"], "path": "elsewhere", "views_sha256": "f" * 64},
             "config": {**metrics["config"], "confidence": 0.9}}
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "metrics.json").write_text(json.dumps(other))
    same = compare_runs([out, out / "metrics.json"])
    assert "Not comparable" not in same and "different levels" not in same and "the 95% CI" in same
    table = compare_runs([out, tmp_path / "other"])
    assert "**Not comparable across rows**" in table and "other on `elsewhere`" in table
    assert "**CIs of different levels**: 95% for rep; 90% for other." in table
    assert "each report's CI of model - baseline" in table
    for name, text in (("list", "[]"), ("no-run", '{"tasks": {}}'), ("bad-task", json.dumps(
            {**metrics, "tasks": {"heading_angle": {"primary_metric": "mae"}}}))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(text)
        with pytest.raises(InputError, match="not a metrics.json written by `afford evaluate`"):
            compare_runs([out, tmp_path / name])
        assert main(["compare-runs", str(out), str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("afford: error:") and "\n" not in err


def test_report_tables_name_the_confidence_level_used(report):
    from afford.evaluate.report import render_report

    _, metrics = report
    text = render_report({**metrics, "config": {**metrics["config"], "confidence": 0.9}})
    assert "95% CI" not in text
    assert "| affordance | n | primary metric | model [90% CI] | baseline [90% CI] | beats baseline |" in text
    assert "| metric | model [90% CI] | baseline [90% CI] | model - baseline [90% CI] | beats baseline |" in text
    assert "- confidence intervals: 90% percentile bootstrap" in text
    assert "97.5% percentile" in render_report({**metrics, "config": {**metrics["config"], "confidence": 0.975}})


def test_the_console_gives_no_verdict_where_the_report_has_no_interval(tmp_path, run_dir, toy, capsys):
    # every test view in one panorama: no clustered interval, so report.md says "too few to judge";
    # the console said "does NOT beat baseline" for the same task
    views = pd.read_parquet(toy / "views.parquet")
    views.loc[views["split"] == "test", "pano_id"] = "one-pano"
    one = tmp_path / "one-pano"
    one.mkdir()
    (one / "images").symlink_to(toy / "images")
    views.to_parquet(one / "views.parquet")
    argv = ["evaluate", str(run_dir), "--dataset", str(one), "--baseline-dataset", str(toy),
            "--out", str(tmp_path / "rep"), "--resamples", "1000", "--no-figures"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "heading_angle: mae_deg model" in err and "too few to judge" in err
    assert "does NOT beat" not in err and "beats baseline" not in err


def test_a_rerun_after_a_kill_mid_write_leaves_no_temporary_file(tmp_path, run_dir, toy):
    # SIGKILL while predictions.parquet, metrics.json, report.md or a figure was written left its
    # .<name>.*.tmp in the report folder: the rerun that completed the report kept it
    out = tmp_path / "rep"
    (out / "figures").mkdir(parents=True)
    for name in (".predictions.parquet.k1ll3d.tmp", ".metrics.json.k1ll3d.tmp", ".report.md.k1ll3d.tmp",
                 "figures/.heading_angle_scatter.png.k1ll3d.tmp"):
        (out / name).write_bytes(b"half written")
    evaluate(run_dir, toy, out=out, config=FAST)
    assert not list(out.rglob(".*.tmp")) and (out / "metrics.json").is_file()
