"""Reading OSM files of every format, the drivable graph, and clear errors on bad files."""

from __future__ import annotations

import bz2
import gzip
import json

import numpy as np
import osmium
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.osm import DEAD_END, JUNCTION, LOOP, RoadConfig, RoadNetwork, read_osm
from osm_fixtures import OsmBuilder


def tee_map() -> OsmBuilder:
    b = OsmBuilder()
    b.node("w", -100, 0), b.node("j", 0, 0), b.node("e", 100, 0), b.node("n", 0, 100), b.node("mid", 50, 0)
    b.way(10, ["w", "j", "mid"], highway="tertiary", lanes="2")
    b.way(12, ["mid", "e"], highway="tertiary", lanes="2")  # a plain split at "mid"
    b.way(11, ["j", "n"], highway="residential")
    b.node("f1", 20, -20), b.node("f2", 20, 20)
    b.way(13, ["f1", "f2"], highway="footway")
    b.node("b1", 200, 0), b.node("b2", 210, 0), b.node("b3", 210, 10), b.node("b4", 200, 10)
    b.way(14, ["b1", "b2", "b3", "b4", "b1"], building="yes", height="12")
    return b


@pytest.fixture
def tee_files(tmp_path):
    b = tee_map()
    xml = b.write(tmp_path / "tee.osm")
    files = {"osm": xml}
    files["osm.gz"] = tmp_path / "tee.osm.gz"
    files["osm.gz"].write_bytes(gzip.compress(xml.read_bytes()))
    files["osm.bz2"] = tmp_path / "tee.osm.bz2"
    files["osm.bz2"].write_bytes(bz2.compress(xml.read_bytes()))
    files["osm.pbf"] = tmp_path / "tee.osm.pbf"
    with osmium.SimpleWriter(str(files["osm.pbf"])) as writer:
        for obj in osmium.FileProcessor(str(xml)):
            writer.add(obj)
    files["json"] = tmp_path / "tee.json"
    files["json"].write_text(json.dumps(b.overpass_json()))
    files["json.gz"] = tmp_path / "tee.json.gz"
    files["json.gz"].write_bytes(gzip.compress(files["json"].read_bytes()))
    return files


@pytest.mark.parametrize("fmt", ["osm", "osm.gz", "osm.bz2", "osm.pbf", "json", "json.gz"])
def test_every_format_reads_the_same(tee_files, fmt):
    data = read_osm(tee_files[fmt])
    assert sorted(data.roads.ids.tolist()) == [10, 11, 12, 13]
    assert data.buildings.ids.tolist() == [14]
    assert data.buildings.tags[0]["height"] == "12"
    ref = read_osm(tee_files["osm"])
    order = np.argsort(data.roads.ids)
    ref_order = np.argsort(ref.roads.ids)
    for i, j in zip(order, ref_order, strict=True):
        a, b = data.roads.nodes_of(i), ref.roads.nodes_of(j)
        np.testing.assert_allclose(data.roads.lat[a], ref.roads.lat[b], atol=1e-7)
        np.testing.assert_allclose(data.roads.lon[a], ref.roads.lon[b], atol=1e-7)


@pytest.mark.parametrize("fmt", ["osm", "osm.pbf", "json"])
def test_reading_only_the_wanted_ways(tee_files, fmt):
    every = read_osm(tee_files[fmt])
    drivable = read_osm(tee_files[fmt], highways={"tertiary", "residential"})
    assert sorted(drivable.roads.ids.tolist()) == [10, 11, 12]  # the footway never reached Python
    assert drivable.buildings.ids.tolist() == [14]
    keep = np.isin(every.roads.ids, [10, 11, 12])
    for name in ("ids", "offsets", "node_ids", "lat", "lon"):
        assert np.array_equal(getattr(drivable.roads, name), getattr(every.roads.subset(keep), name)), name
    assert drivable.roads.tags == every.roads.subset(keep).tags
    bare = read_osm(tee_files[fmt], highways={"tertiary"}, buildings=False)
    assert sorted(bare.roads.ids.tolist()) == [10, 12] and len(bare.buildings) == 0


