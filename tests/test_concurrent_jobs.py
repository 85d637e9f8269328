"""Review s21b: two afford jobs started at once on the same folder (two terminals, a re-launched cluster job).

The accepted outcomes are: the second job waits for the first, or is refused with one clear error
(:class:`afford._errors.AffordError`, exit 2 on the command line), or both finish and the folder holds
correct, consistent outputs. Never a traceback (a bare OSError / pyarrow error), nor a folder whose
files come from two different jobs.

Every test uses a deterministic interleaving: job A runs in a thread and is held at a chosen point
(only in that thread), job B runs in another thread meanwhile; B is given a few seconds (long enough
to finish on these tiny inputs), then A is released. A fix that makes B wait on a lock passes (B is
still blocked when A is released, and finishes after it), and so does one that refuses B.
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from afford._errors import AffordError  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

B_GRACE_S = 4.0  # B finishes well within this on the tiny inputs below, unless it waits on A


class _Held:
    """Hold the thread named ``job-A`` once at the point where :meth:`point` is called."""

    def __init__(self) -> None:
        self.reached = threading.Event()
        self.release = threading.Event()
        self.used = False

    def point(self) -> None:
        if threading.current_thread().name == "job-A" and not self.used:
            self.used = True
            self.reached.set()
            assert self.release.wait(60), "job A was never released"


def _interleave(held: _Held, job_a, job_b) -> tuple[object, object, bool]:
    """Run ``job_a`` until it reaches ``held``, run ``job_b`` meanwhile, then let A go on.

    Returns (outcome of A, outcome of B, whether B ended while A was held); an outcome is the job's
    return value or the exception it raised."""
    outcome: dict[str, object] = {}

    def runner(name, fn):
        def go():
            try:
                outcome[name] = fn()
            except BaseException as exc:  # noqa: BLE001 - reported by the test
                outcome[name] = exc
        return threading.Thread(target=go, name=f"job-{name}", daemon=True)

    ta, tb = runner("A", job_a), runner("B", job_b)
    ta.start()
    while not held.reached.wait(0.05) and ta.is_alive():
        pass
    if not held.reached.is_set():
        ta.join(60)
        raise AssertionError(f"job A never reached its hold point: {outcome.get('A')!r}")
    tb.start()
    tb.join(B_GRACE_S)
    b_done_while_a_held = not tb.is_alive()
    held.release.set()
    ta.join(120)
    tb.join(120)
    assert not ta.is_alive() and not tb.is_alive(), "a job hangs"
    return outcome["A"], outcome["B"], b_done_while_a_held


def _ok_or_clear_refusal(outcome: object, who: str) -> None:
    if isinstance(outcome, BaseException) and not isinstance(outcome, AffordError):
        raise AssertionError(f"job {who} failed with {type(outcome).__name__}: {outcome}: a traceback, or a "
                             "line about another job's temporary file, not a clear refusal") from outcome


# ----------------------------------------------------------------------------------- build-dataset
def test_two_builds_into_one_out_neither_crashes_and_the_dataset_is_whole(tmp_path):
    """Two `afford build-dataset` runs with the same arguments into one --out (a re-launched job).

    Observed with two real CLI processes (200 panoramas, 4 chunks): in 4 of 7 tries one of them ended
    with a pyarrow ``FileNotFoundError: OUT/.build/part-000000.parquet`` traceback (the other's
    ``_finish`` had removed ``.build``), once with ``afford: error: OUT/.dataset.json.XXXX.tmp: No such
    file or directory`` (the other's start removed its temporary file), once refused as "output folder
    exists and is not an afford dataset". There is no lock on a dataset folder."""
    from afford.dataset.builder import BuildConfig, build_dataset
    from afford.imagery.local import LocalFolderSource
    from afford.osm import RoadNetwork
    from osm_fixtures import OsmBuilder, tee_junction
    from test_dataset import make_folder

    b = OsmBuilder()
    tee_junction(b)
    osm = b.write(tmp_path / "map.osm")
    folder = make_folder(tmp_path / "panos", 12)
    network = RoadNetwork.from_file(osm)
    config = BuildConfig(yaw_offsets_deg=(0.0, 180.0), chunk_panos=4)  # 3 chunks
    out = tmp_path / "ds"
    held = _Held()

    def job_a():
        return build_dataset(LocalFolderSource(folder), network, out, config, provenance={"osm": "map"},
                             progress=lambda done, total: held.point())  # held after its first chunk

    def job_b():
        return build_dataset(LocalFolderSource(folder), network, out, config, provenance={"osm": "map"})

    a, b_out, _ = _interleave(held, job_a, job_b)
    _ok_or_clear_refusal(a, "A")
    _ok_or_clear_refusal(b_out, "B")
    assert not (isinstance(a, BaseException) and isinstance(b_out, BaseException)), "neither build finished"
    views = pd.read_parquet(out / "views.parquet")
    assert len(views) == 24 and not views["view_id"].duplicated().any()
    assert all((out / p).is_file() for p in views["image"])
    assert json.loads((out / "dataset.json").read_text())["state"] == "complete"


# ------------------------------------------------------------------------------------------- split
def test_split_json_never_describes_the_other_jobs_views_parquet(tmp_path):
    """Two `afford split` runs with different options on one dataset.

    ``_write_split`` renamed its views.parquet, then hashed whatever views.parquet was there *then*
    into split.json. When the other split's views.parquet landed in between,
    split.json records job A's config and counts with job B's hash, so ``read_split_config`` (and
    through it evaluate's ``dataset.split_config`` in metrics.json) reports A's split for B's table:
    e.g. "by latitude" for a table split by longitude, and counts that are not the table's."""
    import afford.dataset.split as split_mod
    from afford.dataset.split import SplitConfig, assign_splits, read_split_config, split_dataset
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "toy", 60, seed=1, size=16)
    views = pd.read_parquet(ds / "views.parquet")
    # the toy's random positions: spread them out so that both splits below leave every side non-empty
    rng = np.random.default_rng(0)
    pano_ids = views["pano_id"].unique()
    lat = dict(zip(pano_ids, 37.70 + 0.05 * rng.random(len(pano_ids)), strict=True))
    lon = dict(zip(pano_ids, -122.45 + 0.05 * rng.random(len(pano_ids)), strict=True))
    views["lat"], views["lon"] = views["pano_id"].map(lat), views["pano_id"].map(lon)
    views.drop(columns="split").to_parquet(ds / "views.parquet", index=False)
    cfg_a = SplitConfig(by="latitude", buffer_m=0.0)
    cfg_b = SplitConfig(by="longitude", buffer_m=0.0, reverse=True)

    held = _Held()
    real_write = split_mod.write_json_atomic

    def held_write(path, obj):
        if path.name == "split.json":
            held.point()  # job A: its views.parquet is in place, split.json not yet written
        return real_write(path, obj)

    split_mod.write_json_atomic = held_write
    try:
        a, b_out, _ = _interleave(held, lambda: split_dataset(ds, cfg_a), lambda: split_dataset(ds, cfg_b))
    finally:
        split_mod.write_json_atomic = real_write
    _ok_or_clear_refusal(a, "A")
    _ok_or_clear_refusal(b_out, "B")

    table = pd.read_parquet(ds / "views.parquet")
    described = read_split_config(ds / "split.json")
    if described is None:  # a split.json that says it belongs to another views.parquet: documented as ignored
        return
    panos = table.groupby("pano_id", sort=True)[["lat", "lon", "split"]].first()
    expected = assign_splits(panos["lat"].to_numpy(), panos["lon"].to_numpy(), SplitConfig(**described))
    assert (panos["split"].astype(str).to_numpy() == np.asarray(expected, dtype=str)).all(), (
        f"split.json says {described['by']} (reverse={described['reverse']}), but views.parquet holds the other "
        "job's split")
    counts = json.loads((ds / "split.json").read_text())["counts"]["views"]
    assert counts == {k: int(v) for k, v in table["split"].value_counts().sort_index().items()}


