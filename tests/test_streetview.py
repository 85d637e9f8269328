"""Street View through streetlevel, against a local replay server.

Metadata bodies are the real recorded GSV responses in
../shared/data/gsv-api-responses-streetlevel (read at test time; tests skip
when absent) and hand-made ones built here from streetlevel's parser layout.
Tiles are small JPEGs generated here.
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
import zlib
from collections.abc import Iterable
from pathlib import Path
from urllib.parse import unquote

import cv2
import numpy as np
import pytest

from afford._errors import AuthError, InputError, NetworkError
from afford._http import HttpClient, HttpConfig
from afford.cli import main
from afford.imagery.crawl import CrawlConfig, CrawlHooks, ImageRejected, crawl
from afford.imagery.streetview import StreetViewConfig, StreetViewSource
from replay_server import Fault, ReplayServer, Response

META = "/maps/photometa/v1"
SEARCH = "/$rpc/google.internal.maps.mapsjs.v1.MapsJsInternalService/SingleImageSearch"
TILE = "/v1/tile"
PREFIX = ")]}'\n"
NOT_FOUND = PREFIX + "[[],[[[2]]]]"
RECORDED = "gsv-api-responses-streetlevel/streetview"
TYROL = "n-Zd6bDDL_XOc_jkNgFsGg"


class Killed(BaseException):
    pass


# ----------------------------------------------------------------------------- hand-made responses


def photometa(pano_id: str, lat: float, lon: float, heading_deg: float,
              links: Iterable[tuple[str, float, float, float]] = (), *,
              date: tuple[int, int] = (2019, 6), sizes=((32, 64), (64, 128)), tile=(64, 64)) -> str:
    """A minimal photometa answer in the positional layout streetlevel's parser reads.

    ``links`` are ``(id, yaw_deg, lat, lon)``; ``sizes`` are ``(height, width)`` per zoom level.
    """
    others = [[[1, pano_id], None, [[None, None, lat, lon], [10.0], [heading_deg, 90.0, 0.0]]]]
    links_raw = []
    for i, (lid, yaw, llat, llon) in enumerate(links, start=1):
        others.append([[1, lid], None, [[None, None, llat, llon], [10.0], [yaw, 90.0, 0.0]]])
        links_raw.append([i, [None, None, None, yaw]])
    position = [[None, None, lat, lon], [10.0], [heading_deg, 90.0, 0.0], None, "CH"]
    msg = [
        [1],
        [2, pano_id],
        [2, 2, list(sizes[-1]), [[[list(s)] for s in sizes], list(tile)]],
        None,
        None,
        [[[1], position, None, [others], None, None, links_raw]],
        [None, None, None, None, None, [None, None, "launch"], None, list(date)],
    ]
    return PREFIX + json.dumps([[], [msg]])


def _color(pano_id: str, x: int, y: int) -> tuple[int, int, int]:
    h = zlib.crc32(f"{pano_id}/{x}/{y}".encode())
    return 40 + h % 180, 40 + (h >> 8) % 180, 40 + (h >> 16) % 180


def tile_jpeg(pano_id: str, x: int, y: int, size: tuple[int, int]) -> bytes:
    """A flat tile whose colour encodes (pano, x, y), RGB."""
    rgb = np.empty((size[1], size[0], 3), np.uint8)
    rgb[:] = _color(pano_id, x, y)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    return buf.tobytes()


def _pano_id_of(request) -> str | None:
    m = re.search(r"!1e\d+!2s([A-Za-z0-9_\-]+)", unquote(request.raw_query))
    return m.group(1) if m else None


class FakeStreetView:
    """Routes: photometa by id, search, tiles; counts what was asked."""

    def __init__(self, srv: ReplayServer, bodies: dict[str, str], *, tile=(64, 64), search_body: str | None = None,
                 tile_override=None) -> None:
        self.bodies = bodies
        self.tile = tile
        self.tile_override = tile_override or {}
        srv.route("GET", META, self._meta)
        srv.route("GET", TILE, self._tile)
        if search_body is not None:
            srv.route("POST", SEARCH, body=search_body.encode(), headers={"Content-Type": "application/json"})

    def _meta(self, request) -> Response:
        body = self.bodies.get(_pano_id_of(request) or "", NOT_FOUND)
        return Response(200, body.encode(), {"Content-Type": "application/json; charset=utf-8"})

    def _tile(self, request) -> Response:
        pid, x, y = request.param("panoid"), int(request.param("x")), int(request.param("y"))
        if (pid, x, y) in self.tile_override:
            return Response(200, self.tile_override[(pid, x, y)], {"Content-Type": "image/jpeg"})
        return Response(200, tile_jpeg(pid, x, y, self.tile), {"Content-Type": "image/jpeg"})


def grid_bodies(rows: int = 3, cols: int = 4) -> dict[str, str]:
    """A seeded grid of panoramas (ids ``sv<r><c>``), each linked to its 4 neighbours."""
    bodies = {}
    for r in range(rows):
        for c in range(cols):
            links = []
            for dr, dc, yaw in ((-1, 0, 0.0), (0, 1, 90.0), (1, 0, 180.0), (0, -1, 270.0)):
                if 0 <= r + dr < rows and 0 <= c + dc < cols:
                    links.append((f"sv{r + dr}{c + dc}", yaw, 46.0 + (r + dr) * 1e-4, 7.0 + (c + dc) * 1e-4))
            bodies[f"sv{r}{c}"] = photometa(f"sv{r}{c}", 46.0 + r * 1e-4, 7.0 + c * 1e-4, (90.0 * c) % 360, links)
    return bodies


def _client(sleeps: list[float] | None = None, **kw) -> HttpClient:
    config = HttpConfig(timeout_s=kw.pop("timeout_s", 10.0), retries=kw.pop("retries", 3), backoff_s=0.001,
                        max_backoff_s=kw.pop("max_backoff_s", 0.01), rate_per_s=0)
    return HttpClient("Street View", config, sleep=(sleeps.append if sleeps is not None else (lambda s: None)))


@pytest.fixture()
def srv():
    with ReplayServer() as server:
        yield server


@pytest.fixture(scope="module")
def recorded(shared_data: Path) -> dict[str, str]:
    """pano id -> recorded photometa body (with the anti-XSSI prefix the live service adds)."""
    out = {}
    for path in sorted((shared_data / RECORDED).glob("*.json")):
        data = json.loads(path.read_text(encoding="utf-8"))
        try:
            pano_id = data[1][0][1][1]
        except (IndexError, TypeError):
            continue  # find.json (search) and coverage_tile.json have other layouts
        out[pano_id] = PREFIX + path.read_text(encoding="utf-8")
    return out


# ----------------------------------------------------------------------------- recorded responses


def test_recorded_metadata_becomes_panoramas(srv, recorded):
    FakeStreetView(srv, recorded, tile=(512, 512))
    with StreetViewSource(base_url=srv.url, client=_client()) as gsv:
        p = gsv.find_by_id(TYROL)
        assert (p.lat, p.lon) == pytest.approx((47.15048822721601, 11.13385612403307))
        assert p.heading_deg == pytest.approx(1.010344624519348)
        assert p.capture_date == "2021-03" and p.source == "gsv"
        assert [(link.pano_id, round(link.yaw_deg, 2)) for link in p.links] == [
            ("AAjvI78af4vr-4DBoGoA8g", 182.49), ("f4TfGXWvYXCWO0KA4SK0vA", 359.85)]
        assert p.extra["image_size"] == (1024, 512) and len(p.extra["tile_urls"]) == 2
        assert p.extra["country_code"] == "AT"

        nepal = gsv.find_by_id("75oFcYmZUOnqgvAaX2q-_w")  # linked panos without a position
        assert [link.pano_id for link in nepal.links] == ["yCIEQ7o37R49IxNPOkhWgw", "C9aepLhvgmFjRJlP2GxjXQ"]
        odd = gsv.find_by_id("VAhJEVyAlZg-QgAnUwcIRA")  # direction missing in the raw data
        assert odd.links[0].yaw_deg == pytest.approx(math.degrees(0.07641416505750565))
        assert gsv.find_by_id("_RqEb7FskACC8WVKWHQ66w").capture_date is None
        assert all(0 <= link.yaw_deg < 360 for pid in recorded if not pid.startswith("CIHM")
                   for link in gsv.find_by_id(pid).links)
        assert gsv.find_by_id("nonexistent00000000000") is None

        with pytest.raises(ImageRejected, match="third_party") as info:
            gsv.find_by_id("CIHM0ogKEICAgIDb_uDdaw")
        assert len(info.value.links) == 2  # still followed by a crawl
    with StreetViewSource(config=StreetViewConfig(include_third_party=True), base_url=srv.url, client=_client()) as gsv:
        ari = gsv.find_by_id("CIHM0ogKEICAgIDb_uDdaw")
        assert ari.capture_date.startswith("2024-08-05T05:53:06")
        w, h = ari.extra["image_size"]  # one pre-sized image on the photo CDN, not tiles
        srv.route("GET", f"/jsapi2/a/b/c/w{w}-h{h}/CIHM0ogKEICAgIDb_uDdaw",
                  body=tile_jpeg("ari", 0, 0, (w, h)), headers={"Content-Type": "image/jpeg"})
        assert ari.load_image().shape == (h, w, 3) and (w, h) == (960, 480)  # zoom 1 of 4 levels up to 3840


def test_recorded_search_finds_the_seed(srv, shared_data):
    body = (shared_data / RECORDED / "find.json").read_text(encoding="utf-8")
    FakeStreetView(srv, {}, search_body=body)
    with StreetViewSource(base_url=srv.url, client=_client()) as gsv:
        assert gsv.seed_near(47.1505, 11.1339) == TYROL
    sent = json.loads(srv.log[-1].body)
    assert sent[1] == [[None, None, 47.1505, 11.1339], 50.0]


def test_search_without_result_is_a_clear_error(srv):
    FakeStreetView(srv, {}, search_body="[[5]]")
    with StreetViewSource(base_url=srv.url, client=_client()) as gsv, \
            pytest.raises(InputError, match=r"no panorama within 50 m of 1.0,2.0"):
        gsv.seed_near(1.0, 2.0)


def test_cli_fetch_from_a_recorded_seed(srv, recorded, tmp_path, capsys):
    FakeStreetView(srv, recorded, tile=(512, 512))
    out = tmp_path / "gsv"
    rc = main(["fetch", "gsv", "--seed", TYROL, "--zoom", "0", "--out", str(out), "--rate", "0",
               "--timeout", "2", "--base-url", srv.url])
    assert rc == 0, capsys.readouterr().err
    image = cv2.imread(str(out / "panos" / f"{TYROL}.jpg"))
    assert image.shape == (256, 512, 3)
    assert np.abs(image[:, :, ::-1].astype(int) - _color(TYROL, 0, 0)).max() < 8
    with open(out / "panoramas.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["pano_id"] for r in rows] == [TYROL]
    assert rows[0]["links"] == "AAjvI78af4vr-4DBoGoA8g@182.49@;f4TfGXWvYXCWO0KA4SK0vA@359.85@"
    assert rows[0]["heading_deg"] == "1.01" and rows[0]["capture_date"] == "2021-03" and rows[0]["source"] == "gsv"
    # the rig's orientation (photometa [heading, tilt 85.173, roll 1.807]) is kept, not dropped
    assert rows[0]["pitch_deg"] == "4.827" and rows[0]["roll_deg"] == "1.807"
    assert "failed 2 (not_found 2)" in capsys.readouterr().out


def test_build_says_photometa_orientation_is_not_levelled(srv, recorded, tmp_path, caplog):
    import logging

    from afford.dataset import builder
    from afford.imagery.local import LocalFolderSource

    FakeStreetView(srv, recorded, tile=(512, 512))
    out = tmp_path / "gsv"
    assert main(["fetch", "gsv", "--seed", TYROL, "--zoom", "0", "--max", "1", "--out", str(out), "--rate", "0",
                 "--base-url", srv.url]) == 0
    pano = next(iter(LocalFolderSource(out)))
    assert float(pano.extra["pitch_deg"]) == pytest.approx(4.827) and float(pano.extra["roll_deg"]) == pytest.approx(1.807)
    builder._RIG_WARNED.discard(pano.source)
    with caplog.at_level(logging.WARNING, logger=builder.__name__):
        builder._warn_rig_orientation(pano)
        builder._warn_rig_orientation(pano)  # once per source
    assert len([r for r in caplog.records if "not levelled" in r.getMessage()]) == 1


# ----------------------------------------------------------------------------- hand-made graph, images


def test_stitching_places_every_tile(srv):
    body = photometa("stitch", 1.0, 2.0, 0.0, sizes=((32, 64), (64, 128), (128, 256)), tile=(64, 64))
    FakeStreetView(srv, {"stitch": body})
    with StreetViewSource(zoom=2, base_url=srv.url, client=_client()) as gsv:
        pano = gsv.find_by_id("stitch")
        image = pano.load_image()
    assert image.shape == (128, 256, 3) and image.dtype == np.uint8
    for x in range(4):
        for y in range(2):
            block = image[y * 64 + 8:(y + 1) * 64 - 8, x * 64 + 8:(x + 1) * 64 - 8].astype(int)
            assert np.abs(block - _color("stitch", x, y)).max() < 8, (x, y)


def test_zoom_is_clamped_to_the_levels_a_panorama_has(srv):
    FakeStreetView(srv, {"small": photometa("small", 1.0, 2.0, 0.0)})
    with StreetViewSource(zoom=5, base_url=srv.url, client=_client()) as gsv:
        pano = gsv.find_by_id("small")
    assert pano.extra["zoom"] == 1 and pano.extra["image_size"] == (128, 64)


@pytest.mark.parametrize("bad, reason", [("black", "blank_or_partial"), ("garbage", "corrupt_tile")])
def test_black_or_broken_tiles_are_reported_never_saved(srv, tmp_path, bad, reason):
    black = np.zeros((64, 64, 3), np.uint8)
    data = cv2.imencode(".jpg", black)[1].tobytes() if bad == "black" else b"<html>oops</html>"
    FakeStreetView(srv, grid_bodies(1, 2), tile_override={("sv00", 1, 0): data})
    with StreetViewSource(base_url=srv.url, client=_client()) as gsv:
        report = crawl(gsv, tmp_path, seeds=["sv00"])
        pano = gsv.find_by_id("sv00")
        with pytest.raises(InputError, match="blank or partly black" if bad == "black" else "corrupt_tile"):
            pano.load_image()
    assert report.failed_by_reason == {reason: 1} and report.done == 1
    assert not (tmp_path / "panos" / "sv00.jpg").exists()
    with open(tmp_path / "panoramas.csv", newline="") as f:
        assert [r["pano_id"] for r in csv.DictReader(f)] == ["sv01"]


def test_cli_bfs_over_http_and_resume_downloads_nothing_twice(srv, tmp_path, capsys):
    FakeStreetView(srv, grid_bodies())
    out = tmp_path / "crawl"
    args = ["fetch", "gsv", "--seed", "sv00", "--max", "9", "--out", str(out), "--rate", "0", "--base-url", srv.url]
    # a first run killed after 4 panoramas (library call, same job as the CLI's)
    job = {"source": "gsv", "seed": "sv00", "near": None, "zoom": 1, "include_third_party": False}

    def kill(pid: str, n: int) -> None:
        if n == 4:
            raise Killed

    with StreetViewSource(base_url=srv.url, client=_client()) as gsv, pytest.raises(Killed):
        crawl(gsv, out, seeds=["sv00"], job=job, config=CrawlConfig(max_panos=9), hooks=CrawlHooks(after_record=kill))
    assert main(args) == 0, capsys.readouterr().err
    with open(out / "panoramas.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    ids = [r["pano_id"] for r in rows]
    assert ids == ["sv00", "sv01", "sv10", "sv02", "sv11", "sv20", "sv03", "sv12", "sv21"]  # breadth-first
    for pid in ids:  # every tile fetched exactly once across the killed run and the resumed one
        for x in (0, 1):
            assert srv.count(TILE, where=lambda r, pid=pid, x=x: r.param("panoid") == pid and r.param("x") == str(x)) == 1
    assert cv2.imread(str(out / "panos" / "sv12.jpg")).shape == (64, 128, 3)
    assert rows[0]["lat"] == "46.00000000" and rows[1]["heading_deg"] == "90.00"
    assert main(args) == 0  # a finished crawl reruns without a single tile request
    assert srv.count(TILE) == 18


def test_cli_near_seed_and_options_checks(srv, tmp_path, capsys):
    bodies = grid_bodies(1, 3)
    FakeStreetView(srv, bodies, search_body=json.dumps([[0], json.loads(bodies["sv01"][len(PREFIX):])[1][0]]))
    out = tmp_path / "near"
    base = ["fetch", "gsv", "--out", str(out), "--rate", "0", "--base-url", srv.url]
    assert main([*base, "--near", "46.0,7.0001", "--max", "2"]) == 0
    with open(out / "panoramas.csv", newline="") as f:
        assert [r["pano_id"] for r in csv.DictReader(f)] == ["sv01", "sv02"]  # links in the order listed: east first
    searches = srv.count(SEARCH)
    assert main([*base, "--near", "46.0,7.0001", "--max", "3"]) == 0
    assert srv.count(SEARCH) == searches  # resumed without searching again
    capsys.readouterr()
    assert main([*base, "--near", "46.0,7.0001", "--zoom", "2"]) == 2
    assert "holds a different crawl (zoom: 1 then, 2 now)" in capsys.readouterr().err
    assert main([*base, "--near", "1,2", "--seed", "sv00"]) == 2
    assert "give exactly one of --seed PANO_ID and --near LAT,LON" in capsys.readouterr().err
    assert main([*base, "--seed", "sv00", "--zoom", "9"]) == 2
    assert "zoom must be an integer 0-5" in capsys.readouterr().err
    assert main([*base, "--near", "north"]) == 2


# ----------------------------------------------------------------------------- faults


def test_transient_faults_are_retried(srv):
    FakeStreetView(srv, {"sv00": photometa("sv00", 1.0, 2.0, 0.0)})
    srv.faults("GET", META, [Fault.status(500), Fault.status(429, retry_after="2"), Fault.delay(2.5), Fault.truncate()])
    srv.faults("GET", TILE, [Fault.status(503), Fault.truncate(), Fault.delay(2.5)])
    sleeps: list[float] = []
    with StreetViewSource(base_url=srv.url, client=_client(sleeps, retries=4, max_backoff_s=5.0, timeout_s=1.0)) as gsv:
        pano = gsv.find_by_id("sv00")
        image = pano.load_image()
    assert pano.pano_id == "sv00" and image.shape == (64, 128, 3)
    assert srv.count(META) == 5 and srv.count(TILE) == 5
    assert 2.0 in sleeps  # Retry-After honoured


def test_persistent_failure_and_refusal_are_clear_errors(srv):
    FakeStreetView(srv, {"sv00": photometa("sv00", 1.0, 2.0, 0.0)})
    srv.faults("GET", META, [Fault.status(500)] * 3)
    with StreetViewSource(base_url=srv.url, client=_client(retries=2)) as gsv:
        with pytest.raises(NetworkError, match=r"Street View failed for http://127.0.0.1:\d+/maps/photometa/v1 after 3 attempts: HTTP 500"):
            gsv.find_by_id("sv00")
        srv.faults("GET", META, [Fault.status(403)])
        with pytest.raises(AuthError, match="Street View refused the request .* lower --rate"):
            gsv.find_by_id("sv00")


def test_unexpected_answers(srv):
    srv.route("GET", META, lambda r: Response(200, b"<html>unusual traffic</html>") if _pano_id_of(r) == "html"
              else Response(200, (PREFIX + '[[],[[[1],[2,"weird"]]]]').encode()))
    with StreetViewSource(base_url=srv.url, client=_client()) as gsv:
        with pytest.raises(NetworkError, match="not JSON for panorama html .*lower --rate"):
            gsv.find_by_id("html")
        with pytest.raises(ImageRejected, match="unreadable_metadata"):
            gsv.find_by_id("weird")


def test_iteration_modes(srv):
    FakeStreetView(srv, grid_bodies(2, 2))
    with StreetViewSource(ids=["sv11", "missing", "sv00"], base_url=srv.url, client=_client()) as gsv:
        assert [p.pano_id for p in gsv] == ["sv11", "sv00"]
    with StreetViewSource(seed="sv00", max_panos=3, base_url=srv.url, client=_client()) as gsv:
        assert [p.pano_id for p in gsv] == ["sv00", "sv01", "sv10"]
    with pytest.raises(InputError, match="at most one of ids, seed and near"):
        StreetViewSource(ids=["a"], seed="b")
    with pytest.raises(InputError, match="unsafe panorama id"):
        StreetViewSource(seed="../x")
    with pytest.raises(InputError, match="outside WGS84"):
        StreetViewSource(near=(95.0, 0.0))


def test_importing_streetlevel_leaves_proj_offline():
    """streetlevel.geo turns PROJ network access on at import; a fresh process shows we undo it."""
    code = ("import pyproj.network as n; n.set_network_enabled(False); "
            "from afford.imagery.streetview import StreetViewSource; StreetViewSource().close(); "
            "import streetlevel.geo; print(n.is_network_enabled())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
