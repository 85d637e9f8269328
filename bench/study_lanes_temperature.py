"""Could a temperature on the lanes head win the lanes MAE back? An oracle check on saved predictions.

For each fold's ``afford evaluate`` report (its ``predictions.parquet`` holds ``num_lanes_p1..p3``),
the lanes probabilities are sharpened or flattened by a temperature ``T`` (``softmax(log p / T)``) and
decoded to their median, as the lanes head decodes. ``T`` is chosen on the *test* views themselves,
so the best row is an upper bound on what a temperature fitted on val could reach. Each fold's
MAE is printed beside the constants 1, 2 and 3 on the same views.

Run: ``python bench/study_lanes_temperature.py REPORT [REPORT ...]`` (e.g. the five
``reports/cv_ft_f*`` of docs/results.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

TEMPERATURES = (1.0, 1.5, 2.0, 3.0, 5.0, 10.0)


def median_class(proba: np.ndarray) -> np.ndarray:
    """1-based class where the cumulative probability first reaches 0.5."""
    return 1 + np.argmax(np.cumsum(proba, axis=1) >= 0.5, axis=1)


def with_temperature(proba: np.ndarray, t: float) -> np.ndarray:
    logits = np.log(np.clip(proba, 1e-9, 1.0)) / t
    q = np.exp(logits - logits.max(axis=1, keepdims=True))
    return q / q.sum(axis=1, keepdims=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", type=Path)
    args = ap.parse_args()
    print("| report | views | MAE at T = " + " / ".join(f"{t:g}" for t in TEMPERATURES)
          + " | best | constant 1 / 2 / 3 |")
    print("|---|---|---|---|---|")
    for report in args.reports:
        preds = pd.read_parquet(report / "predictions.parquet")
        preds = preds[preds["num_lanes_true"].notna()]
        true = preds["num_lanes_true"].to_numpy()
        proba = preds[["num_lanes_p1", "num_lanes_p2", "num_lanes_p3"]].to_numpy()
        maes = [float(np.abs(median_class(with_temperature(proba, t)) - true).mean()) for t in TEMPERATURES]
        consts = [float(np.abs(k - true).mean()) for k in (1, 2, 3)]
        print(f"| {report} | {len(true):,} | " + " / ".join(f"{m:.3f}" for m in maes)
              + f" | {min(maes):.3f} | " + " / ".join(f"{c:.3f}" for c in consts) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
