"""Review s21b: the changes of session 21 (5d23c22..HEAD), failing tests for the bugs they introduce or leave.

Each test fails on the code as reviewed because of a bug, and passes once it is fixed. Fixtures are tiny
and built here; the Street View test reads the recorded streetlevel photometa responses in shared data.
"""

from __future__ import annotations

import gc
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

# ----------------------------------------------------------------------------- image cache: version lock


def test_two_jobs_starting_together_on_a_new_cache_both_start_and_share_one_build(tmp_path, monkeypatch):
    """Two jobs on one dataset that start together (a sweep, K folds launched at once) both take the
    version's shared hold, both see no cache, both ask for the exclusive hold. flock converts a hold by
    dropping it first, so one gets it and builds; but it then goes back to a SHARED hold for its whole
    lifetime, and the other's exclusive request waits for
    that hold to end: the second job sits blocked until the first job's training is over, instead of
    reusing the cache that was built (the class docstring: "the later one reusing the earlier's")."""
    import afford.dataset.reader as reader
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "d", 6, seed=2, size=32)
    both_hold_shared = threading.Barrier(2, timeout=5)
    original = reader.shared_lock

    def hold(lock_path):
        f = original(lock_path)
        try:  # the two jobs' shared holds are both taken before either checks for the file
            both_hold_shared.wait()
        except threading.BrokenBarrierError:
            pass
        return f

    monkeypatch.setattr(reader, "shared_lock", hold)
    caches: list = []
    errors: list = []

    def job():
        try:
            caches.append(reader.ImageCache(ds, size=32, progress=False, workers=1))  # kept: a job's lifetime
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=job, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        for t in threads:
            t.join(timeout=2)  # building 6 images of 32 px takes a fraction of a second
        blocked = sum(t.is_alive() for t in threads)
        assert not errors, errors
        assert blocked == 0, "the second job waits on the exclusive lock for as long as the first job holds its cache"
        assert len(caches) == 2 and caches[0].path == caches[1].path
    finally:
        caches.clear()  # release the first job's shared hold so that a blocked thread can end
        gc.collect()
        for t in threads:
            t.join(timeout=2)
        caches.clear()
        gc.collect()


