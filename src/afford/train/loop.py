"""The training loop: ``train(dataset_dir, config, out_dir)``.

Usage::

    afford train DATASET --model afford-net --out runs/a              # one multi-task model
    afford train DATASET --model paper --single-task --out runs/p     # the paper: one model per task
    afford train DATASET --out runs/a --resume                        # continue after a kill
    torchrun --nproc_per_node 4 -m afford train DATASET --out runs/d  # data parallel (DDP)

How it works, in order: read and validate the dataset; decode every image once into a memmap cache
(:class:`~afford.dataset.reader.ImageCache`); build the model and RMSprop (Keras defaults, L2 as
weight decay on kernels); then for each epoch walk a seeded permutation of the train split in
batches (each step reseeds torch from ``(seed, epoch, batch, rank)``, so augmentation and dropout do
not depend on where a run was resumed), validate on the ``val`` split, keep ``best.pt`` by
validation loss and ``last.pt`` always, and write ``metrics.csv`` + TensorBoard.

Resuming: ``last.pt`` is also written mid-epoch (every ``checkpoint_minutes`` / ``checkpoint_every``
steps, on Ctrl-C and at ``--max-minutes``) with the number of batches done; because the permutation
and every step's randomness are functions of the seed and the position, a resumed run replays
nothing, skips nothing, and ends with the same weights as an uninterrupted one (bit-identical on CPU
with ``--deterministic`` and the same thread count; a test checks it). Every file is written to a temporary name and renamed.

Under ``torchrun`` (DDP) the global batch ``batch_size`` is split evenly over the processes, the
train split is sharded by ``DistributedSampler``, validation is sharded and all-reduced, and only
rank 0 writes files. On CUDA BatchNorm becomes SyncBatchNorm (the same statistics as one GPU); on
CPU (gloo) each process normalises its own share of the batch, and before each validation every
process takes rank 0's running statistics (so the model validated is the model saved). Each task's
loss is the mean over the known labels of the whole global batch, whichever process holds them.
"""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from torch import nn

from afford._errors import InputError
from afford._io import atomic_open, check_out_dir, job_lock, remove_stale_temps
from afford.dataset.reader import ImageCache, label_arrays, read_views, views_hash
from afford.models import AffordanceModel, model_entry
from afford.train.augment import build_augmentation
from afford.train.config import TrainConfig
from afford.train.precise_bn import batchnorm_layers, calibration_rows, recompute_bn_stats
from afford.train.run import build_model, load_checkpoint, load_weights, save_checkpoint


@dataclass
class TrainResult:
    """What a finished (or time-bounded) run produced.

    Attributes
    ----------
    run_dir
        The run folder.
    best_val
        Lowest validation loss at an epoch's end or a ``max_minutes`` stop, that of ``best.pt`` (sum of the
        task losses; summed over tasks for a single-task run); where a Ctrl-C came before the first epoch
        ended, the loss at the stop.
    epochs_done
        Epochs completed (the fewest over a single-task run's members).
    step
        Optimizer steps taken in total.
    stopped_early
        True when ``max_minutes`` ended the run before ``epochs``.
    model
        The final model of this process (eval mode, on the training device); None for single-task runs.
    """

    run_dir: Path
    best_val: float
    epochs_done: int
    step: int
    stopped_early: bool
    model: AffordanceModel | None = field(default=None, repr=False)


@dataclass
class _Progress:
    """Where a run stands; this is what ``last.pt`` records beside the weights."""

    epoch: int = 0  # epochs completed
    batch: int = 0  # batches of epoch ``epoch`` already done
    step: int = 0  # optimizer steps in total
    best_val: float = math.inf
    history: list[dict] = field(default_factory=list)  # metrics rows
    sums: dict = field(default_factory=dict)  # running train-loss sums of the current epoch (floats or tensors)


def train(
    dataset_dir: str | Path,
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    console: Console | None = None,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
) -> TrainResult:
    """Train ``config.model`` on ``dataset_dir`` into the run folder ``out_dir``.

    Parameters
    ----------
    dataset_dir
        Dataset folder (docs/dataset-format.md) whose ``split`` column has ``train`` and ``val`` rows.
    config
        The run's settings; ``input_size``, ``dataset`` and ``dataset_hash`` get filled in.
    out_dir
        Run folder (layout in :mod:`afford.train.run`).
    resume
        Continue the run in ``out_dir`` from ``last.pt``; its config must match except for epochs,
        time limit, workers, device, compile, checkpoint cadence, ``init_from`` and the afford version
        (``RESUMABLE_FIELDS``); a re-split dataset differs in ``dataset_hash``.
    console, progress
        Where to print, and whether to draw progress bars.
    on_step
        Called with the global step after every optimizer step (monitoring; tests use it to crash a run).

    Raises
    ------
    InputError, DataNotFoundError
        A bad dataset (no views.parquet, images missing, no split column or no val rows), an ``out_dir``
        that is (or lies below) a file, a run folder that already holds a run without ``resume``, or a
        config that differs from the run being resumed.
    KeyboardInterrupt
        After Ctrl-C, once ``last.pt`` has been written at the current step.
    """
    console = console or Console(stderr=True)
    check_out_dir(out_dir)  # a file there (or above) was a FileExistsError traceback after reading the dataset
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 writes the run folder
        return _train(dataset_dir, config, out_dir, resume, console, progress, on_step)
    out = Path(out_dir)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        # a second job (a --resume in another terminal) would delete this one's checkpoint temporaries and
        # write its own into the same files
        with job_lock(out / ".train.lock", "another training is writing this run folder; wait for it or use another --out"):
            return _train(dataset_dir, config, out_dir, resume, console, progress, on_step)
    except BaseException:
        if created and {p.name for p in out.iterdir()} <= {".train.lock"}:  # failed before writing anything
            shutil.rmtree(out, ignore_errors=True)
        raise


