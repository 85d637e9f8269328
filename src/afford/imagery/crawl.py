"""Resumable breadth-first crawling and downloading of street-level imagery.

:func:`crawl` walks a link graph breadth-first from seed ids, as Sun et al. and
Seff & Xiao collect Street View (each panorama's neighbours are the next
level), or downloads a flat list (a Mapillary bounding-box listing: no links).
Every item is saved as ``DIR/panos/<id>.jpg`` (360 panoramas) or
``DIR/perspective/<id>.jpg`` (perspective shots), and ``DIR/panoramas.csv``
(plus ``DIR/perspective.csv``) lists the saved ones in the sidecar format that
:class:`afford.imagery.local.LocalFolderSource` reads back::

    pano_id,image,lat,lon,heading_deg,capture_date,links,source
    abc,panos/abc.jpg,37.8,-122.4,261.07,2015-07,def@80.29@Green St;ghi@224.04@,gsv

followed by the rig's ``pitch_deg, roll_deg`` and the GSV XML tilt
``tilt_yaw_deg, tilt_pitch_deg`` (empty where unknown), so that a crawl of a
local GSV folder keeps what levels its crops.

State lives in ``DIR/crawl_state.sqlite``: one row per known id with its BFS
level, discovery order, status (``pending``/``done``/``failed`` with a reason)
and sidecar record. A failure for network reasons (``network: ...``, the
service kept failing after every retry) is not the item's fault: the run tries
such an item once more before it goes a level deeper (so a blip keeps the
breadth-first order and does not cut off the graph behind the item), and every
run starts by putting such items back in the frontier, so a plain rerun retries
them again and reaches the panoramas behind them. Failures that are the item's own
(``not_found``, ``http_404``, ``blank_or_partial``...) stay failed unless
``retry_failed`` is set. ``DIR/crawl.json`` says how the last run ended
(``status``: ``running``, ``frontier_empty``, ``max_panos``, ``interrupted``,
``network_error`` or ``error``). SQLite rather than a JSON file because a country-scale
crawl has millions of ids: a JSON state would be rewritten whole after every
panorama (quadratic), while SQLite updates one row per panorama in a
transaction that a kill cannot tear. The BFS frontier is simply the pending
rows in discovery order.

Crash safety: the image is written to a temporary file and renamed, then its
row is marked done (and its neighbours enqueued) in one transaction. Killed at
any moment, a rerun of the same command finds the same pending frontier; an
image present but not yet recorded is verified (decoded, checked) and
recorded without downloading it again; so nothing is lost or fetched twice
and the final set *and order* equal those of an uninterrupted crawl.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import sqlite3
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from afford._errors import AffordError, BadURLError, HTTPStatusError, InputError, NetworkError
from afford._io import (
    atomic_open,
    job_lock,
    remove_stale_temps,
    write_bytes_atomic,
    write_json_atomic,
)
from afford.imagery.base import (
    PanoLink,
    Panorama,
    check_equirect,
    check_pano_id,
    decode_bgr,
    is_blank_or_partial,
)

log = logging.getLogger(__name__)

STATE_FILE = "crawl_state.sqlite"
SUMMARY_FILE = "crawl.json"
SIDECAR_FILE = "panoramas.csv"
PERSPECTIVE_SIDECAR_FILE = "perspective.csv"
SIDECAR_COLUMNS = ("pano_id", "image", "lat", "lon", "heading_deg", "capture_date", "links", "source",
                   "pitch_deg", "roll_deg", "tilt_yaw_deg", "tilt_pitch_deg")
#: Street View's rig orientation (photometa tilt and roll, degrees), kept so that no metadata is lost;
#: ``build-dataset`` does not level with them yet (their sign convention is unmeasured: docs/gsv-tilt.md).
RIG_COLUMNS = ("pitch_deg", "roll_deg")
#: The GSV XML tilt (``PanoTilt.from_extra``) of panoramas crawled from a local folder, which levels their crops.
TILT_COLUMNS = ("tilt_yaw_deg", "tilt_pitch_deg")
PANO_DIR = "panos"
PERSPECTIVE_DIR = "perspective"
_STATE_VERSION = 1


class ImageRejected(Exception):
    """This item cannot be used (not found, third-party, blank stitch...): record it as failed.

    Not an :class:`afford._errors.AffordError`: it never reaches the user as an
    error, only as a ``failed`` row with ``reason``. ``links`` are still followed
    when the metadata was readable, so one bad image does not cut the graph.
    """

    def __init__(self, reason: str, *, links: Sequence[PanoLink] = ()) -> None:
        super().__init__(reason)
        self.reason = reason
        self.links = tuple(links)


class CrawlSource(Protocol):
    """What :func:`crawl` needs of a service.

    ``resolve`` turns an id (and the record stored when it was enqueued, if
    any) into a :class:`Panorama` with its links, or ``None`` when it does not
    exist; it may raise :class:`ImageRejected`. ``fetch_jpeg`` downloads the
    image and returns JPEG bytes (the crawler verifies them before saving).
    """

    name: str

    def resolve(self, item_id: str, record: Mapping[str, Any] | None) -> Panorama | None: ...

    def fetch_jpeg(self, pano: Panorama) -> bytes: ...


@dataclass(frozen=True)
class CrawlConfig:
    """How far and how patiently to crawl.

    Attributes
    ----------
    max_panos
        Stop once this many images are saved in ``DIR`` (counting earlier runs);
        ``None`` crawls until the frontier is empty. Failed items do not count.
    follow_links
        Enqueue each item's links (BFS). ``False`` downloads only the seeds.
    retry_failed
        Put every item that failed in an earlier run back in the frontier first
        (items that failed for network reasons always are).
    max_network_streak
        After this many items in a row fail for network reasons, stop (they are
        put back as pending, so a rerun retries them): the service is down.
        Fewer are recorded as failed with reason ``network``, tried once more
        before the crawl goes a level deeper, and retried by the next run.
    sidecar_every_s
        Rewrite the sidecar CSVs at least this often (seconds) while crawling,
        and always at the end; the state file is the truth in between.
    """

    max_panos: int | None = None
    follow_links: bool = True
    retry_failed: bool = False
    max_network_streak: int = 5
    sidecar_every_s: float = 30.0

    def __post_init__(self) -> None:
        if self.max_panos is not None and self.max_panos < 0:
            raise InputError(f"max_panos must be >= 0, got {self.max_panos}")
        if self.max_network_streak < 1:
            raise InputError(f"max_network_streak must be >= 1, got {self.max_network_streak}")


@dataclass(frozen=True)
class CrawlHooks:
    """Test hooks: called after an image file is renamed into place (before it
    is recorded) and after an item is recorded done; raising from either
    simulates a kill at that moment."""

    after_write: Callable[[str], None] | None = None
    after_record: Callable[[str, int], None] | None = None


@dataclass(frozen=True)
class CrawlProgress:
    """Counts after each item, for progress bars."""

    done: int
    failed: int
    pending: int
    max_panos: int | None
    last_id: str
    last_status: str


@dataclass(frozen=True)
class CrawlReport:
    """What a :func:`crawl` call did (counts include earlier runs unless noted)."""

    out_dir: Path
    done: int
    failed: int
    pending: int
    failed_by_reason: Mapping[str, int]
    downloaded: int  # images fetched in this run
    verified_existing: int  # images found on disk unrecorded (an earlier kill) and recorded
    stopped: str  # "max_panos", "frontier_empty" (a run that raised records interrupted/network_error/error in crawl.json)


# --------------------------------------------------------------------- state file


class CrawlState:
    """The SQLite journal of one output folder (see the module docstring).

    Use as a context manager; it holds an exclusive lock on ``DIR`` so two
    crawls cannot write the same folder.

    Parameters
    ----------
    out_dir
        The crawl's output folder (created if missing).
    job
        What defines this crawl (source name, seeds, zoom...). Stored on first
        use; a rerun with a different job raises :class:`InputError` naming the
        state file, rather than mixing two crawls in one folder.
    """

    def __init__(self, out_dir: str | Path, job: Mapping[str, Any]) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / STATE_FILE
        self.job = json.loads(json.dumps(dict(job), sort_keys=True, default=str))
        self._db: sqlite3.Connection | None = None
        self._lock = contextlib.ExitStack()  # holds job_lock while the state is open
        self._done_seq = 0
        self._counts = {"pending": 0, "done": 0, "failed": 0}

    def __enter__(self) -> CrawlState:
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise InputError("exists and is not a folder; a crawl writes a folder here, choose another --out",
                             path=self.out_dir)
        ours = (SIDECAR_FILE, PERSPECTIVE_SIDECAR_FILE, SUMMARY_FILE)  # what the crawl (re)writes whole
        if not self.path.exists() and (found := [n for n in ours if (self.out_dir / n).exists()]):
            # a folder of panoramas made by hand or by another tool (no crawl state): its sidecar would be
            # replaced by the crawl's; images under panos/ alone are checked and reused, as before
            raise InputError(f"holds a {found[0]} but no crawl state: not a folder a crawl wrote; choose an "
                             "empty or new --out", path=self.out_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create the output folder ({exc.strerror or exc})", path=self.out_dir) from None
        self._lock.enter_context(job_lock(self.out_dir / ".crawl.lock",
                                          "another crawl is writing this folder; wait for it or use another --out"))
        try:
            self._open()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _open(self) -> None:
        try:
            db = sqlite3.connect(self.path, isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL survives a killed process
            db.create_function("reason_code", 1, lambda r: _reason_code(r or ""), deterministic=True)
            db.executescript(
                """
                CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
                CREATE TABLE IF NOT EXISTS items (
                    seq INTEGER PRIMARY KEY AUTOINCREMENT,
                    id TEXT NOT NULL UNIQUE,
                    level INTEGER NOT NULL,
                    parent TEXT,
                    status TEXT NOT NULL DEFAULT 'pending',
                    reason TEXT,
                    seed_record TEXT,
                    record TEXT,
                    done_seq INTEGER
                );
                CREATE INDEX IF NOT EXISTS items_status ON items(status, seq);
                CREATE INDEX IF NOT EXISTS items_done ON items(done_seq);
                CREATE TABLE IF NOT EXISTS steps (key TEXT PRIMARY KEY);
                """
            )
            rows = dict(db.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.DatabaseError as exc:
            raise InputError(f"not a readable crawl state ({exc}); delete it to start over", path=self.path) from None
        self._db = db
        if not rows:
            with self.transaction():
                db.execute("INSERT INTO meta VALUES ('version', ?)", (str(_STATE_VERSION),))
                db.execute("INSERT INTO meta VALUES ('job', ?)", (json.dumps(self.job, sort_keys=True),))
        else:
            stored = json.loads(rows.get("job", "{}"))
            if stored != self.job and db.execute(
                    "SELECT (SELECT COUNT(*) FROM items) + (SELECT COUNT(*) FROM steps)").fetchone()[0] == 0:
                # nothing was ever queued (a --near that found no panorama): the corrected command starts afresh
                with self.transaction():
                    db.execute("UPDATE meta SET value = ? WHERE key = 'job'", (json.dumps(self.job, sort_keys=True),))
                stored = self.job
            if stored != self.job:
                diff = sorted(k for k in set(stored) | set(self.job) if stored.get(k) != self.job.get(k))
                detail = ", ".join(f"{k}: {stored.get(k)!r} then, {self.job.get(k)!r} now" for k in diff)
                raise InputError(
                    f"this folder holds a different crawl ({detail}); rerun with the same options or use another --out",
                    path=self.path,
                )
        self._done_seq = db.execute("SELECT COALESCE(MAX(done_seq), 0) FROM items").fetchone()[0]
        self._recount()

    def _recount(self) -> None:
        """Counts by status, kept in memory afterwards (a GROUP BY per panorama would be O(n))."""
        self._counts = {"pending": 0, "done": 0, "failed": 0}
        self._counts.update(dict(self.db.execute("SELECT status, COUNT(*) FROM items GROUP BY status").fetchall()))

    def __exit__(self, *exc: object) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        self._lock.close()

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise RuntimeError("CrawlState used outside its 'with' block")
        return self._db

    @contextlib.contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic unit of work: everything in the block is committed together or not at all."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.execute("ROLLBACK")
            self._recount()
            raise
        self.db.execute("COMMIT")

    # --- frontier
    def add(self, ids: Iterable[str], *, level: int, parent: str | None = None,
            records: Mapping[str, Mapping[str, Any]] | None = None) -> int:
        """Enqueue ids not seen before (in the given order); return how many were new.

        Call inside :meth:`transaction` to make it atomic with other changes.
        """
        before = self.db.total_changes
        for item_id in ids:
            record = None if records is None or item_id not in records else json.dumps(records[item_id])
            self.db.execute(
                "INSERT OR IGNORE INTO items (id, level, parent, seed_record) VALUES (?, ?, ?, ?)",
                (item_id, level, parent, record),
            )
        new = self.db.total_changes - before
        self._counts["pending"] += new
        return new

    def next_pending(self) -> tuple[str, int, dict[str, Any] | None] | None:
        """The oldest pending item ``(id, level, seed_record)``, or ``None``."""
        row = self.db.execute(
            "SELECT id, level, seed_record FROM items WHERE status = 'pending' ORDER BY seq LIMIT 1"
        ).fetchone()
        if row is None:
            return None
        return row[0], row[1], (json.loads(row[2]) if row[2] else None)

    def mark_done(self, item_id: str, record: Mapping[str, Any]) -> int:
        """Record ``item_id`` as saved with its sidecar ``record``; return the done count."""
        self._done_seq += 1
        self._move(
            "UPDATE items SET status = 'done', reason = NULL, record = ?, done_seq = ? WHERE id = ? AND status = 'pending'",
            (json.dumps(dict(record)), self._done_seq, item_id), item_id, "done",
        )
        return self._done_seq

    def mark_failed(self, item_id: str, reason: str) -> None:
        self._move("UPDATE items SET status = 'failed', reason = ? WHERE id = ? AND status = 'pending'",
                   (reason, item_id), item_id, "failed")

    def _move(self, sql: str, args: tuple[Any, ...], item_id: str, to: str) -> None:
        if self.db.execute(sql, args).rowcount != 1:
            raise RuntimeError(f"crawl state: {item_id!r} is not a pending item")
        self._counts["pending"] -= 1
        self._counts[to] += 1

    def requeue(self, ids: Iterable[str]) -> None:
        """Put failed items back in the frontier (their place in the order is kept)."""
        for item_id in ids:
            n = self.db.execute("UPDATE items SET status = 'pending', reason = NULL WHERE id = ? AND status = 'failed'",
                                (item_id,)).rowcount
            self._counts["failed"] -= n
            self._counts["pending"] += n

    def requeue_failed(self, *, code: str | None = None) -> int:
        """Put failed items back in the frontier: all of them, or those whose reason code is ``code``.

        Returns how many were put back. Call inside :meth:`transaction`.
        """
        sql = "UPDATE items SET status = 'pending', reason = NULL WHERE status = 'failed'"
        args: tuple[str, ...] = ()
        if code is not None:
            sql += " AND reason_code(reason) = ?"
            args = (code,)
        n = self.db.execute(sql, args).rowcount
        self._counts["failed"] -= n
        self._counts["pending"] += n
        return n

    # --- resumable steps (e.g. bbox tiles already listed)
    def has_step(self, key: str) -> bool:
        return self.db.execute("SELECT 1 FROM steps WHERE key = ?", (key,)).fetchone() is not None

    def mark_step(self, key: str) -> None:
        self.db.execute("INSERT OR IGNORE INTO steps VALUES (?)", (key,))

    # --- queries
    def counts(self) -> dict[str, int]:
        """``{"pending": n, "done": n, "failed": n}``."""
        return dict(self._counts)

    def failed_by_reason(self) -> dict[str, int]:
        rows = self.db.execute(
            "SELECT reason, COUNT(*) FROM items WHERE status = 'failed' GROUP BY reason ORDER BY reason"
        ).fetchall()
        return _sum_by_code(rows)

    def done_records(self) -> Iterator[dict[str, Any]]:
        """Sidecar records of saved items, in the order they were saved."""
        for (record,) in self.db.execute("SELECT record FROM items WHERE status = 'done' ORDER BY done_seq"):
            yield json.loads(record)

    def order(self) -> list[tuple[str, int, str]]:
        """Every known item as ``(id, level, status)`` in processing (discovery) order."""
        return [tuple(r) for r in self.db.execute("SELECT id, level, status FROM items ORDER BY seq")]

    def done_order(self) -> list[tuple[str, int]]:
        """Saved items as ``(id, level)`` in the order they were saved."""
        return [tuple(r) for r in self.db.execute(
            "SELECT id, level FROM items WHERE status = 'done' ORDER BY done_seq")]


def _reason_code(reason: str) -> str:
    """``network: HTTP 500 ...`` -> ``network``; codes are the part before ':'."""
    return reason.split(":", 1)[0].strip() or "unknown"


def _sum_by_code(rows: Iterable[tuple[str | None, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for reason, n in rows:
        code = _reason_code(reason or "")
        out[code] = out.get(code, 0) + n
    return out


# --------------------------------------------------------------------- sidecars


def format_links(links: Iterable[PanoLink]) -> str:
    """``id@yaw_deg@street;...`` (yaw to 0.01 deg; ';' and '@' in street names become ' ')."""
    parts = []
    for link in links:
        street = link.street.replace(";", " ").replace("@", " ").strip()
        parts.append(f"{link.pano_id}@{link.yaw_deg % 360.0:.2f}@{street}")
    return ";".join(parts)


def sidecar_record(pano: Panorama, image: str) -> dict[str, Any]:
    """The sidecar row of a saved panorama (``image`` relative to the crawl folder)."""
    return {
        "pano_id": pano.pano_id,
        "image": image,
        "lat": float(pano.lat),
        "lon": float(pano.lon),
        "heading_deg": float(pano.heading_deg) % 360.0,
        "capture_date": pano.capture_date or "",
        "links": format_links(pano.links),
        "source": pano.source,
        "is_pano": bool(pano.extra.get("is_pano", True)),
        **{k: v for k in (*RIG_COLUMNS, *TILT_COLUMNS) if (v := _finite_float(pano.extra.get(k))) is not None},
    }


def _finite_float(value: Any) -> float | None:
    """``value`` as a finite float (a number, or a numeric string as a sidecar holds it), else ``None``."""
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        return None
    try:
        x = float(value)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


def write_sidecars(state: CrawlState) -> None:
    """(Re)write ``panoramas.csv`` and, if any, ``perspective.csv`` from the state, atomically."""
    rows: dict[str, list[dict[str, Any]]] = {SIDECAR_FILE: [], PERSPECTIVE_SIDECAR_FILE: []}
    for record in state.done_records():
        rows[SIDECAR_FILE if record.get("is_pano", True) else PERSPECTIVE_SIDECAR_FILE].append(record)
    for name, records in rows.items():
        if name == PERSPECTIVE_SIDECAR_FILE and not records:
            continue
        with atomic_open(state.out_dir / name, "w", encoding="utf-8", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(SIDECAR_COLUMNS)
            for r in records:
                writer.writerow([
                    r["pano_id"], r["image"], f"{r['lat']:.8f}", f"{r['lon']:.8f}",
                    f"{r['heading_deg']:.2f}", r["capture_date"], r["links"], r.get("source", ""),
                    *(f"{r[k]:.3f}" if k in r else "" for k in RIG_COLUMNS),
                    *(f"{r[k]:.6f}" if k in r else "" for k in TILT_COLUMNS),
                ])


# --------------------------------------------------------------------- images


def check_jpeg(data: bytes, pano: Panorama, *, where: str) -> np.ndarray:
    """Decode JPEG bytes and check them as an image of ``pano``; return it as ``(H, W, 3)`` uint8 RGB.

    360 panoramas must be 2:1 equirectangular (:func:`check_equirect`); any image
    that is blank or partially black (:func:`is_blank_or_partial`, a known
    Street View stitching failure) is refused; where ``pano.extra["image_size"]``
    gives the expected ``(width, height)``, the size must match.

    Raises
    ------
    ImageRejected
        With reason ``corrupt_image``, ``bad_shape`` or ``blank_or_partial``.
    """
    bgr = decode_bgr(bytes(data))
    if bgr is None:
        raise ImageRejected(f"corrupt_image: {where} is not a decodable image")
    image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    expected = pano.extra.get("image_size")
    if expected is not None and (image.shape[1], image.shape[0]) != tuple(expected):
        raise ImageRejected(f"bad_shape: {where} is {image.shape[1]}x{image.shape[0]}, expected {expected[0]}x{expected[1]}")
    if pano.extra.get("is_pano", True):
        try:
            check_equirect(image, where=where)
        except InputError as exc:
            raise ImageRejected(f"bad_shape: {exc}") from None
    if is_blank_or_partial(image):
        raise ImageRejected(f"blank_or_partial: {where} is black or partly black (failed stitch)")
    return image


def encode_jpeg(image_rgb: np.ndarray, *, quality: int = 95) -> bytes:
    """``(H, W, 3)`` uint8 RGB -> JPEG bytes (OpenCV)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise InputError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()


