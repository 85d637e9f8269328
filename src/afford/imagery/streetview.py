"""Google Street View panoramas through the ``streetlevel`` package.

``streetlevel`` knows Google's undocumented internal endpoints: it builds the
protobuf-in-URL metadata request (``photometa``), the radius search body
(``SingleImageSearch``) and the tile list, and it parses the positional-array
answers. We use exactly those parts of it. Its transport we replace: it calls
``requests`` without timeouts or retries for metadata and ``aiohttp`` (four
tries, no backoff, a fresh session per panorama, hard-coded hosts) for tiles,
so afford sends every request through :class:`afford._http.HttpClient`
(timeouts, retries with backoff and jitter on timeouts/429/5xx, a request-rate
limit) and can point all three hosts at a mirror or a local test server with
one ``base_url``.

Conventions: ``heading_deg`` is streetlevel's ``heading`` (the capture car's
heading, which is the direction of the equirectangular image's centre column)
in degrees clockwise from true north; link directions are true-north bearings
in degrees. Images are ``(H, W, 3)`` uint8 RGB, ``W == 2 H``, stitched from
the tiles of one zoom level (0 = 512 px wide ... 5 = full size).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from functools import partial
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from afford._errors import AuthError, InputError, NetworkError
from afford._http import HttpClient, HttpConfig
from afford.imagery.base import (
    PanoLink,
    Panorama,
    check_equirect,
    check_pano_id,
    decode_bgr,
    is_blank_or_partial,
)
from afford.imagery.crawl import ImageRejected, encode_jpeg, iter_bfs

log = logging.getLogger(__name__)

METADATA_HOST = "https://www.google.com"
SEARCH_HOST = "https://maps.googleapis.com"
TILE_HOST = "https://streetviewpixels-pa.googleapis.com"
PHOTO_HOST = "https://lh3.ggpht.com"  # third-party panoramas
_XSSI_PREFIX = ")]}'"
_REFERER = {"Referer": "https://www.google.com/", "Origin": "https://www.google.com"}


@dataclass(frozen=True)
class StreetViewConfig:
    """What to download and how.

    Attributes
    ----------
    zoom
        Tile pyramid level 0-5; level ``z`` is ``512 * 2**z`` px wide for
        current cameras (832 px at level 1 for older 13312-wide ones). Clamped
        to the levels a panorama has.
    radius_m
        Search radius of ``near`` lookups, metres.
    locale
        IETF language of addresses in the metadata.
    include_third_party
        Also accept user-contributed ("ari") panoramas; they are off by default
        because their heading is not a car's travel direction.
    tile_workers
        Tiles of one panorama fetched in parallel (still within the rate limit).
    """

    zoom: int = 1
    radius_m: float = 50.0
    locale: str = "en"
    include_third_party: bool = False
    tile_workers: int = 8

    def __post_init__(self) -> None:
        if not isinstance(self.zoom, int) or not 0 <= self.zoom <= 5:
            raise InputError(f"zoom must be an integer 0-5, got {self.zoom!r}")
        if not self.radius_m > 0:
            raise InputError(f"radius_m must be > 0, got {self.radius_m!r}")
        if self.tile_workers < 1:
            raise InputError(f"tile_workers must be >= 1, got {self.tile_workers!r}")


def _streetlevel() -> tuple[Any, Any, Any]:
    """Import streetlevel's Street View modules (slow: ~0.7 s) and undo its global side effect.

    ``streetlevel.geo`` switches PROJ network access on for the whole process
    at import time; afford's geometry must stay offline and reproducible, so
    the previous setting is restored.
    """
    import pyproj.network

    before = pyproj.network.is_network_enabled()
    from streetlevel.streetview import api, parse
    from streetlevel.streetview import streetview as sv

    pyproj.network.set_network_enabled(before)
    return api, parse, sv


def _rebase(url: str, base: str) -> str:
    """``url`` with its scheme and host replaced by those of ``base`` (path and query kept)."""
    u, b = urlsplit(url), urlsplit(base)
    return urlunsplit((b.scheme, b.netloc, (b.path.rstrip("/") + u.path), u.query, u.fragment))


def _loads_gsv(text: str, *, where: str) -> Any:
    """Parse a Street View answer: JSON, possibly after the ``)]}'`` anti-XSSI prefix."""
    text = text.lstrip()
    if text.startswith(_XSSI_PREFIX):
        text = text[len(_XSSI_PREFIX):]
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise NetworkError(
            f"Street View answered something that is not JSON for {where} "
            "(a captcha or error page: the client may be blocked; lower --rate)"
        ) from None


