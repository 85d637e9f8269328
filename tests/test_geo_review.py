"""Review s21 (afford.geo): failing tests for what independent references (pyproj.Geod, the TM scale formula) contradict."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pyproj
import pytest

import afford.label.regions as regions
from afford.geo import LocalFrame, bbox_around, grid_bearing_deg, in_bbox, wrap_deg

GEOD = pyproj.Geod(ellps="WGS84")
DOCS_SCALE = Path(__file__).resolve().parents[1] / "docs" / "scale.md"
R_EARTH = 6_371_000.0


def _k_minus_1(x_m: float, lat0: float) -> float:
    """Scale error of a frame at ``x_m`` east of its central meridian (pyproj, and checked against cosh(x/R))."""
    f = LocalFrame(lat0, 0.0)
    lat, lon = f.to_latlon(x_m, 0.0)
    k1 = float(f.scale_factor(lat, lon)) - 1
    assert k1 == pytest.approx(math.cosh(x_m / R_EARTH) - 1, rel=0.02)  # the independent spherical formula
    return k1


# ----------------------------------------------------------------------------- documented scale figures
def _places(number: str) -> int:
    return len(number.split(".")[1]) if "." in number else 0


def _claims(source: str) -> list[tuple[str, str, float, float]]:
    """``(text, number as written, x metres, value of k - 1 it states)`` from one place that quotes the stretch."""
    if source == "geo.scale_factor":  # "1.0006 at 200 km, 1.06 at 2,170 km": k itself
        doc = LocalFrame.scale_factor.__doc__ or ""
        return [(f"{k} at {x} km", k, float(x.replace(",", "")) * 1e3, float(k) - 1)
                for k, x in re.findall(r"(1\.\d+) at ([\d,]+) km", doc)]
    if source == "label.regions":  # "0.06 % at 200 km, 6 % at 2,170 km"
        doc = regions.__doc__ or ""
        return [(f"{p} % at {x} km", p, float(x.replace(",", "")) * 1e3, float(p) / 100)
                for p, x in re.findall(r"([\d.]+) % at ([\d,]+) km", doc)]
    if not DOCS_SCALE.exists():
        pytest.skip("docs/scale.md not present")
    rows = re.findall(r"^\| ([\d,]+) km \| ([\d.]+) % \|$", DOCS_SCALE.read_text(encoding="utf-8"), flags=re.M)
    return [(f"| {x} km | {p} % |", p, float(x.replace(",", "")) * 1e3, float(p) / 100) for x, p in rows]


@pytest.mark.parametrize("source", ["geo.scale_factor", "label.regions", "docs/scale.md"])
def test_documented_frame_stretch_figures_match_the_projection(source):
    # k = cosh(x / R): 200 km from the central meridian is k = 1.000493 (pyproj: 1.000490 to 1.000495 from
    # 0 to 60 N), i.e. 0.049 %, which reads "1.0005" / "0.05 %", not the documented "1.0006" / "0.06 %"
    claims = _claims(source)
    assert claims, f"no stretch figures found in {source}"
    for text, written, x_m, documented in claims:
        # docs/scale.md's table is from the study whose frame lies in Kansas (37 N); the docstrings are general
        for lat0 in (37.0,) if source == "docs/scale.md" else (0.0, 37.0, 60.0):
            k1 = _k_minus_1(x_m, lat0)
            if source == "geo.scale_factor":
                assert round(1 + k1, _places(written)) == pytest.approx(1 + documented), \
                    f"{source}: '{text}' but k = {1 + k1:.6f} there at {lat0} N"
            else:
                assert round(100 * k1, _places(written)) == pytest.approx(100 * documented), \
                    f"{source}: '{text}' but k - 1 = {100 * k1:.4f} % there at {lat0} N"


# ----------------------------------------------------------------------------- convergence at the north pole
def _reference_convergence(frame: LocalFrame, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Grid bearing of a 1 cm step due (true) north, from pyproj.Geod: the meridian convergence by definition."""
    lon2, lat2, _ = GEOD.fwd(lon, lat, np.zeros_like(lat), np.full_like(lat, 0.01))
    x1, y1 = frame.to_xy(lat, lon)
    x2, y2 = frame.to_xy(lat2, lon2)
    return wrap_deg(grid_bearing_deg(x2 - x1, y2 - y1), decimals=None)


