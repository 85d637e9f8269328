"""Camera poses in legal lanes, and the GPS error model.

A pose is a car in a lane of a legal travel direction of some edge: across the lane it sits at the
lane centre plus a small jitter, and it heads along the lane plus a small jitter. Some poses are
placed just before junctions (3 to 35 m past the stop line region), the rest uniformly by length.
All positions are in the network's :class:`~afford.geo.LocalFrame` (x east, y north, metres) and
lat/lon; headings are degrees clockwise from **true** north (grid headings say so in the name).

GPS model: the labeller sees a position displaced by independent normal errors east and north
(``gps_sigma_m`` each) and a heading displaced by ``gps_sigma_deg``; the image is rendered at the
true pose. Both are kept so label error can be measured against GPS error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from afford.geo import in_bbox
from afford.osm import RoadNetwork
from afford.synth.config import SynthConfig
from afford.synth.layout import RoadLayout

_LATERAL_CLIP_M = 0.6  # a 1.8 m wide car in a 3 m lane has 0.6 m to spare on each side
_JUNCTION_AHEAD_M = (3.0, 35.0)  # "near a junction": this far before its trim radius


@dataclass(frozen=True)
class Poses:
    """``n`` camera poses: the true one (rendered) and the noisy one (labelled), as flat arrays.

    Attributes
    ----------
    x_m, y_m, heading_grid_deg
        True position in frame metres and heading clockwise from grid north.
    true_lat, true_lon, true_heading_deg
        True pose, WGS84 degrees and degrees clockwise from true north in [0, 360).
    lat, lon, heading_deg
        Noisy pose (what a GPS would report; the labeller's input).
    err_east_m, err_north_m, err_heading_deg
        The GPS errors added (noisy minus true; east and north are true-north axes).
    edge, backward, lane
        Edge index, True for travel against its node order, lane (0 = next to the centre line).
    along_m, offset_v_m
        Position in the edge's ``(u, v)`` frame (see :mod:`afford.synth.layout`).
    near_junction
        True for poses placed just before a junction.
    weather
        Weather name per pose.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    heading_grid_deg: np.ndarray
    true_lat: np.ndarray
    true_lon: np.ndarray
    true_heading_deg: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    heading_deg: np.ndarray
    err_east_m: np.ndarray
    err_north_m: np.ndarray
    err_heading_deg: np.ndarray
    edge: np.ndarray
    backward: np.ndarray
    lane: np.ndarray
    along_m: np.ndarray
    offset_v_m: np.ndarray
    near_junction: np.ndarray
    weather: np.ndarray

    def __len__(self) -> int:
        return len(self.x_m)

    def to_frame(self) -> pd.DataFrame:
        """All arrays as a DataFrame, one row per pose."""
        return pd.DataFrame({k: getattr(self, k) for k in self.__dataclass_fields__})


def sample_poses(network: RoadNetwork, layout: RoadLayout, config: SynthConfig, *, n: int | None = None,
                 bbox: tuple[float, float, float, float] | None = None) -> Poses:
    """``n`` (default ``config.n_panos``) poses, deterministic for ``config.seed``.

    ``bbox`` (``south, west, north, east`` degrees; ``west > east`` across 180): every pose stands
    inside it (true position), drawn on the edges with a shape point in it. The ways that reach into a
    box are read whole, so without this the cameras would also stand on a long road's far parts.

    Raises
    ------
    InputError
        If the network (or the box) has no edge long enough to hold a pose outside junctions.
    """
    from afford._errors import InputError

    n = config.n_panos if n is None else n
    rng = np.random.default_rng([config.seed, 0x905E])
    cand = _candidates(network, layout)
    if bbox is not None:
        cand = tuple(a[_edges_in(network, bbox)[cand[0]]] for a in cand)
    if not len(cand[0]):
        where = "" if bbox is None else f" inside bbox {tuple(bbox)}"
        raise InputError(f"no road edge of {network.source or 'this map'}{where} is long enough to place a camera on")
    if bbox is None:
        drawn = _draw(network, layout, config, rng, n, cand)
    else:  # draw until n stand inside the box (rounds of the same stream: deterministic for the seed)
        parts, have = [], 0
        for _ in range(_MAX_ROUNDS):
            part = _draw(network, layout, config, rng, n, cand)
            lat, lon = network.frame.to_latlon(part["x"], part["y"])
            inside = in_bbox(lat, lon, bbox)
            parts.append({k: v[inside] for k, v in part.items()})
            have += int(inside.sum())
            if have >= n:
                break
        else:
            raise InputError(f"the roads of {network.source or 'this map'} inside bbox {tuple(bbox)} hold too little "
                             f"road to place {n} cameras on (in {_MAX_ROUNDS} rounds)")
        drawn = {k: np.concatenate([q[k] for q in parts])[:n] for k in parts[0]}
    x, y, edge, backward, along = drawn["x"], drawn["y"], drawn["edge"], drawn["backward"], drawn["along"]
    lane, offset_v, near, heading_grid = drawn["lane"], drawn["offset_v"], drawn["near"], drawn["heading_grid"]
    weather = drawn["weather"]

    conv = network.frame.convergence_deg(x, y)
    true_heading = np.mod(heading_grid - conv, 360.0)
    true_lat, true_lon = network.frame.to_latlon(x, y)
    err = gps_errors(n, config.seed, sigma_m=config.gps_sigma_m, sigma_deg=config.gps_sigma_deg)
    lat, lon, heading = apply_gps_errors(network, x, y, true_heading, *err)
    return Poses(
        x_m=x, y_m=y, heading_grid_deg=heading_grid, true_lat=true_lat, true_lon=true_lon,
        true_heading_deg=true_heading, lat=lat, lon=lon, heading_deg=heading, err_east_m=err[0],
        err_north_m=err[1], err_heading_deg=err[2], edge=edge, backward=backward, lane=lane,
        along_m=along, offset_v_m=offset_v, near_junction=near, weather=weather,
    )  # fmt: skip


def gps_errors(n: int, seed: int, *, sigma_m: float, sigma_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded GPS errors ``(east_m, north_m, heading_deg)``, each ``(n,)``, normal with the given sigmas.

    The same unit normal draws are scaled by the sigmas, so studies over several sigmas compare the
    same error directions (common random numbers) and sigma 0 gives exactly zero error.
    """
    z = np.random.default_rng([seed, 0x6E55]).standard_normal((3, n))
    return z[0] * sigma_m, z[1] * sigma_m, z[2] * sigma_deg


def apply_gps_errors(
    network: RoadNetwork,
    x_m: np.ndarray,
    y_m: np.ndarray,
    true_heading_deg: np.ndarray,
    err_east_m: np.ndarray,
    err_north_m: np.ndarray,
    err_heading_deg: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy ``(lat, lon, heading_deg)`` of true frame positions and true headings.

    East/north errors are along true north, rotated into the frame's grid by the meridian
    convergence (the frame is conformal with scale 1 at its centre, so metres stay metres).
    """
    conv = np.radians(network.frame.convergence_deg(x_m, y_m))
    # A true-north vector (e, n) has grid components rotated clockwise by the convergence.
    gx = err_east_m * np.cos(conv) + err_north_m * np.sin(conv)
    gy = -err_east_m * np.sin(conv) + err_north_m * np.cos(conv)
    lat, lon = network.frame.to_latlon(np.asarray(x_m) + gx, np.asarray(y_m) + gy)
    return lat, lon, np.mod(np.asarray(true_heading_deg) + err_heading_deg, 360.0)


def point_on_edge(network: RoadNetwork, edge: np.ndarray, along_m: np.ndarray, offset_v_m: np.ndarray):
    """Frame ``(x, y)`` of points at ``(u, v)`` on edges, and the grid bearing of the edge there.

    ``u = along_m`` from the edge's start node, ``v = offset_v_m`` to the right of its node order.
    """
    px, py, bearing, _ = _point_on_edge(network, edge, along_m, offset_v_m)
    return px, py, bearing


def _point_on_edge(network: RoadNetwork, edge: np.ndarray, along_m: np.ndarray, offset_v_m: np.ndarray):
    """:func:`point_on_edge`, and the segment each point was placed from."""
    edge = np.asarray(edge, dtype=np.int64)
    along = np.asarray(along_m, dtype=np.float64)
    first = network.edge_seg_offsets[edge]
    last = network.edge_seg_offsets[edge + 1] - 1
    # Segments are stored edge after edge; a global coordinate with a gap between edges finds them all at once.
    start = np.concatenate([[0.0], np.cumsum(network.edge_length_m + 1.0)])[:-1]
    seg_global = start[network.seg_edge] + network.seg_s0_m
    s = np.clip(np.searchsorted(seg_global, start[edge] + along, side="right") - 1, first, last)
    seg_len = np.where(network.seg_length_m[s] > 0, network.seg_length_m[s], 1.0)
    t = np.clip((along - network.seg_s0_m[s]) / seg_len, 0.0, 1.0)
    a, b = network.seg_xy0[s], network.seg_xy1[s]
    d = (b - a) / seg_len[:, None]
    px = a[:, 0] + t * (b[:, 0] - a[:, 0]) + offset_v_m * d[:, 1]
    py = a[:, 1] + t * (b[:, 1] - a[:, 1]) - offset_v_m * d[:, 0]
    return px, py, network.seg_bearing_grid_deg[s], s


def _nearest_segment_bearing(network: RoadNetwork, edge: np.ndarray, x: np.ndarray, y: np.ndarray,
                             own: np.ndarray, offset_v: np.ndarray) -> np.ndarray:
    """Grid bearing of the segment of each point's edge nearest to it (the labeller's match); its own
    segment ``own`` on a tie. A point lies within ``|offset_v|`` of its own segment, so the search
    radius holds it."""
    pi, si, dist, _ = network.segments_near(x, y, float(np.abs(offset_v).max(initial=0.0)) + 1e-6)
    mine = network.seg_edge[si] == edge[pi]
    pi, si, dist = pi[mine], si[mine], dist[mine] - 1e-9 * (si[mine] == own[pi[mine]])
    order = np.lexsort((dist, pi))
    nearest = si[order][np.r_[True, pi[order][1:] != pi[order][:-1]]]
    return network.seg_bearing_grid_deg[nearest]


_MAX_ROUNDS = 200  # rounds of n poses drawn to place n inside a box


def _edges_in(network: RoadNetwork, bbox: tuple[float, float, float, float]) -> np.ndarray:
    """Boolean per edge: one of its shape points lies in ``bbox``."""
    lat, lon = network.frame.to_latlon(network.seg_xy0[:, 0], network.seg_xy0[:, 1])
    lat1, lon1 = network.frame.to_latlon(network.seg_xy1[:, 0], network.seg_xy1[:, 1])
    seg_in = in_bbox(lat, lon, bbox) | in_bbox(lat1, lon1, bbox)
    counts = np.diff(network.edge_seg_offsets)
    edge_of_seg = np.repeat(np.arange(len(counts)), counts)
    hit = np.zeros(len(counts), dtype=bool)
    hit[edge_of_seg[seg_in]] = True
    return hit


def _draw(network: RoadNetwork, layout: RoadLayout, config: SynthConfig, rng: np.random.Generator, n: int,
          cand: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    """``n`` poses (frame position, edge, direction, lane, heading, weather) from ``rng``, before GPS errors."""
    cand_edge, cand_back, lo, hi = cand
    lanes_c = layout.lanes_of(cand_edge, cand_back)
    length_c = network.edge_length_m[cand_edge]
    # Junction poses: candidates whose travel direction ends at a junction with room before it.
    end_c = np.where(cand_back, network.edge_u[cand_edge], network.edge_v[cand_edge])
    trim_c = np.where(cand_back, layout.trim0[cand_edge], layout.trim1[cand_edge])
    go_lo = trim_c + _JUNCTION_AHEAD_M[0]
    go_hi = np.minimum(trim_c + _JUNCTION_AHEAD_M[1], np.where(cand_back, hi, length_c - lo))
    go_lo = np.maximum(go_lo, np.where(cand_back, lo, length_c - hi))
    junction_ok = (network.node_degree[end_c] >= 3) & (go_hi > go_lo)
    near = rng.random(n) < (config.junction_fraction if junction_ok.any() else 0.0)
    w_uniform = (hi - lo) * lanes_c
    w_junction = np.where(junction_ok, lanes_c, 0.0)
    pick = np.where(
        near,
        rng.choice(len(cand_edge), size=n, p=w_junction / max(w_junction.sum(), 1e-12)) if junction_ok.any() else 0,
        rng.choice(len(cand_edge), size=n, p=w_uniform / w_uniform.sum()),
    )
    if config.bike_lane_fraction > 0:  # oversample roads with bike lanes (rare in most maps)
        bike_c = network.way_bike_lane[network.edge_way[cand_edge]]
        if bike_c.any():
            w_bike = np.where(bike_c, w_uniform, 0.0)
            on_bike = ~near & (rng.random(n) < config.bike_lane_fraction)
            pick = np.where(on_bike, rng.choice(len(cand_edge), size=n, p=w_bike / w_bike.sum()), pick)
    edge, backward = cand_edge[pick], cand_back[pick]
    to_go = rng.uniform(go_lo[pick], np.where(junction_ok[pick], go_hi[pick], go_lo[pick] + 1.0))
    along = np.where(near, np.where(backward, to_go, length_c[pick] - to_go), rng.uniform(lo[pick], hi[pick]))

    lanes = layout.lanes_of(edge, backward)
    lane = np.floor(rng.random(n) * lanes).astype(np.int64)
    jitter = np.clip(rng.normal(0.0, 1.0, n) * config.lateral_jitter_m, -_LATERAL_CLIP_M, _LATERAL_CLIP_M)
    offset_v = layout.lane_centre_v(edge, backward, lane) + jitter
    x, y, _, own = _point_on_edge(network, edge, along, offset_v)
    # a camera off the centre line near a bend stands on the lane of the segment it is nearest to (on
    # the inside of the bend its lane has turned there already): the heading follows that one, as the
    # labeller's match does
    bearing = _nearest_segment_bearing(network, edge, x, y, own, offset_v)
    heading_grid = np.mod(bearing + np.where(backward, 180.0, 0.0) + rng.normal(0.0, 1.0, n) * config.heading_jitter_deg, 360.0)
    weather = np.asarray(config.weather, dtype=object)[rng.integers(0, len(config.weather), n)]
    return {"x": x, "y": y, "edge": edge, "backward": backward, "along": along, "lane": lane, "offset_v": offset_v,
            "near": near, "heading_grid": heading_grid, "weather": weather}


def _candidates(network: RoadNetwork, layout: RoadLayout):
    """Legal (edge, direction) pairs with the ``u`` range a pose may take (outside junction discs)."""
    n_edges = len(network.edge_u)
    edge = np.repeat(np.arange(n_edges), 2)
    backward = np.tile([False, True], n_edges)
    legal = network.dir_legal & (layout.lanes_of(edge, backward) > 0)
    lo = layout.trim0[edge] + 1.5
    hi = network.edge_length_m[edge] - layout.trim1[edge] - 1.5
    keep = legal & (hi - lo >= 1.0)
    return edge[keep], backward[keep], lo[keep], hi[keep]
