"""Crops at the nadir and of odd-width panoramas, duplicate sidecar rows: what a review found (each failed before its fix).

Each test checks the code against an independent numpy reference of the documented conventions
(src/afford/imagery/crop.py module docstring) or against the documented contract.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from afford.imagery.crop import CropConfig, Cropper, compute_maps
from afford.imagery.local import LocalFolderSource


def _ref_map_y(pano_h: int, cfg: CropConfig) -> np.ndarray:
    """OpenCV source rows (pixel i centred at i) of a view at relative yaw 0, per the documented convention."""
    w, h = cfg.size_px
    f = cfg.focal_px
    x = ((np.arange(w) + 0.5 - w / 2) / f)[None, :]
    y = ((h / 2 - (np.arange(h) + 0.5)) / f)[:, None]
    p = math.radians(cfg.pitch_deg)
    xw = np.broadcast_to(x, (h, w))
    yw = y * math.cos(p) + math.sin(p)
    zw = -y * math.sin(p) + math.cos(p)
    elev = np.degrees(np.arctan2(yw, np.hypot(xw, zw)))
    return (90.0 - elev) * pano_h / 180.0 - 0.5


@pytest.mark.parametrize("interpolation", ["linear", "cubic", "lanczos4"])
def test_nadir_is_sampled_as_closely_as_the_zenith(interpolation):
    """Looking straight down must see the panorama's bottom rows as looking up sees its top rows.

    The pole clamp of ``map_y`` is [lo, H-1-hi] with hi = lo + 1 (``_TAPS``): at the top a linear
    kernel may sit on row 0, at the bottom only on row H-2, so the last row is never sampled and
    a disc around the nadir is one pano row off. Flipping the panorama upside down and the pitch
    must flip the view.
    """
    H, W = 64, 128
    pano = np.zeros((H, W, 3), np.uint8)
    pano[..., 0] = (np.arange(H) * 4 % 256).astype(np.uint8)[:, None]  # a distinct value per row
    pano[..., 1] = 90
    up = CropConfig(size_px=(15, 15), fov_deg=20.0, pitch_deg=90.0, interpolation=interpolation, antialias=False)
    down = CropConfig(size_px=(15, 15), fov_deg=20.0, pitch_deg=-90.0, interpolation=interpolation, antialias=False)
    looking_up = Cropper(up, fixed_point=False).crop(pano[::-1].copy(), 0.0)
    looking_down = Cropper(down, fixed_point=False).crop(pano, 0.0)
    diff = np.abs(looking_up[::-1].astype(int) - looking_down.astype(int))
    assert diff.max() <= 1, (
        f"nadir view differs from the flipped zenith view by {diff.max()} grey levels; "
        f"map_y max {compute_maps((H, W), 0.0, down)[1].max()} vs reference {_ref_map_y(H, down).max():.2f}"
    )


def _edge_pano(h: int, w: int, edge_bearing_deg: float) -> np.ndarray:
    """Channel 0 rises from dark to bright across the meridian at ``edge_bearing_deg`` (relative to the centre column)."""
    bearing = (np.arange(w) + 0.5 - w / 2) * 360.0 / w  # documented: column x looks along (x + 0.5 - W/2) * 360/W
    ch = 127.5 + 120 * np.tanh(np.sin(np.radians(bearing - edge_bearing_deg)) * 60.0)
    pano = np.zeros((h, w, 3), np.uint8)
    pano[..., 0] = np.round(ch)[None, :]
    pano[..., 1] = 90
    return pano


def _crossing(profile: np.ndarray) -> float:
    p = profile.astype(float) - 127.5
    i = int(np.flatnonzero((p[:-1] < 0) & (p[1:] >= 0))[0])
    return i + 0.5 + p[i] / (p[i] - p[i + 1])


@pytest.mark.parametrize("width_delta", [-1, 1])
def test_odd_width_panorama_is_not_shifted_by_half_a_pixel(width_delta):
    """check_equirect accepts W = 2H +- 1; the crop then drops the last column and treats W-1 columns as 360 deg.

    The maps take H and W separately, so the image could be sampled as it is; dropping a column moves the
    centre column half a panorama pixel off the heading (here ~1.8 view pixels).
    """
    H = 512
    W = 2 * H + width_delta
    pano = _edge_pano(H, W, 0.0)  # an edge exactly on the centre column's bearing (= the heading)
    cfg = CropConfig(size_px=(101, 31), fov_deg=10.0, antialias=False)
    view = Cropper(cfg, fixed_point=False).crop(pano, 40.0, heading_deg=40.0)
    x = _crossing(view[15, :, 0])
    assert abs(x - cfg.size_px[0] / 2) < 0.2, f"edge at {x:.2f}, expected {cfg.size_px[0] / 2} (W={W})"


def _jpeg(path: Path) -> Path:
    img = np.full((32, 64, 3), 120, np.uint8)
    img[16:, :, 1] = 200
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    path.write_bytes(buf.tobytes())
    return path


def test_a_duplicate_sidecar_row_is_reported_with_its_file_and_line(tmp_path):
    """Every other bad sidecar row is skipped as ``id (panoramas.csv:LINE)``; a duplicate id only as ``id``,
    with the *kept* row's image: when both rows name the same image, nothing says which line to fix."""
    _jpeg(tmp_path / "img" / "a.jpg")
    _jpeg(tmp_path / "img" / "b.jpg")
    (tmp_path / "panoramas.csv").write_text(
        "pano_id,image,lat,lon,heading_deg\n"
        "a,img/a.jpg,1,2,3\n"
        "b,img/b.jpg,1,2,3\n"
        "a,img/a.jpg,1,2,4\n"
    )
    src = LocalFolderSource(tmp_path)
    assert src.pano_ids == ["a", "b"] and src["a"].heading_deg == 3.0
    (what, why), = src.skipped
    assert "duplicate" in why
    assert f"{tmp_path / 'panoramas.csv'}:4" in what + why, src.skipped
