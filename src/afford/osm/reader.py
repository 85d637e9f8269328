"""Reading OSM files into flat arrays of ways.

Formats: ``.osm``, ``.osm.bz2``, ``.osm.gz``, ``.osm.pbf`` (through pyosmium) and
Overpass JSON (``.json``, ``.json.gz``). Only ways are kept, with the node
positions they reference: ways with a ``highway`` tag (roads, paths) and closed
ways with a ``building`` tag (footprints, for the renderer). A way's nodes that
lie outside a clipped extract are dropped; where that leaves a gap inside a road,
the road is split there into pieces that keep its id (never joined across the
gap by a straight line); a way or piece left with fewer than two nodes is
dropped too. A way id given twice is read once (the first; with ``highways`` or ``bbox``, the first
copy they keep: libosmium's filter drops the others unseen). Ways keep their order in the file, also
where a way's nodes come after it (a second pass over the nodes fills them in). Deleted objects
(``visible="false"``) are not read.
"""

from __future__ import annotations

import gzip
import json
import zlib
from array import array
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from sys import intern
from typing import Any

import numpy as np

from afford._errors import DataNotFoundError, InputError
from afford.geo import lon_within

OSMIUM_SUFFIXES = (".osm", ".osm.bz2", ".osm.gz", ".osm.pbf", ".pbf", ".xml", ".osm.xml")
JSON_SUFFIXES = (".json", ".json.gz")


@dataclass(frozen=True)
class OsmWays:
    """Ways in compressed-sparse-row form.

    Way ``i`` has id ``ids[i]``, tags ``tags[i]`` and nodes
    ``node_ids[offsets[i]:offsets[i+1]]`` at ``lat``/``lon`` (WGS84 degrees) of
    the same slice. Consecutive duplicate nodes are removed. Ids repeat only for the
    pieces of a road split at a gap of missing nodes.
    """

    ids: np.ndarray
    tags: list[dict[str, str]]
    offsets: np.ndarray
    node_ids: np.ndarray
    lat: np.ndarray
    lon: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def nodes_of(self, i: int) -> slice:
        """Slice of the flat node arrays belonging to way ``i``."""
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    def bounds(self) -> np.ndarray:
        """``(n, 4)`` bounding box of each way: ``lat_min, lon_min, lat_max, lon_max``.

        A way across the antimeridian (nodes at 179.9 and -179.9) gets the narrow box across it,
        ``lon_min > lon_max``, not the 359.8 degrees between.
        """
        if len(self) == 0:
            return np.zeros((0, 4))
        starts = self.offsets[:-1]  # every way has >= 2 nodes
        west, east = np.minimum.reduceat(self.lon, starts), np.maximum.reduceat(self.lon, starts)
        shifted = np.mod(self.lon, 360.0)
        s_west, s_east = np.minimum.reduceat(shifted, starts), np.maximum.reduceat(shifted, starts)
        across = s_east - s_west < east - west
        west = np.where(across, (s_west + 180.0) % 360.0 - 180.0, west)
        east = np.where(across, (s_east + 180.0) % 360.0 - 180.0, east)
        return np.column_stack([np.minimum.reduceat(self.lat, starts), west, np.maximum.reduceat(self.lat, starts), east])

    def touching(self, bbox: tuple[float, float, float, float], bounds: np.ndarray | None = None) -> np.ndarray:
        """Boolean mask of the ways whose bounding box overlaps ``(lat_min, lon_min, lat_max, lon_max)``.

        ``bounds`` (from :meth:`bounds`) saves recomputing them for many boxes. A way that crosses the
        box between two nodes outside it overlaps too (a rural road's nodes can lie kilometres apart).
        """
        b = self.bounds() if bounds is None else bounds
        return _overlaps(b, bbox)

    def subset(self, keep: np.ndarray) -> OsmWays:
        """The ways where boolean mask ``keep`` is true, in the same order."""
        keep = np.asarray(keep, dtype=bool)
        lengths = np.diff(self.offsets)
        node_mask = np.repeat(keep, lengths)
        offsets = np.concatenate([[0], np.cumsum(lengths[keep])]).astype(np.int64)
        return OsmWays(
            ids=self.ids[keep],
            tags=[t for t, k in zip(self.tags, keep, strict=True) if k],
            offsets=offsets,
            node_ids=self.node_ids[node_mask],
            lat=self.lat[node_mask],
            lon=self.lon[node_mask],
        )


def _lon_within_1(x: float, west: float, east: float) -> bool:
    """:func:`afford.geo.lon_within` for one longitude, without numpy (it runs once a way while reading)."""
    return west <= x <= east if west <= east else (x >= west or x <= east)


