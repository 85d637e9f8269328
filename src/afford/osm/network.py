"""The drivable road network: a graph of ways split at shared nodes, in a local metric frame.

Ways are split at every node they share with another drivable way (and at their
ends); the pieces are *edges* and the nodes where pieces meet are graph nodes.
A graph node's *degree* is the number of edge ends that meet there; a
**junction** has degree >= 3, a **dead end** degree 1; degree-2 nodes are plain
way splits. Every array is flat numpy, so queries over millions of views stay
vectorized:

* ways ``w``: ``way_id``, ``way_tags``, ``way_oneway`` (+1 along node order,
  -1 against, 0 both), ``way_level``, ``way_lanes_total``, ``way_lanes_fwd``,
  ``way_lanes_bwd`` (negative codes from :mod:`afford.osm.tags` when unknown),
  ``way_bike_lane``, ``way_highway``;
* graph nodes ``n``: ``node_osm_id``, ``node_xy`` (metres), ``node_degree``;
* edges ``e``: ``edge_u``, ``edge_v``, ``edge_way``, ``edge_length_m``,
  ``edge_seg_offsets`` (its segments are ``edge_seg_offsets[e]:[e+1]``);
* segments ``s`` (consecutive node pairs): ``seg_xy0``, ``seg_xy1``,
  ``seg_edge``, ``seg_way``, ``seg_length_m``, ``seg_s0_m`` (distance along the
  edge at the segment start), ``seg_bearing_grid_deg``;
* directed edges ``d = 2 e`` (u to v) and ``2 e + 1`` (v to u): ``dir_legal``,
  ``dir_start_bearing_grid_deg`` (the direction it leaves its start node), and
  the walk beyond its end node through degree-2 nodes: ``dir_walk_m`` (distance
  from its end node to where the walk stops), ``dir_walk_node`` (that node) and
  ``dir_walk_kind`` (``JUNCTION``, ``DEAD_END`` or ``LOOP``).

Bearings suffixed ``_grid_deg`` are clockwise from the frame's grid north; the
frame converts to true north (:meth:`afford.geo.LocalFrame.convergence_deg`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from afford._errors import InputError
from afford.geo import LocalFrame, bbox_centre, grid_bearing_deg
from afford.osm import tags as osm_tags
from afford.osm.reader import OsmData, OsmWays, read_osm

DRIVABLE_HIGHWAYS = frozenset(
    {
        "motorway", "trunk", "primary", "secondary", "tertiary", "unclassified", "residential",
        "living_street", "service", "motorway_link", "trunk_link", "primary_link", "secondary_link",
        "tertiary_link",
    }
)
EXCLUDED_SERVICE = frozenset({"parking_aisle", "driveway", "drive-through", "emergency_access"})
#: Access keys that can close a road to cars, most specific first: the first one present decides
#: (OSM wiki, Key:access: ``access=no`` + ``motor_vehicle=yes`` is open to cars, ``access=yes`` +
#: ``motor_vehicle=no`` closed), as osmnx's and pyrosm's driving networks read them.
CAR_ACCESS_KEYS = ("motorcar", "motor_vehicle", "vehicle", "access")
#: Values of that key that bar a private car (``private``, ``destination``, ``delivery`` let some cars in).
CAR_FORBIDDEN = frozenset({"no", "agricultural", "forestry", "agricultural;forestry"})

JUNCTION, DEAD_END, LOOP = 0, 1, 2


@dataclass(frozen=True)
class RoadConfig:
    """Which OSM ways are drivable roads.

    Attributes
    ----------
    drivable_highways
        ``highway`` values that are drivable.
    excluded_service
        ``service`` values excluded even on drivable classes.
    exclude_areas
        Drop ways tagged ``area=yes`` (squares and plazas drawn as closed ways).
    exclude_car_forbidden
        Drop ways closed to private cars: the most specific of :data:`CAR_ACCESS_KEYS` present says
        one of :data:`CAR_FORBIDDEN` (a bus-only street, ``access=no``).
    """

    drivable_highways: frozenset[str] = DRIVABLE_HIGHWAYS
    excluded_service: frozenset[str] = EXCLUDED_SERVICE
    exclude_areas: bool = True
    exclude_car_forbidden: bool = True

    def is_drivable(self, tags: dict[str, str]) -> bool:
        """True if a way with these tags belongs to the drivable network."""
        if tags.get("highway") not in self.drivable_highways:
            return False
        if self.exclude_areas and tags.get("area") == "yes":
            return False
        if self.exclude_car_forbidden and car_access(tags) in CAR_FORBIDDEN:
            return False
        return tags.get("service") not in self.excluded_service

    def to_dict(self) -> dict[str, object]:
        return {
            "drivable_highways": sorted(self.drivable_highways),
            "excluded_service": sorted(self.excluded_service),
            "exclude_areas": self.exclude_areas,
            "exclude_car_forbidden": self.exclude_car_forbidden,
        }


def car_access(tags: dict[str, str]) -> str | None:
    """The access value that applies to a private car: the most specific of :data:`CAR_ACCESS_KEYS`
    present, lower-cased (``None``: no access tag)."""
    for key in CAR_ACCESS_KEYS:
        value = tags.get(key)
        if value is not None and value.strip():
            return value.strip().lower()
    return None


@dataclass(eq=False)
class RoadNetwork:
    """Drivable roads of one map as a graph with a segment index; build with :meth:`from_file`."""

    frame: LocalFrame
    config: RoadConfig
    source: Path | None
    way_id: np.ndarray
    way_tags: list[dict[str, str]]
    way_highway: np.ndarray
    way_oneway: np.ndarray
    way_level: np.ndarray
    way_lanes_total: np.ndarray
    way_lanes_fwd: np.ndarray
    way_lanes_bwd: np.ndarray
    way_bike_lane: np.ndarray
    node_osm_id: np.ndarray
    node_xy: np.ndarray
    node_degree: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    edge_way: np.ndarray
    edge_length_m: np.ndarray
    edge_seg_offsets: np.ndarray
    seg_xy0: np.ndarray
    seg_xy1: np.ndarray
    seg_edge: np.ndarray
    seg_way: np.ndarray
    seg_length_m: np.ndarray
    seg_s0_m: np.ndarray
    seg_bearing_grid_deg: np.ndarray
    dir_legal: np.ndarray
    dir_start_bearing_grid_deg: np.ndarray
    dir_walk_m: np.ndarray
    dir_walk_node: np.ndarray
    dir_walk_kind: np.ndarray
    node_out_offsets: np.ndarray
    node_out_dir: np.ndarray
    buildings: OsmWays | None = None
    _grown_trees: dict[str, tuple[float, shapely.STRtree]] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_file(cls, path: str | Path, config: RoadConfig = RoadConfig(), *, frame: LocalFrame | None = None,
                  buildings: bool = True, bbox: tuple[float, float, float, float] | None = None) -> RoadNetwork:
        """Read an OSM file (any format :func:`afford.osm.read_osm` takes) and build its network.

        Only the ways of ``config.drivable_highways`` are read (the rest never reach Python), building
        footprints only with ``buildings`` (the renderer draws them; labels do not use them), and with
        ``bbox`` (``lat_min, lon_min, lat_max, lon_max``) only the ways whose bounding box overlaps it: the network
        of a city out of a country extract, its frame (unless given) centred on the box, not on the roads
        read (one long road reaching in would move it hundreds of km away).
        """
        data = read_osm(path, highways=config.drivable_highways, buildings=buildings, bbox=bbox)
        if bbox is not None and not any(config.is_drivable(t) for t in data.roads.tags):
            raise InputError(f"no drivable roads in this map reach into bbox {tuple(bbox)} (S, W, N, E)", path=path)
        if bbox is not None and frame is None:
            frame = LocalFrame(*bbox_centre(bbox))
        return cls.from_osm(data, config, frame=frame)

    @classmethod
    def from_osm(cls, data: OsmData, config: RoadConfig = RoadConfig(), *, frame: LocalFrame | None = None) -> RoadNetwork:
        """Build the network from ways already read; ``frame`` defaults to one centred on the roads."""
        ways = data.roads.subset(np.array([config.is_drivable(t) for t in data.roads.tags], dtype=bool))
        if len(ways) == 0:
            raise InputError("no drivable roads in this map (highway classes: see RoadConfig)", path=data.path)
        frame = frame or LocalFrame.around(ways.lat, ways.lon)
        x, y = frame.to_xy(ways.lat, ways.lon)
        attrs = _way_attributes(ways.tags)
        graph = _split_into_edges(ways.node_ids, ways.offsets, np.column_stack([x, y]))
        walk = _walks(graph["edge_u"], graph["edge_v"], graph["edge_length_m"], graph["node_degree"])
        oneway = attrs["oneway"][graph["edge_way"]]
        dir_legal = np.empty(2 * len(oneway), dtype=bool)
        dir_legal[0::2] = oneway >= 0
        dir_legal[1::2] = oneway <= 0
        return cls(
            frame=frame,
            config=config,
            source=data.path,
            way_id=ways.ids,
            way_tags=ways.tags,
            buildings=data.buildings,
            dir_legal=dir_legal,
            **{f"way_{k}": v for k, v in attrs.items()},
            **graph,
            **walk,
        )

    # ------------------------------------------------------------------ summaries
    @property
    def junction_nodes(self) -> np.ndarray:
        """Indices of graph nodes with degree >= 3."""
        return np.flatnonzero(self.node_degree >= 3)

    @property
    def dead_end_nodes(self) -> np.ndarray:
        """Indices of graph nodes with degree 1."""
        return np.flatnonzero(self.node_degree == 1)

    def summary(self) -> dict[str, float | int]:
        """Counts for reports: ways, edges, junctions, dead ends, km of road."""
        return {
            "ways": int(len(self.way_id)),
            "graph_nodes": int(len(self.node_degree)),
            "edges": int(len(self.edge_u)),
            "junctions": int(len(self.junction_nodes)),
            "dead_ends": int(len(self.dead_end_nodes)),
            "road_km": float(self.edge_length_m.sum() / 1000.0),
        }

    def way_index(self, osm_way_id: int) -> int:
        """Index ``w`` of an OSM way id (raises ``KeyError`` if it is not a drivable way here)."""
        hits = np.flatnonzero(self.way_id == osm_way_id)
        if not len(hits):
            raise KeyError(f"way {osm_way_id} is not a drivable way of this network")
        return int(hits[0])

    def edge_polyline(self, e: int) -> np.ndarray:
        """Vertices ``(k, 2)`` in frame metres of edge ``e``, from ``edge_u`` to ``edge_v``."""
        s0, s1 = self.edge_seg_offsets[e], self.edge_seg_offsets[e + 1]
        return np.vstack([self.seg_xy0[s0:s1], self.seg_xy1[s1 - 1 : s1]])

    def sample_along(self, n: int, *, seed: int = 0) -> dict[str, np.ndarray]:
        """``n`` points uniformly along the roads (by length), seeded.

        Returns ``lat``, ``lon`` (degrees), ``x``, ``y`` (frame metres), ``segment``
        and ``bearing_deg``: the true-north bearing of the segment in node order.
        """
        rng = np.random.default_rng(seed)
        cum = np.cumsum(self.seg_length_m)
        pos = rng.uniform(0.0, cum[-1], n)
        seg = np.minimum(np.searchsorted(cum, pos, side="right"), len(cum) - 1)
        frac = np.clip(1.0 - (cum[seg] - pos) / np.maximum(self.seg_length_m[seg], 1e-9), 0.0, 1.0)
        xy = self.seg_xy0[seg] + frac[:, None] * (self.seg_xy1[seg] - self.seg_xy0[seg])
        lat, lon = self.frame.to_latlon(xy[:, 0], xy[:, 1])
        bearing = np.mod(self.frame.grid_to_true_deg(self.seg_bearing_grid_deg[seg], xy[:, 0], xy[:, 1]), 360.0)
        return {"lat": lat, "lon": lon, "x": xy[:, 0], "y": xy[:, 1], "segment": seg, "bearing_deg": bearing}

    # ------------------------------------------------------------------ spatial queries
    def grown_tree(self, what: str, radius_m: float) -> shapely.STRtree:
        """STRtree over the bounding boxes of the segments (``what="segments"``, tree index = segment
        index) or junctions (``"junctions"``, index = position in :attr:`junction_nodes`), each grown by
        at least ``radius_m``.

        A query geometry's envelope meets box ``i`` whenever the geometry lies within ``radius_m`` of
        item ``i``, so a plain (predicate-free) query gives a superset of shapely's ``dwithin`` answer,
        for the caller to filter exactly in numpy: labelling runs 1.4-1.7x faster than with ``dwithin``,
        which measures every candidate's distance in GEOS. One tree is kept per kind, grown by the
        largest radius asked so far (a smaller radius reuses it), so a country's network holds two.
        """
        held = self._grown_trees.get(what)
        if held is None or held[0] < radius_m:
            if what == "segments":
                lo, hi = np.minimum(self.seg_xy0, self.seg_xy1), np.maximum(self.seg_xy0, self.seg_xy1)
            elif what == "junctions":
                lo = hi = self.node_xy[self.junction_nodes]
            else:
                raise ValueError(f"what must be 'segments' or 'junctions', not {what!r}")
            r = float(radius_m)
            # each box as its diagonal: the same envelope (all a predicate-free query looks at), 2 vertices, not 5
            diagonals = shapely.linestrings(np.stack([lo - r, hi + r], axis=1))
            held = (r, shapely.STRtree(diagonals))
            self._grown_trees[what] = held
        return held[1]

    def segments_near(self, x_m: np.ndarray, y_m: np.ndarray, radius_m: float) -> tuple[np.ndarray, ...]:
        """All (point, segment) pairs closer than ``radius_m``, with exact distances.

        Returns
        -------
        point, segment, distance_m, t
            Index arrays of equal length, the point-to-segment distance and the
            projection parameter ``t`` in [0, 1] along the segment, grouped by
            point in increasing point order (not sorted within a point).
        """
        x_m, y_m = np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)
        pts = shapely.points(np.column_stack([x_m, y_m]))
        pi, si = self.grown_tree("segments", radius_m).query(pts)  # a superset: the exact distance filters below
        if len(pi) > 1 and (np.diff(pi) < 0).any():  # STRtree answers in input order; make sure
            order = np.argsort(pi, kind="stable")
            pi, si = pi[order], si[order]
        ax, ay = self.seg_xy0[si, 0], self.seg_xy0[si, 1]
        dx, dy = self.seg_xy1[si, 0] - ax, self.seg_xy1[si, 1] - ay
        px, py = x_m[pi] - ax, y_m[pi] - ay
        len2 = dx * dx + dy * dy
        t = np.clip((px * dx + py * dy) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
        dist = np.hypot(t * dx - px, t * dy - py)
        keep = dist <= radius_m
        return pi[keep], si[keep], dist[keep], t[keep]

    def junctions_near(self, x_m: np.ndarray, y_m: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, graph node) pairs of junctions within ``radius_m`` of each point."""
        if not len(self.junction_nodes):
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        x_m, y_m = np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)
        pi, ji = self.grown_tree("junctions", radius_m).query(shapely.points(np.column_stack([x_m, y_m])))
        nodes = self.junction_nodes[ji]
        keep = np.hypot(self.node_xy[nodes, 0] - x_m[pi], self.node_xy[nodes, 1] - y_m[pi]) <= radius_m
        return pi[keep], nodes[keep]


