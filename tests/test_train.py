"""afford.train: a tiny run learns, resume is exact, DDP agrees, time limits and bad input, load_run's contract."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import time

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from afford._errors import DataNotFoundError, InputError
from afford.cli import main
from afford.dataset.reader import ImageCache, label_arrays
from afford.dataset.synthetic import make_toy_dataset
from afford.models import AffordanceModel, Heads, register_model
from afford.train import TrainConfig, load_checkpoint, load_run, train
from afford.train.augment import build_augmentation
from afford.train.precise_bn import recompute_bn_stats
from afford.train.run import build_model


@register_model("test-tiny-nobn", input_size=32)
def _tiny_nobn(*, tasks, input_size, loss):
    """Two convolutions, no BatchNorm: with it, DDP must match one process on the same global batch exactly."""
    trunk = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2), nn.ReLU(), nn.Conv2d(8, 16, 3, stride=2), nn.ReLU(),
                          nn.AdaptiveAvgPool2d(2), nn.Flatten())  # fmt: skip
    return AffordanceModel(name="test-tiny-nobn", trunk=trunk, heads=Heads(64, tasks, loss), input_size=input_size)


@register_model("test-tiny-slowbn", input_size=32)
def _tiny_slowbn(*, tasks, input_size, loss):
    """A BatchNorm with Keras momentum 0.99 (the ``paper`` model's): its running statistics lag for many steps."""
    trunk = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2), nn.BatchNorm2d(8, momentum=0.01), nn.ReLU(),
                          nn.Conv2d(8, 16, 3, stride=2), nn.BatchNorm2d(16, momentum=0.01), nn.ReLU(),
                          nn.AdaptiveAvgPool2d(2), nn.Flatten())  # fmt: skip
    return AffordanceModel(name="test-tiny-slowbn", trunk=trunk, heads=Heads(64, tasks, loss), input_size=input_size)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """60 views at 32 px: for the mechanics (resume, limits, errors)."""
    return make_toy_dataset(tmp_path_factory.mktemp("small"), 60, seed=3, size=32)


def _cfg(**kw) -> TrainConfig:
    base = {"model": "afford-net", "input_size": 32, "epochs": 2, "batch_size": 8, "lr": 1e-3, "seed": 0,
            "deterministic": True, "checkpoint_every": 3, "checkpoint_minutes": 0}  # fmt: skip
    return TrainConfig(**{**base, **kw})


def _weights(path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def full_run(small, tmp_path_factory):
    """The uninterrupted reference run (label-safe augmentation on, so per-step randomness matters)."""
    out = tmp_path_factory.mktemp("full") / "run"
    result = train(small, _cfg(), out, progress=False)
    return out, result


# ----------------------------------------------------------------------------- learning


def _val_scores(run_dir, dataset):
    run = load_run(run_dir)
    cache = ImageCache(dataset, progress=False)
    split = cache.views["split"].to_numpy()
    rows = np.flatnonzero(split == "val")
    pred = run.predict(np.asarray(cache.array[rows]))
    labels = label_arrays(cache.views, run.tasks)
    model_s, base_s = {}, {}
    for t in run.tasks:
        y, k = labels[t]
        train_y, val_y, p = y[(split == "train") & k], y[rows][k[rows]], pred[t][k[rows]]
        if t == "heading_angle":
            r = np.deg2rad(train_y)
            mean = np.rad2deg(np.arctan2(np.sin(r).mean(), np.cos(r).mean()))
            circ = lambda a, y=val_y: np.mean(np.abs((a - y + 180.0) % 360.0 - 180.0))  # noqa: E731
            model_s[t], base_s[t] = -circ(p), -circ(mean)
        elif t == "distance_to_intersection":
            model_s[t], base_s[t] = -np.mean(np.abs(p - val_y)), -np.mean(np.abs(np.median(train_y) - val_y))
        elif t == "num_lanes":
            vals, counts = np.unique(train_y, return_counts=True)
            model_s[t], base_s[t] = np.mean(p == val_y), np.mean(vals[counts.argmax()] == val_y)
        else:
            model_s[t], base_s[t] = np.mean((p >= 0.5) == (val_y >= 0.5)), np.mean(float(train_y.mean() >= 0.5) == val_y)
    return model_s, base_s


def test_a_tiny_run_beats_the_trivial_baseline(tmp_path):
    ds = make_toy_dataset(tmp_path / "toy", 320, seed=11, size=64)
    cfg = TrainConfig(model="afford-net", input_size=64, epochs=6, batch_size=16, lr=1e-3, augment="none", seed=0)
    result = train(ds, cfg, tmp_path / "run", progress=False)
    assert result.epochs_done == 6 and not result.stopped_early
    model_s, base_s = _val_scores(tmp_path / "run", ds)
    # The easy tasks (vanishing point, lane lines, edge colour, crossing row) after 6 short epochs;
    # intersection_ahead and bike_lane need longer runs (see bench/design_afford_net.py).
    for task in ("heading_angle", "drivable_heading", "num_lanes", "wrong_way", "distance_to_intersection"):
        assert model_s[task] > base_s[task], (task, model_s[task], base_s[task])
    assert -model_s["heading_angle"] < 0.75 * -base_s["heading_angle"]  # heading MAE well under the baseline's


def test_run_folder_holds_the_contract_files(full_run):
    out, result = full_run
    assert {"config.json", "best.pt", "last.pt", "metrics.csv", "tb"} <= {p.name for p in out.iterdir()}
    ckpt = load_checkpoint(out / "last.pt")
    assert {"model", "optimizer", "epoch", "step", "rng", "config"} <= set(ckpt)
    assert ckpt["epoch"] == 2 and ckpt["batch_in_epoch"] == 0 and ckpt["step"] == result.step
    cfg = TrainConfig.load(out / "config.json")
    assert cfg.model == "afford-net" and cfg.input_size == 32 and len(cfg.dataset_hash) == 64
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["split"]) == ["train", "val", "train", "val"] and list(metrics["epoch"]) == [1, 1, 2, 2]
    assert {"loss_heading_angle", "loss_bike_lane", "total"} <= set(metrics.columns)
    assert any((out / "tb").iterdir())


