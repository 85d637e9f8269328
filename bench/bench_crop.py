"""Perspective crops per second on one core: afford's Cropper vs py360convert.e2p.

227x227 views at 100 deg HFOV from a decoded 832x416 and 2048x1024 panorama
(seeded random pixels: remap speed does not depend on content). OpenCV runs on
one thread. "warm" py360convert repeats 8 relative yaws, which its own
lru_cache(8) of sampling grids then serves; "cold" asks a new yaw each call,
as our "new yaw" and "from scratch" rows do. The "tilted" rows level a panorama
leaning 12 deg (``PanoTilt``): the same 8 yaws served from cached tables, a new
tilt every call (what building a dataset of Street View panoramas does: each
has its own tilt, so every table is a miss), and from scratch; against them,
what one would do without tilted crops: rotate the whole panorama level first
(one full equirectangular ``cv2.remap``, its map computed per tilt), then crop
it untilted (which also interpolates twice). A second table gives the pixel
agreement of the two on the same inputs.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
from rich.table import Table

from afford.imagery.crop import CropConfig, Cropper, PanoTilt

YAWS_8 = [-157.5, -112.5, -67.5, -22.5, 22.5, 67.5, 112.5, 157.5]


def _rate(fn, n_per_call: int, budget_s: float) -> float:
    """Best-of-3 crops per second of ``fn`` (each call makes ``n_per_call`` crops).

    ``fn`` gets a call index that keeps counting across the three rounds: the "cold" cases derive a
    new yaw or tilt from it, and an index restarting at 1 each round would ask the second and third
    rounds for the first round's yaws again, which a cache holding them then serves (py360convert's
    8 grids, our 64 tables: a round of fewer calls than that, as in a quick run, timed hits).
    """
    fn(0)
    best, index = 0.0, 1
    for _ in range(3):
        calls, t0 = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - t0) < budget_s / 3 or calls < 3:
            fn(index)
            calls, index = calls + 1, index + 1
        best = max(best, calls * n_per_call / elapsed)
    return best


def _level_whole_panorama(pano: np.ndarray, tilt: PanoTilt) -> np.ndarray:
    """The panorama resampled level: each output pixel's level direction looked up in the tilted image."""
    h, w = pano.shape[:2]
    b = ((np.arange(w, dtype=np.float32) + 0.5) / w - 0.5) * np.float32(2 * math.pi)
    e = (0.5 - (np.arange(h, dtype=np.float32) + 0.5) / h) * np.float32(math.pi)
    ce, se = np.cos(e)[:, None], np.sin(e)[:, None]
    d = (ce * np.sin(b)[None, :], se + 0 * b[None, :], ce * np.cos(b)[None, :])
    x, y, z = (sum(np.float32(r[k]) * d[k] for k in range(3)) for r in tilt.matrix(0.0).tolist())
    map_x = np.arctan2(x, z) * np.float32(w / (2 * math.pi)) + np.float32(w / 2 - 0.5)
    map_y = np.float32(h / 2 - 0.5) - np.arctan2(y, np.sqrt(x * x + z * z)) * np.float32(
        h / math.pi
    )
    map_x[map_x < 0] += w
    return cv2.remap(
        pano, map_x, map_y.clip(0, h - 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
    )


def _cases(pano: np.ndarray):
    import py360convert

    raw = CropConfig(antialias=False)
    cached, floats = Cropper(raw), Cropper(raw, fixed_point=False)
    scratch, aa = Cropper(raw, cache_size=0), Cropper(CropConfig())

    def new_yaw(i: int) -> float:  # never repeats within a run, always a cache miss
        return (i * 7.3191) % 360.0 - 180.0

    yield "ours cached, CV_16SC2 maps", "warm", 1, lambda i: cached.crop(pano, YAWS_8[i % 8])
    yield "ours cached, float32 maps", "warm", 1, lambda i: floats.crop(pano, YAWS_8[i % 8])
    yield "ours cached, crop_many(8)", "warm", 8, lambda i: cached.crop_many(pano, YAWS_8)
    yield "ours antialias, crop_many(8)", "warm", 8, lambda i: aa.crop_many(pano, YAWS_8)
    yield "ours new yaw (table miss)", "cold", 1, lambda i: cached.crop(pano, new_yaw(i))
    yield "ours uncached (scratch)", "cold", 1, lambda i: scratch.crop(pano, YAWS_8[i % 8])
    tilted = Cropper(raw, cache_size=64)
    tilt = PanoTilt(30.0, 12.0)
    yield (
        "ours tilted, cached, crop_many(8)",
        "warm",
        8,
        lambda i: tilted.crop_many(pano, YAWS_8, tilt=tilt),
    )
    yield (  # a new tilt each call: 8 table misses, as for a fresh Street View panorama
        "ours tilted, new tilt, crop_many(8)",
        "cold",
        8,
        lambda i: tilted.crop_many(pano, YAWS_8, tilt=PanoTilt(30.0, 12.0 + (i % 997) * 1e-2)),
    )
    yield (  # the alternative: level the whole panorama (per tilt), then 8 cached untilted crops
        "level whole pano, then crop_many(8)",
        "cold",
        8,
        lambda i: cached.crop_many(
            _level_whole_panorama(pano, PanoTilt(30.0, 12.0 + (i % 997) * 1e-2)), YAWS_8
        ),
    )
    yield (
        "ours tilted, uncached (scratch)",
        "cold",
        1,
        lambda i: scratch.crop(pano, YAWS_8[i % 8], tilt=tilt),
    )
    yield (
        "py360convert warm (8 yaws)",
        "warm",
        1,
        lambda i: py360convert.e2p(pano, 100, YAWS_8[i % 8], 0, (227, 227)),
    )
    yield (
        "py360convert cold (new yaw)",
        "cold",
        1,
        lambda i: py360convert.e2p(pano, 100, new_yaw(i), 0, (227, 227)),
    )


def _agreement(pano: np.ndarray) -> tuple[float, float, float]:
    """Mean |ours - py360convert| (grey levels) with matched focal length, share of differing values, plain call."""
    import py360convert

    fov_matched = math.degrees(2 * math.atan(math.tan(math.radians(50)) * 226 / 227))
    diffs, plains = [], []
    for rel, pitch in [(0.0, 0.0), (30.0, 10.0), (-135.0, -20.0), (180.0, 0.0), (90.0, 0.0)]:
        ours = Cropper(CropConfig(pitch_deg=pitch, antialias=False)).crop(pano, rel).astype(float)
        diffs.append(
            np.abs(
                ours - py360convert.e2p(pano, (fov_matched, fov_matched), rel, pitch, (227, 227))
            )
        )
        plains.append(np.abs(ours - py360convert.e2p(pano, 100.0, rel, pitch, (227, 227))).mean())
    d = np.stack(diffs)
    return float(d.mean()), float((d > 0).mean()), float(np.mean(plains))


def run(console, quick: bool) -> None:
    cv2.setNumThreads(1)
    budget = 0.3 if quick else 1.5
    rng = np.random.default_rng(0)
    table = Table(title="227x227 @ 100 deg crops per second, one core (cv2.setNumThreads(1))")
    for col in ("pano", "method", "crops/s", "us/crop", "x warm", "x cold"):
        table.add_column(col, justify="left" if col in ("pano", "method") else "right")
    agree = Table(title="Agreement with py360convert.e2p (5 yaw/pitch pairs, uint8 RGB)")
    for col in ("panorama", "mean|d| matched f", "values differing", "mean|d| fov=100"):
        agree.add_column(col, justify="right")
    levels = []
    for h, w in ((416, 832), (1024, 2048)):
        pano = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        rows = [(name, state, _rate(fn, n, budget)) for name, state, n, fn in _cases(pano)]
        ref = {state: rate for name, state, rate in rows if name.startswith("py360convert")}
        for name, _state, rate in rows:
            table.add_row(
                f"{w}",
                name,
                f"{rate:,.0f}",
                f"{1e6 / rate:,.0f}",
                f"{rate / ref['warm']:.1f}",
                f"{rate / ref['cold']:.1f}",
            )
        texture = cv2.normalize(cv2.GaussianBlur(pano, (0, 0), 3), None, 0, 255, cv2.NORM_MINMAX)
        m, share, plain = _agreement(texture)
        agree.add_row(f"{w}x{h} noise", f"{m:.4f}", f"{100 * share:.3f} %", f"{plain:.2f}")
        raw, tilt = CropConfig(antialias=False), PanoTilt(30.0, 12.0)
        ours = Cropper(raw).crop_many(texture, YAWS_8, tilt=tilt).astype(float)
        twice = Cropper(raw).crop_many(_level_whole_panorama(texture, tilt), YAWS_8)
        levels.append(f"{w}x{h}: {np.abs(ours - twice).mean():.2f}")
    console.print(table)
    console.print(
        "[dim]x warm / x cold: speed-up over py360convert.e2p warm / cold on the same panorama.[/dim]"
    )
    console.print(agree)
    console.print(
        "Tilted crops vs levelling the whole panorama and then cropping (mean |d|, grey levels; "
        "the second interpolates twice): " + ", ".join(levels)
    )
    console.print(
        "[dim]py360convert puts edge-pixel centres at +-tan(fov/2) (focal 0.44 % longer at 227 px); "
        "'matched focal' passes it the FOV that gives our focal length.[/dim]"
    )
