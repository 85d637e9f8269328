"""Example grids and the KITTI study's note: what a review found (each failed before its fix)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from afford.evaluate.metrics import angular_error_deg

pytestmark = pytest.mark.usefixtures("one_torch_thread")

sys.path.insert(0, str(Path(__file__).parent))
from test_kitti import FakeRun, make_drive  # noqa: E402
from test_predict_export import _write_run  # noqa: E402


def test_best_and_worst_example_rows_never_show_the_same_view(tmp_path, monkeypatch):
    """_task_figures picks "best" and "worst" one per panorama; with few panoramas in the split the best row
    walks deep into the error order and picks views that the worst row also shows (here the single worst
    view of the split, alone in its panorama, is shown as one of the three *best*)."""
    from afford.dataset.synthetic import make_toy_dataset
    from afford.evaluate import EvaluateConfig, evaluate
    from afford.evaluate import figures as F

    ds = make_toy_dataset(tmp_path / "ds", 200, seed=3, size=32)
    run = _write_run(tmp_path / "run", tasks=("heading_angle",))
    evaluate(run, ds, out=tmp_path / "first", config=EvaluateConfig(n_resamples=1000, figures=False))
    preds = pd.read_parquet(tmp_path / "first" / "predictions.parquet")
    err = angular_error_deg(preds["heading_angle_pred"].to_numpy(), preds["heading_angle_true"].to_numpy())
    worst_view = str(preds["view_id"].iloc[int(np.nanargmax(err))])

    # Three panoramas in the test split: the worst view alone in one, the others shared by two.
    views = pd.read_parquet(ds / "views.parquet")
    test = views.index[views["split"] == "test"]
    views.loc[test, "pano_id"] = ["pa" if i % 2 else "pb" for i in range(len(test))]
    views.loc[views["view_id"] == worst_view, "pano_id"] = "solo"
    views.to_parquet(ds / "views.parquet", index=False)

    grids = {}
    real = F.examples_grid

    def capture(rows, path, *, title):
        grids[Path(path).name] = {label: [caption.split("\n")[0] for _, caption in items] for label, items in rows}
        return real(rows, path, title=title)

    monkeypatch.setattr(F, "examples_grid", capture)
    evaluate(run, ds, out=tmp_path / "rep", config=EvaluateConfig(n_resamples=1000, n_examples=3))
    grid = grids["heading_angle_examples.png"]
    assert len(grid["best"]) == len(grid["worst"]) == 3
    assert worst_view in grid["worst"]
    assert worst_view not in grid["best"], grid  # the worst view of the split is shown as a "best" example
    assert not set(grid["best"]) & set(grid["worst"]), grid


def test_kitti_note_does_not_blame_the_turn_when_too_few_frames_are_the_reason(tmp_path):
    """Two frames 0.1 s apart while the car turns at 60 deg/s: the turn (6 deg) is above min_turn_deg 5,
    tracking is skipped because there are fewer than 3 frames, yet the note says the turn is below it."""
    from afford.evaluate.kitti import KittiHeadingConfig, kitti_heading_study, read_kitti_drive

    drive = read_kitti_drive(make_drive(tmp_path, n=2, bearing_rate_deg_s=60.0))
    _, summary = kitti_heading_study(FakeRun([0.0, 6.0]), drive, config=KittiHeadingConfig(min_turn_deg=5.0))
    assert summary["car_turn_deg"] >= 5.0 and summary["tracking"] is None
    note = summary["tracking_note"]
    assert "below min_turn_deg" not in note, note  # false: 6.00 deg is not below 5