def test_load_run_predicts_in_label_units(full_run, small):
    run = load_run(full_run[0])
    assert not run.model.training and run.tasks == TrainConfig().tasks
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (5, 3, 90, 70), dtype=np.uint8)  # any size: resized to the model input
    pred = run.predict(images, batch_size=2)
    assert pred["heading_angle"].shape == (5,) and ((pred["heading_angle"] > -180) & (pred["heading_angle"] <= 180)).all()
    assert pred["num_lanes"].dtype == np.int64 and set(pred["num_lanes"]) <= {1, 2, 3}
    assert pred["num_lanes_proba"].shape == (5, 3) and np.allclose(pred["num_lanes_proba"].sum(1), 1, atol=1e-5)
    for t in ("drivable_heading", "intersection_ahead", "wrong_way", "bike_lane"):
        assert ((pred[t] >= 0) & (pred[t] <= 1)).all()
    assert (pred["distance_to_intersection"] > -50).all()
    same = run.predict(torch.from_numpy(images))
    assert all(np.allclose(same[k], pred[k], atol=1e-4) for k in pred)  # batch size may change float rounding
    with pytest.raises(InputError, match=r"expected uint8 images \(N, 3, H, W\)"):
        run.predict(images.astype(np.float32))
    with pytest.raises(InputError, match=r"batch size must be >= 1, got 0"):  # was a range() traceback
        run.predict(images, batch_size=0)


def test_config_refuses_a_negative_checkpoint_step_interval():
    with pytest.raises(InputError, match=r"checkpoint every must be >= 0 steps \(0: off\), got -5"):
        TrainConfig(checkpoint_every=-5)  # it was taken silently as "off"


# ----------------------------------------------------------------------------- resume


class _Crash(Exception):
    pass


def test_resume_after_a_crash_mid_epoch_gives_the_same_weights(full_run, small, tmp_path):
    out = tmp_path / "run"

    def crash(step):
        if step == 5:
            raise _Crash

    with pytest.raises(_Crash):
        train(small, _cfg(), out, progress=False, on_step=crash)
    ckpt = load_checkpoint(out / "last.pt")
    assert (ckpt["epoch"], ckpt["batch_in_epoch"], ckpt["step"]) == (0, 3, 3)  # the mid-epoch checkpoint
    with pytest.raises(InputError, match=r"already holds a training run: pass --resume"):
        train(small, _cfg(), out, progress=False)
    train(small, _cfg(), out, resume=True, progress=False)
    assert _same(_weights(out / "last.pt"), _weights(full_run[0] / "last.pt"))
    assert _same(_weights(out / "best.pt"), _weights(full_run[0] / "best.pt"))
    assert (out / "metrics.csv").read_text() == (full_run[0] / "metrics.csv").read_text()


@pytest.mark.parametrize("at_step", [4, 7])  # in the first epoch (5 steps each), and in the second
def test_ctrl_c_saves_the_current_step_and_resume_matches(full_run, small, tmp_path, at_step):
    out = tmp_path / "run"

    def interrupt(step):
        if step == at_step:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        train(small, _cfg(checkpoint_every=0), out, progress=False, on_step=interrupt)
    assert load_checkpoint(out / "last.pt")["step"] == at_step
    stopped = pd.read_csv(out / "metrics.csv")  # the validation at the stop is shown...
    assert list(stopped["step"])[-2:] == [at_step, at_step] and (out / "best.pt").is_file()
    train(small, _cfg(checkpoint_every=0), out, resume=True, progress=False)
    assert _same(_weights(out / "last.pt"), _weights(full_run[0] / "last.pt"))
    # ...but not recorded: no second row for the cut epoch, and best.pt is the uninterrupted run's
    assert (out / "metrics.csv").read_text() == (full_run[0] / "metrics.csv").read_text()
    assert _same(_weights(out / "best.pt"), _weights(full_run[0] / "best.pt"))


def test_max_minutes_stops_with_best_last_and_metrics_then_resumes(full_run, small, tmp_path):
    out = tmp_path / "run"
    result = train(small, _cfg(max_minutes=1e-6), out, progress=False)
    assert result.stopped_early and result.step == 1
    assert (out / "best.pt").is_file() and (out / "last.pt").is_file()
    stopped = pd.read_csv(out / "metrics.csv")
    assert len(stopped) == 2
    done = train(small, _cfg(), out, resume=True, progress=False)
    assert not done.stopped_early and done.epochs_done == 2
    assert _same(_weights(out / "last.pt"), _weights(full_run[0] / "last.pt"))
    assert (out / "metrics.csv").read_text() == (full_run[0] / "metrics.csv").read_text()
    # best.pt: the lowest validation of this run, the budget stop's included (it was a result of the run)
    val = pd.concat([stopped, pd.read_csv(out / "metrics.csv")], ignore_index=True).query("split == 'val'")
    assert load_checkpoint(out / "best.pt")["step"] == val.loc[val["total"].idxmin(), "step"]


def test_a_time_budget_stop_mid_epoch_competes_for_best_pt(small, tmp_path, monkeypatch):
    # Unlike Ctrl-C (made to be resumed), the time budget ends the run: its last state is a result.
    import afford.train.loop as loop

    steps, original = [], loop._StopFlag.requested

    def budget_ends_at_step_7(self):
        self.stopped = self.stopped or (bool(steps) and steps[-1] == 7)
        return original(self)

    monkeypatch.setattr(loop._StopFlag, "requested", budget_ends_at_step_7)
    out = tmp_path / "run"
    result = train(small, _cfg(checkpoint_every=0), out, progress=False, on_step=steps.append)
    assert result.stopped_early and result.step == 7
    val = pd.read_csv(out / "metrics.csv").query("split == 'val'")
    assert list(val["step"]) == [5, 7]  # epoch 1's end, then the stop in epoch 2
    best = val.loc[val["total"].idxmin()]
    assert load_checkpoint(out / "best.pt")["step"] == best["step"]
    assert result.best_val == pytest.approx(best["total"], rel=1e-4)


def test_a_diverging_run_stops_with_one_clear_error_and_a_finite_last_pt(small, tmp_path, monkeypatch):
    original = torch.optim.RMSprop.step

    def blows_up_after_step_4(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        self._afford_steps = getattr(self, "_afford_steps", 0) + 1
        if self._afford_steps > 4:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.RMSprop, "step", blows_up_after_step_4)
    out = tmp_path / "run"
    with pytest.raises(InputError, match=r"training diverged: .* at step \d+ .*try a lower --lr \(now 0.001\)"):
        train(small, _cfg(checkpoint_every=3), out, progress=False)
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 3 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert main(["train", str(small), "--out", str(tmp_path / "cli"), "--model", "afford-net", "--input-size", "32",
                 "--epochs", "1", "--batch-size", "8", "--quiet"]) == 2


