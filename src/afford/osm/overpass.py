"""Fetching roads and buildings for a bounding box from the Overpass API, cached on disk.

The answer is the same JSON the reader takes (``out;`` with ways and their
nodes). Answers are cached by query under ``cache_dir`` (``$AFFORD_CACHE_DIR``
or ``~/.cache/afford``), so a second fetch of the same box does not touch the
network. For areas beyond a city, use a Geofabrik ``.osm.pbf`` extract instead.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

from afford._errors import InputError, NetworkError
from afford._http import HttpClient, HttpConfig, _redact
from afford._io import check_out_dir, check_out_file, write_bytes_atomic
from afford.geo import check_bbox, lon_width_deg, split_at_antimeridian
from afford.osm.reader import overpass_to_osmdata

DEFAULT_URL = "https://overpass-api.de/api/interpreter"


def default_cache_dir() -> Path:
    """``$AFFORD_CACHE_DIR/overpass``, else ``~/.cache/afford/overpass``."""
    root = os.environ.get("AFFORD_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "afford") / "overpass"


@dataclass(frozen=True)
class OverpassConfig:
    """Where and how to ask Overpass.

    Attributes
    ----------
    url
        Interpreter endpoint (``$AFFORD_OVERPASS_URL`` overrides the default).
    server_timeout_s
        ``[timeout:...]`` asked of the server.
    max_area_deg2
        Largest bounding box accepted, in square degrees (Overpass refuses big ones).
    http
        Client timeouts, retries and rate.
    """

    url: str = os.environ.get("AFFORD_OVERPASS_URL", DEFAULT_URL)
    server_timeout_s: int = 180
    max_area_deg2: float = 0.25
    # the client's limit covers the server's query time and the download of the answer
    http: HttpConfig = HttpConfig(timeout_s=600.0, retries=4, backoff_s=2.0)


def overpass_query(bbox: tuple[float, float, float, float], *, server_timeout_s: int = 180) -> str:
    """Overpass QL for every highway and building way in the box, with their nodes.

    A box across the antimeridian (``W > E``) is asked as its two halves, east and west of 180, in one query.
    """
    s, w, n, e = bbox
    boxes = [f"{s:.7f},{a:.7f},{n:.7f},{b:.7f}" for a, b in split_at_antimeridian(w, e)]
    ways = "".join(f'way["{key}"]({box});' for box in boxes for key in ("highway", "building"))
    return f"[out:json][timeout:{server_timeout_s}];({ways});(._;>;);out;"


def fetch_overpass(
    bbox: tuple[float, float, float, float],
    out: str | Path,
    *,
    config: OverpassConfig = OverpassConfig(),
    cache_dir: Path | None = None,
    client: HttpClient | None = None,
) -> Path:
    """Download roads and buildings in ``bbox`` = (S, W, N, E) degrees to ``out`` (``.json`` or ``.json.gz``).

    Returns ``out``. A cached answer is reused. The answer is checked (valid
    JSON, no Overpass runtime error, at least one way) before it is cached or
    written; ``out`` is written atomically.

    Raises
    ------
    InputError
        Bad bbox, a box too large, or an answer that is not usable.
    NetworkError
        Overpass unreachable (offline) or failing after retries.
    HTTPStatusError
        Overpass refused the query for good (a 4xx other than 429, e.g. 400 for a bad query).
    """
    bbox = check_bbox(bbox)
    area = (bbox[2] - bbox[0]) * lon_width_deg(bbox[1], bbox[3])
    if area > config.max_area_deg2:
        raise InputError(
            f"bbox covers {area:.3f} square degrees, more than Overpass serves ({config.max_area_deg2}); "
            "split it, or use a Geofabrik .osm.pbf extract"
        )
    out = Path(out)
    if not out.name.lower().endswith((".json", ".json.gz")):
        raise InputError("output must end in .json or .json.gz", path=out)
    check_out_file(out, option="output", give="a .json or .json.gz file")  # before the download (minutes)
    cache_dir = check_out_dir(cache_dir or default_cache_dir(), option="--cache-dir")
    query = overpass_query(bbox, server_timeout_s=config.server_timeout_s)
    cached = cache_dir / f"{hashlib.sha256((config.url + query).encode()).hexdigest()[:24]}.json.gz"
    raw = _read_cached(cached)
    if raw is None:
        own_client = client is None
        client = client or HttpClient("Overpass", config.http)
        try:
            raw = client.post(config.url, data={"data": query}).content
        finally:
            if own_client:
                client.close()
        _check_answer(raw, config.url)
        write_bytes_atomic(cached, gzip.compress(raw, mtime=0))
    if out.name.lower().endswith(".gz"):
        write_bytes_atomic(out, gzip.compress(raw, mtime=0))
    else:
        write_bytes_atomic(out, raw)
    return out


def _read_cached(cached: Path) -> bytes | None:
    """The cached answer, or None when there is none or it does not decompress (then it is fetched again)."""
    try:
        return gzip.decompress(cached.read_bytes())
    except (OSError, EOFError, zlib.error):  # not cached yet, or damaged outside afford (its writes are atomic)
        return None


def _check_answer(raw: bytes, url: str) -> None:
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        snippet = raw[:120].decode("utf-8", "replace").replace("\n", " ")
        raise NetworkError(f"Overpass at {_redact(url)} did not answer JSON (starts {snippet!r})") from None
    data = overpass_to_osmdata(doc)
    if len(data.roads) == 0 and len(data.buildings) == 0:
        raise InputError("Overpass returned no roads or buildings for this bbox")
