"""Building the real SF dataset (757 GSV panoramas x 6 views), against the obvious per-view loop.

afford: ``build_dataset`` (cached OpenCV remap tables, two threads, one vectorized
labelling call per chunk). The loop a user would otherwise write: for each
panorama, decode with PIL, crop each view with ``py360convert.e2p``, save with
PIL, and label each view alone with ``label_views`` (timed on a subset and
scaled to all panoramas). Target: the full SF build under 60 s on 2 cores.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from rich.table import Table

from afford.dataset.builder import BuildConfig, build_dataset, yaw_offsets
from afford.imagery.local import LocalFolderSource
from afford.label import label_views
from afford.osm import RoadNetwork

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AFFORD_SHARED_DATA", REPO.parent / "shared" / "data"))


def _naive(panos, network, out: Path, config: BuildConfig) -> float:
    import py360convert
    from PIL import Image

    t0 = time.perf_counter()
    for pano in panos:
        image = np.asarray(Image.open(pano.extra["image"] if "image" in pano.extra else pano.load_image()))
        for k, offset in enumerate(yaw_offsets(pano, network, config)):
            view = py360convert.e2p(image, fov_deg=(100, 100), u_deg=float(offset), v_deg=0, out_hw=(227, 227))
            Image.fromarray(view.astype(np.uint8)).save(out / f"{pano.pano_id}_{k}.jpg", quality=95)
            label_views(network, pd.DataFrame({"lat": [pano.lat], "lon": [pano.lon],
                                               "heading_deg": [pano.heading_deg + offset],
                                               "travel_heading_deg": [pano.heading_deg]}))
    return time.perf_counter() - t0


def run(console, quick: bool = False) -> None:
    folder = SHARED / "gsv-sf-mapnet-seff-xiao-2016"
    osm = SHARED / "osm-bayarea-osmnx-fixtures" / "overpass" / "overpass-response-8.json.gz"
    if not folder.is_dir() or not osm.is_file():
        console.print(f"[yellow]needs {folder} and {osm}; skipped[/yellow]")
        return
    config = BuildConfig()
    network = RoadNetwork.from_file(osm)
    source = LocalFolderSource(folder)
    n_naive = 20 if quick else 60
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    table = Table(title=f"Building the SF dataset: {len(source)} panoramas x {config.n_views} views, 227x227, {cores} cores")
    for col in ("route", "panoramas timed", "seconds", "views/s", "time for all panoramas (s)"):
        table.add_column(col, justify="left" if col == "route" else "right")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = build_dataset(source, network, Path(tmp) / "sf", config)
        ours = time.perf_counter() - t0
        naive_dir = Path(tmp) / "naive"
        naive_dir.mkdir()
        naive = _naive(list(source)[:n_naive], network, naive_dir, config)
    scale = len(source) / n_naive
    table.add_row("afford build-dataset", f"{result.panoramas:,}", f"{ours:.1f}", f"{result.views / ours:,.0f}", f"{ours:.1f}")
    table.add_row("PIL + py360convert.e2p + per-view labels", f"{n_naive}", f"{naive:.1f}",
                  f"{n_naive * config.n_views / naive:,.0f}", f"{naive * scale:.0f} (scaled)")
    console.print(table)
    console.print(f"{result.views:,} views; speed-up {naive * scale / ours:.1f}x; target: the full build under 60 s.")
