"""The benchmarks' bookkeeping (bench/): which rows they run and the counts their rates use. Never timings."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _bench(name: str):
    """Import ``bench/<name>.py`` (bench is a folder of scripts, not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_label_bench_says_why_a_map_is_skipped(tmp_path, monkeypatch):
    bench_label = _bench("bench_label")
    monkeypatch.setattr(bench_label, "SHARED", tmp_path)
    maps, skipped = bench_label._maps()
    assert "San Francisco (Overpass 8)" not in maps
    assert any("San Francisco" in why and str(tmp_path) in why for why in skipped)
    assert len(maps) + len(skipped) == 2  # every map is either labelled or named as skipped


def test_label_bench_finds_the_shared_map(tmp_path, monkeypatch):
    bench_label = _bench("bench_label")
    sf = tmp_path / "osm-bayarea-osmnx-fixtures" / "overpass" / "overpass-response-8.json.gz"
    sf.parent.mkdir(parents=True)
    sf.write_bytes(b"")
    monkeypatch.setattr(bench_label, "SHARED", tmp_path)
    maps, skipped = bench_label._maps()
    assert maps["San Francisco (Overpass 8)"] == sf
    assert not any("San Francisco" in why for why in skipped)


def test_epoch_bench_counts_the_images_afford_train_steps_over(tmp_path, monkeypatch):
    """afford_rate's count (every train row of the second epoch but its first batch) is what the loop trains."""
    import afford.train.loop as loop
    from afford.dataset.synthetic import make_toy_dataset

    bench_epoch = _bench("bench_epoch")
    monkeypatch.setattr(bench_epoch, "SIZE", 64)  # small and quick: the counts do not depend on them
    monkeypatch.setattr(bench_epoch, "BATCH", 8)
    dataset = make_toy_dataset(tmp_path / "views", 60, seed=0, size=64)
    n_train = len(bench_epoch._train_rows(dataset)[2])
    seen: dict[int, list[int]] = {}
    real = loop._epoch_batches

    def recording(train_rows, epoch, *args):
        for b, rows in real(train_rows, epoch, *args):
            seen.setdefault(epoch, []).append(len(rows))
            yield b, rows

    monkeypatch.setattr(loop, "_epoch_batches", recording)
    counted = {}
    monkeypatch.setattr(bench_epoch, "_rate", lambda stamps, per_epoch, images: counted.update(images=images) or 1.0)
    _, per_epoch = bench_epoch.afford_rate(dataset, tmp_path / "run", n_train=n_train)
    assert per_epoch == len(seen[1]) > 1
    assert counted["images"] == sum(seen[1][1:])  # the images trained between the epoch's first and last step


def test_train_bench_compares_paper_at_afford_nets_batch(monkeypatch):
    """The equal-batch check trains paper at afford-net's batch on both paths and divides the matching rates."""
    import io

    from rich.console import Console

    bench_train = _bench("bench_train")
    calls = []

    def fake_rate(name, size, batch, steps, *, channels_last, bf16, **kw):
        calls.append((name, size, batch, channels_last, bf16))
        return 2.0 if not bf16 else 4.0

    monkeypatch.setattr(bench_train, "train_rate", fake_rate)
    buf = io.StringIO()
    bench_train._paper_at_equal_batch(Console(file=buf, width=300), {("afford-net", "eager"): 200.0,
                                                                    ("afford-net", "optimized"): 400.0}, True, True)
    batch = bench_train.PLAN["afford-net"]["full"][0]
    assert calls == [("paper", 227, batch, False, False), ("paper", 227, batch, True, True)]
    text = buf.getvalue()
    assert f"at equal batch {batch}" in text and "afford-net is 100x faster" in text and text.count("met") == 2


def test_osm_bench_reads_the_same_roads_each_way():
    import io

    from rich.console import Console

    console = Console(file=io.StringIO(), width=200)
    _bench("bench_osm").run(console, quick=True)
    text = console.file.getvalue()
    assert "9,650 ways, 262 km of road" in text and "965 ways kept" in text
    assert "7,250 ways (no highway=service), no graph" in text  # the two readers' counts side by side
    assert "failed" not in text and "not finished" not in text