def _train(dataset_dir, config, out_dir, resume, console, progress, on_step) -> TrainResult:
    """The body of :func:`train`, run while rank 0 holds the run folder's lock."""
    deadline = None if config.max_minutes is None else time.monotonic() + 60.0 * config.max_minutes
    stored = Path(out_dir) / "config.json"
    if resume and config.precision == "auto" and stored.is_file():
        # "auto" was resolved when the run started; resuming on another device keeps that precision
        config = replace(config, precision=TrainConfig.load(stored).precision)
    config = _resolve(config, dataset_dir)
    if not (config.single_task and len(config.tasks) > 1):
        return _train_one(config, Path(out_dir), resume, dataset_dir, console, progress, on_step, deadline)
    # The paper's setup: one model per task, trained in turn into out/<task>/. Under --max-minutes each
    # task gets an equal share of the time still left, so one slow task cannot starve the later ones;
    # what a task leaves unused (it finished its epochs) passes on to those after it.
    out = Path(out_dir)
    # Under torchrun one process group serves every sub-run (destroying and re-creating it between
    # them raced: a fast rank could reach the previous run's store and hang), and only rank 0 checks
    # and writes the parent folder.
    outer = _Distributed.start(config.device)
    fresh = outer.rank == 0 and not (out / "config.json").is_file()
    results: list[TrainResult] = []
    try:
        if outer.rank == 0:
            _prepare_run_dir(out, config, resume)
        for i, task in enumerate(config.tasks):
            console.print(f"[bold]single-task run {i + 1}/{len(config.tasks)}: {task}")
            sub_resume = resume or (out / task / "config.json").is_file()
            share = _time_share(deadline, len(config.tasks) - i)
            results.append(_train_one(replace(config, tasks=(task,)), out / task, sub_resume, dataset_dir, console,
                                      progress, on_step, share))  # fmt: skip
    except BaseException:
        if fresh and not any((out / t / "last.pt").is_file() for t in config.tasks):
            (out / "config.json").unlink(missing_ok=True)  # nothing was trained: a plain rerun may start again
        raise
    finally:
        outer.stop()
    stopped = any(r.stopped_early for r in results)
    return TrainResult(out, sum(r.best_val for r in results), min(r.epochs_done for r in results),
                       sum(r.step for r in results), stopped)  # fmt: skip


def _train_one(config, out, resume, dataset_dir, console, progress, on_step, deadline) -> TrainResult:
    dist = _Distributed.start(config.device)
    try:
        return _train_loop(config, out, resume, dataset_dir, console, progress, on_step, deadline, dist)
    finally:
        dist.stop()


def _train_loop(config, out, resume, dataset_dir, console, progress, on_step, deadline, dist) -> TrainResult:
    show = progress and dist.rank == 0
    with _determinism(config.deterministic, dist.device.type == "cuda"):
        views = read_views(dataset_dir, tasks=config.tasks)
        fresh = dist.rank == 0 and not (out / "config.json").is_file()
        ckpt = _prepare_run_dir(out, config, resume) if dist.rank == 0 else None
        try:
            return _run_epochs(config, out, dataset_dir, console, show, on_step, deadline, dist, views, ckpt)
        except BaseException:
            if fresh and not (out / "last.pt").is_file():
                # Failed before anything was trained (a bad image, no usable rows...): remove the config so
                # that, once the cause is fixed, a plain rerun starts the run instead of asking for --resume.
                (out / "config.json").unlink(missing_ok=True)
            raise


