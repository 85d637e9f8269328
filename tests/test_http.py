"""The shared HTTP client (afford._http) against local servers on 127.0.0.1: retries, Retry-After,
the per-attempt time limit, and which failures are permanent."""

from __future__ import annotations

import math
import socket
import threading
import time
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime

import pytest

from afford._errors import AffordError, HTTPStatusError, InputError, NetworkError
from afford._http import HttpClient, HttpConfig, _retry_after_s
from replay_server import Fault, ReplayServer, Response


def _client(sleeps: list[float], **kw) -> HttpClient:
    config = HttpConfig(**{"timeout_s": 10.0, "retries": 2, "backoff_s": 1.0, "max_backoff_s": 60.0, **kw})
    return HttpClient("Svc", config, sleep=sleeps.append)


@pytest.fixture()
def srv():
    with ReplayServer() as server:
        server.route("GET", "/x", json_body={"ok": 1})
        yield server


# ----------------------------------------------------------------------------- Retry-After


def test_retry_after_seconds_dates_and_nonsense():
    now = datetime(2024, 5, 1, 12, 0, 0, tzinfo=UTC)
    assert _retry_after_s("7", now=now) == 7.0
    assert _retry_after_s(" 2.5 ", now=now) == 2.5
    assert _retry_after_s(format_datetime(now + timedelta(seconds=30), usegmt=True), now=now) == 30.0
    assert _retry_after_s("Wed, 01 May 2024 12:00:45 -0000", now=now) == 45.0  # no zone: UTC
    assert _retry_after_s(format_datetime(now - timedelta(hours=1), usegmt=True), now=now) == 0.0  # past: now
    for nonsense in ("-1", "nan", "inf", "-inf", "1e999", "soon", "", None):
        assert _retry_after_s(nonsense, now=now) is None, nonsense


def test_retry_after_as_an_http_date_is_honoured_and_odd_values_never_reach_sleep(srv):
    when = format_datetime(datetime.now(UTC) + timedelta(seconds=30), usegmt=True)
    sleeps: list[float] = []
    srv.faults("GET", "/x", [Fault.status(429, retry_after=when)])
    assert _client(sleeps).get(srv.url + "/x").json() == {"ok": 1}
    assert 27.0 <= sleeps[0] <= 30.0  # the date, not a random backoff of at most 1 s

    for value in ("-1", "nan", "inf", "99999"):
        sleeps = []
        srv.faults("GET", "/x", [Fault.status(429, retry_after=value)])
        assert _client(sleeps, max_backoff_s=5.0).get(srv.url + "/x").json() == {"ok": 1}
        (wait,) = sleeps
        assert math.isfinite(wait) and 0.0 <= wait <= 5.0, (value, wait)
    assert sleeps == [5.0]  # a huge Retry-After is capped at max_backoff_s

    srv.faults("GET", "/x", [Fault.status(429, retry_after="-1"), Fault.status(503, retry_after="nan")])
    real = HttpClient("Svc", HttpConfig(retries=2, backoff_s=0.01))  # time.sleep itself: no ValueError
    assert real.get(srv.url + "/x").json() == {"ok": 1}


# ----------------------------------------------------------------------------- the time limit of one attempt


