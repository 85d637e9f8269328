"""The CLI lists its commands and every command answers --help."""

from __future__ import annotations

import pytest
import typer.main

from afford.cli import app, main


def _all_commands(group, prefix=()):
    for name, cmd in sorted(getattr(group, "commands", {}).items()):
        path = (*prefix, name)
        yield path
        yield from _all_commands(cmd, path)


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "demo" in out


@pytest.mark.parametrize("path", list(_all_commands(typer.main.get_command(app))), ids=" ".join)
def test_every_command_has_help(path, capsys):
    assert main([*path, "--help"]) == 0
    assert "Usage" in capsys.readouterr().out


def test_unknown_command_is_a_usage_error(capsys):
    assert main(["no-such-command"]) == 2


def test_ctrl_c_is_one_line_and_exit_code_1(monkeypatch, tmp_path, capsys):
    from afford.osm import RoadNetwork

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(RoadNetwork, "from_file", staticmethod(interrupted))
    assert main(["osm", "info", str(tmp_path / "map.osm")]) == 1  # typer alone would exit 130 without a word
    assert capsys.readouterr().err == "afford: interrupted (rerun the same command to resume)\n"


@pytest.mark.parametrize("base_url", ["127.0.0.1:9", "localhost:9", "ftp://127.0.0.1:9"])
def test_fetch_refuses_a_base_url_without_http_scheme(base_url, tmp_path, capsys):
    assert main(["fetch", "gsv", "--seed", "abc", "--out", str(tmp_path / "o"), "--base-url", base_url]) == 2
    err = capsys.readouterr().err
    assert err.startswith("afford: error: --base-url ") and "http:// or https://" in err and len(err.splitlines()) == 1


def test_fetch_and_build_refuse_an_out_that_is_or_lies_below_a_file(tmp_path, capsys):
    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    assert main(["fetch", "gsv", "--seed", "abc", "--out", str(afile), "--base-url", "http://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert err == f"afford: error: {afile}: exists and is not a folder; a crawl writes a folder here, choose another --out\n"
    (tmp_path / "panos").mkdir()
    (tmp_path / "panoramas.csv").write_text("pano_id,image,lat,lon,heading_deg\n")
    (tmp_path / "map.osm").write_text(
        '<?xml version="1.0"?><osm version="0.6"><node id="1" lat="45.0" lon="7.0"/><node id="2" lat="45.001" lon="7.0"/>'
        '<way id="10"><nd ref="1"/><nd ref="2"/><tag k="highway" v="residential"/></way></osm>'
    )
    code = main(["build-dataset", "--source", str(tmp_path), "--osm", str(tmp_path / "map.osm"), "--out", str(afile)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.splitlines()[-1] == f"afford: error: {afile}: exists and is not a folder; a dataset is a folder, choose another --out"
    assert afile.read_text() == "x"
    below = afile / "ds"  # was a NotADirectoryError traceback from mkdir
    assert main(["build-dataset", "--source", str(tmp_path), "--osm", str(tmp_path / "map.osm"), "--out", str(below)]) == 2
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"afford: error: {below}: cannot be created below {afile}: it is a file, not a folder; choose another --out")


def test_train_refuses_an_out_that_is_or_lies_below_a_file(tmp_path, capsys):
    # A file at --out was a FileExistsError traceback (and below a file a NotADirectoryError), after
    # the dataset had been read.
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "ds", 20, seed=0, size=32)
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out, msg in ((afile, "--out names a file, not a folder"),
                     (afile / "run", f"--out cannot be created below {afile}: it is a file, not a folder")):
        assert main(["train", str(ds), "--out", str(out), "--epochs", "1", "--input-size", "32", "-q"]) == 2
        assert capsys.readouterr().err == f"afford: error: {out}: {msg}\n"
    assert afile.read_text() == "x"


@pytest.mark.parametrize(("option", "value", "msg"), [
    ("--seed", "-1", "seed must be an integer in 0 .. 2**64 - 1 (torch's range), got -1"),
    ("--seed", str(2**64), f"seed must be an integer in 0 .. 2**64 - 1 (torch's range), got {2**64}"),
    ("--checkpoint-minutes", "nan", "checkpoint minutes must be >= 0 (0: off), got nan"),
    ("--checkpoint-minutes", "-1", "checkpoint minutes must be >= 0 (0: off), got -1.0"),
    ("--lr", "inf", "learning rate must be finite and > 0, got inf"),
])
def test_train_refuses_a_seed_checkpoint_interval_or_lr_it_cannot_use(option, value, msg, tmp_path, capsys):
    # --seed -1 was a numpy ValueError traceback (2**64 one from torch.manual_seed); --checkpoint-minutes
    # nan or -1 silently turned mid-epoch checkpoints off; --lr inf trained until the loss was NaN.
    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "ds"), "--out", str(out), option, value]) == 2
    assert capsys.readouterr().err == f"afford: error: {msg}\n"
    assert not out.exists()