def _run_epochs(config, out, dataset_dir, console, show, on_step, deadline, dist, views, ckpt) -> TrainResult:
    device, cuda = dist.device, dist.device.type == "cuda"
    bf16 = config.precision == "bf16"
    dist.barrier()  # rank 0 has checked the folder; the others may now read last.pt
    if dist.rank != 0 and (out / "last.pt").is_file():
        ckpt = load_checkpoint(out / "last.pt", config=config)
    with dist.rank_zero_first():  # one process decodes the images, the others reuse its cache
        cache = ImageCache(dataset_dir, size=config.input_size, views=views, progress=show)
    labels = label_arrays(cache.views, config.tasks)
    train_rows, val_rows = _split_rows(cache.views, dataset_dir, labels)

    # Model and optimizer: the seed fixes the initial weights, a resumed run overwrites them.
    torch.manual_seed(config.seed)
    model = build_model(config)
    if ckpt is None and config.init_from:
        _init_from(model, config)
    _set_target_stats(model, labels, train_rows)
    pos = _Progress()
    if ckpt is not None:
        resume_keys = ("batch_in_epoch", "best_val", "history", "epoch_sums", "optimizer", "rng")
        missing = [k for k in resume_keys if k not in ckpt]
        if missing:  # a best.pt copied over last.pt, or one from another tool: not a state to resume
            raise InputError(f"cannot resume from it: no {', '.join(missing)} (it is not a last.pt afford wrote)",
                             path=out / "last.pt")
        load_weights(model, ckpt, where=out / "last.pt")
        pos = _Progress(int(ckpt["epoch"]), int(ckpt["batch_in_epoch"]), int(ckpt["step"]), float(ckpt["best_val"]),
                        # the epoch's train-loss sums, every process's: rank 0 carries them on
                        list(ckpt["history"]), dict(ckpt["epoch_sums"]) if dist.rank == 0 else {})  # fmt: skip
    model.to(device, memory_format=torch.channels_last)  # the layout cuDNN and oneDNN convolve fastest
    optimizer = _make_optimizer(model, config)
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])  # moves the state onto the parameters' device
        _restore_rng(ckpt["rng"])
        if dist.rank == 0:  # a kill between last.pt and metrics.csv (even at the last epoch) loses no rows
            _write_metrics(out / "metrics.csv", pos.history, config.tasks)
    net = _wrap(model, config, dist)
    augment = build_augmentation(config.augment)
    augment = augment.to(device) if augment is not None else None
    local_batch = _local_batch(config.batch_size, dist.world)
    if math.ceil(len(train_rows) / dist.world) < 2:  # BatchNorm cannot train on a batch of one
        raise InputError(f"only {len(train_rows)} usable row(s) with split == 'train' for {dist.world} process(es); "
                         "training needs at least 2 a process", path=Path(dataset_dir) / "views.parquet")
    n_batches = _n_batches(math.ceil(len(train_rows) / dist.world), local_batch)
    writer = _tensorboard(out, pos.step) if dist.rank == 0 else None

    def diverged(where: str) -> InputError:
        return InputError(f"training diverged: {where} at step {pos.step} (epoch {pos.epoch + 1}); last.pt holds the "
                          f"last finite state; try a lower --lr (now {config.lr:g})", path=out)

    def save(name: str) -> None:
        # Called on every process at the same step (DDP keeps the weights equal), so all stop
        # together; never saves NaN weights. Under DDP the epoch's train-loss sums are summed over
        # the processes first: a resumed rank 0 carries on every process's, not only its own.
        if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
            raise diverged("a weight is not finite")
        sums = _all_reduced(pos.sums, config.tasks, dist) if dist.world > 1 else pos.sums
        if dist.rank == 0:
            save_checkpoint(out / name, _checkpoint(model, optimizer, config, pos, sums))

    stop, last_save = _StopFlag(deadline), time.monotonic()
    stopped_val = math.inf  # validation loss where a stop cut the first epoch short (best.pt until an epoch ends)
    try:
        with stop.catch_signals(), _progress_bar(console, show) as bar:
            while pos.epoch < config.epochs and not stop.stopped:
                bar_task = bar.add_task(f"epoch {pos.epoch + 1}/{config.epochs}", total=n_batches, completed=pos.batch)
                model.train()
                batches = _epoch_batches(train_rows, pos.epoch, pos.batch, config.seed, dist, local_batch)
                # DDP: the rows DistributedSampler repeats to even out uneven shards count once, not twice
                uneven = len(train_rows) % dist.world
                padding = _epoch_order(train_rows, pos.epoch, config.seed, dist)[1] if uneven else ()
                for b, rows, pixels in _read_batches(cache, batches, config.workers, cuda):
                    x, targets, known = _to_device(pixels, labels, rows, device, cuda)
                    if len(padding):
                        known = _unknown_where(known, rows, padding)
                    torch.manual_seed(_step_seed(config.seed, pos.epoch, b, dist.rank))  # same randomness on resume
                    if augment is not None:
                        x = augment(x)
                    with _autocast(device, bf16):
                        losses = model.loss(net(x), targets, known, label_smoothing=config.label_smoothing)
                    _accumulate(pos.sums, losses, known)  # this process's own means, weighed by its known labels
                    if dist.world > 1:
                        losses = _global_batch_means(losses, known, dist)
                    total = sum(losses.values())
                    optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    optimizer.step()
                    pos.step, pos.batch = pos.step + 1, b + 1
                    bar.update(bar_task, completed=pos.batch)
                    if pos.step % 10 == 0:  # reading the loss waits for the device: not every step
                        value = float(total.detach())
                        # Under DDP each process holds its own share of the global-batch loss: agree, or
                        # one process alone would stop and the others fail in their next collective.
                        if dist.any(not math.isfinite(value)):
                            raise diverged(f"the training loss is {value}" if not math.isfinite(value)
                                           else "the training loss is not finite on another process")
                        bar.update(bar_task, description=f"epoch {pos.epoch + 1}/{config.epochs} loss {value:.4f}")
                        if writer is not None:
                            writer.add_scalar("train/total_loss_step", value, pos.step)
                    if on_step is not None:
                        on_step(pos.step)
                    if dist.any(stop.requested()):  # every process must leave at the same step
                        stop.stopped = True
                        break
                    due = _checkpoint_due(config, pos.step, last_save)
                    if dist.any(due):  # at the same step on every process: save() all-reduces
                        save("last.pt")
                        last_save = time.monotonic()
                # End of the epoch, or of the time budget / Ctrl-C mid-epoch: validate, record, keep best and last.
                bar.remove_task(bar_task)
                epoch_label = pos.epoch + 1
                epoch_done = pos.batch >= n_batches
                if epoch_done:
                    pos.epoch, pos.batch = pos.epoch + 1, 0
                if config.precise_bn:
                    _precise_bn(model, cache.array, train_rows, config, dist, device, cuda)
                elif dist.world > 1 and not cuda:
                    _share_rank0_bn_stats(model, dist)
                val = _validate(model, cache.array, labels, val_rows, config, dist, device, cuda)
                if not math.isfinite(val["total"]):
                    raise diverged(f"the validation loss is {val['total']}")
                rows_out = _metric_rows(epoch_label, pos.step, _all_reduced(pos.sums, config.tasks, dist), val, config.tasks)
                _log_tensorboard(writer, rows_out, pos.step)
                # Only finished epochs enter last.pt's history (metrics.csv shows a stop's validation until
                # its epoch finishes). A Ctrl-C stop, made to be resumed, is best.pt only while
                # nothing has competed for it (no epoch end, no budget stop), so a resumed run
                # writes the best.pt of an uninterrupted one; a stop by the time budget
                # (--max-minutes) is the run's result, so its state competes for best.pt.
                budget_stop = not epoch_done and not dist.any(stop.interrupted)
                if epoch_done or budget_stop:
                    if epoch_done:
                        pos.history += rows_out
                        pos.sums = {}
                    if val["total"] < pos.best_val:
                        pos.best_val = val["total"]
                        save("best.pt")
                elif math.isinf(pos.best_val):  # an epoch end or a budget stop would have set it
                    stopped_val = val["total"]
                    save("best.pt")
                save("last.pt")
                last_save = time.monotonic()
                if dist.rank == 0:
                    _write_metrics(out / "metrics.csv", pos.history + ([] if epoch_done else rows_out), config.tasks)
                    best = min(pos.best_val, stopped_val)
                    when = "" if epoch_done else f" (stopped at batch {pos.batch} of {n_batches})"
                    console.print(f"epoch {epoch_label}{when}: val loss {val['total']:.4f} (best {best:.4f})")
                if not stop.stopped and dist.any(stop.requested()):  # asked for during validation: no new epoch
                    stop.stopped = True
    finally:
        if writer is not None:
            writer.close()
    if stop.interrupted:
        console.print(f"stopped at epoch {pos.epoch + 1}, step {pos.step}; continue with --resume")
        raise KeyboardInterrupt
    best = min(pos.best_val, stopped_val)
    return TrainResult(out, best, pos.epoch, pos.step, pos.epoch < config.epochs, model.eval())


