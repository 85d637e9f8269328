"""Overpass fetch against a local replay server: cache, retries, offline, bad answers."""

from __future__ import annotations

import gzip
import json
import socket

import pytest

from afford._errors import InputError, NetworkError
from afford._http import HttpConfig
from afford.cli import main
from afford.geo import parse_bbox
from afford.osm import OverpassConfig, RoadNetwork, fetch_overpass
from afford.osm.overpass import overpass_query
from osm_fixtures import OsmBuilder
from replay_server import Fault, ReplayServer

BBOX = (59.99, 5.94, 60.01, 5.96)


def answer() -> dict:
    b = OsmBuilder()
    b.node("a", 0, -50), b.node("b", 0, 50)
    b.way(1, ["a", "b"], highway="residential", lanes="2")
    return b.overpass_json()


def config(url: str) -> OverpassConfig:
    return OverpassConfig(url=url, http=HttpConfig(timeout_s=10.0, retries=2, backoff_s=0.01))


def test_fetch_writes_cache_and_reuses_it(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/api/interpreter", json_body=answer())
        url = srv.url + "/api/interpreter"
        out = fetch_overpass(BBOX, tmp_path / "map.json.gz", config=config(url), cache_dir=tmp_path / "cache")
        again = fetch_overpass(BBOX, tmp_path / "again.json", config=config(url), cache_dir=tmp_path / "cache")
        assert srv.count("/api/interpreter") == 1  # the second fetch came from the cache
        body = srv.log[0].body.decode()
    assert "way%5B%22highway%22%5D" in body or 'way["highway"]' in body
    assert json.loads(gzip.decompress(out.read_bytes()))["elements"]
    assert RoadNetwork.from_file(again).way_id.tolist() == [1]


def test_fetch_retries_transient_faults(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=answer())
        srv.faults("POST", "/i", [Fault.status(429, retry_after="0"), Fault.status(504), Fault.truncate()])
        cfg = OverpassConfig(url=srv.url + "/i", http=HttpConfig(timeout_s=10.0, retries=3, backoff_s=0.01))
        fetch_overpass(BBOX, tmp_path / "m.json", config=cfg, cache_dir=tmp_path / "c")
        assert srv.count("/i") == 4


def test_fetch_gives_up_with_a_clear_error(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=answer())
        srv.faults("POST", "/i", [Fault.status(500)] * 5)
        with pytest.raises(NetworkError, match="Overpass failed .* after 3 attempts: HTTP 500"):
            fetch_overpass(BBOX, tmp_path / "m.json", config=config(srv.url + "/i"), cache_dir=tmp_path / "c")
    assert not (tmp_path / "m.json").exists()


def test_offline_is_a_clear_error(tmp_path):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(NetworkError, match="cannot connect"):
        fetch_overpass(BBOX, tmp_path / "m.json", config=config(f"http://127.0.0.1:{port}/i"), cache_dir=tmp_path / "c")


def test_overpass_runtime_error_is_not_cached(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body={"elements": [], "remark": "runtime error: Query timed out in \"query\""})
        with pytest.raises(InputError, match="Overpass reported an error"):
            fetch_overpass(BBOX, tmp_path / "m.json", config=config(srv.url + "/i"), cache_dir=tmp_path / "c")
    assert not list((tmp_path).rglob("*.json.gz"))


def test_bbox_checks():
    assert parse_bbox("60,5,60.1,5.1") == (60.0, 5.0, 60.1, 5.1)
    with pytest.raises(InputError, match="has 3 numbers, expected four"):
        parse_bbox("60,5,60.1")
    with pytest.raises(InputError, match="south 61.0 must be below north 60.0"):
        parse_bbox("61,5,60,6")
    with pytest.raises(InputError, match="square degrees"):
        fetch_overpass((50, 0, 52, 2), "x.json")
    assert "(59.9900000,5.9400000,60.0100000,5.9600000)" in overpass_query(BBOX)


def test_cli_fetch(tmp_path, capsys):
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=answer())
        code = main(["osm", "fetch", "--bbox", "59.99,5.94,60.01,5.96", "--out", str(tmp_path / "m.json"),
                     "--url", srv.url + "/i", "--cache-dir", str(tmp_path / "c")])
    assert code == 0 and (tmp_path / "m.json").is_file()
    assert main(["osm", "fetch", "--bbox", "bad", "--out", str(tmp_path / "x.json")]) == 2
    assert "four numbers" in capsys.readouterr().err
    bbox = ["--bbox", "59.99,5.94,60.01,5.96", "--out", str(tmp_path / "y.json")]
    assert main(["osm", "fetch", *bbox, "--retries", "-1"]) == 2  # it said "after 0 attempts" once offline
    assert "retries must be an integer >= 0, got -1" in capsys.readouterr().err
    assert main(["osm", "fetch", *bbox, "--timeout", "0"]) == 2
    assert "timeout_s must be a finite number > 0" in capsys.readouterr().err


def test_an_answer_that_is_not_json_names_the_server_without_its_credentials(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/i", body=b"<html>busy</html>")
        url = srv.url.replace("://", "://me:hunter2@") + "/i?key=secret"
        with pytest.raises(NetworkError, match=r"Overpass at http://127\.0\.0\.1:\d+/i did not answer JSON") as info:
            fetch_overpass(BBOX, tmp_path / "m.json", config=config(url), cache_dir=tmp_path / "c")
    assert "hunter2" not in str(info.value) and "secret" not in str(info.value)


@pytest.mark.parametrize("out,pattern", [("afile/m.json", r"cannot be created below .*afile: it is a file"),
                                         ("adir.json", r"adir\.json: output names a folder")])
def test_an_unusable_output_is_refused_before_asking_overpass(tmp_path, out, pattern):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir.json").mkdir()
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=answer())
        with pytest.raises(InputError, match=pattern):
            fetch_overpass(BBOX, tmp_path / out, config=config(srv.url + "/i"), cache_dir=tmp_path / "c")
        assert srv.count("/i") == 0


def test_a_damaged_cache_entry_is_fetched_again(tmp_path):
    with ReplayServer() as srv:
        srv.route("POST", "/i", json_body=answer())
        cfg = config(srv.url + "/i")
        fetch_overpass(BBOX, tmp_path / "m.json", config=cfg, cache_dir=tmp_path / "c")
        (entry,) = (tmp_path / "c").iterdir()
        entry.write_bytes(entry.read_bytes()[:20])  # cut short, e.g. a full disk or a copy interrupted
        again = fetch_overpass(BBOX, tmp_path / "again.json", config=cfg, cache_dir=tmp_path / "c")
        assert srv.count("/i") == 2
    assert RoadNetwork.from_file(again).way_id.tolist() == [1]
    assert json.loads(gzip.decompress(entry.read_bytes()))["elements"]  # and the entry repaired
