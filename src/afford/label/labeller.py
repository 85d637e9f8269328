"""The auto-labeller: seven affordances per view from the road network, vectorized.

Input per view: ``lat``, ``lon``, camera ``heading_deg`` and optionally the
capture vehicle's ``travel_heading_deg`` (true north, clockwise). The rules are
the README's *Label definitions*; every threshold is a field of
:class:`LabelConfig`. All views are labelled at once with numpy and shapely
STRtree queries; per-edge walks to the next junction are precomputed by
:class:`~afford.osm.RoadNetwork`, so no view costs a Python loop.

Angles are compared after rounding to 0.01 deg (see :func:`afford.geo.wrap_deg`)
so that boundary cases ("within 60 includes 60") do not depend on float noise.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
import shapely

from afford._errors import InputError
from afford.geo import angle_between_deg, axis_between_deg, grid_bearing_deg, wrap_deg
from afford.osm import DEAD_END, JUNCTION, RoadNetwork
from afford.osm import tags as osm_tags

LABEL_COLUMNS = (
    "view_id", "status", "way_id", "offset_m", "heading_angle_deg", "drivable_heading",
    "intersection_ahead", "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane", "reasons",
)
DIAGNOSTIC_COLUMNS = (
    "road_direction_deg", "oneway", "level", "junction_walk_m", "junction_bearing_offset_deg",
    "dead_end_ahead_m", "ray_clear", "near_junction", "legal_heading_angle_deg",
)
STATUS_OK, STATUS_NO_ROAD, STATUS_AMBIGUOUS = "ok", "no_road", "ambiguous"
#: :func:`label_views` refuses views where the network's frame stretches distances by more than this
#: share (0.1 %: about 285 km east or west of the frame's centre). A frame centred on a country
#: reads distances 6 % long 2,000 km out, and moves 3 % of the intersection labels there.
MAX_SCALE_ERROR = 1e-3


@dataclass(frozen=True)
class LabelConfig:
    """Every threshold of the label definitions (distances in metres, angles in degrees).

    Attributes
    ----------
    max_match_m
        A view matches the nearest drivable road within this distance, else ``no_road``.
    match_tie_m
        Candidates within this much of the nearest one compete on alignment and level.
    wrong_way_ok_deg, wrong_way_bad_deg
        ``wrong_way`` is 0 within ``ok`` of the reference, 1 beyond ``bad``, unknown between.
    drivable_yes_deg, drivable_no_deg
        ``drivable_heading`` 1 when the legal heading angle is within ``yes``, 0 from ``no``.
    clear_ahead_m
        Length of the ray that must lie on drivable road, and of the dead-end look-ahead.
    clear_margin_m
        A ray point lies on a road within half its width plus this margin.
    lane_width_m, default_width_m
        Road width is ``lanes * lane_width_m``; ``default_width_m`` where ``lanes`` is untagged or unparsable.
    junction_radius_m
        Within this distance of a junction its legal outgoing directions count as drivable.
    intersection_max_m
        ``intersection_ahead`` is 1 for a junction at most this far along the road.
    intersection_search_m
        ``intersection_ahead`` is 0 only when no junction lies within this walk.
    fov_half_deg
        The junction must lie within this angle of the camera heading (half the 100 deg FOV).
    max_lanes
        Lane counts above this report this (the paper's classes are 1, 2, 3).
    unknown_in_junction
        A camera within ``junction_radius_m`` of a junction stands inside the
        intersection: intersection_ahead is unknown (``ID:in_junction``) instead
        of 0, "outside the view", or a distance of ~0 m to the junction's centre.
        False gives the literal walk-only rule.
    off_axis_warn_deg
        Where the travel heading lies more than this far from the matched road's
        axis (either direction), the reasons get ``match:travel_off_axis``: the
        labels stay as defined, but the vehicle is probably not on that road (its
        own street is missing from the drivable OSM, or it is turning inside a
        junction; 2.8 % of the real SF panoramas). In the match, competing roads
        within this of the travel (else camera) heading rank before the others.
    """

    max_match_m: float = 10.0
    match_tie_m: float = 3.0
    wrong_way_ok_deg: float = 60.0
    wrong_way_bad_deg: float = 120.0
    drivable_yes_deg: float = 22.5
    drivable_no_deg: float = 32.5
    clear_ahead_m: float = 15.0
    clear_margin_m: float = 1.0
    lane_width_m: float = 3.0
    default_width_m: float = 6.0
    junction_radius_m: float = 5.0
    intersection_max_m: float = 30.0
    intersection_search_m: float = 100.0
    fov_half_deg: float = 50.0
    max_lanes: int = 3
    unknown_in_junction: bool = True
    off_axis_warn_deg: float = 45.0

    def __post_init__(self) -> None:
        problems: list[str] = []
        for name, field in self.__dataclass_fields__.items():
            value = getattr(self, name)
            if field.type == "bool":
                if not isinstance(value, bool | np.bool_):
                    problems.append(f"{name} must be true or false, got {value!r}")
            elif field.type == "int":
                if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                    problems.append(f"{name} must be an integer >= 1, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float | np.number) or not np.isfinite(value) \
                    or value < 0:
                problems.append(f"{name} must be a finite number >= 0, got {value!r}")
        if not problems:  # the pairs that bound an unknown band must be in order
            for low, high in (("wrong_way_ok_deg", "wrong_way_bad_deg"), ("drivable_yes_deg", "drivable_no_deg"),
                              ("intersection_max_m", "intersection_search_m")):
                if getattr(self, low) > getattr(self, high):
                    problems.append(f"{low} ({getattr(self, low)}) must not exceed {high} ({getattr(self, high)})")
        if problems:
            raise InputError("bad label config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LabelConfig:
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise InputError(f"unknown label config keys: {', '.join(sorted(unknown))}")
        return cls(**values)


def label_views(
    network: RoadNetwork,
    views: pd.DataFrame | Mapping[str, Any],
    config: LabelConfig = LabelConfig(),
    *,
    diagnostics: bool = False,
) -> pd.DataFrame:
    """Label views with the seven affordances.

    Parameters
    ----------
    network
        The drivable roads (:class:`~afford.osm.RoadNetwork`).
    views
        Columns ``lat``, ``lon``, ``heading_deg`` (degrees, true north) and
        optionally ``view_id`` and ``travel_heading_deg`` (NaN where absent).
    config
        Thresholds; see :class:`LabelConfig`.
    diagnostics
        Also return the intermediate quantities (road direction, walk distance
        to the junction, ray test...) that explain each label.

    Returns
    -------
    pandas.DataFrame
        One row per view in input order with :data:`LABEL_COLUMNS`: booleans as
        nullable ``Int8`` 1/0 (``<NA>`` = unknown), distances and angles rounded
        to 0.01, and ``reasons`` saying why a label is unknown (``;``-joined).
    """
    v = _view_arrays(views)
    n = len(v["lat"])
    cfg = config
    x, y = network.frame.to_xy(v["lat"], v["lon"])
    _check_scale(network, v, x)
    conv = network.frame.convergence_at_deg(v["lat"], v["lon"], x, y)
    heading = v["heading_deg"] + conv
    travel = v["travel_heading_deg"] + conv
    has_travel = np.isfinite(travel)
    match_ref = np.where(has_travel, travel, heading)

    seg, t_seg, offset, ambiguous = _match(network, x, y, match_ref, has_travel, cfg)
    matched = seg >= 0
    ok = matched & ~ambiguous
    out = _empty_result(n, v["view_id"], diagnostics)
    out["status"] = np.where(~matched, STATUS_NO_ROAD, np.where(ambiguous, STATUS_AMBIGUOUS, STATUS_OK))
    reasons = _Reasons(n)
    reasons.add(np.arange(n), ~matched, "no_road")
    reasons.add(np.arange(n), ambiguous, "ambiguous_level")
    idx_matched = np.flatnonzero(matched)
    way_m = network.seg_way[seg[idx_matched]]
    out["way_id"][idx_matched] = network.way_id[way_m]
    out["offset_m"][idx_matched] = np.round(offset[idx_matched], 2)

    idx = np.flatnonzero(ok)
    if len(idx):
        _label_matched(network, cfg, idx, seg[idx], t_seg[idx], x, y, heading, travel, has_travel, out, reasons)
    out["reasons"] = reasons.strings()
    return _to_frame(out, diagnostics)


# ---------------------------------------------------------------------- steps
def check_frame_scale(network: RoadNetwork, lat_deg: np.ndarray, lon_deg: np.ndarray, ids: np.ndarray) -> None:
    """Raise :class:`InputError` where the network's frame reads distances at a position (``ids`` names
    them) more than :data:`MAX_SCALE_ERROR` long; :func:`label_views` calls it on its views."""
    lat, lon = np.asarray(lat_deg, np.float64).reshape(-1), np.asarray(lon_deg, np.float64).reshape(-1)
    x, _ = network.frame.to_xy(lat, lon)
    _check_scale(network, {"lat": lat, "lon": lon, "view_id": np.asarray(ids, dtype=object).reshape(-1)}, x)


def _check_scale(network: RoadNetwork, v: dict[str, np.ndarray], x: np.ndarray) -> None:
    """:func:`check_frame_scale` for views whose frame ``x`` is known."""
    i, err = network.frame.worst_scale_error(v["lat"], v["lon"], x)
    if err > MAX_SCALE_ERROR:
        raise InputError(
            f"view {v['view_id'][i]!r} lies {abs(x[i]) / 1000:,.0f} km east or west of the centre of the map's frame "
            f"({network.frame.lat0_deg:.3f}, {network.frame.lon0_deg:.3f}), where the frame reads distances "
            f"{100 * err:.2f} % long (limit {100 * MAX_SCALE_ERROR:g} %): label with "
            "label_views_in_map (afford label does), or read only the map around the views "
            "(RoadNetwork.from_file(..., bbox=...), afford build-dataset --bbox)",
            path=network.source,
        )


def _match(network: RoadNetwork, x: np.ndarray, y: np.ndarray, ref_deg: np.ndarray, has_travel: np.ndarray,
           cfg: LabelConfig):
    """Nearest drivable road within ``max_match_m``; roads within ``match_tie_m`` of it compete on alignment.

    Returns the chosen segment (-1: none), the projection parameter on it, the
    distance, and whether the competing roads lie on different levels.
    """
    n = len(x)
    seg = np.full(n, -1, dtype=np.int64)
    t_out = np.zeros(n)
    offset = np.full(n, np.nan)
    ambiguous = np.zeros(n, dtype=bool)
    pi, si, dist, t = network.segments_near(x, y, cfg.max_match_m)
    if not len(pi):
        return seg, t_out, offset, ambiguous
    starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    best = np.repeat(np.minimum.reduceat(dist, starts), np.diff(np.r_[starts, len(pi)]))
    within = dist <= best + cfg.match_tie_m + 1e-9
    pi, si, dist, t = pi[within], si[within], dist[within], t[within]
    # Candidates compete as roads: each way by its nearest segment. Letting the segments of one
    # curved way compete would pick a farther segment that happens to align with the heading and
    # so bias the heading angle towards zero.
    way = network.seg_way[si]
    order = np.lexsort((si, dist, way, pi))
    pi, si, dist, t, way = pi[order], si[order], dist[order], t[order], way[order]
    first = np.r_[True, (pi[1:] != pi[:-1]) | (way[1:] != way[:-1])]
    pi, si, dist, t = pi[first], si[first], dist[first], t[first]
    seg_bearing = network.seg_bearing_grid_deg[si]
    align = axis_between_deg(ref_deg[pi], seg_bearing)
    # Roads along the travel (else camera) heading, within off_axis_warn_deg, rank first. Among those,
    # with a travel heading, a one-way road that the vehicle would drive against ranks after every
    # road it may drive on: on a dual carriageway the legal side wins over the nearer opposite one,
    # but a car driving a one-way street the wrong way keeps its street, not the cross street at
    # its junction. Among equals the axis alignment decides.
    oneway = network.way_oneway[network.seg_way[si]]
    legal = np.where(oneway < 0, seg_bearing + 180.0, seg_bearing)
    against = has_travel[pi] & (oneway != 0) & (angle_between_deg(ref_deg[pi], legal, decimals=None) > 90.0)
    off_axis = align > cfg.off_axis_warn_deg
    order = np.lexsort((si, dist, np.round(align, 6), against, off_axis, pi))
    pi, si, dist, t = pi[order], si[order], dist[order], t[order]
    starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    views = pi[starts]
    seg[views], t_out[views], offset[views] = si[starts], t[starts], dist[starts]
    # A road on another level competes unless its nearest point is a node it shares with the winner's
    # edge: a bridge and the road it continues meet there at one height (the view is at a bridge end).
    counts = np.diff(np.r_[starts, len(pi)])
    win_edge = np.repeat(network.seg_edge[si[starts]], counts)
    edge = network.seg_edge[si]
    at_u = (t <= 0.0) & (network.edge_seg_offsets[edge] == si)
    at_v = (t >= 1.0) & (network.edge_seg_offsets[edge + 1] - 1 == si)
    node = np.where(at_u, network.edge_u[edge], np.where(at_v, network.edge_v[edge], -1))
    joined = (node >= 0) & ((node == network.edge_u[win_edge]) | (node == network.edge_v[win_edge]))
    lvl = network.way_level[network.seg_way[si]].astype(np.int64)
    other_level = (lvl != np.repeat(lvl[starts], counts)) & ~joined
    ambiguous[views] = np.maximum.reduceat(other_level.astype(np.int8), starts) > 0
    return seg, t_out, offset, ambiguous


def _label_matched(network, cfg, idx, seg, t, x, y, heading_all, travel_all, has_travel_all, out, reasons):
    """Fill every label of the matched, unambiguous views ``idx`` (arrays already restricted)."""
    h = heading_all[idx]
    trav = travel_all[idx]
    has_travel = has_travel_all[idx]
    vx, vy = x[idx], y[idx]
    way = network.seg_way[seg]
    edge = network.seg_edge[seg]
    bearing = network.seg_bearing_grid_deg[seg]
    oneway = network.way_oneway[way]
    px = network.seg_xy0[seg, 0] + t * (network.seg_xy1[seg, 0] - network.seg_xy0[seg, 0])
    py = network.seg_xy0[seg, 1] + t * (network.seg_xy1[seg, 1] - network.seg_xy0[seg, 1])

    # 2. travel direction tau, 3. heading angle
    ref = np.where(has_travel, trav, h)
    along_by_ref = angle_between_deg(ref, bearing, decimals=None) <= 90.0
    tau_forward = np.where(oneway > 0, True, np.where(oneway < 0, False, along_by_ref))
    tau = np.where(tau_forward, bearing, bearing + 180.0)
    heading_angle = wrap_deg(h - tau)
    out["heading_angle_deg"][idx] = heading_angle
    reasons.add(idx, has_travel & (axis_between_deg(trav, bearing) > cfg.off_axis_warn_deg), "match:travel_off_axis")

    # 4. wrong way
    ww_ref = np.where(oneway != 0, tau, trav)
    ww_diff = angle_between_deg(h, ww_ref)
    ww = np.where(ww_diff <= cfg.wrong_way_ok_deg, 0, np.where(ww_diff > cfg.wrong_way_bad_deg, 1, -1))
    ww = np.where(np.isfinite(ww_ref), ww, -1)
    out["wrong_way"][idx] = ww
    reasons.add(idx, ~np.isfinite(ww_ref), "WW:no_travel_heading")
    reasons.add(idx, np.isfinite(ww_ref) & (ww < 0), "WW:oblique")

    # 6. intersection ahead: walk along the road axis direction closest to the camera heading
    walk_forward = angle_between_deg(h, bearing, decimals=None) <= 90.0
    direction = 2 * edge + np.where(walk_forward, 0, 1)
    along = network.seg_s0_m[seg] + t * network.seg_length_m[seg]
    remaining = np.where(walk_forward, network.edge_length_m[edge] - along, along)
    walk_m = np.round(remaining + network.dir_walk_m[direction], 2)
    walk_kind = network.dir_walk_kind[direction]
    walk_node = network.dir_walk_node[direction]
    to_node = network.node_xy[walk_node] - np.column_stack([vx, vy])
    node_bearing = grid_bearing_deg(to_node[:, 0], to_node[:, 1])
    node_offset = np.where(np.hypot(to_node[:, 0], to_node[:, 1]) < 1e-6, 0.0, angle_between_deg(h, node_bearing))
    junction_found = (walk_kind == JUNCTION) & (walk_m <= cfg.intersection_search_m)
    close = junction_found & (walk_m <= cfg.intersection_max_m)
    in_view = node_offset <= cfg.fov_half_deg

    # Junctions within junction_radius_m of the projection point: the camera stands inside an
    # intersection. They widen the legal directions (5.) and make intersection_ahead unknown: the
    # walk would say 0 (the junction is behind) or give a distance of ~0 m to the junction's centre,
    # while the image shows the intersection all around.
    legal_angle = np.abs(heading_angle)
    near_junction = np.zeros(len(idx), dtype=bool)
    pj, nodes = network.junctions_near(px, py, cfg.junction_radius_m)
    if len(pj):  # only junctions of this road: not one under a bridge, or beside it on another level
        pj, nodes = _junctions_of_road(network, pj, nodes, edge[pj], way[pj])
    if len(pj):
        near_junction[pj] = True
        counts = network.node_out_offsets[nodes + 1] - network.node_out_offsets[nodes]
        pair_view = np.repeat(pj, counts)
        pair_dir = network.node_out_dir[_csr_positions(network.node_out_offsets[nodes], counts)]
        usable = network.dir_legal[pair_dir] & (pair_dir // 2 != edge[pair_view])
        diffs = angle_between_deg(h[pair_view[usable]], network.dir_start_bearing_grid_deg[pair_dir[usable]])
        np.minimum.at(legal_angle, pair_view[usable], diffs)

    ia = np.where(junction_found, np.where(close & in_view, 1, -1), 0)
    in_junction = cfg.unknown_in_junction & near_junction
    ia = np.where(in_junction, -1, ia)
    out["intersection_ahead"][idx] = ia
    out["distance_to_intersection_m"][idx] = np.where(ia == 1, walk_m, np.nan)
    reasons.add(idx, in_junction, "ID:in_junction")
    reasons.add(idx, ~in_junction & junction_found & ~close, "ID:beyond_30m")
    reasons.add(idx, ~in_junction & close & ~in_view, "ID:outside_fov")

    # 5. drivable heading: legal direction (above), clear ray, no dead end
    dead_end = (walk_kind == DEAD_END) & (walk_m <= cfg.clear_ahead_m)
    need_ray = (legal_angle < cfg.drivable_no_deg) & (ww != 1) & ~dead_end
    ray_clear = np.zeros(len(idx), dtype=bool)
    if need_ray.any():
        ray_clear[need_ray] = _ray_on_road(network, cfg, vx[need_ray], vy[need_ray], h[need_ray])
    clear = ray_clear & ~dead_end
    dh_zero = (ww == 1) | (legal_angle >= cfg.drivable_no_deg) | ~clear
    dh = np.where(dh_zero, 0, np.where(legal_angle <= cfg.drivable_yes_deg, 1, -1))
    out["drivable_heading"][idx] = dh
    reasons.add(idx, dh < 0, "DH:oblique")

    # 7. lanes in the travel direction, 8. bike lane
    lanes = np.where(tau_forward, network.way_lanes_fwd[way], network.way_lanes_bwd[way]).astype(np.int64)
    out["num_lanes"][idx] = np.where(lanes > 0, np.minimum(lanes, cfg.max_lanes), -1)
    for code, why in osm_tags.LANES_REASON.items():
        reasons.add(idx, lanes == code, f"NL:{why}")
    out["bike_lane"][idx] = network.way_bike_lane[way].astype(np.int64)

    if "road_direction_deg" in out:
        cx = network.frame.convergence_deg(vx, vy)
        out["road_direction_deg"][idx] = np.mod(np.round(np.mod(tau - cx, 360.0), 2), 360.0)  # 359.996 rounds to 0, not 360
        out["oneway"][idx] = oneway
        out["level"][idx] = network.way_level[way]
        out["junction_walk_m"][idx] = np.where(walk_kind == JUNCTION, walk_m, np.nan)
        out["junction_bearing_offset_deg"][idx] = np.where(walk_kind == JUNCTION, node_offset, np.nan)
        out["dead_end_ahead_m"][idx] = np.where(walk_kind == DEAD_END, walk_m, np.nan)
        out["ray_clear"][idx] = np.where(need_ray, ray_clear.astype(np.int64), -1)
        out["near_junction"][idx] = near_junction.astype(np.int64)
        out["legal_heading_angle_deg"][idx] = np.round(legal_angle, 2)


def _ray_on_road(network: RoadNetwork, cfg: LabelConfig, x: np.ndarray, y: np.ndarray, heading_grid_deg: np.ndarray) -> np.ndarray:
    """True where the whole ray of ``clear_ahead_m`` from (x, y) along the heading lies on drivable road.

    A road is the set of points within ``width / 2 + clear_margin_m`` of its
    centreline: a capsule around each segment. Hand-written because no library
    computes, vectorized, whether a segment is covered by a union of capsules:
    each capsule meets the ray in one interval (it is convex), found exactly from
    the two end discs and the middle slab; the ray is on road iff the union of
    its intervals covers [0, L].
    """
    length = cfg.clear_ahead_m
    rad = np.radians(heading_grid_deg)
    dx, dy = np.sin(rad), np.cos(rad)
    width = np.where(network.way_lanes_total > 0, network.way_lanes_total * cfg.lane_width_m, cfg.default_width_m)
    radius_way = width / 2.0 + cfg.clear_margin_m
    rays = shapely.linestrings(np.stack([np.column_stack([x, y]), np.column_stack([x + length * dx, y + length * dy])], axis=1))
    ri, si = network.grown_tree("segments", float(radius_way.max())).query(rays)  # a superset; exact below
    if not len(ri):
        return np.zeros(len(x), dtype=bool)
    r = radius_way[network.seg_way[si]]
    t0, t1 = _capsule_interval(
        x[ri], y[ri], dx[ri], dy[ri], network.seg_xy0[si], network.seg_xy1[si], r, length
    )
    hit = t1 >= t0
    ri, t0, t1 = ri[hit], np.clip(t0[hit], 0.0, length), np.clip(t1[hit], 0.0, length)
    covered = np.zeros(len(x), dtype=bool)
    if not len(ri):
        return covered
    order = np.lexsort((t0, ri))
    ri, t0, t1 = ri[order], t0[order], t1[order]
    span = length + 10.0  # shift each ray's intervals apart so one running maximum serves all rays
    reach = np.maximum.accumulate(t1 + ri * span) - ri * span
    starts = np.r_[True, ri[1:] != ri[:-1]]
    gap = np.zeros(len(ri), dtype=bool)
    gap[1:] = (t0[1:] > reach[:-1] + 1e-6) & ~starts[1:]
    first = np.flatnonzero(starts)
    last = np.r_[first[1:] - 1, len(ri) - 1]
    any_gap = np.add.reduceat(gap.astype(np.int64), first) > 0
    ok = (t0[first] <= 1e-6) & (reach[last] >= length - 1e-6) & ~any_gap
    covered[ri[first]] = ok
    return covered


def _capsule_interval(ox, oy, dx, dy, a, b, r, length):
    """Parameter interval ``[t0, t1]`` where the ray ``o + t d`` lies within ``r`` of segment ``ab``.

    Empty intervals come back with ``t0 > t1``. ``d`` is a unit vector.
    """
    ux, uy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    seg_len = np.hypot(ux, uy)
    safe = np.where(seg_len > 0, seg_len, 1.0)
    ux, uy = ux / safe, uy / safe
    rel_x, rel_y = ox - a[:, 0], oy - a[:, 1]
    # The slab: 0 <= along <= seg_len and |across| <= r, in segment coordinates.
    along0, along_d = rel_x * ux + rel_y * uy, dx * ux + dy * uy
    across0, across_d = -rel_x * uy + rel_y * ux, -dx * uy + dy * ux
    lo, hi = np.full(len(ox), -np.inf), np.full(len(ox), np.inf)
    for p0, rate, bmin, bmax in ((along0, along_d, 0.0, seg_len), (across0, across_d, -r, r)):
        moving = np.abs(rate) > 1e-12
        ta = np.where(moving, (bmin - p0) / np.where(moving, rate, 1.0), -np.inf)
        tb = np.where(moving, (bmax - p0) / np.where(moving, rate, 1.0), np.inf)
        inside = (p0 >= bmin) & (p0 <= bmax)
        lo = np.maximum(lo, np.where(moving, np.minimum(ta, tb), np.where(inside, -np.inf, np.inf)))
        hi = np.minimum(hi, np.where(moving, np.maximum(ta, tb), np.where(inside, np.inf, -np.inf)))
    lo_all = np.where(seg_len > 0, lo, np.inf)  # a zero-length segment has no slab, only its disc
    hi_all = np.where(seg_len > 0, hi, -np.inf)
    for cx, cy in ((a[:, 0], a[:, 1]), (b[:, 0], b[:, 1])):
        wx, wy = ox - cx, oy - cy
        half_b = wx * dx + wy * dy
        disc = half_b * half_b - (wx * wx + wy * wy - r * r)
        root = np.sqrt(np.maximum(disc, 0.0))
        d_lo = np.where(disc >= 0, -half_b - root, np.inf)
        d_hi = np.where(disc >= 0, -half_b + root, -np.inf)
        empty = lo_all > hi_all
        lo_all = np.where(empty, d_lo, np.where(d_lo <= d_hi, np.minimum(lo_all, d_lo), lo_all))
        hi_all = np.where(empty, d_hi, np.where(d_lo <= d_hi, np.maximum(hi_all, d_hi), hi_all))
    t0 = np.maximum(lo_all, 0.0)
    t1 = np.minimum(hi_all, length)
    return t0, t1


# ---------------------------------------------------------------------- plumbing
def _junctions_of_road(
    network: RoadNetwork, pj: np.ndarray, nodes: np.ndarray, edge: np.ndarray, way: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Keep (view, junction) pairs where the junction belongs to the view's road.

    A junction counts if a walk along the matched edge reaches it first (either
    direction), or if one of its roads is on the matched way's level: a junction
    5 m from a bridge's camera in plan, but under it, is not the junction it stands in.
    """
    reached = (nodes == network.dir_walk_node[2 * edge]) | (nodes == network.dir_walk_node[2 * edge + 1])
    counts = network.node_out_offsets[nodes + 1] - network.node_out_offsets[nodes]
    pair = np.repeat(np.arange(len(pj)), counts)
    out_edge = network.node_out_dir[_csr_positions(network.node_out_offsets[nodes], counts)] // 2
    same_level = np.zeros(len(pj), dtype=bool)
    same_level[pair[network.way_level[network.edge_way[out_edge]] == network.way_level[way[pair]]]] = True
    keep = reached | same_level
    return pj[keep], nodes[keep]