# ----------------------------------------------------------------------------- setup


def _resolve(config: TrainConfig, dataset_dir: str | Path) -> TrainConfig:
    """Fill in the input size (the model's native one if unset), the dataset path and its hash, and
    make ``init_from`` absolute (``afford evaluate`` follows it to the pre-training data)."""
    read_views(dataset_dir, tasks=config.tasks, check_images=False)  # clear errors before hashing
    size = config.input_size or model_entry(config.model).input_size
    precision = config.precision
    if precision == "auto":
        cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
        precision = "bf16" if cuda or _cpu_fast_path()[1] else "fp32"
    init_from = str(Path(config.init_from).resolve()) if config.init_from else ""  # findable from any folder
    return replace(config, input_size=size, precision=precision, dataset=str(Path(dataset_dir).resolve()),
                   dataset_hash=views_hash(dataset_dir), init_from=init_from)  # fmt: skip


def _cpu_fast_path() -> tuple[bool, bool]:
    """``(channels_last, bf16)`` for CPU training: channels_last always (oneDNN's preferred layout);
    bf16 autocast where the CPU computes bf16 natively (measured ~2x on AVX512-BF16, see bench_train)."""
    try:
        native_bf16 = bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # private helpers; without them, play safe
        native_bf16 = False
    return True, native_bf16


def _prepare_run_dir(out: Path, config: TrainConfig, resume: bool) -> dict | None:
    """Create or check the run folder; return ``last.pt`` when resuming one that has it."""
    cfg_path = out / "config.json"
    if not resume and not cfg_path.is_file() and any((out / f).is_file() for f in ("best.pt", "last.pt")):
        raise InputError("holds checkpoints but no config.json: a fresh run would write over them; choose another "
                         "--out (or restore config.json and pass --resume)", path=out)
    if cfg_path.is_file():
        if not resume:
            raise InputError("already holds a training run: pass --resume to continue it, or choose another --out", path=out)
        diffs = TrainConfig.load(cfg_path).differences(config)
        if diffs:
            raise InputError(f"cannot resume with a different config ({'; '.join(diffs)})", path=cfg_path)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out, ("config.json", "last.pt", "best.pt", "metrics.csv"))  # a kill's: a checkpoint's is its size
    config.save(cfg_path)
    last = out / "last.pt"
    return load_checkpoint(last, config=config) if resume and last.is_file() else None