def test_train_rows_weigh_each_batch_by_its_known_labels():
    # metrics.csv's train loss is the mean over the epoch's known labels, as validation's is: a batch with
    # 1 known distance (loss 1) and one with 3 (loss 3) average 2.5, not 2.0; a batch with none adds nothing.
    from afford.train.loop import _accumulate, _all_reduced, _Distributed, _metric_rows

    one = _Distributed(rank=0, world=1, device=torch.device("cpu"))

    sums: dict = {}
    for loss, n_known in ((1.0, 1), (3.0, 3), (0.0, 0)):
        known = torch.zeros(8, dtype=torch.bool)
        known[:n_known] = True
        _accumulate(sums, {"distance_to_intersection": torch.tensor(loss)}, {"distance_to_intersection": known})
    train, _ = _metric_rows(1, 3, _all_reduced(sums, ("distance_to_intersection",), one),
                            {"distance_to_intersection": 0.0, "total": 0.0}, ("distance_to_intersection",))
    assert train["distance_to_intersection"] == pytest.approx(2.5)


def test_a_kill_between_last_pt_and_metrics_csv_loses_no_rows(full_run, small, tmp_path, monkeypatch):
    import afford.train.loop as loop

    original = loop._write_metrics

    def killed_after_the_last_epochs_checkpoint(path, history, tasks):
        if len(history) == 4:  # the final epoch's rows: last.pt already says the run is done
            raise _Crash
        original(path, history, tasks)

    out = tmp_path / "run"
    monkeypatch.setattr(loop, "_write_metrics", killed_after_the_last_epochs_checkpoint)
    with pytest.raises(_Crash):
        train(small, _cfg(), out, progress=False)
    monkeypatch.setattr(loop, "_write_metrics", original)
    train(small, _cfg(), out, resume=True, progress=False)  # nothing left to train
    assert (out / "metrics.csv").read_text() == (full_run[0] / "metrics.csv").read_text()


def test_resume_refuses_a_different_config(full_run, small, tmp_path):
    with pytest.raises(InputError, match=r"cannot resume with a different config \(lr: 0.001 != 0.01\)"):
        train(small, _cfg(lr=1e-2), full_run[0], resume=True, progress=False)


# ----------------------------------------------------------------------------- DDP


def _ddp_worker(rank, world, port, dataset, out, cfg_dict, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    result = train(dataset, TrainConfig.from_dict(cfg_dict), out, progress=False)
    if result.model is not None:  # a --single-task run returns no single model
        torch.save(result.model.state_dict(), result_dir / f"rank{rank}.pt")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_matches_one_process(ds, cfg, tmp_path) -> dict[str, torch.Tensor]:
    """Train ``cfg`` on two gloo processes and on one; assert equal weights; return rank 0's."""
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), ds, tmp_path / "ddp", cfg.to_dict(), tmp_path),
                                nprocs=2, join=True)  # fmt: skip
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    single = train(ds, cfg, tmp_path / "single", progress=False).model.state_dict()
    for k in single:
        torch.testing.assert_close(r0[k], single[k], rtol=1e-4, atol=1e-5)
    return r0


def test_ddp_two_gloo_processes_agree_and_match_one_process(tmp_path):
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    train_ok = views.index[(views["split"] == "train") & (views["status"] == "ok")]
    if len(train_ok) % 2:  # equal shards (an odd split has its own test below)
        views.loc[train_ok[0], "split"] = "test"
        views.to_parquet(ds / "views.parquet")
    # tasks whose labels are always known, so each rank's mean loss averages to the global one
    cfg = _cfg(model="test-tiny-nobn", tasks=("heading_angle", "bike_lane"), augment="none", epochs=2, batch_size=8,
               precision="fp32")  # bf16 rounding would depend on how the batch is split
    r0 = _ddp_matches_one_process(ds, cfg, tmp_path)
    assert _same(r0, torch.load(tmp_path / "rank1.pt", weights_only=True))  # all-reduced gradients: identical replicas
    assert _same(_weights(tmp_path / "ddp" / "last.pt"), r0)  # rank 0 wrote the checkpoint


def test_ddp_precise_bn_gives_every_process_the_same_statistics(tmp_path):
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    cfg = _cfg(model="test-tiny-slowbn", tasks=("heading_angle",), augment="none", epochs=1, batch_size=8,
               precision="fp32", precise_bn=3)  # fmt: skip
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), ds, tmp_path / "ddp", cfg.to_dict(), tmp_path),
                                nprocs=2, join=True)  # fmt: skip
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    # Each process recomputed from its half of the same 3 batches, then they averaged: one set of statistics.
    for k in ("trunk.1.running_mean", "trunk.1.running_var", "trunk.4.running_mean", "trunk.4.running_var"):
        torch.testing.assert_close(r0[k], r1[k])
    fresh = build_model(cfg)
    assert not torch.allclose(r0["trunk.1.running_var"], fresh.state_dict()["trunk.1.running_var"])


# ----------------------------------------------------------------------------- variants


def test_single_task_runs_one_model_per_task(small, tmp_path):
    out = tmp_path / "st"
    cfg = _cfg(tasks=("heading_angle", "wrong_way"), single_task=True, epochs=1, loss="paper", augment="paper")
    train(small, cfg, out, progress=False)
    assert (out / "heading_angle" / "best.pt").is_file() and (out / "wrong_way" / "best.pt").is_file()
    run = load_run(out)
    assert run.tasks == ("heading_angle", "wrong_way")
    pred = run.predict(np.zeros((2, 3, 32, 32), np.uint8))
    assert set(pred) == {"heading_angle", "wrong_way"}
    assert load_run(out / "wrong_way").tasks == ("wrong_way",)
    (out / "wrong_way" / "best.pt").unlink()  # as when a kill ends the second task before its first checkpoint
    (out / "wrong_way" / "last.pt").unlink(missing_ok=True)
    assert load_run(out).tasks == ("heading_angle",)
    shutil.rmtree(out / "wrong_way")  # as when Ctrl-C ends the run before the second task starts
    assert load_run(out).tasks == ("heading_angle",)
    shutil.rmtree(out / "heading_angle")
    with pytest.raises(DataNotFoundError, match="no sub-run"):
        load_run(out)


def test_single_task_time_limit_is_shared_so_every_task_trains(small, tmp_path):
    from afford.train.loop import _time_share

    out = tmp_path / "st"
    cfg = _cfg(tasks=("heading_angle", "wrong_way", "bike_lane"), single_task=True, max_minutes=1e-6)
    result = train(small, cfg, out, progress=False)
    assert result.stopped_early
    for task in cfg.tasks:  # the first task's share ran out at once, and still each later one got a step
        assert load_checkpoint(out / task / "last.pt")["step"] == 1
        assert (out / task / "best.pt").is_file()
    assert load_run(out).tasks == cfg.tasks
    now = time.monotonic()
    assert _time_share(None, 3) is None
    assert _time_share(now + 90.0, 3) - now == pytest.approx(30.0, abs=0.5)  # an equal share of what is left
    assert _time_share(now - 5.0, 2) == pytest.approx(time.monotonic(), abs=0.5)  # past the deadline: none


