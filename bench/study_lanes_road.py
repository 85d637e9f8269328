"""Does the lanes head fail on real SF because it memorises the streets' buildings? Train it on the road alone.

Writes a copy of a dataset whose images keep only the rows below ``--top`` (default 100 of 227: from just
above the horizon of a level view down, i.e. the road surface, its markings, parked cars and the foot of
the facades), stretched back to the full size so every model and command takes them unchanged; the
labels, splits and view ids are the source's. Then train and score it as any dataset::

    .venv/bin/python bench/study_lanes_road.py sfds12 sfds12_road
    afford train sfds12_road --tasks num_lanes --out runs/sf12_road_nl --epochs 40 --lr 3e-4 \
        --label-smoothing 0.1 --max-minutes 12
    afford evaluate runs/sf12_road_nl --dataset sfds12_road --baseline-dataset sfds12_road --split test \
        --out reports/sf12_road_nl

Measured (this 2-core CPU, 12 minutes, best = epoch 4 of 12): lanes MAE 0.53 [0.44, 0.63] against the
baseline's 0.47, worse beyond the interval, the same as on the whole views (0.53): 90 % of the test
views get 2 lanes, and its "1 lane" answers are right on 22 of 117. So hiding the buildings does not
make the head generalise to the 13 unseen test streets; the data (31 training streets) is the limit.
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

import cv2


def road_only(src: Path, dst: Path, top: int) -> int:
    """Write ``dst`` (a dataset folder) from ``src`` with every image cut to rows ``top:``; returns the image count."""
    if not (src / "views.parquet").is_file():
        raise SystemExit(f"{src}: no views.parquet here (not a dataset folder)")
    if dst.exists():
        raise SystemExit(f"{dst}: already exists; choose another output folder")
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for name in ("dataset.json", "split.json", "views.parquet", "skipped.csv"):
        if (src / name).is_file():
            shutil.copy(src / name, tmp / name)
    n = 0
    for path in sorted((src / "images").glob("*.jpg")):
        image = cv2.imread(str(path))
        if image is None:
            raise SystemExit(f"{path}: not a readable JPEG")
        if not 0 <= top < image.shape[0] - 1:
            raise SystemExit(f"--top {top} is outside the {image.shape[0]}-row image {path}")
        road = cv2.resize(image[top:], (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(tmp / "images" / path.name), road, [cv2.IMWRITE_JPEG_QUALITY, 95])
        n += 1
    os.replace(tmp, dst)  # all or nothing
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("src", type=Path, help="dataset folder (views.parquet, images/)")
    parser.add_argument("dst", type=Path, help="new dataset folder to write")
    parser.add_argument("--top", type=int, default=100, help="first image row kept (default 100 of 227)")
    args = parser.parse_args()
    print(f"{road_only(args.src, args.dst, args.top)} images written to {args.dst}")


if __name__ == "__main__":
    main()