class StreetViewSource:
    """Street View panoramas by id, or breadth-first over links from a seed or a location.

    Iterating yields :class:`Panorama` records (metadata only; ``load_image``
    downloads the image). Exactly one of ``ids``, ``seed`` and ``near`` selects
    what iteration yields; all may be left out when the source only serves
    :func:`afford.imagery.crawl.crawl` (it implements ``resolve`` and ``fetch_jpeg``).

    Parameters
    ----------
    ids
        Panorama ids, yielded in this order (ids that do not exist are skipped).
    seed
        Panorama id where a breadth-first walk over links starts.
    near
        ``(lat, lon)`` in WGS84 degrees: the nearest panorama within
        ``config.radius_m`` is the seed.
    max_panos
        Stop iterating after this many panoramas.
    config
        See :class:`StreetViewConfig`; ``zoom`` etc. may also be given as keywords.
    http
        Timeouts, retries and request rate (applies to metadata and tiles alike).
    base_url
        Send every request to this origin instead of Google's three hosts
        (paths and queries unchanged): a mirror, or a local test server.
    """

    name = "gsv"

    def __init__(
        self,
        ids: Sequence[str] | None = None,
        *,
        seed: str | None = None,
        near: tuple[float, float] | None = None,
        max_panos: int | None = None,
        config: StreetViewConfig | None = None,
        zoom: int | None = None,
        http: HttpConfig = HttpConfig(),
        base_url: str | None = None,
        client: HttpClient | None = None,
    ) -> None:
        if sum(x is not None for x in (ids, seed, near)) > 1:
            raise InputError("give at most one of ids, seed and near")
        config = config or StreetViewConfig()
        if zoom is not None:
            config = StreetViewConfig(zoom, config.radius_m, config.locale, config.include_third_party, config.tile_workers)
        self.config = config
        self.ids = None if ids is None else [check_pano_id(i, where="ids") for i in ids]
        self.seed = None if seed is None else check_pano_id(seed, where="seed")
        self.near = None if near is None else _check_latlon(near)
        self.max_panos = max_panos
        self._bases = {
            "metadata": base_url or METADATA_HOST,
            "search": base_url or SEARCH_HOST,
            "tiles": base_url or TILE_HOST,
            "photos": base_url or PHOTO_HOST,
        }
        self._own_client = client is None
        self._http = client or HttpClient("Street View", http)
        self._api, self._parse, self._sv = _streetlevel()

    # --- lifecycle
    def close(self) -> None:
        if self._own_client:
            self._http.close()

    def __enter__(self) -> StreetViewSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def identity(self) -> dict[str, Any]:
        """The settings that must match when a crawl into the same folder resumes."""
        return {"zoom": self.config.zoom, "include_third_party": self.config.include_third_party}

    # --- iteration (PanoramaSource)
    def __iter__(self) -> Iterator[Panorama]:
        if self.ids is not None:
            n = 0
            for pano_id in self.ids:
                if self.max_panos is not None and n >= self.max_panos:
                    return
                try:
                    pano = self.find_by_id(pano_id)
                except ImageRejected as exc:
                    log.info("skipping %s: %s", pano_id, exc.reason)
                    continue
                if pano is not None:
                    n += 1
                    yield pano
            return
        if self.seed is None and self.near is None:
            raise InputError("StreetViewSource needs ids, seed or near to iterate")
        seed = self.seed if self.seed is not None else self.seed_near(*self.near)
        yield from iter_bfs(self.find_by_id, [seed], max_panos=self.max_panos)

    # --- lookups
    def find_by_id(self, pano_id: str) -> Panorama | None:
        """Metadata of one panorama, or ``None`` if Street View does not know the id.

        Raises
        ------
        ImageRejected
            The panorama exists but is unusable here (third-party, no heading,
            metadata in an unknown layout); ``links`` of the exception are its links.
        NetworkError, AuthError, HTTPStatusError
            The service failed, refused the credentials, or refused this request for good (a 4xx).
        """
        check_pano_id(pano_id)
        url = self._api.build_find_panorama_by_id_request_url(pano_id, False, self.config.locale)
        response = self._get(_rebase(url, self._bases["metadata"]), headers={"Referer": _REFERER["Referer"]})
        data = _loads_gsv(response.text, where=f"panorama {pano_id}")
        try:
            sv_pano = self._parse.parse_panorama_id_response(data)
        except (IndexError, TypeError, KeyError, ValueError) as exc:
            raise ImageRejected(f"unreadable_metadata: layout not understood by streetlevel ({type(exc).__name__})") from None
        return None if sv_pano is None else self._to_panorama(sv_pano)

    def find_near(self, lat: float, lon: float, *, radius_m: float | None = None) -> Panorama | None:
        """The panorama Street View finds nearest to ``(lat, lon)`` within ``radius_m`` (metres), or ``None``."""
        lat, lon = _check_latlon((lat, lon))
        radius = self.config.radius_m if radius_m is None else radius_m
        body = self._api.build_find_panorama_post_body(lat, lon, radius, False, self.config.locale, False)
        url = _rebase(self._api._find_panorama_endpoint, self._bases["search"])
        response = self._request("POST", url, content=body.encode(),
                                 headers={"Content-Type": "application/json+protobuf", **_REFERER})
        data = _loads_gsv(response.text, where=f"search near {lat:.6f},{lon:.6f}")
        # Recorded answers come both bare ([[0], pano, ...]) and wrapped once more ([[[0], pano, ...]]).
        if isinstance(data, list) and len(data) == 1 and isinstance(data[0], list) and data[0] \
                and isinstance(data[0][0], list):
            data = data[0]
        try:
            sv_pano = self._parse.parse_panorama_radius_response(data)
        except (IndexError, TypeError, KeyError, ValueError) as exc:
            raise NetworkError(f"Street View search answer has an unknown layout ({type(exc).__name__})") from None
        return None if sv_pano is None else self._to_panorama(sv_pano)

    def seed_near(self, lat: float, lon: float) -> str:
        """The id of the panorama nearest to ``(lat, lon)``; :class:`DataNotFoundError`-like InputError if none."""
        try:
            pano = self.find_near(lat, lon)
        except ImageRejected as exc:
            raise InputError(f"the panorama nearest to {lat},{lon} is unusable ({exc.reason})") from None
        if pano is None:
            raise InputError(f"Street View has no panorama within {self.config.radius_m:g} m of {lat},{lon}")
        return pano.pano_id

    # --- CrawlSource
    def resolve(self, item_id: str, record: Mapping[str, Any] | None = None) -> Panorama | None:
        return self.find_by_id(item_id)

    def fetch_jpeg(self, pano: Panorama) -> bytes:
        """Download and stitch the image at the configured zoom; JPEG quality 95."""
        return encode_jpeg(self.download(pano), quality=95)

    # --- images
    def download(self, pano: Panorama) -> np.ndarray:
        """Download the tiles of ``pano`` and stitch them: ``(H, W, 3)`` uint8 RGB.

        A tile that does not decode is a failure (:class:`ImageRejected`); the
        caller checks the stitch (see :meth:`_load_checked`).
        """
        width, height = pano.extra["image_size"]
        tile_w, tile_h = pano.extra["tile_size"]
        tiles = pano.extra["tile_urls"]
        canvas = np.zeros((math.ceil(height / tile_h) * tile_h, math.ceil(width / tile_w) * tile_w, 3), np.uint8)

        def fetch(tile: tuple[int, int, str]) -> tuple[int, int, bytes]:
            x, y, url = tile
            base = self._bases["photos" if url.startswith(PHOTO_HOST) else "tiles"]
            return x, y, self._get(_rebase(url, base), headers=_REFERER).content

        with ThreadPoolExecutor(max_workers=min(self.config.tile_workers, len(tiles))) as pool:
            for x, y, data in pool.map(fetch, tiles):
                bgr = decode_bgr(data)
                if bgr is None:
                    raise ImageRejected(f"corrupt_tile: tile x={x} y={y} of {pano.pano_id} does not decode")
                y0, x0 = y * tile_h, x * tile_w
                h = min(bgr.shape[0], canvas.shape[0] - y0)
                w = min(bgr.shape[1], canvas.shape[1] - x0)
                canvas[y0:y0 + h, x0:x0 + w] = bgr[:h, :w, ::-1]
        return np.ascontiguousarray(canvas[:height, :width])

    def _load_checked(self, pano: Panorama) -> np.ndarray:
        where = f"Street View panorama {pano.pano_id}"
        try:
            image = self.download(pano)
        except ImageRejected as exc:
            raise InputError(exc.reason, path=where) from None
        check_equirect(image, where=where)
        if is_blank_or_partial(image):
            raise InputError("blank or partly black stitch (a known Street View failure); not used", path=where)
        return image

    # --- helpers
    def _to_panorama(self, sv_pano: Any) -> Panorama:
        links = tuple(
            PanoLink(link.pano.id, math.degrees(link.direction) % 360.0, "")
            for link in sv_pano.links
            if link.pano is not None and link.pano.id and link.direction is not None
        )
        if sv_pano.is_third_party and not self.config.include_third_party:
            raise ImageRejected("third_party: user-contributed panorama (use include_third_party)", links=links)
        if sv_pano.heading is None:
            raise ImageRejected("no_heading: metadata has no heading", links=links)
        if not sv_pano.image_sizes or sv_pano.tile_size is None:
            raise ImageRejected("no_image_sizes: metadata lists no image sizes", links=links)
        pano_id = check_pano_id(sv_pano.id)
        zoom = max(0, min(self.config.zoom, len(sv_pano.image_sizes) - 1))
        size = sv_pano.image_sizes[zoom]
        if sv_pano.is_third_party:  # one pre-sized image on Google's photo CDN instead of tiles
            tiles = ((0, 0, self._sv._build_sized_third_party_image_url(sv_pano, zoom)),)
            tile_size = (size.x, size.y)
        else:
            tiles = tuple((t.x, t.y, t.url) for t in self._sv._generate_tile_list(sv_pano, zoom))
            tile_size = (sv_pano.tile_size.x, sv_pano.tile_size.y)
        date = sv_pano.date
        capture = None if date is None else (date.isoformat() if hasattr(date, "isoformat") else str(date))
        extra = {
            "zoom": zoom,
            "image_size": (size.x, size.y),
            "tile_size": tile_size,
            "tile_urls": tiles,
            "elevation_m": sv_pano.elevation,
            "pitch_deg": None if sv_pano.pitch is None else math.degrees(sv_pano.pitch),
            "roll_deg": None if sv_pano.roll is None else math.degrees(sv_pano.roll),
            "country_code": sv_pano.country_code,
            "program": sv_pano.source,
            "is_pano": True,
        }
        pano = Panorama(
            pano_id=pano_id,
            lat=float(sv_pano.lat),
            lon=float(sv_pano.lon),
            heading_deg=math.degrees(sv_pano.heading) % 360.0,
            source=self.name,
            load_image=_no_image,
            capture_date=capture,
            links=links,
            extra=extra,
        )
        return replace(pano, load_image=partial(self._load_checked, pano))

    def _get(self, url: str, **kwargs: Any):
        return self._request("GET", url, **kwargs)

    def _request(self, method: str, url: str, **kwargs: Any):
        try:
            return self._http.request(method, url, **kwargs)
        except AuthError:
            raise AuthError(
                f"Street View refused the request for {url.split('?', 1)[0]} (HTTP 401/403): Google may be "
                "blocking this client; wait, then retry with a lower --rate"
            ) from None


def _no_image() -> np.ndarray:  # placeholder, replaced right after construction
    raise RuntimeError("unreachable")


def _check_latlon(latlon: Sequence[float]) -> tuple[float, float]:
    try:
        lat, lon = (float(v) for v in latlon)
    except (TypeError, ValueError):
        raise InputError(f"expected (lat, lon) in degrees, got {latlon!r}") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise InputError(f"(lat, lon) = ({lat}, {lon}) is outside WGS84 degrees (lat in [-90, 90], lon in [-180, 180])")
    return lat, lon