def test_precise_bn_sets_running_stats_to_the_average_over_the_batches():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, momentum=0.01), nn.ReLU()).eval()
    bn = net[1]
    batches = [torch.randn(8, 3, 10, 10) * s + m for s, m in ((1.0, 0.0), (2.0, 1.0), (0.5, -3.0))]
    weights = {k: v.clone() for k, v in net.named_parameters()}
    assert recompute_bn_stats(net, iter(batches)) == 3
    with torch.no_grad():
        feats = [net[0](b) for b in batches]
    assert torch.allclose(bn.running_mean, torch.cat(feats).mean((0, 2, 3)), atol=1e-5)
    per_batch_var = torch.stack([f.transpose(0, 1).reshape(4, -1).var(1, unbiased=True) for f in feats])
    assert torch.allclose(bn.running_var, per_batch_var.mean(0), rtol=1e-4)
    assert not net.training and bn.momentum == 0.01
    assert all(torch.equal(v, weights[k]) for k, v in net.named_parameters())
    before = bn.running_mean.clone()
    assert recompute_bn_stats(net, iter([])) == 0 and torch.equal(bn.running_mean, before)
    assert recompute_bn_stats(nn.Linear(2, 2), iter(batches)) == 0  # no BatchNorm: nothing to do


def test_precise_bn_in_training_changes_statistics_not_weights(small, tmp_path):
    runs = {}
    for n in (0, 4):
        out = tmp_path / f"pbn{n}"
        train(small, _cfg(model="test-tiny-slowbn", augment="none", precise_bn=n), out, progress=False)
        runs[n] = (_weights(out / "last.pt"), pd.read_csv(out / "metrics.csv"))
    (plain, plain_m), (precise, precise_m) = runs[0], runs[4]
    stats = {k for k in plain if k.endswith(("running_mean", "running_var", "num_batches_tracked"))}
    assert all(torch.equal(plain[k], precise[k]) for k in plain if k not in stats)  # same training trajectory
    assert not torch.allclose(plain["trunk.1.running_mean"], precise["trunk.1.running_mean"])
    assert not np.allclose(plain_m[plain_m.split == "val"]["total"], precise_m[precise_m.split == "val"]["total"])
    # What the statistics are for: in eval mode the network should see what it saw in training.
    cache = ImageCache(small, size=32)
    x = torch.from_numpy(np.array(cache.array[: 8 * 4])).float().div_(255.0)
    gap = {}
    for n in (0, 4):
        trunk = load_run(tmp_path / f"pbn{n}", which="last").model.trunk
        with torch.no_grad():
            trained = trunk.train()(x)
            gap[n] = float((trunk.eval()(x) - trained).abs().mean() / trained.abs().mean())
    assert gap[4] < 0.25 * gap[0], gap
    assert load_run(tmp_path / "pbn4").config.precise_bn == 4


def test_rows_without_a_known_label_are_not_stepped_over(small, tmp_path):
    from afford.train.loop import _n_batches

    views = pd.read_parquet(small / "views.parquet")
    (values, known), = label_arrays(views, ("distance_to_intersection",)).values()
    n_known = int((known & (views["split"] == "train").to_numpy()).sum())
    assert 0 < n_known < int((views["split"] == "train").sum())
    result = train(small, _cfg(tasks=("distance_to_intersection",), epochs=1), tmp_path / "d", progress=False)
    assert result.step == _n_batches(n_known, 8)


@pytest.mark.parametrize("mode", ["label-safe", "paper"])
def test_augmentations_keep_shape_and_range(mode):
    x = torch.rand(4, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    y = build_augmentation(mode)(x.clone())
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1 and not torch.equal(x, y)
    torch.manual_seed(0)
    assert torch.equal(build_augmentation(mode)(x.clone()), y)  # seeded: reproducible
    assert build_augmentation("none") is None


def test_paper_augmentation_warps_as_keras_apply_affine_transform():
    """Keras's matrix (rotation @ shift @ shear @ zoom about the centre, output -> input pixels), sampled
    like scipy.ndimage.affine_transform(order=1, mode="nearest"), which Keras calls."""
    from scipy import ndimage

    from afford.train.augment import keras_affine_matrix, warp_output_to_input

    theta, tx, ty, shear, zx, zy = 17.0, 3.0, -4.0, 0.2, 1.2, 0.85  # degrees, pixels (rows, cols), factors
    t, s = np.deg2rad(theta), np.deg2rad(shear)
    keras = (np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
             @ np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]])
             @ np.array([[1, -np.sin(s), 0], [0, np.cos(s), 0], [0, 0, 1]])
             @ np.diag([zx, zy, 1.0]))  # fmt: skip
    h, w = 20, 24
    centre, back = np.eye(3), np.eye(3)
    centre[:2, 2], back[:2, 2] = (h / 2 + 0.5, w / 2 + 0.5), (-0.5 - h / 2, -0.5 - w / 2)
    keras = centre @ keras @ back  # Keras's transform_matrix_offset_center (o = size / 2 + 0.5, as released)
    img = np.random.default_rng(0).random((3, h, w))
    expected = np.stack([ndimage.affine_transform(c, keras[:2, :2], keras[:2, 2], order=1, mode="nearest") for c in img])
    m = keras_affine_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (theta, tx, ty, shear, zx, zy)), h, w)
    assert np.allclose(m[0].numpy(), keras)
    assert np.allclose(warp_output_to_input(torch.from_numpy(img)[None], m)[0].numpy(), expected, atol=1e-10)