def _csr_positions(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Flat positions ``starts[i] + 0..counts[i]-1`` for all ``i``, concatenated."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    group_start = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + (np.arange(total) - group_start)


class _Reasons:
    """Reason codes per view as bits of one integer, joined into strings once at the end."""

    def __init__(self, n: int) -> None:
        self.bits = np.zeros(n, dtype=np.int64)
        self.codes: list[str] = []

    def add(self, idx: np.ndarray, mask: np.ndarray, code: str) -> None:
        if code not in self.codes:
            self.codes.append(code)
        self.bits[idx[mask]] |= np.int64(1) << self.codes.index(code)

    def strings(self) -> np.ndarray:
        uniq, inverse = np.unique(self.bits, return_inverse=True)
        text = np.array(
            [";".join(c for k, c in enumerate(self.codes) if b >> k & 1) for b in uniq.tolist()], dtype=object
        )
        return text[inverse]


def _view_arrays(views: pd.DataFrame | Mapping[str, Any]) -> dict[str, np.ndarray]:
    get = views.__getitem__
    have = set(views.columns) if isinstance(views, pd.DataFrame) else set(views)
    missing = [c for c in ("lat", "lon", "heading_deg") if c not in have]
    if missing:
        raise InputError(f"views lack column(s) {', '.join(missing)}")
    out: dict[str, np.ndarray] = {}
    for col in ("lat", "lon", "heading_deg"):
        out[col] = np.asarray(get(col), dtype=np.float64).reshape(-1)
    n = len(out["lat"])
    if "travel_heading_deg" in have:
        out["travel_heading_deg"] = np.asarray(get("travel_heading_deg"), dtype=np.float64).reshape(-1)
    else:
        out["travel_heading_deg"] = np.full(n, np.nan)
    out["view_id"] = np.asarray(get("view_id"), dtype=object) if "view_id" in have else np.arange(n).astype(object)
    for col in ("lon", "heading_deg", "travel_heading_deg", "view_id"):
        if len(out[col]) != n:
            raise InputError(f"views column {col} has {len(out[col])} values, lat has {n}")
    bad = ~np.isfinite(out["lat"]) | ~np.isfinite(out["lon"]) | ~np.isfinite(out["heading_deg"])
    bad |= (np.abs(out["lat"]) > 90) | (np.abs(out["lon"]) > 180)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"view {out['view_id'][i]!r} (row {i}) has lat {out['lat'][i]}, lon {out['lon'][i]}, "
            f"heading {out['heading_deg'][i]}: coordinates must be finite and in range"
        )
    return out