def _split_rows(views, dataset_dir, labels) -> tuple[np.ndarray, np.ndarray]:
    """Row numbers (into the cache) of the train and val rows that carry a known label of some task.

    A row with no known label adds nothing to the loss, so it is left out (a single-task distance
    model then steps only over the views with an intersection ahead). A missing split, or a split
    without labelled rows, raises :class:`InputError`.
    """
    where = Path(dataset_dir) / "views.parquet"
    if "split" not in views.columns:
        raise InputError("no 'split' column: assign train/val/test splits first (afford split)", path=where)
    split = views["split"].astype(str).to_numpy()
    labelled = np.logical_or.reduce([known for _, known in labels.values()])
    train_rows = np.flatnonzero((split == "train") & labelled)
    val_rows = np.flatnonzero((split == "val") & labelled)
    tasks = ", ".join(labels)
    for name, rows in (("train", train_rows), ("val", val_rows)):
        if len(rows) == 0:
            raise InputError(f"no usable rows with split == {name!r} (status ok and a known label of {tasks})", path=where)
    return train_rows, val_rows


def _init_from(model: AffordanceModel, config: TrainConfig) -> None:
    """Start from another run's weights (fine-tuning); its model, tasks, input size and loss must match."""
    source = Path(config.init_from)
    path = source / "best.pt" if source.is_dir() else source
    if source.is_dir() and not path.is_file() and len(config.tasks) == 1 and (source / config.tasks[0] / "best.pt").is_file():
        path = source / config.tasks[0] / "best.pt"  # a --single-task run folder: that task's model
    ckpt = load_checkpoint(path, config=config)
    load_weights(model, ckpt, where=path)


def _set_target_stats(model: AffordanceModel, labels, train_rows: np.ndarray) -> None:
    """Standardise the distance target with the training split's known distances."""
    if "distance_to_intersection" in labels:
        values, known = labels["distance_to_intersection"]
        d = values[train_rows][known[train_rows]]
        if len(d) >= 2:
            model.heads.set_target_stats(dist_mean_m=float(d.mean()), dist_std_m=float(d.std()))


def _make_optimizer(model: AffordanceModel, config: TrainConfig) -> torch.optim.Optimizer:
    """RMSprop with Keras's rho/eps; Keras L2 ``l2 * sum(w^2)`` on kernels == weight decay ``2 * l2`` on them."""
    kernels = {id(p) for p in model.kernel_parameters()}
    decay = [p for p in model.parameters() if id(p) in kernels]
    rest = [p for p in model.parameters() if id(p) not in kernels]
    groups = [{"params": decay, "weight_decay": 2.0 * config.l2}, {"params": rest, "weight_decay": 0.0}]
    return torch.optim.RMSprop(groups, lr=config.lr, alpha=config.rmsprop_rho, eps=config.rmsprop_eps)


def _wrap(model: nn.Module, config: TrainConfig, dist: _Distributed) -> nn.Module:
    """DDP (SyncBatchNorm on CUDA) and ``torch.compile`` around the model, as configured."""
    net = model
    if dist.world > 1:
        if dist.device.type == "cuda":
            net = nn.SyncBatchNorm.convert_sync_batchnorm(net)
        net = nn.parallel.DistributedDataParallel(net, device_ids=[dist.device.index] if dist.device.type == "cuda" else None)
    return torch.compile(net) if config.compile else net


def _local_batch(batch_size: int, world: int) -> int:
    if batch_size % world:
        raise InputError(f"batch size {batch_size} is not divisible by the {world} processes")
    if batch_size < 2 * world:
        raise InputError(f"batch size {batch_size} gives a process fewer than 2 images (BatchNorm cannot train on one)")
    return batch_size // world


@contextmanager
def _determinism(deterministic: bool, cuda: bool) -> Iterator[None]:
    """Set torch's determinism switches for one run and restore the caller's afterwards.

    A ``deterministic`` run in a notebook or a study loop must not leave the next, non-deterministic
    run (or the user's own code) on the slower deterministic kernels.
    """
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
              torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)  # fmt: skip
    if deterministic and not before[0]:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # required by deterministic cuBLAS
        torch.use_deterministic_algorithms(True, warn_only=True)  # (imports torch._inductor: ~5 s once)
    torch.backends.cudnn.deterministic = deterministic
    torch.backends.cudnn.benchmark = cuda and not deterministic
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = before[2], before[3]


# ----------------------------------------------------------------------------- data


def _epoch_batches(train_rows, epoch, first, seed, dist, local_batch) -> Iterator[tuple[int, np.ndarray]]:
    """``(batch number, cache rows)`` of this process for ``epoch``, from batch ``first`` on.

    The permutation is ``DistributedSampler``'s (seeded by a hash of ``seed``, plus ``epoch``), so it is
    the same on every resume; rows within a batch are sorted for memmap locality.
    """
    order, _ = _epoch_order(train_rows, epoch, seed, dist)
    n = _n_batches(len(order), local_batch)
    for b in range(first, n):
        stop = len(order) if b == n - 1 else (b + 1) * local_batch
        yield b, np.sort(order[b * local_batch : stop])


