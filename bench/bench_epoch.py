"""Training end to end, images from disk included: ``afford train`` against the loop a user would write.

bench_train times one optimizer step on images already in memory. A real epoch also reads the
images. The loop a user would otherwise write, the PyTorch tutorial way: a ``Dataset`` that decodes
each view's JPEG with OpenCV and resizes it to the model's input every time it is asked for, a
shuffling ``DataLoader`` with one worker process per core, fp32 NCHW tensors, the same model, loss
and RMSprop step. ``afford train``: the dataset's views decoded and resized once into a uint8 memmap
(``afford.dataset.reader.ImageCache``, built on the first run and reused), batches sliced from it,
channels_last (+ bf16 autocast on CPUs with native bf16), exactly as ``afford train`` runs.

Both train afford-net (128 px, batch 32, no augmentation) for two epochs on the same generated
dataset of 227 px JPEG views; the rate is the second epoch's steady state (its optimizer steps from
the first to the last, so neither the DataLoader's worker start nor validation is counted). The
per-item loop with workers and ``afford train`` alternate, three rounds each, and each keeps its
median; the per-item loop in the main process (0 workers) runs once. The
cache build is timed on its own: it is paid once per dataset and input size, not per epoch.
"""

from __future__ import annotations

import io
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from afford.dataset.reader import ImageCache, label_arrays, read_views
from afford.dataset.synthetic import make_toy_dataset
from afford.label.affordances import TASK_NAMES
from afford.models import create_model
from afford.train import TrainConfig, train
from afford.train.loop import _cpu_fast_path, _split_rows

PLAN = {"full": 960, "quick": 320}  # views in the generated dataset (about 70 % of them train)
ROUNDS = {"full": 3, "quick": 1}
MODEL, SIZE, BATCH = "afford-net", 128, 32


class _JpegViews(torch.utils.data.Dataset):
    """The per-item loop: decode, BGR -> RGB, resize, to a float CHW tensor, with the view's labels."""

    def __init__(self, root: Path, images: list[str], labels: dict, rows: np.ndarray):
        self.root, self.images, self.labels, self.rows = root, images, labels, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int):
        r = self.rows[i]
        image = cv2.cvtColor(cv2.imread(str(self.root / self.images[r])), cv2.COLOR_BGR2RGB)
        image = cv2.resize(image, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(image).permute(2, 0, 1).float().div_(255.0)
        targets = {t: torch.tensor(v[r]) for t, (v, _) in self.labels.items()}
        known = {t: torch.tensor(k[r]) for t, (_, k) in self.labels.items()}
        return x, targets, known


def _train_rows(dataset: Path):
    """The views, their labels and the train rows ``afford train`` steps over."""
    views = read_views(dataset, tasks=TASK_NAMES)
    labels = label_arrays(views, TASK_NAMES)
    return views, labels, _split_rows(views, dataset, labels)[0]


def _rate(stamps: list[float], per_epoch: int, images: int) -> float:
    """Images/s over the second epoch: from its first step's end to its last's, ``images`` trained in between."""
    second = stamps[per_epoch : 2 * per_epoch]
    return images / (second[-1] - second[0])


def _median(runs: list[tuple[float, int]]) -> tuple[float, int]:
    return float(np.median([rate for rate, _ in runs])), runs[0][1]


def naive_rate(dataset: Path, train_set: tuple, workers: int) -> tuple[float, int]:
    """Second-epoch training images/s of the per-item DataLoader loop, and its steps per epoch."""
    views, labels, rows = train_set  # from _train_rows
    data = _JpegViews(dataset, views["image"].tolist(), labels, rows)
    loader = torch.utils.data.DataLoader(data, batch_size=BATCH, shuffle=True, num_workers=workers, drop_last=True,
                                         generator=torch.Generator().manual_seed(0))  # fmt: skip
    torch.manual_seed(0)
    model = create_model(MODEL, input_size=SIZE).train()
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4, alpha=0.9, eps=1e-7)
    stamps = []
    for _epoch in range(2):
        for x, targets, known in loader:
            loss = sum(model.loss(model(x), targets, known).values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            stamps.append(time.perf_counter())
    per_epoch = len(loader)  # full batches only (drop_last)
    return _rate(stamps, per_epoch, BATCH * (per_epoch - 1)), per_epoch


def afford_rate(dataset: Path, out: Path, n_train: int) -> tuple[float, int]:
    """Second-epoch training images/s of ``afford train`` itself (timed through its ``on_step`` hook)."""
    stamps: list[float] = []
    config = TrainConfig(model=MODEL, input_size=SIZE, epochs=2, batch_size=BATCH, augment="none", seed=0,
                         checkpoint_minutes=0, precision="auto", device="cpu")  # fmt: skip  # the per-item loop's device
    quiet = Console(file=io.StringIO())
    train(dataset, config, out, console=quiet, progress=False, on_step=lambda step: stamps.append(time.perf_counter()))
    per_epoch = len(stamps) // 2
    return _rate(stamps, per_epoch, n_train - BATCH), per_epoch  # every train row once, the last batch maybe smaller


def run(console, quick: bool) -> None:
    """Print the table: images/s per path, the cache build, and the speed-up."""
    import logging

    logging.getLogger("afford").setLevel(logging.WARNING)
    n_views = PLAN["quick" if quick else "full"]
    cores = os.cpu_count() or 1
    torch.set_num_threads(cores)
    cl, bf16 = _cpu_fast_path()
    with tempfile.TemporaryDirectory() as tmp:
        dataset = make_toy_dataset(Path(tmp) / "views", n_views, seed=0, size=227)
        t0 = time.perf_counter()
        ImageCache(dataset, size=SIZE, progress=False)
        cache_s = time.perf_counter() - t0
        train_set = _train_rows(dataset)
        # The two paths alternate and each keeps its median: the load of a shared machine drifts.
        runs: dict[str, list[tuple[float, int]]] = {"workers": [], "ours": []}
        for r in range(ROUNDS["quick" if quick else "full"]):
            runs["workers"].append(naive_rate(dataset, train_set, workers=cores))
            runs["ours"].append(afford_rate(dataset, Path(tmp) / f"run{r}", n_train=len(train_set[2])))
        naive = {cores: _median(runs["workers"]), 0: naive_rate(dataset, train_set, workers=0)}
        ours, steps_ours = _median(runs["ours"])
    table = Table(title=f"training from disk: {MODEL} {SIZE} px, batch {BATCH}, {n_views} generated 227 px views, "
                        f"{cores} cores",
                  caption="per-item = decode + resize each JPEG when asked (DataLoader), fp32 NCHW; afford = "
                          f"uint8 memmap cache (built once in {cache_s:.1f} s), "
                          f"{'channels_last' if cl else 'NCHW'}{' + bf16' if bf16 else ''}; "
                          "second epoch's steady state; x = vs the faster per-item row")  # fmt: skip
    for col in ("path", "workers", "steps/epoch", "train img/s", "x"):
        table.add_column(col, justify="left" if col == "path" else "right")
    base = max(rate for rate, _ in naive.values())  # the per-item loop's better setting on this machine
    for w, (rate, steps) in naive.items():
        table.add_row("per-item loop", str(w), str(steps), f"{rate:.1f}", f"{rate / base:.2f}")
    table.add_row("afford train", "0", str(steps_ours), f"{ours:.1f}", f"{ours / base:.2f}")
    console.print(table)
    console.print(f"afford train vs the per-item loop, images read from disk: {ours / naive[cores][0]:.2f}x "
                  f"({cores} DataLoader workers), {ours / naive[0][0]:.2f}x (main process)")  # fmt: skip