def image_relpath(pano: Panorama) -> str:
    """Where ``pano``'s image goes, relative to the crawl folder."""
    folder = PANO_DIR if pano.extra.get("is_pano", True) else PERSPECTIVE_DIR
    return f"{folder}/{check_pano_id(pano.pano_id)}.jpg"


def _remove_stale_temps(out_dir: Path) -> None:
    """Temporary files of writes a kill interrupted, in every folder a crawl writes."""
    for folder in (out_dir / PANO_DIR, out_dir / PERSPECTIVE_DIR, out_dir):
        remove_stale_temps(folder)


# --------------------------------------------------------------------- the crawl

Seeds = Sequence[str] | Callable[[CrawlState], bool]


def crawl(
    source: CrawlSource,
    out_dir: str | Path,
    *,
    seeds: Seeds,
    job: Mapping[str, Any] | None = None,
    config: CrawlConfig = CrawlConfig(),
    hooks: CrawlHooks = CrawlHooks(),
    progress: Callable[[CrawlProgress], None] | None = None,
) -> CrawlReport:
    """Crawl breadth-first from ``seeds``, saving every image under ``out_dir``; resumable.

    Parameters
    ----------
    source
        The service (see :class:`CrawlSource`): Street View, Mapillary, or a
        local link graph (:class:`GraphSource`).
    out_dir
        Output folder; see the module docstring for its layout.
    seeds
        Ids of BFS level 0, or a callable ``(state) -> bool`` that enqueues
        items itself (with ``state.add``) and returns whether it added any; the
        callable runs at the start and again whenever the frontier runs dry,
        so a listing (Mapillary bbox tiles) can itself be resumable and lazy.
    job
        What defines this crawl, checked against the state on a rerun; by
        default the source name and the seed list.
    config
        See :class:`CrawlConfig`.
    hooks, progress
        Test hooks (:class:`CrawlHooks`) and a per-item progress callback.

    Returns
    -------
    CrawlReport
        Counts after this run.

    Raises
    ------
    AuthError
        Credentials rejected (nothing is recorded for the current item).
    NetworkError
        ``config.max_network_streak`` items in a row failed for network
        reasons; they are pending again, so rerunning resumes.
    InputError
        ``out_dir`` is a file, holds a different crawl, or another crawl is writing it.

    Notes
    -----
    Whatever ends the run, ``DIR/crawl.json`` records how (``status``:
    ``frontier_empty``, ``max_panos``, ``interrupted`` for Ctrl-C,
    ``network_error``, or ``error`` with the error's one line) and the counts.
    """
    out_dir = Path(out_dir)
    seed_list = None if callable(seeds) else [check_pano_id(s, where="seeds") for s in seeds]
    if job is None:
        job = {"source": source.name, "seeds": seed_list if seed_list is not None else "callable"}
    downloaded = verified = 0
    with CrawlState(out_dir, job) as state:
        _remove_stale_temps(out_dir)
        write_json_atomic(out_dir / SUMMARY_FILE, {"job": state.job, "config": asdict(config), "status": "running"})
        with state.transaction():  # a network failure is no fault of the item's: every run retries it
            state.requeue_failed(code=None if config.retry_failed else "network")
        refill: Callable[[CrawlState], bool]
        if callable(seeds):
            refill = seeds
        else:
            def refill(st: CrawlState) -> bool:
                with st.transaction():
                    return st.add(seed_list, level=0) > 0

        counts = state.counts()
        n_done = counts["done"]
        streak: list[str] = []
        blipped: dict[str, int] = {}  # failed for network reasons in this run, not yet retried: id -> level
        retried: set[str] = set()
        last_sidecar = time.monotonic()
        sidecar_cost = 0.0
        stopped = "frontier_empty"
        problem: str | None = None
        try:
            refill(state)
            while True:
                if config.max_panos is not None and n_done >= config.max_panos:
                    stopped = "max_panos"
                    break
                item = state.next_pending()
                # A network failure gets one more try in this run before the crawl goes a level
                # deeper (or runs dry), so a blip neither cuts off the graph behind the item until
                # the next run nor lets deeper items be saved before it (breadth-first order).
                # So does one whose retry --max would otherwise never reach: the quota is about to go to
                # items after it.
                near_max = config.max_panos is not None and n_done + len(blipped) >= config.max_panos
                due = [i for i, lvl in blipped.items() if item is None or lvl < item[1] or near_max]
                if due:
                    with state.transaction():
                        state.requeue(due)
                    for i in due:
                        del blipped[i]
                    continue
                if item is None:
                    if not refill(state):
                        break
                    continue
                item_id, level, seed_record = item
                status, fetched = _process(source, state, out_dir, item_id, level, seed_record, config, hooks)
                if status == "network":
                    if item_id not in retried:
                        retried.add(item_id)
                        blipped[item_id] = level
                    if item_id not in streak:
                        streak.append(item_id)
                    if len(streak) >= config.max_network_streak:
                        with state.transaction():
                            state.requeue(streak)
                        raise NetworkError(
                            f"{source.name}: {len(streak)} items in a row failed for network reasons "
                            f"(last: {fetched}); progress is saved in {state.path}, rerun the same command to resume"
                        )
                else:
                    streak.clear()
                if status == "done":
                    n_done += 1
                    downloaded += fetched == "downloaded"
                    verified += fetched == "verified"
                    if hooks.after_record is not None:
                        hooks.after_record(item_id, n_done)
                if progress is not None:
                    c = state.counts()
                    progress(CrawlProgress(c["done"], c["failed"], c["pending"], config.max_panos, item_id, status))
                if time.monotonic() - last_sidecar > max(config.sidecar_every_s, 10 * sidecar_cost):
                    t0 = time.monotonic()
                    write_sidecars(state)
                    last_sidecar = time.monotonic()
                    sidecar_cost = last_sidecar - t0  # a huge crawl rewrites its CSV less often (<10 % of the time)
        except KeyboardInterrupt:
            stopped = "interrupted"
            raise
        except NetworkError as exc:
            stopped, problem = "network_error", str(exc)
            raise
        except BaseException as exc:
            # an AffordError's message is meant for the user (no secrets); a bug's may not be
            stopped, problem = "error", (str(exc) if isinstance(exc, AffordError) else type(exc).__name__)
            raise
        finally:
            try:
                write_sidecars(state)  # seconds for a big crawl: a Ctrl-C may land here
            except KeyboardInterrupt:
                stopped = "interrupted"
                raise
            finally:  # the summary says how the run ended, also when the sidecar write was cut short
                counts = state.counts()
                by_reason = state.failed_by_reason()
                summary = {"job": state.job, "config": asdict(config), "counts": counts,
                           "failed_by_reason": by_reason, "status": stopped}
                if problem is not None:
                    summary["error"] = problem
                write_json_atomic(out_dir / SUMMARY_FILE, summary)
    return CrawlReport(out_dir, counts["done"], counts["failed"], counts["pending"], by_reason,
                       downloaded, verified, stopped)


