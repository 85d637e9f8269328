"""``afford label`` end to end, and its one-line errors on bad input."""

from __future__ import annotations

import re

import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from osm_fixtures import OsmBuilder, view


@pytest.fixture
def osm_file(tmp_path):
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("j", 0, 0), b.node("n", 0, 100), b.node("e", 100, 0)
    b.way(1, ["s", "j", "n"], highway="residential", lanes="2")
    b.way(2, ["j", "e"], highway="residential", oneway="yes", cycleway="lane")
    return b.write(tmp_path / "map.osm")


@pytest.fixture
def views_csv(tmp_path):
    rows = [view("a", 1.5, -20, 0.0, 0.0), view("b", 20, 1, 90.0), view("far", 500, 0, 0.0, 0.0)]
    path = tmp_path / "views.csv"
    frame = pd.DataFrame(rows)
    frame.loc[1, "travel_heading_deg"] = None
    frame.to_csv(path, index=False)
    return path


def test_label_csv(osm_file, views_csv, tmp_path, capsys):
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out)]) == 0
    text = out.read_text().splitlines()
    assert text[0] == ("view_id,status,way_id,offset_m,heading_angle_deg,drivable_heading,intersection_ahead,"
                       "distance_to_intersection_m,num_lanes,wrong_way,bike_lane,reasons")
    assert text[1] == "a,ok,1,1.50,0.00,1,1,20.00,1,0,0,"
    assert text[2].startswith("b,ok,2,1.00,0.00,1,0,,")  # one-way: wrong way known without travel heading
    assert text[2].endswith(",0,1,NL:untagged")
    assert text[3] == "far,no_road,,,,,,,,,,no_road"
    assert (tmp_path / "labels.csv.config.json").is_file()
    printed = capsys.readouterr().out
    assert "no_road" in printed and "num_lanes" in printed


def test_label_parquet_keeps_types(osm_file, views_csv, tmp_path):
    out = tmp_path / "labels.parquet"
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out)]) == 0
    frame = pd.read_parquet(out)
    assert list(frame["view_id"]) == ["a", "b", "far"]
    assert str(frame["num_lanes"].dtype) == "Int8"
    assert frame.loc[0, "distance_to_intersection_m"] == pytest.approx(20.0, abs=0.01)


BAD_VIEWS = {
    "missing_column": ("view_id,lat,lon\na,60,5.95\n", r"views\.csv: missing column\(s\) heading_deg"),
    "text_heading": ("view_id,lat,lon,heading_deg\na,60,5.95,0\nb,60,5.95,north\n", r"views\.csv:3: heading_deg 'north' is not a number"),
    "nan_lat": ("view_id,lat,lon,heading_deg\na,nan,5.95,0\n", r"views\.csv:2: lat is empty or NaN"),
    "out_of_range": ("view_id,lat,lon,heading_deg\na,60,5.95,0\nb,60,195,0\n", r"views\.csv:3: lon 195.0 is out of range"),
    "duplicate": ("view_id,lat,lon,heading_deg\na,60,5.95,0\na,60,5.95,0\n", r"views\.csv:3: view_id 'a' appears more than once"),
    "ragged": ("view_id,lat,lon,heading_deg\na,60,5.95,0,7,8\n", r"views\.csv:2: row has 6 fields, the header has 4"),
    "empty": ("", r"views\.csv: file is empty"),
    "header_twice": ("view_id,lat,lon,lat,heading_deg\na,60,5.95,60,0\n", r"views\.csv: column\(s\) lat appear more than once"),
    "many": ("view_id,lat,lon,heading_deg\na,x,5.95,0\nb,y,5.95,0\n", r"views\.csv:2: lat 'x' is not a number \(1 more problem"),
}


@pytest.mark.parametrize("case", sorted(BAD_VIEWS))
def test_bad_views_exit_2_with_one_line(osm_file, tmp_path, capsys, case):
    text, pattern = BAD_VIEWS[case]
    views = tmp_path / "views.csv"
    views.write_text(text)
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(osm_file), "--views", str(views), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert re.search(pattern, err), err
    assert not out.exists() and not list(tmp_path.glob(".labels.csv*"))


