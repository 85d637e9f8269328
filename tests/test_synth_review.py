"""Renderer panorama ids, camera headings on bends, config types: what a review found (each failed before its fix).

No GL needed: every check here is on poses, keys and configs.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.geo import in_bbox
from afford.label import label_views
from afford.osm import RoadNetwork
from afford.synth import SynthSource
from afford.synth.source import parse_spec
from osm_fixtures import OsmBuilder, latlon

EXACT = dict(gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0, lateral_jitter_m=0.0)


@pytest.fixture(scope="module")
def long_road(tmp_path_factory):
    """A two-way road due north, 600 m, a shape point every 20 m (so any box across it holds some)."""
    b = OsmBuilder()
    names = [b.node(f"p{k}", 0, -300 + 20 * k) for k in range(31)]
    b.way(1, names, highway="residential", lanes="2")
    return b.write(tmp_path_factory.mktemp("review_k") / "road.osm")


def _box(south_m: float, north_m: float, half_width_deg: float = 0.001) -> tuple[float, float, float, float]:
    (s, lon), (n, _) = latlon(0, south_m), latlon(0, north_m)
    return (s, lon - half_width_deg, n, lon + half_width_deg)


def test_sources_whose_cameras_stand_in_different_boxes_of_one_network_get_different_ids(long_road):
    # SynthSource(network, bbox=...) keeps only the cameras inside the box: other poses, other pixels.
    net = RoadNetwork.from_file(long_road)
    south = SynthSource(net, n_panos=4, seed=0, bbox=_box(-200, -100))
    north = SynthSource(net, n_panos=4, seed=0, bbox=_box(100, 200))
    assert (south.poses.y_m < 0).all() and (north.poses.y_m > 0).all()  # different cameras...
    ids_s, ids_n = {p.pano_id for p in south}, {p.pano_id for p in north}
    assert not ids_s & ids_n, "...under the same panorama ids: a resumed build would take one's images for the other's"


def test_concentric_boxes_of_one_map_file_get_different_ids(long_road):
    # synth:MAP?bbox=...: both boxes read the same way in a frame on the same centre, so the network is
    # identical; the cameras are not (the narrow box keeps them within 50 m of its centre).
    wide = SynthSource(long_road, n_panos=6, seed=0, bbox=_box(-250, 250))
    narrow = SynthSource(long_road, n_panos=6, seed=0, bbox=_box(-50, 50))
    assert np.array_equal(wide.network.node_xy, narrow.network.node_xy)
    assert in_bbox(narrow.poses.true_lat, narrow.poses.true_lon, _box(-50, 50)).all()
    assert not np.allclose(wide.poses.y_m, narrow.poses.y_m)
    assert wide.panorama(0).pano_id != narrow.panorama(0).pano_id


def test_equal_configs_give_equal_panorama_ids(long_road):
    # gps_sigma_m=0 (an int) and the spec's gps=0 (a float) are the same config and draw the same poses
    # and pixels; docs/synth.md: "equal ones always match (resumable builds)".
    net = RoadNetwork.from_file(long_road)
    by_keyword = SynthSource(net, n_panos=3, gps_sigma_m=0, gps_sigma_deg=0)
    _, config = parse_spec(f"synth:{long_road}?n=3&gps=0&gps_deg=0")
    by_spec = SynthSource(net, config=config)
    assert by_keyword.config == by_spec.config
    np.testing.assert_array_equal(by_keyword.poses.x_m, by_spec.poses.x_m)
    assert by_keyword.panorama(0).pano_id == by_spec.panorama(0).pano_id


def test_true_pose_heading_angle_is_zero_on_a_polyline_bend(tmp_path):
    # A 4-lane road along a half circle, a shape point every 15 deg (21 m). A camera in a lane heading
    # along its lane, labelled at its true pose, should get heading angle ~0; an inner-lane camera just
    # before a shape point is nearer the next segment, so the labeller measures against that one, and
    # the sampler's heading (the bearing of the segment its `along` falls on) is off by the full bend.
    b = OsmBuilder()
    arc = [b.node(f"a{k}", 80.0 * math.sin(math.radians(15 * k)), 80.0 * math.cos(math.radians(15 * k))) for k in range(13)]
    b.way(1, arc, highway="secondary", lanes="4")
    net = RoadNetwork.from_file(b.write(tmp_path / "arc.osm"))
    src = SynthSource(net, n_panos=400, seed=0, **EXACT)
    p = src.poses
    views = pd.DataFrame({"lat": p.true_lat, "lon": p.true_lon, "heading_deg": p.true_heading_deg,
                          "travel_heading_deg": p.true_heading_deg})  # fmt: skip
    labels = label_views(net, views)
    assert (labels["status"] == "ok").all() and (labels["wrong_way"] == 0).all()
    worst = labels["heading_angle_deg"].abs().max()
    assert worst <= 1.0, f"{(labels['heading_angle_deg'].abs() > 1.0).sum()} true poses off by up to {worst} deg"


def test_a_numpy_bool_setting_is_refused_or_normalised(long_road):
    # frontage/furniture are the only SynthConfig fields not validated: np.bool_ (from a numpy parameter
    # grid) passes the config but then breaks the key's json.dumps with a TypeError, not an InputError,
    # and describe() (dataset.json) could not be written either.
    net = RoadNetwork.from_file(long_road)
    try:
        src = SynthSource(net, n_panos=2, frontage=np.bool_(False))
    except InputError:
        return
    json.dumps(src.describe())