def _process(
    source: CrawlSource,
    state: CrawlState,
    out_dir: Path,
    item_id: str,
    level: int,
    seed_record: Mapping[str, Any] | None,
    config: CrawlConfig,
    hooks: CrawlHooks,
) -> tuple[str, str]:
    """Handle one frontier item; return ``(status, detail)`` with status done/failed/network."""
    links: tuple[PanoLink, ...] = ()

    def fail(reason: str) -> tuple[str, str]:
        with state.transaction():
            state.mark_failed(item_id, reason)
            _enqueue_links(state, item_id, level, links, config)
        log.info("%s %s failed: %s", source.name, item_id, reason)
        return "failed", reason

    try:
        pano = source.resolve(item_id, seed_record)
        if pano is None:
            return fail("not_found")
        links = pano.links
        if pano.pano_id != item_id:
            links = (PanoLink(pano.pano_id, 0.0), *links)
            return fail(f"id_changed: the service calls it {pano.pano_id}")
        rel = image_relpath(pano)
        path = out_dir / rel
        how = "downloaded"
        if path.is_file():  # written by a run that was killed before recording it
            try:
                check_jpeg(path.read_bytes(), pano, where=str(path))
                how = "verified"
            except ImageRejected as exc:
                log.warning("re-downloading %s: %s", path, exc.reason)
                path.unlink()
        if how == "downloaded":
            data = source.fetch_jpeg(pano)
            check_jpeg(data, pano, where=f"{source.name} image {item_id}")
            write_bytes_atomic(path, data)
            if hooks.after_write is not None:
                hooks.after_write(item_id)
    except ImageRejected as exc:
        links = exc.links or links
        return fail(exc.reason)
    except BadURLError:  # the service's URL itself: no item's fault, and every item would fail the same way
        raise
    except InputError as exc:  # e.g. an unsafe id coming from the service
        return fail(f"bad_input: {exc}")
    except HTTPStatusError as exc:  # 404, 410...: this item's own problem, not an outage
        return fail(f"http_{exc.status_code}: {exc}")
    except NetworkError as exc:  # retried by the next run (see crawl)
        fail(f"network: {exc}")
        return "network", str(exc)
    with state.transaction():
        state.mark_done(item_id, sidecar_record(pano, rel))
        _enqueue_links(state, item_id, level, links, config)
    return "done", how