# ---------------------------------------------------------------------- construction helpers
def _way_attributes(way_tags: list[dict[str, str]]) -> dict[str, np.ndarray]:
    oneway = np.array([osm_tags.oneway(t) for t in way_tags], dtype=np.int8)
    lanes = [osm_tags.lanes_by_direction(t, o) for t, o in zip(way_tags, oneway, strict=True)]
    return {
        "highway": np.array([t.get("highway", "") for t in way_tags], dtype=object),
        "oneway": oneway,
        "level": np.array([osm_tags.level(t) for t in way_tags], dtype=np.int16),
        "lanes_total": np.array([osm_tags.parse_lanes(t.get("lanes")) for t in way_tags], dtype=np.int16),
        "lanes_fwd": np.array([f for f, _ in lanes], dtype=np.int16),
        "lanes_bwd": np.array([b for _, b in lanes], dtype=np.int16),
        "bike_lane": np.array([osm_tags.bike_lane(t) for t in way_tags], dtype=bool),
    }


def _split_into_edges(node_ids: np.ndarray, offsets: np.ndarray, xy: np.ndarray) -> dict[str, np.ndarray]:
    """Split ways (CSR) at shared nodes and ends; return node, edge and segment arrays."""
    n_pts = len(node_ids)
    lengths = np.diff(offsets)
    way_of_pt = np.repeat(np.arange(len(lengths)), lengths)
    is_first = np.zeros(n_pts, dtype=bool)
    is_last = np.zeros(n_pts, dtype=bool)
    is_first[offsets[:-1]] = True
    is_last[offsets[1:] - 1] = True

    uniq, inverse, counts = np.unique(node_ids, return_inverse=True, return_counts=True)
    is_graph_uniq = np.zeros(len(uniq), dtype=bool)
    is_graph_uniq[inverse[(counts[inverse] >= 2) | is_first | is_last]] = True
    graph_index_uniq = np.cumsum(is_graph_uniq) - 1
    is_break = is_graph_uniq[inverse]
    graph_of_pt = np.where(is_break, graph_index_uniq[inverse], -1)
    node_osm_id = uniq[is_graph_uniq]
    node_xy = np.zeros((len(node_osm_id), 2))
    node_xy[graph_of_pt[is_break]] = xy[is_break]

    seg_start = np.flatnonzero(~is_last)
    starts_edge = is_break & ~is_last
    seg_edge = (np.cumsum(starts_edge) - 1)[seg_start]
    n_edges = int(starts_edge.sum())
    seg_xy0, seg_xy1 = xy[seg_start], xy[seg_start + 1]
    d = seg_xy1 - seg_xy0
    seg_length = np.hypot(d[:, 0], d[:, 1])
    seg_bearing = grid_bearing_deg(d[:, 0], d[:, 1])

    edge_seg_offsets = np.searchsorted(seg_edge, np.arange(n_edges + 1))
    first_seg, last_seg = edge_seg_offsets[:-1], edge_seg_offsets[1:] - 1
    edge_u = graph_of_pt[seg_start[first_seg]]
    edge_v = graph_of_pt[seg_start[last_seg] + 1]
    edge_length = np.bincount(seg_edge, weights=seg_length, minlength=n_edges)
    cum = np.cumsum(seg_length) - seg_length
    seg_s0 = cum - cum[first_seg][seg_edge]

    degree = np.bincount(np.concatenate([edge_u, edge_v]), minlength=len(node_osm_id))
    dir_start_bearing = np.empty(2 * n_edges)
    dir_start_bearing[0::2] = seg_bearing[first_seg]
    dir_start_bearing[1::2] = np.mod(seg_bearing[last_seg] + 180.0, 360.0)

    # Directed edges leaving each node, as CSR over graph nodes.
    end_node = np.concatenate([edge_u, edge_v])
    end_leave = np.concatenate([2 * np.arange(n_edges), 2 * np.arange(n_edges) + 1])
    order = np.argsort(end_node, kind="stable")
    node_out_offsets = np.concatenate([[0], np.cumsum(degree)]).astype(np.int64)
    return {
        "node_osm_id": node_osm_id,
        "node_xy": node_xy,
        "node_degree": degree,
        "edge_u": edge_u,
        "edge_v": edge_v,
        "edge_way": way_of_pt[seg_start[first_seg]],
        "edge_length_m": edge_length,
        "edge_seg_offsets": edge_seg_offsets,
        "seg_xy0": seg_xy0,
        "seg_xy1": seg_xy1,
        "seg_edge": seg_edge,
        "seg_way": way_of_pt[seg_start],
        "seg_length_m": seg_length,
        "seg_s0_m": seg_s0,
        "seg_bearing_grid_deg": seg_bearing,
        "dir_start_bearing_grid_deg": dir_start_bearing,
        "node_out_offsets": node_out_offsets,
        "node_out_dir": end_leave[order],
    }


