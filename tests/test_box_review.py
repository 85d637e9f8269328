"""Edges a review found in boxes across 180, the labels' config, and the renderer on a box (each failed before its fix)."""

from __future__ import annotations

import pandas as pd
import pytest

from afford._errors import InputError
from afford.geo import parse_bbox
from afford.imagery.mapillary import BBox
from osm_fixtures import OsmBuilder

BOX = (59.99, 5.93, 60.01, 5.97)  # around the fixtures' origin (60.0 N, 5.95 E)


# ---------------------------------------------------------------- 38aae64: boxes touching 180


def test_a_box_from_180_to_minus_180_is_empty_and_refused():
    # 180 and -180 are one meridian: W=180, E=-180 is a box 0 degrees wide, as W == E is (refused);
    # check_bbox takes it (W > E, lon_width 0 <= 180), and Overpass / Mapillary are then asked for two
    # zero-width strips and build-dataset reads only ways touching the meridian
    with pytest.raises(InputError):
        parse_bbox("0,180,1,-180")


@pytest.mark.parametrize("text", ["0,179.95,0.05,-180", "0,180,0.05,-179.95"])
def test_mapillary_tiles_of_a_box_ending_on_180_all_have_width(text):
    # a box across 180 whose E is -180 (or W is 180) is cut at 180 into its part east of 180 and a
    # zero-width part -180..-180 (180..180), which is listed as a tile of its own: Mapillary wants
    # minLon < maxLon (BBox.tiles' own docstring), and the request is wasted at best
    box = BBox.parse(text)
    tiles = box.tiles(0.01)
    assert all(t.west < t.east for t in tiles), [t.api_param() for t in tiles if not t.west < t.east]


# ---------------------------------------------------------------- 6005f2c: read_label_config


def _labels(tmp_path, name="labels.csv"):
    from afford.label.io import write_label_table

    df = pd.DataFrame({"view_id": ["a", "b"], "heading_angle_deg": [1.0, 2.0]})
    return write_label_table(df, tmp_path / name, config={"label": {}, "road": {}, "osm": "m.osm"})


def test_read_label_config_a_damaged_config_is_an_input_error_naming_it(tmp_path):
    # read_label_config documents DataNotFoundError / InputError; a config.json that is not a JSON
    # object (cut short, edited by hand) crashes with a raw JSONDecodeError / AttributeError
    from afford.label.io import read_label_config

    out = _labels(tmp_path)
    config = tmp_path / "labels.csv.config.json"
    for text in ('{"label": ', "[1, 2]"):
        config.write_text(text, encoding="utf-8")
        with pytest.raises(InputError, match=r"labels\.csv"):
            read_label_config(out)


def test_read_label_config_a_damaged_parquet_is_an_input_error_naming_it(tmp_path):
    # a .parquet that is not Parquet (cut short by a copy, another file renamed) crashes in pyarrow
    # (ArrowInvalid) instead of an InputError naming the file
    from afford.label.io import read_label_config

    bad = tmp_path / "labels.parquet"
    bad.write_bytes(b"not a parquet file")
    with pytest.raises(InputError, match=r"labels\.parquet"):
        read_label_config(bad)


# ---------------------------------------------------------------- ef2102f: the renderer on a box


def _city_with(b: OsmBuilder) -> OsmBuilder:
    b.node("s", 0, -150), b.node("j", 0, 0), b.node("n", 0, 150), b.node("e", 150, 0)
    b.way(1, ["s", "j", "n"], highway="secondary", lanes="2")
    b.way(2, ["j", "e"], highway="residential")
    return b


def test_a_long_road_through_the_box_does_not_refuse_the_box(tmp_path):
    # a city out of a country extract: one 800 km road (a single OSM way) runs past the city, 400 m
    # north of the junction. bbox= keeps every way reaching into the box whole, so the road's far ends,
    # 400 km east and west of the box's centre, are in the network and the box is refused with
    # "render a city out of it with synth:MAP?bbox=S,W,N,E", the very thing that was done: no way out
    from afford.synth import SynthSource

    b = _city_with(OsmBuilder())
    b.node("lw", -400_000, 400), b.node("lm", 0, 400), b.node("le", 400_000, 400)
    b.way(3, ["lw", "lm", "le"], highway="secondary")
    path = b.write(tmp_path / "country.osm")
    src = SynthSource(path, n_panos=4, seed=0, bbox=BOX)
    assert len(src) == 4


def test_cameras_stay_in_the_box_when_a_road_loops_far_out_of_it(tmp_path):
    # a way from the city 500 km east and back: its graph nodes (ends, junctions) all lie in the city,
    # its shape points 500 km out, where the one frame stretches distances by about 0.3 %. What is
    # drawn there no camera sees: every camera stands in the box, where the frame holds
    from afford.geo import in_bbox
    from afford.label.labeller import MAX_SCALE_ERROR
    from afford.synth import SynthSource

    b = _city_with(OsmBuilder())
    b.node("u0", 150, 300), b.node("u1", 500_000, 300), b.node("u2", 500_000, 600), b.node("u3", 150, 600)
    b.way(3, ["e", "u0", "u1", "u2", "u3"], highway="residential")
    path = b.write(tmp_path / "loop.osm")
    src = SynthSource(path, n_panos=30, seed=0, bbox=BOX)
    net = src.network
    assert in_bbox(src.poses.true_lat, src.poses.true_lon, BOX).all()
    assert net.frame.worst_scale_error(src.poses.true_lat, src.poses.true_lon)[1] <= MAX_SCALE_ERROR