def test_show_refuses_an_out_that_is_a_folder_or_lies_below_a_file(tmp_path, capsys):
    # Both were tracebacks (IsADirectoryError from the rename, FileExistsError from mkdir) after every
    # view of the sheet had been read and drawn.
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "ds", 12, seed=0, size=32)
    afile = ds / "views.parquet"
    for out, msg in ((tmp_path, "--out names a folder; give the file to write"),
                     (afile / "sheet.png", f"--out cannot be created below {afile}: it is a file, not a folder"),
                     (tmp_path / "sheet.txt", "--out must name a .png file (the contact sheet is a PNG)")):
        assert main(["show", str(ds), "--n", "4", "--out", str(out)]) == 2
        assert capsys.readouterr().err == f"afford: error: {out}: {msg}\n"
    assert main(["show", str(ds), "--n", "4", "--out", str(tmp_path / "sheet.png")]) == 0
    assert (tmp_path / "sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("seed", [-1, 2**32])
def test_show_refuses_a_seed_pandas_cannot_take(seed, tmp_path, capsys):
    # It was a ValueError traceback from DataFrame.sample ("Seed must be between 0 and 2**32 - 1").
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "ds", 12, seed=0, size=32)
    assert main(["show", str(ds), "--n", "4", "--seed", str(seed)]) == 2
    assert capsys.readouterr().err == f"afford: error: seed must be an integer in 0 .. 2**32 - 1, got {seed}\n"
    assert not (ds / "contact_sheet.png").exists()


def _tiny_osm(tmp_path):
    from osm_fixtures import OsmBuilder

    b = OsmBuilder()
    b.node("s", 0, -120), b.node("j", 0, 0), b.node("n", 0, 120), b.node("e", 120, 0)
    b.way(1, ["s", "j", "n"], highway="secondary", lanes="2")
    b.way(2, ["j", "e"], highway="residential", oneway="yes")
    return b.write(tmp_path / "tiny.osm")


@pytest.mark.parametrize("command", [["study", "gps-noise", "--n", "20", "--sigmas", "0,1"],
                                     ["render-sheet", "--n", "1", "--size", "16", "--candidates", "4"]])
