"""``afford render-sheet`` and ``afford study gps-noise`` on a tiny hand-built map."""

from __future__ import annotations

import json

import cv2
import pandas as pd
import pytest

from afford.cli import main
from osm_fixtures import OsmBuilder


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory):
    """A T junction: a two-way road due north with a bike lane, and a one-way side street east."""
    b = OsmBuilder()
    b.node("s", 0, -120), b.node("j", 0, 0), b.node("n", 0, 120), b.node("e", 120, 0)
    b.way(1, ["s", "j", "n"], highway="secondary", lanes="4", cycleway="lane")
    b.way(2, ["j", "e"], highway="residential", oneway="yes")
    return b.write(tmp_path_factory.mktemp("synth_cli") / "tiny.osm")


def test_render_sheet_runs(tiny_map, tmp_path, capsys):
    from afford.synth.render import RendererUnavailableError, create_context

    try:
        create_context().release()
    except RendererUnavailableError as exc:
        pytest.skip(f"no EGL OpenGL context on this machine: {exc}")
    out = tmp_path / "sheet.png"
    code = main(["render-sheet", "--osm", str(tiny_map), "--out", str(out), "--n", "4", "--cols", "2", "--size", "48",
                 "--candidates", "30", "--markings", "both"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 2 * 48 and img.shape[0] > 2 * 48
    meta = json.loads(out.with_suffix(".json").read_text())
    assert len(meta["views"]) == 4 and {s["config"]["markings"] for s in meta["sources"]} == {"eu", "us"}
    assert all(v["status"] == "ok" for v in meta["views"])
    assert any(v["bike_lane"] == 1 for v in meta["views"])  # the sheet looks for the classes worth showing


def test_study_gps_noise_prints_and_writes(tiny_map, tmp_path, capsys):
    out = tmp_path / "study.csv"
    code = main(["study", "gps-noise", "--osm", str(tiny_map), "--sigmas", "0,2", "--n", "200", "--yaw-offsets", "0,180", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "label agreement with the true pose" in printed and "WW %" in printed
    table = pd.read_csv(out)
    assert list(table["sigma_m"]) == [0.0, 2.0] and table.loc[0, "wrong_way"] == 1.0 and table.loc[0, "views"] == 400


def test_bad_inputs_are_one_line_errors(tiny_map, tmp_path, capsys):
    assert main(["study", "gps-noise", "--osm", str(tmp_path / "nope.osm")]) == 2
    assert "no such OSM file" in capsys.readouterr().err
    assert main(["study", "gps-noise", "--osm", str(tiny_map), "--sigmas", "a,b"]) == 2
    assert "--sigmas must be comma-separated numbers" in capsys.readouterr().err
    assert main(["render-sheet", "--osm", str(tiny_map), "--out", str(tmp_path / "x.png"), "--markings", "uk"]) == 2
    assert "--markings must be eu, us, fi or both" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_render_sheet_out_must_be_a_png(tiny_map, tmp_path, capsys):
    # --out sheet.json wrote the PNG there and then the labels' .json over it: the sheet was lost, exit 0.
    code = main(["render-sheet", "--osm", str(tiny_map), "--out", str(tmp_path / "sheet.json"), "--n", "1", "--size", "32",
                 "--candidates", "5"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "the contact sheet is a PNG: name it *.png" in err and "sheet.json" in err
    assert not list(tmp_path.iterdir())


def test_render_sheet_without_a_usable_view_is_one_line(tmp_path, capsys):
    # Every view here is ambiguous (a bridge right over the road): a ValueError traceback, not a one-line error.
    b = OsmBuilder()
    b.node("s", 0, -200), b.node("n", 0, 200), b.node("s2", 1, -200), b.node("n2", 1, 200)
    b.way(1, ["s", "n"], highway="primary")
    b.way(2, ["s2", "n2"], highway="primary", bridge="yes", layer="1")
    osm = b.write(tmp_path / "stacked.osm")
    code = main(["render-sheet", "--osm", str(osm), "--out", str(tmp_path / "s.png"), "--n", "2", "--size", "32", "--candidates", "5"])
    err = capsys.readouterr().err
    assert code == 2 and "no view of" in err and "stacked.osm could be chosen for the sheet" in err
    assert not (tmp_path / "s.png").exists()


def test_sheet_labels_use_the_sheet_field_of_view(tiny_map, tmp_path):
    """A junction is 'ahead' only inside the view rendered: with fov_deg=8 the labels took the default 100 deg."""
    from afford.label import LabelConfig, label_views
    from afford.synth import SynthSource
    from afford.synth.render import RendererUnavailableError, create_context
    from afford.synth.sheet import render_sheet

    try:
        create_context().release()
    except RendererUnavailableError as exc:
        pytest.skip(f"no EGL OpenGL context on this machine: {exc}")
    with SynthSource(tiny_map, n_panos=60, seed=0, weather=("clear",), frontage=False, furniture=False, junction_fraction=0.9) as src:
        chosen = render_sheet([src], tmp_path / "narrow.png", n=6, size=32, fov_deg=8.0)
        p = src.poses
        views = pd.DataFrame({"lat": p.lat[chosen["pose"]], "lon": p.lon[chosen["pose"]], "heading_deg": chosen["heading_deg"],
                              "travel_heading_deg": p.heading_deg[chosen["pose"]]})  # fmt: skip
    ia = label_views(src.network, views, LabelConfig(fov_half_deg=4.0))["intersection_ahead"].astype("Int64").fillna(-1)
    assert chosen["intersection_ahead"].astype("Int64").fillna(-1).tolist() == ia.tolist()
    assert 1 in ia.tolist()
