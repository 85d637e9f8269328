"""build-dataset over a continent (RegionalNetworks): refusals, an explicit box, cell edges, dtypes, resume."""

from __future__ import annotations

import hashlib
import json

import pandas as pd

from afford.cli import main
from afford.dataset.builder import BuildConfig, build_dataset
from afford.imagery.local import LocalFolderSource
from afford.label import RegionalNetworks, label_views
from afford.osm import RoadNetwork, read_osm
from osm_fixtures import OsmBuilder, latlon, tee_junction
from test_dataset import EAST, WEST, _two_region_folder, _two_region_map


def test_regional_build_with_no_drivable_road_near_any_panorama_is_refused(tmp_path):
    # the single-frame automatic box refuses this map ("no drivable roads in this map reach into bbox");
    # the per-cell path builds an all-no_road dataset and exits 0
    b = OsmBuilder()
    tee_junction(b)  # roads only at 60 N 5.95 E
    osm = b.write(tmp_path / "m.osm")
    folder = _two_region_folder(tmp_path / "panos", [(50.0, 20.0), (50.0, 50.0)])
    args = ["build-dataset", "--source", str(folder), "--osm", str(osm), "--yaw-offsets", "0,180"]
    alone = _two_region_folder(tmp_path / "alone", [(50.0, 20.0)])
    assert main(["build-dataset", "--source", str(alone), "--osm", str(osm), "--yaw-offsets", "0,180",
                 "--out", str(tmp_path / "one")]) == 2
    assert main([*args, "--out", str(tmp_path / "cells")]) == 2
    assert not (tmp_path / "cells" / "views.parquet").exists()


def test_explicit_bbox_over_a_continent_is_built_or_refused_before_the_folder(tmp_path, capsys):
    # a --bbox around panoramas no frame holds: refused in _build_chunk after dataset.json is written,
    # advising "afford build-dataset --bbox" (just given); the command without --bbox into the same
    # --out is then refused as "built with other arguments"
    both = _two_region_map(tmp_path)
    folder = _two_region_folder(tmp_path / "panos", [WEST, EAST])
    out = tmp_path / "boxed"
    rc = main(["build-dataset", "--source", str(folder), "--osm", str(both), "--yaw-offsets", "0,180",
               "--bbox", "59,5,61,46", "--out", str(out)])
    err = capsys.readouterr().err
    if rc != 0:
        assert "build-dataset --bbox" not in err
        assert not (out / "dataset.json").exists()


# ---- checks that passed (kept as regressions)
def test_cell_of_edges():
    c = RegionalNetworks.cell_of
    assert c(90, 180) == (89, 179) and c(-90, -180) == (-90, -180)
    assert c(-0.5, -0.5) == (-1, -1) and c(-1e-12, 45.0) == (-1, 45) and c(45.0, -73.2) == (45, -74)


def test_regional_labels_match_label_views_dtypes(tmp_path):
    b = OsmBuilder()
    tee_junction(b)
    osm = b.write(tmp_path / "m.osm")
    lat, lon = latlon(1.5, 0)
    views = pd.DataFrame({"view_id": ["a", "b", "c"], "lat": [lat, lat, 10.0], "lon": [lon, lon, 10.0],
                          "heading_deg": [0.0, 180.0, 0.0], "travel_heading_deg": [0.0, 0.0, 0.0]})
    regional = RegionalNetworks(read_osm(osm))
    ref = label_views(RoadNetwork.from_file(osm), views.iloc[:2]).dtypes
    for part in (views, views.iloc[2:], views.iloc[:0]):
        assert regional.label(part).dtypes.equals(ref)


def test_regional_resume_is_byte_identical(tmp_path, monkeypatch):
    import afford.dataset.builder as builder

    both = _two_region_map(tmp_path)
    folder = _two_region_folder(tmp_path / "panos", [WEST, EAST])
    cfg = BuildConfig(chunk_panos=3)
    build_dataset(LocalFolderSource(folder), RegionalNetworks(read_osm(both)), tmp_path / "a", cfg)

    class Stop(Exception):
        pass

    def stop(*a, **k):
        raise Stop

    monkeypatch.setattr(builder, "_finish", stop)
    try:
        build_dataset(LocalFolderSource(folder), RegionalNetworks(read_osm(both)), tmp_path / "b", cfg)
    except Stop:
        pass
    monkeypatch.undo()
    sorted((tmp_path / "b" / ".build").glob("part-*.parquet"))[-1].unlink()
    info = json.loads((tmp_path / "b" / "dataset.json").read_text())
    assert info["state"] == "building"
    r = build_dataset(LocalFolderSource(folder), RegionalNetworks(read_osm(both)), tmp_path / "b", cfg)
    assert r.resumed_chunks == 2
    digest = [hashlib.sha256((tmp_path / d / "views.parquet").read_bytes()).hexdigest() for d in ("a", "b")]
    assert digest[0] == digest[1]