def _epoch_order(train_rows, epoch, seed, dist) -> tuple[np.ndarray, np.ndarray]:
    """This process's rows of ``epoch``'s permutation, and those of them that are padding copies.

    ``DistributedSampler`` makes every shard ``ceil(N / world)`` long by appending the permutation's
    first rows again; this process's ``j``-th row is global position ``rank + j * world``, a copy where
    that is ``>= N``. One process: no copies.
    """
    sampler = torch.utils.data.DistributedSampler(  # it seeds with seed + epoch: mix the run's seed first,
        range(len(train_rows)), num_replicas=dist.world, rank=dist.rank, shuffle=True,  # or seed s + 1 would
        seed=int(np.random.SeedSequence([seed, 0x5A]).generate_state(1)[0] >> 1),  # replay seed s one epoch later
    )
    sampler.set_epoch(epoch)
    order = train_rows[np.fromiter(iter(sampler), dtype=np.int64)]
    copy = dist.rank + np.arange(len(order)) * dist.world >= len(train_rows)
    return order, order[copy]


def _unknown_where(known: dict[str, torch.Tensor], rows: np.ndarray, padding: np.ndarray) -> dict[str, torch.Tensor]:
    """``known`` with the padding copies among ``rows`` made unknown: they run forward, weigh nothing."""
    keep = torch.from_numpy(~np.isin(rows, padding)).to(next(iter(known.values())).device)
    return {t: k & keep for t, k in known.items()}


def _n_batches(n_rows: int, batch: int) -> int:
    """Batches per epoch; a last batch of ONE row joins the one before (BatchNorm cannot train on 1 sample)."""
    n = math.ceil(n_rows / batch)
    return n - 1 if n > 1 and n_rows % batch == 1 else n


class _CachedBatches(torch.utils.data.Dataset):
    """Batch ``i`` of a fixed list as ``(b, rows, uint8 pixels)``, read from the cache file (for worker processes)."""

    def __init__(self, path: Path, batches: list[tuple[int, np.ndarray]]):
        self.path, self.batches, self.array = path, batches, None

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int):
        if self.array is None:  # opened in the worker: a memmap must not be pickled (it would copy the data)
            self.array = np.load(self.path, mmap_mode="r")
        b, rows = self.batches[i]
        return b, rows, torch.from_numpy(np.ascontiguousarray(self.array[rows]))

    def __getstate__(self):
        return {**self.__dict__, "array": None}


def _read_batches(cache: ImageCache, batches, workers: int, cuda: bool):
    """``(b, rows, uint8 pixels)`` per batch: in this process, or prefetched by ``workers`` DataLoader processes."""
    if workers == 0:
        for b, rows in batches:
            yield b, rows, torch.from_numpy(np.ascontiguousarray(cache.array[rows]))
        return
    loader = torch.utils.data.DataLoader(_CachedBatches(cache.path, list(batches)), batch_size=None, shuffle=False,
                                         num_workers=workers, pin_memory=cuda, prefetch_factor=4)  # fmt: skip
    for b, rows, pixels in loader:
        yield int(b), np.asarray(rows), pixels


def _load_batch(array, labels, rows, device, cuda):
    """Images as float ``(B, 3, S, S)`` in [0, 1] on ``device``, and ``{task: targets}``, ``{task: known}``."""
    return _to_device(torch.from_numpy(np.ascontiguousarray(array[rows])), labels, rows, device, cuda)


def _to_device(pixels: torch.Tensor, labels, rows, device, cuda):
    """uint8 pixels -> float [0, 1] on ``device``, channels_last, with the rows' targets and known flags."""
    x = pixels
    if cuda:
        x = x.pin_memory().to(device, non_blocking=True)
    x = x.to(device).contiguous(memory_format=torch.channels_last).float().div_(255.0)
    targets = {t: torch.from_numpy(v[rows]).to(device) for t, (v, _) in labels.items()}
    known = {t: torch.from_numpy(k[rows]).to(device) for t, (_, k) in labels.items()}
    return x, targets, known


