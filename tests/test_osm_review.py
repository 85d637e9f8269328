"""Ways before their nodes, JOSM ids in file order, ids beyond int64, deleted ways: what a review found in the
OSM reader (each test failed before its fix and says what it was in its docstring)."""

from __future__ import annotations

import json

import numpy as np
import osmium
import pytest

from afford._errors import InputError
from afford.osm import RoadNetwork, read_osm
from osm_fixtures import OsmBuilder


def _to_pbf(src, dst):
    """The same objects, in the same order, as a PBF (libosmium writes whatever order it is given)."""
    with osmium.SimpleWriter(str(dst)) as writer:
        for obj in osmium.FileProcessor(str(src)):
            writer.add(obj)
    return dst


def _network_arrays(net: RoadNetwork) -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in vars(net).items():
        if key.startswith("_") or key in ("frame", "source", "config", "buildings"):
            continue
        out[key] = value.tolist() if isinstance(value, np.ndarray) else value
    return out


def _node_xml(nid: int, lat: float, lon: float) -> str:
    return f'  <node id="{nid}" version="1" lat="{lat!r}" lon="{lon!r}"/>'


def _way_xml(wid: int, refs: list[int], **tags: str) -> str:
    return (f'  <way id="{wid}" version="1">' + "".join(f'<nd ref="{r}"/>' for r in refs)
            + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()) + "</way>")


def _osm(lines: list[str]) -> str:
    return "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6">', *lines, "</osm>"]) + "\n"


@pytest.mark.parametrize("layout", ["overpass turbo: out body; >; out skel qt;", "two clipped extracts concatenated"])
def test_osm_xml_with_ways_before_their_nodes_reads_like_the_same_overpass_json(tmp_path, layout):
    """An OSM file need not list every node before the ways that use it, and the Overpass JSON reader
    does not care, but the libosmium reader treats every node that comes after its way as missing.

    * overpass turbo's default query (``out body; >; out skel qt;``) saved as XML lists the ways
      first, then their nodes: the .osm reads no roads at all (``from_file``: "no drivable roads"),
      while the same answer as JSON reads both roads.
    * Two clipped extracts concatenated (``osmium cat a.osm b.osm``; the reader's own docstring names
      merged extracts as the reason it reads a way given twice once): the first copy of the road that
      crosses from a into b is read with only a's nodes, b's copy is dropped as a duplicate, so the road's
      part in b is lost, and a dead end appears at the seam.
    """
    b = OsmBuilder()
    for name, east, north in [("a", 0, 0), ("b", 50, 0), ("c", 100, 0), ("d", 150, 0), ("e", 200, 0), ("f", 200, 80)]:
        b.node(name, east, north)
    b.way(1, ["a", "b", "c", "d", "e"], highway="residential")
    b.way(2, ["e", "f"], highway="residential")
    # ids 1..6 for a..f, at OSM's 1e-7 degree precision (libosmium stores no more; Overpass writes 7 decimals)
    nodes = {nid: (round(lat, 7), round(lon, 7)) for nid, lat, lon in b.nodes.values()}
    way1, way2 = [1, 2, 3, 4, 5], [5, 6]
    if layout.startswith("overpass"):
        lines = [_way_xml(1, way1, highway="residential"), _way_xml(2, way2, highway="residential")]
        lines += [_node_xml(i, *nodes[i]) for i in sorted(nodes)]
        elements = [{"type": "way", "id": 1, "nodes": way1, "tags": {"highway": "residential"}},
                    {"type": "way", "id": 2, "nodes": way2, "tags": {"highway": "residential"}}]
        elements += [{"type": "node", "id": i, "lat": la, "lon": lo} for i, (la, lo) in sorted(nodes.items())]
    else:  # extract a holds a..c, extract b holds c..f; both list way 1 with all its refs (libosmium's simple strategy)
        lines = [_node_xml(i, *nodes[i]) for i in (1, 2, 3)] + [_way_xml(1, way1, highway="residential")]
        lines += [_node_xml(i, *nodes[i]) for i in (3, 4, 5, 6)]
        lines += [_way_xml(1, way1, highway="residential"), _way_xml(2, way2, highway="residential")]
        elements = [{"type": "node", "id": i, "lat": nodes[i][0], "lon": nodes[i][1]} for i in (1, 2, 3)]
        elements += [{"type": "way", "id": 1, "nodes": way1, "tags": {"highway": "residential"}}]
        elements += [{"type": "node", "id": i, "lat": nodes[i][0], "lon": nodes[i][1]} for i in (3, 4, 5, 6)]
        elements += [{"type": "way", "id": 1, "nodes": way1, "tags": {"highway": "residential"}},
                     {"type": "way", "id": 2, "nodes": way2, "tags": {"highway": "residential"}}]
    xml = tmp_path / "map.osm"
    xml.write_text(_osm(lines), encoding="utf-8")
    js = tmp_path / "map.json"
    js.write_text(json.dumps({"elements": elements}), encoding="utf-8")

    from_json = read_osm(js).roads
    assert from_json.ids.tolist() == [1, 2] and from_json.node_ids.tolist() == [1, 2, 3, 4, 5, 5, 6]  # the reference
    from_xml = read_osm(xml).roads
    assert from_xml.ids.tolist() == [1, 2]
    assert from_xml.node_ids.tolist() == [1, 2, 3, 4, 5, 5, 6]
    assert _network_arrays(RoadNetwork.from_file(xml)) == _network_arrays(RoadNetwork.from_file(js))


