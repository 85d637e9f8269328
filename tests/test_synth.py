"""The renderer's geometry without GL: cross-sections, poses in legal lanes, the GPS model, labels at true poses.

Maps are hand-built at 60 N (tests/osm_fixtures.py), where grid north is ~2.6 deg off true north
in UTM: a road between nodes with equal east offsets runs along a true meridian, so a true-pose
heading of exactly 0 / 180 and a heading angle of exactly 0.00 catch a grid-bearing slip.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import shapely
from pyproj import Geod

from afford._errors import DataNotFoundError, InputError
from afford.label import label_views
from afford.osm import RoadNetwork
from afford.synth import SynthConfig, SynthSource, parse_spec
from afford.synth.layout import road_layout
from afford.synth.poses import gps_errors, sample_poses
from afford.synth.scene import build_scene
from afford.synth.study import gps_noise_study
from osm_fixtures import OsmBuilder, latlon

GEOD = Geod(ellps="WGS84")
EXACT = dict(gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0)


@pytest.fixture(scope="module")
def maps(tmp_path_factory) -> dict[str, RoadNetwork]:
    """``straight``: two-way 2-lane road due north with bike lanes, 400 m, no junction.
    ``oneway``: one-way 3-lane road due north (and a 2-lane two-way road 300 m east).
    ``tee``: a two-way road due north through a junction at north 0, with a side road east.
    """
    d = tmp_path_factory.mktemp("synth_maps")
    out = {}
    b = OsmBuilder()
    b.node("s", 0, -200), b.node("n", 0, 200)
    b.way(1, ["s", "n"], highway="residential", lanes="2", cycleway="lane")
    out["straight"] = RoadNetwork.from_file(b.write(d / "straight.osm"))
    b = OsmBuilder()
    b.node("s", 0, -200), b.node("n", 0, 200), b.node("s2", 300, -200), b.node("n2", 300, 200)
    b.way(2, ["s", "n"], highway="primary", lanes="3", oneway="yes")
    b.way(3, ["n2", "s2"], highway="secondary", lanes="2")
    out["oneway"] = RoadNetwork.from_file(b.write(d / "oneway.osm"))
    b = OsmBuilder()
    b.node("s", 0, -150), b.node("j", 0, 0), b.node("n", 0, 150), b.node("e", 150, 0)
    b.way(4, ["s", "j", "n"], highway="tertiary", lanes="2")
    b.way(5, ["j", "e"], highway="residential")
    out["tee"] = RoadNetwork.from_file(b.write(d / "tee.osm"))
    return out


def _poses(net, n=400, **kw):
    cfg = SynthConfig(n_panos=n, seed=3, **kw)
    layout = road_layout(net, cfg)
    return cfg, layout, sample_poses(net, layout, cfg)


def _signed_offset(net, poses) -> np.ndarray:
    """Distance of each true pose from its edge's centreline, positive right of the node order (shapely, not the sampler)."""
    out = np.empty(len(poses))
    for i, e in enumerate(poses.edge):
        line = shapely.LineString(net.edge_polyline(int(e)))
        p = shapely.Point(poses.x_m[i], poses.y_m[i])
        s = line.project(p)
        a, b = line.interpolate(max(s - 0.5, 0)), line.interpolate(min(s + 0.5, line.length))
        cross = (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
        out[i] = -math.copysign(line.distance(p), cross)
    return out


# ---------------------------------------------------------------------- config and specs
def test_config_round_trip_and_errors():
    cfg = SynthConfig(n_panos=7, markings="us", weather=("fog", "dusk"))
    assert SynthConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InputError, match=r"unknown synth config keys \['bogus'\]"):
        SynthConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(InputError, match="renderer version 0"):
        SynthConfig.from_dict({**cfg.to_dict(), "renderer_version": 0})
    with pytest.raises(InputError, match="markings must be one of us, eu, fi, got 'uk'"):
        SynthConfig(markings="uk")
    with pytest.raises(InputError, match="weather must be a non-empty subset"):
        SynthConfig(weather=("rain",))
    with pytest.raises(InputError, match=r"pano_size must be \(2 h, h\)"):
        SynthConfig(pano_size=(100, 100))
    with pytest.raises(InputError, match="gps_sigma_m must be a finite number >= 0"):
        SynthConfig(gps_sigma_m=-1)


