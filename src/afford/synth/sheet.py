"""A contact sheet of perspective renders with their auto-labels written under each view.

Views are picked to show the variety a dataset gets: bike lanes, junctions ahead, one to three
lanes, a view looking against the traffic, every weather. Labels are those the dataset builder
would store: computed at the noisy pose the panorama reports, for the view's yaw.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from afford._errors import InputError
from afford._io import write_bytes_atomic, write_json_atomic
from afford.label import LabelConfig, label_views
from afford.synth.source import SynthSource

_OFFSETS = (0.0, 180.0, -35.0, 35.0)
_WANTS = (("bike_lane", 1), ("intersection_ahead", 1), ("num_lanes", 3), ("wrong_way", 1), ("num_lanes", 2),
          ("num_lanes", 1), ("intersection_ahead", 0), ("bike_lane", 1), ("num_lanes", 2), ("intersection_ahead", 1))  # fmt: skip
_CAPTION_PX = 44


def pick_views(sources: list[SynthSource], n: int, *, label_config: LabelConfig = LabelConfig()) -> pd.DataFrame:
    """Choose ``n`` (source, pose, yaw offset) views covering the label classes and weathers.

    Returns one row per view: ``source`` (index into ``sources``), ``pose``, ``yaw_offset_deg``,
    ``heading_deg`` (the view yaw in the panorama's frame) and the label columns.
    """
    frames = []
    for s_i, src in enumerate(sources):
        p = src.poses
        k = len(_OFFSETS)
        views = pd.DataFrame({
            "lat": np.repeat(p.lat, k), "lon": np.repeat(p.lon, k),
            "heading_deg": np.mod(np.repeat(p.heading_deg, k) + np.tile(_OFFSETS, len(p)), 360.0),
            "travel_heading_deg": np.repeat(p.heading_deg, k),
        })  # fmt: skip
        labels = label_views(src.network, views, label_config)
        labels["source"] = s_i
        labels["pose"] = np.repeat(np.arange(len(p)), k)
        labels["yaw_offset_deg"] = np.tile(_OFFSETS, len(p))
        labels["heading_deg"] = views["heading_deg"].to_numpy()
        labels["weather"] = np.repeat(p.weather, k)
        frames.append(labels[labels["status"] == "ok"])
    cands = pd.concat(frames, ignore_index=True)
    cands["rank"] = np.abs(cands["yaw_offset_deg"]).map({0.0: 0, 35.0: 1, 180.0: 2})
    weathers = list(dict.fromkeys(str(w) for s in sources for w in s.config.weather))
    used: set[tuple[int, int]] = set()
    chosen = []
    for j in range(n):
        col, value = _WANTS[j % len(_WANTS)]
        source = j % len(sources)
        weather = weathers[j % len(weathers)]
        free = ~pd.Series([(s, q) in used for s, q in zip(cands["source"], cands["pose"], strict=True)], index=cands.index)
        for mask in ((cands[col] == value) & (cands["weather"] == weather) & (cands["source"] == source),
                     (cands[col] == value) & (cands["source"] == source), cands["source"] == source, cands["pose"] >= 0):  # fmt: skip
            pool = cands[mask.fillna(False) & free]
            if len(pool):
                break
        if not len(pool):
            break
        row = pool.sort_values(["rank", "pose"]).iloc[0]
        used.add((int(row["source"]), int(row["pose"])))
        chosen.append(row)
    return pd.DataFrame(chosen).reset_index(drop=True)


def caption(row: pd.Series) -> tuple[str, str]:
    """Two caption lines of a view's labels (``?`` = unknown)."""
    def get(col: str, fmt: str = "{}") -> str:
        v = row[col]
        if pd.isna(v):
            return "?"
        return fmt.format(round(float(v)) + 0.0) if "f}" in fmt else fmt.format(v)  # + 0.0: never "-0"

    ia = get("intersection_ahead")
    if ia == "1":
        ia += " @" + get("distance_to_intersection_m", "{:.0f}") + "m"
    line1 = f"HA {get('heading_angle_deg', '{:+.0f}')}  DH {get('drivable_heading')}  WW {get('wrong_way')}"
    line2 = f"IA {ia}  NL {get('num_lanes')}  BL {get('bike_lane')}  {row['weather']}"
    return line1, line2


def render_sheet(sources: list[SynthSource], out: str | Path, *, n: int = 12, cols: int = 4,
                 size: int = 227, fov_deg: float = 100.0) -> pd.DataFrame:
    """Write a PNG contact sheet of ``n`` views (``size`` px squares, labels below) and a ``.json`` beside it.

    The labels are the labeller's defaults but for the field of view: a junction is "ahead" within
    ``fov_deg / 2`` of the view's axis, what the ``fov_deg`` render shows.

    Returns the chosen views with their labels. Raises :class:`InputError` if ``out`` is not a ``.png``
    (the ``.json`` beside it would replace a ``.json`` sheet) before rendering anything.
    """
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"the contact sheet is a PNG: name it *.png (its labels go to a .json beside it), got {out}")
    chosen = pick_views(sources, n, label_config=LabelConfig(fov_half_deg=fov_deg / 2.0))
    tiles = []
    scale = max(size / 227.0, 0.45) * 0.42
    for _, row in chosen.iterrows():
        src = sources[int(row["source"])]
        img = src.render_views(int(row["pose"]), [float(row["heading_deg"])], size=(size, size), fov_deg=fov_deg)[0]
        strip = np.full((max(int(_CAPTION_PX * size / 227), 20), size, 3), 255, np.uint8)
        for k, text in enumerate(caption(row)):
            y = int((k + 1) * strip.shape[0] / 2.3)
            cv2.putText(strip, text, (3, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([img, strip], axis=0))
    if not tiles:
        maps = ", ".join(sorted({str(src.map_path or "the map") for src in sources}))
        raise InputError(f"no view of {maps} could be chosen for the sheet: none of the "
                         f"{sum(len(src) for src in sources)} poses has a view labelled 'ok' (on one road, one level); "
                         "try more candidate poses")  # fmt: skip
    cols = max(1, min(cols, len(tiles)))
    blank = np.full_like(tiles[0], 255)
    tiles += [blank] * (-len(tiles) % cols)
    rows = [np.concatenate(tiles[r : r + cols], axis=1) for r in range(0, len(tiles), cols)]
    sheet = np.concatenate(rows, axis=0)
    sheet = (sheet & 0xFE) | 1  # 7 bits per channel: invisible, and the PNG shrinks by ~12 % (docs stay < 500 KB)
    ok, png = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    write_bytes_atomic(out, png.tobytes())
    keep = ["source", "pose", "yaw_offset_deg", "heading_deg", "weather", "status", "way_id", "heading_angle_deg",
            "drivable_heading", "intersection_ahead", "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane"]  # fmt: skip
    table = chosen[keep].astype(object).where(chosen[keep].notna(), None)
    write_json_atomic(out.with_suffix(".json"), {"attribution": "map data (c) OpenStreetMap contributors, ODbL",
                                                 "sources": [s.describe() for s in sources], "views": table.to_dict("records")})  # fmt: skip
    return chosen