@pytest.mark.parametrize(
    "content,pattern",
    [(None, "no such OSM file"), (b"<osm><node id='1' lat=", "cannot read OSM data"), (b'{"elements": [', "not valid JSON")],
)
def test_bad_maps_exit_2(views_csv, tmp_path, capsys, content, pattern):
    osm = tmp_path / ("map.json" if content and content.startswith(b"{") else "map.osm")
    if content is not None:
        osm.write_bytes(content)
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(osm), "--views", str(views_csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert pattern in err and str(osm) in err and "Traceback" not in err
    assert not out.exists()


def test_a_null_view_id_in_parquet_views_is_a_clear_error(osm_file, tmp_path, capsys):
    views = tmp_path / "views.parquet"
    rows = pd.DataFrame([view("a", 1.5, -20, 0.0), view("b", 20, 1, 90.0)])
    rows["view_id"] = pd.array(["a", None], dtype="string")
    rows.to_parquet(views)
    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(osm_file), "--views", str(views), "--out", str(out)]) == 2
    assert re.search(r"views\.parquet:2: view_id is empty", capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize(
    "out,pattern",
    [
        ("afile/labels.csv", r"labels\.csv: --out cannot be created below .*afile: it is a file"),
        ("adir.csv", r"adir\.csv: --out names a folder"),
        ("labels.txt", r"labels\.txt: unknown table format"),
    ],
)
def test_an_unusable_out_is_refused_before_any_work(osm_file, views_csv, tmp_path, capsys, monkeypatch, out, pattern):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir.csv").mkdir()
    import afford.osm

    def no_map(*args, **kwargs):
        raise AssertionError("read the map before checking --out")

    monkeypatch.setattr(afford.osm.RoadNetwork, "from_file", no_map)
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(tmp_path / out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.search(pattern, err), err


@pytest.mark.parametrize(
    "content,pattern",
    [
        (b"\xff\xfe{}", r"cfg\.json: cannot read label config \('utf-8' codec can't decode"),
        (b"[1, 2]", r"cfg\.json: label config must be a JSON object of thresholds, not list"),
        (b'"match_radius_m"', r"cfg\.json: label config must be a JSON object of thresholds, not str"),
        (b'{"match_radius_m": 5}', r"cfg\.json: unknown label config keys: match_radius_m"),
        (b'{"max_match_m": "10", "max_lanes": 0}',
         r"cfg\.json: bad label config: max_match_m must be a finite number >= 0, got '10'; max_lanes must be"),
        (b'{"drivable_yes_deg": 40}', r"cfg\.json: bad label config: drivable_yes_deg \(40\) must not exceed"),
    ],
)
def test_a_bad_label_config_is_one_line(osm_file, views_csv, tmp_path, capsys, content, pattern):
    config = tmp_path / "cfg.json"
    config.write_bytes(content)
    out = tmp_path / "labels.csv"
    args = ["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out), "--config", str(config)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.search(pattern, err), err
    assert not out.exists()


def test_a_folder_where_a_file_belongs_says_so(osm_file, views_csv, tmp_path, capsys):
    folder = tmp_path / "folder.osm"
    folder.mkdir()
    out = str(tmp_path / "labels.csv")
    assert main(["label", "--osm", str(folder), "--views", str(views_csv), "--out", out]) == 2
    assert re.search(r"folder\.osm: is a folder, not an OSM file", capsys.readouterr().err)
    views = tmp_path / "views.parquet"
    views.mkdir()  # a Parquet dataset folder is not a views table here
    assert main(["label", "--osm", str(osm_file), "--views", str(views), "--out", out]) == 2
    assert re.search(r"views\.parquet: is a folder, not a views table", capsys.readouterr().err)


def test_a_rerun_after_a_kill_mid_write_leaves_no_temporary_file(osm_file, views_csv, tmp_path):
    # SIGKILL while the labels (or their config) were written left .labels.csv.*.tmp beside them for good
    out = tmp_path / "labels.csv"
    for name in (".labels.csv.k1ll3d.tmp", ".labels.csv.config.json.k1ll3d.tmp"):
        (tmp_path / name).write_text("half writ")
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out)]) == 0
    assert not list(tmp_path.glob(".*.tmp")) and out.is_file()


def test_a_kill_between_the_config_and_the_labels_renames_is_detected(osm_file, views_csv, tmp_path, monkeypatch):
    # the CSV and its config are two files: the config (with the CSV's hash) goes into place first,
    # so labels left from an earlier write beside a newer config are refused, not read as its output
    import afford._io as io_mod
    from afford.label.io import read_label_config

    out = tmp_path / "labels.csv"
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out)]) == 0
    config = read_label_config(out)
    assert config["labels_sha256"] and config["osm"] == str(osm_file) and "label" in config
    old = out.read_bytes()
    real = io_mod.os.replace

    def killed_before_the_labels(src, dst):
        if str(dst) == str(out):
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(io_mod.os, "replace", killed_before_the_labels)
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out), "--diagnostics"]) == 1  # interrupted
    monkeypatch.setattr(io_mod.os, "replace", real)
    assert out.read_bytes() == old  # the old labels, beside the new config
    with pytest.raises(InputError, match=r"labels\.csv: does not match labels\.csv\.config\.json"):
        read_label_config(out)
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(out)]) == 0
    assert read_label_config(out) == config  # a rerun mends it
    parquet = tmp_path / "labels.parquet"
    assert main(["label", "--osm", str(osm_file), "--views", str(views_csv), "--out", str(parquet)]) == 0
    assert read_label_config(parquet)["osm"] == str(osm_file)
