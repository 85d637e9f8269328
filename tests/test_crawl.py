"""The resumable breadth-first crawl: order, max, kill-and-resume, state checks, sidecars.

Runs on the real San Francisco link graph (``index.csv`` of Seff & Xiao's
panoramas, read from ../shared at test time) and on small seeded graphs made here.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from afford._errors import AuthError, HTTPStatusError, InputError, NetworkError
from afford.imagery.base import PanoLink, Panorama
from afford.imagery.crawl import (
    SIDECAR_COLUMNS,
    CrawlConfig,
    CrawlHooks,
    CrawlState,
    GraphSource,
    ImageRejected,
    crawl,
    format_links,
    iter_bfs,
)

TESTS = Path(__file__).resolve().parent
SF_SEED = "-00M3CnqY69qU7yFAjhHrQ"


class Killed(BaseException):
    """Raised from a hook to simulate the process dying at that moment."""


# ----------------------------------------------------------------------------- graphs


def _sf_graph(sf_panos: Path) -> GraphSource:
    """The SF link graph from index.csv; images are the real JPEGs (read, never copied into git)."""
    panos = []
    with open(sf_panos / "index.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            links = []
            for part in filter(None, row["links"].split(";")):
                pid, yaw, *street = part.split("@")
                links.append(PanoLink(pid, float(yaw), "@".join(street)))
            image = sf_panos / "panos" / f"{row['pano_id']}.jpg"
            panos.append(Panorama(row["pano_id"], float(row["lat"]), float(row["lng"]), float(row["pano_yaw_deg"]),
                                  "local", load_image=lambda: None, capture_date=row["image_date"],
                                  links=tuple(links), extra={"image": str(image)}))
    return GraphSource.from_panoramas(panos)


def _image(seed: int, h: int = 16) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 220, size=3, dtype=np.uint8)
    img = np.broadcast_to(base, (h, 2 * h, 3)).copy()
    img[:, : h // 2] = 255 - base  # some structure, never black
    return img


def build_grid_source(rows: int = 5, cols: int = 6, *, missing: tuple[str, ...] = ("g_2_3",)) -> GraphSource:
    """A seeded grid street graph: each node links to its 4 neighbours; ``missing`` ids are linked but absent."""
    panos = []
    for r in range(rows):
        for c in range(cols):
            pid = f"g_{r}_{c}"
            if pid in missing:
                continue
            links = []
            for dr, dc, yaw in ((-1, 0, 0.0), (0, 1, 90.0), (1, 0, 180.0), (0, -1, 270.0)):
                if 0 <= r + dr < rows and 0 <= c + dc < cols:
                    links.append(PanoLink(f"g_{r + dr}_{c + dc}", yaw, f"Street {r + dr}"))
            img = _image(r * cols + c)
            panos.append(Panorama(pid, 45.0 + r * 1e-4, 7.0 + c * 1e-4, (r * 37 + c * 11) % 360, "grid",
                                  load_image=lambda img=img: img, capture_date="2020-05", links=tuple(links)))
    return GraphSource.from_panoramas(panos)


def _hop_levels(source: GraphSource, seed: str) -> dict[str, int]:
    """Shortest hop count from ``seed`` over links (an independent BFS for checking)."""
    level = {seed: 0}
    queue = deque([seed])
    while queue:
        pid = queue.popleft()
        pano = source.panoramas.get(pid)
        for link in pano.links if pano else ():
            if link.pano_id not in level:
                level[link.pano_id] = level[pid] + 1
                queue.append(link.pano_id)
    return level


def _state(out: Path) -> tuple[list[tuple[str, int, str]], list[tuple[str, int]]]:
    db = sqlite3.connect(out / "crawl_state.sqlite")
    try:
        order = db.execute("SELECT id, level, status FROM items ORDER BY seq").fetchall()
        done = db.execute("SELECT id, level FROM items WHERE status='done' ORDER BY done_seq").fetchall()
    finally:
        db.close()
    return order, done


# ----------------------------------------------------------------------------- the real SF graph


@pytest.fixture(scope="module")
def sf_graph(sf_panos: Path) -> GraphSource:
    return _sf_graph(sf_panos)


def test_sf_bfs_is_breadth_first_and_respects_max(sf_graph: GraphSource, tmp_path: Path):
    report = crawl(sf_graph, tmp_path, seeds=[SF_SEED], config=CrawlConfig(max_panos=60))
    assert report.done == 60 and report.stopped == "max_panos"
    order, done = _state(tmp_path)
    ids = [i for i, _, _ in order]
    assert len(ids) == len(set(ids))  # each id known (and visited) once
    levels = [lvl for _, lvl in done]
    assert levels == sorted(levels) and levels[0] == 0 and max(levels) >= 3
    hops = _hop_levels(sf_graph, SF_SEED)
    assert all(hops[i] == lvl for i, lvl, _ in order)  # every level is the true shortest hop count
    processed = [row for row in order if row[2] != "pending"]
    assert [lvl for _, lvl, _ in processed] == sorted(lvl for _, lvl, _ in processed)
    # the same walk as the in-memory BFS, and every saved file is the original image
    expected = [p.pano_id for p in iter_bfs(sf_graph.resolve, [SF_SEED], max_panos=60)]
    assert [i for i, _ in done] == expected
    first = done[5][0]
    assert (tmp_path / "panos" / f"{first}.jpg").read_bytes() == Path(sf_graph.panoramas[first].extra["image"]).read_bytes()
    # links to panoramas outside the folder are recorded as not found, not crashed on
    assert report.failed_by_reason.get("not_found", 0) == report.failed


@pytest.mark.parametrize("when, k", [("after_record", 1), ("after_record", 17), ("after_write", 9), ("after_write", 1)])
def test_sf_killed_then_resumed_equals_uninterrupted(sf_graph: GraphSource, tmp_path: Path, when: str, k: int):
    config = CrawlConfig(max_panos=30)
    crawl(sf_graph, tmp_path / "full", seeds=[SF_SEED], config=config)
    full_order, full_done = _state(tmp_path / "full")

    source = GraphSource(sf_graph.panoramas)
    out = tmp_path / "killed"

    def kill_after_record(pid: str, n: int) -> None:
        if n == k:
            raise Killed

    def kill_after_write(pid: str) -> None:
        if len(source.fetched) == k:
            raise Killed

    hooks = CrawlHooks(after_record=kill_after_record) if when == "after_record" else CrawlHooks(after_write=kill_after_write)
    with pytest.raises(Killed):
        crawl(source, out, seeds=[SF_SEED], config=config, hooks=hooks)
    _, done_before = _state(out)
    assert len(done_before) == (k if when == "after_record" else k - 1)
    report = crawl(source, out, seeds=[SF_SEED], config=config)
    assert _state(out) == (full_order, full_done)
    assert len(source.fetched) == len(set(source.fetched)) == 30  # nothing fetched twice
    assert report.verified_existing == (1 if when == "after_write" else 0)
    statuses = [status for _, _, status in full_order]  # the in-memory counts match the table
    assert (report.done, report.failed, report.pending) == tuple(statuses.count(s) for s in ("done", "failed", "pending"))
    with open(out / "panoramas.csv", newline="") as f:
        assert [r["pano_id"] for r in csv.DictReader(f)] == [i for i, _ in full_done]


# ----------------------------------------------------------------------------- seeded graphs


def test_grid_crawl_levels_sidecar_and_local_reader(tmp_path: Path):
    source = build_grid_source()
    report = crawl(source, tmp_path, seeds=["g_0_0"])
    assert report.stopped == "frontier_empty" and report.done == 29 and report.failed == 1
    assert report.failed_by_reason == {"not_found": 1}
    _, done = _state(tmp_path)
    assert [lvl for _, lvl in done] == sorted(lvl for _, lvl in done)
    assert dict(done) == {k: v for k, v in _hop_levels(source, "g_0_0").items() if k != "g_2_3"}
    with open(tmp_path / "panoramas.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == SIDECAR_COLUMNS
    assert rows[0]["pano_id"] == "g_0_0" and rows[0]["image"] == "panos/g_0_0.jpg"
    assert rows[0]["links"] == "g_0_1@90.00@Street 0;g_1_0@180.00@Street 1"
    summary = json.loads((tmp_path / "crawl.json").read_text())
    assert summary["counts"] == {"done": 29, "failed": 1, "pending": 0} and summary["status"] == "frontier_empty"

    local = pytest.importorskip("afford.imagery.local")
    back = {p.pano_id: p for p in local.LocalFolderSource(tmp_path, format="sidecar")}
    assert len(back) == 29
    g = back["g_1_1"]
    orig = source.panoramas["g_1_1"]
    assert (g.lat, g.lon, g.heading_deg, g.capture_date) == pytest.approx((orig.lat, orig.lon, orig.heading_deg, "2020-05"))
    assert g.source == "grid"  # the sidecar's source column, read back
    assert [(link.pano_id, link.yaw_deg, link.street) for link in g.links] == [
        (link.pano_id, link.yaw_deg, link.street) for link in orig.links]
    assert np.abs(g.load_image().astype(int) - orig.load_image()).max() < 40  # JPEG of the same image


def test_max_can_be_raised_on_a_later_run(tmp_path: Path):
    source = build_grid_source()
    crawl(source, tmp_path / "a", seeds=["g_0_0"], config=CrawlConfig(max_panos=20))
    crawl(source, tmp_path / "b", seeds=["g_0_0"], config=CrawlConfig(max_panos=7))
    report = crawl(source, tmp_path / "b", seeds=["g_0_0"], config=CrawlConfig(max_panos=20))
    assert report.done == 20
    assert _state(tmp_path / "a") == _state(tmp_path / "b")


def test_rejected_images_are_failed_not_saved_and_links_still_followed(tmp_path: Path):
    source = build_grid_source(rows=2, cols=3, missing=())
    black = source.panoramas["g_0_1"]
    source.panoramas["g_0_1"] = Panorama(black.pano_id, black.lat, black.lon, black.heading_deg, "local",
                                         load_image=lambda: np.zeros((16, 32, 3), np.uint8), links=black.links)
    report = crawl(source, tmp_path, seeds=["g_0_1"])
    assert report.failed_by_reason == {"blank_or_partial": 1}
    assert not (tmp_path / "panos" / "g_0_1.jpg").exists()
    assert report.done == 5  # its neighbours were still reached


def test_corrupt_file_left_by_a_kill_is_downloaded_again(tmp_path: Path):
    source = build_grid_source(rows=1, cols=3, missing=())
    (tmp_path / "panos").mkdir(parents=True)
    (tmp_path / "panos" / "g_0_0.jpg").write_bytes(b"\xff\xd8 truncated")
    (tmp_path / "panos" / ".g_0_1.jpg.abc.tmp").write_bytes(b"half")
    report = crawl(source, tmp_path, seeds=["g_0_0"])
    assert report.done == 3 and report.downloaded == 3 and report.verified_existing == 0
    assert not list((tmp_path / "panos").glob(".*.tmp"))


def test_network_outage_stops_and_puts_items_back(tmp_path: Path):
    class Down(GraphSource):
        def fetch_jpeg(self, pano):
            raise NetworkError("Street View failed for x after 3 attempts: HTTP 503")

    source = Down(build_grid_source().panoramas)
    with pytest.raises(NetworkError, match=r"5 items in a row failed .*rerun the same command to resume"):
        crawl(source, tmp_path, seeds=["g_0_0"], config=CrawlConfig(max_network_streak=5))
    order, done = _state(tmp_path)
    assert done == [] and all(status == "pending" for _, _, status in order)
    report = crawl(build_grid_source(), tmp_path, seeds=["g_0_0"])  # the service is back
    assert report.done == 29


def test_failed_items_are_retried_only_when_asked(tmp_path: Path):
    class Flaky(GraphSource):
        broken = True

        def resolve(self, item_id, record=None):
            if item_id == "g_0_1" and self.broken:
                raise ImageRejected("unreadable_metadata: test")
            return super().resolve(item_id, record)

    source = Flaky(build_grid_source(rows=1, cols=3, missing=()).panoramas)
    assert crawl(source, tmp_path, seeds=["g_0_0"]).failed == 1
    source.broken = False
    assert crawl(source, tmp_path, seeds=["g_0_0"]).failed == 1
    report = crawl(source, tmp_path, seeds=["g_0_0"], config=CrawlConfig(retry_failed=True))
    assert (report.done, report.failed) == (3, 0)


def test_a_network_failure_is_retried_by_a_plain_rerun_and_the_graph_behind_it_is_reached(tmp_path: Path):
    class Blip(GraphSource):  # a lookup fails after all its retries, twice (its retry in the run too), then works
        blips = {"g_0_1": 2}

        def resolve(self, item_id, record=None):
            if self.blips.get(item_id, 0) > 0:
                self.blips[item_id] -= 1
                raise NetworkError("Street View failed for x after 5 attempts: timed out after 30 s")
            return super().resolve(item_id, record)

    chain = build_grid_source(rows=1, cols=6, missing=())  # g_0_0 - g_0_1 - ... - g_0_5: all behind g_0_1
    first = crawl(Blip(chain.panoramas), tmp_path, seeds=["g_0_0"])
    assert (first.done, first.failed_by_reason) == (1, {"network": 1})
    report = crawl(GraphSource(chain.panoramas), tmp_path, seeds=["g_0_0"])  # the same command, no --retry-failed
    assert (report.done, report.failed, report.pending) == (6, 0, 0)
    assert [i for i, _ in _state(tmp_path)[1]] == [f"g_0_{c}" for c in range(6)]


@pytest.mark.parametrize("max_panos", [None, 12, 5])  # 5: --max falls inside the blip's own level (2)
def test_a_network_blip_is_retried_before_the_crawl_goes_deeper(tmp_path: Path, max_panos: int | None):
    class Blip(GraphSource):  # one lookup fails after all its retries; the service is fine again at once
        blips = {"g_1_1"}  # level 2 of the grid from g_0_0

        def resolve(self, item_id, record=None):
            if item_id in self.blips:
                self.blips.discard(item_id)
                raise NetworkError("Street View failed for x after 5 attempts: timed out after 30 s")
            return super().resolve(item_id, record)

    grid = build_grid_source()
    config = CrawlConfig(max_panos=max_panos)
    crawl(GraphSource(grid.panoramas), tmp_path / "plain", seeds=["g_0_0"], config=config)
    report = crawl(Blip(grid.panoramas), tmp_path / "blip", seeds=["g_0_0"], config=config)
    assert report.failed_by_reason == ({"not_found": 1} if max_panos is None else {})
    done = _state(tmp_path / "blip")[1]
    assert [lvl for _, lvl in done] == sorted(lvl for _, lvl in done)  # saved level by level, the blip in its own
    assert {i for i, _ in done} == {i for i, _ in _state(tmp_path / "plain")[1]}  # the same set, also under --max
    assert ("g_1_1", 2) in done


def test_an_http_status_error_fails_only_its_item_and_the_crawl_goes_on(tmp_path: Path):
    gone = {"g_0_1", "g_1_0", "g_0_2", "g_1_1", "g_2_0", "g_0_3"}  # the six after the seed: more than the streak

    class Gone(GraphSource):
        def fetch_jpeg(self, pano):
            if pano.pano_id in gone:
                raise HTTPStatusError("Street View answered HTTP 404 for http://x/v1/tile: not found", status_code=404)
            return super().fetch_jpeg(pano)

    source = Gone(build_grid_source().panoramas)
    report = crawl(source, tmp_path, seeds=["g_0_0"], config=CrawlConfig(max_network_streak=5))
    assert report.stopped == "frontier_empty" and report.done == 29 - len(gone)
    assert report.failed_by_reason == {"http_404": 6, "not_found": 1}
    fetched = len(source.fetched)
    again = crawl(source, tmp_path, seeds=["g_0_0"])  # a permanent failure is not retried by a plain rerun
    assert again.failed_by_reason == {"http_404": 6, "not_found": 1} and len(source.fetched) == fetched


def _summary_status(out: Path) -> tuple[str, str | None]:
    summary = json.loads((out / "crawl.json").read_text())
    return summary["status"], summary.get("error")


def test_crawl_json_says_how_the_run_ended(tmp_path: Path):
    class Down(GraphSource):
        def fetch_jpeg(self, pano):
            raise NetworkError("Street View failed for x after 3 attempts: HTTP 503")

    with pytest.raises(NetworkError):
        crawl(Down(build_grid_source().panoramas), tmp_path / "down", seeds=["g_0_0"])
    status, error = _summary_status(tmp_path / "down")
    assert status == "network_error" and "5 items in a row failed" in error

    def ctrl_c(pid: str, n: int) -> None:
        if n == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        crawl(build_grid_source(), tmp_path / "int", seeds=["g_0_0"], hooks=CrawlHooks(after_record=ctrl_c))
    assert _summary_status(tmp_path / "int") == ("interrupted", None)
    assert json.loads((tmp_path / "int" / "crawl.json").read_text())["counts"]["done"] == 3

    class Refused(GraphSource):
        def resolve(self, item_id, record=None):
            raise AuthError("Mapillary rejected the access token; check it (it is not shown here)")

    with pytest.raises(AuthError):
        crawl(Refused(build_grid_source().panoramas), tmp_path / "auth", seeds=["g_0_0"])
    assert _summary_status(tmp_path / "auth") == ("error", "Mapillary rejected the access token; check it (it is not shown here)")

    with pytest.raises(Killed):
        crawl(build_grid_source(), tmp_path / "bug", seeds=["g_0_0"], hooks=CrawlHooks(after_write=lambda pid: _raise(Killed)))
    assert _summary_status(tmp_path / "bug") == ("error", "Killed")

    assert crawl(build_grid_source(), tmp_path / "bug", seeds=["g_0_0"], config=CrawlConfig(max_panos=4)).stopped == "max_panos"
    assert _summary_status(tmp_path / "bug") == ("max_panos", None)


def _raise(exc: type[BaseException]) -> None:
    raise exc


def test_an_out_folder_that_is_a_file_is_a_clear_error(tmp_path: Path):
    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    with pytest.raises(InputError, match=r"afile.txt: exists and is not a folder; .* choose another --out"):
        crawl(build_grid_source(), afile, seeds=["g_0_0"])
    with pytest.raises(InputError, match=r"cannot create the output folder"):
        crawl(build_grid_source(), afile / "sub", seeds=["g_0_0"])
    assert afile.read_text() == "x"


def test_a_different_crawl_in_the_same_folder_is_refused(tmp_path: Path):
    source = build_grid_source(rows=1, cols=2, missing=())
    crawl(source, tmp_path, seeds=["g_0_0"], job={"source": "local", "zoom": 1})
    with pytest.raises(InputError, match=r"crawl_state.sqlite: this folder holds a different crawl \(zoom: 1 then, 2 now\)"):
        crawl(source, tmp_path, seeds=["g_0_0"], job={"source": "local", "zoom": 2})


def test_two_crawls_cannot_write_one_folder(tmp_path: Path):
    with CrawlState(tmp_path, {"a": 1}), pytest.raises(InputError, match="another crawl is writing this folder"):
        CrawlState(tmp_path, {"a": 1}).__enter__()


def test_unsafe_ids_are_refused(tmp_path: Path):
    with pytest.raises(InputError, match="unsafe panorama id"):
        crawl(build_grid_source(), tmp_path, seeds=["../etc"])
    source = build_grid_source(rows=1, cols=2, missing=())
    p = source.panoramas["g_0_0"]
    source.panoramas["g_0_0"] = Panorama(p.pano_id, p.lat, p.lon, p.heading_deg, "local", p.load_image,
                                         links=(PanoLink("../../x", 0.0), *p.links))
    assert crawl(source, tmp_path, seeds=["g_0_0"]).done == 2  # the unsafe link is ignored


def test_format_links_keeps_the_separators_unambiguous():
    links = (PanoLink("a", 361.0, "Main St; @ 5th"), PanoLink("b", -90.0))
    assert format_links(links) == "a@1.00@Main St    5th;b@270.00@"


def test_config_rejects_bad_values():
    with pytest.raises(InputError, match="max_panos must be >= 0"):
        CrawlConfig(max_panos=-1)


# ----------------------------------------------------------------------------- a real kill


_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from test_crawl import build_grid_source
from afford.imagery.crawl import CrawlConfig, GraphSource, crawl

class Slow(GraphSource):
    def fetch_jpeg(self, pano):
        time.sleep(0.1)  # slow enough that a loaded CI cannot finish all 29 before the kill
        return super().fetch_jpeg(pano)

crawl(Slow(build_grid_source().panoramas), {out!r}, seeds=["g_0_0"], config=CrawlConfig(sidecar_every_s=0.0))
"""


