"""Boxes across the antimeridian and round the poles: scalar and vectorized checks agree, frames, build-dataset."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from afford.cli import main
from afford.geo import LocalFrame, bbox_around, in_bbox
from afford.label import label_views, label_views_in_map
from afford.osm import RoadNetwork, read_osm
from afford.osm.reader import _overlaps, _Wanted
from osm_fixtures import OsmBuilder, raw_osm, tee_junction, view


def _random_boxes(rng, n):
    boxes = [(-1.0, 179.5, 1.0, 180.0), (-1.0, -180.0, 1.0, -179.5), (-1.0, 180.0, 1.0, -180.0),
             (-90.0, -180.0, 90.0, 180.0), (-1.0, 179.0, 1.0, -179.0), (88.0, -180.0, 90.0, 180.0)]
    while len(boxes) < n:
        k = rng.integers(1, 4)
        lat = rng.uniform(-3, 3, k) if rng.random() < 0.8 else rng.uniform(-90, 90, k)
        lon = (rng.choice([179.5, -179.5, 0.0]) + rng.uniform(-1.5, 1.5, k) + 180.0) % 360.0 - 180.0
        if rng.random() < 0.2:
            lon = rng.uniform(-180, 180, k)
        boxes.append(bbox_around(lat, lon, float(rng.choice([100.0, 2000.0, 50_000.0]))))
    return boxes


def _random_map(rng, n_ways):
    nodes, ways, nid = {}, {}, 1
    for w in range(1, n_ways + 1):
        k = int(rng.integers(2, 6))
        lat0 = rng.uniform(-3, 3)
        lon0 = rng.choice([179.5, -179.5, 0.0]) + rng.uniform(-1.5, 1.5)
        refs = []
        for _ in range(k):
            lat = float(np.clip(lat0 + rng.normal(0, 0.3), -90, 90))
            lon = float((lon0 + rng.normal(0, 0.3) + 180.0) % 360.0 - 180.0)
            nodes[nid] = (lat, lon)
            refs.append(nid)
            nid += 1
        ways[w] = refs
    return nodes, ways


# ------------------------------------------------------------------ 1. scalar and vectorized box checks agree
def test_scalar_and_vectorized_box_checks_agree_on_random_ways_and_boxes(tmp_path):
    rng = np.random.default_rng(20261221)
    nodes, ways = _random_map(rng, 300)
    path = raw_osm(tmp_path / "r.osm", nodes, ways)
    whole = read_osm(path).roads
    bounds = whole.bounds()
    boxes = _random_boxes(rng, 200)
    for box in boxes:  # the per-way check of the reader against _overlaps
        scalar = np.array([_Wanted(bbox=box).touches_bbox([(r, *nodes[r]) for r in refs]) for refs in ways.values()])
        np.testing.assert_array_equal(scalar, _overlaps(bounds, box), err_msg=str(box))
        # every way with a node in the box is kept
        has_node = np.array([bool(in_bbox(*np.array([nodes[r] for r in refs]).T, box).any()) for refs in ways.values()])
        assert not (has_node & ~scalar).any(), box
    for box in boxes[:25]:  # and the reader itself against reading everything, then OsmWays.touching
        got = read_osm(path, bbox=box).roads.ids.tolist()
        assert got == whole.ids[whole.touching(box, bounds)].tolist(), box


# ------------------------------------------------------------------ a way that itself crosses the antimeridian
def _across_180(tmp_path):
    # one road from 179.9 E to 179.9 W along the equator (22 km, across 180); the view is 1 m north of it, at 179.999 E
    path = raw_osm(tmp_path / "am.osm", {1: (0.0, 179.9), 2: (0.0, -179.9)}, {10: [1, 2]})
    views = pd.DataFrame([{"view_id": "v", "lat": 0.00001, "lon": 179.999, "heading_deg": 90.0,
                           "travel_heading_deg": 90.0}])
    return path, views


def test_a_way_across_the_antimeridian_is_kept_by_a_box_beside_it(tmp_path):
    path, views = _across_180(tmp_path)
    box = bbox_around(views["lat"], views["lon"], 2000.0)
    assert read_osm(path, bbox=box).roads.ids.tolist() == [10]  # []: its bounds read as [-179.9, 179.9]
    assert read_osm(path).roads.touching(box).tolist() == [True]


def test_label_views_in_map_sees_a_way_across_the_antimeridian(tmp_path):
    path, views = _across_180(tmp_path)
    whole = label_views(RoadNetwork.from_file(path), views)
    assert whole["status"].tolist() == ["ok"] and whole["way_id"].tolist() == [10]
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), whole)  # InputError: no roads


def test_a_box_far_from_the_antimeridian_does_not_read_a_way_across_it(tmp_path):
    # a Russia extract: a road across 180 in Chukotka must not join the network of a box around Moscow's roads
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="residential")
    path = b.write(tmp_path / "local.osm")
    text = path.read_text().replace("</osm>", '  <node id="901" version="1" lat="59.0" lon="179.9"/>\n'
                                    '  <node id="902" version="1" lat="61.0" lon="-179.9"/>\n'
                                    '  <way id="90" version="1"><nd ref="901"/><nd ref="902"/>'
                                    '<tag k="highway" v="primary"/></way>\n</osm>')
    path.write_text(text)
    lat, lon = view("v", 1.0, 0.0, 0.0)["lat"], view("v", 1.0, 0.0, 0.0)["lon"]
    box = bbox_around(lat, lon, 2000.0)
    net = RoadNetwork.from_file(path, bbox=box)  # way 90 is read too: its bounds read as [-179.9, 179.9]
    got = label_views(net, pd.DataFrame([view("v", 1.0, 0.0, 0.0, 0.0)]))  # InputError: frame at ~90 E, 426 %
    assert got["status"].tolist() == ["ok"]
    assert read_osm(path, bbox=box).roads.ids.tolist() == [1]  # [1, 90]


# ------------------------------------------------------------------ 3. views straddling 180 in one group
def test_views_on_both_sides_of_180_label_as_one_network_in_a_frame_at_180(tmp_path):
    b = OsmBuilder(origin=(0.0, 179.9995))
    b.node("w", -300, 0), b.node("j", 0, 0), b.node("e", 300, 0), b.node("n", 0, 200)
    b.way(1, ["w", "j", "e"], highway="residential")
    b.way(2, ["j", "n"], highway="residential")
    path = b.write(tmp_path / "am.osm")
    rows = [view("a", -100, 1, 90.0, 90.0, origin=b.origin), view("b", 100, -1, 270.0, 270.0, origin=b.origin),
            view("c", 1, 50, 0.0, 0.0, origin=b.origin)]
    views = pd.DataFrame(rows)
    assert views["lon"].min() < 0 < views["lon"].max()
    frame = LocalFrame.around(views["lat"], views["lon"])
    assert abs(abs(frame.lon0_deg) - 180.0) < 1e-3
    ref = label_views(RoadNetwork.from_file(path, frame=frame), views)
    got = label_views_in_map(read_osm(path), views)
    pd.testing.assert_frame_equal(got, ref)
    assert (got["status"] == "ok").all()


# ------------------------------------------------------------------ 2. the clamp changes no ordinary frame
def test_the_pole_clamp_changes_no_ordinary_frame():
    rng = np.random.default_rng(3)
    for _ in range(200):
        lat, lon = rng.uniform(-89.99, 89.99, 5), rng.uniform(-180, 180, 5)
        f = LocalFrame.around(lat, lon)
        assert f.lat0_deg == float((lat.min() + lat.max()) / 2)


def test_views_round_the_north_pole_label_as_the_whole_map(tmp_path):
    path = raw_osm(tmp_path / "np.osm", {1: (89.9999, 0.0), 2: (89.9999, 90.0), 3: (89.9999, 180.0)}, {10: [1, 2, 3]})
    # a: the chord from lon 0 to lon 90 crosses meridian 45 at right angles, so the road runs east-west
    # there (true bearing 90 / 270): heading 10 is 80 deg left of 90. (Heading 0 would tie +-90.)
    # b: the chord from lon 90 to lon 180 runs parallel to meridian -135, the view's north: angle 0.
    views = pd.DataFrame([{"view_id": "a", "lat": 89.99995, "lon": 45.0, "heading_deg": 10.0},
                          {"view_id": "b", "lat": 89.99995, "lon": -135.0, "heading_deg": 0.0}])
    whole = label_views(RoadNetwork.from_file(path), views)
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), whole)
    assert whole["heading_angle_deg"].tolist() == pytest.approx([-80.0, 0.0], abs=0.05)


# ------------------------------------------------------------------ 4. build-dataset
def _map_with_long_road(tmp_path, far_only: bool):
    b = OsmBuilder()
    tee_junction(b)
    b.node("w0", 690_000 if far_only else 500, 0), b.node("w1", 700_000, 0)
    b.way(3, ["w0", "w1"], highway="trunk")  # far_only: 690-700 km east; else one 700 km road from beside the panoramas
    return b.write(tmp_path / "map.osm")


def test_build_dataset_with_its_automatic_box_resumes_with_the_same_command(tmp_path):
    from test_dataset import make_folder

    osm = _map_with_long_road(tmp_path, far_only=True)
    folder = make_folder(tmp_path / "panos")
    args = ["build-dataset", "--source", str(folder), "--yaw-offsets", "0,180", "--osm", str(osm),
            "--out", str(tmp_path / "o")]
    assert main(args) == 0
    info = tmp_path / "o" / "dataset.json"
    meta = json.loads(info.read_text())
    assert "bbox" in meta["provenance"]
    info.write_text(json.dumps({**meta, "state": "building"}))  # as if killed before the end
    assert main(args) == 0


def test_build_dataset_with_a_long_road_beside_the_panoramas(tmp_path):
    # the automatic box keeps the 700 km trunk road; a frame centred on the roads would lie 346 km east
    # of the panoramas (0.15 %) and the build would be refused: the frame is centred on the panoramas, as
    # label_views_in_map does for its tiles
    from test_dataset import make_folder

    osm = _map_with_long_road(tmp_path, far_only=False)
    folder = make_folder(tmp_path / "panos")
    assert main(["build-dataset", "--source", str(folder), "--yaw-offsets", "0,180", "--osm", str(osm),
                 "--out", str(tmp_path / "o")]) == 0