def test_convergence_is_right_within_a_metre_of_the_north_pole():
    # convergence_deg steps 1e-5 deg north; from lat > 90 - 1e-5 (1.1 m from the pole) that step lands past 90,
    # PROJ returns inf, and arctan2(inf, inf) gives 45 deg whatever the true value (up to 177 deg off)
    frame = LocalFrame(89.9999, 90.0)
    # the first three lie 5.5 m out and pass today; the last four lie within the last metre
    lat = np.array([89.99995, 89.99995, 89.99995, 89.999995, 89.999995, 89.999995, 89.999993])
    lon = np.array([135.0, 45.0, -90.0, 135.0, 45.0, -90.0, 170.0])
    ref = _reference_convergence(frame, lat, lon)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x, y = frame.to_xy(lat, lon)
        got = wrap_deg(frame.convergence_deg(x, y), decimals=None)
        got_at = wrap_deg(frame.convergence_at_deg(lat, lon, x, y), decimals=None)
    np.testing.assert_allclose(np.abs(wrap_deg(got - ref, decimals=None)), 0.0, atol=0.01, err_msg=f"{got} vs {ref}")
    np.testing.assert_allclose(np.abs(wrap_deg(got_at - ref, decimals=None)), 0.0, atol=0.01,
                               err_msg=f"{got_at} vs {ref}")


def test_a_view_half_a_metre_from_the_north_pole_gets_the_heading_angle_of_one_five_metres_away(tmp_path):
    # a road ringing the pole 11 m out (nodes at lon 0, 90, 180); at lon 135 it runs due east (true bearing 90),
    # so a camera looking at true bearing 30 has heading angle -60, whether it stands 5.5 m or 0.55 m from the pole
    from afford.label import label_views
    from afford.osm import RoadNetwork
    from osm_fixtures import raw_osm

    path = raw_osm(tmp_path / "np.osm", {1: (89.9999, 0.0), 2: (89.9999, 90.0), 3: (89.9999, 180.0)}, {10: [1, 2, 3]})
    views = pd.DataFrame([{"view_id": "5.5m", "lat": 89.99995, "lon": 135.0, "heading_deg": 30.0},
                          {"view_id": "0.55m", "lat": 89.999995, "lon": 135.0, "heading_deg": 30.0}])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = label_views(RoadNetwork.from_file(path), views, diagnostics=True)
    assert got["status"].tolist() == ["ok", "ok"]
    assert got["heading_angle_deg"].tolist() == [-60.0, -60.0]  # [-60.0, 30.0]
    assert got["road_direction_deg"].tolist() == [90.0, 90.0]  # [90.0, 0.0]


# ----------------------------------------------------------------------------- bbox_around margin at the equator
def test_bbox_around_holds_every_place_within_the_margin_at_the_equator():
    # docstring: "every place within margin_m of the box" / "at least margin_m everywhere". A degree of
    # longitude on the WGS84 equator is a * pi / 180 = 111,319.49 m; bbox_around divides by 111,320, so the
    # east-west margin is 4.6e-6 short there (9 mm of 2 km): the place 1,999.998 m due east is left out.
    m = 2000.0
    box = bbox_around([0.0], [10.0], m)
    lon_e, lat_e, _ = GEOD.fwd([10.0, 10.0], [0.0, 0.0], [90.0, 270.0], [m - 0.002, m - 0.002])
    assert in_bbox(lat_e, lon_e, box).all(), (box, lon_e)
    east_m = GEOD.inv(10.0, 0.0, box[3], 0.0)[2]
    assert east_m >= m, f"box reaches {east_m:.4f} m east of the point, margin {m} m"
