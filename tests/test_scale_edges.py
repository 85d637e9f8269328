"""Edges of reading and labelling by box: the poles, the antimeridian, long roads, no-road cells, filters, resumes."""

from __future__ import annotations

import json

import numpy as np
import osmium
import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from afford.geo import bbox_around, geodesic_distance_m, in_bbox
from afford.label import label_views, label_views_in_map
from afford.osm import RoadConfig, RoadNetwork, read_osm
from osm_fixtures import OsmBuilder, raw_osm, tee_junction, view


def _inside(box, lat, lon) -> bool:
    return bool(in_bbox(lat, lon, box))


# ------------------------------------------------------------------ bbox_around at the poles and the antimeridian
def test_bbox_around_near_the_pole_holds_places_on_the_far_side():
    lat = -89.999  # 111 m from the South Pole; the same latitude across the pole is 223 m away
    assert geodesic_distance_m(lat, 0.0, lat, 180.0) < 2000.0
    assert _inside(bbox_around(lat, 0.0, 2000.0), lat, 180.0)


def test_bbox_around_near_the_antimeridian_holds_places_across_it():
    assert geodesic_distance_m(0.0, 179.999, 0.0, -179.999) < 2000.0
    assert _inside(bbox_around(0.0, 179.999, 2000.0), 0.0, -179.999)


def test_label_views_in_map_sees_a_road_across_the_antimeridian(tmp_path):
    # way 12 runs north-south 3.3 m east of the view, on the far side of 180; way 10 is 55 m south of it
    path = raw_osm(tmp_path / "am.osm", {1: (0.0, 179.99), 2: (0.0, 180.0), 3: (0.001, -179.99998),
                                          4: (-0.001, -179.99998)}, {10: [1, 2], 12: [3, 4]})
    views = pd.DataFrame([{"view_id": "v", "lat": 0.0005, "lon": 179.99999, "heading_deg": 0.0,
                           "travel_heading_deg": 0.0}])
    whole = label_views(RoadNetwork.from_file(path), views)
    assert whole["status"].tolist() == ["ok"] and whole["way_id"].tolist() == [12]
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), whole)


def test_label_views_in_map_sees_a_road_past_the_pole(tmp_path):
    # way 10's nodes lie 11 m from the pole at 30 E and 150 E; it passes 5.6 m from a view 1 m from the pole
    path = raw_osm(tmp_path / "pole.osm", {1: (-89.9999, 30.0), 2: (-89.9999, 150.0), 3: (-89.99, 0.0),
                                            4: (-89.98, 0.0)}, {10: [1, 2], 11: [3, 4]})
    views = pd.DataFrame([{"view_id": "v", "lat": -89.99999, "lon": 0.0, "heading_deg": 0.0}])
    whole = label_views(RoadNetwork.from_file(path), views)
    assert whole["status"].tolist() == ["ok"] and whole["way_id"].tolist() == [10]
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), whole)


def test_label_views_in_map_takes_a_view_exactly_at_the_pole(tmp_path):
    path = raw_osm(tmp_path / "pole.osm", {1: (-89.9999, 30.0), 2: (-89.9999, 150.0)}, {10: [1, 2]})
    views = pd.DataFrame([{"view_id": "p", "lat": -90.0, "lon": 0.0, "heading_deg": 0.0}])
    whole = label_views(RoadNetwork.from_file(path), views)  # label_views takes it
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), whole)  # ValueError: frame origin


# ------------------------------------------------------------------ label_views_in_map against label_views
def test_the_labels_near_a_junction_beyond_the_margin_are_those_of_the_whole_map(tmp_path):
    # the view's road meets way 2 at j, 2.2 km north: way 2 lies wholly beyond the 2 km margin, so the
    # tile's network makes j a plain bend. The labels look 100 m ahead at most and do not change; the
    # diagnostics' walk to the next junction does (documented in afford.label.regions).
    b = OsmBuilder()
    b.node("a", 0, -100), b.node("j", 0, 2200), b.node("z", 0, 2400), b.node("b1", 300, 2500)
    b.way(1, ["a", "j", "z"], highway="residential")
    b.way(2, ["j", "b1"], highway="residential")
    path = b.write(tmp_path / "margin.osm")
    views = pd.DataFrame([view("v", 1.0, 0.0, 0.0, 0.0)])
    whole = label_views(RoadNetwork.from_file(path), views, diagnostics=True)
    got = label_views_in_map(read_osm(path), views, diagnostics=True)
    assert whole["junction_walk_m"].iloc[0] == pytest.approx(2200.0, abs=0.02)
    assert np.isnan(got["junction_walk_m"].iloc[0]) and got["dead_end_ahead_m"].iloc[0] == pytest.approx(2400, abs=0.02)
    labels = ["status", "way_id", "offset_m", "heading_angle_deg", "drivable_heading", "intersection_ahead",
              "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane", "reasons"]
    pd.testing.assert_frame_equal(got[labels], whole[labels])


def test_label_views_in_map_with_a_long_way_reaching_far_from_the_views(tmp_path):
    # one 700 km trunk way passing 500 m from the views: the tile's frame centres on it, 346 km east
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="residential")
    b.node("w0", 0, 500), b.node("w1", 700_000, 500)
    b.way(2, ["w0", "w1"], highway="trunk")
    path = b.write(tmp_path / "long.osm")
    got = label_views_in_map(read_osm(path), pd.DataFrame([view("v", 1.0, 0.0, 0.0, 0.0)]))  # InputError: 0.15 %
    assert got["status"].tolist() == ["ok"]


