"""CLI failures on bad input that broke the one-line / nothing-lost rule: what a review found (each test failed
before its fix and names the command and what went wrong)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
import pytest

from afford.cli import main
from osm_fixtures import OsmBuilder, tee_junction, view

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert lines and lines[-1].startswith("afford: error: "), err
    return lines[-1]


@pytest.fixture
def map_osm(tmp_path):
    b = OsmBuilder()
    tee_junction(b)
    return b.write(tmp_path / "map.osm")


@pytest.fixture
def views_csv(tmp_path):
    path = tmp_path / "views.csv"
    pd.DataFrame([view("a", 1.5, -20, 0.0, 0.0), view("b", 20, 1, 90.0)]).assign(note="mine").to_csv(path, index=False)
    return path




# ------------------------------------------------------------------ outputs written over inputs


def test_label_refuses_an_out_that_is_its_own_views_table(map_osm, views_csv, capsys):
    # `afford label --views V --out V` replaced the views (lat, lon, heading, the user's columns) with the
    # labels, exit 0: the input is gone.
    before = _digest(views_csv)
    code = main(["label", "--osm", str(map_osm), "--views", str(views_csv), "--out", str(views_csv)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(views_csv) in _one_error_line(err)
    assert _digest(views_csv) == before


def test_gps_noise_refuses_an_out_that_is_its_map(map_osm, capsys):
    # `afford study gps-noise --osm M --out M` wrote the CSV table over the map, exit 0 (--out takes any
    # name: a .osm, a .pbf).
    before = _digest(map_osm)
    code = main(["study", "gps-noise", "--osm", str(map_osm), "--n", "10", "--out", str(map_osm)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(map_osm) in _one_error_line(err)
    assert _digest(map_osm) == before


def test_render_sheet_does_not_write_its_labels_over_the_map(tmp_path, capsys):
    # --out city.png writes its labels to city.json: with --osm city.json (an Overpass map) that replaced
    # the map with the sheet's labels, exit 0.
    b = OsmBuilder()
    tee_junction(b)
    city = tmp_path / "city.json"
    city.write_text(json.dumps(b.overpass_json()), encoding="utf-8")
    before = _digest(city)
    code = main(["render-sheet", "--osm", str(city), "--out", str(tmp_path / "city.png"), "--n", "1", "--size", "16",
                 "--candidates", "5"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(city) in _one_error_line(err)
    assert _digest(city) == before
    assert not (tmp_path / "city.png").exists()


def test_export_refuses_to_write_the_onnx_over_the_runs_checkpoint(trained, tmp_path, capsys):
    # `afford export RUN --onnx RUN/best.pt` replaced the checkpoint with the ONNX model, exit 0; every
    # later evaluate / predict / export of RUN then failed with "not an afford checkpoint".
    import shutil

    _, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    best = copy / "best.pt"
    before = _digest(best)
    code = main(["export", str(copy), "--onnx", str(best)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(best) in _one_error_line(err)
    assert _digest(best) == before


def test_fetch_gsv_refuses_a_folder_whose_panoramas_csv_it_did_not_write(tmp_path, capsys):
    # A hand-made (or LocalFolderSource) panorama folder given as --out: the crawl replaced its
    # panoramas.csv with an empty one (header only), exit 0; build-dataset refuses such a folder.
    from test_dataset import make_folder

    folder = make_folder(tmp_path / "mine", n=3)
    sidecar = folder / "panoramas.csv"
    before = _digest(sidecar)
    code = main(["fetch", "gsv", "--seed", "abc", "--out", str(folder), "--base-url", "http://127.0.0.1:9",
                 "--retries", "0", "--rate", "0"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(folder) in _one_error_line(err)
    assert _digest(sidecar) == before


# ------------------------------------------------------------------ unwritable output locations


def _unwritable() -> Path:
    """A folder where nothing can be created even by root (sysfs); skip where that is not so."""
    probe = Path("/sys/afford-review-probe")
    try:
        probe.write_text("x")
    except OSError:
        return Path("/sys")
    probe.unlink()
    pytest.skip("no unwritable folder on this machine")


def _cases(tmp_root: Path, osm: Path, views: Path, ds: Path, run: Path):
    ro = _unwritable()
    return {
        "label": ["label", "--osm", str(osm), "--views", str(views), "--out", str(ro / "labels.csv")],
        "gps-noise": ["study", "gps-noise", "--osm", str(osm), "--n", "10", "--out", str(ro / "noise.csv")],
        "render-sheet": ["render-sheet", "--osm", str(osm), "--out", str(ro / "sheet.png"), "--n", "1", "--size", "16",
                         "--candidates", "5"],
        "show": ["show", str(ds), "--n", "2", "--out", str(ro / "sheet.png")],
        "split": ["split", str(ds), "--into", str(ro / "fold")],
        "train": ["train", str(ds), "--out", str(ro / "run"), "--input-size", "32", "--epochs", "1", "--quiet"],
        "evaluate": ["evaluate", str(run), "--dataset", str(ds), "--out", str(ro / "report"), "--resamples", "1000",
                     "--no-figures"],
        "export": ["export", str(run), "--onnx", str(ro / "model.onnx")],
    }


@pytest.mark.parametrize("command", ["label", "gps-noise", "render-sheet", "show", "split", "train", "evaluate",
                                     "export"])
def test_an_unwritable_output_location_is_one_line_and_exit_2(command, trained, map_osm, views_csv, tmp_path, capsys):
    # An --out in a folder the user may not write (read-only mount, another user's folder) was a raw
    # PermissionError traceback, exit 1, from every command below (label and gps-noise after all their
    # work); only `fetch` turned it into one line.
    ds, run = trained
    args = _cases(tmp_path, map_osm, views_csv, ds, run)[command]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "/sys" in _one_error_line(err)


def test_build_dataset_into_an_unwritable_folder_is_one_line(tmp_path, map_osm, capsys):
    from test_dataset import make_folder

    folder = make_folder(tmp_path / "panos", n=2)
    out = _unwritable() / "ds"
    code = main(["build-dataset", "--source", str(folder), "--osm", str(map_osm), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(out) in _one_error_line(err)


@pytest.mark.parametrize("where", ["a file", "below a file"])
def test_osm_fetch_with_a_cache_dir_that_cannot_be_a_folder_is_one_line(where, tmp_path, capsys):
    # --cache-dir naming a file (or a path below one) was a FileExistsError / NotADirectoryError traceback,
    # raised only after the whole Overpass answer had been downloaded.
    from replay_server import ReplayServer

    b = OsmBuilder()
    tee_junction(b)
    afile = tmp_path / "afile"
    afile.write_text("x")
    cache = afile if where == "a file" else afile / "cache"
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=b.overpass_json())
        code = main(["osm", "fetch", "--bbox", "59.99,5.94,60.01,5.96", "--out", str(tmp_path / "m.json"),
                     "--url", srv.url + "/i", "--retries", "0", "--cache-dir", str(cache)])
    err = capsys.readouterr().err
    assert code == 2, err
    line = _one_error_line(err)
    assert "--cache-dir" in line and str(cache) in line
    assert afile.read_text() == "x"


# ------------------------------------------------------------------ corrupt input accepted, options not named


def test_kitti_heading_refuses_a_nan_in_an_oxts_record(trained, tmp_path, capsys):
    # A NaN yaw in one OXTS record was read as data: exit 0, study.json with "car_turn_deg": NaN (not valid
    # JSON) and the note "the car turns by nan deg". A non-numeric value is refused; a NaN must be too.
    from test_kitti import make_drive

    _, run = trained
    drive = make_drive(tmp_path / "kitti", n=12, bearing_rate_deg_s=6.0)
    record = drive / "oxts" / "data" / "0000000005.txt"
    values = record.read_text().split()
    values[5] = "nan"  # yaw
    record.write_text(" ".join(values) + "\n")
    out = tmp_path / "study"
    code = main(["kitti-heading", str(run), str(drive), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(record) in _one_error_line(err)
    assert not (out / "study.json").exists()


@pytest.mark.parametrize(("option", "value"), [("--heading-per-m", "inf"), ("--sigmas", "1e308")])
def test_gps_noise_names_the_option_that_made_the_poses_non_finite(option, value, map_osm, capsys):
    # Both said "afford: error: view 0 (row 0) has lat ..., heading nan: coordinates must be finite and in
    # range": no option named, and the user gave no views.
    code = main(["study", "gps-noise", "--osm", str(map_osm), "--n", "10", option, value])
    err = capsys.readouterr().err
    assert code == 2, err
    assert option in _one_error_line(err)


def test_show_names_an_unknown_split(trained, capsys):
    # `afford show DS --split tset` said "DS/views.parquet: no views to show": the typo is not named.
    ds, _ = trained
    code = main(["show", str(ds), "--split", "tset", "--n", "2"])
    err = capsys.readouterr().err
    assert code == 2, err
    line = _one_error_line(err)
    assert "--split" in line and "tset" in line


# ------------------------------------------------------------------ a failed first run blocks the fix


def test_fetch_gsv_near_that_finds_nothing_does_not_lock_the_folder_to_that_point(tmp_path, capsys):
    # `--near 7.0,46.0` (lat and lon swapped) finds no panorama: one clear line, exit 2 - but the folder
    # already recorded that --near, so the corrected command was refused as "a different crawl" although
    # nothing had been fetched (the check of --near's range was moved before the crawl for this reason).
    from replay_server import ReplayServer
    from test_streetview import SEARCH, FakeStreetView, grid_bodies

    out = tmp_path / "near"
    bodies = grid_bodies(1, 3)
    with ReplayServer() as srv:
        FakeStreetView(srv, bodies, search_body="[[5]]")  # no panorama here
        base = ["fetch", "gsv", "--out", str(out), "--rate", "0", "--retries", "0", "--base-url", srv.url, "--max", "1"]
        assert main([*base, "--near", "7.0,46.0"]) == 2
        assert "no panorama within" in capsys.readouterr().err
        found = json.dumps([[0], json.loads(bodies["sv01"][len(")]}'\n"):])[1][0]])
        srv.route("POST", SEARCH, body=found.encode(), headers={"Content-Type": "application/json"})
        code = main([*base, "--near", "46.0,7.0001"])
        err = capsys.readouterr().err
    assert code == 0, err
    assert "different crawl" not in err


def test_a_file_where_a_folder_is_wanted_and_a_folder_where_a_map_is_wanted_are_named_so(tmp_path, capsys):
    # they said "dataset folder does not exist", "no such panorama folder" and "no such OSM file"
    afile = tmp_path / "f.txt"
    afile.write_text("x")
    assert main(["train", str(afile), "--out", str(tmp_path / "run")]) == 2
    assert "is a file; a dataset is a folder" in _one_error_line(capsys.readouterr().err)
    assert main(["build-dataset", "--source", str(afile), "--osm", str(afile), "--out", str(tmp_path / "ds")]) == 2
    assert "is a file, not a panorama folder" in _one_error_line(capsys.readouterr().err)
    for command in (["render-sheet", "--out", str(tmp_path / "s.png")], ["study", "gps-noise"]):
        assert main([*command, "--osm", str(tmp_path)]) == 2
        assert f"{tmp_path}: is a folder, not an OSM file" in _one_error_line(capsys.readouterr().err)
