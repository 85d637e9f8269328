"""The labeller on hand-built maps at 60 N, labels computed by hand from the definitions.

Every map sits 2.95 degrees of longitude east of the UTM zone 31 central
meridian, where grid north is ~2.6 deg off true north: a north-south road is a
true meridian here, so a heading angle of exactly 0.00 catches a grid-bearing bug.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.label import LabelConfig, label_views, summarize
from afford.osm import RoadNetwork
from osm_fixtures import OsmBuilder, view


def labels(net: RoadNetwork, *rows: dict, config: LabelConfig = LabelConfig()) -> pd.DataFrame:
    return label_views(net, pd.DataFrame(rows), config, diagnostics=True).set_index("view_id")


def val(frame: pd.DataFrame, vid: str, col: str):
    v = frame.loc[vid, col]
    return None if pd.isna(v) else v


@pytest.fixture
def straight(tmp_path) -> RoadNetwork:
    """A two-way road due true north, 200 m, 2 lanes (6 m wide), plus a wide 6-lane road 50 m east."""
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="residential", lanes="2")
    b.node("ws", 50, -100), b.node("wn", 50, 100)
    b.way(2, ["ws", "wn"], highway="primary", lanes="6", oneway="yes")
    return RoadNetwork.from_file(b.write(tmp_path / "straight.osm"))


def test_straight_road_heading_and_matching(straight):
    f = labels(
        straight,
        view("fwd", 1.5, 0, 0.0, 0.0),
        view("ten", 0, 0, 10.0, 0.0),
        view("back", 0, 0, 180.0, 0.0),
        view("side", 0, 0, 90.0, 0.0),
        view("far", 11, 0, 0.0, 0.0),
        view("edge", 9.9, 0, 0.0, 0.0),
    )
    assert val(f, "fwd", "status") == "ok"
    assert val(f, "fwd", "way_id") == 1
    assert val(f, "fwd", "offset_m") == pytest.approx(1.5, abs=0.01)
    assert val(f, "fwd", "heading_angle_deg") == 0.0  # a UTM grid bearing would read ~2.6 here
    assert val(f, "fwd", "wrong_way") == 0
    assert val(f, "fwd", "intersection_ahead") == 0  # the road ends without a junction
    assert val(f, "fwd", "drivable_heading") == 1  # ray within 3 + 1 m of the centre line all 15 m
    assert val(f, "fwd", "num_lanes") == 1  # two-way, lanes=2 -> 2 // 2
    assert val(f, "fwd", "bike_lane") == 0
    assert val(f, "ten", "heading_angle_deg") == 10.0
    assert val(f, "ten", "drivable_heading") == 1  # 15 sin 10 = 2.6 m < 4 m
    assert val(f, "back", "heading_angle_deg") == 180.0  # never -180
    assert val(f, "back", "wrong_way") == 1
    assert val(f, "back", "drivable_heading") == 0
    assert val(f, "side", "heading_angle_deg") == 90.0
    assert val(f, "side", "wrong_way") is None and "WW:oblique" in val(f, "side", "reasons")
    assert val(f, "side", "drivable_heading") == 0
    assert val(f, "far", "status") == "no_road" and val(f, "far", "way_id") is None
    assert val(f, "far", "heading_angle_deg") is None and val(f, "far", "reasons") == "no_road"
    assert val(f, "edge", "status") == "ok" and val(f, "edge", "offset_m") == pytest.approx(9.9, abs=0.01)


def test_ray_leaving_the_road_is_not_drivable(straight):
    # From 1.5 m east of the centre line at 10 deg: after 15 m the ray is 1.5 + 2.6 = 4.1 m out (> 3 + 1).
    f = labels(straight, view("v", 1.5, 0, 10.0, 10.0), view("in", 1.0, 0, 10.0, 10.0))
    assert val(f, "v", "heading_angle_deg") == 10.0
    assert val(f, "v", "ray_clear") == 0 and val(f, "v", "drivable_heading") == 0
    assert val(f, "in", "ray_clear") == 1 and val(f, "in", "drivable_heading") == 1  # 1.0 + 2.6 < 4


def test_wrong_way_boundaries_two_way(straight):
    f = labels(
        straight,
        view("w60", 0, 0, 60.0, 0.0),
        view("w120", 0, 0, 120.0, 0.0),
        view("w12001", 0, 0, 120.01, 0.0),
        view("notravel", 0, 0, 170.0),
    )
    assert val(f, "w60", "wrong_way") == 0  # "within 60" includes 60
    assert val(f, "w120", "wrong_way") is None
    assert val(f, "w12001", "wrong_way") == 1
    # Without a travel heading the two-way road's direction is the axis closest to the camera:
    assert val(f, "notravel", "heading_angle_deg") == -10.0
    assert val(f, "notravel", "wrong_way") is None
    assert "WW:no_travel_heading" in val(f, "notravel", "reasons")


def test_drivable_heading_thresholds_on_a_wide_road(straight):
    # 6 lanes one-way north: 18 m wide, a ray point is on road within 10 m of the centre line.
    f = labels(
        straight,
        view("d225", 50, 0, 22.5, 22.5),
        view("d27", 50, 0, 27.0, 27.0),
        view("d325", 50, 0, 32.5, 32.5),
    )
    assert val(f, "d225", "drivable_heading") == 1
    assert val(f, "d27", "drivable_heading") is None and "DH:oblique" in val(f, "d27", "reasons")
    assert val(f, "d325", "drivable_heading") == 0
    assert val(f, "d225", "num_lanes") == 3  # lanes=6 one-way: capped to the paper's 3
    assert val(f, "d225", "wrong_way") == 0


def test_dead_end_ahead(straight):
    f = labels(straight, view("end", 0, 90, 0.0, 0.0), view("notyet", 0, 80, 0.0, 0.0))
    assert val(f, "end", "dead_end_ahead_m") == pytest.approx(10.0, abs=0.01)
    assert val(f, "end", "drivable_heading") == 0  # dead end 10 m ahead
    assert val(f, "end", "intersection_ahead") == 0
    assert val(f, "notyet", "drivable_heading") == 1  # 20 m > 15 m, and the ray (to 95 m) is on the road


@pytest.fixture
def tee(tmp_path) -> RoadNetwork:
    """West-east two-way road through junction J at the origin, a side road north from J; plus a plain way split."""
    b = OsmBuilder()
    b.node("w", -100, 0), b.node("j", 0, 0), b.node("e", 100, 0), b.node("n", 0, 100)
    b.way(10, ["w", "j", "e"], highway="tertiary", lanes="2")
    b.way(11, ["j", "n"], highway="residential")
    # A road 300 m north made of two ways meeting end to end (a plain split, not a junction),
    # crossed by a footway sharing one of its nodes (footways never make junctions).
    b.node("a", -100, 300), b.node("m", 0, 300), b.node("c", 100, 300), b.node("x", 50, 300)
    b.node("fs", 50, 290), b.node("fn", 50, 310)
    b.way(20, ["a", "m"], highway="residential")
    b.way(21, ["m", "x", "c"], highway="residential")
    b.way(22, ["fs", "x", "fn"], highway="footway")
    return RoadNetwork.from_file(b.write(tmp_path / "tee.osm"))


def test_tee_junction_graph(tee):
    assert tee.summary()["junctions"] == 1
    j = tee.junction_nodes[0]
    assert tee.node_degree[j] == 3


def test_intersection_ahead_distance_and_fov(tee):
    f = labels(
        tee,
        view("near", -20, -1.5, 90.0, 90.0),
        view("thirty", -30, -1.5, 90.0, 90.0),
        view("forty", -40, -1.5, 90.0, 90.0),
        view("away", -20, -1.5, 270.0, 270.0),
        view("fov", -6, -9, 90.0, 90.0),
        view("hundred", -100, 0.5, 90.0, 90.0),
    )
    assert val(f, "near", "intersection_ahead") == 1
    assert val(f, "near", "distance_to_intersection_m") == pytest.approx(20.0, abs=0.01)
    assert val(f, "thirty", "intersection_ahead") == 1  # exactly 30 m counts
    assert val(f, "thirty", "distance_to_intersection_m") == pytest.approx(30.0, abs=0.01)
    assert val(f, "forty", "intersection_ahead") is None and "ID:beyond_30m" in val(f, "forty", "reasons")
    assert val(f, "forty", "distance_to_intersection_m") is None
    assert val(f, "away", "intersection_ahead") == 0  # west: the road ends 80 m on
    # Junction 6 m along the road but 56 deg to the left of the camera (it stands 9 m off the road):
    assert val(f, "fov", "way_id") == 10
    assert val(f, "fov", "intersection_ahead") is None and "ID:outside_fov" in val(f, "fov", "reasons")
    # A junction at exactly 100 m counts as "within 100 m": unknown, not 0.
    assert val(f, "hundred", "junction_walk_m") == pytest.approx(100.0, abs=0.01)
    assert val(f, "hundred", "intersection_ahead") is None


def test_camera_in_a_junction(tee):
    rows = [view("past", 2, 0, 90.0, 90.0), view("at", 0, -1, 90.0, 90.0), view("before", -3, 0, 90.0, 90.0),
            view("approach", -6, 0, 90.0, 90.0)]
    f = labels(tee, *rows)
    # 2 m past J looking east: the walk finds no junction ahead, but the camera stands in the intersection.
    assert val(f, "past", "intersection_ahead") is None and "ID:in_junction" in val(f, "past", "reasons")
    assert val(f, "at", "intersection_ahead") is None and "ID:in_junction" in val(f, "at", "reasons")
    assert val(f, "before", "intersection_ahead") is None  # 3 m from its centre: inside the junction too
    assert val(f, "approach", "intersection_ahead") == 1  # 6 m before J, in view
    assert val(f, "approach", "distance_to_intersection_m") == pytest.approx(6.0, abs=0.01)
    literal = labels(tee, *rows, config=LabelConfig(unknown_in_junction=False))
    assert val(literal, "past", "intersection_ahead") == 0


def test_way_split_and_footway_are_not_junctions(tee):
    f = labels(tee, view("split", -60, 301, 90.0, 90.0), view("foot", 50, 295, 0.0, 0.0))
    # Walking east from x = -60: through the split at x = 0 and the footway crossing at 50, to the end at 100.
    assert val(f, "split", "intersection_ahead") == 0
    # The view stands on the footway, 5 m from the road: it matches the road, never the footway.
    assert val(f, "foot", "way_id") in (20, 21) and val(f, "foot", "offset_m") == pytest.approx(5.0, abs=0.01)


def test_turning_at_a_junction_is_drivable(tee):
    f = labels(
        tee,
        view("turn", -3, 0, 0.0, 90.0),  # 3 m before J, looking north up the side road
        view("early", -8, 0, 0.0, 90.0),  # 8 m before J: outside the 5 m junction radius
        view("uturn", 3, 0, 270.0, 90.0),  # just past J looking back west: a U-turn
    )
    assert val(f, "turn", "heading_angle_deg") == -90.0
    assert val(f, "turn", "near_junction") == 1 and val(f, "turn", "legal_heading_angle_deg") == 0.0
    assert val(f, "turn", "drivable_heading") == 1
    assert val(f, "early", "drivable_heading") == 0
    assert val(f, "uturn", "drivable_heading") == 0  # wrong way too: 180 deg from the travel heading


@pytest.fixture
def oneways(tmp_path) -> RoadNetwork:
    """A cross junction: N-S one-way northbound (2 lanes), W-E two-way with directional lanes and a bike lane.

    Plus, far away, a southbound one-way drawn south-to-north (oneway=-1) and roads with odd lane tags.
    """
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("j", 0, 0), b.node("n", 0, 100), b.node("w", -100, 0), b.node("e", 100, 0)
    b.way(30, ["s", "j", "n"], highway="secondary", oneway="yes", lanes="2")
    b.way(31, ["w", "j", "e"], highway="secondary", lanes="3", lanes__forward="2", lanes__backward="1",
          cycleway__right="lane")
    b.node("rs", 1000, -100), b.node("rn", 1000, 100)
    b.way(32, ["rs", "rn"], highway="residential", oneway="-1", lanes="1")
    b.node("u1", 2000, -100), b.node("u2", 2000, 100)
    b.way(33, ["u1", "u2"], highway="residential", lanes="2;3", cycleway="track")
    b.node("t1", 3000, -100), b.node("t2", 3000, 100)
    b.way(34, ["t1", "t2"], highway="residential", oneway="yes")
    b.node("r1", 4000, -100), b.node("r2", 4000, 100)
    b.way(35, ["r1", "r2"], highway="primary", lanes="2", lanes__forward="2")  # backward: 2 - 2 = 0 -> unknown
    b.node("m1", 5000, -100), b.node("m2", 5000, 100)
    b.way(36, ["m1", "m2"], highway="motorway", lanes="3")  # implied one-way along the node order
    b.node("k1", 6000, -100), b.node("k2", 6000, 100)
    b.way(37, ["k1", "k2"], highway="motorway", oneway="no", lanes="4")  # explicit two-way wins
    return RoadNetwork.from_file(b.write(tmp_path / "oneways.osm"))


def test_one_way_roads(oneways):
    f = labels(
        oneways,
        view("legal", 1.5, -30, 0.0, 0.0),
        view("against", 1.5, -30, 180.0, 180.0),
        view("lookback", 1.5, -30, 180.0, 0.0),
        view("rev", 1000, 0, 180.0, 180.0),
        view("rev_wrong", 1000, 0, 0.0, 0.0),
        view("motorway", 5000, 0, 180.0, 180.0),
        view("motorway_no", 6000, 0, 180.0, 180.0),
    )
    assert val(f, "legal", "heading_angle_deg") == 0.0 and val(f, "legal", "wrong_way") == 0
    assert val(f, "legal", "intersection_ahead") == 1
    assert val(f, "legal", "distance_to_intersection_m") == pytest.approx(30.0, abs=0.01)
    assert val(f, "legal", "num_lanes") == 2 and val(f, "legal", "bike_lane") == 0
    # Driving south on a northbound one-way: the travel direction stays the legal one.
    assert val(f, "against", "heading_angle_deg") == 180.0 and val(f, "against", "wrong_way") == 1
    assert val(f, "against", "drivable_heading") == 0
    assert val(f, "against", "intersection_ahead") == 0  # walking south: the road ends
    assert val(f, "lookback", "wrong_way") == 1  # one-way: the reference is the legal direction
    assert val(f, "rev", "heading_angle_deg") == 0.0 and val(f, "rev", "wrong_way") == 0
    assert val(f, "rev", "num_lanes") == 1
    assert val(f, "rev_wrong", "heading_angle_deg") == 180.0 and val(f, "rev_wrong", "wrong_way") == 1
    assert val(f, "motorway", "heading_angle_deg") == 180.0 and val(f, "motorway", "wrong_way") == 1
    assert val(f, "motorway_no", "heading_angle_deg") == 0.0 and val(f, "motorway_no", "num_lanes") == 2


def test_lanes_by_direction_and_bike_lanes(oneways):
    f = labels(
        oneways,
        view("east", -30, -1.5, 90.0, 90.0),
        view("west", 30, 1.5, 270.0, 270.0),
        view("unparsable", 2000, 0, 0.0, 0.0),
        view("untagged", 3000, 0, 0.0, 0.0),
        view("zero", 4000, 0, 180.0, 180.0),
        view("fwd_only", 4000, 0, 0.0, 0.0),
    )
    assert val(f, "east", "num_lanes") == 2  # lanes:forward along the node order west -> east
    assert val(f, "west", "num_lanes") == 1  # lanes:backward
    assert val(f, "east", "bike_lane") == 1 and val(f, "west", "bike_lane") == 1
    assert val(f, "unparsable", "num_lanes") is None and "NL:unparsable" in val(f, "unparsable", "reasons")
    assert val(f, "unparsable", "bike_lane") == 1  # cycleway=track
    assert val(f, "untagged", "num_lanes") is None and "NL:untagged" in val(f, "untagged", "reasons")
    assert val(f, "zero", "num_lanes") is None and "NL:zero" in val(f, "zero", "reasons")
    assert val(f, "fwd_only", "num_lanes") == 2


@pytest.fixture
def bridge(tmp_path) -> RoadNetwork:
    """A bridge (layer 1) crossing a N-S road without a shared node; a footway; a driveway; an area."""
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(40, ["s", "n"], highway="primary", lanes="2")
    b.node("bw", -100, 0), b.node("be", 100, 0)
    b.way(41, ["bw", "be"], highway="primary", bridge="yes", layer="1", lanes="2")
    b.node("f1", 500, -100), b.node("f2", 500, 100)
    b.way(42, ["f1", "f2"], highway="footway")
    b.node("d1", 800, -100), b.node("d2", 800, 100)
    b.way(43, ["d1", "d2"], highway="service", service="driveway")
    b.node("a1", 1000, 0), b.node("a2", 1020, 0), b.node("a3", 1020, 20), b.node("a4", 1000, 20)
    b.way(44, ["a1", "a2", "a3", "a4", "a1"], highway="pedestrian", area="yes")
    b.node("q1", 1200, 0), b.node("q2", 1220, 0), b.node("q3", 1220, 20), b.node("q4", 1200, 20)
    b.way(45, ["q1", "q2", "q3", "q4", "q1"], highway="service", area="yes")
    b.node("g1", 1400, -100), b.node("g2", 1400, 100)
    b.way(46, ["g1", "g2"], highway="residential", bridge="yes")  # bridge without layer: level 1
    b.node("h1", 1350, 2), b.node("h2", 1450, 2)
    b.way(47, ["h1", "h2"], highway="residential", layer="x")  # unparsable layer: level 0
    return RoadNetwork.from_file(b.write(tmp_path / "bridge.osm"))


def test_bridge_over_road_is_ambiguous(bridge):
    f = labels(
        bridge,
        view("cross", 1, 1, 0.0, 0.0),
        view("below", 0.5, 30, 0.0, 0.0),
        view("on_bridge", 30, 0.5, 90.0, 90.0),
        view("untagged_bridge", 1400, 1, 0.0, 0.0),
    )
    assert val(f, "cross", "status") == "ambiguous"
    assert val(f, "cross", "way_id") == 40  # still reported: the best-aligned candidate
    assert val(f, "cross", "offset_m") == pytest.approx(1.0, abs=0.01)
    assert val(f, "cross", "heading_angle_deg") is None and val(f, "cross", "drivable_heading") is None
    assert val(f, "below", "status") == "ok" and val(f, "below", "way_id") == 40
    assert val(f, "on_bridge", "status") == "ok" and val(f, "on_bridge", "way_id") == 41
    assert val(f, "untagged_bridge", "status") == "ambiguous"  # bridge=yes (1) vs layer=x (0)


def test_footways_driveways_areas_never_match(bridge):
    f = labels(
        bridge,
        view("foot", 500, 0, 0.0, 0.0),
        view("drive", 800, 0, 0.0, 0.0),
        view("area", 1010, 10, 0.0, 0.0),
        view("service_area", 1210, 10, 0.0, 0.0),
    )
    assert (f["status"] == "no_road").all()
    assert not (bridge.way_id == 42).any() and not (bridge.way_id == 43).any()


def test_match_prefers_alignment_within_3m(tee):
    # At (-2, 2.5): 2.5 m from the main road, 2 m from the side road. Travelling east picks the main road.
    f = labels(tee, view("east", -2, 2.5, 90.0, 90.0), view("north", -2, 2.5, 0.0, 0.0))
    assert val(f, "east", "way_id") == 10 and val(f, "east", "offset_m") == pytest.approx(2.5, abs=0.01)
    assert val(f, "north", "way_id") == 11


def test_dual_carriageway_matches_the_legal_side(tmp_path):
    b = OsmBuilder()
    b.node("a", 0, -100), b.node("b", 0, 100), b.node("c", 7, 100), b.node("d", 7, -100)
    b.way(50, ["a", "b"], highway="primary", oneway="yes", lanes="2")  # northbound, west carriageway
    b.way(51, ["c", "d"], highway="primary", oneway="yes", lanes="2")  # southbound, east carriageway
    net = RoadNetwork.from_file(b.write(tmp_path / "dual.osm"))
    # 3 m from the northbound centre line, 4 m from the southbound one, driving south.
    f = labels(net, view("south", 3, 0, 180.0, 180.0), view("look_back", 3, 0, 180.0))
    assert val(f, "south", "way_id") == 51 and val(f, "south", "wrong_way") == 0
    assert val(f, "south", "heading_angle_deg") == 0.0
    # Without a travel heading nothing says which side the car is on: the nearer road wins.
    assert val(f, "look_back", "way_id") == 50 and val(f, "look_back", "wrong_way") == 1


def test_config_thresholds_are_used(straight):
    f = label_views(straight, pd.DataFrame([view("v", 12, 0, 0.0, 0.0)]), LabelConfig(max_match_m=15.0))
    assert f.loc[0, "status"] == "ok"


@pytest.mark.parametrize("values,pattern", [
    ({"max_match_m": "10"}, r"max_match_m must be a finite number >= 0, got '10'"),
    ({"clear_ahead_m": float("nan")}, r"clear_ahead_m must be a finite number >= 0, got nan"),
    ({"lane_width_m": -3.0}, r"lane_width_m must be a finite number >= 0"),
    ({"fov_half_deg": True}, r"fov_half_deg must be a finite number >= 0, got True"),
    ({"max_lanes": 2.5}, r"max_lanes must be an integer >= 1, got 2.5"),
    ({"unknown_in_junction": "no"}, r"unknown_in_junction must be true or false, got 'no'"),
    ({"wrong_way_ok_deg": 130.0}, r"wrong_way_ok_deg \(130.0\) must not exceed wrong_way_bad_deg \(120.0\)"),
])
def test_config_refuses_values_the_rules_cannot_use(values, pattern):
    # a JSON config's "10" or null would otherwise reach numpy comparisons deep in label_views
    with pytest.raises(InputError, match=r"^bad label config: .*" + pattern):
        LabelConfig.from_dict(values)
    assert LabelConfig.from_dict({"max_match_m": 12, "max_lanes": 4}).max_match_m == 12  # an int is a number


def test_output_columns_order_and_types(straight):
    f = label_views(straight, pd.DataFrame([view("a", 0, 0, 0.0, 0.0), view("b", 30, 0, 0.0)]))
    assert list(f.columns) == [
        "view_id", "status", "way_id", "offset_m", "heading_angle_deg", "drivable_heading",
        "intersection_ahead", "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane", "reasons",
    ]
    assert str(f["drivable_heading"].dtype) == "Int8"
    assert f.loc[1, "status"] == "no_road"


def test_bad_views_raise(straight):
    with pytest.raises(InputError, match="lack column"):
        label_views(straight, pd.DataFrame({"lat": [60.0], "lon": [5.95]}))
    with pytest.raises(InputError, match="finite and in range"):
        label_views(straight, pd.DataFrame({"lat": [91.0], "lon": [5.95], "heading_deg": [0.0]}))
    with pytest.raises(InputError, match="finite and in range"):
        label_views(straight, pd.DataFrame({"lat": [math.nan], "lon": [5.95], "heading_deg": [0.0]}))


def test_summary_counts(straight):
    f = label_views(straight, pd.DataFrame([view("a", 0, 0, 0.0, 0.0), view("b", 30, 0, 0.0)]))
    s = summarize(f)
    assert s["status"] == {"ok": 1, "no_road": 1}
    assert s["affordances"]["num_lanes"]["classes"] == {1: 1}
    assert s["reasons"]["no_road"] == 1


def test_many_views_match_one_by_one(tee):
    """Vectorized labelling of many views equals labelling each alone."""
    rng = np.random.default_rng(0)
    rows = [view(f"v{i}", float(rng.uniform(-60, 60)), float(rng.uniform(-6, 40)), float(rng.uniform(0, 360)),
                 float(rng.uniform(0, 360))) for i in range(60)]
    together = label_views(tee, pd.DataFrame(rows))
    alone = pd.concat([label_views(tee, pd.DataFrame([r])) for r in rows], ignore_index=True)
    pd.testing.assert_frame_equal(together, alone)


def test_travel_heading_across_the_matched_road_is_flagged_not_relabelled(straight):
    f = labels(
        straight,
        view("along", 1, 0, 0.0, 10.0),
        view("reversed", 1, 0, 180.0, 175.0),  # driving the other way along the axis: not off axis
        view("across", 1, 0, 80.0, 80.0),  # the car crosses the road: its own street is not in the map
        view("edge", 1, 0, 45.0, 45.0),
        view("no_travel", 1, 0, 80.0),
    )
    flagged = {vid for vid in f.index if "match:travel_off_axis" in str(val(f, vid, "reasons"))}
    assert flagged == {"across"}
    assert val(f, "across", "status") == "ok" and val(f, "across", "heading_angle_deg") == 80.0  # labels as defined
    strict = labels(straight, view("edge", 1, 0, 45.0, 40.0), config=LabelConfig(off_axis_warn_deg=30.0))
    assert "match:travel_off_axis" in val(strict, "edge", "reasons")


def test_a_junction_under_a_bridge_is_not_the_bridge_cameras(tmp_path):
    b = OsmBuilder()
    b.node("S", 0, -100), b.node("J", 0, 0), b.node("N", 0, 100), b.node("W", -100, 0), b.node("E", 100, 0)
    b.way(1, ["S", "J", "N"], highway="residential")
    b.way(2, ["W", "J", "E"], highway="residential")
    b.node("b0", -100, -100), b.node("b3", 100, 100)
    b.way(3, ["b0", "b3"], highway="primary", bridge="yes", layer="1")  # over J, no shared node
    # a ramp whose junction is at the bridge's level: that one the camera does stand in
    b.node("r0", 500, 0), b.node("r1", 600, 0), b.node("r2", 600, 100), b.node("r3", 700, 0)
    b.way(4, ["r0", "r1"], highway="primary", bridge="yes", layer="1")
    b.way(5, ["r1", "r2"], highway="primary", bridge="yes", layer="1")
    b.way(6, ["r1", "r3"], highway="primary", bridge="yes", layer="1")
    net = RoadNetwork.from_file(b.write(tmp_path / "bridge_over.osm"))
    f = labels(
        net,
        view("bridge_look_N", 3.5, 3.5, 0.0, 45.0),  # 4.95 m from J in plan, 45 deg off the bridge
        view("bridge_look_NE", 3.5, 3.5, 45.0, 45.0),
        view("street_at_J", 0, -4.5, 0.0, 0.0),  # 3.2 m from the bridge in plan: unambiguous
        view("ramp_at_r1", 597, 0, 90.0, 90.0),
    )
    assert val(f, "bridge_look_N", "way_id") == 3
    assert val(f, "bridge_look_N", "drivable_heading") == 0  # the lower street's north is not legal here
    assert val(f, "bridge_look_NE", "intersection_ahead") == 0  # no junction on the bridge
    assert "ID:in_junction" not in val(f, "bridge_look_NE", "reasons")
    assert "ID:in_junction" in val(f, "street_at_J", "reasons")  # the street's own junction still counts
    assert "ID:in_junction" in val(f, "ramp_at_r1", "reasons")
