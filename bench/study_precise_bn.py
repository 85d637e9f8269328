"""Recompute the BatchNorm statistics of a finished run's checkpoint: was its eval-mode collapse the statistics?

    .venv/bin/python bench/study_precise_bn.py RUN OUT [--batches 40] [--checkpoint best]
    afford evaluate OUT --dataset DIR --split test --out REPORT     # then score it as any run

``RUN`` is a (one-model) run folder trained without ``--precise-bn``. Its checkpoint's weights are
kept; every BatchNorm's running mean and variance are recomputed with
:func:`afford.train.precise_bn.recompute_bn_stats` from ``--batches`` batches of un-augmented training
images (:func:`~afford.train.precise_bn.calibration_rows`, as ``afford train --precise-bn``), and ``OUT/`` gets ``config.json`` and
``best.pt`` with the new statistics. The first BatchNorm's mean running variance is printed before
and after. docs/training.md reports what this gave for the ``paper`` heading run on real SF. Not part
of ``make bench`` (minutes for ``paper``).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from afford.dataset.reader import ImageCache, label_arrays, read_views
from afford.train import TrainConfig, load_checkpoint
from afford.train.loop import _split_rows  # the rows afford train steps over
from afford.train.precise_bn import batchnorm_layers, calibration_rows, recompute_bn_stats
from afford.train.run import build_model, save_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--batches", type=int, default=40)
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"))
    args = parser.parse_args()

    config = TrainConfig.load(args.run / "config.json")
    cache = ImageCache(config.dataset, size=config.input_size, views=read_views(config.dataset, tasks=config.tasks))
    train_rows, _ = _split_rows(cache.views, config.dataset, label_arrays(cache.views, config.tasks))
    chunks = calibration_rows(train_rows, seed=config.seed, batch_size=config.batch_size, n_batches=args.batches)

    ckpt = load_checkpoint(args.run / f"{args.checkpoint}.pt", config=config)
    model = build_model(config)
    model.load_state_dict(ckpt["model"])
    model.eval()
    first = batchnorm_layers(model)[0]
    print(f"first BatchNorm, mean running variance before: {float(first.running_var.mean()):.4g}")
    t0 = time.perf_counter()
    batches = (torch.from_numpy(np.array(cache.array[rows])).float().div_(255.0).contiguous(memory_format=torch.channels_last)
               for rows in map(np.sort, chunks))  # fmt: skip
    n = recompute_bn_stats(model, batches)
    print(f"after {n} batches ({time.perf_counter() - t0:.0f} s): {float(first.running_var.mean()):.4g}")
    args.out.mkdir(parents=True, exist_ok=True)
    shutil.copy(args.run / "config.json", args.out / "config.json")
    save_checkpoint(args.out / "best.pt", {**ckpt, "model": model.state_dict()})
    print(f"wrote {args.out / 'best.pt'}")


if __name__ == "__main__":
    main()
