"""Crawl bookkeeping and Street View download speed, against what a user would otherwise use.

1. State cost per panorama as the crawl grows: our SQLite journal (one
   transaction: mark done + enqueue links; WAL, ``synchronous=NORMAL``, so no
   fsync per commit) vs a ``crawl_state.json`` rewritten atomically after every
   panorama with ``json.dump`` (the obvious alternative; not fsynced either, so
   both survive a killed process and neither promises to survive an OS crash).
2. Panoramas per second from a local replay server with per-tile latency:
   our path (streetlevel's URLs and parser, afford's HttpClient, tiles in
   threads, JPEG to disk) vs streetlevel's own stitcher
   (``streetlevel.util.get_equirectangular_panorama``: aiohttp, a session per
   panorama) on the same tiles, same server, same run.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from afford._http import HttpClient, HttpConfig  # noqa: E402
from afford._io import atomic_open  # noqa: E402
from afford.imagery.crawl import CrawlState  # noqa: E402
from replay_server import ReplayServer, Response  # noqa: E402


def _state_costs(n_known: int, n_updates: int) -> tuple[float, float]:
    """Milliseconds per panorama: (SQLite journal, JSON rewrite) with ``n_known`` ids known."""
    with tempfile.TemporaryDirectory() as tmp:
        ids = [f"p{i:07d}" for i in range(n_known)]
        with CrawlState(Path(tmp) / "sql", {"bench": 1}) as state:
            with state.transaction():
                state.add(ids, level=1)
            t0 = time.perf_counter()
            for i in range(n_updates):
                with state.transaction():
                    state.mark_done(ids[i], {"pano_id": ids[i], "lat": 1.0, "lon": 2.0})
                    state.add([f"n{i}a", f"n{i}b"], level=2, parent=ids[i])
            sql_ms = (time.perf_counter() - t0) / n_updates * 1e3
        doc = {"items": {i: {"level": 1, "status": "pending"} for i in ids}}
        path = Path(tmp) / "crawl_state.json"
        t0 = time.perf_counter()
        for i in range(n_updates):
            doc["items"][ids[i]] = {"level": 1, "status": "done", "record": {"lat": 1.0, "lon": 2.0}}
            doc["items"][f"n{i}a"] = doc["items"][f"n{i}b"] = {"level": 2, "status": "pending"}
            # Atomic (temporary file + rename) but not fsynced: what the journal's WAL with
            # synchronous=NORMAL also guarantees, a killed process loses nothing, an OS crash may.
            with atomic_open(path, "w", durable=False, encoding="utf-8") as f:
                json.dump(doc, f)
        json_ms = (time.perf_counter() - t0) / n_updates * 1e3
    return sql_ms, json_ms


def _tile_server(srv: ReplayServer, latency_s: float) -> None:
    rng = np.random.default_rng(0)
    tile = cv2.imencode(".jpg", rng.integers(0, 255, (512, 512, 3), dtype=np.uint8).astype(np.uint8))[1].tobytes()

    def answer(request) -> Response:
        time.sleep(latency_s)
        return Response(200, tile, {"Content-Type": "image/jpeg"})

    srv.route("GET", "/v1/tile", answer)


def _ours(srv: ReplayServer, n: int, out: Path) -> float:
    from afford.imagery.base import Panorama
    from afford.imagery.crawl import encode_jpeg
    from afford.imagery.streetview import StreetViewSource

    tiles = tuple((x, y, f"https://streetviewpixels-pa.googleapis.com/v1/tile?panoid=b&x={x}&y={y}&zoom=2")
                  for x in range(4) for y in range(2))
    extra = {"image_size": (2048, 1024), "tile_size": (512, 512), "tile_urls": tiles, "is_pano": True}
    client = HttpClient("Street View", HttpConfig(rate_per_s=0))
    with StreetViewSource(base_url=srv.url, client=client) as gsv:
        t0 = time.perf_counter()
        for i in range(n):
            pano = Panorama(f"b{i}", 0.0, 0.0, 0.0, "gsv", load_image=lambda: None, extra=extra)
            (out / f"ours{i}.jpg").write_bytes(encode_jpeg(gsv.download(pano)))
        dt = time.perf_counter() - t0
    client.close()
    return n / dt


def _streetlevel(srv: ReplayServer, n: int, out: Path) -> float:
    from streetlevel.dataclasses import Size, Tile
    from streetlevel.util import get_equirectangular_panorama

    tiles = [Tile(x, y, f"{srv.url}/v1/tile?panoid=b&x={x}&y={y}&zoom=2") for x in range(4) for y in range(2)]
    t0 = time.perf_counter()
    for i in range(n):
        image = get_equirectangular_panorama(2048, 1024, Size(512, 512), tiles)
        image.save(out / f"sl{i}.jpg", quality=95)
    return n / (time.perf_counter() - t0)


def run(console, quick: bool) -> None:
    table = Table(title="crawl state: cost per panorama (ms) as the crawl grows")
    for col in ("known ids", "SQLite journal (ours)", "crawl_state.json rewrite", "speed-up"):
        table.add_column(col, justify="right")
    for n_known in (1_000, 10_000) if quick else (1_000, 10_000, 100_000):
        sql_ms, json_ms = _state_costs(n_known, 20 if n_known >= 100_000 else 50)
        table.add_row(f"{n_known:,}", f"{sql_ms:.2f}", f"{json_ms:.2f}", f"{json_ms / sql_ms:.0f}x")
    console.print(table)

    table = Table(title="Street View download, zoom 2 (2048x1024, 8 tiles of 512 px), local server")
    for col in ("tile latency", "ours (HttpClient, 8 threads) pano/s", "streetlevel (aiohttp) pano/s", "ratio"):
        table.add_column(col, justify="right")
    n = 5 if quick else 20
    for latency in (0.0, 0.05):
        with ReplayServer() as srv, tempfile.TemporaryDirectory() as tmp:
            _tile_server(srv, latency)
            ours = _ours(srv, n, Path(tmp))
            theirs = _streetlevel(srv, n, Path(tmp))
        table.add_row(f"{latency * 1e3:.0f} ms", f"{ours:.1f}", f"{theirs:.1f}", f"{ours / theirs:.2f}x")
    console.print(table)
    console.print("[dim]Both fetch the same 8 tiles per panorama from 127.0.0.1 and write a JPEG; ours also "
                  "retries and times out, streetlevel's does not (its rate limit is off here: rate_per_s=0).[/dim]")


if __name__ == "__main__":
    from rich.console import Console

    run(Console(), quick="--quick" in sys.argv)
