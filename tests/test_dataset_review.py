"""Splits in true metres, resumes against a changed map or version, bad images, shared caches: what a review found (each failed before its fix)."""

from __future__ import annotations

import struct
from dataclasses import replace

import cv2
import numpy as np
import pandas as pd
import pyproj
import pytest

from afford._errors import InputError
from afford.dataset import builder
from afford.dataset.builder import BuildConfig, build_dataset
from afford.dataset.reader import ImageCache, decode_image
from afford.dataset.split import SplitConfig, assign_splits, assign_splits_like, split_dataset
from afford.dataset.synthetic import make_toy_dataset
from afford.imagery.local import LocalFolderSource
from test_dataset import _interrupt_after, world  # noqa: F401 - a fixture

_GEOD = pyproj.Geod(ellps="WGS84")


def _street(lat0: float, lon0: float, n: int, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` camera positions along a due-east street, ``spacing_m`` apart (geodesic)."""
    lon, lat, _ = _GEOD.fwd(np.full(n, lon0), np.full(n, lat0), np.full(n, 90.0), spacing_m * np.arange(n))
    return np.asarray(lat), np.asarray(lon)


def _leaks(lat, lon, sides, buffer_m):
    """Pairs of panoramas on two different sides (buffer excluded) within ``buffer_m`` geodesic metres."""
    i, j = np.triu_indices(len(lat), 1)
    keep = (sides[i] != sides[j]) & (sides[i] != "buffer") & (sides[j] != "buffer")
    i, j = i[keep], j[keep]
    _, _, d = _GEOD.inv(lon[i], lat[i], lon[j], lat[j])
    close = d <= buffer_m
    return [(sides[a], sides[b], round(float(m), 2)) for a, b, m in zip(i[close], j[close], d[close], strict=True)]


# --------------------------------------------------------------------------- split: the buffer
def test_the_buffer_holds_in_true_metres_for_a_dataset_spanning_a_continent():
    # Camera positions 29 m apart along one street in San Francisco and one in New York (a dataset the
    # builder supports: one network per 1-degree cell). The split measures distances in one transverse
    # Mercator frame centred between the two cities, which stretches them ~5 % there: 29 m reads as
    # ~30.6 m, so neighbours 29 m apart end on two sides of a 30 m buffer (docs: "wherever two
    # panoramas on different sides are within --buffer-m ... the one on the lower side gets buffer").
    sf, ny = _street(37.77, -122.45, 40, 29.0), _street(40.75, -73.99, 40, 29.0)
    lat, lon = np.r_[sf[0], ny[0]], np.r_[sf[1], ny[1]]
    city = assign_splits(*ny, SplitConfig(buffer_m=30.0))  # one city alone: the frame is true to scale
    assert _leaks(*ny, city, 30.0) == []
    for config in (SplitConfig(buffer_m=30.0), SplitConfig(buffer_m=30.0, folds=4, fold=1),
                   SplitConfig(by="random", buffer_m=30.0, seed=1)):
        sides = assign_splits(lat, lon, config)
        assert _leaks(lat, lon, sides, 30.0) == [], config


def test_split_like_keeps_its_buffer_in_true_metres_across_a_continent():
    # The same frame stretch in assign_splits_like. A reference split (SF all train; on a New York
    # street train at 0, 29, 58 m and test at 116, 145 m: 58 m apart, a valid 30 m split) and one render
    # at 86.5 m: nearest to train (28.5 m) but 29.5 m from a test panorama, so it must go to the buffer.
    sf = _street(37.77, -122.45, 20, 29.0)
    ny_lat, ny_lon = _street(40.75, -73.99, 6, 29.0)
    keep = [0, 1, 2, 4, 5]  # 0, 29, 58, 116, 145 m
    ref_lat, ref_lon = np.r_[sf[0], ny_lat[keep]], np.r_[sf[1], ny_lon[keep]]
    ref_sides = np.array(["train"] * 23 + ["test"] * 2, dtype=object)
    assert _leaks(ref_lat, ref_lon, ref_sides, 30.0) == []
    lon, lat, _ = _GEOD.fwd(ny_lon[0], ny_lat[0], 90.0, 86.5)
    r_lat, r_lon = np.array([lat, sf[0][5]]), np.array([lon, sf[1][5]])  # and one render in SF (train)
    _, _, to_test = _GEOD.inv(r_lon[:1], r_lat[:1], ny_lon[4:5], ny_lat[4:5])
    assert 29.0 < float(to_test[0]) < 30.0
    sides = assign_splits_like(r_lat, r_lon, ref_lat, ref_lon, ref_sides, buffer_m=30.0)
    assert sides[0] == "buffer", f"a render {float(to_test[0]):.1f} m from a test panorama is on {sides[0]}"


# --------------------------------------------------------------------------- split: bad input
def test_a_non_numeric_lat_column_is_one_clear_error_naming_the_file(tmp_path):
    ds = make_toy_dataset(tmp_path / "d", 12, seed=1, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    views["lat"] = views["lat"].astype(str)
    views.loc[0, "lat"] = "n/a"
    views.to_parquet(ds / "views.parquet")
    with pytest.raises(InputError, match="lat") as err:  # was: ValueError could not convert string to float
        split_dataset(ds, SplitConfig(by="random", buffer_m=0.0))
    assert "views.parquet" in str(err.value)


def test_splitting_a_dataset_without_panoramas_is_refused(tmp_path):
    # docs/dataset-format.md: "A side with a non-zero fraction that ends with no panorama (too few
    # panoramas ...) is an error, not an empty side". With no rows at all every side is empty, and
    # split.json was written with counts {} and exit 0.
    ds = make_toy_dataset(tmp_path / "d", 12, seed=1, size=32)
    pd.read_parquet(ds / "views.parquet").iloc[:0].to_parquet(ds / "views.parquet")
    with pytest.raises(InputError, match="no panorama"):
        split_dataset(ds, SplitConfig())


# --------------------------------------------------------------------------- build: resume
def test_a_resume_after_the_map_changed_does_not_mix_labels_of_two_maps(world, tmp_path, monkeypatch):  # noqa: F811
    # provenance records the OSM file's path only: the map re-fetched to the same path between an
    # interruption and the rerun gave resumed chunks the old map's labels and the rest the new one's.
    from afford.cli import main

    _, folder, osm = world
    real, kill = builder.build_dataset, {"on": True}

    def small_chunks(source, network, out, config, **kw):
        if kill["on"]:
            kw["progress"] = _interrupt_after(2)
        return real(source, network, out, replace(config, chunk_panos=3), **kw)

    monkeypatch.setattr(builder, "build_dataset", small_chunks)
    args = ["build-dataset", "--source", str(folder), "--osm", str(osm), "--yaw-offsets", "0,180"]
    main([*args, "--out", str(tmp_path / "b")])  # interrupted after 2 of 4 chunks
    assert not (tmp_path / "b" / "views.parquet").exists()
    kill["on"] = False
    osm.write_text(osm.read_text().replace('<tag k="lanes" v="2"/>', '<tag k="lanes" v="4"/>'))
    rc = main([*args, "--out", str(tmp_path / "b")])
    if rc != 0:  # refused: fine (a clear error)
        return
    assert main([*args, "--out", str(tmp_path / "fresh")]) == 0
    cols = ["view_id", "status", "num_lanes"]
    resumed = pd.read_parquet(tmp_path / "b" / "views.parquet")[cols]
    fresh = pd.read_parquet(tmp_path / "fresh" / "views.parquet")[cols]
    pd.testing.assert_frame_equal(resumed, fresh)


# --------------------------------------------------------------------------- bad images
def _huge_header(jpeg: bytes, h: int = 32000, w: int = 64000) -> bytes:
    """``jpeg`` with its SOF0 frame header claiming ``w`` x ``h`` (beyond OpenCV's 2^30-pixel limit)."""
    data = bytearray(jpeg)
    i = data.find(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def test_a_panorama_with_an_oversized_header_is_skipped_not_a_crash_on_every_rerun(world, tmp_path):  # noqa: F811
    # cv2.imdecode raises cv2.error (not None) past CV_IO_MAX_IMAGE_PIXELS; _one_pano catches only
    # InputError, so the whole build stopped, and every rerun stopped at the same chunk.
    net, folder, _ = world
    pano = folder / "panos" / "p04.jpg"
    pano.write_bytes(_huge_header(pano.read_bytes()))
    result = build_dataset(LocalFolderSource(folder), net, tmp_path / "ds", BuildConfig(views_per_pano=1))
    assert result.panoramas == 9 and [p for p, _ in result.skipped] == ["p04"]


def test_decode_image_of_an_oversized_header_is_an_input_error_naming_it(tmp_path):
    ok, jpg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    path = tmp_path / "v.jpg"
    path.write_bytes(_huge_header(jpg.tobytes(), 40000, 40000))
    with pytest.raises(InputError) as err:  # ImageCache's decode: was cv2.error from validateInputImageSize
        decode_image(path)
    assert str(path) in str(err.value)


# --------------------------------------------------------------------------- the image cache
def test_a_light_split_copy_reuses_the_datasets_image_cache(tmp_path, monkeypatch):
    # `afford split --into` makes a copy whose images/ links the dataset's ("no pixels are copied"),
    # and the cache key (dataset.json, image paths, sizes, mtimes) is the same there; yet each copy got
    # its own cache under copy/.cache: K folds decoded every image K times and held K full uint8 arrays.
    import afford.dataset.reader as reader

    ds = make_toy_dataset(tmp_path / "d", 20, seed=1, size=32)
    first = ImageCache(ds, size=32, progress=False)
    split_dataset(ds, SplitConfig(by="random", buffer_m=0.0, seed=3, folds=2, fold=0), into=tmp_path / "f0")
    monkeypatch.setattr(reader, "decode_image", lambda *a, **k: pytest.fail("the images were decoded again"))
    again = ImageCache(tmp_path / "f0", size=32, progress=False)
    assert again.digest == first.digest and np.array_equal(again.array, first.array)


# --------------------------------------------------------------------------- split: its record
def test_a_resplit_killed_before_split_json_leaves_no_record_of_another_split(tmp_path, monkeypatch):
    # _write_split replaces views.parquet, then split.json: a kill between them (simulated here) left
    # fold 1's sides under a split.json saying fold 0, and evaluate records that config as the split it
    # scored (metrics.json split_config, which pool_folds uses to label and check the folds). Nothing in
    # split.json ties it to the views.parquet it describes (its sha256, say), so the stale one is trusted.
    import afford.dataset.split as split_mod
    from afford.evaluate import _split_config

    ds = make_toy_dataset(tmp_path / "d", 30, seed=1, size=32)
    split_dataset(ds, SplitConfig(by="random", buffer_m=0.0, folds=3, fold=0, val_fraction=0.1))

    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(split_mod, "write_json_atomic", killed)
    with pytest.raises(KeyboardInterrupt):
        split_dataset(ds, SplitConfig(by="random", buffer_m=0.0, folds=3, fold=1, val_fraction=0.1))
    monkeypatch.undo()
    views = pd.read_parquet(ds / "views.parquet")
    panos = views.groupby("pano_id", sort=True)[["lat", "lon", "split"]].first()
    fold1 = assign_splits(panos["lat"].to_numpy(), panos["lon"].to_numpy(),
                          SplitConfig(by="random", buffer_m=0.0, folds=3, fold=1, val_fraction=0.1))
    assert (panos["split"].to_numpy() == fold1).all()  # the new split is in views.parquet
    recorded = _split_config(ds)
    assert recorded is None or recorded["fold"] == 1, f"split.json says fold {recorded['fold']}, views.parquet holds fold 1"


def test_a_resume_by_another_afford_version_is_refused_and_says_why(world, tmp_path, monkeypatch):  # noqa: F811
    net, folder, _ = world
    out = tmp_path / "b"
    with pytest.raises(KeyboardInterrupt):
        build_dataset(LocalFolderSource(folder), net, out, BuildConfig(chunk_panos=3), progress=_interrupt_after(1))
    monkeypatch.setattr(builder, "__version__", "9.9.9")
    with pytest.raises(InputError, match=r"started by afford .* not 9\.9\.9: its labels would mix two versions"):
        build_dataset(LocalFolderSource(folder), net, out, BuildConfig(chunk_panos=3))
    monkeypatch.undo()
    with pytest.raises(InputError, match=r"other arguments \(config\.views_per_pano differ\)"):
        build_dataset(LocalFolderSource(folder), net, out, BuildConfig(chunk_panos=3, views_per_pano=4))
    assert build_dataset(LocalFolderSource(folder), net, out, BuildConfig(chunk_panos=3)).views > 0
