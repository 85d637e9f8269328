"""Review s21b: interruption and resume of the long-running commands, killed at deterministic points.

A "kill" here is ``os._exit`` inside a monkeypatched call of a child process (what SIGKILL leaves:
no exception handler runs), then the same work is rerun to completion and the folder is checked for
orphaned temporary files (``afford._io.remove_stale_temps``: "a rerun after a kill leaves no orphan").
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from afford.cli import main
from afford.dataset.synthetic import make_toy_dataset

sys.path.insert(0, str(Path(__file__).parent))


def _killed_child(code: str, cwd: Path) -> int:
    """Run ``code`` in a fresh interpreter (it ends itself with ``os._exit(9)`` at the hooked point)."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, capture_output=True, text=True,
                          timeout=120)
    return proc.returncode


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob(".*.tmp"))


def test_split_into_rerun_after_a_kill_copying_dataset_json_leaves_no_temp(tmp_path):
    """``afford split DS --into COPY`` killed while copying dataset.json into COPY: the rerun completes
    but the kill's ``.dataset.json.*.tmp`` stays in COPY forever (``_write_split`` only removes the
    temps of views.parquet and split.json; ``_light_copy`` writes dataset.json through atomic_path)."""
    ds = make_toy_dataset(tmp_path / "ds", 24, seed=1, size=32)
    into = tmp_path / "fold0"
    rc = _killed_child(f"""
        import os, shutil, sys
        real = shutil.copyfile
        def copyfile(src, dst, *a, **k):
            if ".dataset.json." in str(dst):
                os._exit(9)  # killed in the middle of the copy
            return real(src, dst, *a, **k)
        shutil.copyfile = copyfile
        from afford.cli import main
        sys.exit(main(["split", {str(ds)!r}, "--into", {str(into)!r}]))
    """, tmp_path)
    assert rc == 9 and _temps(into), "the hook did not fire"
    assert main(["split", str(ds), "--into", str(into)]) == 0  # the same command, to completion
    assert (into / "dataset.json").is_file() and (into / "views.parquet").is_file()
    assert _temps(into) == []


def test_image_cache_rebuild_after_a_kill_writing_its_progress_record_leaves_no_temp(tmp_path):
    """The image cache (``afford train``'s first step) killed while writing ``<cache>.progress.json``:
    the rerun builds the cache, but the kill's ``.images_*px_*.npy.progress.json.*.tmp`` is never removed
    (neither ``_build`` nor ``_remove_stale`` looks for atomic-write temps in ``.cache/``)."""
    ds = make_toy_dataset(tmp_path / "ds", 20, seed=3, size=32)
    rc = _killed_child(f"""
        import json, os
        real = json.dump
        def dump(obj, f, *a, **k):
            if "progress.json" in str(getattr(f, "name", "")):
                os._exit(9)  # killed while recording the progress of the build
            return real(obj, f, *a, **k)
        json.dump = dump
        from afford.dataset.reader import ImageCache
        ImageCache({str(ds)!r}, size=32, progress=False)
    """, tmp_path)
    cache = ds / ".cache"
    assert rc == 9 and _temps(cache), "the hook did not fire"
    from afford.dataset.reader import ImageCache

    built = ImageCache(ds, size=32, progress=False)  # the rerun
    assert built.array.shape[0] == len(built.views)
    assert _temps(cache) == []


def test_ctrl_c_during_the_final_sidecar_write_is_recorded_as_interrupted(tmp_path, monkeypatch):
    """crawl()'s docstring: "Whatever ends the run, DIR/crawl.json records how (status: ...
    interrupted for Ctrl-C ...)". A Ctrl-C that lands in the ``finally``'s ``write_sidecars`` (the last
    write of every crawl; seconds long for a large one) skips the summary: crawl.json keeps
    ``"status": "running"`` and panoramas.csv is missing although every image was saved."""
    import importlib

    crawl_mod = importlib.import_module("afford.imagery.crawl")
    from test_crawl import build_grid_source

    real = crawl_mod.write_sidecars
    calls = []

    def interrupted_write(state):
        calls.append(1)
        if len(calls) == 1:  # the crawl is short: its first sidecar write is the final one
            raise KeyboardInterrupt
        return real(state)

    monkeypatch.setattr(crawl_mod, "write_sidecars", interrupted_write)
    out = tmp_path / "crawl"
    with pytest.raises(KeyboardInterrupt):
        crawl_mod.crawl(build_grid_source(2, 3, missing=()), out, seeds=["g_0_0"])
    assert len(list((out / "panos").glob("*.jpg"))) == 6  # the crawl itself had finished
    summary = json.loads((out / "crawl.json").read_text(encoding="utf-8"))
    assert summary["status"] == "interrupted", summary["status"]