def _step_seed(seed: int, epoch: int, batch: int, rank: int) -> int:
    """A well-mixed 63-bit seed for one step of one process."""
    return int(np.random.SeedSequence([seed, epoch, batch, rank]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def _autocast(device: torch.device, bf16: bool):
    """bf16 autocast (convolutions and matrix products in bf16, weights and losses fp32), or nothing."""
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()


# ----------------------------------------------------------------------------- validation and records


def _precise_bn(model, array, train_rows, config, dist, device, cuda) -> None:
    """Recompute BatchNorm statistics from ``config.precise_bn`` batches of training images; ranks average them.

    The same images every time (:func:`calibration_rows`), no augmentation (evaluation sees none).
    """
    chunks = calibration_rows(train_rows, seed=config.seed, batch_size=config.batch_size, n_batches=config.precise_bn)

    def batches():  # every process the same number of batches (SyncBatchNorm gathers in each forward)
        for chunk in chunks:
            if len(chunk) >= 2 * dist.world:  # BatchNorm in train mode needs 2 rows per process
                x, _, _ = _load_batch(array, {}, np.sort(chunk[dist.rank :: dist.world]), device, cuda)
                yield x

    with _autocast(device, config.precision == "bf16"):
        recompute_bn_stats(model, batches())
    if dist.world > 1:
        for bn in batchnorm_layers(model):
            for buf in (bn.running_mean, bn.running_var):
                dist.all_reduce(buf)
                buf.div_(dist.world)


@torch.no_grad()
def _validate(model, array, labels, val_rows, config, dist, device, cuda) -> dict[str, float]:
    """Mean loss of each task over this process's share of the val split, all-reduced; plus ``total``."""
    model.eval()
    tasks = config.tasks
    sums = torch.zeros(2, len(tasks), dtype=torch.float64, device=device)  # [loss sum, known count]
    mine = val_rows[dist.rank :: dist.world]
    for start in range(0, len(mine), 2 * config.batch_size):
        x, targets, known = _load_batch(array, labels, mine[start : start + 2 * config.batch_size], device, cuda)
        with _autocast(device, config.precision == "bf16"):
            losses = model.loss(model(x), targets, known)
        for i, t in enumerate(tasks):
            count = known[t].sum()
            sums[0, i] += losses[t].double() * count
            sums[1, i] += count
    dist.all_reduce(sums)
    model.train()
    means = {t: float(sums[0, i] / sums[1, i]) if sums[1, i] > 0 else 0.0 for i, t in enumerate(tasks)}
    return {**means, "total": sum(means.values())}


def _global_batch_means(losses: dict[str, torch.Tensor], known: dict[str, torch.Tensor], dist) -> dict[str, torch.Tensor]:
    """Rescale each process's per-task mean over its known rows so that DDP's gradient average is the
    mean over the known rows of the whole global batch (a rank holding 1 of 9 known distances must
    weigh 1/9, not 1/2)."""
    tasks = list(losses)
    counts = torch.stack([known[t].sum() for t in tasks]).double()
    total = counts.clone()
    dist.all_reduce(total)
    scale = (counts * dist.world / total.clamp(min=1.0)).to(next(iter(losses.values())).dtype)
    return {t: losses[t] * scale[i] for i, t in enumerate(tasks)}


def _share_rank0_bn_stats(model: nn.Module, dist) -> None:
    """CPU DDP (no SyncBatchNorm): each process updated its BatchNorm running statistics from its own
    share of the batches; give every process rank 0's, so validation scores the model rank 0 saves."""
    for bn in batchnorm_layers(model):
        for buf in (bn.running_mean, bn.running_var):
            dist.broadcast(buf, 0)


def _accumulate(sums: dict, losses: dict[str, torch.Tensor], known: dict[str, torch.Tensor]) -> None:
    """Add one batch's per-task mean losses, times their known-label counts, to the epoch's running sums.

    Kept on the device (no sync per step). The epoch's train loss of a task is then the mean over every
    known label it saw, as the validation loss is: a short last batch, or a batch with no known
    distance, does not count as much as a full one.
    """
    for t, v in losses.items():
        n = known[t].sum().double()
        sums[t] = sums.get(t, 0.0) + v.detach().double() * n
        sums[f"n_{t}"] = sums.get(f"n_{t}", 0.0) + n


def _all_reduced(sums: dict, tasks, dist) -> dict[str, float]:
    """The epoch's sums over every process (one collective per validation, on every process)."""
    keys = [k for t in tasks for k in (t, f"n_{t}")]
    values = torch.tensor([float(sums.get(k, 0.0)) for k in keys], dtype=torch.float64, device=dist.device)
    dist.all_reduce(values)
    return dict(zip(keys, values.tolist(), strict=True))


def _metric_rows(epoch: int, step: int, sums: dict[str, float], val: dict[str, float], tasks) -> list[dict]:
    """The train row (per task: mean loss over the epoch's known labels so far) and the val row."""
    train_row = {t: sums.get(t, 0.0) / sums[f"n_{t}"] if sums.get(f"n_{t}", 0.0) > 0 else 0.0 for t in tasks}
    train_row["total"] = sum(train_row.values())
    return [
        {"epoch": epoch, "step": step, "split": "train", **train_row},
        {"epoch": epoch, "step": step, "split": "val", **{t: val[t] for t in tasks}, "total": val["total"]},
    ]


def _write_metrics(path: Path, history: list[dict], tasks) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=["epoch", "step", "split", *(f"loss_{t}" for t in tasks), "total"])
    writer.writeheader()
    for row in history:
        writer.writerow({"epoch": row["epoch"], "step": row["step"], "split": row["split"], "total": f"{row['total']:.6g}",
                         **{f"loss_{t}": f"{row[t]:.6g}" for t in tasks}})  # fmt: skip
    with atomic_open(path, "w", encoding="utf-8", newline="") as f:
        f.write(buf.getvalue())


def _tensorboard(out: Path, step: int):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"), purge_step=step or None)  # purge: no duplicate points after a resume


def _log_tensorboard(writer, rows: list[dict], step: int) -> None:
    if writer is None:
        return
    for row in rows:
        for k, v in row.items():
            if k not in ("epoch", "step", "split"):
                writer.add_scalar(f"{row['split']}/{k}", v, step)
    writer.flush()


def _checkpoint(model, optimizer, config: TrainConfig, pos: _Progress, sums: dict) -> dict:
    """A checkpoint's contents; ``sums``: the epoch's train-loss sums, every process's."""
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    return {
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": pos.epoch,
        "batch_in_epoch": pos.batch, "step": pos.step, "rng": rng, "config": config.to_dict(),
        "history": pos.history, "best_val": pos.best_val,
        "epoch_sums": {k: float(v) for k, v in sums.items()},
    }  # fmt: skip


def _restore_rng(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def _checkpoint_due(config: TrainConfig, step: int, last_save: float) -> bool:
    by_steps = config.checkpoint_every > 0 and step % config.checkpoint_every == 0
    by_time = config.checkpoint_minutes > 0 and time.monotonic() - last_save >= 60.0 * config.checkpoint_minutes
    return by_steps or by_time


@contextmanager
def _progress_bar(console: Console, enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=console, disable=not enabled, transient=True) as bar:  # fmt: skip
        yield bar


# ----------------------------------------------------------------------------- stopping and processes


def _time_share(deadline: float | None, tasks_left: int) -> float | None:
    """The deadline for the next of ``tasks_left`` tasks: an equal share of the time until ``deadline``."""
    if deadline is None:
        return None
    now = time.monotonic()
    return now + max(0.0, deadline - now) / tasks_left


class _StopFlag:
    """Ctrl-C / SIGTERM and the ``max_minutes`` deadline, checked between steps (never mid-update)."""

    def __init__(self, deadline: float | None):
        self.deadline, self.interrupted, self.stopped = deadline, False, False

    def requested(self) -> bool:
        timed_out = self.deadline is not None and time.monotonic() >= self.deadline
        self.stopped = self.stopped or self.interrupted or timed_out
        return self.stopped

    @contextmanager
    def catch_signals(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum, frame):
            if self.interrupted:  # a second Ctrl-C: stop now, last.pt is as of the last checkpoint
                raise KeyboardInterrupt
            self.interrupted = True

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def _use_count(t: torch.Tensor) -> int:
    return t._use_count() if hasattr(t, "_use_count") else 0


def _wait_released(t: torch.Tensor, held: int, timeout_s: float = 10.0) -> None:
    """Wait until the gloo worker thread has dropped its reference to ``t`` after a collective.

    A collective returns once its result is in ``t``, but gloo's worker thread still holds ``t`` for a
    moment (measured: after 30 % of all-reduces). DDP keeps the process group, hence those threads,
    alive until the interpreter exits (PyTorch 2.13: constructing DDP alone does), so a collective
    right before a process ends could leave that thread the tensor's last owner during interpreter
    finalization, where releasing a Python tensor aborts the process ("terminate called without an
    active exception", SIGABRT: a finished torchrun process reported as failed). Waiting here makes
    the caller's thread, which holds the GIL, the last owner. CUDA (NCCL) is not affected.
    """
    if t.device.type != "cpu" or held == 0:
        return
    deadline = time.monotonic() + timeout_s
    while _use_count(t) > held and time.monotonic() < deadline:
        time.sleep(1e-5)


@dataclass
class _Distributed:
    """This process's place in a ``torchrun`` job (world 1 when run alone) and its device."""

    rank: int
    world: int
    device: torch.device
    owns_group: bool = False

    @classmethod
    def start(cls, device_pref: str) -> _Distributed:
        world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device_pref == "cuda" and not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available (use auto or cpu)")
        use_cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
        device = torch.device("cuda", local % torch.cuda.device_count()) if use_cuda else torch.device("cpu")
        if use_cuda:
            torch.cuda.set_device(device)
        owns = False
        if world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if use_cuda else "gloo", rank=rank, world_size=world)
            owns = True
        return cls(rank, world, device, owns)

    def stop(self) -> None:
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()

    def all_reduce(self, t: torch.Tensor, op=None) -> None:
        self._collective(torch.distributed.all_reduce, t, **({} if op is None else {"op": op}))  # default: sum

    def broadcast(self, t: torch.Tensor, src: int = 0) -> None:
        self._collective(torch.distributed.broadcast, t, src)

    def _collective(self, call, t: torch.Tensor, *args, **kwargs) -> None:
        """``call(t, ...)`` in place on every process, returning once gloo has let go of ``t``."""
        if self.world > 1:
            held = _use_count(t)
            call(t, *args, **kwargs)
            _wait_released(t, held)

    def any(self, flag: bool) -> bool:
        """True on every process when ``flag`` is True on any (so all stop at the same step)."""
        if self.world == 1:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        self.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return bool(t.item())

    @contextmanager
    def rank_zero_first(self):
        if self.rank != 0:
            self.barrier()
        yield
        if self.rank == 0:
            self.barrier()