@pytest.mark.parametrize("fmt", ["osm", "osm.pbf"])
def test_josm_negative_ids_give_the_ways_in_file_order_like_overpass_json(tmp_path, fmt):
    """Ways that reference a negative (unsaved JOSM) node wait for a second pass and are appended after
    every other way, so the .osm / .osm.pbf network lists its ways (and so its edges and segments) in
    another order than the same map as Overpass JSON: ``way_id`` [12, -10, 11] against [-10, 11, 12].
    Indices differ, and so does every tie the labeller breaks by segment index (a view on the node
    where two collinear ways meet reports the other ``way_id``). A way given twice whose first copy
    waits also loses to its second copy, against the documented "the first" rule.
    """
    nodes = {-1: (60.0, 5.0), -2: (60.001, 5.0), 3: (60.001, 5.001), 4: (60.0, 5.001)}
    ways = {-10: [-1, -2], 11: [-2, 3], 12: [3, 4]}
    lines = [_node_xml(i, *ll) for i, ll in nodes.items()]
    lines += [_way_xml(w, refs, highway="residential") for w, refs in ways.items()]
    xml = tmp_path / "josm.osm"
    xml.write_text(_osm(lines), encoding="utf-8")
    path = xml if fmt == "osm" else _to_pbf(xml, tmp_path / "josm.osm.pbf")
    js = tmp_path / "josm.json"
    js.write_text(json.dumps({"elements": [{"type": "node", "id": i, "lat": la, "lon": lo} for i, (la, lo) in nodes.items()]
                              + [{"type": "way", "id": w, "nodes": r, "tags": {"highway": "residential"}}
                                 for w, r in ways.items()]}), encoding="utf-8")
    assert read_osm(js).roads.ids.tolist() == [-10, 11, 12]
    assert read_osm(path).roads.ids.tolist() == [-10, 11, 12]
    assert _network_arrays(RoadNetwork.from_file(path)) == _network_arrays(RoadNetwork.from_file(js))


def test_overpass_way_id_beyond_int64_is_a_clear_error(tmp_path):
    """The JSON reader validates every element into one-line ``InputError`` s naming the element, but an id
    (or node ref) that Python's ``int()`` takes and int64 cannot hold passes the checks and crashes later
    in ``_WayCollector.freeze`` with ``OverflowError: Python int too large to convert to C long``: a
    traceback (the CLI's sign of a bug) and no file or element named.
    """
    doc = {"elements": [{"type": "node", "id": 1, "lat": 60.0, "lon": 5.0},
                        {"type": "node", "id": 2, "lat": 60.001, "lon": 5.0},
                        {"type": "way", "id": 2**63, "nodes": [1, 2], "tags": {"highway": "residential"}}]}
    path = tmp_path / "big.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(InputError, match=r"big\.json: malformed way element #2"):
        read_osm(path)


def test_deleted_objects_are_not_roads(tmp_path):
    """``visible="false"`` marks a deleted object (OSM API history and multi-fetch answers, history
    extracts, which the ``.pbf`` suffix check also takes); libosmium reads it as ``deleted``, but the
    reader never asks, so a deleted road is read and joins the graph (here it makes a junction at j).
    """
    lines = [_node_xml(1, 60.0, 5.0), _node_xml(2, 60.001, 5.0), _node_xml(3, 60.002, 5.0), _node_xml(4, 60.001, 5.001)]
    lines += [_way_xml(10, [1, 2, 3], highway="residential"),
              '  <way id="11" version="3" visible="false"><nd ref="2"/><nd ref="4"/>'
              '<tag k="highway" v="residential"/></way>']
    path = tmp_path / "deleted.osm"
    path.write_text(_osm(lines), encoding="utf-8")
    assert [w.deleted for w in osmium.FileProcessor(str(path), osmium.osm.WAY)] == [False, True]  # libosmium knows
    assert read_osm(path).roads.ids.tolist() == [10]
    assert RoadNetwork.from_file(path).summary()["junctions"] == 0