def _overlaps(bounds: np.ndarray, bbox: tuple[float, float, float, float]) -> np.ndarray:
    """Whether each ``(lat_min, lon_min, lat_max, lon_max)`` row overlaps ``bbox``, on the circle of longitudes.

    Either may cross the antimeridian (``lon_min > lon_max``). Two arcs overlap where one holds the
    other's western end.
    """
    lat0, lon0, lat1, lon1 = bbox
    w, e = bounds[:, 1], bounds[:, 3]
    along = lon_within(lon0, w, e) | lon_within(w, lon0, lon1)
    return (bounds[:, 0] <= lat1) & (bounds[:, 2] >= lat0) & along


@dataclass(frozen=True)
class OsmData:
    """The ways afford needs from one OSM file."""

    roads: OsmWays
    buildings: OsmWays
    path: Path | None = None

    def roads_within(self, bbox: tuple[float, float, float, float], bounds: np.ndarray | None = None) -> OsmData:
        """The roads that :meth:`OsmWays.touching` ``bbox`` keeps, no buildings (what a label network needs)."""
        return OsmData(roads=self.roads.subset(self.roads.touching(bbox, bounds)),
                       buildings=self.buildings.subset(np.zeros(len(self.buildings), dtype=bool)), path=self.path)


class _WayCollector:
    """Accumulates ways into flat lists, then freezes them into :class:`OsmWays`.

    ``split_gaps``: a way whose missing nodes leave a gap inside it is split there
    into pieces (same id and tags) instead of being joined across the gap by a
    straight line the map does not have (roads); otherwise the nodes it has are
    joined (building outlines).
    """

    def __init__(self, *, split_gaps: bool = False) -> None:
        self.split_gaps = split_gaps
        self.ids: list[int] = []
        self.tags: list[dict[str, str]] = []
        self.lengths: list[int] = []
        self.node_ids: list[int] = []
        self.lat: list[float] = []
        self.lon: list[float] = []
        self.seq: list[int] = []  # each piece's place in the file: ways added late are put back there
        self._seen: set[int] = set()

    def add(self, way_id: int, tags: dict[str, str], nodes: list[tuple[int, float, float] | None],
            seq: int | None = None) -> None:
        """Add one way; ``nodes`` are ``(id, lat, lon)`` in way order, ``None`` for one the file lacks.

        ``seq``: the way's place among the file's ways (default: after every way added so far)."""
        # A way given twice (merged or overlapping extracts, concatenated answers) is kept once: twice,
        # every node would be shared and each road would turn into a chain of junctions.
        if way_id in self._seen:
            return
        self._seen.add(way_id)
        runs: list[list[tuple[int, float, float]]] = [[]]
        for node in nodes:
            if node is None:
                if self.split_gaps and runs[-1]:
                    runs.append([])
            elif not runs[-1] or runs[-1][-1][0] != node[0]:
                runs[-1].append(node)
        seq = (self.seq[-1] + 1 if self.seq else 0) if seq is None else seq
        for run in runs:
            if len(run) >= 2:
                self._append(way_id, tags, run, seq)

    def _append(self, way_id: int, tags: dict[str, str], kept: list[tuple[int, float, float]], seq: int) -> None:
        self.seq.append(seq)
        self.ids.append(way_id)
        self.tags.append(tags)
        self.lengths.append(len(kept))
        ids, lat, lon = zip(*kept, strict=True)
        self.node_ids.extend(ids)
        self.lat.extend(lat)
        self.lon.extend(lon)

    def freeze(self) -> OsmWays:
        """The ways in file order (pieces of one way in way order)."""
        lengths = np.asarray(self.lengths, dtype=np.int64)
        ways = OsmWays(
            ids=np.asarray(self.ids, dtype=np.int64),
            tags=self.tags,
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            node_ids=np.asarray(self.node_ids, dtype=np.int64),
            lat=np.asarray(self.lat, dtype=np.float64),
            lon=np.asarray(self.lon, dtype=np.float64),
        )
        seq = np.asarray(self.seq, dtype=np.int64)
        if len(seq) < 2 or (np.diff(seq) >= 0).all():
            return ways
        order = np.argsort(seq, kind="stable")
        nodes = np.concatenate([np.arange(ways.offsets[i], ways.offsets[i + 1]) for i in order])
        return OsmWays(ids=ways.ids[order], tags=[ways.tags[i] for i in order],
                       offsets=np.concatenate([[0], np.cumsum(lengths[order])]).astype(np.int64),
                       node_ids=ways.node_ids[nodes], lat=ways.lat[nodes], lon=ways.lon[nodes])