def test_study_and_render_sheet_refuse_an_out_below_a_file_before_the_work(command, tmp_path, capsys):
    # Both were a FileExistsError traceback once the study had run or the views had been rendered
    # (gps-noise also an IsADirectoryError for an --out that is a folder).
    osm = _tiny_osm(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile / "out.png"
    assert main([*command, "--osm", str(osm), "--out", str(out)]) == 2
    assert capsys.readouterr().err == (f"afford: error: {out}: --out cannot be created below {afile}: "
                                       "it is a file, not a folder\n")
    if command[0] == "study":
        assert main([*command, "--osm", str(osm), "--out", str(tmp_path)]) == 2
        assert capsys.readouterr().err == f"afford: error: {tmp_path}: --out names a folder; give the file to write\n"


@pytest.mark.parametrize(("option", "value", "need"), [
    ("--sigmas", "0,nan", "finite and >= 0 and <= 1000"), ("--sigmas", "inf", "finite and >= 0 and <= 1000"),
    ("--sigmas", "0,-1", "finite and >= 0 and <= 1000"), ("--yaw-offsets", "0,nan", "finite"),
])
def test_gps_noise_refuses_sigmas_and_yaws_it_cannot_use(option, value, need, tmp_path, capsys):
    # A NaN or inf sigma (or a NaN yaw) was blamed on the poses ("view 0 (row 0) has lat nan, lon nan,
    # heading nan: coordinates must be finite"); a negative sigma printed a row "sigma -1" with exit 0.
    osm = _tiny_osm(tmp_path)
    assert main(["study", "gps-noise", "--osm", str(osm), "--n", "20", option, value]) == 2
    assert capsys.readouterr().err == f"afford: error: {option} must be {need}, got {value!r}\n"


@pytest.mark.parametrize(("extra", "msg"), [
    (["--train-minutes", "nan", "--panoramas", "2"], "--train-minutes must be a finite number > 0, got nan"),
    (["--train-minutes", "-1", "--panoramas", "2"], "--train-minutes must be a finite number > 0, got -1.0"),
    (["--panoramas", "0"], "--panoramas must be >= 1, got 0"),
])
def test_demo_refuses_a_time_bound_or_panorama_count_before_any_work(extra, msg, tmp_path, capsys):
    # A NaN or negative --train-minutes surfaced only once the dataset was built (minutes of rendering
    # at the default 1,500 panoramas); --panoramas 0 left a dataset folder behind.
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *extra]) == 2
    assert capsys.readouterr().err == f"afford: error: {msg}\n"
    assert not out.exists()


def test_demo_refuses_an_out_that_is_or_lies_below_a_file(tmp_path, capsys):
    # FileExistsError / NotADirectoryError tracebacks from mkdir.
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out, msg in ((afile, "--out names a file, not a folder"),
                     (afile / "demo", f"--out cannot be created below {afile}: it is a file, not a folder")):
        assert main(["demo", "--out", str(out)]) == 2
        assert capsys.readouterr().err == f"afford: error: {out}: {msg}\n"


@pytest.mark.parametrize("near", ["100,2", "nan,2", "10,181"])
def test_fetch_refuses_a_near_point_outside_wgs84_before_creating_the_crawl(near, tmp_path, capsys):
    # It was refused only once the crawl folder recorded it, and the corrected --near was then refused
    # as "this folder holds a different crawl".
    out = tmp_path / "o"
    assert main(["fetch", "gsv", "--near", near, "--out", str(out), "--base-url", "http://127.0.0.1:9"]) == 2
    assert capsys.readouterr().err == (f"afford: error: --near {near!r} is outside WGS84 degrees "
                                       "(lat in [-90, 90], lon in [-180, 180])\n")
    assert not out.exists()


@pytest.mark.parametrize(("content", "why"), [
    (b"x", "Unsupported operand 120"),
    (b"", "EOFError"),
    (b"PK\x03\x04 cut short", "PytorchStreamReader failed reading zip archive: not a ZIP archive"),
])
def test_a_file_that_is_not_a_checkpoint_is_one_short_line(content, why, tmp_path, capsys):
    # torch.load's message filled five lines and advised weights_only=False (arbitrary code) as the fix.
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "ds", 20, seed=0, size=32)
    ckpt = tmp_path / "weights.pt"
    ckpt.write_bytes(content)
    code = main(["train", str(ds), "--out", str(tmp_path / "run"), "--init-from", str(ckpt), "--epochs", "1",
                 "--input-size", "32", "-q"])
    assert code == 2
    assert capsys.readouterr().err == f"afford: error: {ckpt}: not an afford checkpoint ({why})\n"
