"""Review s21 of the benchmarks (bench/): each compared path must do the same work on the same machine,
and each printed label must say what was measured. Never timings."""

from __future__ import annotations

import io
import os
import re
import sys

import pytest
import torch

from test_bench import _bench


def test_epoch_bench_trains_afford_on_the_same_device_as_the_per_item_loop(tmp_path, monkeypatch):
    """The per-item loop always trains on the CPU (no .to(device) anywhere); the table is titled with the
    CPU's core count. ``afford_rate`` passes TrainConfig(device="auto") to ``afford train``, which picks CUDA
    whenever one is present (afford.train.loop: ``device == "auto" and torch.cuda.is_available()``), so on a
    GPU machine `make bench` compares GPU training against the CPU loop and prints it as a CPU result."""
    bench_epoch = _bench("bench_epoch")
    seen = {}

    def fake_train(dataset, config, out, *, on_step=None, **kwargs):
        seen["config"] = config
        for step in range(1, 9):  # two epochs of four steps
            on_step(step)

    monkeypatch.setattr(bench_epoch, "train", fake_train)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a machine with a GPU
    bench_epoch.afford_rate(tmp_path, tmp_path / "run", n_train=4 * bench_epoch.BATCH)
    device = seen["config"].device
    # the same resolution afford.train.loop makes of the config's device
    on_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    assert not on_cuda, f"afford train runs on CUDA (device={device!r}) while the per-item loop runs on the CPU"


def test_dataset_bench_title_names_the_cores_the_build_ran_on(tmp_path, monkeypatch):
    """The SF build table's title says '2 cores' whatever the machine: on a 16-core machine (OpenCV set to
    16 threads by bench/run.py, the process free to use every core) it still prints '2 cores'."""
    bench_dataset = _bench("bench_dataset")
    shared = tmp_path / "shared"
    (shared / "gsv-sf-mapnet-seff-xiao-2016").mkdir(parents=True)
    osm = shared / "osm-bayarea-osmnx-fixtures" / "overpass" / "overpass-response-8.json.gz"
    osm.parent.mkdir(parents=True)
    osm.write_bytes(b"")
    monkeypatch.setattr(bench_dataset, "SHARED", shared)

    machine = {"cores": set(range(16))}  # a 16-core machine
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    if hasattr(os, "sched_getaffinity"):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(machine["cores"]))
        monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: machine.update(cores=set(cores)))

    class FakeSource:
        def __init__(self, folder):
            self.panos = list(range(40))

        def __len__(self):
            return len(self.panos)

        def __iter__(self):
            return iter(self.panos)

    during = {}

    def fake_build(source, network, out, config):
        during["cores"] = len(machine["cores"])  # the cores the build may run on
        return type("R", (), {"panoramas": len(source), "views": len(source) * config.n_views})()

    monkeypatch.setattr(bench_dataset.RoadNetwork, "from_file", staticmethod(lambda path: None))
    monkeypatch.setattr(bench_dataset, "LocalFolderSource", FakeSource)
    monkeypatch.setattr(bench_dataset, "build_dataset", fake_build)
    monkeypatch.setattr(bench_dataset, "_naive", lambda panos, network, out, config: 1.0)
    from rich.console import Console

    console = Console(file=io.StringIO(), width=400)
    bench_dataset.run(console, quick=True)
    text = console.file.getvalue()
    claimed = re.search(r"(\d+) cores", text)
    assert claimed is not None, text
    assert int(claimed.group(1)) == during["cores"], f"title says {claimed.group(0)!r}, the build ran on {during['cores']}"


def test_label_bench_osmnx_route_pays_no_per_view_pandas_indexing(tmp_path, monkeypatch):
    """The osmnx competitor ('the way a careful osmnx user would compute them') reads each view's headings
    with ``views["heading_deg"].iat[i]`` (a new Series per access, ~13 us) and each edge's end nodes with
    ``edges.index[e][0]`` / ``[1]`` (MultiIndex lookups, ~6 us), ~30 us per view of a ~230 us view: pandas
    overhead no careful user pays and afford's vectorized route does not either, so it inflates the printed
    speed-up (README: 27x / 23x against the >= 20x target). The count of such calls must not grow with views."""
    pytest.importorskip("osmnx")
    import pandas as pd

    from afford.osm import RoadNetwork
    from osm_fixtures import OsmBuilder

    bench_label = _bench("bench_label")
    b = OsmBuilder()
    b.node("s", 0, -150), b.node("j", 0, 0), b.node("n", 0, 150), b.node("w", -150, 0), b.node("e", 150, 0)
    b.way(1, ["s", "j", "n"], highway="residential", lanes="2")
    b.way(2, ["w", "j", "e"], highway="residential")
    net = RoadNetwork.from_file(b.write(tmp_path / "plus.osm"), buildings=False)
    xml = bench_label._drivable_xml(net, tmp_path / "drive.osm")

    calls = {"n": 0}

    def counting(real):
        def wrapper(self, key):
            if sys._getframe(1).f_code.co_name == "_osmnx_route":
                calls["n"] += 1
            return real(self, key)

        return wrapper

    monkeypatch.setattr(pd.DataFrame, "__getitem__", counting(pd.DataFrame.__getitem__))
    monkeypatch.setattr(pd.MultiIndex, "__getitem__", counting(pd.MultiIndex.__getitem__))
    counts = {}
    for n in (10, 60):
        calls["n"] = 0
        views = bench_label._views(net, n, seed=0)
        _, _, labels = bench_label._osmnx_route(xml, views, net.frame)
        assert len(labels) == n and (labels["status"] == "ok").sum() > n // 2  # the views did get labelled
        counts[n] = calls["n"]
    assert counts[60] - counts[10] < 10, f"pandas lookups in the per-view loop: {counts} for 10 / 60 views"
