"""Review s21, documentation accuracy: claims in README.md and docs/*.md checked against the code.

Each test reads the claim from the document itself, so it passes once either the document or the
code is corrected (whichever is wrong), and fails today.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"


def _doc(name: str) -> str:
    return (REPO / name).read_text(encoding="utf-8")


# --------------------------------------------------------------------------- docs/synth.md: gps-noise table


def _synth_gps_table() -> tuple[list[str], list[list[float]]]:
    """The table under "Helsinki, 2000 poses x yaws 0 and 180 (4000 views)" in docs/synth.md."""
    text = _doc("docs/synth.md")
    start = text.index("| sigma m | sigma deg |")
    lines = []
    for line in text[start:].splitlines():
        if not line.startswith("|"):
            break
        lines.append(line)
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = [[float(c) for c in line.strip("|").split("|")] for line in lines[2:]]
    return header, rows


def test_synth_md_gps_noise_table_is_what_the_documented_command_prints(helsinki_pbf: Path) -> None:
    """docs/synth.md:9 gives the command (`afford study gps-noise --osm helsinki --sigmas 0,0.5,1,1.5,3,5
    --n 2000 --yaw-offsets 0,180`) and docs/synth.md:56-62 its table. The study is seeded (seed 0), so
    the command prints one table; today it is not the documented one (e.g. sigma 5: HA err 10.39 deg
    against the documented 9.61, IA 79.4 % against 82.0; sigma 0.5: HA 0.45 against 0.53)."""
    from afford.osm import RoadNetwork
    from afford.synth.study import gps_noise_study

    header, rows = _synth_gps_table()
    assert header[:4] == ["sigma m", "sigma deg", "same way %", "HA err deg"]
    columns = {  # document column -> (study column, scale to the document's unit)
        "same way %": ("same_way", 100.0), "HA err deg": ("heading_angle", 1.0),
        "DH %": ("drivable_heading", 100.0), "IA %": ("intersection_ahead", 100.0),
        "ID err m": ("distance_to_intersection", 1.0), "NL %": ("num_lanes", 100.0),
        "WW %": ("wrong_way", 100.0), "BL %": ("bike_lane", 100.0),
    }
    network = RoadNetwork.from_file(helsinki_pbf)
    table = gps_noise_study(network, sigmas_m=(0.0, 0.5, 1.0, 1.5, 3.0, 5.0), n=2000, seed=0,
                            yaw_offsets_deg=(0.0, 180.0))
    assert int(table["views"].iloc[0]) == 4000  # "(4000 views)"
    wrong = []
    for row in rows:
        got = table[np.isclose(table["sigma_m"], row[0])]
        assert len(got) == 1, f"sigma {row[0]} not in the study's output"
        for name, doc_value in zip(header[2:], row[2:], strict=True):
            col, scale = columns[name]
            value = float(got[col].iloc[0]) * scale
            if abs(value - doc_value) > 0.051:  # the table rounds to 0.1 % / 0.01
                wrong.append(f"sigma {row[0]:g} {name}: docs {doc_value}, command {value:.2f}")
    assert not wrong, "docs/synth.md's gps-noise table is not what its command prints: " + "; ".join(wrong)


# --------------------------------------------------------------------------- scale error at 200 km


def _scale_rows() -> list[tuple[float, str]]:
    """docs/scale.md's "| x | k - 1 |" table: (x km, k - 1 as written, in %)."""
    text = _doc("docs/scale.md")
    start = text.index("| x | k - 1 |")
    out = []
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        x, k = (c.strip() for c in line.strip("|").split("|"))
        out.append((float(x.replace("km", "").replace(",", "")), k.replace("%", "").strip()))
    return out


def _k_minus_1_percent(x_km: float) -> float:
    """Transverse Mercator scale error at easting x from the central meridian, by afford's own frame
    (pyproj underneath; the hand formula x^2 / 2R^2 gives the same to 3 digits: 0.0493 % at 200 km)."""
    from afford.geo import LocalFrame

    frame = LocalFrame(38.0, -98.0)  # the study's US map, its frame centred in Kansas
    lat, lon = frame.to_latlon(np.array([x_km * 1000.0]), np.array([0.0]))
    return (float(frame.scale_factor(lat, lon)[0]) - 1.0) * 100.0


def test_scale_md_k_table_matches_the_frame() -> None:
    """docs/scale.md:120 (and README.md:117, "0.06 % at 200 km") : the stretch at 200 km from the central
    meridian is 0.049 % (x^2 / 2R^2 = 200^2 / (2 * 6371^2); LocalFrame.scale_factor: 0.0492 %), not 0.06 %.
    The same table's 714 km (0.63 %) and 2,170 km (5.9 %) rows are right, and so is the 0.1 % at
    "about 285 km" the docs give for MAX_SCALE_ERROR, which 0.06 % at 200 km contradicts."""
    wrong = []
    for x_km, written in _scale_rows():
        decimals = len(written.split(".")[1]) if "." in written else 0
        actual = round(_k_minus_1_percent(x_km), decimals)
        if actual != float(written):
            wrong.append(f"{x_km:g} km: docs {written} %, frame {_k_minus_1_percent(x_km):.4f} %")
    assert not wrong, "; ".join(wrong)


def test_readme_scale_error_at_200_km() -> None:
    """README.md:117: "reads distances too long away from its central meridian: 0.06 % at 200 km"."""
    m = re.search(r"([0-9.]+) % at 200 km", _doc("README.md"))
    assert m, "README no longer states the scale error at 200 km"
    written = m.group(1)
    decimals = len(written.split(".")[1])
    assert round(_k_minus_1_percent(200.0), decimals) == float(written), (
        f"README says {written} % at 200 km; the frame reads {_k_minus_1_percent(200.0):.4f} %")


# --------------------------------------------------------------------------- docs/renders.png


def test_docs_renders_made_by_the_current_renderer() -> None:
    """docs/synth.md:4-8: docs/renders.png is "made by the command below". Its record docs/renders.json
    says renderer_version 4, but the renderer is version 5 (ccf2ab1: cameras near bends head along
    their nearest segment), so the command now draws other poses' headings than the picture shows."""
    from afford.synth.config import RENDERER_VERSION

    record = json.loads((DOCS / "renders.json").read_text(encoding="utf-8"))
    versions = {s["config"]["renderer_version"] for s in record["sources"]}
    assert versions == {RENDERER_VERSION}, f"docs/renders.json: renderer {sorted(versions)}, code {RENDERER_VERSION}"


# --------------------------------------------------------------------------- docs/evaluate.md: --human


def test_human_answers_error_names_the_right_line(tmp_path: Path) -> None:
    """docs/evaluate.md:184-185: "a bad value is an error naming the file and line". read_human
    computes the line as row index + 2, which pandas' read_csv (blank lines skipped) shifts: the bad
    value below is on line 4 of the file, the error says line 3."""
    from afford._errors import InputError
    from afford.evaluate import read_human

    path = tmp_path / "answers.csv"
    path.write_text("view_id,heading_angle\np0001_00,-12\n\np0001_01,north\n", encoding="utf-8")
    with pytest.raises(InputError) as info:
        read_human(path)
    assert "north" in str(info.value)
    assert f"{path}:4:" in str(info.value), str(info.value)