@pytest.mark.parametrize("fmt", ["osm", "osm.pbf", "json"])
def test_reading_only_the_ways_with_a_node_in_a_box(tee_files, fmt):
    from afford.geo import bbox_around
    from osm_fixtures import latlon

    box = bbox_around(*zip(latlon(-100, 0), strict=True), 10.0)  # around node "w" only
    data = read_osm(tee_files[fmt], bbox=box)
    assert data.roads.ids.tolist() == [10] and len(data.roads.node_ids) == 3  # w-j-mid, whole, not cut
    assert len(data.buildings) == 0
    every = read_osm(tee_files[fmt])
    assert every.roads.touching(box).tolist() == [i == 10 for i in every.roads.ids.tolist()]
    net = RoadNetwork.from_file(tee_files[fmt], bbox=bbox_around(*zip(latlon(0, 0), strict=True), 10.0))
    assert sorted(set(net.way_id.tolist())) == [10, 11]  # the ways through the junction node "j"
    with pytest.raises(InputError, match=r"bbox .* is not \(lat_min, lon_min, lat_max, lon_max\)"):
        read_osm(tee_files[fmt], bbox=(61.0, 5.0, 60.0, 6.0))
    with pytest.raises(InputError, match="no drivable roads"):
        RoadNetwork.from_file(tee_files[fmt], bbox=(10.0, 10.0, 10.1, 10.1))


def test_bbox_around_holds_every_point_within_the_margin():
    from afford.geo import bbox_around, destination

    lat, lon = np.array([59.5, 60.2, 71.0]), np.array([5.0, 5.3, 25.0])
    lat0, lon0, lat1, lon1 = bbox_around(lat, lon, 2000.0)
    for bearing in range(0, 360, 15):
        la, lo = destination(lat, lon, np.full(3, float(bearing)), np.full(3, 1999.0))
        assert ((la >= lat0) & (la <= lat1) & (lo >= lon0) & (lo <= lon1)).all(), bearing
    assert lat1 - 71.0 < 2100 / 110_574 and 5.0 - lon0 < 2100 / (111_320 * np.cos(np.radians(71.02)))


def test_network_from_file_without_buildings_is_the_same_network(tee_files):
    full = RoadNetwork.from_osm(read_osm(tee_files["osm.pbf"]))  # every way read, drivable ones kept after
    lean = RoadNetwork.from_file(tee_files["osm.pbf"], buildings=False)
    assert lean.frame == full.frame and lean.way_tags == full.way_tags
    for name in ("way_id", "node_osm_id", "node_xy", "edge_u", "edge_v", "edge_length_m", "seg_xy0", "seg_xy1",
                 "dir_walk_m", "dir_walk_node", "dir_legal"):
        assert np.array_equal(getattr(lean, name), getattr(full, name)), name
    assert len(full.buildings) == 1 and len(lean.buildings) == 0
    assert len(RoadNetwork.from_file(tee_files["osm.pbf"]).buildings) == 1  # the renderer's default keeps them