def _enqueue_links(state: CrawlState, parent: str, level: int, links: Sequence[PanoLink], config: CrawlConfig) -> None:
    if not config.follow_links or not links:
        return
    ids = []
    for link in links:
        try:
            ids.append(check_pano_id(link.pano_id))
        except InputError:
            log.warning("ignoring unsafe link id %r of %s", link.pano_id, parent)
    state.add(ids, level=level + 1, parent=parent)


# --------------------------------------------------------------------- in-memory BFS and local graphs


def iter_bfs(
    resolve: Callable[[str], Panorama | None],
    seeds: Iterable[str],
    *,
    max_panos: int | None = None,
) -> Iterator[Panorama]:
    """Yield panoramas breadth-first over links from ``seeds``, without saving anything.

    The same order as :func:`crawl`: first-in first-out by discovery, links in
    the order the service lists them, each id visited once; ids that do not
    resolve (``None``, :class:`ImageRejected`, or an unsafe id) are skipped but
    their links, when known, are still followed. An id that the service answers
    under another id is not yielded under the old one; the new id is queued
    before its links, as :func:`crawl` does. Stops after ``max_panos`` yielded panoramas.
    """
    queue = deque(dict.fromkeys(seeds))
    seen = set(queue)
    n = 0
    while queue and (max_panos is None or n < max_panos):
        item_id = queue.popleft()
        try:
            pano = resolve(item_id)
            links = pano.links if pano is not None else ()
            if pano is not None and pano.pano_id != item_id:  # as crawl does: visit it under its own id
                links = (PanoLink(pano.pano_id, 0.0), *links)
        except ImageRejected as exc:
            pano, links = None, exc.links
        except InputError as exc:  # an unsafe id named by a link
            log.warning("skipping %r: %s", item_id, exc)
            pano, links = None, ()
        for link in links:
            if link.pano_id not in seen:
                seen.add(link.pano_id)
                queue.append(link.pano_id)
        if pano is not None and pano.pano_id == item_id:
            n += 1
            yield pano


