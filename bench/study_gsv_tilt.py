"""How Street View's tilt metadata must be read, measured on the real San Francisco panoramas.

    .venv/bin/python bench/study_gsv_tilt.py [--min-tilt 10] [--max-tilt 90] [--data DIR] [--limit N]

The GSV XML of each panorama carries ``tilt_yaw_deg`` and ``tilt_pitch_deg``. Which way do they
rotate the sphere? Three independent checks, on every panorama tilted more than ``--min-tilt``:

1. **Candidates.** Each reading of the two numbers (yaw from true north or from the panorama's
   centre column; clockwise or counter-clockwise; the lean towards the yaw, or a roll about it; undone
   or applied) becomes a :class:`~afford.imagery.crop.PanoTilt`. Eight 320x320 views at 90 deg HFOV,
   pitch 0, every 45 deg, are cropped with it and
   :func:`~afford.imagery.crop.vertical_edge_error_deg` measures how far their near-vertical edges
   lean. The right reading levels the views: their edges stand vertical. Two readings can mean
   almost the same rotation for one panorama (a yaw from the centre column equals one from north
   when the car drives north), so readings are compared only where their zeniths differ by > 5 deg.
2. **Free fit.** Ignoring the metadata, the zenith is fitted to the near-vertical edges of the
   untilted crops (each edge and the camera span a plane that must contain the zenith; robust
   least squares). Its lean direction and size are then compared with the metadata.
3. **Terrain.** A car on a slope leans with it. The slope to each linked neighbour (from the XML
   ``elevation_egm96_m`` and the positions) is compared with the slope the metadata predict in that
   direction.

Results go to ``bench/out/study_gsv_tilt_<min><band>.json``; docs/gsv-tilt.md reports them. Not part of
``make bench`` (about 2 minutes for the 76 panoramas tilted more than 10 deg).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from afford._io import write_json_atomic
from afford.imagery.crop import CropConfig, Cropper, PanoTilt, vertical_edge_error_deg

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = HERE.parent.parent / "shared" / "data" / "gsv-sf-mapnet-seff-xiao-2016"
YAWS = np.arange(0.0, 360.0, 45.0)
CONFIG = CropConfig(size_px=(320, 320), fov_deg=90.0, antialias=False)

# Readings of (tilt_yaw, tilt_pitch) for a panorama whose centre column looks along h.
CANDIDATES = {
    "none (no levelling)": None,
    "north, lean towards yaw (chosen)": lambda ty, tp, h: PanoTilt(ty, tp),
    "north, applied not undone": lambda ty, tp, h: PanoTilt(ty, -tp),
    "centre column, undone": lambda ty, tp, h: PanoTilt(h + ty, tp),
    "centre column, applied": lambda ty, tp, h: PanoTilt(h + ty, -tp),
    "north ccw, undone": lambda ty, tp, h: PanoTilt(-ty, tp),
    "north ccw, applied": lambda ty, tp, h: PanoTilt(-ty, -tp),
    "centre ccw, undone": lambda ty, tp, h: PanoTilt(h - ty, tp),
    "centre ccw, applied": lambda ty, tp, h: PanoTilt(h - ty, -tp),
    "north, roll about yaw +": lambda ty, tp, h: PanoTilt(ty + 90, tp),
    "north, roll about yaw -": lambda ty, tp, h: PanoTilt(ty + 90, -tp),
    "centre, roll about yaw +": lambda ty, tp, h: PanoTilt(h + ty + 90, tp),
    "centre, roll about yaw -": lambda ty, tp, h: PanoTilt(h + ty + 90, -tp),
}
CHOSEN = "north, lean towards yaw (chosen)"


def _zenith(tilt: PanoTilt | None, heading: float) -> np.ndarray:
    """The true zenith in the panorama's heading frame (right, up, forward)."""
    return np.array([0.0, 1.0, 0.0]) if tilt is None else tilt.matrix(heading)[:, 1]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, max(-1.0, float(a @ b)))))


def _edge_normals(views: np.ndarray) -> np.ndarray:
    """Unit normals (heading frame) of the planes through the camera and each near-vertical edge."""
    w, h = CONFIG.size_px
    f = CONFIG.focal_px
    normals = []
    for yaw, view in zip(YAWS, views, strict=True):
        edges = cv2.Canny(
            cv2.cvtColor(view, cv2.COLOR_RGB2GRAY), 60, 160
        )  # as vertical_edge_error_deg
        lines = cv2.HoughLinesP(edges, 1, np.pi / 180, 40, minLineLength=40, maxLineGap=3)
        if lines is None:
            continue
        x0, y0, x1, y1 = lines.reshape(-1, 4).astype(np.float64).T
        keep = np.abs((np.degrees(np.arctan2(x1 - x0, y1 - y0)) + 90) % 180 - 90) < 35
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

        def ray(px, py, turn=turn):
            d = np.stack([(px + 0.5 - w / 2) / f, (h / 2 - (py + 0.5)) / f, np.ones_like(px)], -1)
            return d @ turn.T

        n = np.cross(ray(x0[keep], y0[keep]), ray(x1[keep], y1[keep]))
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    return np.concatenate(normals) if normals else np.zeros((0, 3))


