"""Cross-region generalisation: a run trained in one region, scored on held-out views of others.

Usage::

    python bench/study_cross_region.py RUN TRAIN_DATASET OUT [--panoramas 600]

e.g. ``python bench/study_cross_region.py demo/run demo/dataset xregion`` after ``make demo``.

Regions scored (each labelled from its own OSM map, never seen in training):

* the run's own test split (``TRAIN_DATASET``): the in-region reference;
* rendered West Oakland (``West-Oakland_2016.osm.bz2``, US markings) and the rendered University of
  Waterloo campus (``uw_campus_2025.osm.bz2``; Canada paints yellow centre lines too: US markings),
  rendered with the demo's settings otherwise (6 views per panorama, 15 % of roads given a bike lane);
* real San Francisco Street View (Seff & Xiao's 757 panoramas, the README's split), when
  ``../shared/data`` is there.

The rendered regions are split as the demo splits Helsinki (250 m blocks, 60 m buffer), with half
of the panoramas in test: nothing trains there, the split only keeps the scored views in whole blocks.
Each region's test split is scored twice: against the TRAINING region's constants
(``--baseline-dataset TRAIN_DATASET``: what the model adds over what it could have memorised) and
against the TARGET region's own train-split constants (a constant fitted where it is scored: the
stricter reference when the regions' label shares differ). Prints one ``compare-runs`` table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def _rendered(name: str, osm: Path, out: Path, n: int, seed: int) -> Path:
    from afford.dataset.builder import BuildConfig, build_dataset
    from afford.dataset.split import SplitConfig, split_dataset
    from afford.osm import RoadNetwork
    from afford.synth import SynthSource

    data = out / name
    network = RoadNetwork.from_file(osm)
    source = SynthSource(network, n_panos=n, seed=seed, markings="us", bike_lane_fraction=0.15)
    provenance = {"source": f"synth:{osm.name}?n={n}&seed={seed}&markings=us&bike_lane_fraction=0.15", "osm": osm.name}
    result = build_dataset(source, network, data, BuildConfig(views_per_pano=6, seed=0), provenance=provenance)
    print(f"{name}: {result.views:,} views of {result.panoramas:,} panoramas", file=sys.stderr)
    split_dataset(data, SplitConfig(by="block", block_m=250.0, test_fraction=0.5, val_fraction=0.1, buffer_m=60.0, seed=0))
    return data


def _real_sf(out: Path) -> Path:
    from afford.dataset.builder import BuildConfig, build_dataset, open_source
    from afford.dataset.split import SplitConfig, split_dataset
    from afford.osm import RoadNetwork

    gsv = SHARED / "gsv-sf-mapnet-seff-xiao-2016"
    osm = SHARED / "osm-bayarea-osmnx-fixtures" / "overpass" / "overpass-response-8.json.gz"
    data = out / "sf-real"
    build_dataset(open_source(str(gsv)), RoadNetwork.from_file(osm), data, BuildConfig(),
                  provenance={"source": str(gsv), "osm": str(osm)})
    split_dataset(data, SplitConfig(by="longitude", test_fraction=0.2, val_fraction=0.1, buffer_m=30.0))
    return data


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("train_dataset", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--panoramas", type=int, default=600, help="Rendered panoramas per region.")
    args = parser.parse_args()

    from afford.evaluate import EvaluateConfig, evaluate
    from afford.evaluate.report import compare_runs
    from afford.train import load_run

    fixtures = SHARED / "osm-bayarea-osmnx-fixtures"
    regions = {"in-region (own test split)": args.train_dataset}
    if SHARED.is_dir():
        regions["West Oakland, rendered"] = _rendered("oakland", fixtures / "West-Oakland_2016.osm.bz2", args.out,
                                                      args.panoramas, seed=11)
        regions["Waterloo campus, rendered"] = _rendered("waterloo", SHARED / "osm-waterloo-uwaterloo" / "uw_campus_2025.osm.bz2",
                                                         args.out, args.panoramas, seed=12)
        regions["San Francisco, real Street View"] = _real_sf(args.out)
    else:
        print(f"{SHARED} is absent: only the in-region row", file=sys.stderr)
    run = load_run(args.run)
    config = EvaluateConfig(split="test", n_resamples=2000, figures=False)
    reports = []
    for label, data in regions.items():
        for which, base in (("training region's constants", args.train_dataset), ("target region's constants", data)):
            if data == args.train_dataset and which.startswith("target"):
                continue  # the same thing in region
            slug = f"{data.name}-{'train' if base == args.train_dataset else 'own'}-baseline"
            out = args.out / "reports" / slug
            m = evaluate(run, data, out=out, config=config, baseline_dataset=base)
            reports.append(out)
            n = max(r.get("n_evaluated", 0) for r in m["tasks"].values() if isinstance(r, dict))
            print(f"{label}, baseline = {which}: {out} ({n:,} views)", file=sys.stderr)
    print(compare_runs(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