# ------------------------------------------------------------------------------------ train / evaluate
def _tiny_config(**kw):
    from afford.train import TrainConfig

    base = {"model": "afford-net", "input_size": 32, "epochs": 1, "batch_size": 16, "augment": "none",
            "device": "cpu", "precision": "fp32", "checkpoint_minutes": 0.0}
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """A toy dataset and a one-epoch afford-net run on it (32 px)."""
    from afford.dataset.synthetic import make_toy_dataset
    from afford.train import train

    root = tmp_path_factory.mktemp("s21b_run")
    ds = make_toy_dataset(root / "toy", 100, seed=3, size=32)
    run = root / "run"
    train(ds, _tiny_config(), run, progress=False)
    return ds, run


def test_a_resumed_training_beside_a_live_one_does_not_kill_it(toy_run, tmp_path):
    """`afford train --resume` into the --out a training is still writing (a cluster job re-launched).

    Nothing locks a run folder: B's ``_prepare_run_dir`` calls ``remove_stale_temps`` on A's live
    folder and deletes the checkpoint A is writing (``.best.pt.XXXX.tmp``); A then dies with
    ``FileNotFoundError`` at its rename (``afford: error: RUN/.best.pt.XXXX.tmp: No such file or
    directory``), after B has trained the same run a second time into the same files (two tfevents
    writers in tb/). Two real CLI processes both with --resume both ran the whole run into one folder."""
    import torch

    import afford.train.run as run_mod
    from afford.train import load_run, train

    ds, _ = toy_run
    out = tmp_path / "run"
    held = _Held()
    real_save = torch.save

    def held_save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        held.point()  # job A: the checkpoint is in its temporary file, not yet renamed

    run_mod.torch.save = held_save
    try:
        a, b_out, _ = _interleave(held, lambda: train(ds, _tiny_config(epochs=2), out, progress=False),
                                  lambda: train(ds, _tiny_config(epochs=2), out, resume=True, progress=False))
    finally:
        run_mod.torch.save = real_save
    _ok_or_clear_refusal(a, "A")
    assert not isinstance(a, BaseException), f"the first training was killed by the second: {a!r}"
    _ok_or_clear_refusal(b_out, "B")
    loaded = load_run(out, which="last")
    assert loaded.epoch == 2
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["epoch"]) == [1, 1, 2, 2]
    assert not list(out.glob(".*.tmp"))