@pytest.mark.parametrize("diagnostics", [False, True])
def test_a_no_road_cell_has_the_dtypes_label_views_gives(tmp_path, diagnostics):
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="residential")
    path = b.write(tmp_path / "one.osm")
    near = [view("a", 1, 0, 0.0, 0.0), view("b", 1, 10, 180.0)]
    far = view("far", 0, 0, 0.0, origin=(40.0, -100.0))  # another continent: its own cell, no road
    got = label_views_in_map(read_osm(path), pd.DataFrame([near[0], far, near[1]]), diagnostics=diagnostics)
    ref = label_views(RoadNetwork.from_file(path), pd.DataFrame(near), diagnostics=diagnostics)
    pd.testing.assert_series_equal(got.dtypes, ref.dtypes)  # status: "string" (pd.NA) instead of "str"
    empty = label_views_in_map(read_osm(path), pd.DataFrame(near).iloc[:0], diagnostics=diagnostics)
    pd.testing.assert_frame_equal(empty, label_views(RoadNetwork.from_file(path), pd.DataFrame(near).iloc[:0],
                                                     diagnostics=diagnostics))


# ------------------------------------------------------------------ read_osm(highways=...) against filtering after
def _write(b: OsmBuilder, tmp_path, fmt: str):
    xml = b.write(tmp_path / "m.osm")
    if fmt == "osm":
        return xml
    if fmt == "json":
        path = tmp_path / "m.json"
        path.write_text(json.dumps(b.overpass_json()), encoding="utf-8")
        return path
    path = tmp_path / "m.osm.pbf"
    with osmium.SimpleWriter(str(path)) as writer:
        for obj in osmium.FileProcessor(str(xml)):
            writer.add(obj)
    return path


@pytest.mark.parametrize("buildings", [True, False])
@pytest.mark.parametrize("fmt", ["osm", "osm.pbf", "json"])
def test_a_way_given_twice_is_read_as_its_first_copy_the_filter_keeps(tmp_path, fmt, buildings):
    b = OsmBuilder()  # merged extracts: way 1 twice, first as a footway, then as residential
    b.node("a", 0, 0), b.node("m", 50, 0), b.node("c", 100, 0)
    b.way(1, ["a", "m", "c"], highway="footway")
    b.way(1, ["a", "m", "c"], highway="residential")
    path = _write(b, tmp_path, fmt)
    assert [t["highway"] for t in read_osm(path).roads.tags] == ["footway"]  # the first copy
    got = read_osm(path, highways={"residential"}, buildings=buildings).roads  # libosmium drops the footway unseen
    assert got.ids.tolist() == [1] and [t["highway"] for t in got.tags] == ["residential"]


@pytest.mark.parametrize("fmt", ["osm", "osm.pbf", "json"])
def test_reading_no_wanted_highways_reads_no_roads(tmp_path, fmt):
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("c", 100, 0)
    b.way(1, ["a", "c"], highway="residential")
    path = _write(b, tmp_path, fmt)
    assert len(read_osm(path, highways=set(), buildings=False).roads) == 0  # .osm/.pbf: TypeError from TagFilter
    with pytest.raises(InputError, match="no drivable roads"):
        RoadNetwork.from_file(path, RoadConfig(drivable_highways=frozenset()), buildings=False)


# ------------------------------------------------------------------ build-dataset --bbox and resuming
def test_build_dataset_records_its_bbox_so_a_resume_with_another_box_is_refused(tmp_path):
    from test_dataset import make_folder

    b = OsmBuilder()
    tee_junction(b)
    osm = b.write(tmp_path / "map.osm")
    folder = make_folder(tmp_path / "panos")
    args = ["build-dataset", "--source", str(folder), "--yaw-offsets", "0,180", "--osm", str(osm)]
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0
    assert main([*args, "--bbox", "59.99,5.9,60.01,6.0", "--out", str(tmp_path / "boxed")]) == 0
    plain, boxed = (json.loads((tmp_path / d / "dataset.json").read_text())["provenance"] for d in ("plain", "boxed"))
    assert plain != boxed  # the box picks the network (and its frame) the views are labelled against


# ------------------------------------------------------------------ the box's fast check from the way's WKB
def test_the_box_check_from_wkb_keeps_what_the_exact_check_keeps(tmp_path):
    # ways libosmium cannot write as a linestring take the exact check: one with a node the extract lacks
    # (its located nodes cross the box), one whose nodes all share one position (inside), one node away
    box = (0.0, 0.0, 1.0, 1.0)
    nodes = {1: (0.5, -2.0), 3: (0.5, 2.0), 4: (0.5, 0.5), 5: (0.5, 0.5), 6: (5.0, 5.0), 7: (5.0, 5.1),
             8: (-0.5, 0.5), 9: (1.5, 0.5)}
    ways = {10: [1, 2, 3],  # node 2 missing: the road is split there, and neither piece has a node in the box
            11: [4, 5],  # two nodes, one position (kept: nodes are told apart by id)
            12: [6, 7],  # far away
            13: [8, 9]}  # crosses the box north to south with both nodes outside it
    path = raw_osm(tmp_path / "m.osm", nodes, ways)
    whole = read_osm(path).roads
    got = read_osm(path, bbox=box).roads
    assert got.ids.tolist() == whole.ids[whole.touching(box)].tolist() == [11, 13]
    nodes[2] = (0.5, 0.0)
    path = raw_osm(tmp_path / "m2.osm", nodes, ways)
    assert read_osm(path, bbox=box).roads.ids.tolist() == [10, 11, 13]
