"""Labels a review found contradicting the README or OSM tagging (each failed before its fix): contraflow lanes, bridge ends."""

from __future__ import annotations

import pandas as pd
import pytest

from afford.label import label_views
from afford.osm import RoadNetwork
from osm_fixtures import OsmBuilder, view


def labels(net: RoadNetwork, *rows: dict) -> pd.DataFrame:
    return label_views(net, pd.DataFrame(rows), diagnostics=True).set_index("view_id")


def val(frame: pd.DataFrame, vid: str, col: str):
    v = frame.loc[vid, col]
    return None if pd.isna(v) else v


def test_one_way_lanes_leave_out_a_tagged_contraflow_lane(tmp_path):
    # OSM Key:lanes: lanes = lanes:forward + lanes:backward (+ lanes:both_ways), on one-way roads too,
    # where lanes:backward counts the contraflow (bus) lanes. README: num_lanes is the count "in the
    # travel direction". A one-way street with 3 lanes, one of them a contraflow bus lane, has 2 lanes
    # in its travel direction, whether or not lanes:forward is spelled out.
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="secondary", oneway="yes", lanes="3", lanes__backward="1", oneway__bus="no")
    b.node("s2", 500, -100), b.node("n2", 500, 100)
    # drawn south to north, traffic southbound: lanes:forward is the contraflow lane here
    b.way(2, ["s2", "n2"], highway="secondary", oneway="-1", lanes="3", lanes__forward="1", oneway__bus="no")
    net = RoadNetwork.from_file(b.write(tmp_path / "contraflow.osm"))
    f = labels(net, view("fwd", 0, 0, 0.0, 0.0), view("rev", 500, 0, 180.0, 180.0))
    assert val(f, "fwd", "wrong_way") == 0 and val(f, "rev", "wrong_way") == 0
    assert val(f, "fwd", "num_lanes") == 2  # 3 - 1 contraflow lane (was 3)
    assert val(f, "rev", "num_lanes") == 2


@pytest.mark.parametrize(("east", "north", "way"), [(0, -2, 1), (1.5, -1, 1), (0, 2, 2)])
def test_views_at_a_bridge_end_are_not_on_two_levels(tmp_path, east, north, way):
    # README 1 makes a view ambiguous when a competitor lies on another vertical level. A bridge
    # (layer=1) and the ground road it continues share their end node: there they are one road at
    # one height (OSM: connected ways meet at the same level), so a view 2 m before the bridge, or
    # 2 m onto it, is on one road. The code reports every view within ~3 m of each bridge (and
    # tunnel) end as ambiguous and drops all its labels.
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("a", 0, 0), b.node("c", 0, 50), b.node("n", 0, 150)
    b.way(1, ["s", "a"], highway="primary")
    b.way(2, ["a", "c"], highway="primary", bridge="yes", layer="1")
    b.way(3, ["c", "n"], highway="primary")
    net = RoadNetwork.from_file(b.write(tmp_path / "bridge_end.osm"))
    f = labels(net, view("v", east, north, 0.0, 0.0))
    assert val(f, "v", "status") == "ok"  # was ambiguous
    assert val(f, "v", "way_id") == way
    assert val(f, "v", "heading_angle_deg") == 0.0


def test_a_bridge_over_a_road_it_does_not_join_is_still_ambiguous(tmp_path):
    # the shared-node exemption is for roads that meet: a bridge whose end node lies beside, not on,
    # the road below still competes on another level
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("n", 0, 100)
    b.way(1, ["s", "n"], highway="primary")
    b.node("bw", 1, 0), b.node("be", 100, 0)  # starts 1 m east of the road, not on it
    b.way(2, ["bw", "be"], highway="primary", bridge="yes", layer="1")
    net = RoadNetwork.from_file(b.write(tmp_path / "beside.osm"))
    f = labels(net, view("v", 0, 0.5, 0.0, 0.0))
    assert val(f, "v", "status") == "ambiguous"