@dataclass(frozen=True)
class _Wanted:
    """Which ways a read keeps: roads of these ``highway`` values (``None``: every value), buildings or not."""

    highways: frozenset[str] | None = None
    buildings: bool = True
    bbox: tuple[float, float, float, float] | None = None  # lat_min, lon_min, lat_max, lon_max

    def touches_bbox(self, nodes: list[tuple[int, float, float] | None]) -> bool:
        """True without a box, or when the bounding box of the nodes with a position overlaps it."""
        if self.bbox is None:
            return True
        lats = [n[1] for n in nodes if n is not None]
        if not lats:
            return False
        return self.touches(lats, [n[2] for n in nodes if n is not None])

    def touches(self, lats: Sequence[float], lons: Sequence[float]) -> bool:
        """Whether the bounding box of these (non-empty) positions overlaps the box (which must be set)."""
        assert self.bbox is not None
        lat0, lon0, lat1, lon1 = self.bbox  # the scalar form of _overlaps (numpy per way would cost more than this)
        if min(lats) > lat1 or max(lats) < lat0:
            return False
        w, e = min(lons), max(lons)
        if e - w > 180.0:  # maybe across the antimeridian: the narrower arc, as OsmWays.bounds takes it
            shifted = [lo % 360.0 for lo in lons]
            if max(shifted) - min(shifted) < e - w:
                w, e = (min(shifted) + 180.0) % 360.0 - 180.0, (max(shifted) + 180.0) % 360.0 - 180.0
        return _lon_within_1(lon0, w, e) or _lon_within_1(w, lon0, lon1)

    def kind(self, tags: dict[str, str], closed: bool) -> str | None:
        if "highway" in tags:
            return "road" if self.highways is None or tags["highway"] in self.highways else None
        if self.buildings and "building" in tags and tags["building"] != "no" and closed:
            return "building"
        return None


