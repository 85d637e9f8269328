"""The static 3D scene of one map: road surfaces, sidewalks, kerbs, buildings, trees, poles, parked cars.

Built once per map with numpy and shapely into two big vertex arrays (no GL here, so it is
testable anywhere), tiled on a square grid so the renderer draws only tiles near the camera:

* ``road`` (:data:`~afford.synth._mesh.ROAD_DTYPE`): flat road surfaces at z = 0, carrying each
  edge's ``(u, v)`` frame and cross-section so the fragment shader paints lane lines, edge lines,
  bike lanes, stop lines and crosswalks procedurally (no marking geometry, no textures to stream).
  Sorted by (priority, tile): the renderer draws them in that order without a depth test, so a
  busier road is painted over a quieter one where they overlap and nothing z-fights.
* ``lit`` (:data:`~afford.synth._mesh.LIT_DTYPE`): everything else, depth-tested, sorted by tile.

Frame: the network's :class:`~afford.geo.LocalFrame`, x east, y north, z up, metres; the vertex
arrays hold positions relative to the scene's ``origin`` (the centre of its tile grid), float32 being
too coarse for frame metres far from the frame's centre (1.6 cm steps at 150 km).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import shapely

from afford.osm import RoadNetwork
from afford.synth import _mesh
from afford.synth._mesh import LIT_BUILD_DTYPE, LIT_DTYPE, ROAD_BUILD_DTYPE, ROAD_DTYPE
from afford.synth.config import SynthConfig
from afford.synth.layout import RoadLayout, node_radius
from afford.synth.poses import point_on_edge

KERB_M = 0.15  # sidewalk and ground height above the carriageway
GROUND_LAYER, BUILDING_LAYER, DETAIL_LAYER = 0, 1, 2
_SIMPLIFY_M = 0.15  # ground polygons are simplified this much before triangulation (invisible at 227 px)
_PIECE_M = 16.0  # road quads are at most this long, so each lands in one tile
_MITER_LIMIT = 3.0
_FACADES = np.array([[222, 196, 150], [206, 170, 122], [190, 120, 96], [232, 220, 196], [170, 170, 166],
                     [150, 96, 80], [214, 205, 180], [120, 126, 134], [236, 232, 222], [196, 150, 130],
                     [162, 176, 160], [210, 186, 168]], dtype=np.uint8)  # fmt: skip
_CARS = np.array([[235, 235, 235], [25, 25, 28], [160, 162, 166], [95, 98, 104], [30, 45, 90], [150, 20, 24],
                  [200, 200, 205], [60, 70, 60], [120, 30, 40], [210, 180, 120]], dtype=np.uint8)  # fmt: skip


@dataclass(eq=False)
class Scene:
    """Vertex arrays and their tile index.

    Attributes
    ----------
    origin
        ``(2,)`` float64 frame position ``x, y`` that vertex positions are relative to, metres.
    road, lit, road_index, lit_index
        Unique vertices (see module docstring; positions relative to ``origin``) and uint32 triangle
        lists indexing them; ranges below count index positions (3 per triangle).
    tile_bbox
        ``(T, 4)`` ``x0, y0, x1, y1`` of each tile's geometry, frame metres.
    road_ranges
        ``(R, 4)`` int ``tile, first, count, priority`` into ``road_index``, in drawing order;
        priority 0 is the plain asphalt filling gaps between strips (drawn after them, just below).
    lit_ranges
        ``(T2, 4)`` int ``tile, first, count, layer`` into ``lit``; layers: :data:`GROUND_LAYER`,
        :data:`BUILDING_LAYER` (closed, outward-facing: drawn with back faces culled) and
        :data:`DETAIL_LAYER` (kerbs, trees, poles, parked cars: drawn only near the camera).
    lane_slots
        Car positions in lanes for traffic: ``x, y, heading_grid_deg`` ``(S, 3)`` plus
        ``slot_lane`` ``(S, 3)`` int ``edge, backward, lane``.
    counts, build_s
        What was built (buildings, generated buildings, trees...) and how long it took, seconds.
    """

    origin: np.ndarray
    road: np.ndarray
    lit: np.ndarray
    road_index: np.ndarray
    lit_index: np.ndarray
    tile_bbox: np.ndarray
    road_ranges: np.ndarray
    lit_ranges: np.ndarray
    lane_slots: np.ndarray
    slot_lane: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    build_s: float = 0.0
    _slot_tree: object = field(default=None, repr=False)

    def visible_tiles(self, x_m: float, y_m: float, radius_m: float, yaw_grid_deg: float | None = None,
                      half_fov_deg: float = 180.0) -> tuple[np.ndarray, np.ndarray]:
        """Tiles within ``radius_m`` and (if a yaw is given) inside the horizontal view wedge.

        Returns ``(mask, distance_m)`` over tiles, the distance from the camera to each tile's box.
        The wedge test is exact for pitch 0 (every pixel's azimuth is within ``half_fov_deg``) and
        conservative: a tile counts if its bounding circle reaches into the wedge.
        """
        b = self.tile_bbox
        nx = np.clip(x_m, b[:, 0], b[:, 2])
        ny = np.clip(y_m, b[:, 1], b[:, 3])
        near_d = np.hypot(nx - x_m, ny - y_m)
        near = near_d <= radius_m
        if yaw_grid_deg is None or half_fov_deg >= 180.0:
            return near, near_d
        cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
        r = np.hypot(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) / 2
        dist = np.hypot(cx - x_m, cy - y_m)
        bearing = np.degrees(np.arctan2(cx - x_m, cy - y_m))
        off = np.abs((bearing - yaw_grid_deg + 180.0) % 360.0 - 180.0)
        slack = np.degrees(np.arcsin(np.clip(r / np.maximum(dist, 1e-6), 0.0, 1.0)))
        return near & ((dist <= r) | (off - slack <= half_fov_deg)), near_d

    def traffic_near(self, x_m: float, y_m: float, rng: np.random.Generator, *, density: float,
                     radius_m: float = 160.0, clear_m: float = 9.0) -> tuple[np.ndarray, np.ndarray]:
        """Moving cars for one pose: lane slots within ``radius_m``, each taken with probability ``density``.

        Slots closer than ``clear_m`` to the camera stay empty (the camera car is there). Returns
        ``(instances (k, 4) float64: frame x, y, heading in radians clockwise from grid north, 0;
        colours (k, 4) uint8)``.
        """
        if self._slot_tree is None:
            from scipy.spatial import cKDTree

            self._slot_tree = cKDTree(self.lane_slots[:, :2] if len(self.lane_slots) else np.zeros((0, 2)))
        idx = np.asarray(sorted(self._slot_tree.query_ball_point([x_m, y_m], radius_m)), dtype=np.int64)
        take = rng.random(len(idx)) < density
        idx = idx[take]
        if len(idx):
            d = np.hypot(self.lane_slots[idx, 0] - x_m, self.lane_slots[idx, 1] - y_m)
            idx = idx[d > clear_m]
        inst = np.zeros((len(idx), 4))
        inst[:, 0], inst[:, 1] = self.lane_slots[idx, 0], self.lane_slots[idx, 1]
        inst[:, 2] = np.radians(self.lane_slots[idx, 2] + rng.normal(0, 1.5, len(idx)))
        colours = np.full((len(idx), 4), 255, np.uint8)
        colours[:, :3] = _CARS[rng.integers(len(_CARS), size=len(idx))]
        return inst, colours


def build_scene(network: RoadNetwork, layout: RoadLayout, config: SynthConfig) -> Scene:
    """Build the static scene of ``network``; deterministic for ``config.seed``."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([config.seed, 0x5CE7E])
    corners = _segment_corners(network, layout)
    road_polys = _edge_polygons(network, corners, widen=None)
    walk_polys = _edge_polygons(network, corners, widen=(layout.walk_l, layout.walk_r))
    nodes = shapely.points(network.node_xy)
    road_area = np.concatenate([road_polys, shapely.buffer(nodes, node_radius(network, layout, sidewalk=False), quad_segs=3)])
    walk_area = np.concatenate([walk_polys, shapely.buffer(nodes, node_radius(network, layout, sidewalk=True), quad_segs=3)])
    road_tree, walk_tree = shapely.STRtree(road_area), shapely.STRtree(walk_area)

    buildings, footprint_tree = _osm_buildings(network, rng)
    generated = _frontage(network, layout, config, rng, walk_tree, walk_area, footprint_tree) if config.frontage else []
    grid = _Grid.around(network, buildings + generated, config.tile_size_m)

    road_parts = [(_road_strips(network, layout, corners), _priority(layout, corners))]
    lit_parts: list[tuple[np.ndarray, int]] = []
    for box, _ in grid.cells():
        base, ground, kerbs = _tile_ground(box, road_tree, road_area, walk_tree, walk_area)
        if base is not None:
            road_parts.append((base, np.zeros(len(base) // 3, np.int64)))
        lit_parts += [(ground, GROUND_LAYER), (kerbs, DETAIL_LAYER)]
    lit_parts.append((_buildings_mesh(buildings, rng, generated=False), BUILDING_LAYER))
    lit_parts.append((_buildings_mesh(generated, rng, generated=True), BUILDING_LAYER))
    if config.furniture:
        blockers = shapely.STRtree(road_area[: len(road_polys)])
        furniture = _street_furniture(network, layout, rng, blockers, road_area, footprint_tree, generated)
        lit_parts += [(p, DETAIL_LAYER) for p in furniture]
    road = np.concatenate([r for r, _ in road_parts])
    road_priority = np.concatenate([p for _, p in road_parts])
    lit = np.concatenate([p for p, _ in lit_parts if len(p)])
    lit_layer = np.concatenate([np.full(len(p) // 3, layer) for p, layer in lit_parts if len(p)])
    slots, slot_lane = _lane_slots(network, layout, rng)

    road_tile = grid.tile_of(road["pos"].reshape(-1, 3, 2).mean(axis=1))
    lit_tile = grid.tile_of(lit["pos"].reshape(-1, 3, 3)[:, :, :2].mean(axis=1))
    road, road_ranges = _sort_ranges(road, road_tile, road_priority)
    lit, lit_ranges = _sort_ranges(lit, lit_tile, lit_layer)
    tile_bbox = grid.bboxes(road, road_ranges, lit, lit_ranges)
    origin = np.array([grid.x0 + grid.nx * grid.size / 2, grid.y0 + grid.ny * grid.size / 2])
    road, lit = _mesh.packed(road, ROAD_DTYPE, origin), _mesh.packed(lit, LIT_DTYPE, origin)
    counts = {
        "osm_buildings": len(buildings), "generated_buildings": len(generated), "road_triangles": len(road) // 3,
        "lit_triangles": len(lit) // 3, "tiles": len(tile_bbox), "lane_slots": len(slots),
    }  # fmt: skip
    road, road_index = _indexed(road)
    lit, lit_index = _indexed(lit)
    return Scene(
        origin=origin, road=road, lit=lit, road_index=road_index, lit_index=lit_index, tile_bbox=tile_bbox,
        road_ranges=road_ranges[:, [1, 2, 3, 0]], lit_ranges=lit_ranges[:, [1, 2, 3, 0]], lane_slots=slots,
        slot_lane=slot_lane, counts=counts, build_s=time.perf_counter() - t0,
    )  # fmt: skip


# ---------------------------------------------------------------------- roads
@dataclass(frozen=True)
class _Corners:
    """Per segment: left/right kerb corners at both ends (mitred), ``u`` at both ends, edge."""

    l0: np.ndarray
    r0: np.ndarray
    l1: np.ndarray
    r1: np.ndarray
    m0: np.ndarray
    m1: np.ndarray
    u0: np.ndarray
    u1: np.ndarray
    edge: np.ndarray


def _segment_corners(network: RoadNetwork, layout: RoadLayout) -> _Corners:
    """Kerb corners of every segment with mitred joins inside an edge (so neighbouring quads share edges)."""
    d = network.seg_xy1 - network.seg_xy0
    length = np.hypot(d[:, 0], d[:, 1])
    t = d / np.where(length > 0, length, 1.0)[:, None]
    normal = np.column_stack([t[:, 1], -t[:, 0]])  # right of the node order
    first = np.zeros(len(d), bool)
    last = np.zeros(len(d), bool)
    first[network.edge_seg_offsets[:-1]] = True
    last[network.edge_seg_offsets[1:] - 1] = True
    m0 = np.where(first[:, None], normal, _miter(np.roll(normal, 1, axis=0), normal))
    m1 = np.where(last[:, None], normal, _miter(normal, np.roll(normal, -1, axis=0)))
    e = network.seg_edge
    ol, orr = layout.outer_l[e][:, None], layout.outer_r[e][:, None]
    a, b = network.seg_xy0, network.seg_xy1
    return _Corners(l0=a - ol * m0, r0=a + orr * m0, l1=b - ol * m1, r1=b + orr * m1, m0=m0, m1=m1,
                    u0=network.seg_s0_m, u1=network.seg_s0_m + network.seg_length_m, edge=e)  # fmt: skip


def _miter(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Miter vector of two unit normals: along their bisector, length 1 / cos(half the turn), limited."""
    denom = np.maximum(1.0 + np.sum(a * b, axis=1), 2.0 / _MITER_LIMIT**2)
    return (a + b) / denom[:, None]


def _edge_polygons(network: RoadNetwork, c: _Corners, *, widen: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """One polygon per edge: its road surface, or (``widen`` = extra left/right widths) road plus sidewalks."""
    l0, l1, r0, r1 = c.l0, c.l1, c.r0, c.r1
    if widen is not None:
        wl, wr = widen[0][c.edge][:, None], widen[1][c.edge][:, None]
        l0, l1, r0, r1 = l0 - wl * c.m0, l1 - wl * c.m1, r0 + wr * c.m0, r1 + wr * c.m1
    offsets = network.edge_seg_offsets
    n_edges = len(offsets) - 1
    first = offsets[:-1]
    # Ring of edge e: L0(first), L1(each segment), then R1(each segment) reversed, R0(first).
    left = np.insert(l1, first, l0[first], axis=0)
    right = np.insert(r1, first, r0[first], axis=0)
    sizes = np.diff(offsets) + 1
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    group = np.repeat(np.arange(n_edges), sizes)
    pos = np.arange(len(right)) - starts[group]
    right_rev = right[starts[group] + sizes[group] - 1 - pos]
    coords = np.concatenate([left, right_rev])
    ring_id = np.concatenate([group, group])
    order = np.argsort(ring_id, kind="stable")
    rings = shapely.linearrings(coords[order], indices=ring_id[order])
    polys = shapely.make_valid(shapely.polygons(rings))
    return shapely.buffer(polys, 0.0)


def _road_strips(network: RoadNetwork, layout: RoadLayout, c: _Corners) -> np.ndarray:
    """Road surface quads (at most ``_PIECE_M`` long) as ROAD_BUILD_DTYPE triangle vertices, 6 per piece."""
    seg_len = c.u1 - c.u0
    pieces = np.maximum(np.ceil(seg_len / _PIECE_M), 1).astype(np.int64)
    s = np.repeat(np.arange(len(seg_len)), pieces)
    k = np.arange(len(s)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    f0, f1 = (k / pieces[s])[:, None], ((k + 1) / pieces[s])[:, None]
    lerp = lambda a, b, f: a[s] + f * (b[s] - a[s])  # noqa: E731
    pl0, pr0, pl1, pr1 = lerp(c.l0, c.l1, f0), lerp(c.r0, c.r1, f0), lerp(c.l0, c.l1, f1), lerp(c.r0, c.r1, f1)
    u0, u1 = lerp(c.u0, c.u1, f0[:, 0]), lerp(c.u0, c.u1, f1[:, 0])
    e = c.edge[s]
    vl, vr = -layout.outer_l[e], layout.outer_r[e]
    # Triangles (L0, R0, R1) and (L0, R1, L1).
    pos = np.stack([pl0, pr0, pr1, pl0, pr1, pl1], axis=1)
    u = np.stack([u0, u0, u1, u0, u1, u1], axis=1)
    v = np.stack([vl, vr, vr, vl, vr, vl], axis=1)
    out = np.zeros(pos.shape[:2], dtype=ROAD_BUILD_DTYPE)
    out["pos"] = pos
    out["uv"] = np.stack([u, v], axis=-1)
    out["a1"], out["a2"], out["a3"] = (a[e][:, None, :] for a in _edge_attributes(network, layout))
    return out.reshape(-1)


def _edge_attributes(network: RoadNetwork, layout: RoadLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three vec4 per edge that the road shader reads (see ``shaders/road.frag``)."""
    flags = (layout.cross0 * _mesh.CROSS0 + layout.cross1 * _mesh.CROSS1
             + (layout.park_l > 0) * _mesh.PARK_L + (layout.park_r > 0) * _mesh.PARK_R)  # fmt: skip
    a1 = np.column_stack([network.edge_length_m, layout.trim0, layout.trim1, layout.half_width])
    a2 = np.column_stack([layout.bwd_inner_v, layout.fwd_inner_v, layout.n_bwd, layout.n_fwd])
    a3 = np.column_stack([layout.bike_l, layout.bike_r, flags, layout.wear])
    return a1.astype(np.float32), a2.astype(np.float32), a3.astype(np.float32)


def _priority(layout: RoadLayout, c: _Corners) -> np.ndarray:
    """Drawing priority of each road triangle of :func:`_road_strips` (1 + road class; 0 is plain asphalt)."""
    pieces = np.maximum(np.ceil((c.u1 - c.u0) / _PIECE_M), 1).astype(np.int64)
    return np.repeat(1 + layout.rank[c.edge], 2 * pieces)


# ---------------------------------------------------------------------- ground
def _tile_ground(box, road_tree, road_area, walk_tree, walk_area):
    """One tile's plain asphalt (road vertices, under the strips), its ground and sidewalks, and its kerbs (lit vertices)."""
    near_road = road_tree.query(box)
    near_walk = walk_tree.query(box)
    empty = np.zeros(0, LIT_BUILD_DTYPE)
    if not len(near_walk) and not len(near_road):
        return None, _flat(_triangulate(box), KERB_M, (110, 130, 80), _mesh.GROUND), empty
    road_all = shapely.Polygon()
    if len(near_road):
        road_all = shapely.simplify(shapely.union_all(road_area[near_road]), _SIMPLIFY_M)
    road_u = shapely.intersection(road_all, box)
    walk_u = shapely.simplify(shapely.union_all(walk_area[near_walk]), _SIMPLIFY_M) if len(near_walk) else shapely.Polygon()
    sidewalk = shapely.intersection(shapely.difference(walk_u, road_u), box)
    ground = shapely.difference(box, shapely.union(walk_u, road_u))
    surfaces = np.concatenate([_flat(_triangulate(sidewalk), KERB_M, (168, 166, 160), _mesh.SIDEWALK),
                               _flat(_triangulate(ground), KERB_M, (110, 130, 80), _mesh.GROUND)])  # fmt: skip
    # the kerb is the boundary of the whole road, clipped: road_u's own boundary also runs along the tile's cut lines
    kerbs = _kerbs(shapely.intersection(shapely.boundary(road_all), box))
    base = None
    tri = _triangulate(road_u)
    if len(tri):
        base = np.zeros((len(tri), 3), dtype=ROAD_BUILD_DTYPE)
        base["pos"] = tri
        base["a3"][..., 2] = _mesh.PLAIN_ASPHALT
        base = base.reshape(-1)
    return base, surfaces, kerbs


def _triangulate(geom) -> np.ndarray:
    """Triangles ``(n, 3, 2)`` covering a (multi)polygon, holes respected (constrained Delaunay)."""
    polys = shapely.get_parts(geom)
    polys = polys[(shapely.get_type_id(polys) == 3) & ~shapely.is_empty(polys)]
    if not len(polys):
        return np.zeros((0, 3, 2))
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(polys))
    if not len(tris):
        return np.zeros((0, 3, 2))
    return shapely.get_coordinates(tris).reshape(-1, 4, 2)[:, :3]


def _flat(tri2: np.ndarray, z: float, colour, material: int) -> np.ndarray:
    tris = np.concatenate([tri2, np.full(tri2.shape[:2] + (1,), z)], axis=2)
    return _mesh.lit_vertices(tris, np.asarray(colour, np.uint8), material)


def _kerbs(lines) -> np.ndarray:
    """Vertical kerb faces from the carriageway (z 0) up to the sidewalk along the road boundary."""
    parts = shapely.get_parts(shapely.line_merge(lines) if not shapely.is_empty(lines) else lines)
    parts = parts[np.isin(shapely.get_type_id(parts), (1, 2))]
    if not len(parts):
        return np.zeros(0, LIT_BUILD_DTYPE)
    coords, index = shapely.get_coordinates(parts, return_index=True)
    same = index[1:] == index[:-1]
    a, b = coords[:-1][same], coords[1:][same]
    z0, z1 = np.zeros(len(a)), np.full(len(a), KERB_M)
    q = [np.column_stack([a, z0]), np.column_stack([b, z0]), np.column_stack([b, z1]), np.column_stack([a, z1])]
    tris = np.concatenate([np.stack([q[0], q[1], q[2]], 1), np.stack([q[0], q[2], q[3]], 1)])
    return _mesh.lit_vertices(tris, np.array([190, 188, 182], np.uint8), _mesh.PLAIN)


# ---------------------------------------------------------------------- buildings
@dataclass(frozen=True)
class _Building:
    polygon: shapely.Polygon
    height_m: float


def _osm_buildings(network: RoadNetwork, rng: np.random.Generator) -> tuple[list[_Building], shapely.STRtree]:
    """Building footprints of the map with heights from ``height`` / ``building:levels``, else sampled."""
    ways = network.buildings
    if ways is None or not len(ways):
        return [], shapely.STRtree([])
    x, y = network.frame.to_xy(ways.lat, ways.lon)
    ring_id = np.repeat(np.arange(len(ways)), np.diff(ways.offsets))
    counts = np.bincount(ring_id, minlength=len(ways))
    ok_ring = counts[ring_id] >= 4
    rings = np.full(len(ways), None, dtype=object)
    if ok_ring.any():
        kept, dense = np.unique(ring_id[ok_ring], return_inverse=True)  # linearrings wants indices 0..k-1
        rings[kept] = shapely.linearrings(np.column_stack([x, y])[ok_ring], indices=dense)
    polys = shapely.buffer(shapely.make_valid(shapely.polygons(rings)), 0.0)
    levels = _levels_distribution(ways.tags)
    out: list[_Building] = []
    for tags, poly in zip(ways.tags, polys, strict=True):
        if poly is None or poly.is_empty:
            continue
        height = _tagged_height(tags)
        if height is None:
            height = float(rng.choice(levels)) * 3.2 + 0.6
        for part in shapely.get_parts(poly):
            if part.geom_type == "Polygon" and part.area >= 8.0:
                out.append(_Building(part, float(np.clip(height, 2.5, 150.0))))
    tree = shapely.STRtree([b.polygon for b in out])
    return out, tree


def _tagged_height(tags: dict[str, str]) -> float | None:
    for key, scale, extra in (("height", 1.0, 0.0), ("building:height", 1.0, 0.0), ("building:levels", 3.2, 0.6)):
        text = tags.get(key, "").replace("m", "").replace(",", ".").strip()
        try:
            value = float(text)
        except ValueError:
            continue
        if math.isfinite(value) and value > 0:
            return value * scale + extra
    return None


def _levels_distribution(tags: list[dict[str, str]]) -> np.ndarray:
    """Levels of the map's tagged buildings (its own distribution), or a city-centre default (2-8 levels)."""
    levels = []
    for t in tags:
        try:
            levels.append(float(t.get("building:levels", "").strip()))
        except ValueError:
            pass
    levels = [v for v in levels if 1 <= v <= 40]
    return np.asarray(levels) if len(levels) >= 10 else np.array([2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 8], float)


def _frontage(network, layout, config, rng, walk_tree, walk_area, footprint_tree) -> list[_Building]:
    """Generated blocks along roads where the map has no building: rectangles facing the street.

    Candidate lots run along both sides of every edge (not service roads or motorways) beyond the
    sidewalk; a lot is kept if it touches no road or sidewalk, no mapped building, and no lot kept before.
    """
    keep_way = ~np.isin(network.way_highway, ["service", "motorway", "motorway_link", "trunk", "trunk_link"])
    lots = []
    for side in (-1.0, 1.0):
        edges = np.flatnonzero(keep_way[network.edge_way] & (network.edge_length_m > 25.0))
        for e in edges:
            length = network.edge_length_m[e]
            widths = rng.uniform(9.0, 26.0, int(length // 9) + 2)
            gaps = rng.uniform(0.0, 5.0, len(widths))
            s0 = np.cumsum(np.r_[rng.uniform(0, 6), (widths + gaps)[:-1]])
            ok = s0 + widths < length
            for a, w in zip(s0[ok], widths[ok], strict=True):
                lots.append((e, side, a, w, rng.uniform(10.0, 22.0), rng.uniform(0.5, 4.0)))
    if not lots:
        return []
    lot = np.asarray(lots)
    e = lot[:, 0].astype(np.int64)
    side = lot[:, 1]
    outer = np.where(side > 0, layout.outer_r[e] + layout.walk_r[e], layout.outer_l[e] + layout.walk_l[e])
    front = outer + lot[:, 5]
    cx, cy, bearing = point_on_edge(network, e, lot[:, 2] + lot[:, 3] / 2, side * (front + lot[:, 4] / 2))
    polys = _rectangles(cx, cy, bearing, lot[:, 3], lot[:, 4])
    hit_road = np.zeros(len(polys), bool)
    hit_road[walk_tree.query(shapely.buffer(polys, 0.3), predicate="intersects")[0]] = True
    hit_bld = np.zeros(len(polys), bool)
    if len(footprint_tree.geometries):
        hit_bld[footprint_tree.query(shapely.buffer(polys, 2.0), predicate="intersects")[0]] = True
    candidates = np.flatnonzero(~hit_road & ~hit_bld & (rng.random(len(polys)) < 0.85))
    chosen = _greedy_disjoint(polys, candidates)
    levels = np.array([2, 3, 3, 4, 4, 5, 5, 6, 7], float)
    return [_Building(polys[i], float(rng.choice(levels)) * 3.2 + 0.6) for i in chosen]


def _rectangles(cx, cy, bearing_deg, along_m, depth_m) -> np.ndarray:
    """Rectangles centred on (cx, cy), ``along_m`` long in the grid bearing and ``depth_m`` across it."""
    h = np.radians(bearing_deg)
    ax, ay = np.sin(h), np.cos(h)  # along
    nx, ny = ay, -ax  # across
    hx, hy = along_m / 2, depth_m / 2
    corners = [(s1, s2) for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    xs = np.stack([cx + s1 * hx * ax + s2 * hy * nx for s1, s2 in corners], axis=1)
    ys = np.stack([cy + s1 * hx * ay + s2 * hy * ny for s1, s2 in corners], axis=1)
    return shapely.polygons(np.stack([xs, ys], axis=-1))


def _greedy_disjoint(polys: np.ndarray, order: np.ndarray) -> list[int]:
    """Indices from ``order`` whose polygons do not overlap any chosen earlier (first come, first kept)."""
    if not len(order):
        return []
    sub = polys[order]
    a, b = shapely.STRtree(sub).query(sub, predicate="intersects")
    clash = a != b
    neighbours: dict[int, list[int]] = {}
    for i, j in zip(a[clash], b[clash], strict=True):
        neighbours.setdefault(int(i), []).append(int(j))
    taken = np.zeros(len(sub), bool)
    blocked = np.zeros(len(sub), bool)
    for i in range(len(sub)):
        if not blocked[i]:
            taken[i] = True
            blocked[neighbours.get(i, [])] = True
    return [int(order[i]) for i in np.flatnonzero(taken)]


def _buildings_mesh(buildings: list[_Building], rng: np.random.Generator, *, generated: bool) -> np.ndarray:
    """Walls of buildings (facade material with window grids), front faces outward.

    No roofs: from a camera 2.5 m up they are never visible (every building is at least 2.5 m tall).
    """
    if not buildings:
        return np.zeros(0, LIT_BUILD_DTYPE)
    walls = []
    polys = shapely.orient_polygons(np.array([b.polygon for b in buildings]))  # exteriors CCW, holes CW
    for b, poly in zip(buildings, polys, strict=True):
        colour = _FACADES[rng.integers(len(_FACADES))]
        spacing, floor_h = rng.uniform(2.4, 3.8), rng.uniform(2.9, 3.5)
        style = rng.integers(0, 4) + (0.5 if generated else 0.0)
        for ring in [poly.exterior, *poly.interiors]:
            walls.append(_walls(np.asarray(ring.coords), b.height_m, colour, (spacing, floor_h, style)))
    return np.concatenate(walls)


def _walls(ring: np.ndarray, height: float, colour, params) -> np.ndarray:
    """Wall quads of one ring: uv = (metres along the wall, z, wall length, building height).

    Triangles wind counter-clockwise seen from the right of the ring's direction, i.e. from outside
    a counter-clockwise exterior (or a clockwise hole).
    """
    a, b = ring[:-1], ring[1:]
    length = np.hypot(*(b - a).T)
    keep = length > 0.05
    a, b, length = a[keep], b[keep], length[keep]
    n = len(a)
    z0, z1 = np.zeros(n), np.full(n, height)
    q = [np.column_stack([a, z0]), np.column_stack([b, z0]), np.column_stack([b, z1]), np.column_stack([a, z1])]
    s = [np.zeros(n), length, length, np.zeros(n)]
    z = [z0, z0, z1, z1]
    tris = np.concatenate([np.stack([q[0], q[1], q[2]], 1), np.stack([q[0], q[2], q[3]], 1)])
    idx = [(0, 1, 2), (0, 2, 3)]
    uv = np.concatenate([np.stack([np.stack([s[i], z[i], length, np.full(n, height)], -1) for i in t], 1) for t in idx])
    mat = np.zeros(uv.shape)
    mat[..., 1:] = params
    return _mesh.lit_vertices(tris, colour, _mesh.FACADE, uv=uv.reshape(-1, 4), mat=mat.reshape(-1, 4))


# ---------------------------------------------------------------------- trees, poles, parked cars
def _street_furniture(network, layout, rng, road_tree, road_area, footprint_tree, generated) -> list[np.ndarray]:
    """Street trees on sidewalks, lamp posts at the kerb, parked cars in parking bays."""
    edges = np.arange(len(network.edge_u))
    out = []
    # Trees: outer part of sidewalks at least 2 m wide, on ways that have them.
    tree_way = rng.random(len(network.way_id)) < 0.55
    for side in (-1.0, 1.0):
        walk = layout.walk_r if side > 0 else layout.walk_l
        outer = layout.outer_r if side > 0 else layout.outer_l
        e, u = _along(network, edges[(walk >= 2.0) & tree_way[network.edge_way]], rng, 9.0, 15.0)
        v = side * (outer[e] + 0.72 * walk[e])
        x, y, _ = point_on_edge(network, e, u, v)
        ok = _free(x, y, road_tree, footprint_tree, generated, 0.8)
        out.append(_trees(x[ok], y[ok], rng))
    # Lamp posts on the right kerb, arm over the road.
    e, u = _along(network, edges[(layout.walk_r > 0)], rng, 28.0, 36.0)
    x, y, bearing = point_on_edge(network, e, u, layout.outer_r[e] + 0.4)
    ok = _free(x, y, road_tree, footprint_tree, generated, 0.3)
    out.append(_poles(x[ok], y[ok], bearing[ok] - 90.0))
    # Parked cars in parking bays, clear of junctions.
    for side in (-1.0, 1.0):
        park = layout.park_r if side > 0 else layout.park_l
        e, u = _along(network, edges[park > 0], rng, 5.6, 7.0)
        inside = (u > layout.trim0[e] + 7.0) & (u < network.edge_length_m[e] - layout.trim1[e] - 7.0)
        keep = inside & (rng.random(len(e)) < 0.65)
        e, u = e[keep], u[keep]
        bike = layout.bike_r if side > 0 else layout.bike_l
        v = side * (layout.half_width[e] + bike[e] + 0.5 * park[e])
        x, y, bearing = point_on_edge(network, e, u, v)
        hits = road_tree.query(shapely.points(np.column_stack([x, y])), predicate="intersects")
        other = hits[0][hits[1] != e[hits[0]]]
        ok = np.ones(len(x), bool)
        ok[other] = False
        heading = parked_heading_deg(bearing, side, network.way_oneway[network.edge_way[e]]) + rng.normal(0, 2.0, len(x))
        out.append(_cars(x[ok], y[ok], heading[ok], rng))
    return out


def parked_heading_deg(bearing_deg: np.ndarray, side: float, oneway: np.ndarray) -> np.ndarray:
    """Heading of cars parked on ``side`` (+1 right of the node order, -1 left) of edges with ``bearing_deg``.

    They face their side's travel direction (right-hand traffic); on a one-way road both sides face
    the legal direction (``oneway`` +1 along the node order, -1 against it).
    """
    backward = np.where(oneway != 0, oneway < 0, side < 0)
    return np.asarray(bearing_deg, dtype=np.float64) + np.where(backward, 180.0, 0.0)


def _along(network, edges: np.ndarray, rng, gap_min: float, gap_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Points spaced ``gap_min..gap_max`` apart along the given edges: ``(edge, u)`` arrays."""
    if not len(edges):
        return np.zeros(0, np.int64), np.zeros(0)
    length = network.edge_length_m[edges]
    n = np.ceil(length / gap_min).astype(np.int64) + 1
    e = np.repeat(edges, n)
    steps = rng.uniform(gap_min, gap_max, len(e))
    start = np.cumsum(n) - n
    first = np.zeros(len(e), bool)
    first[start] = True
    steps[first] = rng.uniform(0, gap_min, len(start))
    cum = np.cumsum(steps)
    u = cum - np.repeat(cum[start] - steps[start], n)
    keep = u < network.edge_length_m[e] - 1.0
    return e[keep], u[keep]


def _free(x, y, road_tree, footprint_tree, generated, radius) -> np.ndarray:
    """True where a point of this radius touches no road surface and no building."""
    pts = shapely.buffer(shapely.points(np.column_stack([x, y])), radius, quad_segs=1)
    ok = np.ones(len(x), bool)
    ok[road_tree.query(pts, predicate="intersects")[0]] = False
    if len(footprint_tree.geometries):
        ok[footprint_tree.query(pts, predicate="intersects")[0]] = False
    if generated:
        ok[shapely.STRtree([b.polygon for b in generated]).query(pts, predicate="intersects")[0]] = False
    return ok


_CROWN, _TRUNK = _mesh.icosahedron(1.0), _mesh.prism(0.14, 0.0, 1.0, sides=5)


def _trees(x, y, rng) -> np.ndarray:
    n = len(x)
    if not n:
        return np.zeros(0, LIT_BUILD_DTYPE)
    r = rng.uniform(1.6, 2.8, n)
    h = rng.uniform(2.2, 3.4, n)
    crown = _mesh.place(_CROWN, x, y, rng.uniform(0, 360, n), scale=r)
    crown[..., 2] += (h + 0.8 * r)[:, None, None]
    crown[..., 2] = np.maximum(crown[..., 2], (h + 0.1)[:, None, None])
    trunk = _mesh.place(_TRUNK, x, y, np.zeros(n))
    trunk[..., 2] *= (h + r)[:, None, None]
    green = np.clip(np.array([70, 110, 50]) * rng.uniform(0.7, 1.25, (n, 1)) + rng.normal(0, 10, (n, 3)), 0, 255)
    crown_col = np.repeat(green.astype(np.uint8), _CROWN.shape[0], axis=0)
    return np.concatenate([
        _mesh.lit_vertices(crown.reshape(-1, 3, 3), crown_col, _mesh.FOLIAGE),
        _mesh.lit_vertices(trunk.reshape(-1, 3, 3), np.array([92, 74, 58], np.uint8), _mesh.PLAIN),
    ])  # fmt: skip


_POLE = np.concatenate([_mesh.box(-0.07, 0.07, -0.07, 0.07, 0.0, 7.5), _mesh.box(-0.05, 0.05, 0.0, 1.8, 7.3, 7.45)])
_LAMP = _mesh.box(-0.15, 0.15, 1.5, 2.0, 7.15, 7.3, bottom=True)


def _poles(x, y, heading) -> np.ndarray:
    if not len(x):
        return np.zeros(0, LIT_BUILD_DTYPE)
    poles = _mesh.place(_POLE, x, y, heading).reshape(-1, 3, 3)
    lamps = _mesh.place(_LAMP, x, y, heading).reshape(-1, 3, 3)
    return np.concatenate([_mesh.lit_vertices(poles, np.array([80, 84, 88], np.uint8), _mesh.PLAIN),
                           _mesh.lit_vertices(lamps, np.array([230, 225, 200], np.uint8), _mesh.LAMP)])  # fmt: skip


_CAR, _CAR_PART = _mesh.car()


def _cars(x, y, heading, rng) -> np.ndarray:
    n = len(x)
    if not n:
        return np.zeros(0, LIT_BUILD_DTYPE)
    tris = _mesh.place(_CAR, x, y, heading).reshape(-1, 3, 3)
    body = _CARS[rng.integers(len(_CARS), size=n)]
    colour = np.where((_CAR_PART == 0)[None, :, None], body[:, None, :], np.array([20, 20, 22], np.uint8))
    glass = np.tile(_CAR_PART == 1, n)
    out = _mesh.lit_vertices(tris, colour.reshape(-1, 3), _mesh.PLAIN)
    out["mat"][np.repeat(glass, 3), 0] = _mesh.GLASS
    return out


def car_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The car used for parked cars and traffic: triangles ``(n, 3, 3)`` and part codes (0 body, 1 glass, 2 tyres)."""
    return _CAR, _CAR_PART


# ---------------------------------------------------------------------- traffic slots
def _lane_slots(network, layout, rng) -> tuple[np.ndarray, np.ndarray]:
    """A slot every ~12 m along every legal lane: ``(x, y, heading_grid_deg)`` and ``(edge, backward, lane)``."""
    rows = []
    for backward in (False, True):
        lanes = layout.n_bwd if backward else layout.n_fwd
        for lane in range(int(lanes.max(initial=0))):
            edges = np.flatnonzero(lanes > lane)
            e, u = _along(network, edges, rng, 11.0, 13.0)
            keep = (u > layout.trim0[e] + 2.0) & (u < network.edge_length_m[e] - layout.trim1[e] - 2.0)
            e, u = e[keep], u[keep]
            v = layout.lane_centre_v(e, np.full(len(e), backward), np.full(len(e), lane))
            x, y, bearing = point_on_edge(network, e, u, v)
            heading = np.mod(bearing + (180.0 if backward else 0.0), 360.0)
            rows.append((np.column_stack([x, y, heading]), np.column_stack([e, np.full(len(e), int(backward)), np.full(len(e), lane)])))
    if not rows:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]).astype(np.int64)


# ---------------------------------------------------------------------- tiles
@dataclass(frozen=True)
class _Grid:
    x0: float
    y0: float
    size: float
    nx: int
    ny: int

    @classmethod
    def around(cls, network: RoadNetwork, buildings: list[_Building], size: float) -> _Grid:
        xy = network.node_xy
        lo, hi = xy.min(axis=0) - 60.0, xy.max(axis=0) + 60.0
        if buildings:
            bounds = shapely.bounds(np.array([b.polygon for b in buildings]))
            lo = np.minimum(lo, bounds[:, :2].min(axis=0))
            hi = np.maximum(hi, bounds[:, 2:].max(axis=0))
        n = np.maximum(np.ceil((hi - lo) / size), 1).astype(int)
        return cls(float(lo[0]), float(lo[1]), float(size), int(n[0]), int(n[1]))

    def cells(self):
        for ix in range(self.nx):
            for iy in range(self.ny):
                x, y = self.x0 + ix * self.size, self.y0 + iy * self.size
                yield shapely.box(x, y, x + self.size, y + self.size), ix * self.ny + iy

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        ix = np.clip(np.floor((xy[:, 0] - self.x0) / self.size), 0, self.nx - 1).astype(np.int64)
        iy = np.clip(np.floor((xy[:, 1] - self.y0) / self.size), 0, self.ny - 1).astype(np.int64)
        return ix * self.ny + iy

    def bboxes(self, road, road_ranges, lit, lit_ranges) -> np.ndarray:
        """Bounding box of each tile's geometry (its cell where empty)."""
        n = self.nx * self.ny
        ix, iy = np.arange(n) // self.ny, np.arange(n) % self.ny
        box = np.column_stack([self.x0 + ix * self.size, self.y0 + iy * self.size,
                               self.x0 + (ix + 1) * self.size, self.y0 + (iy + 1) * self.size])  # fmt: skip
        for verts, ranges in ((road, road_ranges), (lit, lit_ranges)):
            for _, tile, first, count in ranges:
                p = verts["pos"][first : first + count, :2]
                box[tile, :2] = np.minimum(box[tile, :2], p.min(axis=0))
                box[tile, 2:] = np.maximum(box[tile, 2:], p.max(axis=0))
        return box


def _indexed(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique vertices (in order of first use) and the uint32 index of every original vertex.

    Quads, meshes and triangulations share most corners, and a GL implementation shades each
    distinct index of a draw once (llvmpipe's vertex cache), so this halves the vertex work.
    """
    if not len(vertices):
        return vertices, np.zeros(0, np.uint32)
    raw = np.ascontiguousarray(vertices).view(np.dtype((np.void, vertices.dtype.itemsize)))
    _, first, inverse = np.unique(raw, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse.reshape(-1)].astype(np.uint32)


def _sort_ranges(vertices: np.ndarray, tri_tile: np.ndarray, tri_priority: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort triangles by (priority, tile); ranges ``(R, 4)`` = priority, tile, first vertex, vertex count."""
    order = np.lexsort((tri_tile, tri_priority))
    vertices = vertices.reshape(-1, 3)[order].reshape(-1)
    key = tri_priority[order] * 1_000_000_007 + tri_tile[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    ranges = np.column_stack([tri_priority[order][starts], tri_tile[order][starts], 3 * starts, 3 * counts])
    return vertices, ranges.astype(np.int64)
