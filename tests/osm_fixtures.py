"""Hand-built OSM maps for tests, placed geodesically (independent of the code under test).

Positions are given as (east, north) metres from an origin at 60 N, 5.95 E: far
from the central meridian of UTM zone 31 (3 E), where a UTM grid bearing is off
true north by about 2.6 degrees, so a grid-bearing bug shows as a wrong heading
angle. Nodes with the same east offset lie on one meridian (due true north of each other).
"""

from __future__ import annotations

import math  # noqa: F401  (view() uses math.nan)
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

from pyproj import Geod

ORIGIN = (60.0, 5.95)
_GEOD = Geod(ellps="WGS84")


def latlon(east_m: float, north_m: float, origin: tuple[float, float] = ORIGIN) -> tuple[float, float]:
    """WGS84 position reached from ``origin`` by ``east_m`` due east (a geodesic), then ``north_m`` due north.

    Points with the same ``east_m`` share a meridian, so a road between them runs exactly along true north.
    """
    lon, lat, _ = _GEOD.fwd(origin[1], origin[0], 90.0, east_m)
    lon, lat, _ = _GEOD.fwd(lon, lat, 0.0, north_m)
    return float(lat), float(lon)


@dataclass
class OsmBuilder:
    """Collects nodes and ways, writes OSM XML."""

    origin: tuple[float, float] = ORIGIN
    nodes: dict[str, tuple[int, float, float]] = field(default_factory=dict)
    ways: list[tuple[int, list[str], dict[str, str]]] = field(default_factory=list)

    def node(self, name: str, east_m: float, north_m: float) -> str:
        lat, lon = latlon(east_m, north_m, self.origin)
        self.nodes[name] = (len(self.nodes) + 1, lat, lon)
        return name

    def way(self, way_id: int, names: list[str], **tags: str) -> int:
        self.ways.append((way_id, names, {k.replace("__", ":"): v for k, v in tags.items()}))
        return way_id

    def xml(self) -> str:
        lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="afford-tests">']
        for nid, lat, lon in self.nodes.values():
            lines.append(f'  <node id="{nid}" version="1" lat="{lat:.9f}" lon="{lon:.9f}"/>')
        for way_id, names, tags in self.ways:
            lines.append(f'  <way id="{way_id}" version="1">')
            lines += [f'    <nd ref="{self.nodes[n][0]}"/>' for n in names]
            lines += [f"    <tag k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in tags.items()]
            lines.append("  </way>")
        lines.append("</osm>")
        return "\n".join(lines) + "\n"

    def overpass_json(self) -> dict:
        """The same map as an Overpass ``out;`` JSON answer."""
        elements: list[dict] = [
            {"type": "node", "id": nid, "lat": lat, "lon": lon} for nid, lat, lon in self.nodes.values()
        ]
        elements += [
            {"type": "way", "id": way_id, "nodes": [self.nodes[n][0] for n in names], "tags": tags}
            for way_id, names, tags in self.ways
        ]
        return {"version": 0.6, "generator": "afford-tests", "elements": elements}

    def write(self, path: Path) -> Path:
        path.write_text(self.xml(), encoding="utf-8")
        return path


def view(view_id: str, east_m: float, north_m: float, heading_deg: float, travel_deg: float | None = None,
         origin: tuple[float, float] = ORIGIN) -> dict[str, object]:
    """A view row at (east, north) metres from the origin."""
    lat, lon = latlon(east_m, north_m, origin)
    return {"view_id": view_id, "lat": lat, "lon": lon, "heading_deg": heading_deg,
            "travel_heading_deg": math.nan if travel_deg is None else travel_deg}


def tee_junction(b: OsmBuilder) -> OsmBuilder:
    """A T junction at the builder's origin: a two-lane road south-north (way 1) and one east with a bike lane (way 2)."""
    b.node("s", 0, -100), b.node("j", 0, 0), b.node("n", 0, 100), b.node("e", 100, 0)
    b.way(1, ["s", "j", "n"], highway="residential", lanes="2")
    b.way(2, ["j", "e"], highway="residential", cycleway="lane")
    return b


def raw_osm(path: Path, nodes: dict[int, tuple[float, float]], ways: dict[int, list[int]]) -> Path:
    """OSM XML of residential ways over nodes given by id and ``(lat, lon)``, exactly as written (no builder geometry)."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6">']
    lines += [f'  <node id="{i}" version="1" lat="{la!r}" lon="{lo!r}"/>' for i, (la, lo) in nodes.items()]
    for wid, refs in ways.items():
        lines.append(f'  <way id="{wid}" version="1">' + "".join(f'<nd ref="{r}"/>' for r in refs)
                     + '<tag k="highway" v="residential"/></way>')
    path.write_text("\n".join([*lines, "</osm>"]) + "\n", encoding="utf-8")
    return path