def test_config_refuses_bad_seeds_sizes_and_weathers_in_one_error(tmp_path):
    # These raised bare ValueError/TypeError (a negative seed only once numpy drew the poses).
    with pytest.raises(InputError, match=r"seed must be a non-negative integer, got -1; .*pano_size must be .* got \(1024,\)"):
        SynthConfig.from_dict({"seed": -1, "pano_size": [1024]})
    for bad, match in ((dict(seed=1.5), "seed must be a non-negative integer"), (dict(n_panos=True), "n_panos must be"),
                       (dict(pano_size=(1024, 512, 3)), "pano_size must be"), (dict(pano_size="1024x512"), "pano_size must be"),
                       (dict(weather=3), "weather must be a non-empty subset")):  # fmt: skip
        with pytest.raises(InputError, match=match):
            SynthConfig(**bad)
    cfg = SynthConfig(n_panos=np.int64(5), seed=np.int64(2), pano_size=[64, 32], weather=["fog"])
    assert (cfg.n_panos, cfg.seed, cfg.pano_size, cfg.weather) == (5, 2, (64, 32), ("fog",))
    assert type(cfg.seed) is int and SynthConfig.from_dict(cfg.to_dict()) == cfg
    osm = tmp_path / "x.osm"
    osm.write_text("<osm/>")
    with pytest.raises(InputError, match=r"synth spec 'synth:.*x.osm\?seed=-1': bad synth config: seed must be"):
        parse_spec(f"synth:{osm}?seed=-1")


def test_parse_spec(tmp_path, maps):
    osm = tmp_path / "m.osm"
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("b", 0, 100)
    b.way(1, ["a", "b"], highway="residential")
    b.write(osm)
    path, cfg = parse_spec(f"synth:{osm}?n=12&seed=4&markings=us&gps=0.5&gps_deg=2&weather=clear,fog&size=256x128&frontage=no")
    assert path == osm
    assert (cfg.n_panos, cfg.seed, cfg.markings, cfg.gps_sigma_m, cfg.gps_sigma_deg) == (12, 4, "us", 0.5, 2.0)
    assert cfg.weather == ("clear", "fog") and cfg.pano_size == (256, 128) and cfg.frontage is False
    assert parse_spec(f"synth:{osm}")[1] == SynthConfig()
    with pytest.raises(InputError, match="unknown synth spec key 'nn'.*valid keys: .*gps, gps_deg"):
        parse_spec(f"synth:{osm}?nn=3")
    with pytest.raises(InputError, match="n_panos='x' is not a valid int"):
        parse_spec(f"synth:{osm}?n=x")
    with pytest.raises(DataNotFoundError, match="no such OSM map"):
        parse_spec(f"synth:{tmp_path / 'missing.osm'}")
    with pytest.raises(InputError, match="names no map"):
        parse_spec("synth:?n=3")


# ---------------------------------------------------------------------- layout
def test_cross_sections_follow_tags(maps):
    cfg = SynthConfig()
    lay = road_layout(maps["straight"], cfg)
    assert (lay.n_fwd[0], lay.n_bwd[0], lay.half_width[0]) == (1, 1, 3.0)  # lanes=2 two-way: 1 + 1, 6 m
    assert lay.fwd_inner_v[0] == 0.0 and lay.bwd_inner_v[0] == 0.0
    assert lay.bike_l[0] == lay.bike_r[0] == cfg.bike_lane_width_m  # a bike lane right of each direction
    lay = road_layout(maps["oneway"], cfg)
    e = int(np.flatnonzero(maps["oneway"].way_id[maps["oneway"].edge_way] == 2)[0])
    assert (lay.n_fwd[e], lay.n_bwd[e], lay.half_width[e], lay.fwd_inner_v[e]) == (3, 0, 4.5, -4.5)
    lay = road_layout(maps["tee"], cfg)
    assert (lay.trim1[0] > 0) and (lay.trim0[0] == 0)  # the south edge ends at the junction


