"""Contact sheets: a grid of views with their labels written on them, to check labels by eye."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_path, check_out_file
from afford.dataset.reader import read_parquet_file
from afford.dataset.split import SIDES


def label_lines(row: pd.Series) -> list[str]:
    """The labels of one view as short lines (``?`` = unknown)."""

    def v(col: str, fmt: str = "{}") -> str:
        value = row.get(col)
        return "?" if value is None or pd.isna(value) else fmt.format(value)

    if row.get("status") != "ok":
        return [str(row.get("status")), f"yaw {v('yaw_offset_deg', '{:+.0f}')}"]
    ia = v("intersection_ahead")
    if ia == "1":
        ia += f" {v('distance_to_intersection_m', '{:.0f}')}m"
    return [
        f"HA {v('heading_angle_deg', '{:+.1f}')}  DH {v('drivable_heading')}",
        f"IA {ia}  NL {v('num_lanes')}",
        f"WW {v('wrong_way')}  BL {v('bike_lane')}",
    ]


def _annotate(image: np.ndarray, lines: list[str], title: str) -> np.ndarray:
    img = image.copy()
    h, w = img.shape[:2]
    scale = max(0.35, w / 560)
    step = int(16 * scale / 0.4)
    band = step * len(lines) + 6
    img[h - band :] = (img[h - band :] * 0.35).astype(np.uint8)
    img[: step + 4] = (img[: step + 4] * 0.35).astype(np.uint8)
    cv2.putText(img, title[:34], (4, step - 2), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.85, (220, 220, 220), 1, cv2.LINE_AA)
    for k, line in enumerate(lines):
        y = h - band + step * (k + 1)
        cv2.putText(img, line, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 120), 1, cv2.LINE_AA)
    return img


def contact_sheet(
    dataset_dir: str | Path,
    *,
    n: int = 48,
    columns: int = 8,
    split: str | None = None,
    seed: int = 0,
    view_ids: list[str] | None = None,
) -> tuple[np.ndarray, pd.DataFrame]:
    """A grid image (RGB uint8) of ``n`` random views (or ``view_ids``) with labels, and the rows shown."""
    if n < 1 or columns < 1:
        raise InputError(f"n and columns must be at least 1, got n={n}, columns={columns}")
    if not 0 <= seed < 2**32:  # pandas' sample takes numpy's legacy seeds only
        raise InputError(f"seed must be an integer in 0 .. 2**32 - 1, got {seed}")
    root = Path(dataset_dir)
    path = root / "views.parquet"
    if not path.is_file():
        raise DataNotFoundError("no views.parquet here: not a dataset folder", path=root)
    views = read_parquet_file(path)
    if split is not None:
        if "split" not in views.columns:
            raise InputError("no split column yet; run `afford split` first", path=path)
        if split not in SIDES:
            raise InputError(f"--split must be {', '.join(SIDES[:-1])} or {SIDES[-1]}, got {split!r}", path=path)
        views = views[views["split"] == split]
    if view_ids is not None:
        views = views.set_index("view_id").loc[view_ids].reset_index()
    elif len(views) > n:
        views = views.sample(n=n, random_state=seed).sort_values("view_id")
    if views.empty:
        raise InputError("no views to show", path=path)
    tiles = []
    for _, row in views.iterrows():
        bgr = cv2.imread(str(root / row["image"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError("cannot read view image", path=root / row["image"])
        tiles.append(_annotate(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), label_lines(row), str(row["view_id"])))
    th, tw = tiles[0].shape[:2]
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (th + 2), cols * (tw + 2), 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * (th + 2) : r * (th + 2) + th, c * (tw + 2) : c * (tw + 2) + tw] = cv2.resize(tile, (tw, th))
    return sheet, views


def write_contact_sheet(dataset_dir: str | Path, out: str | Path, **kwargs) -> tuple[Path, pd.DataFrame]:
    """:func:`contact_sheet` written to ``out`` (PNG, atomically); returns the path and the rows shown."""
    out = check_out_file(out)  # a folder there, or a file above it, before reading any view
    if out.suffix.lower() != ".png":  # the sheet is PNG bytes: another name would mislabel them
        raise InputError("--out must name a .png file (the contact sheet is a PNG)", path=out)
    sheet, rows = contact_sheet(dataset_dir, **kwargs)
    ok, png = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError("cannot encode the contact sheet as PNG", path=out)
    with atomic_path(out) as tmp:
        tmp.write_bytes(png.tobytes())
    return out, rows
