"""Review s21c: regressions of the one-job-at-a-time locks (afford._io.job_lock, aeb16d8).

Each test shows a command that worked before aeb16d8 (checked against a worktree of aeb16d8~1) and
now fails, or a lock taken after the first write of the output it guards.
"""

from __future__ import annotations

import errno
import sys
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from afford._errors import AffordError  # noqa: E402
from osm_fixtures import OsmBuilder, view  # noqa: E402


def _osm(tmp_path: Path) -> Path:
    b = OsmBuilder()
    b.node("s", 0, -100), b.node("j", 0, 0), b.node("n", 0, 100), b.node("e", 100, 0)
    b.way(1, ["s", "j", "n"], highway="residential", lanes="2")
    b.way(2, ["j", "e"], highway="residential", oneway="yes")
    return b.write(tmp_path / "map.osm")


# ------------------------------------------------------------------------ label: a new output folder
def test_label_table_into_a_folder_that_does_not_exist_yet_is_written(tmp_path):
    """check_table_path accepts a file "in a folder that exists or can be created", and atomic_path
    creates it; job_lock now opens ``<folder>/.labels.csv.lock`` before anything made the folder:
    ``InputError: .../.labels.csv.lock: cannot create a lock file (No such file or directory)``.
    (aeb16d8~1 wrote the file.)"""
    from afford.label.io import read_label_config, write_label_table

    labels = pd.DataFrame({"view_id": ["a"], "status": ["ok"], "heading_angle_deg": [1.5]})
    out = tmp_path / "new" / "sub" / "labels.csv"
    write_label_table(labels, out, config={"label": {"x": 1}})
    assert pd.read_csv(out)["view_id"].tolist() == ["a"]
    assert read_label_config(out)["label"] == {"x": 1}


def test_afford_label_out_in_a_new_folder_is_not_refused_after_the_whole_labelling_run(tmp_path, capsys):
    """The CLI: the labelling runs to the end, then the write is refused (exit 2), so the run is lost."""
    from afford.cli import main

    views = tmp_path / "views.csv"
    pd.DataFrame([view("a", 1.5, -20, 0.0, 0.0)]).to_csv(views, index=False)
    out = tmp_path / "labels" / "sf.csv"
    code = main(["label", "--osm", str(_osm(tmp_path)), "--views", str(views), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert out.is_file()


# ------------------------------------------------------------- a file system whose flock is refused
def _flock_unsupported(monkeypatch):
    import fcntl

    def refuse(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")  # NFS without lockd; Lustre noflock gives ENOSYS

    monkeypatch.setattr(fcntl, "flock", refuse)


def test_label_write_on_a_file_system_without_flock_is_not_a_bare_oserror(tmp_path, monkeypatch):
    """job_lock degrades to no lock without fcntl and on a folder it cannot write, but an flock the file
    system refuses (ENOLCK, ENOSYS, EOPNOTSUPP) escapes as an OSError without a file name, which the
    CLI re-raises as a traceback: every build-dataset, split, train, evaluate and label there fails
    where it worked before aeb16d8."""
    from afford.label.io import write_label_table

    _flock_unsupported(monkeypatch)
    labels = pd.DataFrame({"view_id": ["a"], "status": ["ok"]})
    try:
        write_label_table(labels, tmp_path / "labels.csv")
    except AffordError:
        return  # one clear line is acceptable too
    except OSError as exc:
        pytest.fail(f"bare {type(exc).__name__}: {exc} (filename {exc.filename!r}: the CLI prints a traceback)")
    assert (tmp_path / "labels.csv").is_file()


def test_split_on_a_file_system_without_flock_is_not_a_bare_oserror(tmp_path, monkeypatch):
    from afford.dataset.split import SplitConfig, split_dataset
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "toy", 60, seed=1, size=16)
    _flock_unsupported(monkeypatch)
    try:
        split_dataset(ds, SplitConfig(by="random", buffer_m=0.0))
    except AffordError:
        return
    except OSError as exc:
        pytest.fail(f"bare {type(exc).__name__}: {exc} (filename {exc.filename!r}: the CLI prints a traceback)")


# ------------------------------------------------------------------------ train: refused input
def test_train_refused_for_a_missing_dataset_leaves_no_run_folder(tmp_path, capsys):
    """`afford train NO_SUCH_DATASET --out run` is refused (exit 2), and now leaves ``run/`` holding
    ``.train.lock`` (train() makes the folder before it looks at the dataset). aeb16d8~1 left nothing,
    as every refused command here does (test_cli: "--panoramas 0 left a dataset folder behind").
    Fails at HEAD 6eb3474; an uncommitted change to train/loop.py in the shared tree (rmtree of a folder
    it created holding only the lock) already makes it pass: kept as a guard."""
    from afford.cli import main

    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "no-such-dataset"), "--out", str(out), "--device", "cpu"]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().err
    assert not out.exists(), f"left behind: {sorted(p.name for p in out.iterdir())}"