def _drip_server(n_bytes: int, every_s: float) -> tuple[socket.socket, int]:
    """A server whose body arrives one byte every ``every_s`` seconds (each read is quick; the whole is slow)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(5)

    def serve() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            with conn:
                conn.recv(65536)
                try:
                    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: %d\r\nConnection: close\r\n\r\n" % n_bytes)
                    for _ in range(n_bytes):
                        time.sleep(every_s)
                        conn.sendall(b"x")
                except OSError:  # the client gave up
                    pass

    threading.Thread(target=serve, daemon=True).start()
    return server, server.getsockname()[1]


def test_timeout_limits_the_whole_attempt_not_each_read():
    server, port = _drip_server(n_bytes=12, every_s=0.3)  # 3.6 s in all, never 1 s without a byte
    try:
        client = HttpClient("Svc", HttpConfig(timeout_s=1.0, retries=1, backoff_s=0.01), sleep=lambda s: None)
        # without a whole-attempt limit every read is quick and the 3.6 s drip succeeds
        with pytest.raises(NetworkError, match=r"Svc failed for http://127.0.0.1:\d+/ after 2 attempts: timed out after 1 s"):
            client.get(f"http://127.0.0.1:{port}/")
    finally:
        server.close()


def test_a_fast_body_is_untouched_by_the_time_limit(srv):
    big = bytes(range(256)) * 20000  # 5 MB in many chunks
    srv.route("GET", "/big", body=big)
    assert HttpClient("Svc", HttpConfig(timeout_s=10.0)).get(srv.url + "/big").content == big


# ----------------------------------------------------------------------------- what is retried, what is not


@pytest.mark.parametrize("code", [400, 404, 410, 422])
def test_permanent_4xx_is_an_http_status_error_at_once(srv, code):
    srv.faults("GET", "/x", [Fault.status(code, body=b"no such thing")])
    sleeps: list[float] = []
    with pytest.raises(HTTPStatusError, match=rf"Svc answered HTTP {code} for http://127.0.0.1:\d+/x: no such thing") as info:
        _client(sleeps).get(srv.url + "/x?token=secret")
    assert info.value.status_code == code and "secret" not in str(info.value)
    assert not isinstance(info.value, NetworkError) and isinstance(info.value, AffordError)
    assert srv.count("/x") == 1 and sleeps == []  # not retried


@pytest.mark.parametrize("code", [408, 429, 500, 503])
def test_transient_statuses_are_still_retried(srv, code):
    srv.faults("GET", "/x", [Fault.status(code)])
    assert _client([], backoff_s=0.001).get(srv.url + "/x").json() == {"ok": 1}
    assert srv.count("/x") == 2


def test_a_corrupt_compressed_body_is_retried_then_a_one_line_network_error(srv):
    srv.route("GET", "/gz", lambda r: Response(200, b"this is not gzip", {"Content-Encoding": "gzip"}))
    with pytest.raises(NetworkError, match=r"Svc failed for http://127.0.0.1:\d+/gz after 3 attempts: the body did not decode"):
        _client([], backoff_s=0.001).get(srv.url + "/gz")
    assert srv.count("/gz") == 3


@pytest.mark.parametrize("url", ["127.0.0.1:9/x", "ftp://127.0.0.1/x", "http://"])
def test_a_url_without_http_scheme_or_host_is_an_input_error(url):
    with pytest.raises(InputError, match="not a usable URL .*needs http:// or https:// and a host"):
        _client([]).get(url)


@pytest.mark.parametrize("code", [404, 500])
def test_credentials_in_the_url_never_reach_the_message(srv, code):
    srv.faults("GET", "/x", [Fault.status(code)] * 3)
    url = srv.url.replace("://", "://me:hunter2@") + "/x?token=secret#part"
    with pytest.raises(AffordError) as info:
        _client([], backoff_s=0.001).get(url)
    assert f"for {srv.url}/x" in str(info.value)
    assert not any(s in str(info.value) for s in ("hunter2", "me:", "secret", "#part"))


@pytest.mark.parametrize("values,pattern", [
    ({"retries": -1}, r"retries must be an integer >= 0, got -1"),
    ({"retries": 2.5}, r"retries must be an integer >= 0, got 2.5"),
    ({"timeout_s": 0}, r"timeout_s must be a finite number > 0, got 0"),
    ({"timeout_s": float("inf")}, r"timeout_s must be a finite number > 0, got inf"),
    ({"backoff_s": -1.0, "rate_per_s": float("nan")}, r"backoff_s must be .*; rate_per_s must be a finite number >= 0"),
])
def test_config_refuses_values_that_would_misbehave(values, pattern):
    # retries=-1 made "failed after 0 attempts" without one; an infinite timeout waits forever
    with pytest.raises(InputError, match=pattern):
        HttpConfig(**values)
    assert HttpConfig(timeout_s=5, retries=0, backoff_s=0, rate_per_s=0).retries == 0
