"""Review s21b: auto-labels on real data, cross-checked against bench_label's osmnx route.

3,000 seeded views per map (bench_label._views, seed 0) on SF Overpass 8 and Helsinki were labelled by
afford and by ``_osmnx_route``; every disagreement was classified and checked against the OSM ways
themselves (pyproj azimuthal-equidistant projection per view, Geod bearings). The one class where
afford is wrong is a rule-1 matching effect: the "drives against a one-way ranks last" penalty lets a
perpendicular cross street win over the one-way street the vehicle is plainly driving on, within 3 m
of a junction (59 of the 78 SF heading-angle disagreements, 73 of 146 in Helsinki).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from afford.label import label_views
from afford.osm import RoadNetwork
from osm_fixtures import OsmBuilder, view


def _crossing(tmp_path):
    """A one-way street running north (way 1) crossing a two-way street east-west (way 2) at the origin."""
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("j", 0, 0), b.node("n", 0, 100), b.node("w", -100, 0), b.node("e", 100, 0)
    b.way(1, ["s", "j", "n"], highway="residential", oneway="yes")
    b.way(2, ["w", "j", "e"], highway="residential")
    return RoadNetwork.from_file(b.write(tmp_path / "crossing.osm"))


def test_wrong_way_driver_near_junction_keeps_its_street(tmp_path):
    net = _crossing(tmp_path)
    # 1 m east of the one-way's centre line, 2.5 m south of the cross street's: the car drives south
    # (against the one-way), camera looking along its travel. Its axis is the one-way's exactly; the
    # cross street lies 90 deg off the travel heading.
    f = label_views(net, pd.DataFrame([view("wrong_way", 1.0, -2.5, 180.0, 180.0),
                                       view("no_travel", 1.0, -2.5, 180.0)])).set_index("view_id")
    # Without a travel heading the one-way street is matched (nearest, and aligned with the camera) ...
    assert f.loc["no_travel", "way_id"] == 1
    # ... but telling afford that the car travels exactly along that street makes it match the
    # perpendicular cross street instead: heading angle +-90 and wrong_way 0 for a car driving the wrong way.
    r = f.loc["wrong_way"]
    assert r.way_id == 1, f"matched way {r.way_id}, heading angle {r.heading_angle_deg}, reasons {r.reasons!r}"
    assert r.heading_angle_deg == 180.0
    assert r.wrong_way == 1


def test_wrong_way_driver_camera_with_traffic_on_real_sf(sf_overpass):
    # SF view 2719 of bench_label._views(net, 3000, seed=0): sampled on Clay Street (way 461084153,
    # oneway=yes, legal bearing 80.9 deg), 0.44 m from its centre line, travelling west (260.88) against it;
    # Leavenworth Street (way 25372932, two-way, axis 350.9 deg) is 0.35 m away at the junction.
    net = RoadNetwork.from_file(sf_overpass)
    v = pd.DataFrame([{"view_id": "clay", "lat": 37.7930160, "lon": -122.4161356,
                       "heading_deg": 29.45, "travel_heading_deg": 260.88}])
    r = label_views(net, v).iloc[0]
    # The reasons flag the match itself as dubious: travel 90 deg off the matched road's axis.
    assert r.way_id == 461084153, f"matched way {r.way_id} ({r.reasons})"
    # Hand calculation on Clay Street: 29.45 - 80.9 = -51.45 deg; the camera looks within 60 deg of the
    # legal direction, so wrong_way is 0 (afford says -141 deg and wrong_way 1 against Leavenworth).
    assert r.heading_angle_deg == pytest.approx(-51.45, abs=0.3)
    assert r.wrong_way == 0


def test_dual_carriageway_still_prefers_the_legal_side(tmp_path):
    """Guard for a fix: the penalty must keep doing what it is for (passes today)."""
    b = OsmBuilder()
    b.node("a", 0, -100), b.node("b", 0, 100), b.node("c", 7, 100), b.node("d", 7, -100)
    b.way(50, ["a", "b"], highway="primary", oneway="yes", lanes="2")
    b.way(51, ["c", "d"], highway="primary", oneway="yes", lanes="2")
    net = RoadNetwork.from_file(b.write(tmp_path / "dual.osm"))
    f = label_views(net, pd.DataFrame([view("south", 3, 0, 180.0, 180.0)]))
    assert int(f.loc[0, "way_id"]) == 51 and f.loc[0, "wrong_way"] == 0
    assert np.isclose(f.loc[0, "heading_angle_deg"], 0.0)