def test_rerunning_a_cache_build_interrupted_in_an_interactive_session_resumes_instead_of_hanging(tmp_path, monkeypatch):
    """A build interrupted by Ctrl-C (the class docstring: an interrupted build resumes where it stopped)
    leaves its exception in sys.last_traceback in a REPL or notebook; that traceback keeps the failed
    ImageCache, and with it its lock file's shared hold (exclusive()'s finally goes back to LOCK_SH and
    nothing closes the file when __init__ raises). Re-running the same line then asks for the exclusive
    hold on the same version and waits for ever on its own process's dead object."""
    import afford.dataset.reader as reader
    from afford.dataset.synthetic import make_toy_dataset

    ds = make_toy_dataset(tmp_path / "d", 6, seed=2, size=32)
    decode = reader.decode_image

    def interrupted(path, size=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(reader, "decode_image", interrupted)
    with pytest.raises(KeyboardInterrupt) as kept:  # what sys.last_traceback holds in a REPL
        reader.ImageCache(ds, size=32, progress=False, workers=1)
    monkeypatch.setattr(reader, "decode_image", decode)
    done: list = []
    rerun = threading.Thread(target=lambda: done.append(reader.ImageCache(ds, size=32, progress=False, workers=1)),
                             daemon=True)
    rerun.start()
    rerun.join(timeout=3)
    hung = rerun.is_alive()
    del kept  # the interactive user's next exception would replace it; release the hold for the thread
    gc.collect()
    rerun.join(timeout=3)
    done.clear()
    assert not hung, "the re-run blocks on the shared hold of the interrupted ImageCache"


# ----------------------------------------------------------------------------- streetlevel Street View files

def _third_party_download(monkeypatch, tmp_path: Path, shared_data: Path):
    """A user-published Street View panorama (photometa recorded by streetlevel's test suite) saved exactly
    as ``streetlevel.streetview.download_panorama`` saves one (its own code); the CDN download is replaced
    by a small in-memory JPEG. Returns the parsed panorama and the file's folder."""
    pytest.importorskip("streetlevel")
    src = shared_data / "gsv-api-responses-streetlevel" / "streetview" / "ari_with_timestamp_in_12.json"
    if not src.is_file():
        pytest.skip(f"recorded photometa not present: {src}")
    from PIL import Image
    from streetlevel.streetview import parse
    from streetlevel.streetview import streetview as sv_module

    pano = parse.parse_panorama_id_response(json.loads(src.read_text()))
    assert pano.is_third_party and pano.uploader not in (None, "Google")  # "Paul Carlin"

    def download_file(url, path, session=None):
        Image.fromarray(np.full((32, 64, 3), 120, np.uint8)).save(path, format="jpeg")

    monkeypatch.setattr(sv_module, "download_file", download_file)
    folder = tmp_path / "xmp"
    folder.mkdir()
    sv_module.download_panorama(pano, str(folder / "published.jpg"), zoom=0)
    return pano, folder


def test_a_user_published_street_view_download_reads_back_its_heading(tmp_path, monkeypatch, shared_data):
    """streetlevel writes every Street View panorama's heading negated (streetview.py
    _build_output_metadata_object: heading=-pano.heading), third-party ones included (download_panorama's
    is_third_party branch calls add_metadata with the same object), but as creator it writes the
    uploader's name (creator=pano.uploader if not None else "Google"). local.py only un-negates files
    whose Artist and Copyright are "Google", so this file's heading reads 360 - 85.64 = 274.36; afford's
    own StreetViewSource gives degrees(pano.heading) = 85.64 for the same panorama."""
    from afford.imagery.local import LocalFolderSource

    pano, folder = _third_party_download(monkeypatch, tmp_path, shared_data)
    src = LocalFolderSource(folder)
    assert src.pano_ids == ["published"], src.skipped
    assert src["published"].heading_deg == pytest.approx(math.degrees(pano.heading) % 360.0, abs=0.01)


def test_a_user_published_street_view_download_keeps_its_capture_date(tmp_path, monkeypatch, shared_data):
    """The same file's Exif DateTime is str(pano.date) = "2024-08-05 05:53:06.769000+00:00" (streetlevel
    writes str(date) for Street View); _exif_date accepts "YYYY:MM:DD" and now "YYYY-MM[-DD]" only, so the
    date is dropped, where StreetViewSource keeps it (2024-08-05...)."""
    from afford.imagery.local import LocalFolderSource

    pano, folder = _third_party_download(monkeypatch, tmp_path, shared_data)
    got = LocalFolderSource(folder)["published"].capture_date
    assert got is not None and got.startswith("2024-08-05"), got


# ----------------------------------------------------------------------------- human answers CSV


def test_a_row_with_more_answers_than_the_header_names_is_refused_not_silently_cut(tmp_path):
    """index_col=False makes pandas drop every field past the header's names (only a ParserWarning on
    stderr): a header that forgot a column ("view_id,heading_angle,num_lanes" over rows of four values,
    the rater's intersection_ahead answer third) is read as num_lanes = the intersection answer, and the
    real num_lanes answer vanishes. RFC 4180: each record has as many fields as the header. Only empty
    trailing fields (a spreadsheet's trailing comma) may be dropped; a non-empty extra is an error."""
    from afford._errors import InputError
    from afford.evaluate import read_human

    path = tmp_path / "human.csv"
    path.write_text("view_id,heading_angle,num_lanes\np1,10,1,2\np2,-5,1,3\n")  # read: num_lanes 1, 1
    with pytest.raises(InputError, match="human.csv"):
        read_human(path)


def test_rows_that_only_end_in_a_comma_still_read(tmp_path):
    """The case the change fixed (kept here so a fix of the test above does not undo it)."""
    from afford.evaluate import read_human

    path = tmp_path / "human.csv"
    path.write_text("view_id,heading_angle,num_lanes\np1,10,2,\np2,-5,3,\n")
    got = read_human(path)
    assert got.loc["p1", "heading_angle"] == 10 and got.loc["p2", "num_lanes"] == 3


# ----------------------------------------------------------------------------- --base-url


def test_a_base_url_with_an_unclosed_ipv6_bracket_is_one_error_line(tmp_path, monkeypatch, capsys):
    """urlsplit itself raises ValueError("Invalid IPv6 URL") for "http://[::1:8080" (and for a bracketed
    host that is not an address); _base_url calls urlsplit outside its try, so the CLI ends in a
    traceback instead of the one line and exit 2 it gives a bad port."""
    from afford.cli import main

    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|1|x")
    code = main(["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--out", str(tmp_path / "ml"),
                 "--base-url", "http://[::1:8080"])
    assert code == 2
    assert "--base-url" in capsys.readouterr().err


# ----------------------------------------------------------------------------- Mapillary truncated boxes


def test_a_truncated_box_is_counted_once_in_the_run_that_lists_it(tmp_path, monkeypatch, capsys):
    """The seeder runs iter_listing from the first box again at every refill (each call skips the boxes
    already listed); the new resume marker makes each such skip append the truncated box to
    ``source.truncated`` again, so one truncated box is reported as several ("warning: N boxes returned
    a full page at the minimum size"), N growing with the number of refills after it."""
    from afford.cli import main
    from replay_server import ReplayServer
    from test_mapillary_review import TOKEN, _fake, _item

    cluster = [_item(100 + i, 7.001, 45.001) for i in range(9)]  # one point, page limit 8: truncated
    spread = [_item(200 + i, 7.003 + 0.0009 * i, 45.002 + 0.0009 * i) for i in range(8)]  # later refills
    with ReplayServer() as srv:
        _fake(srv, cluster + spread)
        monkeypatch.setenv("MAPILLARY_TOKEN", TOKEN)
        out = tmp_path / "ml"
        assert main(["fetch", "mapillary", "--bbox", "45,7,45.01,7.01", "--out", str(out), "--page-limit", "8",
                     "--rate", "0", "--base-url", srv.url]) == 0
    err = capsys.readouterr().err
    assert json.loads((out / "crawl.json").read_text())["truncated_boxes"].__len__() == 1
    assert "warning: 1 boxes returned a full page" in err, err