def read_osm(path: str | Path, *, highways: Collection[str] | None = None, buildings: bool = True,
             bbox: tuple[float, float, float, float] | None = None) -> OsmData:
    """Read roads and buildings from an OSM file.

    Parameters
    ----------
    path
        ``.osm``, ``.osm.bz2``, ``.osm.gz``, ``.osm.pbf`` or Overpass ``.json`` / ``.json.gz``.
    highways
        Keep only roads with one of these ``highway`` values (``None``: every highway way). For a
        ``.pbf`` or ``.osm`` file the other ways are dropped inside libosmium, before their tags and
        nodes reach Python: reading a country's drivable roads skips its footways, paths and tracks.
    buildings
        Read building footprints (only the renderer draws them; labelling does not need them).
    bbox
        ``(lat_min, lon_min, lat_max, lon_max)``: keep only the ways whose bounding box overlaps it
        (each whole, never cut at the edge; a way crossing the box between two nodes outside is kept).
        ``lon_min > lon_max`` is a box across the antimeridian (:func:`afford.geo.bbox_around` makes one). Reading a city's roads from a country extract keeps the city's in
        memory only (libosmium still indexes every node's position while it reads).

    Raises
    ------
    DataNotFoundError
        If the file does not exist.
    InputError
        If ``path`` is a folder, the format is unknown or the file is truncated or corrupt (the
        message names the file, and the line where the parser reports one).
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not an OSM file", path=path)
    if not path.is_file():
        raise DataNotFoundError("no such OSM file", path=path)
    name = path.name.lower()
    if bbox is not None:
        lat0, lon0, lat1, lon1 = (float(v) for v in bbox)
        if not (-90 <= lat0 <= lat1 <= 90 and -180 <= lon0 <= 180 and -180 <= lon1 <= 180):  # lon0 > lon1: across 180
            raise InputError(f"bbox {bbox!r} is not (lat_min, lon_min, lat_max, lon_max) in range")
        bbox = (lat0, lon0, lat1, lon1)
    wanted = _Wanted(None if highways is None else frozenset(highways), buildings, bbox)
    if name.endswith(JSON_SUFFIXES):
        return _read_overpass_json(path, wanted)
    if name.endswith(OSMIUM_SUFFIXES):
        return _read_with_osmium(path, wanted)
    raise InputError(
        "unknown OSM format; use .osm, .osm.bz2, .osm.gz, .osm.pbf or Overpass .json/.json.gz", path=path
    )


def _read_with_osmium(path: Path, wanted: _Wanted) -> OsmData:
    import osmium

    if path.stat().st_size == 0:
        raise InputError("file is empty", path=path)
    roads, buildings = _WayCollector(split_gaps=True), _WayCollector()
    # A way some of whose nodes have no position waits for a second pass over the nodes it needs:
    # libosmium's location index knows only the nodes read before the way (a file listing ways first,
    # as overpass turbo's "out body; >; out skel qt;" does, or two clipped extracts concatenated) and
    # positive ids only (files edited in JOSM give unsaved objects negative ids). Ways keep their file
    # order (``seq``), and the first copy of a way given twice wins.
    waiting: list[tuple[int, str, int, dict[str, str], list[int]]] = []
    met: set[int] = set()
    seq = 0
    # Tags cross into Python slowly (about 20 us a way): unwanted ways are dropped before that, by
    # libosmium where a filter can say it (TagFilter takes key=value pairs only, so not "building=*").
    if wanted.highways is not None and not wanted.highways and not wanted.buildings:
        return OsmData(roads=_WayCollector(split_gaps=True).freeze(), buildings=_WayCollector().freeze(), path=path)
    if wanted.highways is not None and not wanted.buildings:
        keep = osmium.filter.TagFilter(*[("highway", h) for h in sorted(wanted.highways)])
    else:
        keep = osmium.filter.KeyFilter("highway", "building") if wanted.buildings else osmium.filter.KeyFilter("highway")
    # A box drops most of a country's ways: their bounds come from the way's WKB, which libosmium writes
    # in C++, at a third of the cost of asking each node for its position from Python.
    wkb = osmium.geom.WKBFactory() if wanted.bbox is not None else None
    try:
        processor = (
            osmium.FileProcessor(str(path), osmium.osm.NODE | osmium.osm.WAY)
            .with_locations()
            .with_filter(osmium.filter.EntityFilter(osmium.osm.WAY))
            .with_filter(keep)
        )
        for way in processor:
            if way.deleted:  # visible="false" in a history file or an API answer: not on the map
                continue
            if wanted.highways is not None and (hw := way.tags.get("highway")) is not None and hw not in wanted.highways:
                continue
            if way.id in met:
                continue
            if wkb is not None and not _may_touch(wanted, wkb, way):
                continue
            refs = way.nodes
            nodes = [(n.ref, loc.lat, loc.lon) if (loc := n.location).valid() else None for n in refs]
            missing = None in nodes  # one pass unless some lack a position
            if not missing and not wanted.touches_bbox(nodes):  # before the tags: most of a country is outside
                continue
            # interned: keys and most values repeat from way to way (a quarter of the memory of a country's roads)
            tags = {intern(t.k): intern(t.v) for t in way.tags}
            closed = len(refs) > 2 and refs[0].ref == refs[len(refs) - 1].ref
            kind = wanted.kind(tags, closed)
            if kind is None:
                continue
            met.add(way.id)
            if missing:
                waiting.append((seq, kind, way.id, tags, [n.ref for n in refs]))
            else:
                (roads if kind == "road" else buildings).add(way.id, tags, nodes, seq)
            seq += 1
        if waiting:
            coords = _node_coords(path, {r for *_, refs in waiting for r in refs})
            for way_seq, kind, way_id, tags, refs in waiting:
                nodes = [(r, *coords[r]) if r in coords else None for r in refs]
                if wanted.touches_bbox(nodes):  # a node the file lacks stays None: the road is split there
                    (roads if kind == "road" else buildings).add(way_id, tags, nodes, way_seq)
    except RuntimeError as exc:  # pyosmium reports every parse failure as RuntimeError
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"cannot read OSM data (truncated or corrupt?): {message}", path=path) from None
    return OsmData(roads=roads.freeze(), buildings=buildings.freeze(), path=path)


def _may_touch(wanted: _Wanted, factory: Any, way: Any) -> bool:
    """False when every node of ``way`` has a position and their bounds miss ``wanted.bbox``; else True.

    The positions are read from the way's little-endian WKB linestring (1 byte order, 4 type, 4 count,
    then lon, lat doubles: the same doubles ``Location.lon``/``lat`` give). A way libosmium cannot write
    (a node without a position, fewer than two distinct positions) is left to the exact check after.
    """
    import osmium

    try:
        raw = bytes.fromhex(factory.create_linestring(way))
    except (RuntimeError, osmium.InvalidLocationError):  # too few positions, or one missing (a corrupt file
        return True  # fails in the iterator, not here)
    if raw[0] != 1:  # big-endian WKB (not on the little-endian machines libosmium writes it on here)
        return True
    xy = array("d")
    xy.frombytes(raw[9:])
    return wanted.touches(xy[1::2], xy[0::2])


def _node_coords(path: Path, wanted: set[int]) -> dict[int, tuple[float, float]]:
    """``{id: (lat, lon)}`` of the nodes in ``wanted`` (a pass over the file's nodes)."""
    import osmium

    coords: dict[int, tuple[float, float]] = {}
    nodes = osmium.FileProcessor(str(path), osmium.osm.NODE)
    if min(wanted, default=0) >= 0:  # the others never reach Python (IdFilter takes no negative id)
        nodes = nodes.with_filter(osmium.filter.IdFilter(sorted(wanted)))
    for node in nodes:
        if node.id in wanted and node.location.valid() and not node.deleted:
            coords[node.id] = (node.location.lat, node.location.lon)
    return coords


def _read_overpass_json(path: Path, wanted: _Wanted = _Wanted()) -> OsmData:
    try:
        if path.name.lower().endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8") as f:
                doc = json.load(f)
        else:
            with open(path, encoding="utf-8") as f:
                doc = json.load(f)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg}, column {exc.colno})", path=path, line=exc.lineno) from None
    except (EOFError, gzip.BadGzipFile, zlib.error, UnicodeDecodeError) as exc:
        raise InputError(f"cannot decompress or decode ({exc}); truncated download?", path=path) from None
    return overpass_to_osmdata(doc, path=path, _wanted=wanted)


