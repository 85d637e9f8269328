"""Review s21: Mapillary listing and the CLI, against a local replay server (failing tests for real bugs)."""

from __future__ import annotations

import json

import pytest

from afford._http import HttpClient, HttpConfig
from afford.cli import main
from afford.imagery.mapillary import BBox, MapillaryConfig, MapillarySource, _is_oauth_failure
from replay_server import ReplayServer, Response
from test_mapillary import _jpeg

TOKEN = "MLY|1234567890|s3cr3t-t0ken-value"
BOX = BBox(45.0, 7.0, 45.01, 7.01)


def _item(i: int, lon: float, lat: float, **extra) -> dict:
    return {"id": str(i), "computed_geometry": {"type": "Point", "coordinates": [lon, lat]},
            "computed_compass_angle": 10.0, "captured_at": 1600000000000, "is_pano": True,
            "sequence": "s1", **extra}


def _client() -> HttpClient:
    return HttpClient("Mapillary", HttpConfig(timeout_s=5.0, retries=0, backoff_s=0.0),
                      sleep=lambda s: None, is_auth_failure=_is_oauth_failure)


@pytest.fixture()
def srv():
    with ReplayServer() as server:
        yield server


def _json(body) -> Response:
    return Response(200, json.dumps(body).encode(), {"Content-Type": "application/json"})


# ----------------------------------------------------------------------------- malformed listing elements


def test_a_listing_element_that_is_not_an_object_is_skipped_not_a_traceback(srv):
    # The listing skips images it cannot use (ImageRejected / InputError are caught per item), but an
    # element of 'data' that is not a JSON object (null, a string) raises AttributeError out of
    # MapillaryImage.from_api and aborts the whole crawl with a traceback.
    srv.route("GET", "/images", lambda r: _json({"data": [None, "oops", _item(7, 7.005, 45.005)]}))
    with MapillarySource(BOX, token=TOKEN, config=MapillaryConfig(page_limit=100), base_url=srv.url,
                         client=_client()) as ml:
        images, full = ml.list_box(BOX)
    assert [im.image_id for im in images] == ["7"] and not full


@pytest.mark.parametrize("captured_at", [1e20, 4e14, -1e17])
def test_an_out_of_range_captured_at_does_not_abort_the_listing(srv, captured_at):
    # captured_at is epoch milliseconds; a value beyond datetime's range (year > 9999: > 2.5e14 ms, or a
    # corrupt EXIF time) makes datetime.fromtimestamp raise OSError / ValueError / OverflowError, none of
    # which list_box catches: one bad image stops the listing of the whole box with a traceback.
    items = [_item(7, 7.005, 45.005), _item(8, 7.006, 45.006, captured_at=captured_at)]
    srv.route("GET", "/images", lambda r: _json({"data": items}))
    with MapillarySource(BOX, token=TOKEN, config=MapillaryConfig(page_limit=100), base_url=srv.url,
                         client=_client()) as ml:
        images, _ = ml.list_box(BOX)
    ids = {im.image_id: im for im in images}
    assert "7" in ids  # the good image survives
    assert "8" not in ids or ids["8"].captured_at is None  # the bad one is skipped or loses its date only


# ----------------------------------------------------------------------------- truncation is never silent




def _fake(srv: ReplayServer, items: list[dict]) -> None:
    def images(request) -> Response:
        w, s, e, n = (float(v) for v in request.param("bbox").split(","))
        limit = int(request.param("limit"))
        inside = sorted((it for it in items if w <= it["computed_geometry"]["coordinates"][0] <= e
                         and s <= it["computed_geometry"]["coordinates"][1] <= n), key=lambda it: it["id"])
        page = [{**it, "thumb_2048_url": f"{srv.url}/thumb?id={it['id']}"} for it in inside[:limit]]
        return _json({"data": page})

    srv.route("GET", "/images", images)
    srv.route("GET", "/thumb", lambda r: Response(200, _jpeg(128, 64, int(r.param("id"))),
                                                  {"Content-Type": "image/jpeg"}))


def test_a_truncated_box_is_still_reported_by_the_run_that_resumes_the_crawl(srv, tmp_path, capsys, monkeypatch):
    # Nine images on one point: the box stays full (page limit 8) down to the minimum size, so one image
    # there is missing whatever the listing does. The module promises such a box is "never silently"
    # truncated, but the warning exists only in the run that listed the box: the resumed run skips the
    # box (its step is recorded) without re-adding it to `truncated`, finishes the crawl, and says nothing;
    # crawl.json does not record it either.
    cluster = [_item(100 + i, 7.001, 45.001) for i in range(9)]
    spread = [_item(200 + i, 7.006 + 0.0005 * i, 45.006) for i in range(3)]
    _fake(srv, cluster + spread)
    monkeypatch.setenv("MAPILLARY_TOKEN", TOKEN)
    out = tmp_path / "ml"
    args = ["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--out", str(out), "--page-limit", "8",
            "--rate", "0", "--base-url", srv.url]
    assert main([*args, "--max", "1"]) == 0  # run 1 lists the truncated box first, then stops at --max
    first = capsys.readouterr().err
    assert "full page at the minimum size" in first
    assert main(args) == 0  # run 2 resumes and completes the crawl
    second = capsys.readouterr().err
    summary = (out / "crawl.json").read_text()
    assert "full page at the minimum size" in second or "truncated" in summary, (
        "the run that completes the crawl does not say that a box may be missing images")
