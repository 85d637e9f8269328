"""afford.dataset.reader (validation, labels, the image cache) and the toy dataset generator."""

from __future__ import annotations

import hashlib
import json
import os

import cv2
import numpy as np
import pandas as pd
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.dataset import reader
from afford.dataset.reader import ImageCache, label_arrays, read_views, resize_images, views_hash
from afford.dataset.synthetic import make_toy_dataset
from afford.label.affordances import BY_NAME, TASK_NAMES

FORMAT_COLUMNS = [  # docs/dataset-format.md
    "view_id", "image", "source", "pano_id", "capture_date", "lat", "lon", "heading_deg", "travel_heading_deg",
    "yaw_offset_deg", "pitch_deg", "fov_deg", "status", "way_id", "offset_m", "heading_angle_deg",
    "drivable_heading", "intersection_ahead", "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane",
    "reasons", "split", "true_lat", "true_lon", "true_heading_deg",
]  # fmt: skip


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("toy"), 60, seed=3, size=48)


def _digest(folder) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and ".cache" not in p.parts:
            h.update(p.relative_to(folder).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


def test_toy_dataset_is_deterministic_for_a_seed(tmp_path):
    a = make_toy_dataset(tmp_path / "a", 12, seed=5, size=32)
    b = make_toy_dataset(tmp_path / "b", 12, seed=5, size=32)
    c = make_toy_dataset(tmp_path / "c", 12, seed=6, size=32)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)


def test_toy_dataset_follows_the_format(toy):
    views = pd.read_parquet(toy / "views.parquet")
    assert list(views.columns) == FORMAT_COLUMNS
    assert views["view_id"].is_unique and set(views["split"]) == {"train", "val", "test"}
    for col in ("drivable_heading", "intersection_ahead", "num_lanes", "wrong_way", "bike_lane"):
        assert str(views[col].dtype) == "Int8"
    ok = views[views["status"] == "ok"]
    assert (views["status"] != "ok").any() and views.loc[views["status"] != "ok", "heading_angle_deg"].isna().all()
    assert ok["num_lanes"].isna().any()  # some unknown labels, as in real data
    ha = ok["heading_angle_deg"]
    assert ((ha > -180) & (ha <= 180)).all() and (ha.abs() > 90).any()
    has_dist = ok["distance_to_intersection_m"].notna()
    assert (ok.loc[has_dist, "intersection_ahead"] == 1).all() and has_dist.any()
    assert ok.loc[has_dist, "distance_to_intersection_m"].between(4, 30).all()
    assert (ok["wrong_way"] == (ha.abs() > 90).astype(int)).all()
    img = cv2.imread(str(toy / views["image"].iloc[0]))
    assert img.shape == (48, 48, 3)
    assert json.loads((toy / "dataset.json").read_text())["n_views"] == 60


def test_read_views_returns_every_row(toy):
    views = read_views(toy)
    assert len(views) == 60


def test_a_folder_without_views_parquet_is_refused(tmp_path):
    with pytest.raises(DataNotFoundError, match=r"no views.parquet here: not a dataset folder"):
        read_views(tmp_path)
    with pytest.raises(DataNotFoundError, match=r"nowhere: dataset folder does not exist"):
        read_views(tmp_path / "nowhere")


