"""Did a change to the labeller or the splitter move a built dataset's labels or sides?

Relabels every view of ``DATASET/views.parquet`` against ``MAP`` with the installed afford and compares
each label column with the one stored in the dataset, then splits its panoramas again with the config
its ``split.json`` records and compares the sides. Prints one line per column that differs (none: "no
label differs"). Example (the real SF dataset of docs/results.md)::

    python bench/study_relabel.py /work/exp/sfds12 \
        ../shared/data/osm-bayarea-osmnx-fixtures/overpass/overpass-response-8.json.gz
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from afford.dataset.split import SplitConfig, assign_splits
from afford.label import label_views
from afford.osm import RoadNetwork


def _differ(a: pd.Series, b: pd.Series) -> int:
    """Rows where two label columns differ (unknown equals unknown; numbers to the stored 2 decimals)."""
    if pd.api.types.is_float_dtype(a) or pd.api.types.is_float_dtype(b):
        x, y = a.astype("Float64").round(2), b.astype("Float64").round(2)
    else:
        x, y = a.astype(object), b.astype(object)
    x, y = x.astype(object).where(x.notna(), None), y.astype(object).where(y.notna(), None)
    return int(sum(p != q for p, q in zip(x, y, strict=True)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("map", type=Path)
    args = ap.parse_args()
    views = pd.read_parquet(args.dataset / "views.parquet")
    cols = [c for c in ("view_id", "lat", "lon", "heading_deg", "travel_heading_deg") if c in views.columns]
    fresh = label_views(RoadNetwork.from_file(args.map, buildings=False), views[cols])
    shared = [c for c in fresh.columns if c in views.columns and c not in cols]
    diffs = {c: _differ(views[c].reset_index(drop=True), fresh[c].reset_index(drop=True)) for c in shared}
    print(f"{len(views):,} views relabelled against {args.map}; columns compared: {', '.join(shared)}")
    changed = {c: n for c, n in diffs.items() if n}
    print("no label differs" if not changed else "\n".join(f"{c}: {n:,} views differ" for c, n in changed.items()))
    split_json = args.dataset / "split.json"
    if "split" in views.columns and split_json.is_file():
        config = json.loads(split_json.read_text(encoding="utf-8"))["config"]
        if config.get("by") == "like":
            print("split: made --like another dataset; not recomputed")
        else:
            panos = views.groupby("pano_id", sort=True)[["lat", "lon", "split"]].first()
            keys = {k: config[k] for k in SplitConfig.__dataclass_fields__ if k in config}
            sides = assign_splits(panos["lat"].to_numpy(), panos["lon"].to_numpy(), SplitConfig(**keys))
            moved = int((sides != panos["split"].to_numpy(dtype=object)).sum())
            counts = pd.Series(sides).value_counts().sort_index().to_dict()
            print(f"split again with its recorded config: {moved} of {len(panos)} panoramas change side ({counts})")
    return 1 if changed else 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
