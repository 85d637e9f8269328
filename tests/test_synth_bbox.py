"""The renderer on a map wider than one frame: refused whole, rendered for a box out of it (``synth:MAP?bbox=``)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from afford.geo import in_bbox
from afford.synth import SynthSource
from afford.synth.source import parse_source_spec, parse_spec, source_from_spec
from osm_fixtures import OsmBuilder

BOX = (59.99, 5.93, 60.01, 5.97)  # around the T junction at the fixtures' origin (60.0 N, 5.95 E)


@pytest.fixture(scope="module")
def wide_map(tmp_path_factory):
    """A T junction at 60 N 5.95 E, and one residential road 1,500 km east (a continent's map)."""
    b = OsmBuilder()
    b.node("s", 0, -150), b.node("j", 0, 0), b.node("n", 0, 150), b.node("e", 150, 0)
    b.way(1, ["s", "j", "n"], highway="secondary", lanes="2")
    b.way(2, ["j", "e"], highway="residential")
    b.node("f0", 1_500_000, 0), b.node("f1", 1_500_000, 300)
    b.way(3, ["f0", "f1"], highway="residential")
    return b.write(tmp_path_factory.mktemp("synth_bbox") / "wide.osm")


def test_a_map_one_frame_cannot_hold_is_refused_with_the_way_out(wide_map):
    with pytest.raises(InputError, match=r"wide\.osm: one frame stretches this map's distances by [0-9.]+ % .*"
                                         r"synth:MAP\?bbox=S,W,N,E"):
        SynthSource(wide_map, n_panos=4)


def test_a_box_reads_its_roads_only_in_a_frame_centred_on_it(wide_map):
    src = SynthSource(wide_map, n_panos=6, seed=1, bbox=BOX)
    assert sorted(set(src.network.way_id.tolist())) == [1, 2]
    assert src.network.frame.lat0_deg == pytest.approx(60.0) and src.network.frame.lon0_deg == pytest.approx(5.95)
    lat, lon = src.positions()
    assert len(lat) == len(src) == 6 and in_bbox(lat, lon, BOX).all()
    assert [p.lat for p in src] == lat.tolist()
    assert src.describe()["bbox"] == list(BOX)
    tight = (59.999, 5.949, 60.001, 5.951)  # with a network, a box only keeps the cameras inside it
    again = SynthSource(src.network, n_panos=6, seed=1, bbox=tight)
    assert again.network is src.network and in_bbox(again.poses.true_lat, again.poses.true_lon, tight).all()


def test_the_spec_takes_a_bbox(wide_map):
    path, config, bbox = parse_source_spec(f"synth:{wide_map}?n=3&bbox=59.99,5.93,60.01,5.97&seed=2")
    assert path == wide_map and bbox == BOX and config.n_panos == 3 and config.seed == 2
    assert parse_spec(f"synth:{wide_map}?n=3&bbox=59.99,5.93,60.01,5.97") == (path, config.__class__(n_panos=3))
    assert len(source_from_spec(f"synth:{wide_map}?n=3&bbox=59.99,5.93,60.01,5.97")) == 3
    with pytest.raises(InputError, match=r"synth spec .*: bbox '1,2,3' has 3 numbers"):
        parse_source_spec(f"synth:{wide_map}?bbox=1,2,3")
    with pytest.raises(InputError, match="no drivable roads in this map reach into bbox"):
        source_from_spec(f"synth:{wide_map}?bbox=10,10,10.1,10.1")


def test_build_dataset_renders_a_box_out_of_a_continent(wide_map, tmp_path, needs_gl):
    out = tmp_path / "ds"
    spec = f"synth:{wide_map}?n=2&seed=3&size=256x128&weather=clear&bbox=59.99,5.93,60.01,5.97"
    # the map given to label against is the whole continent: build-dataset knows the renders' positions
    # up front, as a local folder's, so it reads the roads around them in a frame centred on them
    assert main(["build-dataset", "--source", spec, "--osm", str(wide_map), "--out", str(out),
                 "--yaw-offsets", "0,180", "--size", "48"]) == 0
    views = pd.read_parquet(out / "views.parquet")
    assert len(views) == 4 and (views["status"] == "ok").all() and set(views["way_id"]) <= {1, 2}
    provenance = json.loads((out / "dataset.json").read_text())["provenance"]
    assert provenance["renderer"]["bbox"] == list(BOX) and provenance["bbox"].startswith("auto")
    assert np.isfinite(views["heading_angle_deg"]).all()


def test_render_sheet_takes_a_bbox(wide_map, tmp_path, capsys, needs_gl):
    out = tmp_path / "sheet.png"
    args = ["render-sheet", "--osm", str(wide_map), "--out", str(out), "--n", "2", "--cols", "2", "--size", "32",
            "--candidates", "20"]
    assert main(args) == 2
    assert "where the cameras stand" in capsys.readouterr().err
    assert main([*args, "--bbox", "59.99,5.93,60.01,5.97"]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert len(meta["views"]) == 2 and all(v["status"] == "ok" for v in meta["views"])