def _fit_zenith(normals: np.ndarray) -> np.ndarray:
    """The direction closest to lying in every edge plane: Cauchy-weighted least squares (IRLS)."""
    u = np.array([0.0, 1.0, 0.0])
    scale = math.sin(math.radians(2.0))
    for _ in range(20):
        wgt = 1.0 / (1.0 + ((normals @ u) / scale) ** 2)
        _, vecs = np.linalg.eigh((normals * wgt[:, None]).T @ normals)
        u = vecs[:, 0] * np.sign(vecs[1, 0])
    return u


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _terrain(rows: dict[str, dict[str, str]], min_tilt: float) -> dict[str, float]:
    """Measured slope to each linked neighbour vs the slope the metadata predict in that direction."""
    measured, predicted = [], []
    for r in rows.values():
        ty, tp = float(r["tilt_yaw_deg"]), float(r["tilt_pitch_deg"])
        if tp <= min_tilt:
            continue
        lat0, lon0, z0 = float(r["lat"]), float(r["lng"]), float(r["elevation_egm96_m"])
        for link in filter(None, r["links"].split(";")):
            other = rows.get(link.split("@", 1)[0])
            if other is None:
                continue
            north = (float(other["lat"]) - lat0) * 111_132.0
            east = (float(other["lng"]) - lon0) * 111_320.0 * math.cos(math.radians(lat0))
            dist = math.hypot(north, east)
            if dist < 3.0:
                continue
            bearing = math.degrees(math.atan2(east, north))
            measured.append(math.degrees(math.atan2(float(other["elevation_egm96_m"]) - z0, dist)))
            lean = math.tan(math.radians(tp)) * math.cos(math.radians(bearing - ty))
            predicted.append(math.degrees(math.atan(lean)))
    m, p = np.array(measured), np.array(predicted)
    strong = np.abs(p) > 3.0
    return {
        "links": len(m),
        "correlation": float(np.corrcoef(m, p)[0, 1]),
        "same_sign_where_predicted_over_3deg": float((np.sign(m) == np.sign(p))[strong].mean()),
        "least_squares_gain": float((m @ p) / (p @ p)),
        "median_abs_difference_deg": float(np.median(np.abs(m - p))),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--min-tilt", type=float, default=10.0, help="tilt_pitch_deg above which a panorama counts"
    )
    parser.add_argument(
        "--max-tilt", type=float, default=90.0, help="and at or below which (a band of tilts)"
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the gsv-sf-mapnet folder")
    parser.add_argument(
        "--limit", type=int, default=0, help="only the N most tilted panoramas (0 = all)"
    )
    args = parser.parse_args()
    console = Console()
    index = args.data / "index.csv"
    if not index.is_file():
        console.print(f"[red]{index} not found: pass --data[/red]")
        return 2
    with index.open(newline="") as fh:
        rows = {r["pano_id"]: r for r in csv.DictReader(fh)}
    chosen = sorted(
        (r for r in rows.values() if args.min_tilt < float(r["tilt_pitch_deg"]) <= args.max_tilt),
        key=lambda r: -float(r["tilt_pitch_deg"]),
    )
    if args.limit:
        chosen = chosen[: args.limit]
    cv2.setNumThreads(1)
    cropper = Cropper(CONFIG, cache_size=0)
    per_pano = []
    t0 = time.perf_counter()
    with console.status("cropping and measuring") as status:
        for i, r in enumerate(chosen):
            status.update(f"panorama {i + 1}/{len(chosen)}")
            bgr = cv2.imread(str(args.data / "panos" / f"{r['pano_id']}.jpg"))
            image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            h, ty, tp = (
                float(r["pano_yaw_deg"]),
                float(r["tilt_yaw_deg"]),
                float(r["tilt_pitch_deg"]),
            )
            zen_chosen = _zenith(PanoTilt(ty, tp), h)
            record = {
                "pano_id": r["pano_id"],
                "heading_deg": h,
                "tilt_yaw_deg": ty,
                "tilt_pitch_deg": tp,
                "edge_error_deg": {},
                "zenith_from_chosen_deg": {},
            }
            for name, make in CANDIDATES.items():
                tilt = None if make is None else make(ty, tp, h)
                views = cropper.crop_many(image, h + YAWS, heading_deg=h, tilt=tilt)
                err, n = vertical_edge_error_deg(views)
                record["edge_error_deg"][name] = None if n == 0 else err
                record["zenith_from_chosen_deg"][name] = _angle_deg(_zenith(tilt, h), zen_chosen)
                if make is None:
                    u = _fit_zenith(_edge_normals(views))
                    rel = math.degrees(math.atan2(u[0], u[2]))
                    record["fit"] = {
                        "lean_yaw_deg": (h + rel) % 360.0,
                        "lean_deg": math.degrees(math.acos(min(1.0, u[1]))),
                        "d_yaw_north_deg": _wrap(h + rel - ty),
                        "d_yaw_centre_deg": _wrap(rel - ty),
                    }
            per_pano.append(record)
    elapsed = time.perf_counter() - t0

    def err(
        rec, name
    ):  # no near-vertical edge at all: every edge leans more than the 20 deg window
        v = rec["edge_error_deg"][name]
        return 20.0 if v is None else v

    table = Table(
        title=f"{len(per_pano)} panoramas with tilt_pitch in ({args.min_tilt:g}, {args.max_tilt:g}] deg: "
        "mean |angle from vertical| of near-vertical edges, 8 views each"
    )
    for col in (
        "reading of (tilt_yaw, tilt_pitch)",
        "mean",
        "median",
        "improves on none",
        "chosen better / pairs",
        "median chosen/this",
    ):
        table.add_column(col, justify="left" if col.startswith("reading") else "right")
    summary = {}
    for name in CANDIDATES:
        vals = np.array([err(p, name) for p in per_pano])
        none = np.array([err(p, "none (no levelling)") for p in per_pano])
        pairs = [
            (err(p, CHOSEN), err(p, name))
            for p in per_pano
            if p["zenith_from_chosen_deg"][name] > 5.0
        ]
        wins = sum(a < b for a, b in pairs)
        ratio = float(np.median([a / max(b, 1e-9) for a, b in pairs])) if pairs else float("nan")
        summary[name] = {
            "mean": float(vals.mean()),
            "median": float(np.median(vals)),
            "improves_on_none": int((vals < none).sum()),
            "chosen_wins": wins,
            "pairs": len(pairs),
            "median_ratio": ratio,
        }
        table.add_row(
            name,
            f"{vals.mean():.2f}",
            f"{np.median(vals):.2f}",
            "-" if name.startswith("none") else f"{(vals < none).sum()}/{len(vals)}",
            "-" if name == CHOSEN else f"{wins}/{len(pairs)}",
            "-" if name == CHOSEN else f"{ratio:.2f}",
        )
    console.print(table)
    fits = [p["fit"] for p in per_pano]
    d_north = np.abs([f["d_yaw_north_deg"] for f in fits])
    d_centre = np.abs([f["d_yaw_centre_deg"] for f in fits])
    d_lean = np.array(
        [f["lean_deg"] - p["tilt_pitch_deg"] for f, p in zip(fits, per_pano, strict=True)]
    )
    fit = {
        "median_abs_d_yaw_if_north_deg": float(np.median(d_north)),
        "median_abs_d_yaw_if_centre_deg": float(np.median(d_centre)),
        "within_10deg_if_north": int((d_north < 10).sum()),
        "within_10deg_if_centre": int((d_centre < 10).sum()),
        "median_lean_minus_tilt_pitch_deg": float(np.median(d_lean)),
        "median_abs_lean_minus_tilt_pitch_deg": float(np.median(np.abs(d_lean))),
    }
    console.print(
        f"Free zenith fit (no metadata): its lean direction is {fit['median_abs_d_yaw_if_north_deg']:.1f} deg "
        f"(median) from tilt_yaw read from north ({fit['within_10deg_if_north']}/{len(fits)} within 10 deg), "
        f"{fit['median_abs_d_yaw_if_centre_deg']:.1f} deg from it read from the centre column "
        f"({fit['within_10deg_if_centre']}/{len(fits)}); lean - tilt_pitch median "
        f"{fit['median_lean_minus_tilt_pitch_deg']:+.2f} deg (|.| {fit['median_abs_lean_minus_tilt_pitch_deg']:.2f})."
    )
    terrain = _terrain(rows, 5.0)
    console.print(
        f"Terrain ({terrain['links']} links of panoramas tilted > 5 deg): slope to the neighbour vs the slope "
        f"predicted rising towards tilt_yaw by tilt_pitch: correlation {terrain['correlation']:.2f}, same sign "
        f"{100 * terrain['same_sign_where_predicted_over_3deg']:.0f} % where the prediction exceeds 3 deg, "
        f"gain {terrain['least_squares_gain']:.2f}, median |difference| {terrain['median_abs_difference_deg']:.1f} deg."
    )
    console.print(f"[dim]{elapsed:.0f} s[/dim]")
    band = "" if args.max_tilt >= 90 else f"_to_{args.max_tilt:g}"
    out = HERE / "out" / f"study_gsv_tilt_{args.min_tilt:g}{band}.json"
    out.parent.mkdir(exist_ok=True)
    write_json_atomic(
        out,
        {
            "min_tilt_deg": args.min_tilt,
            "summary": summary,
            "free_fit": fit,
            "terrain": terrain,
            "panoramas": per_pano,
        },
    )
    console.print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
