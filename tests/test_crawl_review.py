"""Review s21, Google Street View collection: failing tests for the bugs found.

Each test fails on the code as reviewed and should pass once its bug is fixed.
Everything runs against tiny in-memory graphs or the local replay server.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from afford._errors import InputError
from afford.cli import main
from afford.imagery.base import check_pano_id
from afford.imagery.crawl import crawl
from replay_server import ReplayServer
from test_crawl import _state, build_grid_source
from test_streetview import FakeStreetView, grid_bodies

# ----------------------------------------------------------------------------- base.check_pano_id


@pytest.mark.parametrize("bad", ["abc\n", "g_0_0\n"])
def test_check_pano_id_refuses_a_trailing_newline(bad: str):
    """Docstring: "Allowed: 1-128 characters of A-Z a-z 0-9 _ -". ``re.match`` with ``$`` also accepts
    a trailing newline, so ``"abc\\n"`` passes and a crawl writes ``panos/abc\\n.jpg``."""
    with pytest.raises(InputError, match="unsafe panorama id"):
        check_pano_id(bad)


def test_a_seed_with_a_trailing_newline_is_refused_not_crawled(tmp_path: Path):
    source = build_grid_source(rows=1, cols=2, missing=())
    source.panoramas["g_0_0\n"] = source.panoramas["g_0_0"]
    with pytest.raises(InputError, match="unsafe panorama id"):
        crawl(source, tmp_path, seeds=["g_0_0\n"])
    assert not any("\n" in p.name for p in tmp_path.rglob("*"))


# ----------------------------------------------------------------------------- afford fetch gsv --base-url


@pytest.fixture()
def srv():
    with ReplayServer() as server:
        yield server


def _fetch(out: Path, base_url: str) -> list[str]:
    return ["fetch", "gsv", "--seed", "sv00", "--out", str(out), "--rate", "0", "--retries", "0",
            "--timeout", "2", "--base-url", base_url]


def test_a_base_url_with_a_bad_port_is_exit_2(tmp_path: Path, capsys):
    """``--base-url http://127.0.0.1:port`` passes ``_base_url`` (scheme and netloc present); httpx then
    refuses every URL (InvalidURL -> InputError), which the crawl records as the seed's own permanent
    ``bad_input`` failure, and the command exits 0 ("saved 0 ... failed 1 (bad_input 1)")."""
    rc = main(_fetch(tmp_path / "o", "http://127.0.0.1:port"))
    err = capsys.readouterr().err
    assert rc == 2, "a bad --base-url is bad user input: one line, exit 2"
    assert "--base-url" in err


def test_a_bad_base_url_does_not_poison_the_crawl_folder(srv, tmp_path: Path, capsys):
    """After the run with the mistyped --base-url the seed sits in the state as failed ``bad_input``; the
    job does not include the base URL, so the corrected command resumes that state and saves nothing."""
    FakeStreetView(srv, grid_bodies(1, 3))
    out = tmp_path / "o"
    main(_fetch(out, "http://127.0.0.1:port"))
    assert main(_fetch(out, srv.url)) == 0, capsys.readouterr().err
    done = [i for i, _ in _state(out)[1]]
    assert done == ["sv00", "sv01", "sv02"]


def test_a_base_url_whose_host_does_not_encode_is_one_line_not_a_traceback(tmp_path: Path, capsys):
    """``--base-url http://mirror..example.org`` (a doubled dot) passes ``_base_url``; the IDNA encoding
    of the host raises a bare ``UnicodeError`` inside httpx, which no layer catches: a traceback."""
    rc = main(_fetch(tmp_path / "o", "http://mirror..example.org"))
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