def _empty_result(n: int, view_id: np.ndarray, diagnostics: bool) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "view_id": view_id,
        "status": np.full(n, STATUS_NO_ROAD, dtype=object),
        "way_id": np.full(n, -1, dtype=np.int64),
        "offset_m": np.full(n, np.nan),
        "heading_angle_deg": np.full(n, np.nan),
        "drivable_heading": np.full(n, -1, dtype=np.int64),
        "intersection_ahead": np.full(n, -1, dtype=np.int64),
        "distance_to_intersection_m": np.full(n, np.nan),
        "num_lanes": np.full(n, -1, dtype=np.int64),
        "wrong_way": np.full(n, -1, dtype=np.int64),
        "bike_lane": np.full(n, -1, dtype=np.int64),
    }
    if diagnostics:
        for col in DIAGNOSTIC_COLUMNS:
            int_like = col in ("oneway", "level", "ray_clear", "near_junction")
            out[col] = np.full(n, -99 if col in ("oneway", "level") else -1, dtype=np.int64) if int_like else np.full(n, np.nan)
    return out


_NULLABLE_INT = ("drivable_heading", "intersection_ahead", "num_lanes", "wrong_way", "bike_lane", "ray_clear", "near_junction")


def _to_frame(out: dict[str, np.ndarray], diagnostics: bool) -> pd.DataFrame:
    cols: dict[str, Any] = {}
    for name in LABEL_COLUMNS + (DIAGNOSTIC_COLUMNS if diagnostics else ()):
        values = out[name]
        if name == "way_id":
            cols[name] = pd.array(np.where(values >= 0, values, 0), dtype="Int64")
            cols[name][values < 0] = pd.NA
        elif name in _NULLABLE_INT:
            arr = pd.array(np.where(values >= 0, values, 0).astype(np.int8), dtype="Int8")
            arr[values < 0] = pd.NA
            cols[name] = arr
        elif name in ("oneway", "level"):
            arr = pd.array(np.where(values != -99, values, 0).astype(np.int16), dtype="Int16")
            arr[values == -99] = pd.NA
            cols[name] = arr
        elif values.dtype == object:
            cols[name] = pd.array(values.astype(str), dtype="string")
        else:
            cols[name] = values
    return pd.DataFrame(cols)


def summarize(labels: pd.DataFrame) -> dict[str, Any]:
    """Counts for a report: views per status, labelled (known) count and classes per affordance, reasons."""
    from afford.label.affordances import AFFORDANCES

    summary: dict[str, Any] = {"views": int(len(labels)), "status": labels["status"].value_counts().to_dict()}
    per: dict[str, Any] = {}
    for aff in AFFORDANCES:
        col = labels[aff.column]
        known = col.notna()
        entry: dict[str, Any] = {"labelled": int(known.sum())}
        if aff.kind in ("binary", "ordinal"):
            entry["classes"] = {int(k): int(v) for k, v in col[known].astype(int).value_counts().sort_index().items()}
        else:
            entry["mean"] = float(col[known].mean()) if known.any() else None
        per[aff.name] = entry
    summary["affordances"] = per
    counter: Counter[str] = Counter()
    for text in labels["reasons"].astype(str):
        if text:
            counter.update(text.split(";"))
    summary["reasons"] = dict(counter.most_common())
    return summary
