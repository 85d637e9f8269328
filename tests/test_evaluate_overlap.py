"""afford.evaluate.overlap: does a run's training data (its own and its --init-from chain's) cover the
places it is scored on? Datasets here are bare views.parquet files with positions and sides."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from afford.evaluate.overlap import overlap_warnings, training_overlap, training_sources
from osm_fixtures import latlon


def _dataset(root: Path, east_m: np.ndarray, split: list[str] | str) -> Path:
    """A views.parquet of one view per panorama on an east-west line (``east_m`` from the fixtures' origin)."""
    root.mkdir(parents=True)
    lat, lon = np.array([latlon(float(e), 0.0) for e in east_m]).T
    sides = [split] * len(east_m) if isinstance(split, str) else split
    pd.DataFrame({"view_id": [f"{root.name}{i}_00" for i in range(len(east_m))],
                  "pano_id": [f"{root.name}{i}" for i in range(len(east_m))],
                  "lat": lat, "lon": lon, "split": sides}).to_parquet(root / "views.parquet")  # fmt: skip
    return root


def _run(root: Path, dataset: Path | str, init_from: str = "") -> Path:
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"dataset": str(dataset), "init_from": init_from}))
    return root


def test_renders_of_the_test_area_in_pre_training_are_found(tmp_path):
    # The real dataset: train west (0..390 m), test east (500..890 m), 10 m apart.
    east = np.r_[np.arange(0, 400, 10.0), np.arange(500, 900, 10.0)]
    real = _dataset(tmp_path / "real", east, ["train"] * 40 + ["test"] * 40)
    test = pd.read_parquet(real / "views.parquet").query("split == 'test'")
    # Renders over the whole map, every 25 m, all in their own train split (a split of their own).
    leaky = _dataset(tmp_path / "leaky", np.arange(0, 900, 25.0), "train")
    clean = _dataset(tmp_path / "clean", np.arange(0, 430, 25.0), "train")  # the training area only
    pre_leaky, pre_clean = _run(tmp_path / "pre_leaky", leaky), _run(tmp_path / "pre_clean", clean)
    ft = _run(tmp_path / "ft", real, init_from=str(pre_leaky))

    rows = training_overlap(json.loads((ft / "config.json").read_text()), ft, test, radius_m=30.0)
    assert [r["run"] for r in rows] == [str(ft), str(pre_leaky)]
    assert rows[0]["n_near_training"] == 0 and rows[0]["n_training_panoramas"] == 40  # the split's own test area
    assert rows[1]["n_near_training"] == 40 and rows[1]["n_evaluated_panoramas"] == 40  # every test place rendered
    (warning,) = overlap_warnings(rows)
    assert warning.startswith(f"40 of the 40 evaluated panoramas lie within 30 m of a training panorama of {leaky}")

    ft_clean = _run(tmp_path / "ft_clean", real, init_from=str(pre_clean))
    rows = training_overlap(json.loads((ft_clean / "config.json").read_text()), ft_clean, test)
    assert [r["n_near_training"] for r in rows] == [0, 0] and overlap_warnings(rows) == []


def test_sources_follow_the_chain_and_say_what_they_cannot_find(tmp_path, monkeypatch):
    real = _dataset(tmp_path / "real", np.arange(0, 100, 10.0), "test")
    a = _run(tmp_path / "runs" / "a", tmp_path / "gone")  # its dataset was deleted
    b = _run(tmp_path / "runs" / "b", real, init_from="runs/a")  # relative, as older runs stored it
    monkeypatch.chdir(tmp_path / "runs")  # not the folder it was trained in: found as b's sibling
    srcs = training_sources(json.loads((b / "config.json").read_text()), b)
    assert [(s["run"], s["found"]) for s in srcs] == [(str(b), True), (str(a), False)]
    rows = training_overlap(json.loads((b / "config.json").read_text()), b, pd.read_parquet(real / "views.parquet"))
    assert rows[1]["n_near_training"] is None
    assert overlap_warnings(rows) == [f"training data of run {a} not found (dataset {tmp_path / 'gone'}): "
                                      "overlap with the evaluated places not checked"]  # fmt: skip
    c = _run(tmp_path / "runs" / "c", real, init_from=str(tmp_path / "nowhere"))
    assert training_sources({"dataset": str(real), "init_from": str(tmp_path / "nowhere")}, c)[-1] == {
        "run": str(tmp_path / "nowhere"), "dataset": "", "found": False}
    loop = _run(tmp_path / "runs" / "loop", real, init_from=str(tmp_path / "runs" / "loop"))  # ends, no hang
    assert len(training_sources(json.loads((loop / "config.json").read_text()), loop)) == 1


def test_views_without_pano_id_or_positions_are_checked_per_view_or_said_unchecked(tmp_path):
    # pano_id, lat and lon are optional in views.parquet: a dataset without pano_id is checked view by
    # view; one without positions cannot be checked, and the warning says so instead of a crash.
    train = _dataset(tmp_path / "train", np.arange(0, 100, 10.0), "train")
    run = _run(tmp_path / "run", train)
    config = json.loads((run / "config.json").read_text())
    near = pd.read_parquet(_dataset(tmp_path / "near", np.arange(5, 50, 10.0), "test") / "views.parquet")
    (row,) = training_overlap(config, run, near.drop(columns="pano_id"))
    assert (row["n_evaluated_panoramas"], row["n_near_training"]) == (5, 5)
    (row,) = training_overlap(config, run, near.drop(columns=["lat", "lon"]))
    assert row["n_near_training"] is None and row["n_evaluated_panoramas"] == 5
    (warning,) = overlap_warnings([row])
    assert "not checked" in warning and "lat/lon" in warning
    views = pd.read_parquet(train / "views.parquet")
    views.drop(columns="pano_id").to_parquet(train / "views.parquet")  # training views without pano_id
    (row,) = training_overlap(config, run, near)
    assert (row["n_training_panoramas"], row["n_near_training"]) == (10, 5)
    views.drop(columns=["lat", "lon"]).to_parquet(train / "views.parquet")  # nor positions: unchecked, not 0
    (row,) = training_overlap(config, run, near)
    assert row["n_near_training"] is None and row["n_training_panoramas"] is None


def test_a_training_dataset_resplit_since_training_is_flagged(tmp_path):
    # The overlap reads the training dataset's CURRENT train split: after a re-split (afford split
    # --like ...) that is not what the run trained on, and the report must say so.
    from afford.dataset.reader import views_hash

    east = np.arange(0, 200, 10.0)
    train = _dataset(tmp_path / "train", east, ["train"] * 10 + ["test"] * 10)
    run = _run(tmp_path / "run", train)
    config = {**json.loads((run / "config.json").read_text()), "dataset_hash": views_hash(train)}
    test = pd.read_parquet(train / "views.parquet").query("split == 'test'")
    (row,) = training_overlap(config, run, test)
    assert row["changed_since_training"] is False
    views = pd.read_parquet(train / "views.parquet")
    views.assign(split="test").to_parquet(train / "views.parquet")  # re-split after training
    (row,) = training_overlap(config, run, test)
    assert row["changed_since_training"] is True and row["n_near_training"] == 0
    (warning,) = overlap_warnings([row])
    assert f"dataset {train} changed since run {run} trained on it" in warning