def test_missing_images_are_counted_and_the_first_named(tmp_path):
    ds = make_toy_dataset(tmp_path / "d", 20, seed=1, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    ok = views[views["status"] == "ok"]["image"].tolist()
    for p in ok[3:5]:
        (ds / p).unlink()
    with pytest.raises(DataNotFoundError, match=rf"2 of {len(ok)} images missing, first: {ok[3]}"):
        read_views(ds)


def test_a_missing_label_column_is_named(tmp_path):
    ds = make_toy_dataset(tmp_path / "d", 8, seed=1, size=32)
    views = pd.read_parquet(ds / "views.parquet").drop(columns=["num_lanes"])
    views.to_parquet(ds / "views.parquet")
    with pytest.raises(InputError, match=r"views.parquet: missing column\(s\) num_lanes"):
        read_views(ds)
    read_views(ds, tasks=("heading_angle",))  # a task that does not need it is fine


def test_a_corrupt_parquet_is_an_input_error(tmp_path):
    (tmp_path / "views.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match=r"views.parquet: cannot read parquet"):
        read_views(tmp_path)


def test_label_arrays_mask_unknown_labels(toy):
    views = read_views(toy)
    labels = label_arrays(views, TASK_NAMES)
    ok = (views["status"] == "ok").to_numpy()
    for task, (values, known) in labels.items():
        col = views[BY_NAME[task].column]
        assert values.dtype == np.float32 and known.dtype == bool
        assert not known[~ok].any()
        assert (known <= col.notna().to_numpy()).all()
        assert np.allclose(values[known], col[known].astype(float).to_numpy())
    ia = views["intersection_ahead"].fillna(0).to_numpy() == 1
    assert (labels["distance_to_intersection"][1] == (ok & ia)).all()
    assert not labels["num_lanes"][1][ok].all()


def test_image_cache_decodes_once_into_rgb_memmap(toy, monkeypatch):
    cache = ImageCache(toy, progress=False)
    views = read_views(toy)
    assert len(cache) == int((views["status"] == "ok").sum())
    assert cache.path.parent == toy / ".cache" and cache.path.is_file()
    assert isinstance(cache.array, np.memmap) and cache.array.shape == (len(cache), 3, 48, 48)
    first = cv2.cvtColor(cv2.imread(str(toy / cache.views["image"].iloc[0])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(cache.array[0], first.transpose(2, 0, 1))

    def no_decoding(*a, **k):
        raise AssertionError("decoded again")

    monkeypatch.setattr(reader, "decode_image", no_decoding)
    again = ImageCache(toy, size=48, progress=False)
    assert np.array_equal(again.array, cache.array)


def test_image_cache_resizes_like_resize_images(toy):
    small = ImageCache(toy, size=32, progress=False)
    big = ImageCache(toy, progress=False)
    assert small.array.shape[2:] == (32, 32) and small.path != big.path
    assert np.array_equal(small.array[:5], resize_images(np.asarray(big.array[:5]), 32))


def test_image_cache_is_rebuilt_when_the_parquet_changes(tmp_path):
    ds = make_toy_dataset(tmp_path / "d", 10, seed=2, size=32)
    old = ImageCache(ds, progress=False).path
    views = pd.read_parquet(ds / "views.parquet")
    views.loc[0, "status"] = "no_road"
    views.to_parquet(ds / "views.parquet")
    new = ImageCache(ds, progress=False)
    assert new.path != old and not old.exists() and new.digest != views_hash(ds)
    assert len(new) == int((views["status"] == "ok").sum())


def test_a_resplit_reuses_the_image_cache(tmp_path, monkeypatch):
    # afford split rewrites views.parquet (its split column only): the pixels are the same
    from afford.dataset.split import SplitConfig, split_dataset

    ds = make_toy_dataset(tmp_path / "d", 30, seed=2, size=32)
    first = ImageCache(ds, size=32, progress=False)  # the size given, as training does: nothing to decode
    before = views_hash(ds)
    split_dataset(ds, SplitConfig(by="random", test_fraction=0.5, val_fraction=0.0, seed=7))
    assert views_hash(ds) != before
    import afford.dataset.reader as reader

    monkeypatch.setattr(reader, "decode_image", lambda *a, **k: pytest.fail("the cache was decoded again"))
    again = ImageCache(ds, size=32, progress=False)
    assert again.path == first.path and np.array_equal(again.array, first.array)


def test_image_cache_is_rebuilt_when_an_image_changes_in_place(tmp_path):
    # views.parquet stays byte-identical (faces blurred, or a rebuild with other crop settings)

    ds = make_toy_dataset(tmp_path / "d", 10, seed=2, size=32)
    first = ImageCache(ds, progress=False)
    image = ds / first.views["image"].iloc[0]
    before = views_hash(ds)
    cv2.imwrite(str(image), np.zeros((32, 32, 3), np.uint8))
    os.utime(image, ns=(image.stat().st_atime_ns, image.stat().st_mtime_ns + 10**9))
    again = ImageCache(ds, progress=False)
    assert views_hash(ds) == before and again.path != first.path
    assert int(np.asarray(again.array[0]).max()) == 0 and int(np.asarray(first.array[0]).max()) > 0


def test_two_jobs_building_one_cache_take_turns(tmp_path):
    import threading

    ds = make_toy_dataset(tmp_path / "d", 40, seed=2, size=32)
    results, errors = [], []

    def job():
        try:
            results.append(ImageCache(ds, size=24, progress=False).path)
        except Exception as exc:  # noqa: BLE001 - the test reports any failure
            errors.append(exc)

    threads = [threading.Thread(target=job) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(results)) == 1 and results[0].is_file()


def test_views_with_null_ids_status_or_images_are_refused(tmp_path):
    ds = make_toy_dataset(tmp_path / "d", 6, seed=2, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    for col, match in (("status", "have no status"), ("view_id", "have no view_id"), ("image", "have no image")):
        bad = views.copy()
        bad[col] = bad[col].astype("string")
        bad.loc[bad.index[bad["status"] == "ok"][0], col] = None
        bad.to_parquet(ds / "views.parquet")
        with pytest.raises(InputError, match=match):
            read_views(ds)
    dup = views.copy()
    dup.loc[1, "view_id"] = dup.loc[0, "view_id"]
    dup.to_parquet(ds / "views.parquet")
    with pytest.raises(InputError, match="view_id is not unique"):
        read_views(ds)


def _interrupted_cache_build(tmp_path, monkeypatch, after: int):
    """A 30-view toy dataset whose 32 px cache build (chunks of 8) was Ctrl-C'd after ``after`` decodes."""
    ds = make_toy_dataset(tmp_path / "d", 30, seed=4, size=32)
    monkeypatch.setattr(reader, "_CHUNK", 8)
    real, calls = reader.decode_image, []

    def dies(path, size=None):
        calls.append(path)
        if len(calls) > after:
            raise KeyboardInterrupt
        return real(path, size)

    monkeypatch.setattr(reader, "decode_image", dies)
    with pytest.raises(KeyboardInterrupt):
        ImageCache(ds, size=32, progress=False, workers=1)
    monkeypatch.setattr(reader, "decode_image", real)
    return ds, real


def test_an_interrupted_cache_build_resumes(tmp_path, monkeypatch):
    ds, real = _interrupted_cache_build(tmp_path, monkeypatch, after=20)
    assert not list((ds / ".cache").glob("*.npy"))  # nothing under the final name
    record = next((ds / ".cache").glob("*.progress.json"))
    assert json.loads(record.read_text())["done"] == 16
    counted = []
    monkeypatch.setattr(reader, "decode_image", lambda p, s=None: counted.append(p) or real(p, s))
    resumed = ImageCache(ds, size=32, progress=False, workers=1)
    n = len(resumed)
    assert len(counted) == n - 16  # only what was not done yet
    fresh = ImageCache(ds, progress=False, cache_dir=tmp_path / "fresh")
    assert np.array_equal(resumed.array, fresh.array)


def test_an_interrupted_cache_build_of_an_older_dataset_version_is_removed(tmp_path, monkeypatch):
    # A build interrupted before the dataset changed (an image rewritten) is never resumed: its .partial,
    # as large as the whole cache, and its progress record stayed beside the new cache for good.
    import os

    ds, _ = _interrupted_cache_build(tmp_path, monkeypatch, after=10)
    assert len(list((ds / ".cache").glob("*.partial"))) == 1
    image = ds / pd.read_parquet(ds / "views.parquet")["image"].iloc[0]
    os.utime(image, ns=(image.stat().st_atime_ns, image.stat().st_mtime_ns + 10**9))  # the images changed
    cache = ImageCache(ds, size=32, progress=False, workers=1)
    left = sorted(p.name for p in (ds / ".cache").iterdir() if not p.name.endswith(".lock"))
    assert left == [cache.path.name]


def test_resize_images_keeps_same_size_and_shapes():
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (2, 3, 40, 40), dtype=np.uint8)
    assert resize_images(imgs, 40) is imgs
    assert resize_images(imgs, 20).shape == (2, 3, 20, 20)
    assert resize_images(imgs[0], 64).shape == (3, 64, 64)


def test_label_values_outside_the_format_are_refused(tmp_path):
    # An unknown written as -1 (or 0 lanes) instead of null was read as a known label: training learnt it.
    ds = make_toy_dataset(tmp_path / "d", 12, seed=1, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    ok = views.index[views["status"] == "ok"]
    bad = views.copy()
    bad.loc[ok[:2], "wrong_way"] = -1
    bad.loc[ok[1], "num_lanes"] = 0
    bad.to_parquet(ds / "views.parquet")
    first = views.at[ok[0], "view_id"]
    with pytest.raises(InputError, match=rf"views.parquet: label values outside the format: 1 num_lanes not 1, 2 or 3 "
                                         rf"\(first: view {views.at[ok[1], 'view_id']} = 0\); 2 wrong_way not 0/1 "
                                         rf"\(first: view {first} = -1\); an unknown label must be null"):
        read_views(ds)
    read_views(ds, tasks=("heading_angle",))  # only the tasks asked for are checked
    bad = views.copy()
    bad.loc[views["status"] != "ok", "wrong_way"] = -1  # rows without labels are never read
    bad.to_parquet(ds / "views.parquet")
    read_views(ds)