def test_sigkill_at_a_random_moment_then_resume(tmp_path: Path):
    uninterrupted = tmp_path / "full"
    crawl(build_grid_source(), uninterrupted, seeds=["g_0_0"])
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", _CHILD.format(tests=str(TESTS), out=str(out))], env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list(out.glob("panos/*.jpg"))) < 8:
            if child.poll() is not None:
                pytest.fail(f"the child crawl ended (rc {child.returncode}) before it could be killed")
            time.sleep(0.005)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    on_disk = {p.stem for p in out.glob("panos/*.jpg")}
    assert 8 <= len(on_disk) < 29
    source = build_grid_source()
    report = crawl(source, out, seeds=["g_0_0"])
    assert _state(out) == _state(uninterrupted)  # same set, same levels, same order
    assert set(source.fetched).isdisjoint(on_disk)  # nothing downloaded twice
    assert set(source.fetched) | on_disk == {i for i, _ in _state(out)[1]}
    assert report.done == 29 and not list(out.glob("panos/.*.tmp"))


def test_iter_bfs_skips_what_does_not_resolve_but_follows_its_links():
    source = build_grid_source(rows=2, cols=2, missing=())
    p = source.panoramas["g_0_0"]
    source.panoramas["g_0_0"] = Panorama(p.pano_id, p.lat, p.lon, p.heading_deg, "local", p.load_image,
                                         links=(PanoLink("../bad", 0.0), *p.links))

    def resolve(pid: str):
        if pid == "../bad":
            raise InputError("unsafe panorama id '../bad'")
        if pid == "g_0_1":
            raise ImageRejected("third_party", links=source.panoramas[pid].links)
        return source.panoramas.get(pid)

    assert [q.pano_id for q in iter_bfs(resolve, ["g_0_0"])] == ["g_0_0", "g_1_0", "g_1_1"]
    assert [q.pano_id for q in iter_bfs(resolve, ["g_0_0"], max_panos=2)] == ["g_0_0", "g_1_0"]


def test_iter_bfs_follows_an_id_the_service_changed_as_crawl_does(tmp_path: Path):
    source = build_grid_source(rows=2, cols=3, missing=())
    moved = source.panoramas["g_1_2"]
    for pid, p in list(source.panoramas.items()):  # no link names g_1_2: only the old id "old" leads there
        source.panoramas[pid] = Panorama(p.pano_id, p.lat, p.lon, p.heading_deg, p.source, p.load_image,
                                         links=tuple(x for x in p.links if x.pano_id != "g_1_2"))
    source.panoramas["old"] = moved  # the service answers the old id with the panorama under its new id
    crawl(source, tmp_path, seeds=["g_0_0", "old"])
    crawled = [pid for pid, _ in _state(tmp_path)[1]]
    assert "g_1_2" in crawled
    assert [p.pano_id for p in iter_bfs(source.resolve, ["g_0_0", "old"])] == crawled


def test_a_crawl_of_a_local_gsv_folder_keeps_the_tilt_that_levels_its_crops(sf_panos: Path, tmp_path: Path):
    from afford.imagery.crop import PanoTilt
    from afford.imagery.local import LocalFolderSource

    local = LocalFolderSource(sf_panos)
    crawl(GraphSource.from_panoramas(local), tmp_path, seeds=["fpdQnH5Iw2qg3c1I3LFCfA"],
          config=CrawlConfig(max_panos=3))
    back = list(LocalFolderSource(tmp_path))
    assert len(back) == 3
    for pano in back:
        tilt = PanoTilt.from_extra(pano.extra)
        assert tilt is not None and tilt == PanoTilt.from_extra(local[pano.pano_id].extra)
    # A panorama without a tilt leaves the cells empty, and an empty cell is no tilt.
    crawl(build_grid_source(rows=1, cols=2), tmp_path / "grid", seeds=["g_0_0"])
    assert all(PanoTilt.from_extra(p.extra) is None for p in LocalFolderSource(tmp_path / "grid"))
