"""Mapillary Graph API v4 against a local replay server with hand-made, seeded answers."""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from afford._errors import AuthError, HTTPStatusError, InputError, NetworkError
from afford._http import HttpClient, HttpConfig
from afford.cli import main
from afford.imagery.crawl import CrawlConfig, CrawlHooks, crawl
from afford.imagery.mapillary import (
    BBox,
    MapillaryConfig,
    MapillaryImage,
    MapillarySource,
    _is_oauth_failure,
    read_token,
)
from replay_server import Fault, ReplayServer, Response

TOKEN = "MLY|1234567890|s3cr3t-t0ken-value"
BOX = BBox(45.0, 7.0, 45.01, 7.01)
HANDMADE = Path(__file__).resolve().parent / "fixtures" / "handmade"


class Killed(BaseException):
    pass


def _points(n: int = 60, seed: int = 7) -> list[dict]:
    """Seeded images in BOX (a third of them 360), plus three exactly on the quadrant borders."""
    rng = np.random.default_rng(seed)
    lats = list(rng.uniform(BOX.south, BOX.north, n)) + [45.005, 45.005, 45.0025]
    lons = list(rng.uniform(BOX.west, BOX.east, n)) + [7.005, 7.002, 7.005]
    items = []
    for i, (lat, lon) in enumerate(zip(lats, lons, strict=True)):
        items.append({
            "id": str(1000 + i),
            "computed_geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
            "computed_compass_angle": float((i * 47) % 360),
            "captured_at": 1600000000000 + i * 1000,
            "is_pano": i % 3 == 0,
            "sequence": f"seq{i // 10}",
        })
    return items


