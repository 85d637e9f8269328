"""Dataset building, splitting and contact sheets on generated panoramas over a hand-built map."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.cli import main
from afford.dataset.builder import BuildConfig, build_dataset, open_source, yaw_offsets
from afford.dataset.show import write_contact_sheet
from afford.dataset.split import (
    SplitConfig,
    assign_splits,
    assign_splits_like,
    split_dataset,
    split_dataset_like,
)
from afford.imagery.local import LocalFolderSource
from afford.osm import RoadNetwork, read_osm
from osm_fixtures import OsmBuilder, latlon, tee_junction


def _pano_image(seed: int, w: int = 256) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((w // 2, w, 3), np.uint8)
    img[: w // 4] = (150, 190, 240)  # sky
    img[w // 4 :] = (90, 90, 90)  # road
    img += rng.integers(0, 30, img.shape, dtype=np.uint8)
    return img


def make_folder(root: Path, n: int = 10, *, extra_rows: list[str] | None = None) -> Path:
    """A sidecar folder of ``n`` panoramas along a due-north road, car heading north."""
    (root / "panos").mkdir(parents=True)
    lines = ["pano_id,image,lat,lon,heading_deg,capture_date,links"]
    for i in range(n):
        lat, lon = latlon(1.5, -60 + 12 * i)
        cv2.imwrite(str(root / "panos" / f"p{i:02d}.jpg"), cv2.cvtColor(_pano_image(i), cv2.COLOR_RGB2BGR))
        lines.append(f"p{i:02d},panos/p{i:02d}.jpg,{lat:.9f},{lon:.9f},0.0,2020-05,")
    lines += extra_rows or []
    (root / "panoramas.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture
def world(tmp_path):
    b = OsmBuilder()
    tee_junction(b)
    osm = b.write(tmp_path / "map.osm")
    folder = make_folder(tmp_path / "panos")
    return RoadNetwork.from_file(osm), folder, osm


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_build_writes_views_and_labels(world, tmp_path):
    net, folder, _ = world
    out = tmp_path / "ds"
    result = build_dataset(LocalFolderSource(folder), net, out, BuildConfig(chunk_panos=4))
    assert result.panoramas == 10 and result.views == 60 and not result.skipped
    views = pd.read_parquet(out / "views.parquet")
    assert len(views) == 60 and views["view_id"].is_unique
    assert all((out / p).is_file() for p in views["image"])
    img = cv2.imread(str(out / views["image"][0]))
    assert img.shape == (227, 227, 3)
    first = views[views["view_id"] == "p05_00"].iloc[0]  # straight ahead, 1.5 m east of the road
    assert first.status == "ok" and first.heading_angle_deg == 0.0 and first.yaw_offset_deg == 0.0
    assert first.travel_heading_deg == 0.0 and first.source == "local" and first.pano_id == "p05"
    back = views[views["view_id"] == "p05_01"].iloc[0]  # the default sampler's backward view
    assert abs(back.yaw_offset_deg) >= 160 and back.wrong_way == 1
    assert set(views["drivable_heading"].dropna()) == {0, 1}
    assert set(views["wrong_way"].dropna()) == {0, 1}
    assert str(views["num_lanes"].dtype) == "Int8"
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["state"] == "complete" and meta["counts"]["views"] == 60
    assert not (out / ".build").exists()


def test_yaw_sampler_is_seeded_per_panorama(world):
    net, folder, _ = world
    src = LocalFolderSource(folder)
    a = yaw_offsets(src["p03"], net, BuildConfig(seed=1))
    assert np.array_equal(a, yaw_offsets(src["p03"], net, BuildConfig(seed=1)))
    assert not np.array_equal(a, yaw_offsets(src["p03"], net, BuildConfig(seed=2)))
    assert a[0] == 0 and abs(a[1]) >= 160 and (np.abs(a[3:]) <= 60).all()
    # Slot 2 looks at the junction 24 m ahead of p03 (at -24 m north).
    assert abs(a[2] - (-3.58)) < 0.1  # atan(-1.5 / 24)
    fixed = yaw_offsets(src["p03"], net, BuildConfig(yaw_offsets_deg=(0.0, 200.0)))
    assert fixed.tolist() == [0.0, -160.0]


def _interrupt_after(n_chunks: int):
    """A build progress callback that raises KeyboardInterrupt (as Ctrl-C) after ``n_chunks`` chunks."""
    calls = []

    def interrupt(done, total):
        calls.append(done)
        if len(calls) == n_chunks:
            raise KeyboardInterrupt

    return interrupt


def test_rebuild_is_byte_identical_and_resume_loses_nothing(world, tmp_path):
    net, folder, _ = world
    cfg = BuildConfig(chunk_panos=3)
    build_dataset(LocalFolderSource(folder), net, tmp_path / "a", cfg)

    with pytest.raises(KeyboardInterrupt):
        build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg, progress=_interrupt_after(2))
    assert not (tmp_path / "b" / "views.parquet").exists()
    again = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    assert again.resumed_chunks == 2
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    done = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    assert done.already_complete and done.views == 60 and done.source_changed == ""
    # A complete build is not redone in place: a source that gained a panorama is said, not silently ignored.
    cv2.imwrite(str(folder / "panos" / "p99.jpg"), cv2.cvtColor(_pano_image(99), cv2.COLOR_RGB2BGR))
    lat, lon = latlon(1.5, 66)
    with open(folder / "panoramas.csv", "a") as f:
        f.write(f"p99,panos/p99.jpg,{lat:.9f},{lon:.9f},0.0,2020-05,\n")
    done = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    assert done.already_complete and done.views == 60
    assert "complete with 10 panoramas, the source now has 11" in done.source_changed


def test_resume_after_the_source_changed_rebuilds_the_shifted_chunks(world, tmp_path):
    # The folder gains a panorama that sorts first while the build is interrupted: every chunk after
    # it shifts, so resuming by chunk number alone duplicated one panorama and lost another.
    net, folder, _ = world
    cfg = BuildConfig(chunk_panos=3)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg, progress=_interrupt_after(2))
    cv2.imwrite(str(folder / "panos" / "p00a.jpg"), cv2.cvtColor(_pano_image(99), cv2.COLOR_RGB2BGR))
    lat, lon = latlon(1.5, -66)
    with open(folder / "panoramas.csv", "a") as f:
        f.write(f"p00a,panos/p00a.jpg,{lat:.9f},{lon:.9f},0.0,2020-05,\n")
    again = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    views = pd.read_parquet(tmp_path / "b" / "views.parquet")
    assert views["view_id"].is_unique and views["pano_id"].nunique() == 11 and again.panoramas == 11
    fresh = build_dataset(LocalFolderSource(folder), net, tmp_path / "c", cfg)
    assert fresh.views == again.views
    assert _digest(tmp_path / "b") == _digest(tmp_path / "c")


def test_other_arguments_are_refused(world, tmp_path):
    net, folder, _ = world
    build_dataset(LocalFolderSource(folder), net, tmp_path / "a", BuildConfig(views_per_pano=2))
    with pytest.raises(InputError, match="built with other arguments"):
        build_dataset(LocalFolderSource(folder), net, tmp_path / "a", BuildConfig(views_per_pano=3))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not an afford dataset"):
        build_dataset(LocalFolderSource(folder), net, tmp_path / "junk", BuildConfig())


def test_bad_panoramas_are_skipped_with_reasons(world, tmp_path):
    net, _, _ = world
    root = tmp_path / "bad"
    lat, lon = latlon(1.5, 0)
    rows = [
        f"trunc,panos/trunc.jpg,{lat},{lon},0,,",
        f"wide,panos/wide.jpg,{lat},{lon},0,,",
        f"black,panos/black.jpg,{lat},{lon},0,,",
        f"../x,panos/p00.jpg,{lat},{lon},0,,",
    ]
    make_folder(root, n=2, extra_rows=rows)
    good = (root / "panos" / "p00.jpg").read_bytes()
    (root / "panos" / "trunc.jpg").write_bytes(good[: len(good) // 2])
    cv2.imwrite(str(root / "panos" / "wide.jpg"), np.zeros((100, 300, 3), np.uint8) + 100)
    cv2.imwrite(str(root / "panos" / "black.jpg"), np.zeros((128, 256, 3), np.uint8))
    out = tmp_path / "ds"
    source = LocalFolderSource(root)
    assert any("../x" in what for what, _ in source.skipped)  # refused when the folder is read
    result = build_dataset(source, net, out, BuildConfig(views_per_pano=2))
    reasons = dict(result.skipped)
    assert result.panoramas == 2
    assert "truncated" in reasons["trunc"].lower() or "cannot" in reasons["trunc"].lower()
    assert "twice as wide" in reasons["wide"]
    assert "black or partial" in reasons["black"]
    skipped = pd.read_csv(out / "skipped.csv")
    assert set(skipped["pano_id"]) == {"trunc", "wide", "black"}
    names = {p.name for p in out.rglob("*")}
    assert not any(".." in n for n in names) and not (tmp_path / "x_00.jpg").exists()
    assert build_dataset(LocalFolderSource(root), net, out, BuildConfig(views_per_pano=2)).source_changed == ""


def test_cli_build_split_show(world, tmp_path, capsys):
    _, folder, osm = world
    out = tmp_path / "ds"
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out),
                 "--yaw-offsets", "0,-30,30,180"]) == 0
    assert "40 views of 10 panoramas" in capsys.readouterr().err
    for name in (".views.parquet.k1ll3d.tmp", ".split.json.k1ll3d.tmp"):  # a kill's, mid-write: the split removes them
        (out / name).write_bytes(b"partial")
    assert main(["split", str(out), "--by", "latitude", "--test-fraction", "0.3", "--val-fraction", "0.2",
                 "--buffer-m", "5"]) == 0
    assert not list(out.glob(".*.tmp"))
    views = pd.read_parquet(out / "views.parquet")
    assert set(views["split"]) <= {"train", "val", "test", "buffer"}
    north = views.groupby("pano_id")["lat"].first().sort_values()
    assert (views.groupby("pano_id")["split"].nunique() == 1).all()
    assert views.set_index("pano_id").loc[north.index[-1], "split"].iloc[0] == "test"
    assert main(["show", str(out), "--n", "8", "--columns", "4"]) == 0
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape == (2 * 229, 4 * 229, 3)
    assert main(["build-dataset", "--source", str(tmp_path / "nope"), "--osm", str(osm), "--out", str(tmp_path / "o")]) == 2
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(tmp_path / "o2"),
                 "--yaw-offsets", "a,b"]) == 2


def test_build_dataset_against_a_map_a_continent_wide(world, tmp_path, capsys):
    _, folder, osm = world
    b = OsmBuilder()  # the same T junction, and another one 2,170 km east: the frame centres between them
    tee_junction(b)
    b.origin = (60.0, 45.0)
    b.node("s2", 0, -100), b.node("n2", 0, 100)
    b.way(3, ["s2", "n2"], highway="residential")
    wide = b.write(tmp_path / "wide.osm")
    # the library refuses the whole map's network before any crop is written: one frame cannot hold it
    with pytest.raises(InputError, match=r"view 'p00' lies 1,0\d\d km east or west .* 1\.\d\d % long"):
        build_dataset(LocalFolderSource(folder), RoadNetwork.from_file(wide), tmp_path / "refused",
                      BuildConfig(yaw_offsets_deg=(0.0, 180.0)))
    assert not list((tmp_path / "refused").rglob("*.jpg"))
    # the command knows a folder's positions first and reads the map around them; or takes --bbox
    args = ["build-dataset", "--source", str(folder), "--yaw-offsets", "0,180"]
    assert main([*args, "--osm", str(wide), "--out", str(tmp_path / "auto")]) == 0
    assert "one frame cannot hold this map where the panoramas are" in capsys.readouterr().err
    assert main([*args, "--osm", str(wide), "--bbox", "59.99,5.9,60.01,6.0", "--out", str(tmp_path / "boxed")]) == 0
    assert main([*args, "--osm", str(osm), "--out", str(tmp_path / "local")]) == 0
    assert "one frame cannot hold" not in capsys.readouterr().err
    label_cols = ["view_id", "status", "heading_angle_deg", "distance_to_intersection_m", "intersection_ahead",
                  "num_lanes", "bike_lane", "offset_m"]
    local = pd.read_parquet(tmp_path / "local" / "views.parquet")[label_cols]
    for d in ("auto", "boxed"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / d / "views.parquet")[label_cols], local)
    assert main([*args, "--osm", str(wide), "--bbox", "1,2,3", "--out", str(tmp_path / "bad")]) == 2


def _two_region_folder(root: Path, origins) -> Path:
    """A sidecar folder of 4 panoramas along a due-north road at each origin, car heading north."""
    (root / "panos").mkdir(parents=True)
    lines = ["pano_id,image,lat,lon,heading_deg,capture_date,links"]
    for r, origin in enumerate(origins):
        for i in range(4):
            lat, lon = latlon(1.5, -40 + 12 * i, origin)
            name = f"r{r}p{i}"
            cv2.imwrite(str(root / "panos" / f"{name}.jpg"), cv2.cvtColor(_pano_image(4 * r + i), cv2.COLOR_RGB2BGR))
            lines.append(f"{name},panos/{name}.jpg,{lat:.9f},{lon:.9f},0.0,2020-05,")
    (root / "panoramas.csv").write_text("\n".join(lines) + "\n")
    return root


WEST, EAST = (60.0, 5.95), (60.0, 45.0)  # 2,170 km apart: no frame holds both


def _two_region_map(tmp_path: Path) -> Path:
    """The T junction at WEST and another (3 lanes, one-way east arm) at EAST."""
    b = OsmBuilder()
    tee_junction(b)
    b.origin = EAST
    b.node("s2", 0, -100), b.node("j2", 0, 0), b.node("n2", 0, 100), b.node("e2", 100, 0)
    b.way(11, ["s2", "j2", "n2"], highway="residential", lanes="3")
    b.way(12, ["j2", "e2"], highway="residential", oneway="yes")
    return b.write(tmp_path / "both.osm")


def test_build_dataset_over_a_continent_labels_each_region_as_its_own_map(tmp_path, capsys):
    west, east = WEST, EAST
    both = _two_region_map(tmp_path)
    args = ["build-dataset", "--yaw-offsets", "0,-30,30,180"]
    assert main([*args, "--source", str(_two_region_folder(tmp_path / "panos", [west, east])), "--osm", str(both),
                 "--out", str(tmp_path / "continent")]) == 0
    assert "one network per 1-degree cell" in capsys.readouterr().err
    got = pd.read_parquet(tmp_path / "continent" / "views.parquet")
    assert json.loads((tmp_path / "continent" / "dataset.json").read_text())["provenance"]["networks"] == \
        "one per 1-degree cell"
    labels = ["status", "way_id", "heading_angle_deg", "drivable_heading", "intersection_ahead",
              "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane", "offset_m"]
    for r, origin in enumerate([west, east]):
        alone = _two_region_folder(tmp_path / f"alone{r}", [origin])
        assert main([*args, "--source", str(alone), "--osm", str(both), "--bbox",
                     ",".join(f"{v:.6f}" for v in (origin[0] - 0.01, origin[1] - 0.02, origin[0] + 0.01, origin[1] + 0.02)),
                     "--out", str(tmp_path / f"own{r}")]) == 0
        own = pd.read_parquet(tmp_path / f"own{r}" / "views.parquet").set_index("view_id")[labels]
        mine = got.set_index("view_id").loc[own.index.str.replace("r0", f"r{r}", n=1)]  # alone, the region is r0
        pd.testing.assert_frame_equal(mine[labels].set_axis(own.index), own, check_exact=False, atol=0.011)
        assert (own["status"] == "ok").all()
    assert set(got.loc[got["view_id"].str.startswith("r1"), "way_id"]) == {11}  # the east views on the east road
    # the library takes the cell networks too
    from afford.label import RegionalNetworks

    regional = RegionalNetworks(read_osm(both))
    assert regional.network_at(*east).summary()["ways"] == 2 and regional.network_at(10.0, 10.0) is None


def test_split_buffer_separates_sides():
    rng = np.random.default_rng(0)
    lat = 60 + rng.uniform(0, 0.01, 400)
    lon = 5.9 + rng.uniform(0, 0.02, 400)
    from afford.geo import LocalFrame

    frame = LocalFrame.around(lat, lon)
    x, y = frame.to_xy(lat, lon)
    for by in ("longitude", "block", "random"):
        sides = assign_splits(lat, lon, SplitConfig(by=by, buffer_m=40, block_m=300))
        assert {"train", "val", "test"} <= set(sides)
        kept = sides != "buffer"
        d = np.hypot(x[:, None] - x[None], y[:, None] - y[None])
        clash = (d < 40) & (sides[:, None] != sides[None]) & kept[:, None] & kept[None]
        assert not clash.any(), by
    sides = assign_splits(lat, lon, SplitConfig(by="longitude", buffer_m=0))
    assert x[sides == "test"].min() > x[sides == "train"].max()  # test is the eastern end
    assert (sides == "test").mean() == pytest.approx(0.2, abs=0.01)


def test_block_split_reaches_its_fractions_with_unequal_blocks():
    # One big block and many small ones (as SF at 250 m: 15 blocks of 2 to 110 panoramas): giving a
    # block the side of its first panorama let a straddling block take all of val.
    rng = np.random.default_rng(1)
    big = np.column_stack([60 + rng.uniform(0, 0.002, 300), 5.9 + rng.uniform(0, 0.004, 300)])
    small = np.column_stack([60.004 + rng.uniform(0, 0.02, 400), 5.9 + rng.uniform(0, 0.04, 400)])
    lat, lon = np.r_[big[:, 0], small[:, 0]], np.r_[big[:, 1], small[:, 1]]
    for seed in range(5):
        sides = assign_splits(lat, lon, SplitConfig(by="block", block_m=250, buffer_m=0, seed=seed))
        share = {s: float((sides == s).mean()) for s in ("train", "val", "test")}
        assert share["val"] > 0.05 and share["test"] > 0.1 and share["train"] > 0.4, (seed, share)
    with pytest.raises(InputError, match="only 1 blocks of 250 m hold panoramas: none is left for val, train"):
        assign_splits(np.full(10, 60.0), np.full(10, 5.9), SplitConfig(by="block", block_m=250))


def test_split_errors(tmp_path):
    with pytest.raises(InputError, match="unknown split method"):
        SplitConfig(by="alphabetical")
    with pytest.raises(Exception, match="no views.parquet"):
        split_dataset(tmp_path)
    views = pd.DataFrame({"view_id": ["a", "b", "c"], "pano_id": pd.array(["p", None, "q"], dtype="string"),
                          "lat": [60.0, 60.0, 60.001], "lon": [5.9, 5.9, 5.9]})
    views.to_parquet(tmp_path / "views.parquet")
    with pytest.raises(InputError, match=r"1 row\(s\) have no pano_id \(first: row 1\)"):
        split_dataset(tmp_path)
    views.assign(pano_id=["p", "r", "q"], lat=[60.0, np.nan, 60.001]).to_parquet(tmp_path / "views.parquet")
    with pytest.raises(InputError, match=r"1 panorama\(s\) have no finite lat/lon \(first: r\)"):
        split_dataset(tmp_path)


def test_contact_sheet_requires_split_column(world, tmp_path):
    net, folder, _ = world
    build_dataset(LocalFolderSource(folder), net, tmp_path / "ds", BuildConfig(views_per_pano=1))
    with pytest.raises(InputError, match="run `afford split` first"):
        write_contact_sheet(tmp_path / "ds", tmp_path / "s.png", split="test")
    for bad in (["--columns", "0"], ["--n", "-3"]):  # were a ZeroDivisionError / ValueError traceback
        assert main(["show", str(tmp_path / "ds"), *bad]) == 2


def test_open_source_errors(tmp_path):
    with pytest.raises(InputError, match="no such panorama folder"):
        open_source(str(tmp_path / "missing"))


def test_real_sf_subset(sf_panos, sf_overpass, tmp_path):
    class First:
        name = "gsv"

        def __init__(self, src, n):
            self.items = list(src)[:n]

        def __iter__(self):
            return iter(self.items)

        def __len__(self):
            return len(self.items)

    net = RoadNetwork.from_file(sf_overpass)
    result = build_dataset(First(LocalFolderSource(sf_panos), 30), net, tmp_path / "sf", BuildConfig())
    views = pd.read_parquet(tmp_path / "sf" / "views.parquet")
    assert result.panoramas == 30 and len(views) == 180
    assert (views["source"] == "gsv").all() and (views["capture_date"] == "2015-07").mean() > 0.5
    assert (views["status"] == "ok").mean() > 0.8


def test_a_build_killed_midway_resumes_to_the_same_bytes(world, tmp_path):
    # SIGKILL (no Python cleanup, unlike Ctrl-C) after 2 of 4 chunks, in a child process.
    import subprocess
    import sys

    net, folder, osm = world
    script = (
        "import os, signal, sys\n"
        "from afford.dataset.builder import BuildConfig, build_dataset\n"
        "from afford.imagery.local import LocalFolderSource\n"
        "from afford.osm import RoadNetwork\n"
        "def die(done, total):\n"
        "    if done >= 6: os.kill(os.getpid(), signal.SIGKILL)\n"
        "build_dataset(LocalFolderSource(sys.argv[1]), RoadNetwork.from_file(sys.argv[2]), sys.argv[3],\n"
        "              BuildConfig(chunk_panos=3), progress=die)\n"
    )
    child = subprocess.run([sys.executable, "-c", script, str(folder), str(osm), str(tmp_path / "b")], check=False)
    assert child.returncode == -9 and not (tmp_path / "b" / "views.parquet").exists()
    assert len(list((tmp_path / "b" / ".build").glob("part-*.parquet"))) == 2
    again = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", BuildConfig(chunk_panos=3))
    assert again.resumed_chunks == 2 and again.views == 60
    build_dataset(LocalFolderSource(folder), net, tmp_path / "a", BuildConfig(chunk_panos=3))
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


def test_a_build_with_no_usable_panorama_is_one_clear_error(world, tmp_path, capsys):
    # It wrote an empty views.parquet marked complete (a crash in the CLI's summary when the source
    # was empty, "0 views of 0 panoramas" and exit 0 when every panorama was skipped).
    _, folder, osm = world
    empty = make_folder(tmp_path / "empty", n=0)
    out = tmp_path / "ds"
    assert main(["build-dataset", "--source", str(empty), "--osm", str(osm), "--out", str(out)]) == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"afford: error: {out}: no views built: the source gave no panoramas"
    assert not (out / "views.parquet").exists()
    # the corrected command builds there (dataset.json was left behind, so it was refused as "a
    # dataset built with other arguments")
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out)]) == 0, capsys.readouterr().err
    assert len(pd.read_parquet(out / "views.parquet")) == 60
    for p in (folder / "panos").iterdir():
        p.with_suffix(".bak").write_bytes(p.read_bytes())
        p.write_bytes(b"not a jpeg")
    out = tmp_path / "ds2"
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()[-1]
    assert err.startswith(f"afford: error: {out}: no views built: all 10 panoramas were skipped (first: p00: ")
    assert str(folder / "panos" / "p00.jpg") in err and not (out / "views.parquet").exists()
    for p in (folder / "panos").glob("*.bak"):  # fixed: the rerun builds, it does not reuse the skips
        p.rename(p.with_suffix(".jpg"))
    assert main(["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out)]) == 0
    assert len(pd.read_parquet(out / "views.parquet")) == 60


def test_a_split_that_leaves_a_side_empty_is_refused(world, tmp_path):
    # Both were silent: val got no panorama, and training failed later ("no usable rows with split == 'val'").
    with pytest.raises(InputError, match=r"no panorama is left for val \(0.1 of 4 panorama\(s\) rounds to none\)"):
        assign_splits(np.full(4, 60.0) + np.arange(4) * 1e-3, np.full(4, 5.9), SplitConfig())
    # 50 panoramas 10 m apart from west to east: val is a 50 m strip between test and a 60 m buffer.
    lat, lon = np.array([latlon(10.0 * i, 0.0) for i in range(50)]).T
    with pytest.raises(InputError, match=r"no panorama is left for val \(5 panorama\(s\) before the buffer, "
                                         r"all within 60 m of another side\)"):
        assign_splits(lat, lon, SplitConfig(buffer_m=60))
    assert "val" in set(assign_splits(lat, lon, SplitConfig(buffer_m=30)))
    assert "val" not in set(assign_splits(lat, lon, SplitConfig(val_fraction=0, buffer_m=60)))  # none asked for


def test_split_reports_osm_ways_on_two_sides(world, tmp_path):
    net, folder, _ = world
    build_dataset(LocalFolderSource(folder), net, tmp_path / "ds", BuildConfig(yaw_offsets_deg=(0.0,)))
    counts = split_dataset(tmp_path / "ds", SplitConfig(by="latitude", test_fraction=0.3, val_fraction=0.2, buffer_m=5))
    views = pd.read_parquet(tmp_path / "ds" / "views.parquet")
    on_way_1 = views[(views["status"] == "ok") & (views["way_id"] == 1)]
    assert set(on_way_1["split"]) == {"train", "val", "test"}  # the one street runs through every side
    assert counts["shared_ways"]["train/test"] == {"ways": 1, "views": int((on_way_1["split"] == "test").sum())}
    assert json.loads((tmp_path / "ds" / "split.json").read_text())["counts"]["shared_ways"] == counts["shared_ways"]


def test_split_like_follows_the_reference_partition_with_a_buffer():
    # A real dataset: 40 panoramas 10 m apart west to east, split by longitude (train west, test east).
    ref_lat, ref_lon = np.array([latlon(10.0 * i, 0.0) for i in range(40)]).T
    ref = assign_splits(ref_lat, ref_lon, SplitConfig(test_fraction=0.25, val_fraction=0.25, buffer_m=15))
    # Renders of the same map: 300 poses over a wider area, some far north of every real panorama.
    rng = np.random.default_rng(0)
    north_m, east_m = rng.uniform(-50, 400, 300), rng.uniform(-100, 500, 300)
    lat, lon = np.array([latlon(e, n) for e, n in zip(east_m, north_m, strict=True)]).T
    sides = assign_splits_like(lat, lon, ref_lat, ref_lon, ref, buffer_m=30)
    from afford.geo import LocalFrame

    frame = LocalFrame.around(np.r_[lat, ref_lat], np.r_[lon, ref_lon])
    x, y = frame.to_xy(lat, lon)
    rx, ry = frame.to_xy(ref_lat, ref_lon)
    d_ref = np.hypot(x[:, None] - rx[None], y[:, None] - ry[None])
    kept = sides != "buffer"
    assert (sides[kept] == ref[d_ref.argmin(axis=1)][kept]).all()  # the nearest reference's side
    prio = {"train": 0, "val": 1, "test": 2}
    for s, higher in (("train", ("val", "test")), ("val", ("test",))):
        near = d_ref[sides == s][:, np.isin(ref, higher)]
        assert near.size == 0 or near.min() >= 30, s  # nothing trains (validates) beside the test area
    d_new = np.hypot(x[:, None] - x[None], y[:, None] - y[None])
    rank = np.array([prio.get(v, -1) for v in sides])
    clash = (d_new < 30) & (rank[:, None] >= 0) & (rank[None] >= 0) & (rank[:, None] != rank[None])
    assert not clash.any()
    assert {"train", "val", "test", "buffer"} <= set(sides)
    assert (sides[east_m < -50] == "train").all() and (sides[(east_m > 420) & (north_m < 100)] == "test").all()
    with pytest.raises(InputError, match="no panorama is nearest to a reference train panorama"):
        assign_splits_like(lat[east_m > 420], lon[east_m > 420], ref_lat, ref_lon, ref, buffer_m=30)


def test_cli_split_like(world, tmp_path, capsys):
    net, folder, osm = world
    build_dataset(LocalFolderSource(folder), net, tmp_path / "real", BuildConfig(yaw_offsets_deg=(0.0,)))
    build_dataset(LocalFolderSource(folder), net, tmp_path / "other", BuildConfig(yaw_offsets_deg=(0.0, 90.0)))
    with pytest.raises(InputError, match="missing column\\(s\\) split; run `afford split` on it first"):
        split_dataset_like(tmp_path / "other", tmp_path / "real")
    assert main(["split", str(tmp_path / "real"), "--by", "latitude", "--test-fraction", "0.3",
                 "--val-fraction", "0.2", "--buffer-m", "5"]) == 0
    assert main(["split", str(tmp_path / "other"), "--like", str(tmp_path / "real"), "--buffer-m", "5"]) == 0
    assert "split like" in capsys.readouterr().out
    real = pd.read_parquet(tmp_path / "real" / "views.parquet").groupby("pano_id")["split"].first()
    other = pd.read_parquet(tmp_path / "other" / "views.parquet").groupby("pano_id")["split"].first()
    assert other.equals(real)  # the same panoramas: the same sides
    meta = json.loads((tmp_path / "other" / "split.json").read_text())["config"]
    assert meta["by"] == "like" and meta["reference_config"]["by"] == "latitude"
    assert main(["split", str(tmp_path / "other"), "--like", str(tmp_path / "nope")]) == 2
    assert "no views.parquet here" in capsys.readouterr().err


def test_a_corrupt_views_parquet_or_split_json_is_one_clear_error(world, tmp_path, capsys):
    # split, show and a rerun of build-dataset on a finished folder read views.parquet unguarded:
    # a cut-short file gave a pyarrow traceback (exit 1), and so did a corrupt reference split.json.
    net, folder, osm = world
    out = tmp_path / "ds"
    build = ["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out),
             "--yaw-offsets", "0"]
    assert main(build) == 0
    assert main(["split", str(out), "--by", "latitude", "--test-fraction", "0.3",
                 "--val-fraction", "0.2", "--buffer-m", "5"]) == 0
    other = tmp_path / "other"
    build_dataset(LocalFolderSource(folder), net, other, BuildConfig(yaw_offsets_deg=(0.0,)))
    (out / "split.json").write_text("{not json")
    assert main(["split", str(other), "--like", str(out), "--buffer-m", "5"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith(f"afford: error: {out / 'split.json'}: corrupt split.json")
    good = (out / "views.parquet").read_bytes()
    (out / "views.parquet").write_bytes(good[: len(good) // 2])
    like = ["split", str(other), "--like", str(out)]
    for argv in (["split", str(out)], ["show", str(out)], like, build):
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.splitlines()
        assert err[-1].startswith(f"afford: error: {out / 'views.parquet'}: cannot read parquet")
        assert not any("Traceback" in line for line in err), argv


def test_a_resume_leaves_no_image_that_no_view_names(world, tmp_path):
    # The source lost a panorama while the build was interrupted: its views were dropped from
    # views.parquet but their JPEGs stayed in images/ (the format promises one image per view),
    # and so did the temporary file of an image write a kill cut short.
    net, folder, _ = world
    cfg = BuildConfig(chunk_panos=3, yaw_offsets_deg=(0.0, 180.0))
    with pytest.raises(KeyboardInterrupt):
        build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg,
                      progress=_interrupt_after(2))
    images = tmp_path / "b" / "images"
    assert (images / "p01_00.jpg").is_file()
    (images / ".p07_00.jpg.x1y2z3.tmp").write_bytes(b"half a jpeg")  # as a kill leaves it
    lines = (folder / "panoramas.csv").read_text().splitlines()
    kept = [line for line in lines if not line.startswith("p01,")]
    (folder / "panoramas.csv").write_text("\n".join(kept) + "\n")
    again = build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    assert again.panoramas == 9
    build_dataset(LocalFolderSource(folder), net, tmp_path / "c", cfg)
    assert _digest(tmp_path / "b") == _digest(tmp_path / "c")


def test_a_kill_while_a_finished_build_cleans_up_leaves_no_build_folder(world, tmp_path):
    # dataset.json says complete before .build is removed: a kill in between left .build behind for
    # good, as every later run returned early on the complete folder.
    net, folder, _ = world
    cfg = BuildConfig(chunk_panos=3, yaw_offsets_deg=(0.0,))
    build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg)
    (tmp_path / "b" / ".build").mkdir()
    (tmp_path / "b" / ".build" / "part-000002.parquet").write_bytes(b"left over")
    assert build_dataset(LocalFolderSource(folder), net, tmp_path / "b", cfg).already_complete
    assert not (tmp_path / "b" / ".build").exists()


def test_a_build_killed_as_it_starts_or_finishes_resumes_without_leftovers(world, tmp_path):
    # A kill after images/ and .build/ were made, before (or while) dataset.json was written, left a folder
    # every rerun refused as "not an afford dataset"; one while views.parquet, skipped.csv or dataset.json
    # was written left its .<name>.*.tmp in the dataset for good.
    net, folder, _ = world
    cfg = BuildConfig(chunk_panos=3, yaw_offsets_deg=(0.0,))
    build_dataset(LocalFolderSource(folder), net, tmp_path / "a", cfg)
    start = tmp_path / "start"
    (start / "images").mkdir(parents=True)
    (start / ".build").mkdir()
    (start / ".dataset.json.k1ll3d.tmp").write_text('{"afford_ver')
    build_dataset(LocalFolderSource(folder), net, start, cfg)
    assert _digest(start) == _digest(tmp_path / "a")
    end = tmp_path / "end"
    build_dataset(LocalFolderSource(folder), net, end, cfg)
    meta = json.loads((end / "dataset.json").read_text())
    (end / "dataset.json").write_text(json.dumps({**meta, "state": "building"}))  # killed before it said complete
    for name in ("views.parquet", "skipped.csv", "dataset.json"):
        (end / f".{name}.x1y2z3.tmp").write_bytes(b"half written")
    build_dataset(LocalFolderSource(folder), net, end, cfg)
    assert _digest(end) == _digest(tmp_path / "a")
    mine = tmp_path / "mine"  # a folder of the user's is still refused, and left as it is
    (mine / "images").mkdir(parents=True)
    (mine / "images" / "photo.jpg").write_bytes(b"mine")
    with pytest.raises(InputError, match="not an afford dataset"):
        build_dataset(LocalFolderSource(folder), net, mine, cfg)
    assert (mine / "images" / "photo.jpg").read_bytes() == b"mine"


def test_heading_deg_stays_below_360(world, tmp_path):
    # The camera yaw was rounded to 6 decimals after the wrap to [0, 360): 359.99999995 gave 360.0.
    net, _, _ = world
    root = tmp_path / "src"
    make_folder(root, n=1)
    lines = (root / "panoramas.csv").read_text().splitlines()
    pano = lines[1].replace(",0.0,", ",359.99999995,")
    (root / "panoramas.csv").write_text(lines[0] + "\n" + pano + "\n")
    cfg = BuildConfig(yaw_offsets_deg=(0.0, 90.0))
    build_dataset(LocalFolderSource(root), net, tmp_path / "ds", cfg)
    views = pd.read_parquet(tmp_path / "ds" / "views.parquet")
    assert views["travel_heading_deg"].iloc[0] == 359.99999995
    heading = views["heading_deg"]
    assert ((heading >= 0) & (heading < 360)).all(), heading.tolist()
    assert views["heading_deg"].tolist() == [0.0, 90.0]


def test_bad_seeds_offsets_and_distances_are_refused_before_any_work(world, tmp_path, capsys):
    # --seed -1 was a numpy traceback (split and build-dataset); --yaw-offsets 0,nan skipped every
    # panorama and left a folder that refused the corrected command as "other arguments"; and
    # --buffer-m nan silently split with no buffer at all.
    _, folder, osm = world
    out = tmp_path / "ds"
    build = ["build-dataset", "--source", str(folder), "--osm", str(osm), "--out", str(out)]
    for extra, msg in ((["--seed", "-1"], "seed must be"), (["--yaw-offsets", "0,nan"], "finite")):
        assert main([*build, *extra]) == 2
        assert msg in capsys.readouterr().err.splitlines()[-1]
        assert not out.exists()
    assert main([*build, "--yaw-offsets", "0"]) == 0
    for extra, msg in ((["--seed", "-1"], "seed must be"), (["--buffer-m", "nan"], "buffer_m"),
                       (["--block-m", "inf"], "block_m"),
                       (["--like", str(out), "--buffer-m", "nan"], "buffer_m")):
        capsys.readouterr()
        assert main(["split", str(out), *extra]) == 2, extra
        assert msg in capsys.readouterr().err.splitlines()[-1], extra


def test_an_empty_panorama_file_is_skipped_not_a_traceback(world, tmp_path):
    # A 0-byte JPEG (a download cut off before its first byte) made cv2.imdecode raise cv2.error,
    # which ended the whole build with a traceback instead of skipping that panorama.
    net, folder, _ = world
    (folder / "panos" / "p04.jpg").write_bytes(b"")
    result = build_dataset(LocalFolderSource(folder), net, tmp_path / "ds", BuildConfig(views_per_pano=1))
    assert result.panoramas == 9 and [p for p, _ in result.skipped] == ["p04"]
    assert "not a decodable image" in dict(result.skipped)["p04"]
