"""``afford demo`` end to end on a tiny scale: render, label, split, train, evaluate, report, resume."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("moderngl")


def test_demo_runs_and_resumes(tmp_path, helsinki_pbf, needs_gl):
    from afford.cli._demo import run_demo

    out = tmp_path / "demo"
    metrics = run_demo(out, quick=True, minutes=0.15, panoramas=40)
    assert (out / "report.md").is_file() and (out / "report" / "metrics.json").is_file()
    assert set(metrics["tasks"]) == {
        "heading_angle", "drivable_heading", "intersection_ahead", "distance_to_intersection",
        "num_lanes", "wrong_way", "bike_lane",
    }
    text = (out / "report.md").read_text()
    assert "report/figures/" in text and "## Summary" in text
    built = json.loads((out / "dataset" / "dataset.json").read_text())
    assert built["state"] == "complete" and built["counts"]["panoramas"] == 40
    # A rerun resumes: the dataset is not rebuilt and the run continues from its last checkpoint.
    mtime = (out / "dataset" / "views.parquet").stat().st_mtime_ns
    run_demo(out, quick=True, minutes=0.1, panoramas=40)
    assert (out / "dataset" / "views.parquet").stat().st_mtime_ns == mtime


def test_demo_refuses_unknown_markings_before_writing(tmp_path, capsys):
    from afford.cli import main

    assert main(["demo", "--out", str(tmp_path / "d"), "--markings", "uk"]) == 2
    assert "--markings must be one of us, eu, fi, got 'uk'" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_demo_summary_flags_a_class_share_shift():
    from rich.console import Console

    from afford.cli._demo import _print_summary

    entry = {"model": {"value": 0.52, "ci": [0.47, 0.57]}, "baseline": {"value": 0.83}, "beats_baseline": True}
    res = {"primary_metric": "mae_lanes", "metrics": {"mae_lanes": entry}, "n_evaluated": 1236, "kind": "ordinal",
           "prediction_spread": {"collapsed": False}, "class_shift": 0.27}
    console = Console(record=True, width=200)
    _print_summary({"tasks": {"num_lanes": res}}, console)
    assert "yes (class shares shift 0.27: see report)" in console.export_text()
    console = Console(record=True, width=200)
    _print_summary({"tasks": {"num_lanes": {**res, "class_shift": 0.05}}}, console)
    assert "shift" not in console.export_text()


def test_the_demo_report_records_every_option_it_was_run_with(tmp_path, monkeypatch):
    # The report's "Reproduce with" line must give the same demo: markings, panoramas and training time
    # included (`afford demo --markings eu --out demo-eu` is not `afford demo --out demo-eu`).
    import pandas as pd

    from afford.cli._demo import run_demo

    out = tmp_path / "demo eu"
    (out / "dataset").mkdir(parents=True)
    pd.DataFrame({"view_id": ["a"], "split": ["train"]}).to_parquet(out / "dataset" / "views.parquet")
    (out / "dataset" / "split.json").write_text("{}")
    seen = {}

    def fake_evaluate(run_dir, data, *, out, config, command):
        seen["command"] = command
        out.mkdir(parents=True)
        (out / "report.md").write_text("# report\n![x](figures/x.png)\n")
        return {"tasks": {}}

    _fake_demo_stages(monkeypatch, fake_evaluate)
    run_demo(out, quick=True, minutes=0.5, panoramas=40, markings="eu")
    assert seen["command"] == f"afford demo --quick --out '{out}' --train-minutes 0.5 --panoramas 40 --markings eu"
    assert (out / "report.md").read_text() == "# report\n![x](report/figures/x.png)\n"


def test_a_demo_killed_between_the_split_and_split_json_splits_again(tmp_path, monkeypatch):
    # split_dataset renames views.parquet (with its split column) before it writes split.json: a kill in
    # between left a dataset the rerun took as split, so split.json never came and metrics.json's
    # dataset.split_config was null
    import pandas as pd

    import afford.dataset.split
    from afford.cli._demo import run_demo

    out = tmp_path / "demo"
    (out / "dataset").mkdir(parents=True)
    pd.DataFrame({"view_id": ["a"], "split": ["train"]}).to_parquet(out / "dataset" / "views.parquet")
    splits = []

    def fake_evaluate(run_dir, data, *, out, config, command):
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text("# report\n")
        return {"tasks": {}}

    _fake_demo_stages(monkeypatch, fake_evaluate)

    def fake_split(data, config):
        splits.append(config)
        (data / "split.json").write_text("{}")
        return {"views": {}}

    monkeypatch.setattr(afford.dataset.split, "split_dataset", fake_split)
    run_demo(out, quick=True, minutes=0.5, panoramas=40)
    assert len(splits) == 1 and splits[0].by == "block" and splits[0].seed == 0
    run_demo(out, quick=True, minutes=0.5, panoramas=40)  # split.json there now: not split again
    assert len(splits) == 1


def _fake_demo_stages(monkeypatch, fake_evaluate) -> None:
    """Replace the demo's map, source, build, training and evaluation with stand-ins (the split stays real
    unless a test replaces it too), so a test checks the demo's own bookkeeping in milliseconds."""
    import types

    import afford.dataset.builder
    import afford.evaluate
    import afford.osm
    import afford.synth
    import afford.train

    class FakeSource:
        def __init__(self, *args, **kwargs):
            pass

        def describe(self):
            return {}

        def __len__(self):
            return 1

    monkeypatch.setattr(afford.osm.RoadNetwork, "from_file", staticmethod(lambda path: None))
    monkeypatch.setattr(afford.synth, "SynthSource", FakeSource)
    monkeypatch.setattr(afford.dataset.builder, "build_dataset",
                        lambda *a, **k: types.SimpleNamespace(views=1, panoramas=1))
    monkeypatch.setattr(afford.train, "train", lambda *a, **k: None)
    monkeypatch.setattr(afford.evaluate, "evaluate", fake_evaluate)