def test_paper_augmentation_zoom_factors_scale_output_to_input_like_keras():
    """zoom_range 0.2: zx, zy ~ U(0.8, 1.2) map OUTPUT to input coordinates, so the content is scaled by
    1/z in [0.83, 1.25] (kornia's scale would be the forward factor, in [0.8, 1.2])."""
    n, size = 2000, 16
    ramp = torch.linspace(0.0, 1.0, size)
    coords = torch.stack([ramp[:, None].expand(size, size), ramp[None, :].expand(size, size), torch.zeros(size, size)])
    torch.manual_seed(0)
    out = build_augmentation("paper")(coords.expand(n, 3, size, size).clone())
    # channel 0 / 1 now hold the input row / column each output pixel came from: the local Jacobian
    # (bilinear interpolation of a linear ramp is exact away from the border) is the output -> input matrix.
    c = size // 2
    jac = torch.stack([torch.stack([out[:, k, c + 1, c] - out[:, k, c, c], out[:, k, c, c + 1] - out[:, k, c, c]], -1)
                       for k in (0, 1)], -2) * (size - 1)  # fmt: skip  (the ramps run 0..1 over size - 1 pixels)
    det = torch.linalg.det(jac.double())  # = zx * zy * cos(shear): the output -> input area factor
    assert det.min() >= 0.8**2 - 1e-3 and det.max() <= 1.2**2 + 1e-3
    assert det.mean() == pytest.approx(1.0, abs=0.012)  # E[zx zy] = 1; with the factors inverted it is 1.028


# ----------------------------------------------------------------------------- bad input


def test_bad_datasets_are_refused(small, tmp_path):
    with pytest.raises(DataNotFoundError, match=r"no views.parquet here"):
        train(tmp_path, _cfg(), tmp_path / "r1", progress=False)
    nosplit = make_toy_dataset(tmp_path / "nosplit", 12, seed=1, size=32)
    pd.read_parquet(nosplit / "views.parquet").drop(columns=["split"]).to_parquet(nosplit / "views.parquet")
    with pytest.raises(InputError, match=r"no 'split' column: assign train/val/test splits first"):
        train(nosplit, _cfg(), tmp_path / "r2", progress=False)
    noval = make_toy_dataset(tmp_path / "noval", 12, seed=1, size=32)
    v = pd.read_parquet(noval / "views.parquet")
    v["split"] = "train"
    v.to_parquet(noval / "views.parquet")
    with pytest.raises(InputError, match=r"no usable rows with split == 'val' \(status ok and a known label"):
        train(noval, _cfg(), tmp_path / "r3", progress=False)


def test_bad_config_values_are_refused():
    with pytest.raises(InputError, match=r"unknown model 'vgg'; available: .*afford-net"):
        TrainConfig(model="vgg")
    with pytest.raises(InputError, match=r"label smoothing must be in \[0, 0.5\), got 0.5"):
        TrainConfig(label_smoothing=0.5)
    with pytest.raises(InputError, match=r"unknown task 'lanes'"):
        TrainConfig(tasks="heading_angle,lanes")
    with pytest.raises(InputError, match=r"augment must be one of label-safe, paper, none, got 'flip'"):
        TrainConfig(augment="flip")


def test_a_checkpoint_from_another_model_is_refused(full_run, tmp_path):
    run = tmp_path / "mixed"
    run.mkdir()
    other = dataclasses.replace(TrainConfig.load(full_run[0] / "config.json"), model="paper")
    other.save(run / "config.json")
    (run / "best.pt").write_bytes((full_run[0] / "best.pt").read_bytes())
    with pytest.raises(InputError, match=r"checkpoint is for model 'afford-net' but the run expects model 'paper'"):
        load_run(run)
    fewer = dataclasses.replace(other, model="afford-net", tasks=("heading_angle",))
    fewer.save(run / "config.json")
    with pytest.raises(InputError, match=r"checkpoint is for tasks heading_angle,.* but the run expects tasks heading_angle$"):
        load_run(run)
    with pytest.raises(DataNotFoundError, match=r"no config.json here"):
        load_run(tmp_path)