def _walks(edge_u: np.ndarray, edge_v: np.ndarray, edge_length: np.ndarray, degree: np.ndarray) -> dict[str, np.ndarray]:
    """For each directed edge, walk on from its end node through degree-2 nodes.

    Hand-written pointer jumping (list ranking): each directed edge points to the
    one that continues it through a degree-2 node; log2(chain length) rounds of
    ``d += d[next]; next = next[next]`` give every walk's length and end at once,
    vectorized, where networkx would walk each chain in Python.
    """
    n_edges = len(edge_u)
    n_dir = 2 * n_edges
    dir_end = np.empty(n_dir, dtype=np.int64)
    dir_end[0::2], dir_end[1::2] = edge_v, edge_u
    # Edge ends: (node, directed edge leaving through this end, directed edge arriving through it).
    end_node = np.concatenate([edge_u, edge_v])
    end_leave = np.concatenate([2 * np.arange(n_edges), 2 * np.arange(n_edges) + 1])
    end_arrive = np.concatenate([2 * np.arange(n_edges) + 1, 2 * np.arange(n_edges)])
    order = np.argsort(end_node, kind="stable")
    sorted_node = end_node[order]
    pair = np.flatnonzero((sorted_node[:-1] == sorted_node[1:]) & (degree[sorted_node[:-1]] == 2))
    a, b = order[pair], order[pair + 1]
    succ = np.full(n_dir, -1, dtype=np.int64)
    succ[end_arrive[a]] = end_leave[b]
    succ[end_arrive[b]] = end_leave[a]

    dist = np.where(succ >= 0, edge_length[np.maximum(succ, 0) // 2], 0.0)
    last = np.where(succ >= 0, succ, np.arange(n_dir))
    nxt = succ.copy()
    for _ in range(int(np.ceil(np.log2(max(n_dir, 2)))) + 2):
        active = np.flatnonzero(nxt >= 0)
        if not len(active):
            break
        hop = nxt[active]
        dist[active] = dist[active] + dist[hop]
        last[active] = last[hop]
        nxt[active] = nxt[hop]
    in_loop = nxt >= 0
    walk_node = dir_end[last]
    kind = np.where(degree[walk_node] >= 3, JUNCTION, DEAD_END)
    kind[in_loop] = LOOP
    dist[in_loop] = np.inf
    return {"dir_walk_m": dist, "dir_walk_node": walk_node, "dir_walk_kind": kind.astype(np.int8)}