# ----------------------------------------------------------- split --into: the copy before the lock
def test_split_into_a_copy_beside_another_split_into_it_is_not_a_bare_file_not_found(tmp_path, monkeypatch):
    """Two `afford split DS --into COPY` at once (two fold jobs given one --into by mistake).

    ``_light_copy`` writes COPY/dataset.json through a temporary file *before* ``_write_split`` takes
    COPY/.split.lock, and the job holding the lock starts with ``remove_stale_temps(COPY, (...,
    "dataset.json"))``: it deletes the other job's live ``.dataset.json.XXXX.tmp``, which then dies
    with ``FileNotFoundError`` at its rename instead of being refused with one line (or finishing)."""
    import shutil

    import afford.dataset.split as split_mod
    from afford.dataset.split import SplitConfig, split_dataset
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "toy", 60, seed=1, size=16)
    copy = tmp_path / "fold0"
    cfg = SplitConfig(by="random", buffer_m=0.0)
    split_dataset(ds, cfg, into=copy)  # an existing split copy

    b_copying, a_done = threading.Event(), threading.Event()
    real_copyfile = shutil.copyfile

    def copyfile(src, dst, *args, **kwargs):
        result = real_copyfile(src, dst, *args, **kwargs)
        if threading.current_thread().name == "job-B" and Path(dst).parent == copy:
            b_copying.set()  # B's dataset.json is in its temporary file, not yet renamed
            a_done.wait(10)
        return result

    monkeypatch.setattr(split_mod.shutil, "copyfile", copyfile)
    outcome: dict[str, object] = {}

    def run(name, fn):
        def go():
            try:
                outcome[name] = fn()
            except BaseException as exc:  # noqa: BLE001 - reported below
                outcome[name] = exc
        return threading.Thread(target=go, name=f"job-{name}", daemon=True)

    tb = run("B", lambda: split_dataset(ds, cfg, into=copy))
    tb.start()
    assert b_copying.wait(30), f"job B never copied dataset.json: {outcome.get('B')!r}"
    ta = run("A", lambda: split_dataset(ds, SplitConfig(by="random", buffer_m=0.0, seed=1), into=copy))
    ta.start()
    ta.join(30)
    a_done.set()
    tb.join(30)
    assert not ta.is_alive() and not tb.is_alive(), "a job hangs"
    for who in ("A", "B"):
        got = outcome[who]
        if isinstance(got, BaseException) and not isinstance(got, AffordError):
            raise AssertionError(f"job {who}: {type(got).__name__}: {got}") from got
    assert not all(isinstance(outcome[w], BaseException) for w in ("A", "B")), outcome
    assert (copy / "dataset.json").is_file()
    assert not list(copy.glob(".*.tmp"))


# ------------------------------------------------------------ match change (fcc8714): a guard
def test_views_without_travel_heading_rank_roads_by_camera_alignment_alone(tmp_path):
    """Guard (passes): without a travel heading nothing is 'against', and off_axis is a step of the
    alignment itself, so the ranking is the old one (checked on 20,000 SF views against fcc8714~1:
    every label identical)."""
    from afford.label import label_views
    from afford.osm import RoadNetwork

    net = RoadNetwork.from_file(_osm(tmp_path))
    rows = [view("cam_north", 1.0, -2.0, 0.0), view("cam_east", 1.0, -2.0, 80.0),
            view("cam_south", 1.0, -2.0, 180.0)]
    f = label_views(net, pd.DataFrame(rows)).set_index("view_id")
    assert f.loc["cam_north", "way_id"] == 1 and f.loc["cam_south", "way_id"] == 1
    assert f.loc["cam_east", "way_id"] == 2
    assert np.isclose(f.loc["cam_east", "heading_angle_deg"], -10.0)