def _jpeg(w: int, h: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = rng.integers(50, 200, 3)
    img[:, : w // 3] = 255 - img[0, 0]
    return cv2.imencode(".jpg", img)[1].tobytes()


class FakeMapillary:
    """``/images`` (bbox search, sorted by id, at most ``limit``), ``/<id>`` and ``/thumb``."""

    def __init__(self, srv: ReplayServer, items: list[dict], *, next_host: str | None = None,
                 paging: bool = False) -> None:
        self.srv, self.items, self.paging, self.next_host = srv, items, paging, next_host
        self.expired: set[str] = set()
        self.bad_shape: set[str] = set()
        srv.route("GET", "/images", self._images)
        srv.route("GET", "/thumb", self._thumb)
        for item in items:
            srv.route("GET", f"/{item['id']}", self._entity)

    def _authorized(self, request) -> bool:
        return request.headers.get("authorization") == f"OAuth {TOKEN}"

    def _denied(self) -> Response:
        return Response(401, (HANDMADE / "mapillary_oauth_error.json").read_bytes(), {"Content-Type": "application/json"})

    def _with_thumb(self, item: dict, sig: str = "a") -> dict:
        return {**item, "thumb_2048_url": f"{self.srv.url}/thumb?id={item['id']}&oh={sig}"}

    def _images(self, request) -> Response:
        if not self._authorized(request):
            return self._denied()
        w, s, e, n = (float(v) for v in request.param("bbox").split(","))
        limit = int(request.param("limit"))
        inside = sorted((it for it in self.items if w <= it["computed_geometry"]["coordinates"][0] <= e
                         and s <= it["computed_geometry"]["coordinates"][1] <= n), key=lambda it: it["id"])
        after = int(request.param("after", "0"))
        page = [self._with_thumb(it) for it in inside[after:after + limit]]
        body: dict = {"data": page}
        if (self.paging or self.next_host) and after + limit < len(inside):
            host = self.next_host or self.srv.url
            body["paging"] = {"next": f"{host}/images?bbox={request.param('bbox')}&limit={limit}&after={after + limit}"
                              f"&fields={request.param('fields')}&access_token=leaked"}
        return Response(200, json.dumps(body).encode(), {"Content-Type": "application/json"})

    def _entity(self, request) -> Response:
        if not self._authorized(request):
            return self._denied()
        item = next(it for it in self.items if f"/{it['id']}" == request.path)
        return Response(200, json.dumps(self._with_thumb(item, "fresh")).encode(), {"Content-Type": "application/json"})

    def _thumb(self, request) -> Response:
        image_id, sig = request.param("id"), request.param("oh")
        if image_id in self.expired and sig != "fresh":
            return Response(403, b"URL signature expired")
        item = next(it for it in self.items if it["id"] == image_id)
        w, h = (96, 64) if image_id in self.bad_shape or not item["is_pano"] else (128, 64)
        return Response(200, _jpeg(w, h, int(image_id)), {"Content-Type": "image/jpeg"})


def _client(sleeps: list[float] | None = None, **kw) -> HttpClient:
    config = HttpConfig(timeout_s=kw.pop("timeout_s", 10.0), retries=kw.pop("retries", 3), backoff_s=0.001,
                        max_backoff_s=kw.pop("max_backoff_s", 0.01))
    return HttpClient("Mapillary", config, sleep=(sleeps.append if sleeps is not None else (lambda s: None)),
                      is_auth_failure=_is_oauth_failure)


def _source(srv, *, token=TOKEN, client=None, **config) -> MapillarySource:
    return MapillarySource(BOX, token=token, config=MapillaryConfig(**{"page_limit": 8, **config}),
                           base_url=srv.url, client=client or _client())


@pytest.fixture()
def srv():
    with ReplayServer() as server:
        yield server


# ----------------------------------------------------------------------------- listing


def test_bbox_parse_order_and_errors():
    box = BBox.parse("45,7,45.01,7.01")
    assert box == BOX and box.api_param() == "7.0000000,45.0000000,7.0100000,45.0100000"
    with pytest.raises(InputError, match=r"south 45.01 must be below north 45.0, both in \[-90, 90\] \(order is S,W,N,E\)"):
        BBox.parse("45.01,7,45,7.01")
    with pytest.raises(InputError, match="has 3 numbers, expected four: S,W,N,E"):
        BBox.parse("1,2,3")
    with pytest.raises(InputError, match="is not four numbers"):
        BBox.parse("a,b,c,d")
    assert [b.area_deg2 for b in BBox(0, 0, 0.25, 0.25).tiles(0.01)] == pytest.approx([0.25 * 0.25 / 9] * 9)


def test_full_pages_are_split_until_nothing_is_missing(srv):
    items = _points()
    FakeMapillary(srv, items)
    with _source(srv) as ml:
        listed = [im.image_id for im in ml.iter_listing()]
    assert sorted(listed) == sorted(it["id"] for it in items)  # border images appear once
    assert len(listed) == len(set(listed)) and not ml.truncated
    boxes = [tuple(map(float, r.param("bbox").split(","))) for r in srv.log if r.path == "/images"]
    assert len(boxes) > 9 and min((e - w) for w, s, e, n in boxes) < 0.01 / 4
    for r in srv.log:
        assert r.headers.get("authorization") == f"OAuth {TOKEN}" and "token" not in r.raw_query


def test_a_full_page_at_the_minimum_size_is_reported(srv, caplog):
    FakeMapillary(srv, _points())
    with _source(srv, min_tile_deg=0.004) as ml, caplog.at_level(logging.WARNING):
        listed = list(ml.iter_listing())
    assert ml.truncated and len(listed) < 63
    assert "still returns a full page at the minimum size" in caplog.text


def test_paging_next_is_followed_on_the_same_host_only(srv, caplog):
    items = _points(20)
    FakeMapillary(srv, items, paging=True)
    with _source(srv) as ml:
        assert sorted(im.image_id for im in ml.iter_listing()) == sorted(it["id"] for it in items)
    assert srv.count("/images") == 3 and srv.count("/images", where=lambda r: r.param("after") == "16") == 1
    for r in srv.log:  # the next link carried a token in its query: it was still sent by header only
        assert r.headers.get("authorization") == f"OAuth {TOKEN}"

    with ReplayServer() as other:
        FakeMapillary(other, items, next_host="https://elsewhere.example")
        with _source(other) as ml, caplog.at_level(logging.WARNING):
            assert len({im.image_id for im in ml.iter_listing()}) == 23
        assert "not following a next page on another host (elsewhere.example)" in caplog.text
        assert all("elsewhere" not in r.path for r in other.log)


def test_large_boxes_are_tiled_first(srv):
    FakeMapillary(srv, _points(5))
    with MapillarySource(BBox(45.0, 7.0, 45.25, 7.25), token=TOKEN, base_url=srv.url, client=_client()) as ml:
        assert len(list(ml.iter_listing())) == 8
    areas = [(e - w) * (n - s) for w, s, e, n in
             (map(float, r.param("bbox").split(",")) for r in srv.log if r.path == "/images")]
    assert len(areas) == 9 and max(areas) <= 0.01 + 1e-12


def test_listing_survives_transient_faults(srv):
    FakeMapillary(srv, _points(6))
    srv.faults("GET", "/images", [Fault.status(429, retry_after="3"), Fault.status(500), Fault.delay(2.5),
                                  Fault.truncate()])
    sleeps: list[float] = []
    with _source(srv, page_limit=100, client=_client(sleeps, retries=4, max_backoff_s=5.0, timeout_s=1.0)) as ml:
        assert len(list(ml.iter_listing())) == 9
    assert 3.0 in sleeps and srv.count("/images") == 5


def test_records_from_the_api():
    im = MapillaryImage.from_api({"id": "42", "geometry": {"type": "Point", "coordinates": [7.1, 45.2]},
                                  "compass_angle": -10.0, "captured_at": 1600000000000, "is_pano": True,
                                  "sequence": {"id": "s1"}})
    assert (im.lat, im.lon, im.compass_angle_deg, im.position_source) == (45.2, 7.1, 350.0, "original")
    assert im.captured_at == "2020-09-13T12:26:40Z" and im.sequence_id == "s1" and im.thumb_url is None
    from afford.imagery.crawl import ImageRejected

    with pytest.raises(ImageRejected, match="no_position"):
        MapillaryImage.from_api({"id": "43", "computed_compass_angle": 3.0})
    with pytest.raises(InputError, match="unsafe panorama id"):
        MapillaryImage.from_api({"id": "../44"})


# ----------------------------------------------------------------------------- credentials


def test_tokens_from_file_or_environment(tmp_path):
    f = tmp_path / "token"
    f.write_text(TOKEN + "\n")
    assert read_token(f) == TOKEN
    assert read_token(environ={"MAPILLARY_TOKEN": TOKEN}) == TOKEN
    with pytest.raises(AuthError, match="no Mapillary access token: pass --token-file or set MAPILLARY_TOKEN"):
        read_token(environ={})
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(AuthError, match="the token file is empty"):
        read_token(tmp_path / "empty")
    with pytest.raises(InputError, match="token file does not exist"):
        read_token(tmp_path / "nope")


@pytest.mark.parametrize("answer", ["401", "400-oauth", "200-error", "403"])
def test_bad_credentials_are_an_auth_error_without_the_token(srv, answer, caplog):
    oauth = (HANDMADE / "mapillary_oauth_error.json").read_bytes()
    status = {"401": 401, "400-oauth": 400, "200-error": 200, "403": 403}[answer]
    srv.route("GET", "/images", body=oauth, status=status, headers={"Content-Type": "application/json"})
    with _source(srv) as ml, caplog.at_level(logging.DEBUG), pytest.raises(AuthError) as info:
        list(ml.iter_listing())
    assert "rejected" in str(info.value) and "not shown" in str(info.value)
    assert TOKEN not in str(info.value) and "s3cr3t" not in caplog.text
    assert srv.count("/images") == 1  # not retried


def test_other_api_errors_are_permanent_http_errors_not_outages(srv):
    srv.route("GET", "/images", json_body={"error": {"message": "bad bbox", "type": "GraphMethodException", "code": 100}},
              status=400)
    with _source(srv) as ml, pytest.raises(HTTPStatusError, match=r"Mapillary answered HTTP 400 for http://127.0.0.1:\d+/images") as info:
        list(ml.iter_listing())
    assert info.value.status_code == 400 and not isinstance(info.value, NetworkError)
    assert srv.count("/images") == 1  # not retried


def test_token_files_with_a_bom_and_non_ascii_tokens(srv, tmp_path, capsys, monkeypatch):
    bom = tmp_path / "token-bom"
    bom.write_bytes(b"\xef\xbb\xbf" + TOKEN.encode() + b"\r\n")  # as Notepad saves it
    assert read_token(bom) == TOKEN
    curly = tmp_path / "token-curly"
    curly.write_text("MLY|123|s3cr3t\u2019x\n", encoding="utf-8")
    for call in (lambda: read_token(curly), lambda: read_token(environ={"MAPILLARY_TOKEN": "MLY|123|s3cr3t\u2019x"}),
                 lambda: MapillarySource(BOX, token="MLY|123|s3cr3t\u00e9x")):
        with pytest.raises(AuthError, match="not printable ASCII") as info:
            call()
        assert "s3cr3t" not in str(info.value)

    FakeMapillary(srv, _points(3))
    monkeypatch.delenv("MAPILLARY_TOKEN", raising=False)
    base = ["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--base-url", srv.url, "--rate", "0"]
    assert main([*base, "--out", str(tmp_path / "a"), "--token-file", str(bom)]) == 0
    assert (tmp_path / "a" / "panoramas.csv").is_file()
    capsys.readouterr()
    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|123|s3cr3t\u2019x")
    assert main([*base, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("afford: error: MAPILLARY_TOKEN: ") and len(err.strip().splitlines()) == 1 and "s3cr3t" not in err


# ----------------------------------------------------------------------------- downloading


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cli_fetch_writes_panoramas_and_perspective_apart(srv, tmp_path, capsys):
    items = _points(12)
    FakeMapillary(srv, items)
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    out = tmp_path / "ml"
    args = ["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--out", str(out), "--token-file", str(token_file),
            "--page-limit", "8", "--rate", "0", "--base-url", srv.url]
    assert main(args) == 0
    panos, persp = _rows(out / "panoramas.csv"), _rows(out / "perspective.csv")
    assert sorted(r["pano_id"] for r in panos) == sorted(it["id"] for it in items if it["is_pano"])
    assert sorted(r["pano_id"] for r in persp) == sorted(it["id"] for it in items if not it["is_pano"])
    first = next(it for it in items if it["id"] == panos[0]["pano_id"])
    assert float(panos[0]["heading_deg"]) == pytest.approx(first["computed_compass_angle"])
    assert panos[0]["image"] == f"panos/{first['id']}.jpg" and persp[0]["image"].startswith("perspective/")
    assert {r["source"] for r in panos + persp} == {"mapillary"}
    assert cv2.imread(str(out / panos[0]["image"])).shape == (64, 128, 3)
    assert all("authorization" not in r.headers for r in srv.log if r.path == "/thumb")  # token never sent to the CDN
    captured = capsys.readouterr()
    assert "s3cr3t" not in captured.out + captured.err

    out2 = tmp_path / "panos-only"
    assert main([*args[:5], str(out2), *args[6:], "--panos-only", "--max", "2"]) == 0
    assert len(_rows(out2 / "panoramas.csv")) == 2 and not (out2 / "perspective.csv").exists()


def test_cli_without_token_or_with_a_bad_one(srv, tmp_path, capsys, monkeypatch):
    FakeMapillary(srv, _points(3))
    monkeypatch.delenv("MAPILLARY_TOKEN", raising=False)
    base = ["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--out", str(tmp_path / "x"), "--base-url", srv.url]
    assert main(base) == 2
    assert "no Mapillary access token" in capsys.readouterr().err
    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|wrong|t0ken")
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "Mapillary rejected the credentials (HTTP 401)" in err and "t0ken" not in err
    assert main([*base[:3], "7,45"]) == 2


def test_killed_download_resumes_without_fetching_twice(srv, tmp_path):
    items = _points(30)
    fake = FakeMapillary(srv, items)
    with _source(srv) as ml:
        crawl(ml, tmp_path / "full", seeds=ml.seeder(), job={"j": 1}, config=CrawlConfig(follow_links=False))
    full_listing = srv.count("/images")
    srv.log.clear()

    def kill(pid: str, n: int) -> None:
        if n == 11:
            raise Killed

    out = tmp_path / "killed"
    with _source(srv) as ml, pytest.raises(Killed):
        crawl(ml, out, seeds=ml.seeder(), job={"j": 1}, config=CrawlConfig(follow_links=False),
              hooks=CrawlHooks(after_record=kill))
    with _source(srv) as ml:
        report = crawl(ml, out, seeds=ml.seeder(), job={"j": 1}, config=CrawlConfig(follow_links=False))
    assert report.done == 33 and report.failed == 0
    assert _rows(out / "panoramas.csv") == _rows(tmp_path / "full" / "panoramas.csv")
    assert _rows(out / "perspective.csv") == _rows(tmp_path / "full" / "perspective.csv")
    assert all(srv.count("/thumb", where=lambda r, i=it["id"]: r.param("id") == i) == 1 for it in items)
    assert srv.count("/images") == full_listing  # no box listed twice
    assert fake.expired == set()


def test_expired_thumbnail_urls_are_refreshed_and_partial_panoramas_refused(srv, tmp_path):
    items = _points(6)
    fake = FakeMapillary(srv, items)
    panos = [it["id"] for it in items if it["is_pano"]]
    fake.expired = {panos[0]}
    fake.bad_shape = {panos[1]}
    with _source(srv, panos_only=True) as ml:
        report = crawl(ml, tmp_path, seeds=ml.seeder(), job={"j": 2}, config=CrawlConfig(follow_links=False))
        assert report.failed_by_reason == {"bad_shape": 1}
        assert srv.count(f"/{panos[0]}") == 1 and (tmp_path / "panos" / f"{panos[0]}.jpg").is_file()
        pano = next(p for p in ml if p.pano_id == panos[1])
        with pytest.raises(InputError, match="twice as wide as high"):
            pano.load_image()


def test_a_thumbnail_url_that_is_gone_is_refreshed_and_a_missing_image_fails_alone(srv, tmp_path):
    items = _points(6)
    fake = FakeMapillary(srv, items)
    panos = [it["id"] for it in items if it["is_pano"]]
    thumb = fake._thumb

    def gone(request):  # the CDN answers 410 / 404 for the listed (old) URLs of two images
        if request.param("oh") != "fresh" and request.param("id") in panos[:2]:
            return Response(410 if request.param("id") == panos[0] else 404, b"gone")
        return thumb(request)

    srv.route("GET", "/thumb", gone)
    srv.route("GET", f"/{panos[1]}", body=b'{"error": "no such image"}', status=404)  # and one is gone for good
    with _source(srv, panos_only=True) as ml:
        report = crawl(ml, tmp_path, seeds=ml.seeder(), job={"j": 3}, config=CrawlConfig(follow_links=False))
    assert report.failed_by_reason == {"no_thumbnail": 1} and report.done == len(panos) - 1
    assert srv.count(f"/{panos[0]}") == 1 and (tmp_path / "panos" / f"{panos[0]}.jpg").is_file()


def test_a_next_link_that_repeats_a_page_is_not_followed_again(srv, caplog):
    items = _points(20)
    FakeMapillary(srv, items)
    calls = []

    def looping(request) -> Response:  # every page says "next: the first page again"
        calls.append(request)
        if len(calls) > 20:  # stops the loop on code that follows it, so the test fails instead of hanging
            return Response(200, b'{"data": []}', {"Content-Type": "application/json"})
        bbox = request.param("bbox")
        w, s, e, n = (float(v) for v in bbox.split(","))
        page = [it for it in items if w <= it["computed_geometry"]["coordinates"][0] <= e
                and s <= it["computed_geometry"]["coordinates"][1] <= n][:3]
        body = {"data": page, "paging": {"next": f"{srv.url}/images?bbox={bbox}&limit=8&fields=id"}}
        return Response(200, json.dumps(body).encode(), {"Content-Type": "application/json"})

    srv.route("GET", "/images", looping)
    with _source(srv) as ml, caplog.at_level(logging.WARNING):
        images, full = ml.list_box(BOX)
    assert len(calls) == 2 and len(images) == 6 and not full
    assert "repeats a page already listed" in caplog.text


def test_the_token_in_a_next_link_is_not_sent_in_the_url(srv):
    items = _points(20)
    FakeMapillary(srv, items, paging=True)
    with _source(srv) as ml:
        assert len(list(ml.iter_listing())) == 23
    followed = [r for r in srv.log if r.path == "/images" and r.param("after")]
    assert followed and all(r.param("fields") for r in followed)
    for r in srv.log:  # the next links carry access_token=leaked: only the header may carry a token
        assert "token" not in r.raw_query and r.headers.get("authorization") == f"OAuth {TOKEN}"