# ---------------------------------------------------------------------- poses
@pytest.mark.parametrize("name", ["straight", "oneway", "tee"])
def test_poses_lie_in_a_legal_lane(maps, name):
    net = maps[name]
    cfg, lay, p = _poses(net)
    assert net.dir_legal[2 * p.edge + p.backward].all()
    w = cfg.lane_width_m
    measured = _signed_offset(net, p)
    np.testing.assert_allclose(measured, p.offset_v_m, atol=0.02)
    fwd_lo, bwd_hi = lay.fwd_inner_v[p.edge], lay.bwd_inner_v[p.edge]
    lanes = lay.lanes_of(p.edge, p.backward)
    inside = np.where(p.backward, (measured <= bwd_hi) & (measured >= bwd_hi - lanes * w),
                      (measured >= fwd_lo) & (measured <= fwd_lo + lanes * w))  # fmt: skip
    assert inside.all()
    # a 1.8 m car stays in its lane: at most 0.6 m off the lane centre
    centre = lay.lane_centre_v(p.edge, p.backward, p.lane)
    assert np.abs(measured - centre).max() <= 0.6 + 0.02
    if name == "oneway":
        assert set(np.unique(p.lane[net.way_id[net.edge_way[p.edge]] == 2])) == {0, 1, 2}


def test_poses_deterministic_and_near_junctions(maps):
    net = maps["tee"]
    _, _, a = _poses(net, junction_fraction=0.5)
    _, _, b = _poses(net, junction_fraction=0.5)
    pd.testing.assert_frame_equal(a.to_frame(), b.to_frame())
    assert 0.4 < a.near_junction.mean() < 0.6
    j_lat, j_lon = latlon(0, 0)
    d = GEOD.inv(a.true_lon[a.near_junction], a.true_lat[a.near_junction], np.full(a.near_junction.sum(), j_lon),
                 np.full(a.near_junction.sum(), j_lat))[2]  # fmt: skip
    assert d.max() < 36.0 + 12.0  # within 35 m past the junction radius (<= 8 m here) plus lane offset


def test_gps_noise_model(maps):
    net = maps["straight"]
    _, _, exact = _poses(net, n=50, gps_sigma_m=0.0, gps_sigma_deg=0.0)
    np.testing.assert_array_equal(exact.lat, exact.true_lat)
    np.testing.assert_array_equal(exact.lon, exact.true_lon)
    np.testing.assert_array_equal(exact.heading_deg, exact.true_heading_deg)
    _, _, p = _poses(net, n=6000, gps_sigma_m=2.0, gps_sigma_deg=1.5)
    # measured independently: geodesic displacement from the true to the noisy position
    az, _, dist = GEOD.inv(p.true_lon, p.true_lat, p.lon, p.lat)
    east, north = dist * np.sin(np.radians(az)), dist * np.cos(np.radians(az))
    assert np.std(east) == pytest.approx(2.0, rel=0.05) and np.std(north) == pytest.approx(2.0, rel=0.05)
    assert abs(np.mean(east)) < 0.1 and abs(np.mean(north)) < 0.1 and abs(np.corrcoef(east, north)[0, 1]) < 0.05
    np.testing.assert_allclose(east, p.err_east_m, atol=1e-3)
    np.testing.assert_allclose(north, p.err_north_m, atol=1e-3)
    dh = (p.heading_deg - p.true_heading_deg + 180.0) % 360.0 - 180.0
    assert np.std(dh) == pytest.approx(1.5, rel=0.05)
    # seeded: equal seeds agree, another seed differs
    assert np.array_equal(gps_errors(10, 1, sigma_m=1, sigma_deg=1)[0], gps_errors(10, 1, sigma_m=1, sigma_deg=1)[0])
    assert not np.array_equal(gps_errors(10, 1, sigma_m=1, sigma_deg=1)[0], gps_errors(10, 2, sigma_m=1, sigma_deg=1)[0])


# ---------------------------------------------------------------------- labels at the true pose
def _labels_at(src: SynthSource) -> pd.DataFrame:
    panos = list(src)
    views = pd.DataFrame({"view_id": [p.pano_id for p in panos], "lat": [p.lat for p in panos], "lon": [p.lon for p in panos],
                          "heading_deg": [p.heading_deg for p in panos], "travel_heading_deg": [p.heading_deg for p in panos]})  # fmt: skip
    labels = label_views(src.network, views, diagnostics=True)
    labels["backward"] = [p.extra["backward"] for p in panos]
    labels["true_heading_deg"] = [p.extra["true_heading_deg"] for p in panos]
    labels["lane_offset_m"] = [p.extra["lane_offset_m"] for p in panos]
    return labels


