"""Labelling views spread over a continent: the frame's scale error, tiles, and reading around the views."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from afford.geo import LocalFrame, geodesic_distance_m
from afford.label import label_views, label_views_in_map
from afford.label.labeller import MAX_SCALE_ERROR
from afford.osm import RoadNetwork, read_osm
from osm_fixtures import OsmBuilder, view

#: one T junction each in the west, the middle and the east of a US-wide map (1,860 km either side)
REGIONS = {"west": (37.0, -117.0), "mid": (37.0, -96.0), "east": (37.0, -75.0)}


def _tee(b: OsmBuilder, region: str, first_way: int) -> None:
    b.origin = REGIONS[region]
    s, j, n, e = (b.node(f"{region}-{k}", *xy) for k, xy in {"s": (0, -100), "j": (0, 0), "n": (0, 100),
                                                               "e": (100, 0)}.items())
    b.way(first_way, [s, j, n], highway="residential", lanes="2")
    b.way(first_way + 1, [j, e], highway="residential", oneway="yes", cycleway="lane")


def _views(regions) -> pd.DataFrame:
    rows = []
    for k in range(3):  # interleaved, so the tiles' order is not the input order
        for region in regions:
            origin = REGIONS[region]
            rows += [view(f"{region}-a{k}", 1.5, -20 - 5 * k, 0.0, 0.0, origin=origin),
                     view(f"{region}-b{k}", 20 + 10 * k, 1, 90.0, origin=origin),
                     view(f"{region}-c{k}", 0.5, 30 + k, 180.0, 180.0, origin=origin)]
    return pd.DataFrame(rows)


@pytest.fixture
def wide_map(tmp_path):
    b = OsmBuilder()
    for i, region in enumerate(REGIONS):
        _tee(b, region, 10 * (i + 1))
    return b.write(tmp_path / "us.osm")


def _region_map(tmp_path, region: str):
    b = OsmBuilder()
    _tee(b, region, 10 * (list(REGIONS).index(region) + 1))
    return b.write(tmp_path / f"{region}.osm")


def test_the_frame_scale_factor_is_the_ratio_of_frame_to_true_distance():
    frame = LocalFrame(37.0, -96.0)
    lat, lon = np.array([37.0, 37.0, 45.0]), np.array([-96.0, -75.0, -120.0])
    dlat = 1e-4  # ~11 m north of each point
    x0, y0 = frame.to_xy(lat, lon)
    x1, y1 = frame.to_xy(lat + dlat, lon)
    ratio = np.hypot(x1 - x0, y1 - y0) / geodesic_distance_m(lat, lon, lat + dlat, lon)
    np.testing.assert_allclose(frame.scale_factor(lat, lon), ratio, rtol=1e-7)
    assert frame.scale_factor(37.0, -96.0) == pytest.approx(1.0)
    assert frame.scale_factor(37.0, -75.0) == pytest.approx(1.0435, abs=1e-3)  # 1,870 km out: 4 % long


def test_label_views_refuses_views_where_the_frame_stretches_distances(wide_map):
    network = RoadNetwork.from_file(wide_map)
    views = _views(["east", "mid"])
    with pytest.raises(InputError, match=r"'east-\w+' lies 1,8\d\d km east or west .* 4\.\d\d % long \(limit 0\.1 %\)"):
        label_views(network, views)
    label_views(network, _views(["mid"]))  # where the frame is true, it labels
    assert MAX_SCALE_ERROR == 1e-3


def test_views_across_a_continent_are_labelled_as_in_their_own_region(wide_map, tmp_path):
    views = _views(list(REGIONS))
    got = label_views_in_map(read_osm(wide_map), views, diagnostics=True)
    assert got["view_id"].tolist() == views["view_id"].tolist()  # input order
    for region in REGIONS:
        mine = views["view_id"].str.startswith(region)
        alone = label_views(RoadNetwork.from_file(_region_map(tmp_path, region)), views[mine], diagnostics=True)
        pd.testing.assert_frame_equal(got[mine.to_numpy()].reset_index(drop=True), alone)
    a0 = got.set_index("view_id").loc["east-a0"]
    assert a0["status"] == "ok" and a0["distance_to_intersection_m"] == pytest.approx(20.0, abs=0.011)


def test_one_network_serves_views_that_fit_one_frame(wide_map, tmp_path):
    views = _views(["east"])
    got = label_views_in_map(read_osm(wide_map), views)
    pd.testing.assert_frame_equal(got, label_views(RoadNetwork.from_file(_region_map(tmp_path, "east")), views))


def test_views_far_from_every_road(wide_map):
    views = _views(["mid"])
    lost = pd.DataFrame([view("lost", 0, 0, 0.0, origin=(50.0, 10.0))])
    got = label_views_in_map(read_osm(wide_map), pd.concat([views, lost], ignore_index=True))
    assert got["status"].iloc[-1] == "no_road" and got["reasons"].iloc[-1] == "no_road"
    assert (got["status"].iloc[:-1] == "ok").sum() > 0
    with pytest.raises(InputError, match="no drivable roads within 2,000 m of any view"):
        label_views_in_map(read_osm(wide_map), lost)
    empty = label_views_in_map(read_osm(wide_map), views.iloc[:0])
    assert len(empty) == 0 and list(empty.columns) == list(got.columns)


def test_afford_label_labels_a_continent_wide_map(wide_map, tmp_path, capsys):
    views = _views(list(REGIONS))
    views_csv = tmp_path / "views.csv"
    views.to_csv(views_csv, index=False)
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(wide_map), "--views", str(views_csv), "--out", str(out)]) == 0
    got = pd.read_csv(out).set_index("view_id")
    for region in REGIONS:  # the same labels in each region: the frame is true wherever views are
        assert got.loc[f"{region}-a0", "distance_to_intersection_m"] == 20.0
        assert got.loc[f"{region}-a0"].drop("way_id").equals(got.loc["mid-a0"].drop("way_id"))


def test_osm_info_says_how_far_one_frame_stretches_the_map(wide_map, tmp_path, capsys):
    assert main(["osm", "info", str(wide_map)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "frame centre (lat, lon) │ 37.0000, -95.9" in out
    assert re.search(r"one frame stretches this map's distances by up to 4\.\d\d %", out) and "takes --bbox" in out
    assert main(["osm", "info", str(_region_map(tmp_path, "east"))]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "stretch at the widest node, % │ 0.0000" in out and "one frame stretches" not in out


def test_a_road_whose_nodes_lie_far_outside_the_box_still_labels_its_views(tmp_path):
    b = OsmBuilder()  # a straight rural road, nodes 12 km apart, and a view halfway between them
    b.node("a", 0, -6000), b.node("z", 0, 6000)
    b.way(1, ["a", "z"], highway="tertiary")
    path = b.write(tmp_path / "rural.osm")
    views = pd.DataFrame([view("v", 1.0, 0.0, 0.0, 0.0)])
    views_csv = tmp_path / "views.csv"
    views.to_csv(views_csv, index=False)
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(path), "--views", str(views_csv), "--out", str(out)]) == 0
    assert pd.read_csv(out)["status"].tolist() == ["ok"]  # neither node lies within 2 km of the view
    pd.testing.assert_frame_equal(label_views_in_map(read_osm(path), views), label_views(RoadNetwork.from_file(path), views))


def test_labels_do_not_depend_on_the_chunks_they_are_labelled_in(wide_map, monkeypatch):
    import afford.label.regions as regions

    views = _views(list(REGIONS))
    whole = label_views_in_map(read_osm(wide_map), views, diagnostics=True)
    monkeypatch.setattr(regions, "CHUNK_VIEWS", 2)
    steps: list[int] = []
    chunked = label_views_in_map(read_osm(wide_map), views, diagnostics=True, progress=steps.append)
    pd.testing.assert_frame_equal(chunked, whole)
    assert sum(steps) == len(views) and max(steps) == 2 and len(steps) == 3 * 5  # 3 regions x 9 views in 2s