def test_graph_junctions_splits_and_walks(tee_files):
    net = RoadNetwork.from_file(tee_files["osm"])
    assert net.summary()["junctions"] == 1  # the footway does not count, nor the split at "mid"
    assert sorted(net.node_degree.tolist()) == [1, 1, 1, 2, 3]
    assert set(net.way_id.tolist()) == {10, 11, 12}
    # From the west end towards J: a junction 100 m on.
    w = int(np.flatnonzero(net.node_degree == 1)[np.argmin(net.node_xy[net.node_degree == 1, 0])])
    leaving = net.node_out_dir[net.node_out_offsets[w] : net.node_out_offsets[w + 1]]
    assert len(leaving) == 1
    d = int(leaving[0])
    assert net.dir_walk_kind[d] == JUNCTION and net.dir_walk_m[d] == 0.0
    assert net.edge_length_m[d // 2] == pytest.approx(100.0, abs=0.01)
    # From J east: through the split at "mid" to the dead end at "e", 100 m in all.
    j = int(net.junction_nodes[0])
    east = [int(x) for x in net.node_out_dir[net.node_out_offsets[j] : net.node_out_offsets[j + 1]]
            if abs(net.dir_start_bearing_grid_deg[x] - 90) < 1]
    assert len(east) == 1
    assert net.dir_walk_kind[east[0]] == DEAD_END
    assert net.edge_length_m[east[0] // 2] + net.dir_walk_m[east[0]] == pytest.approx(100.0, abs=0.01)


def test_ring_road_without_junction_is_a_loop(tmp_path):
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("b", 100, 0), b.node("c", 100, 100), b.node("d", 0, 100)
    b.way(1, ["a", "b", "c"], highway="residential")
    b.way(2, ["c", "d", "a"], highway="residential")
    net = RoadNetwork.from_file(b.write(tmp_path / "ring.osm"))
    assert net.summary()["junctions"] == 0
    assert (net.dir_walk_kind == LOOP).all() and np.isinf(net.dir_walk_m).all()


def test_drivable_set_is_configurable(tee_files):
    cfg = RoadConfig(drivable_highways=frozenset({"residential"}))
    net = RoadNetwork.from_file(tee_files["osm"], cfg)
    assert net.way_id.tolist() == [11]


def test_clipped_way_keeps_the_nodes_it_has(tmp_path):
    xml = tee_map().xml().replace('<nd ref="1"/>', '<nd ref="999"/>', 1)  # way 10 refers to a missing node
    path = tmp_path / "clipped.osm"
    path.write_text(xml)
    data = read_osm(path)
    i = int(np.flatnonzero(data.roads.ids == 10)[0])
    assert len(data.roads.node_ids[data.roads.nodes_of(i)]) == 2


def test_missing_file(tmp_path):
    with pytest.raises(DataNotFoundError, match="no such OSM file"):
        read_osm(tmp_path / "nope.osm.pbf")


def test_unknown_extension(tmp_path):
    p = tmp_path / "map.shp"
    p.write_text("x")
    with pytest.raises(InputError, match="unknown OSM format"):
        read_osm(p)


@pytest.mark.parametrize("fmt", ["osm", "osm.pbf", "osm.bz2", "json", "json.gz"])
def test_truncated_files_are_clear_errors(tee_files, tmp_path, fmt):
    data = tee_files[fmt].read_bytes()
    bad = tmp_path / f"bad.{fmt}"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as info:
        read_osm(bad)
    message = str(info.value)
    assert str(bad) in message and "\n" not in message


def test_corrupt_xml_names_the_line(tmp_path):
    bad = tmp_path / "bad.osm"
    bad.write_text('<?xml version="1.0"?>\n<osm version="0.6">\n<node id="1" lat="60" lon="5"\n<way>\n</osm>\n')
    with pytest.raises(InputError, match=r"bad\.osm.*line"):
        read_osm(bad)


def test_corrupt_json_names_the_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"elements": [\n{"type": "node", "id": 1,,}\n]}')
    with pytest.raises(InputError, match=r"bad\.json:2: not valid JSON"):
        read_osm(bad)


def test_json_without_elements(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text('{"hello": 1}')
    with pytest.raises(InputError, match="no 'elements' list"):
        read_osm(bad)


def test_map_without_roads(tmp_path):
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("b", 10, 0)
    b.way(1, ["a", "b"], highway="footway")
    with pytest.raises(InputError, match="no drivable roads"):
        RoadNetwork.from_file(b.write(tmp_path / "paths.osm"))


def test_empty_pbf(tmp_path):
    p = tmp_path / "empty.osm.pbf"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_osm(p)


def test_real_maps_load(sf_overpass, helsinki_pbf, shared_data):
    sf = RoadNetwork.from_file(sf_overpass)
    assert sf.summary()["ways"] == 912  # of its 943 highway ways (osmnx had already dropped driveways; 2 access=no)
    hel = RoadNetwork.from_file(helsinki_pbf)
    assert hel.summary()["junctions"] > 100
    for name in ("West-Oakland_2016.osm.bz2", "West-Oakland_small.osm.bz2"):
        assert RoadNetwork.from_file(shared_data / "osm-bayarea-osmnx-fixtures" / name).summary()["edges"] > 10
    uw = RoadNetwork.from_file(shared_data / "osm-waterloo-uwaterloo" / "uw_campus_2025.osm.bz2")
    assert uw.summary()["road_km"] > 5


@pytest.mark.parametrize(
    ("tags", "expected"),
    [
        # OSM Key:lanes: lanes = lanes:forward + lanes:backward + lanes:both_ways (a centre turn lane)
        ({"lanes": "3", "lanes:forward": "1", "lanes:both_ways": "1"}, (1, 1)),
        ({"lanes": "5", "lanes:backward": "2", "lanes:both_ways": "1"}, (2, 2)),
        ({"lanes": "4", "lanes:both_ways": "2"}, (1, 1)),
        ({"lanes": "5", "lanes:both_ways": "1"}, (2, 2)),
        ({"lanes": "4"}, (2, 2)),
    ],
)
def test_two_way_lanes_leave_out_the_centre_turn_lane(tags, expected):
    from afford.osm import tags as osm_tags

    assert osm_tags.lanes_by_direction(tags, 0) == expected


def test_two_way_lanes_zero_in_one_direction_leaves_the_rest_to_the_other():
    from afford.osm import tags as osm_tags

    # README: with one of lanes:forward / lanes:backward, the other is lanes minus it (and minus
    # lanes:both_ways); a tagged 0 is an unknown count for its own direction only.
    zero = osm_tags.LANES_ZERO
    assert osm_tags.lanes_by_direction({"lanes": "2", "lanes:forward": "0"}, 0) == (zero, 2)
    centre = {"lanes": "3", "lanes:backward": "0", "lanes:both_ways": "1"}
    assert osm_tags.lanes_by_direction(centre, 0) == (2, zero)


def test_one_way_lanes_prefer_the_legal_direction_tag():
    from afford.osm import tags as osm_tags

    # a contraflow bus lane: counted in lanes, tagged as the other direction's (SF's Geary St has 4 = 3 + 1)
    bus = {"oneway": "yes", "lanes": "3", "lanes:forward": "2", "lanes:backward": "1", "oneway:bus": "no"}
    assert osm_tags.lanes_by_direction(bus, 1) == (2, osm_tags.LANES_ZERO)
    rev = {"oneway": "-1", "lanes": "3", "lanes:forward": "1", "lanes:backward": "2"}
    assert osm_tags.lanes_by_direction(rev, -1) == (osm_tags.LANES_ZERO, 2)
    assert osm_tags.lanes_by_direction({"lanes": "2"}, 1) == (2, osm_tags.LANES_ZERO)
    assert osm_tags.lanes_by_direction({"lanes": "2", "lanes:forward": "x"}, 1) == (2, osm_tags.LANES_ZERO)


def test_tag_values_the_wiki_documents():
    from afford.osm import tags as osm_tags

    assert osm_tags.bike_lane({"cycleway": "share_busway"})
    assert osm_tags.bike_lane({"cycleway:right": "opposite_share_busway"})
    assert osm_tags.bike_lane({"cycleway:left": "Lane"})
    assert not osm_tags.bike_lane({"cycleway": "shared_lane"})
    # time-dependent one-ways are two-way, also where the road class would imply one-way
    assert osm_tags.oneway({"oneway": "reversible", "highway": "motorway"}) == 0
    assert osm_tags.oneway({"oneway": "alternating", "junction": "roundabout"}) == 0
    assert osm_tags.oneway({"highway": "motorway"}) == 1
    # the car's own oneway key is more specific than oneway (Helsinki has a way tagged like the first)
    assert osm_tags.oneway({"oneway:motor_vehicle": "yes", "highway": "residential"}) == 1
    assert osm_tags.oneway({"oneway": "yes", "oneway:motor_vehicle": "no"}) == 0
    assert osm_tags.oneway({"oneway": "no", "oneway:vehicle": "-1"}) == -1
    assert osm_tags.oneway({"oneway": "yes", "oneway:bicycle": "no"}) == 1  # a cyclists' exception, not a car's
    assert osm_tags.oneway({"oneway:motor_vehicle": "destination", "oneway": "yes"}) == 1  # unknown value: next key
    assert osm_tags.parse_lanes("\u00b2") == osm_tags.LANES_UNPARSABLE  # isdigit() is true, int() refuses it


def test_negative_ids_of_unsaved_josm_objects_are_read(tmp_path):
    xml = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6" generator="JOSM">
  <node id="-101" action="modify" visible="true" lat="60.0" lon="5.0"/>
  <node id="-102" action="modify" visible="true" lat="60.001" lon="5.0"/>
  <node id="7" visible="true" lat="60.002" lon="5.0"/>
  <way id="-201" action="modify" visible="true"><nd ref="-101"/><nd ref="-102"/><nd ref="7"/>
    <tag k="highway" v="residential"/></way>
</osm>
"""
    path = tmp_path / "josm.osm"
    path.write_text(xml, encoding="utf-8")
    data = read_osm(path)
    assert data.roads.ids.tolist() == [-201]
    assert data.roads.node_ids.tolist() == [-101, -102, 7]
    assert data.roads.lat.tolist() == pytest.approx([60.0, 60.001, 60.002])
    net = RoadNetwork.from_file(path)
    assert net.edge_length_m.sum() == pytest.approx(222.6, abs=0.5)
    lean = RoadNetwork.from_file(path, buildings=False)  # libosmium's TagFilter, then the second pass
    assert lean.node_osm_id.tolist() == net.node_osm_id.tolist() and lean.edge_length_m.sum() == net.edge_length_m.sum()


def test_malformed_overpass_node_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"elements": [{"type": "node", "id": 1, "lat": null, "lon": 5.0}]}', encoding="utf-8")
    with pytest.raises(InputError, match=r"malformed node element #0"):
        read_osm(path)


@pytest.mark.parametrize("tags", [["highway", "residential"], "highway=residential"])
def test_overpass_way_tags_of_the_wrong_shape_are_a_clear_error(tmp_path, tags):
    doc = tee_map().overpass_json()
    next(el for el in doc["elements"] if el["type"] == "way")["tags"] = tags
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    expected = r"bad\.json: malformed way element #\d+ .*'tags' is a (list|str)"
    with pytest.raises(InputError, match=expected):
        read_osm(path)


@pytest.mark.parametrize("lat", [float("nan"), float("inf"), 95.0])
@pytest.mark.parametrize("form", ["out", "out geom"])
def test_overpass_position_outside_wgs84_is_a_clear_error(tmp_path, lat, form):
    way = {"type": "way", "id": 5, "nodes": [1, 2], "tags": {"highway": "residential"}}
    points = [{"lat": lat, "lon": 5.0}, {"lat": 60.001, "lon": 5.0}]
    if form == "out":
        elements = [{"type": "node", "id": i, **pt} for i, pt in enumerate(points, 1)] + [way]
        what = "node element #0"
    else:
        elements, what = [{**way, "geometry": points}], "way element #0"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"elements": elements}), encoding="utf-8")  # NaN, Infinity as Python writes them
    with pytest.raises(InputError, match=rf"bad\.json: malformed {what} .*not a WGS84 position"):
        read_osm(path)


@pytest.mark.parametrize("fmt", ["json", "osm"])
def test_a_way_given_twice_is_read_once(tmp_path, fmt):
    b = OsmBuilder()
    b.node("a", 0, 0), b.node("m", 50, 0), b.node("c", 100, 0)
    b.way(1, ["a", "m", "c"], highway="residential")
    if fmt == "json":
        doc = b.overpass_json()
        doc["elements"].append(dict(doc["elements"][-1]))  # two answers concatenated
        path = tmp_path / "twice.json"
        path.write_text(json.dumps(doc), encoding="utf-8")
    else:
        way = b.xml().split("  <way", 1)[1].split("</way>", 1)[0]
        path = tmp_path / "twice.osm"
        path.write_text(b.xml().replace("</osm>", f"  <way{way}</way>\n</osm>"), encoding="utf-8")
    assert read_osm(path).roads.ids.tolist() == [1]
    summary = RoadNetwork.from_file(path).summary()
    assert (summary["junctions"], summary["dead_ends"]) == (0, 2)
    assert summary["road_km"] == pytest.approx(0.1, abs=1e-4)


@pytest.mark.parametrize("fmt", ["osm", "json", "json geom"])
def test_a_road_with_missing_nodes_inside_is_split_not_joined_across_the_gap(tmp_path, fmt):
    # the road bends 100 m east through c; an extract that lacks c must not invent the straight b-d
    b = OsmBuilder()
    for name, east, north in [("a", 0, 0), ("b", 0, 100), ("c", 100, 150), ("d", 0, 200), ("e", 0, 300)]:
        b.node(name, east, north)
    b.way(1, ["a", "b", "c", "d", "e"], highway="residential")
    if fmt == "osm":
        path = tmp_path / "gap.osm"
        path.write_text(b.xml().replace('<node id="3"', '<node id="99"'), encoding="utf-8")
    else:
        doc = b.overpass_json()
        if fmt == "json":
            doc["elements"] = [el for el in doc["elements"] if el.get("id") != 3 or el["type"] != "node"]
        else:  # out geom(bbox): a node outside the box is null in the way's geometry
            nodes = {el["id"]: el for el in doc["elements"] if el["type"] == "node"}
            way = doc["elements"][-1]
            way["geometry"] = [None if r == 3 else {"lat": nodes[r]["lat"], "lon": nodes[r]["lon"]}
                               for r in way["nodes"]]
            doc["elements"] = [way]
        path = tmp_path / "gap.json"
        path.write_text(json.dumps(doc), encoding="utf-8")
    roads = read_osm(path).roads
    assert roads.ids.tolist() == [1, 1]
    assert [roads.node_ids[roads.nodes_of(i)].tolist() for i in range(2)] == [[1, 2], [4, 5]]
    summary = RoadNetwork.from_file(path).summary()
    assert (summary["edges"], summary["dead_ends"]) == (2, 4)
    assert summary["road_km"] == pytest.approx(0.2, abs=1e-4)