def test_two_evaluations_into_one_report_folder_leave_a_report_of_its_metrics(toy_run, tmp_path):
    """Two `afford evaluate` runs into one --out (here: --split test and --split val).

    Nothing locks a report folder, and predictions.parquet, metrics.json and report.md are three
    separate renames: A wrote metrics.json, B then wrote all three, A then wrote report.md. The folder
    ends with B's metrics.json (split val) and A's report.md (split test): the report does not say
    what metrics.json says."""
    import afford.evaluate as ev
    from afford.evaluate import EvaluateConfig, evaluate

    ds, run = toy_run
    out = tmp_path / "report"
    held = _Held()
    real_write = ev.write_json_atomic

    def held_write(path, obj):
        real_write(path, obj)
        if Path(path).name == "metrics.json":
            held.point()  # job A: metrics.json written, report.md not yet

    def job(split):
        cfg = EvaluateConfig(split=split, n_resamples=1000, figures=False, n_examples=0)
        return lambda: evaluate(run, ds, out=out, config=cfg, command=f"afford evaluate --split {split}")

    ev.write_json_atomic = held_write
    try:
        a, b_out, _ = _interleave(held, job("test"), job("val"))
    finally:
        ev.write_json_atomic = real_write
    _ok_or_clear_refusal(a, "A")
    _ok_or_clear_refusal(b_out, "B")
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    report = (out / "report.md").read_text(encoding="utf-8")
    said = f"{metrics['dataset']['n_split']} views in split `{metrics['split']}`, "
    said += f"{metrics['dataset']['n_split_labelled']} of them labelled"
    assert f"(split `{metrics['split']}`)" in report.splitlines()[0] and said in report, (
        f"metrics.json is of split {metrics['split']!r}, report.md is another job's: {report.splitlines()[0]}")
    preds = pd.read_parquet(out / "predictions.parquet")
    views = pd.read_parquet(ds / "views.parquet")
    split_ids = set(views.loc[(views["split"] == metrics["split"]) & (views["status"] == "ok"), "view_id"])
    assert set(preds["view_id"]) == split_ids


# ------------------------------------------------------------------------------------------- label
def test_two_label_writes_to_one_file_do_not_delete_each_others_temporary_files(tmp_path):
    """Two `afford label` runs writing one --out at the same time (same inputs, same labels).

    ``write_label_table`` starts with ``remove_stale_temps`` on the --out's folder, meant for a kill's
    leftovers; here it deletes the temporary CSV the other job is writing, which then fails with
    ``afford: error: OUT/.labels.csv.XXXX.tmp: No such file or directory`` (exit 2, about a file the
    user never named) although its labels were fine."""
    import afford.label.io as label_io
    from afford.label.io import read_label_config, write_label_table

    labels = pd.DataFrame({"view_id": ["a", "b"], "status": ["ok", "no_road"], "heading_angle_deg": [1.5, np.nan]})
    out = tmp_path / "labels.csv"
    config = {"label": {"x": 1}}
    held = _Held()
    real_sha = label_io.sha256_file

    def held_sha(path, *args, **kwargs):
        held.point()  # job A: its CSV is in its temporary file, about to be stamped and renamed
        return real_sha(path, *args, **kwargs)

    label_io.sha256_file = held_sha
    try:
        a, b_out, _ = _interleave(held, lambda: write_label_table(labels, out, config=config),
                                  lambda: write_label_table(labels, out, config=config))
    finally:
        label_io.sha256_file = real_sha
    _ok_or_clear_refusal(a, "A")
    _ok_or_clear_refusal(b_out, "B")
    assert not (isinstance(a, BaseException) and isinstance(b_out, BaseException)), (a, b_out)
    assert read_label_config(out)["label"] == {"x": 1}
    assert not list(tmp_path.glob(".*.tmp"))