def test_cli_train_end_to_end_and_errors(small, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["train", str(small), "--out", str(out), "--epochs", "1", "--batch-size", "16", "--input-size", "32",
                 "--tasks", "heading_angle,bike_lane", "--quiet"])  # fmt: skip
    assert code == 0 and (out / "best.pt").is_file()
    assert load_run(out).tasks == ("heading_angle", "bike_lane")
    capsys.readouterr()
    assert main(["train", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("afford: error:") and "dataset folder does not exist" in err and "\n" not in err
    assert main(["train", str(small), "--out", str(tmp_path / "y"), "--model", "nope"]) == 2
    assert "unknown model 'nope'" in capsys.readouterr().err
    # --resume on a folder with no run yet starts one, and says so (a mistyped --out is visible)
    assert main(["train", str(small), "--out", str(tmp_path / "z"), "--epochs", "1", "--batch-size", "16",
                 "--input-size", "32", "--tasks", "heading_angle", "--quiet", "--resume"]) == 0  # fmt: skip
    assert "holds no run yet; starting a fresh one" in " ".join(capsys.readouterr().err.split())  # rich wraps
    assert (tmp_path / "z" / "best.pt").is_file()


def test_cli_models_lists_every_model(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "214,127,169" in out and "afford-net" in out and "seff-alexnet" in out


def test_worker_processes_feed_the_same_batches(full_run, small, tmp_path):
    train(small, _cfg(workers=2), tmp_path / "w", progress=False)
    assert _same(_weights(tmp_path / "w" / "last.pt"), _weights(full_run[0] / "last.pt"))


def test_compile_wraps_the_model(small, tmp_path, monkeypatch):
    # A real torch.compile of the training graph takes ~30 s on this CPU (run by hand, see the report);
    # here a spy checks the run goes through it and still trains.
    seen = []
    monkeypatch.setattr(torch, "compile", lambda module, **kw: seen.append(module) or module)
    result = train(small, _cfg(compile=True, epochs=1), tmp_path / "c", progress=False)
    assert len(seen) == 1 and seen[0] is result.model and result.epochs_done == 1


def test_a_lone_last_sample_joins_the_previous_batch():
    from afford.train.loop import _n_batches

    assert [_n_batches(n, 8) for n in (1, 7, 8, 9, 10, 17)] == [1, 1, 1, 1, 2, 2]


def test_init_from_fine_tunes_from_another_runs_weights(tmp_path, monkeypatch):
    """--init-from starts from the given run's best weights; a mismatched model is one clear error."""
    import torch

    from afford.dataset.synthetic import make_toy_dataset
    from afford.train import TrainConfig, train

    data = make_toy_dataset(tmp_path / "toy", 96, seed=5, size=64)
    base = TrainConfig(model="afford-net", tasks=("heading_angle", "wrong_way"), input_size=64, epochs=1, batch_size=16, lr=1e-3)
    train(data, base, tmp_path / "pre", progress=False)
    pre = torch.load(tmp_path / "pre" / "best.pt", map_location="cpu", weights_only=True)["model"]
    tuned = TrainConfig(**{**base.to_dict(), "tasks": base.tasks, "epochs": 1, "lr": 1e-9,
                           "init_from": str(tmp_path / "pre"), "dataset": "", "dataset_hash": ""})
    train(data, tuned, tmp_path / "ft", progress=False)
    ft = torch.load(tmp_path / "ft" / "last.pt", map_location="cpu", weights_only=True)["model"]
    key = next(k for k in pre if k.endswith("weight") and pre[k].ndim == 4)
    assert torch.allclose(pre[key], ft[key], atol=1e-4)  # lr ~0: the fine-tuned run kept the pre-trained weights
    fresh = TrainConfig(**{**tuned.to_dict(), "tasks": base.tasks, "init_from": "", "dataset": "", "dataset_hash": ""})
    train(data, fresh, tmp_path / "fresh", progress=False)
    other = torch.load(tmp_path / "fresh" / "last.pt", map_location="cpu", weights_only=True)["model"]
    assert not torch.allclose(pre[key], other[key], atol=1e-4)
    wrong = TrainConfig(**{**tuned.to_dict(), "tasks": ("heading_angle",), "dataset": "", "dataset_hash": ""})
    with pytest.raises(InputError, match="checkpoint is for tasks"):
        train(data, wrong, tmp_path / "bad", progress=False)
    # A relative --init-from is stored absolute (afford evaluate follows it to the pre-training data).
    monkeypatch.chdir(tmp_path)
    rel = TrainConfig(**{**tuned.to_dict(), "tasks": base.tasks, "init_from": "pre", "dataset": "", "dataset_hash": ""})
    train(data, rel, tmp_path / "ft_rel", progress=False)
    assert json.loads((tmp_path / "ft_rel" / "config.json").read_text())["init_from"] == str((tmp_path / "pre").resolve())


# ----------------------------------------------------------------------------- review fixes


def test_ddp_masked_tasks_weigh_every_known_label_equally(tmp_path):
    """With labels unknown on some rows (distance, lanes), the two processes' means must combine into the
    global batch's mean over its known rows: the DDP run then matches one process on the same batches."""
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    train_ok = views.index[(views["split"] == "train") & (views["status"] == "ok")]
    if len(train_ok) % 2:
        views.loc[train_ok[0], "split"] = "test"
        views.to_parquet(ds / "views.parquet")
    known = views.loc[views["split"] == "train", "distance_to_intersection_m"].notna()
    assert 0 < known.mean() < 1  # the masked case this test is about
    cfg = _cfg(model="test-tiny-nobn", tasks=("heading_angle", "distance_to_intersection", "num_lanes"),
               augment="none", epochs=2, batch_size=8, precision="fp32")  # fmt: skip
    _ddp_matches_one_process(ds, cfg, tmp_path)


def test_ddp_single_task_run_and_shared_batchnorm_statistics(tmp_path):
    """torchrun with --single-task: only rank 0 writes the parent folder (the other rank used to find it
    taken); without SyncBatchNorm (CPU) every process ends with rank 0's BatchNorm statistics."""
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    cfg = _cfg(model="test-tiny-slowbn", tasks=("heading_angle", "wrong_way"), single_task=True, augment="none",
               epochs=1, batch_size=8, precision="fp32")  # fmt: skip
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), ds, tmp_path / "ddp", cfg.to_dict(), tmp_path),
                                nprocs=2, join=True)  # fmt: skip
    assert load_run(tmp_path / "ddp").tasks == ("heading_angle", "wrong_way")
    assert all(load_checkpoint(tmp_path / "ddp" / t / "last.pt")["epoch"] == 1 for t in cfg.tasks)
    multi = dataclasses.replace(cfg, single_task=False)
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), ds, tmp_path / "mt", multi.to_dict(), tmp_path),
                                nprocs=2, join=True)  # fmt: skip
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert _same(r0, r1)  # weights and running statistics: the model validated is the model saved
    assert _same(r0, _weights(tmp_path / "mt" / "last.pt"))


def test_precise_bn_never_forms_a_one_row_batch():
    from afford.train.precise_bn import calibration_rows

    chunks = calibration_rows(np.arange(39), seed=0, batch_size=19, n_batches=10)
    assert [len(c) for c in chunks] == [19, 20] and sorted(np.concatenate(chunks)) == list(range(39))
    assert [len(c) for c in calibration_rows(np.arange(40), seed=0, batch_size=19, n_batches=10)] == [19, 19, 2]
    assert [len(c) for c in calibration_rows(np.arange(1), seed=0, batch_size=8, n_batches=2)] == [1]