def _latlon(lat: float, lon: float) -> tuple[float, float]:
    """``(lat, lon)`` of a JSON element as floats; ``ValueError`` unless within [-90, 90] x [-180, 180].

    NaN and Infinity (which Python's ``json`` reads) fail too: they would reach the frame as a position.
    """
    lat_f, lon_f = float(lat), float(lon)
    if not (-90.0 <= lat_f <= 90.0 and -180.0 <= lon_f <= 180.0):  # also false for NaN
        raise ValueError(f"lat {lat!r}, lon {lon!r} is not a WGS84 position")
    return lat_f, lon_f


def _osm_id(value: object) -> int:
    """An element id or node ref as an int; ``ValueError`` beyond int64, where OSM ids (and the arrays) end."""
    v = int(value)  # type: ignore[call-overload]
    if not -(2**63) <= v < 2**63:
        raise ValueError(f"id {value!r} does not fit in 64 bits")
    return v


def overpass_to_osmdata(doc: object, *, path: Path | None = None, _wanted: _Wanted = _Wanted()) -> OsmData:
    """Convert a parsed Overpass JSON answer (``out;`` or ``out geom;``) to :class:`OsmData`."""
    if not isinstance(doc, dict) or not isinstance(doc.get("elements"), list):
        raise InputError("not an Overpass JSON answer: no 'elements' list", path=path)
    remark = doc.get("remark")
    if isinstance(remark, str) and "error" in remark.lower():
        raise InputError(f"Overpass reported an error: {remark.strip()}", path=path)
    elements = doc["elements"]
    coords: dict[int, tuple[float, float]] = {}
    for index, el in enumerate(elements):
        if isinstance(el, dict) and el.get("type") == "node" and "lat" in el and "lon" in el:
            try:
                coords[_osm_id(el["id"])] = _latlon(el["lat"], el["lon"])
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"malformed node element #{index} ({exc!r})", path=path) from None
    roads, buildings = _WayCollector(split_gaps=True), _WayCollector()
    for index, el in enumerate(elements):
        if not isinstance(el, dict) or el.get("type") != "way":
            continue
        try:
            raw_tags = el.get("tags") or {}
            if not isinstance(raw_tags, dict):
                raise TypeError(f"'tags' is a {type(raw_tags).__name__}, not an object")
            tags = {intern(str(k)): intern(str(v)) for k, v in raw_tags.items()}
            refs = [_osm_id(r) for r in el.get("nodes", [])]
            geometry = el.get("geometry")
            if geometry and len(geometry) == len(refs):
                nodes = [None if g is None else (r, *_latlon(g["lat"], g["lon"]))
                         for r, g in zip(refs, geometry, strict=True)]
            else:
                nodes = [(r, *coords[r]) if r in coords else None for r in refs]
            way_id = _osm_id(el["id"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed way element #{index} ({exc!r})", path=path) from None
        closed = len(refs) > 2 and refs[0] == refs[-1]
        kind = _wanted.kind(tags, closed)
        if kind is not None and _wanted.touches_bbox(nodes):
            (roads if kind == "road" else buildings).add(way_id, tags, nodes)
    return OsmData(roads=roads.freeze(), buildings=buildings.freeze(), path=path)