@dataclass
class GraphSource:
    """A :class:`CrawlSource` over panoramas already in memory (a local link graph).

    Links may name panoramas that are not in ``panoramas``: those resolve to
    ``None`` (recorded as ``not_found``), as on a real service. Images are read
    byte for byte from the file named by ``pano.extra["image"]`` (as
    :class:`~afford.imagery.local.LocalFolderSource` sets it) or
    ``pano.extra["path"]`` when it exists, else ``load_image()`` is encoded as
    JPEG (quality 95).
    """

    panoramas: Mapping[str, Panorama]
    name: str = "local"
    fetched: list[str] = field(default_factory=list)  # ids whose image was read, in order

    @classmethod
    def from_panoramas(cls, panoramas: Iterable[Panorama], *, name: str = "local") -> GraphSource:
        return cls({p.pano_id: p for p in panoramas}, name=name)

    def resolve(self, item_id: str, record: Mapping[str, Any] | None = None) -> Panorama | None:
        return self.panoramas.get(item_id)

    def fetch_jpeg(self, pano: Panorama) -> bytes:
        self.fetched.append(pano.pano_id)
        path = pano.extra.get("image") or pano.extra.get("path")
        if isinstance(path, str | Path) and Path(path).is_file():
            return Path(path).read_bytes()
        return encode_jpeg(pano.load_image())

    def __iter__(self) -> Iterator[Panorama]:
        return iter(self.panoramas.values())