def test_precise_bn_trains_when_the_train_split_leaves_one_row(small, tmp_path):
    from afford.train.precise_bn import calibration_rows

    views = pd.read_parquet(small / "views.parquet")
    ok = views[views["status"] == "ok"].reset_index(drop=True)
    labelled = np.logical_or.reduce([k for _, k in label_arrays(ok, TrainConfig().tasks).values()])
    n_train = int(((ok["split"] == "train").to_numpy() & labelled).sum())  # the rows training steps over
    batch = next(b for b in range(5, 30) if n_train % b == 1)  # the last calibration batch would be 1 row
    assert len(np.arange(n_train)[(n_train // batch) * batch :]) == 1  # the case the fix is for
    assert min(len(c) for c in calibration_rows(np.arange(n_train), seed=0, batch_size=batch, n_batches=50)) > 1
    result = train(small, _cfg(batch_size=batch, precise_bn=50, epochs=1), tmp_path / "r", progress=False)
    assert result.epochs_done == 1


def test_a_run_that_failed_before_training_can_simply_be_rerun(tmp_path):
    data = make_toy_dataset(tmp_path / "toy", 24, seed=1, size=32)
    views = pd.read_parquet(data / "views.parquet")
    views.drop(columns=["split"]).to_parquet(data / "views.parquet")
    out = tmp_path / "run"
    with pytest.raises(InputError, match="no 'split' column"):
        train(data, _cfg(epochs=1), out, progress=False)
    assert not (out / "config.json").exists()
    views.to_parquet(data / "views.parquet")  # fixed: the same command now starts the run
    assert train(data, _cfg(epochs=1), out, progress=False).epochs_done == 1
    views.drop(columns=["split"]).to_parquet(data / "views.parquet")
    with pytest.raises(InputError, match="no 'split' column"):  # a --single-task run's parent folder too
        train(data, _cfg(epochs=1, tasks=("heading_angle", "wrong_way"), single_task=True), tmp_path / "st", progress=False)
    assert not (tmp_path / "st" / "config.json").exists()


def test_ctrl_c_during_validation_starts_no_new_epoch(small, tmp_path, monkeypatch):
    import afford.train.loop as loop

    original, calls = loop._validate, []

    def interrupted_validation(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(loop, "_validate", interrupted_validation)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(small, _cfg(epochs=3, checkpoint_every=0), out, progress=False)
    ckpt = load_checkpoint(out / "last.pt")
    assert len(calls) == 1 and (ckpt["epoch"], ckpt["batch_in_epoch"]) == (1, 0)
    assert len(pd.read_csv(out / "metrics.csv")) == 2  # one train row, one val row


def test_init_from_a_single_task_run_takes_that_tasks_model(small, tmp_path):
    cfg = _cfg(tasks=("heading_angle", "wrong_way"), single_task=True, epochs=1)
    train(small, cfg, tmp_path / "pre", progress=False)
    from afford.train.loop import _init_from

    ft = _cfg(tasks=("wrong_way",), epochs=1, init_from=str(tmp_path / "pre"))
    model = build_model(ft)
    _init_from(model, ft)
    assert _same(model.state_dict(), _weights(tmp_path / "pre" / "wrong_way" / "best.pt"))
    assert train(small, ft, tmp_path / "ft", progress=False).epochs_done == 1


def test_resume_elsewhere_keeps_the_precision_auto_chose(small, tmp_path, monkeypatch):
    import afford.train.loop as loop

    out = tmp_path / "run"
    monkeypatch.setattr(loop, "_cpu_fast_path", lambda: (True, False))  # a CPU without native bf16
    train(small, _cfg(epochs=1), out, progress=False)
    assert TrainConfig.load(out / "config.json").precision == "fp32"
    monkeypatch.setattr(loop, "_cpu_fast_path", lambda: (True, True))  # a machine with native bf16
    assert train(small, _cfg(epochs=2), out, resume=True, progress=False).epochs_done == 2
    assert TrainConfig.load(out / "config.json").precision == "fp32"


def test_sizes_and_batches_a_model_cannot_take_are_refused(small, tmp_path, capsys, monkeypatch):
    from afford.models import create_model

    monkeypatch.setenv("COLUMNS", "200")  # one table row per model

    with pytest.raises(InputError, match=r"input size 38 is too small for model 'seff-alexnet' \(at least 39"):
        create_model("seff-alexnet", input_size=38)
    create_model("seff-alexnet", input_size=39)
    assert main(["models", "--input-size", "32"]) == 0
    assert "needs at least 39 px" in capsys.readouterr().out
    with pytest.raises(InputError, match="fewer than 2 images"):
        train(small, _cfg(batch_size=1, epochs=1), tmp_path / "b1", progress=False)


def test_heads_answer_in_fp32_under_bf16_autocast():
    from afford.models import create_model

    model = create_model("afford-net", tasks=("heading_angle", "distance_to_intersection"), input_size=32, loss="paper")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(2, 3, 32, 32))
    assert {v.dtype for v in out.values()} == {torch.float32}


def test_neighbouring_seeds_do_not_share_shuffles():
    from afford.train.loop import _Distributed, _epoch_batches

    one = _Distributed(0, 1, torch.device("cpu"))
    rows = np.arange(64)

    def order(seed, epoch):
        return np.concatenate([b for _, b in _epoch_batches(rows, epoch, 0, seed, one, 8)])

    assert not np.array_equal(order(0, 1), order(1, 0))
    assert np.array_equal(order(3, 2), order(3, 2))


def test_a_ctrl_c_after_a_budget_stop_keeps_the_best_pt_it_made(small, tmp_path, monkeypatch):
    # A --max-minutes stop in epoch 1 competes for best.pt; a Ctrl-C later in that same epoch (made
    # to be resumed) must not overwrite it: its validation never competes, so best.pt would end up
    # holding a state whose loss is not the run's best (here 5.0 where the budget stop's is 1.0).
    import afford.train.loop as loop

    steps, requested, validate = [], loop._StopFlag.requested, loop._validate
    fake_val = {2: 1.0, 4: 5.0, 5: 3.0, 10: 4.0}  # the validation loss at each validated step

    def budget_ends_at_step_2(self):
        self.stopped = self.stopped or (bool(steps) and steps[-1] == 2 and len(steps) == 2)
        return requested(self)

    def scripted_validation(*args, **kwargs):
        return {**validate(*args, **kwargs), "total": fake_val[steps[-1]]}

    def interrupt(step):
        steps.append(step)
        if step == 4:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(loop, "_validate", scripted_validation)
    monkeypatch.setattr(loop._StopFlag, "requested", budget_ends_at_step_2)
    out, cfg = tmp_path / "run", _cfg(checkpoint_every=0)
    assert train(small, cfg, out, progress=False, on_step=steps.append).step == 2
    assert load_checkpoint(out / "best.pt")["step"] == 2
    with pytest.raises(KeyboardInterrupt):
        train(small, cfg, out, resume=True, progress=False, on_step=interrupt)
    assert load_checkpoint(out / "best.pt")["step"] == 2  # not the Ctrl-C's state (val 5.0)
    result = train(small, cfg, out, resume=True, progress=False, on_step=steps.append)
    assert result.best_val == 1.0 and load_checkpoint(out / "best.pt")["step"] == 2


def _ddp_crashing_worker(rank, world, port, dataset, out, cfg_dict, crash_at):
    """A DDP process that raises at step ``crash_at`` (0: resumes the run instead)."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)

    def crash(step):
        if step == crash_at:
            raise _Crash

    try:
        train(dataset, TrainConfig.from_dict(cfg_dict), out, resume=crash_at == 0, progress=False,
              on_step=crash)  # fmt: skip
    except _Crash:
        pass


def test_ddp_resume_mid_epoch_keeps_every_process_train_loss(tmp_path):
    """last.pt holds the epoch's train-loss sums of every process, not only rank 0's: the train rows
    of a DDP run resumed after a crash mid-epoch are the uninterrupted run's."""
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    cfg = _cfg(model="test-tiny-nobn", tasks=("heading_angle", "bike_lane"), augment="none",
               epochs=1, batch_size=4, precision="fp32").to_dict()  # fmt: skip

    def ddp(out, crash_at):
        torch.multiprocessing.spawn(_ddp_crashing_worker, nprocs=2, join=True,
                                    args=(2, _free_port(), ds, out, cfg, crash_at))  # fmt: skip

    ddp(tmp_path / "full", -1)
    ddp(tmp_path / "cut", 5)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["step"] == 3  # mid-epoch checkpoint
    ddp(tmp_path / "cut", 0)
    full, cut = (pd.read_csv(tmp_path / r / "metrics.csv") for r in ("full", "cut"))
    pd.testing.assert_frame_equal(cut, full, rtol=1e-5)


def _ddp_diverging_worker(rank, world, port, dataset, out, cfg_dict, result_dir):
    """A DDP process whose share of the loss turns NaN at step 10 on rank 1 only; writes how it ended."""
    import afford.train.loop as loop

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    calls, means = [], loop._global_batch_means

    def poisoned(losses, known, dist):
        out = means(losses, known, dist)
        calls.append(1)
        if rank == 1 and len(calls) == 10:  # the 10th step: the loop reads the loss there
            out = {k: v * float("nan") for k, v in out.items()}
        return out

    loop._global_batch_means = poisoned
    try:
        train(dataset, TrainConfig.from_dict(cfg_dict), out, progress=False)
        ended = "finished"
    except Exception as exc:  # noqa: BLE001 - the test compares how each process ended
        ended = f"{type(exc).__name__}: {exc}"
    (result_dir / f"rank{rank}.txt").write_text(ended)


def test_ddp_a_loss_that_is_not_finite_on_one_process_stops_every_process_cleanly(tmp_path):
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    cfg = _cfg(model="test-tiny-nobn", tasks=("heading_angle", "bike_lane"), augment="none", epochs=6, batch_size=4,
               precision="fp32")  # fmt: skip
    torch.multiprocessing.spawn(_ddp_diverging_worker, nprocs=2, join=True,
                                args=(2, _free_port(), ds, tmp_path / "run", cfg.to_dict(), tmp_path))  # fmt: skip
    ends = [(tmp_path / f"rank{r}.txt").read_text() for r in (0, 1)]
    assert "training diverged: the training loss is nan at step 10" in ends[1], ends
    assert "training diverged: the training loss is not finite on another process at step 10" in ends[0], ends
    assert torch.isfinite(torch.cat([v.flatten() for v in _weights(tmp_path / "run" / "last.pt").values()])).all()


def _collective_worker(rank, world, port, result_dir):
    """Collectives through the training loop's _Distributed, with DDP alive (it keeps the group's threads)."""
    from afford.train.loop import _Distributed

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    dist = _Distributed.start("cpu")
    ddp = nn.parallel.DistributedDataParallel(nn.Linear(3, 1))
    still_held, sums = 0, []
    for i in range(60):
        t = torch.full((3,), float(rank + i), dtype=torch.float64)
        dist.all_reduce(t) if i % 2 else dist.broadcast(t, 0)
        still_held += t._use_count() > 1  # the gloo thread still owns it: our reference is not the last
        sums.append(float(t[0]))
    flags = [dist.any(rank == 1 and i == 3) for i in range(5)]
    (result_dir / f"rank{rank}.json").write_text(json.dumps({"held": still_held, "sums": sums, "flags": flags}))
    del ddp
    dist.stop()


def test_collectives_return_only_once_gloo_has_released_the_tensor(tmp_path):
    """gloo's worker thread keeps a collective's tensor for a moment after the call returns (measured:
    ~30 % of all-reduces), and DDP keeps the group's threads alive until exit: a collective just before
    a process ends then left that thread the tensor's last owner during interpreter shutdown, which
    aborts the process (SIGABRT, 'terminate called without an active exception'; seen in this suite).
    The loop's collectives return only once the caller's reference is the last."""
    torch.multiprocessing.spawn(_collective_worker, args=(2, _free_port(), tmp_path), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["held"] == 0 and r1["held"] == 0
    expected = [float(2 * i + 1) if i % 2 else float(i) for i in range(60)]  # sums of rank+i; rank 0's value
    assert r0["sums"] == expected and r1["sums"] == expected
    assert r0["flags"] == r1["flags"] == [False, False, False, True, False]


def test_ddp_with_an_odd_train_split_weighs_every_row_once(tmp_path):
    """DistributedSampler evens out the shards by repeating a row of the permutation; that copy must add
    nothing to the loss, so two processes still match one (the same global batches, every row once)."""
    ds = make_toy_dataset(tmp_path / "toy", 48, seed=8, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    train_ok = views.index[(views["split"] == "train") & (views["status"] == "ok")]
    if len(train_ok) % 2 == 0:  # an odd count: one process holds a padding copy
        views.loc[train_ok[0], "split"] = "test"
        views.to_parquet(ds / "views.parquet")
    cfg = _cfg(model="test-tiny-nobn", tasks=("heading_angle", "bike_lane"), augment="none", epochs=2, batch_size=8,
               precision="fp32")  # fmt: skip
    _ddp_matches_one_process(ds, cfg, tmp_path)
    ddp_rows = pd.read_csv(tmp_path / "ddp" / "metrics.csv")
    one_rows = pd.read_csv(tmp_path / "single" / "metrics.csv")
    np.testing.assert_allclose(ddp_rows["total"], one_rows["total"], rtol=1e-4)  # the train loss too: every row once


def test_deterministic_run_restores_the_callers_torch_settings(small, tmp_path):
    """``deterministic=True`` holds for the run only: a later run (or the user's code) is not left on slow kernels."""
    torch.use_deterministic_algorithms(False)
    torch.backends.cudnn.benchmark = True
    try:
        train(small, _cfg(epochs=1), tmp_path / "run", progress=False)
        assert not torch.are_deterministic_algorithms_enabled()
        assert torch.backends.cudnn.benchmark and not torch.backends.cudnn.deterministic
        with pytest.raises(InputError):  # restored after a failed run too
            train(small, _cfg(epochs=1, batch_size=1), tmp_path / "bad", progress=False)
        assert not torch.are_deterministic_algorithms_enabled()
    finally:
        torch.backends.cudnn.benchmark = False


def test_resume_after_a_kill_mid_checkpoint_leaves_no_temporary_file(full_run, small, tmp_path):
    # SIGKILL inside torch.save (last.pt, best.pt) or a metrics.csv write left .last.pt.*.tmp for good: a
    # checkpoint-sized orphan per kill (the paper model's, with its optimizer state, is 1.7 GB)
    import shutil

    out = tmp_path / "run"
    shutil.copytree(full_run[0], out)
    for name in (".last.pt.k1ll3d.tmp", ".best.pt.k1ll3d.tmp", ".metrics.csv.k1ll3d.tmp", ".config.json.k1ll3d.tmp"):
        (out / name).write_bytes(b"half a checkpoint")
    train(small, _cfg(), out, resume=True, progress=False)  # nothing left to train
    assert not list(out.glob(".*.tmp")) and _same(_weights(out / "last.pt"), _weights(full_run[0] / "last.pt"))
