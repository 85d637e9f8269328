"""How afford-net was chosen: candidates trained under one protocol on the toy dataset, then compared.

    .venv/bin/python bench/design_afford_net.py [--views 1200] [--epochs 15] [--only NAME]

Every candidate trains with the same settings (RMSprop, lr 1e-3 unless labelled, batch 32, no
augmentation, default losses, fp32 unless labelled bf16, seed 0) on ``make_toy_dataset(n, seed=7, size=128)``; the best-by-val checkpoint is scored on
the TEST split. Speed is training images/s on this machine's CPU at the candidate's input size
(a few steps of batch 32, after warm-up, in the candidate's precision). Results go to ``bench/out/design_afford_net.json``.
This is not part of ``make bench`` (it takes tens of minutes, the paper model dominating).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from afford.dataset.reader import ImageCache, label_arrays
from afford.dataset.synthetic import make_toy_dataset
from afford.models import count_parameters, create_model, forward_gflops, register_model
from afford.models.affordnet import afford_net
from afford.train import TrainConfig, load_run, train

OUT = Path(__file__).resolve().parent / "out"

# Variants of the afford-net trunk, registered under temporary names for this study only.
VARIANTS = {
    "anet-gap": {"pool": "gap"},
    "anet-deep": {"depths": (2, 2, 2, 2)},
    "anet-narrow": {"widths": (16, 32, 64, 128), "stem": 16},
}
for _name, _kw in VARIANTS.items():
    register_model(_name, input_size=128)(lambda *, _kw=_kw, **a: afford_net(**a, **_kw))

CANDIDATES = [  # (label, model, input size, precision, learning rate)
    ("afford-net@128", "afford-net", 128, "fp32", 1e-3),
    ("afford-net@64", "afford-net", 64, "fp32", 1e-3),
    ("anet-gap@128", "anet-gap", 128, "fp32", 1e-3),
    ("anet-deep@128", "anet-deep", 128, "fp32", 1e-3),
    ("anet-narrow@128", "anet-narrow", 128, "fp32", 1e-3),
    ("seff-alexnet@64", "seff-alexnet", 64, "fp32", 1e-3),
    ("paper@64", "paper", 64, "fp32", 1e-3),
    ("afford-net@128 bf16", "afford-net", 128, "bf16", 1e-3),  # the CPU fast path: does bf16 autocast cost accuracy?
    ("paper@64 lr1e-4", "paper", 64, "fp32", 1e-4),  # the paper's own learning rate, in fairness to it
]


def train_speed(model_name: str, size: int, *, precision: str = "fp32", steps: int = 4, batch: int = 32) -> float:
    """Training images/s: full forward + backward + RMSprop step on random data, in the candidate's
    precision (``bf16``: the forward under bf16 autocast, as its training run)."""
    model = create_model(model_name, input_size=size)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4)
    x = torch.rand(batch, 3, size, size)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = model(x)
        loss = sum(v.float().square().mean() for v in out.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch / float(np.median(times[1:]))


def score(run_dir: Path, dataset: Path) -> dict[str, float]:
    """Test-split metrics of a run: heading MAE (deg, circular), distance MAE (m), accuracies."""
    run = load_run(run_dir)
    cache = ImageCache(dataset, progress=False)
    rows = np.flatnonzero(cache.views["split"].to_numpy() == "test")
    pred = run.predict(np.asarray(cache.array[rows]))
    labels = label_arrays(cache.views.iloc[rows], run.tasks)
    out = {}
    for t in run.tasks:
        y, k = labels[t]
        p = pred[t][k]
        y = y[k]
        if t == "heading_angle":
            out["HA_mae_deg"] = float(np.mean(np.abs((p - y + 180.0) % 360.0 - 180.0)))
        elif t == "distance_to_intersection":
            out["ID_mae_m"] = float(np.mean(np.abs(p - y)))
        elif t == "num_lanes":
            out["NL_acc"] = float(np.mean(p == y))
        else:
            out[f"{t}_acc"] = float(np.mean((p >= 0.5) == (y >= 0.5)))
    return out


def baseline(dataset: Path) -> dict[str, float]:
    """Trivial predictor: train-split circular mean / mean / majority class, scored on test."""
    cache = ImageCache(dataset, progress=False)
    split = cache.views["split"].to_numpy()
    tasks = ("heading_angle", "drivable_heading", "intersection_ahead", "distance_to_intersection", "num_lanes", "wrong_way", "bike_lane")
    labels = label_arrays(cache.views, tasks)
    out = {}
    for t in tasks:
        y, k = labels[t]
        tr, te = y[(split == "train") & k], y[(split == "test") & k]
        if t == "heading_angle":
            r = np.deg2rad(tr)
            m = np.rad2deg(np.arctan2(np.sin(r).mean(), np.cos(r).mean()))
            out["HA_mae_deg"] = float(np.mean(np.abs((m - te + 180.0) % 360.0 - 180.0)))
        elif t == "distance_to_intersection":
            out["ID_mae_m"] = float(np.mean(np.abs(np.median(tr) - te)))
        elif t == "num_lanes":
            vals, counts = np.unique(tr, return_counts=True)
            out["NL_acc"] = float(np.mean(te == vals[counts.argmax()]))
        else:
            out[f"{t}_acc"] = float(np.mean(te == float(tr.mean() >= 0.5)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=1200)
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--only", default="")
    args = ap.parse_args()
    console = Console()
    OUT.mkdir(exist_ok=True)
    work = OUT / "design"
    dataset = make_toy_dataset(work / f"toy{args.views}", args.views, seed=7, size=128)
    results_path = OUT / "design_afford_net.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results["trivial baseline"] = baseline(dataset)
    for label, model, size, precision, lr in CANDIDATES:
        if args.only not in label:
            continue
        run_dir = work / f"run-{label.replace(' ', '-')}-{args.views}-{args.epochs}"
        cfg = TrainConfig(model=model, input_size=size, epochs=args.epochs, batch_size=32, lr=lr, augment="none",
                          seed=0, precision=precision)  # fmt: skip
        t0 = time.perf_counter()
        train(dataset, cfg, run_dir, resume=(run_dir / "config.json").is_file(), console=console, progress=False)
        wall = time.perf_counter() - t0
        m = create_model(model, input_size=size)
        results[label] = {**score(run_dir, dataset), "train_img_s": train_speed(model, size, precision=precision), "wall_s": wall,
                          "params": count_parameters(m), "gflops": forward_gflops(m)}  # fmt: skip
        results_path.write_text(json.dumps(results, indent=2))
        console.print(label, results[label])
    table = Table(title=f"afford-net design: toy dataset, {args.views} views, {args.epochs} epochs, TEST split")
    cols = ["HA_mae_deg", "ID_mae_m", "NL_acc", "drivable_heading_acc", "intersection_ahead_acc", "wrong_way_acc",
            "bike_lane_acc", "train_img_s", "params", "gflops"]  # fmt: skip
    table.add_column("candidate")
    for c in cols:
        table.add_column(c, justify="right")
    for label, r in results.items():
        table.add_row(label, *(f"{r[c]:.3g}" if c in r else "-" for c in cols))
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