def test_labels_at_true_pose_straight_two_way(maps):
    src = SynthSource(maps["straight"], n_panos=60, seed=1, lateral_jitter_m=0.0, **EXACT)
    f = _labels_at(src)
    assert (f["status"] == "ok").all() and (f["way_id"] == 1).all()
    # northbound (node order) heads exactly true north, southbound exactly south
    # (to 1e-4 deg: 1.5 m off the meridian, true north turns by the convergence change, 2e-5 deg here)
    off_axis = (f["true_heading_deg"] - np.where(f["backward"], 180.0, 0.0) + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(off_axis, 0.0, atol=1e-4)
    assert (f["heading_angle_deg"] == 0.0).all()
    assert (f["wrong_way"] == 0).all()
    # drivable unless the road's end (a dead end, north 200 / south -200) is within 15 m ahead
    north_m = np.array([GEOD.inv(lon, 0.0, lon, lat)[2] for lat, lon in zip(src.poses.true_lat, src.poses.true_lon, strict=True)])
    north_m -= GEOD.inv(latlon(0, 0)[1], 0.0, latlon(0, 0)[1], latlon(0, 0)[0])[2]
    to_end = np.where(f["backward"], north_m + 200.0, 200.0 - north_m)
    assert (to_end > 15.5).sum() > 20 and (to_end < 14.5).sum() > 0
    assert (f["drivable_heading"][to_end > 15.5] == 1).all() and (f["drivable_heading"][to_end < 14.5] == 0).all()
    assert (f["num_lanes"] == 1).all() and (f["bike_lane"] == 1).all() and (f["intersection_ahead"] == 0).all()
    # lane centre 1.5 m right of the centre line, on the right side of either direction
    np.testing.assert_allclose(f["offset_m"], 1.5, atol=0.01)
    np.testing.assert_allclose(np.where(f["backward"], -f["lane_offset_m"], f["lane_offset_m"]), 1.5, atol=1e-6)


def test_labels_at_true_pose_one_way_three_lanes(maps):
    src = SynthSource(maps["oneway"], n_panos=80, seed=2, lateral_jitter_m=0.0, **EXACT)
    f = _labels_at(src)
    main = f[f["way_id"] == 2]
    assert len(main) > 10 and not main["backward"].any()  # nobody drives against a one-way road
    assert (main["heading_angle_deg"] == 0.0).all() and (main["wrong_way"] == 0).all()
    assert (main["num_lanes"] == 3).all() and (main["bike_lane"] == 0).all()
    # lanes of a one-way road start at its left edge: centres at 3, 0 and 3 m from the centre line (v = -3, 0, +3)
    assert set(np.round(main["offset_m"], 2)) <= {3.0, 0.0}
    other = f[f["way_id"] == 3]
    assert (other["heading_angle_deg"] == 0.0).all() and (other["num_lanes"] == 1).all()


def test_labels_at_true_pose_intersection_distance(maps):
    src = SynthSource(maps["tee"], n_panos=120, seed=5, junction_fraction=0.6, lateral_jitter_m=0.0, **EXACT)
    f = _labels_at(src)
    panos = list(src)
    j_lat, j_lon = latlon(0, 0)
    checked = 0
    for row, pano in zip(f.itertuples(), panos, strict=True):
        if row.way_id != 4:
            continue
        t = pano.extra
        # along a straight meridian road, the walk to the junction is the north-south geodesic distance
        d = GEOD.inv(j_lon, t["true_lat"], j_lon, j_lat)[2]
        heading_to_junction = (t["true_lat"] < j_lat) == (abs(t["true_heading_deg"] % 360.0) < 90.0)
        assert row.heading_angle_deg == 0.0 and row.wrong_way == 0
        if heading_to_junction and d <= 30.0:
            assert row.intersection_ahead == 1
            assert row.distance_to_intersection_m == pytest.approx(d, abs=0.02)
            checked += 1
        elif heading_to_junction and 30.5 < d < 99.5:
            assert pd.isna(row.intersection_ahead)  # a junction, but beyond 30 m
        elif heading_to_junction and d > 100.5:
            assert row.intersection_ahead == 0  # no junction within the 100 m search
        elif not heading_to_junction:
            assert row.intersection_ahead == 0
    assert checked >= 10


# ---------------------------------------------------------------------- study and scene
def test_gps_noise_study(maps):
    table = gps_noise_study(maps["tee"], sigmas_m=[0.0, 5.0], n=300, seed=0, yaw_offsets_deg=[0.0, 180.0])
    assert list(table["sigma_m"]) == [0.0, 5.0] and list(table["sigma_deg"]) == [0.0, pytest.approx(3.333, abs=1e-3)]
    zero, noisy = table.iloc[0], table.iloc[1]
    assert zero["views"] == 600 and zero["heading_angle"] == 0.0 and zero["same_way"] == 1.0
    for name in ("drivable_heading", "intersection_ahead", "num_lanes", "wrong_way", "bike_lane"):
        assert zero[name] == 1.0
    assert noisy["heading_angle"] > 0.5 and noisy["drivable_heading"] < 1.0 and noisy["intersection_ahead"] < 1.0


def test_scene_geometry(maps):
    net = maps["tee"]
    cfg = replace(SynthConfig(seed=0), tile_size_m=60.0)
    lay = road_layout(net, cfg)
    scene = build_scene(net, lay, cfg)
    assert scene.counts["generated_buildings"] > 0 and scene.counts["osm_buildings"] == 0
    assert len(scene.road_index) % 3 == 0 and len(scene.lit_index) % 3 == 0 and len(scene.lit) < len(scene.lit_index)
    # road triangles cover every lane slot (cars drive on asphalt); generated buildings stay off the road
    road_tris = shapely.polygons((scene.road["pos"][scene.road_index] + scene.origin).reshape(-1, 3, 2))
    union = shapely.union_all(shapely.buffer(road_tris, 0.01))
    assert shapely.contains_xy(union, scene.lane_slots[:, 0], scene.lane_slots[:, 1]).all()
    # the wedge test keeps tiles ahead and drops tiles behind
    mask, dist = scene.visible_tiles(0.0, -100.0, 400.0, 0.0, 50.0)
    centres_y = (scene.tile_bbox[:, 1] + scene.tile_bbox[:, 3]) / 2
    assert mask[centres_y > 0].all() and not mask[scene.tile_bbox[:, 3] < -140.0].any()
    assert (dist >= 0).all()


def test_source_from_spec_and_unusable_maps(tmp_path):
    from afford.synth import source_from_spec

    b = OsmBuilder()
    b.node("a", 0, 0), b.node("b", 0, 150)
    b.way(1, ["a", "b"], highway="residential", lanes="2")
    osm = b.write(tmp_path / "one.osm")
    src = source_from_spec(f"synth:{osm}?n=5&seed=9&markings=us&gps=0")
    assert len(src) == 5 and src.name == "synth" and src.config.markings == "us" and src.config.seed == 9
    panos = list(src)
    assert [p.pano_id for p in panos] == [f"synth-{src.describe()['key']}-{i:06d}" for i in range(5)]
    assert all(p.lat == p.extra["true_lat"] and p.source == "synth" for p in panos)  # gps=0: noisy == true
    other = source_from_spec(f"synth:{osm}?n=5&seed=10")
    assert not {p.pano_id for p in panos} & {p.pano_id for p in other}  # ids never collide across configs
    with pytest.raises(InputError, match="does not come from this synth source"):
        src.render_views(other.panorama(0), [0.0])
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("b", 0, 2)
    b.way(1, ["a", "b"], highway="residential")
    with pytest.raises(InputError, match="no road edge of .*tiny.osm is long enough"):
        SynthSource(b.write(tmp_path / "tiny.osm"), n_panos=3)


def test_config_and_keywords_do_not_mix(maps):
    cfg = SynthConfig(n_panos=4, seed=1)
    assert SynthSource(maps["straight"], config=cfg).config == cfg
    with pytest.raises(TypeError, match=r"not both \(got n_panos\)"):
        SynthSource(maps["straight"], config=cfg, n_panos=9)


def test_source_key_names_the_road_attributes_not_just_the_geometry(tmp_path):
    """Same nodes and way ids, another lane tag: other pixels, so other panorama ids (no mixing on resume)."""
    from afford.synth.source import _source_key

    def network(**tags: str) -> RoadNetwork:
        b = OsmBuilder()
        b.node("s", 0, -300), b.node("n", 0, 300)
        b.way(1, ["s", "n"], highway="primary", **tags)
        return RoadNetwork.from_file(b.write(tmp_path / f"{len(tags)}_{'_'.join(tags.values())}.osm"))

    cfg = SynthConfig()
    keys = {_source_key(network(lanes="2"), cfg), _source_key(network(lanes="4"), cfg),
            _source_key(network(lanes="2", oneway="yes"), cfg), _source_key(network(lanes="2", cycleway="lane"), cfg)}
    assert len(keys) == 4
    assert _source_key(network(lanes="2"), cfg) == _source_key(network(lanes="2"), cfg)


def test_source_key_names_the_buildings_shape_points_and_node_order(tmp_path):
    """Same end nodes and way ids, but a building added or raised, a bend moved, the way reversed: other
    pixels (or other poses), so other panorama ids; a resumed build kept the old map's images under them."""
    from afford.synth.source import _source_key

    def network(name: str, *, bend: float = 0.0, reverse: bool = False, levels: str | None = None) -> RoadNetwork:
        b = OsmBuilder()
        b.node("s", 0, -300), b.node("m", bend, 0), b.node("n", 0, 300)
        b.way(1, ["n", "m", "s"] if reverse else ["s", "m", "n"], highway="primary", lanes="2")
        if levels is not None:
            for k, (east, north) in enumerate([(15, 10), (35, 10), (35, 40), (15, 40)]):
                b.node(f"b{k}", east, north)
            b.way(9, ["b0", "b1", "b2", "b3", "b0"], building="yes", **({"building:levels": levels} if levels else {}))
        return RoadNetwork.from_file(b.write(tmp_path / f"{name}.osm"))

    cfg = SynthConfig()
    nets = [network("plain"), network("house", levels=""), network("tall", levels="8"), network("bent", bend=4.0),
            network("reversed", reverse=True)]  # fmt: skip
    assert len({_source_key(net, cfg) for net in nets}) == len(nets)
    assert _source_key(network("tall2", levels="8"), cfg) == _source_key(nets[2], cfg)


def test_parked_cars_face_the_legal_direction():
    from afford.synth.scene import parked_heading_deg

    bearing = np.array([10.0, 10.0, 10.0])
    oneway = np.array([0, 1, -1])
    np.testing.assert_array_equal(parked_heading_deg(bearing, 1.0, oneway), [10.0, 10.0, 190.0])
    np.testing.assert_array_equal(parked_heading_deg(bearing, -1.0, oneway), [190.0, 10.0, 190.0])


def test_kerbs_only_at_the_kerb_not_across_the_road_at_tile_edges(maps):
    """Road and sidewalk are cut per tile; the cut lines are no kerb (a white 15 cm step across the road every tile)."""
    from afford.synth.scene import DETAIL_LAYER, KERB_M

    net = maps["straight"]  # due north, 400 m: crosses several 60 m tile edges
    cfg = replace(SynthConfig(seed=0), tile_size_m=60.0, furniture=False, frontage=False)
    lay = road_layout(net, cfg)
    scene = build_scene(net, lay, cfg)
    rows = scene.lit_ranges[scene.lit_ranges[:, 3] == DETAIL_LAYER]  # without furniture: the kerbs alone
    idx = np.concatenate([scene.lit_index[first : first + count] for _, first, count, _ in rows])
    tris = scene.lit["pos"][idx].reshape(-1, 3, 3)
    assert len(tris) and (np.isclose(tris[..., 2], 0.0) | np.isclose(tris[..., 2], KERB_M)).all()
    centre = shapely.LineString(net.edge_polyline(0))
    mid = shapely.points(tris[..., :2].mean(axis=1) + scene.origin)
    s = shapely.line_locate_point(centre, mid)
    mid = mid[(s > 10.0) & (s < centre.length - 10.0)]  # the rounded dead ends have kerbs across the road
    d = shapely.distance(mid, centre)
    assert len(d) > 20
    # every kerb face stands at the kerb line (+- the 0.15 m simplification), on the left or the right
    kerb = np.where(d < (lay.outer_l[0] + lay.outer_r[0]) / 2, lay.outer_l[0], lay.outer_r[0])
    assert np.abs(d - kerb).max() < 0.3, f"kerb faces {np.abs(d - kerb).max():.2f} m off the kerb line"
