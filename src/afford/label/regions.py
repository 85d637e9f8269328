"""Labelling views anywhere in a map of any extent, a city or a country.

A :class:`~afford.osm.RoadNetwork` measures in one transverse Mercator frame, which reads distances
too long away from its central meridian (``LocalFrame.scale_factor``: 0.05 % at 200 km, 6 % at
2,170 km), so :func:`~afford.label.label_views` refuses views where that exceeds 0.1 %.
:func:`label_views_in_map` labels views against networks of the roads near them instead: one
network when a frame centred on all the views holds them within :data:`TILE_SCALE_ERROR`, else one
per 1 x 1 degree cell of views. Each network holds every way whose bounding box overlaps its
views' box grown by :data:`TILE_MARGIN_M`: 20 times the farthest the labels look along a road
(``intersection_search_m``, 100 m), so no label sees the cut. Each network's frame is centred on
its views. With ``diagnostics``, the walk to the next junction (``junction_walk_m``) and to a dead end
(``dead_end_ahead_m``) are those of the cut network beyond about 2 km: a junction whose other roads
all lie outside the margin reads as a plain bend there. The labels use neither beyond 100 m.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from afford._errors import InputError
from afford.geo import LocalFrame, bbox_around
from afford.label.labeller import (
    STATUS_NO_ROAD,
    LabelConfig,
    _empty_result,
    _Reasons,
    _to_frame,
    _view_arrays,
    label_views,
)
from afford.osm import OsmData, RoadConfig, RoadNetwork

#: Ways within this distance of a network's views belong to it.
TILE_MARGIN_M = 2_000.0
#: One network serves all views while its frame's scale error stays below this at each (0.01 %).
TILE_SCALE_ERROR = 1e-4
#: Otherwise views are grouped in cells of this many degrees of latitude and longitude (at most
#: ~60 km from a cell's centre, a scale error under 5e-5).
TILE_DEG = 1.0
#: Views are labelled this many at a time (a progress bar's step; about 3 s each on one core).
CHUNK_VIEWS = 100_000


def label_views_in_map(
    data: OsmData,
    views: pd.DataFrame | Mapping[str, Any],
    config: LabelConfig = LabelConfig(),
    *,
    road_config: RoadConfig = RoadConfig(),
    diagnostics: bool = False,
    progress: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """:func:`~afford.label.label_views` for views anywhere in ``data``, however wide the map.

    Parameters
    ----------
    data
        Ways read with :func:`afford.osm.read_osm` (with ``bbox=bbox_around(views, TILE_MARGIN_M)``
        a country extract keeps only the roads near the views).
    views, config, diagnostics
        As for :func:`~afford.label.label_views`.
    road_config
        Which ways are drivable.
    progress
        Called with the number of views just labelled, every :data:`CHUNK_VIEWS` views or fewer
        (a progress bar; labels do not depend on the chunks).

    Returns
    -------
    pandas.DataFrame
        The rows :func:`~afford.label.label_views` gives, in input order. Views far from every road
        (a cell with no drivable way) are ``no_road``.

    Raises
    ------
    InputError
        No drivable way lies near any view.
    """
    v = _view_arrays(views)
    n = len(v["lat"])
    if n == 0:
        return _no_road(v["view_id"], diagnostics)
    groups = [np.arange(n)]
    frame = LocalFrame.around(v["lat"], v["lon"])
    k = frame.scale_factor(v["lat"], v["lon"])
    if np.abs(k - 1).max() > TILE_SCALE_ERROR:
        groups = _cell_groups(v["lat"], v["lon"])
    parts: list[pd.DataFrame] = []
    built = 0
    bounds = data.roads.bounds()  # once: each tile then costs one pass over the ways, not their nodes
    for rows in groups:
        sub = {key: col[rows] for key, col in v.items()}
        box = bbox_around(sub["lat"], sub["lon"], TILE_MARGIN_M)
        near = data.roads_within(box, bounds)
        if not any(road_config.is_drivable(t) for t in near.roads.tags):
            parts.append(_no_road(sub["view_id"], diagnostics))
            if progress is not None:
                progress(len(rows))
            continue
        # the frame centred on the views, not on the roads: one long road reaching 350 km away would move it
        network = RoadNetwork.from_osm(near, road_config, frame=LocalFrame.around(sub["lat"], sub["lon"]))
        for start in range(0, len(rows), CHUNK_VIEWS):
            chunk = {key: col[start:start + CHUNK_VIEWS] for key, col in sub.items()}
            parts.append(label_views(network, chunk, config, diagnostics=diagnostics))
            if progress is not None:
                progress(len(chunk["lat"]))
        built += 1
    if not built:
        raise InputError(f"no drivable roads within {TILE_MARGIN_M:,.0f} m of any view "
                         "(highway classes: see RoadConfig)", path=data.path)
    return _in_input_order(parts, groups)


def _cells(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """``(n, 2)`` ``(floor lat, floor lon)`` cell of each position (a pole's or 180's is the cell before it)."""
    lat = np.minimum(np.floor(np.asarray(lat_deg, np.float64) / TILE_DEG), 90 / TILE_DEG - 1)
    lon = np.minimum(np.floor(np.asarray(lon_deg, np.float64) / TILE_DEG), 180 / TILE_DEG - 1)
    return np.column_stack([lat, lon]).astype(np.int64)


def _cell_groups(lat_deg: np.ndarray, lon_deg: np.ndarray) -> list[np.ndarray]:
    """Row indices of the positions in each cell, cells in sorted order."""
    _, cell_of = np.unique(_cells(lat_deg, lon_deg), axis=0, return_inverse=True)
    cell_of = cell_of.reshape(-1)
    order = np.argsort(cell_of, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(cell_of[order])) + 1)


def _in_input_order(parts: list[pd.DataFrame], groups: list[np.ndarray]) -> pd.DataFrame:
    """The label frames of ``groups`` (each group's rows in order; chunks allowed) as one frame in input order."""
    out = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
    if len(groups) > 1:
        out = out.iloc[np.argsort(np.concatenate(groups), kind="stable")].reset_index(drop=True)
    return out


def _no_road(view_id: np.ndarray, diagnostics: bool) -> pd.DataFrame:
    out = _empty_result(len(view_id), view_id, diagnostics)
    out["status"] = np.full(len(view_id), STATUS_NO_ROAD)  # a str array, as label_views makes it (not object)
    reasons = _Reasons(len(view_id))
    reasons.add(np.arange(len(view_id)), np.ones(len(view_id), dtype=bool), "no_road")
    out["reasons"] = reasons.strings()
    return _to_frame(out, diagnostics)


class RegionalNetworks:
    """One network per 1 x 1 degree cell of a map, built when first asked: for panoramas spread wider
    than one frame holds (``afford build-dataset`` over a continent).

    Each cell's network holds the ways whose bounding box overlaps the cell grown by
    :data:`TILE_MARGIN_M`, in a frame centred on the cell (at most ~60 km away: a scale error under
    5e-5). :func:`afford.dataset.builder.build_dataset` takes one in place of a network.

    Parameters
    ----------
    data
        Ways read with :func:`afford.osm.read_osm` (with a ``bbox`` around the panoramas).
    road_config
        Which ways are drivable.
    """

    #: Networks kept at once (least recently used dropped first; one is rebuilt the same when asked again).
    CACHED = 32

    def __init__(self, data: OsmData, road_config: RoadConfig = RoadConfig()) -> None:
        if not any(road_config.is_drivable(t) for t in data.roads.tags):
            raise InputError("no drivable roads in this map near the panoramas (highway classes: see RoadConfig)",
                             path=data.path)
        self.data = data
        self.config = road_config
        self._bounds = data.roads.bounds()
        self._networks: OrderedDict[tuple[int, int], RoadNetwork | None] = OrderedDict()

    @staticmethod
    def cell_of(lat_deg: float, lon_deg: float) -> tuple[int, int]:
        """The ``(floor lat, floor lon)`` of the cell holding a position (a pole's is the cell below it)."""
        lat, lon = _cells(np.atleast_1d(lat_deg), np.atleast_1d(lon_deg))[0]
        return int(lat), int(lon)

    def network_at(self, lat_deg: float, lon_deg: float) -> RoadNetwork | None:
        """The network of the cell holding ``(lat, lon)``; ``None`` where no drivable way reaches it."""
        cell = self.cell_of(lat_deg, lon_deg)
        if cell in self._networks:
            self._networks.move_to_end(cell)
        else:
            lat0, lon0 = cell[0] * TILE_DEG, cell[1] * TILE_DEG
            box = bbox_around([lat0, lat0 + TILE_DEG], [lon0, lon0 + TILE_DEG], TILE_MARGIN_M)
            near = self.data.roads_within(box, self._bounds)
            drivable = any(self.config.is_drivable(t) for t in near.roads.tags)
            frame = LocalFrame(float(np.clip(lat0 + TILE_DEG / 2, -89.9999, 89.9999)), lon0 + TILE_DEG / 2)
            self._networks[cell] = RoadNetwork.from_osm(near, self.config, frame=frame) if drivable else None
            if len(self._networks) > self.CACHED:
                self._networks.popitem(last=False)
        return self._networks[cell]

    def label(self, views: pd.DataFrame, config: LabelConfig = LabelConfig()) -> pd.DataFrame:
        """:func:`~afford.label.label_views` of each view against its cell's network, in input order."""
        v = _view_arrays(views)
        if len(v["lat"]) == 0:
            return _no_road(v["view_id"], False)
        groups = _cell_groups(v["lat"], v["lon"])
        parts = []
        for rows in groups:
            sub = {key: col[rows] for key, col in v.items()}
            network = self.network_at(sub["lat"][0], sub["lon"][0])
            parts.append(label_views(network, sub, config) if network is not None else _no_road(sub["view_id"], False))
        return _in_input_order(parts, groups)
