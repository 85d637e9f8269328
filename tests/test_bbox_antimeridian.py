"""Boxes given on the command line across the antimeridian (W > E, as in GeoJSON): checks, Overpass, Mapillary, build-dataset."""

from __future__ import annotations

import json
from urllib.parse import parse_qs

import cv2
import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from afford.geo import check_bbox, in_bbox, lon_width_deg, parse_bbox
from afford.imagery.mapillary import BBox
from afford.osm import OverpassConfig, fetch_overpass
from afford.osm.overpass import overpass_query
from osm_fixtures import OsmBuilder, latlon
from replay_server import ReplayServer

FIJI = "-17,178,-16,-179"  # Vanua Levu and Taveuni lie across 180


def test_a_box_with_west_east_of_east_crosses_the_antimeridian():
    box = parse_bbox(FIJI)
    assert box == (-17.0, 178.0, -16.0, -179.0)
    assert lon_width_deg(178.0, -179.0) == pytest.approx(3.0)
    assert in_bbox([-16.5, -16.5, -16.5], [179.9, -179.9, 0.0], box).tolist() == [True, True, False]


def test_a_swapped_city_box_is_refused_not_read_as_the_rest_of_the_earth():
    with pytest.raises(InputError, match=r"359\.9 degrees wide; were W and E swapped"):
        parse_bbox("37.7,-122.4,37.8,-122.5")
    for bad, match in [("1,2,3", "has 3 numbers"), ("a,b,c,d", "not four numbers"), ("0,5,1,5", "different meridians"),
                       ("0,nan,1,2", "non-finite"), ("0,181,1,2", r"\[-180, 180\]"), ("2,0,1,1", "south 2.0 must be below")]:
        with pytest.raises(InputError, match=match):
            parse_bbox(bad)
    assert check_bbox((0, 170, 1, -10)) == (0.0, 170.0, 1.0, -10.0)  # 180 degrees wide: still a box across 180


def test_overpass_asks_a_box_across_180_as_its_two_halves():
    query = overpass_query(parse_bbox(FIJI))
    for half in ("-17.0000000,178.0000000,-16.0000000,180.0000000", "-17.0000000,-180.0000000,-16.0000000,-179.0000000"):
        assert f'way["highway"]({half});' in query and f'way["building"]({half});' in query
    # an ordinary box's query is unchanged, so answers cached before this change are still found
    assert overpass_query((59.99, 5.94, 60.01, 5.96)) == (
        '[out:json][timeout:180];(way["highway"](59.9900000,5.9400000,60.0100000,5.9600000);'
        'way["building"](59.9900000,5.9400000,60.0100000,5.9600000););(._;>;);out;')


def test_overpass_measures_the_area_of_a_box_across_180_along_the_arc(tmp_path):
    # 3 degrees wide, not 357: refused as too large for the right reason, with the right number
    with pytest.raises(InputError, match="bbox covers 3.000 square degrees"):
        fetch_overpass(parse_bbox(FIJI), tmp_path / "m.json")
    b = OsmBuilder(origin=(-16.5, 179.9995))
    b.node("w", -300, 0), b.node("e", 300, 0)
    b.way(1, ["w", "e"], highway="residential")
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=b.overpass_json())
        cfg = OverpassConfig(url=srv.url + "/i")
        assert main(["osm", "fetch", "--bbox", "-16.6,179.9,-16.4,-179.9", "--out", str(tmp_path / "m.json"),
                     "--url", srv.url + "/i", "--cache-dir", str(tmp_path / "c")]) == 0
        sent = parse_qs(srv.log[0].body.decode())["data"][0]
    assert cfg.url.endswith("/i")
    assert "(-16.6000000,179.9000000,-16.4000000,180.0000000)" in sent
    assert "(-16.6000000,-180.0000000,-16.4000000,-179.9000000)" in sent


def test_mapillary_tiles_a_box_across_180_on_each_side_of_it():
    box = BBox.parse("-16.6,179.9,-16.4,-179.9")
    assert box.area_deg2 == pytest.approx(0.2 * 0.2)
    tiles = box.tiles(0.01)
    assert all(t.west < t.east for t in tiles)  # Mapillary wants minLon < maxLon
    assert sum(t.area_deg2 for t in tiles) == pytest.approx(box.area_deg2)
    east = [t for t in tiles if t.west >= 179.9]
    assert east and max(t.east for t in east) == pytest.approx(180.0)
    assert min(t.west for t in tiles if t.east <= -179.9) == pytest.approx(-180.0)
    with pytest.raises(InputError, match="swapped"):
        BBox(37.7, -122.4, 37.8, -122.5).checked()


def _folder_across_180(root, origin):
    (root / "panos").mkdir(parents=True)
    lines = ["pano_id,image,lat,lon,heading_deg,capture_date,links"]
    rng = np.random.default_rng(0)
    for i, east_m in enumerate((-60, -20, 20, 60)):  # two panoramas each side of 180, on an east-west road
        lat, lon = latlon(east_m, 1.5, origin)
        img = rng.integers(0, 255, (128, 256, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "panos" / f"p{i}.jpg"), img)
        lines.append(f"p{i},panos/p{i}.jpg,{lat:.9f},{lon:.9f},90.0,2020-05,")
    (root / "panoramas.csv").write_text("\n".join(lines) + "\n")
    return root


def test_build_dataset_takes_a_bbox_across_180(tmp_path):
    origin = (-16.5, 179.9995)  # 0.0005 degrees (53 m) west of 180
    b = OsmBuilder(origin=origin)
    b.node("w", -300, 0), b.node("j", 0, 0), b.node("e", 300, 0), b.node("s", 0, -200)
    b.node("far", 50_000, 0), b.node("far2", 50_300, 0)
    b.way(1, ["w", "j", "e"], highway="residential")
    b.way(2, ["j", "s"], highway="residential")
    b.way(3, ["far", "far2"], highway="residential")  # 50 km east: outside the box
    osm = b.write(tmp_path / "fiji.osm")
    folder = _folder_across_180(tmp_path / "panos", origin)
    lons = pd.read_csv(folder / "panoramas.csv")["lon"]
    assert lons.min() < 0 < lons.max()
    out = tmp_path / "ds"
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out),
                 "--yaw-offsets", "0,180", "--size", "64", "--bbox", "-16.6,179.9,-16.4,-179.9"]) == 0
    views = pd.read_parquet(out / "views.parquet")
    assert len(views) == 8 and (views["status"] == "ok").all()
    assert set(views["way_id"]) == {1}
    assert json.loads((out / "dataset.json").read_text())["provenance"]["bbox"] == [-16.6, 179.9, -16.4, -179.9]
