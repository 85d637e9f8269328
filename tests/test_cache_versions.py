"""Review s21 (training data path and loop bookkeeping): failing tests for the bugs found.

Tiny generated datasets (afford.dataset.synthetic.make_toy_dataset) and the 32 px afford-net only.
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

import afford.dataset.reader as reader
from afford._errors import InputError
from afford.dataset.reader import ImageCache, decode_image
from afford.dataset.synthetic import make_toy_dataset
from afford.train import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(**kw) -> TrainConfig:
    base = {"model": "afford-net", "input_size": 32, "epochs": 2, "batch_size": 8, "lr": 1e-3, "seed": 0,
            "deterministic": True, "checkpoint_every": 0, "checkpoint_minutes": 0, "augment": "none"}  # fmt: skip
    return TrainConfig(**{**base, **kw})


def _touch_later(path) -> None:
    """Make ``path`` look edited in place (same bytes, a later mtime): a new image-cache version."""
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


# ----------------------------------------------------------------------------- image cache: stale-file cleanup


def test_a_newer_cache_version_does_not_break_a_running_training_with_workers(tmp_path):
    """A job that builds a new cache version deletes the older one of the same size by name
    (reader.py:300-303) while another training still uses it: that training's DataLoader workers
    re-open the cache BY PATH at every epoch (loop.py _CachedBatches.__getitem__), so its next epoch
    dies with FileNotFoundError. (The main process survives because its memmap holds the inode.)"""
    ds = make_toy_dataset(tmp_path / "d", 30, seed=4, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    first_image = ds / views.loc[views["status"] == "ok", "image"].iloc[0]

    def another_job_builds_a_new_version(step: int) -> None:
        if step == 1:  # e.g. the dataset's images were re-made and a second job started on it
            _touch_later(first_image)
            ImageCache(ds, size=32, progress=False, workers=1)

    result = train(ds, _cfg(workers=1), tmp_path / "run", progress=False, on_step=another_job_builds_a_new_version)
    assert result.epochs_done == 2


def test_a_concurrent_build_of_another_version_keeps_this_builds_partial_file(tmp_path, monkeypatch):
    """Two versions of one dataset built at once hold different lock files, so they do not take turns;
    the one that finishes first deletes the other's ``.partial`` as stale, and the other's final
    ``os.replace(partial, path)`` (reader.py:296) raises FileNotFoundError: a traceback, the whole
    decode lost. Expected: both builds complete (the docs promise concurrent jobs are safe)."""
    ds = make_toy_dataset(tmp_path / "d", 10, seed=4, size=32)
    views = reader.read_views(ds, tasks=())
    other_version = views.iloc[:-1]  # other ok rows: another cache key of the same size
    calls = []

    def decode(path, size=None):
        calls.append(path)
        if len(calls) == 1:  # while this build runs, the other job's build starts and finishes
            ImageCache(ds, size=32, views=other_version, progress=False, workers=1)
        return decode_image(path, size)

    monkeypatch.setattr(reader, "decode_image", decode)
    cache = ImageCache(ds, size=32, views=views, progress=False, workers=1)
    ok = views[views["status"] == "ok"]
    assert cache.path.is_file() and cache.array.shape == (len(ok), 3, 32, 32)
    assert np.array_equal(cache.array[0], decode_image(ds / ok["image"].iloc[0], 32))


# ----------------------------------------------------------------------------- the last (only) batch


def test_a_train_split_of_one_labelled_view_is_a_clear_error_not_a_traceback(tmp_path):
    """One labelled train view: _n_batches gives one batch of ONE row and afford-net's BatchNorm raises
    ``ValueError: Expected more than 1 value per channel when training``, which the CLI does not catch
    (a traceback, not one line and exit 2). _split_rows refuses a split with 0 usable rows with one clear
    line; a split of 1 cannot train either (e.g. a single-task distance run on a small dataset with one
    intersection ahead in train). Either a clear InputError or a run that trains passes."""
    ds = make_toy_dataset(tmp_path / "d", 16, seed=1, size=32)
    views = pd.read_parquet(ds / "views.parquet")
    ok = views.index[views["status"] == "ok"]
    views["split"] = "val"
    views.loc[ok[0], "split"] = "train"
    views.to_parquet(ds / "views.parquet", index=False)
    try:
        result = train(ds, _cfg(epochs=1), tmp_path / "run", progress=False)
    except InputError as exc:  # the fix of choice: one line naming views.parquet and the train split
        assert "train" in str(exc) and "\n" not in str(exc)
        return
    except ValueError as exc:  # the bug: BatchNorm's error escapes (the CLI shows a traceback)
        pytest.fail(f"traceback instead of one clear line: {type(exc).__name__}: {exc}")
    assert result.epochs_done == 1
