"""Mapillary images through the Graph API v4 (``https://graph.mapillary.com``).

A bounding box is listed with ``GET /images?bbox=W,S,E,N&fields=...&limit=N``.
The API returns at most ``limit`` images per request and says nothing when it
truncates, so a full page (``len == limit``) without a ``paging.next`` link is
split into four quadrants, recursively, down to ``min_tile_deg``; a full page
at the minimum size is logged as possibly truncated (never silently). Boxes
larger than ``max_tile_area_deg2`` (Mapillary refuses large boxes) are tiled
first. Ids are deduplicated (quadrant borders overlap).

What becomes of an image:

* a 360 image (``is_pano``) is a :class:`Panorama` whose ``heading_deg`` is
  ``computed_compass_angle`` (falling back to ``compass_angle``), taken as the
  direction of the equirectangular image's centre column; its image is the
  2048 px wide thumbnail (``thumb_2048_url``), which must be 2:1 (partial
  panoramas are refused as ``bad_shape``);
* a perspective image is also a :class:`Panorama`, with ``extra["is_pano"] =
  False`` and ``heading_deg`` = the camera's compass angle; its ``load_image``
  returns the perspective photo, which is *not* equirectangular. Iteration
  yields these only with ``panos_only=False``, and the crawler keeps them apart
  (``DIR/perspective/`` and ``perspective.csv``), so nothing that expects a
  360 panorama ever receives one.

The access token comes from a file or ``MAPILLARY_TOKEN``; it travels only in
the ``Authorization: OAuth ...`` header of Graph API requests (never in a URL,
never to the image CDN) and never appears in a message or a log. Rejected
credentials (401/403, or Mapillary's ``OAuthException`` JSON) raise
:class:`AuthError`.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import cv2
import httpx
import numpy as np

from afford._errors import AuthError, HTTPStatusError, InputError, NetworkError
from afford._http import HttpClient, HttpConfig
from afford.geo import check_bbox, lon_width_deg, parse_bbox, split_at_antimeridian
from afford.imagery.base import (
    Panorama,
    check_equirect,
    check_pano_id,
    decode_bgr,
    is_blank_or_partial,
)
from afford.imagery.crawl import CrawlState, ImageRejected

log = logging.getLogger(__name__)

API_BASE = "https://graph.mapillary.com"
TOKEN_ENV = "MAPILLARY_TOKEN"
FIELDS = (
    "id,computed_geometry,geometry,computed_compass_angle,compass_angle,"
    "captured_at,is_pano,sequence,thumb_2048_url"
)
_AUTH_CODES = frozenset({102, 190})  # Graph API: session / access token invalid


class BBox(NamedTuple):
    """A WGS84 bounding box in degrees, by name so the axis order is never guessed."""

    south: float
    west: float
    north: float
    east: float

    @classmethod
    def parse(cls, text: str) -> BBox:
        """Parse ``"S,W,N,E"`` (degrees), e.g. ``"37.79,-122.41,37.80,-122.40"`` (:func:`afford.geo.parse_bbox`).

        ``W > E`` is a box across the antimeridian (``"-17,178,-16,-179"``).
        """
        return cls(*parse_bbox(text))

    def checked(self) -> BBox:
        return BBox(*check_bbox(tuple(self)))

    @property
    def area_deg2(self) -> float:
        return (self.north - self.south) * lon_width_deg(self.west, self.east)

    def quadrants(self) -> tuple[BBox, BBox, BBox, BBox]:
        """SW, SE, NW, NE quarters (a fixed order, so listings are deterministic); of a box not across 180."""
        mid_lat, mid_lon = (self.south + self.north) / 2, (self.west + self.east) / 2
        return (
            BBox(self.south, self.west, mid_lat, mid_lon),
            BBox(self.south, mid_lon, mid_lat, self.east),
            BBox(mid_lat, self.west, self.north, mid_lon),
            BBox(mid_lat, mid_lon, self.north, self.east),
        )

    def tiles(self, max_area_deg2: float) -> list[BBox]:
        """Split into a grid of equal boxes, each at most ``max_area_deg2``, south-west first.

        A box across the antimeridian is split at 180 first (its part east of 180 E, then the part west
        of 180 W), so no tile crosses it: Mapillary wants ``minLon < maxLon``.
        """
        if self.west > self.east:
            return [t for w, e in split_at_antimeridian(self.west, self.east)
                    for t in BBox(self.south, w, self.north, e).tiles(max_area_deg2)]
        side = math.sqrt(max_area_deg2)
        rows = max(1, math.ceil((self.north - self.south) / side))
        cols = max(1, math.ceil((self.east - self.west) / side))
        dlat, dlon = (self.north - self.south) / rows, (self.east - self.west) / cols
        return [
            BBox(self.south + r * dlat, self.west + c * dlon, self.south + (r + 1) * dlat, self.west + (c + 1) * dlon)
            for r in range(rows)
            for c in range(cols)
        ]

    def api_param(self) -> str:
        """Mapillary's ``bbox`` parameter: ``minLon,minLat,maxLon,maxLat``."""
        return f"{self.west:.7f},{self.south:.7f},{self.east:.7f},{self.north:.7f}"


@dataclass(frozen=True)
class MapillaryConfig:
    """How to list and download.

    Attributes
    ----------
    page_limit
        ``limit`` of one listing request (Mapillary allows up to 2000).
    min_tile_deg
        Smallest box side (degrees) the listing splits down to (1e-4 deg ~ 11 m).
    max_tile_area_deg2
        Boxes larger than this are tiled before listing (Mapillary's bbox limit is 0.01).
    panos_only
        Keep only 360 images.
    """

    page_limit: int = 2000
    min_tile_deg: float = 1e-4
    max_tile_area_deg2: float = 0.01
    panos_only: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.page_limit <= 2000:
            raise InputError(f"page_limit must be 1-2000, got {self.page_limit}")
        if not self.min_tile_deg > 0 or not self.max_tile_area_deg2 > 0:
            raise InputError("min_tile_deg and max_tile_area_deg2 must be > 0")


@dataclass(frozen=True)
class MapillaryImage:
    """One image of a listing.

    Attributes
    ----------
    image_id
        Mapillary's image id (digits).
    lat, lon
        WGS84 degrees (computed, i.e. SfM-corrected, position where available).
    compass_angle_deg
        Camera heading, degrees clockwise from true north (computed where available).
    captured_at
        ISO 8601 UTC time of capture, ``YYYY-MM-DDTHH:MM:SSZ``, or ``None``.
    is_pano
        360 equirectangular image.
    sequence_id
        The capture sequence (images of one sequence are near-duplicates: split by it).
    thumb_url
        Signed CDN URL of the 2048 px thumbnail (expires; refreshed on demand).
    position_source
        ``computed`` or ``original`` (which geometry/angle fields were used).
    """

    image_id: str
    lat: float
    lon: float
    compass_angle_deg: float
    captured_at: str | None
    is_pano: bool
    sequence_id: str | None
    thumb_url: str | None
    position_source: str = "computed"

    @classmethod
    def from_api(cls, item: Mapping[str, Any]) -> MapillaryImage:
        """Build from one element of ``data``; :class:`ImageRejected` names what is missing."""
        if not isinstance(item, Mapping):
            raise ImageRejected(f"bad_record: a listing element is a {type(item).__name__}, not an object")
        image_id = str(item.get("id", ""))
        check_pano_id(image_id, where="Mapillary listing")
        source = "computed"
        geometry = item.get("computed_geometry")
        angle = item.get("computed_compass_angle")
        if not _is_point(geometry):
            geometry, source = item.get("geometry"), "original"
        if angle is None:
            angle, source = item.get("compass_angle"), "original"
        if not _is_point(geometry):
            raise ImageRejected(f"no_position: image {image_id} has no point geometry")
        if not isinstance(angle, int | float) or not math.isfinite(angle):
            raise ImageRejected(f"no_heading: image {image_id} has no compass angle")
        lon, lat = (float(v) for v in geometry["coordinates"][:2])
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ImageRejected(f"bad_position: image {image_id} is at lat {lat}, lon {lon}")
        captured = item.get("captured_at")
        captured_at = None
        if isinstance(captured, int | float):
            try:
                captured_at = datetime.fromtimestamp(captured / 1000.0, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
            except (OverflowError, OSError, ValueError):  # beyond year 1-9999: a corrupt capture time
                log.info("Mapillary: image %s has a capture time out of range (%r ms); kept without one",
                         image_id, captured)
        sequence = item.get("sequence")
        if isinstance(sequence, Mapping):
            sequence = sequence.get("id")
        return cls(image_id, lat, lon, float(angle) % 360.0, captured_at, bool(item.get("is_pano", False)),
                   None if sequence is None else str(sequence), item.get("thumb_2048_url"), source)


def _is_point(geometry: Any) -> bool:
    return (
        isinstance(geometry, Mapping)
        and isinstance(geometry.get("coordinates"), list | tuple)
        and len(geometry["coordinates"]) >= 2
        and all(isinstance(v, int | float) for v in geometry["coordinates"][:2])
    )


def read_token(token_file: str | Path | None = None, *, environ: Mapping[str, str] = os.environ) -> str:
    """The access token from ``token_file`` (first line) or the ``MAPILLARY_TOKEN`` variable.

    The file is read as UTF-8 with or without a byte-order mark (as Notepad
    saves it) and surrounding whitespace is dropped. Raises :class:`AuthError`
    when neither gives a token or the token holds a character that is not
    printable ASCII (a curly quote pasted in), :class:`DataNotFoundError`-style
    :class:`InputError` when the file cannot be read. The token is never echoed.
    """
    if token_file is not None:
        path = Path(token_file)
        try:
            token = path.read_text(encoding="utf-8-sig").strip().splitlines()
        except FileNotFoundError:
            raise InputError("token file does not exist", path=path) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read the token file ({type(exc).__name__})", path=path) from None
        if not token or not token[0].strip():
            raise AuthError(f"{path}: the token file is empty")
        return check_token(token[0].strip(), where=str(path))
    token = environ.get(TOKEN_ENV, "").strip()
    if not token:
        raise AuthError(f"no Mapillary access token: pass --token-file or set {TOKEN_ENV}")
    return check_token(token, where=TOKEN_ENV)


def check_token(token: str, *, where: str = "the access token") -> str:
    """Return ``token`` if it can travel in an HTTP header (printable ASCII), else raise :class:`AuthError`.

    The message names ``where`` (a file or the variable), never the token.
    """
    if not (token.isascii() and token.isprintable()):
        raise AuthError(
            f"{where}: the Mapillary access token holds a character that is not printable ASCII "
            "(a curly quote or other pasted character?); a token looks like MLY|... (it is not shown here)"
        )
    return token


def _is_oauth_failure(response: httpx.Response) -> bool:
    """Mapillary's Graph API reports a bad token as 400 + ``{"error": {"type": "OAuthException", "code": 190}}``."""
    try:
        error = response.json().get("error", {})
    except (ValueError, AttributeError):
        return False
    return isinstance(error, Mapping) and error.get("code") in _AUTH_CODES


class MapillarySource:
    """Mapillary images inside a bounding box.

    Iterating lists the box (see the module docstring) and yields
    :class:`Panorama` records, 360 images only unless ``panos_only=False``
    (then perspective images come too, with ``extra["is_pano"] = False``).

    Parameters
    ----------
    bbox
        The area (:class:`BBox`, or ``"S,W,N,E"``).
    token
        Access token; see :func:`read_token`.
    config
        See :class:`MapillaryConfig`.
    max_images
        Stop iterating after this many.
    http
        Timeouts, retries and request rate.
    base_url
        Graph API origin (a mirror or a local test server).
    """

    name = "mapillary"

    def __init__(
        self,
        bbox: BBox | str,
        *,
        token: str,
        config: MapillaryConfig = MapillaryConfig(),
        max_images: int | None = None,
        http: HttpConfig = HttpConfig(),
        base_url: str = API_BASE,
        client: HttpClient | None = None,
    ) -> None:
        self.bbox = BBox.parse(bbox) if isinstance(bbox, str) else BBox(*bbox).checked()
        if not token:
            raise AuthError(f"no Mapillary access token: pass --token-file or set {TOKEN_ENV}")
        self._auth = {"Authorization": f"OAuth {check_token(token)}"}
        self.config = config
        self.max_images = max_images
        self.base_url = base_url.rstrip("/")
        self._own_client = client is None
        self._http = client or HttpClient("Mapillary", http, is_auth_failure=_is_oauth_failure)
        self.truncated: list[BBox] = []  # boxes that stayed full at the minimum size

    def close(self) -> None:
        if self._own_client:
            self._http.close()

    def __enter__(self) -> MapillarySource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def identity(self) -> dict[str, Any]:
        """Settings that must match when a crawl into the same folder resumes."""
        return {"bbox": list(self.bbox), "panos_only": self.config.panos_only}

    # --- listing
    def list_box(self, box: BBox) -> tuple[list[MapillaryImage], bool]:
        """One box, all pages: ``(images, full)``; ``full`` means the answer may be truncated."""
        params = {"bbox": box.api_param(), "fields": FIELDS, "limit": str(self.config.page_limit)}
        url: str | None = f"{self.base_url}/images?{urlencode(params)}"
        images: list[MapillaryImage] = []
        full = False
        requested: set[str] = set()
        while url is not None:
            requested.add(url)
            page = self._get_json(url)
            data = page.get("data")
            if not isinstance(data, list):
                raise NetworkError(f"Mapillary listing of {box.api_param()} has no 'data' list")
            for item in data:
                try:
                    images.append(MapillaryImage.from_api(item))
                except ImageRejected as exc:
                    log.info("Mapillary: skipping an image: %s", exc.reason)
                except InputError as exc:
                    log.warning("Mapillary: skipping an image with an unsafe id: %s", exc)
            url = self._next_page(page)
            if url is not None and url in requested:  # a cursor that loops would never end the listing
                log.warning("Mapillary: the next page of %s repeats a page already listed; not following it",
                            box.api_param())
                url = None
            full = url is None and len(data) >= self.config.page_limit
        return images, full

    def _next_page(self, page: Mapping[str, Any]) -> str | None:
        """The ``paging.next`` URL of a listing page, or ``None``.

        A link to another host is not followed. An ``access_token`` in its query
        (Graph API paging links may carry one) is dropped: the token travels only in the
        ``Authorization`` header.
        """
        paging = page.get("paging")
        nxt = paging.get("next") if isinstance(paging, Mapping) else None
        if not isinstance(nxt, str) or not nxt:
            return None
        parts = urlsplit(nxt)
        if parts.netloc != urlsplit(self.base_url).netloc:
            log.warning("Mapillary: not following a next page on another host (%s)", parts.netloc)
            return None
        query = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != "access_token"]
        return urlunsplit(parts._replace(query=urlencode(query)))

    def iter_listing(self, *, skip: Callable[[str], bool] = lambda key: False,
                     done: Callable[[str, list[MapillaryImage]], None] | None = None) -> Iterator[MapillaryImage]:
        """Yield the images of the whole box, deduplicated, tiles in a fixed order.

        ``skip(key)`` and ``done(key, images)`` let a caller resume a listing:
        a leaf box whose key is skipped is not requested again.
        """
        seen: set[str] = set()
        stack = list(reversed(self.bbox.tiles(self.config.max_tile_area_deg2)))
        while stack:
            box = stack.pop()
            key = f"mapillary:list:{box.api_param()}"
            if skip(key):
                if skip(key + "#truncated"):  # listed full at the minimum size by an earlier run (or refill)
                    self._note_truncated(box)
                continue
            if skip(key + "#split"):  # listed full in an earlier run: go straight to the quarters
                stack.extend(reversed(box.quadrants()))
                continue
            images, full = self.list_box(box)
            small = min(box.north - box.south, box.east - box.west) / 2 < self.config.min_tile_deg
            if full and not small:
                if done is not None:
                    done(key + "#split", [])
                stack.extend(reversed(box.quadrants()))
                continue
            if full:
                self._note_truncated(box)
                log.warning("Mapillary: box %s still returns a full page at the minimum size; "
                            "images there may be missing", box.api_param())
                if done is not None:  # before the box's own step, so a resumed run reports it too
                    done(key + "#truncated", [])
            fresh = [im for im in images if im.image_id not in seen and self._wanted(im)]
            seen.update(im.image_id for im in images)
            if done is not None:
                done(key, fresh)
            yield from fresh

    def _note_truncated(self, box: BBox) -> None:
        """Record a box that stayed full at the minimum size, once per source (a refill lists again)."""
        if box not in self.truncated:
            self.truncated.append(box)

    def _wanted(self, image: MapillaryImage) -> bool:
        return image.is_pano or not self.config.panos_only

    def __iter__(self) -> Iterator[Panorama]:
        for n, image in enumerate(self.iter_listing()):
            if self.max_images is not None and n >= self.max_images:
                return
            yield self.to_panorama(image)

    def seeder(self, *, chunk: int | None = None) -> Callable[[CrawlState], bool]:
        """A resumable ``seeds`` callable for :func:`afford.imagery.crawl.crawl`.

        Each call lists boxes not listed before (recorded in the state with
        their images, in one transaction per box) until it has enqueued at
        least ``chunk`` new images (default: one page) or the box is exhausted.
        """
        chunk = chunk or self.config.page_limit

        def seed(state: CrawlState) -> bool:
            added = 0

            def record(key: str, images: list[MapillaryImage]) -> None:
                nonlocal added
                with state.transaction():
                    added += state.add([im.image_id for im in images], level=0,
                                       records={im.image_id: asdict(im) for im in images})
                    state.mark_step(key)

            for _ in self.iter_listing(skip=state.has_step, done=record):
                if added >= chunk:
                    break
            return added > 0

        return seed

    # --- images
    def to_panorama(self, image: MapillaryImage) -> Panorama:
        """The :class:`Panorama` of a listed image (``extra["is_pano"]`` says if it is 360)."""
        extra = {
            "is_pano": image.is_pano,
            "sequence_id": image.sequence_id,
            "thumb_url": image.thumb_url,
            "position_source": image.position_source,
        }
        pano = Panorama(
            pano_id=image.image_id,
            lat=image.lat,
            lon=image.lon,
            heading_deg=image.compass_angle_deg,
            source=self.name,
            load_image=_no_image,
            capture_date=image.captured_at,
            extra=extra,
        )
        return replace(pano, load_image=partial(self._load_checked, pano))

    def resolve(self, item_id: str, record: Mapping[str, Any] | None = None) -> Panorama | None:
        """The panorama of a listed image, rebuilt from its listing record (no request)."""
        if record is None:
            record = self._fetch_record(item_id)
            if record is None:
                return None
        return self.to_panorama(MapillaryImage(**record))

    def fetch_jpeg(self, pano: Panorama) -> bytes:
        """The thumbnail's JPEG bytes as served (not re-encoded).

        Thumbnail URLs are signed and expire: when the CDN refuses one (401,
        403, 404, 410), a fresh URL is asked of the Graph API once.
        """
        url = pano.extra.get("thumb_url")
        if url:
            try:
                return self._http.get(url).content
            except AuthError:
                log.info("Mapillary: thumbnail URL of %s refused (expired?), asking for a fresh one", pano.pano_id)
            except HTTPStatusError as exc:
                if exc.status_code not in (404, 410):
                    raise
        record = self._fetch_record(pano.pano_id)
        if record is None or not record.get("thumb_url"):
            raise ImageRejected(f"no_thumbnail: Mapillary gives no thumbnail for {pano.pano_id}")
        try:
            return self._http.get(record["thumb_url"]).content
        except AuthError:
            raise ImageRejected(f"thumbnail_refused: the CDN refuses the thumbnail of {pano.pano_id}") from None

    def _fetch_record(self, image_id: str) -> dict[str, Any] | None:
        url = f"{self.base_url}/{check_pano_id(image_id)}?{urlencode({'fields': FIELDS})}"
        try:
            item = self._get_json(url)
        except HTTPStatusError as exc:
            if exc.status_code == 404:
                return None
            raise
        try:
            return asdict(MapillaryImage.from_api(item))
        except ImageRejected:
            raise
        except InputError:
            return None

    def _load_checked(self, pano: Panorama) -> np.ndarray:
        where = f"Mapillary image {pano.pano_id}"
        data = self.fetch_jpeg(pano)
        bgr = decode_bgr(data)
        if bgr is None:
            raise InputError("thumbnail does not decode as an image", path=where)
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if pano.extra.get("is_pano", True):
            check_equirect(image, where=where)
        if is_blank_or_partial(image):
            raise InputError("image is black or partly black; not used", path=where)
        return image

    def _get_json(self, url: str) -> dict[str, Any]:
        response = self._http.get(url, headers=self._auth)
        try:
            page = response.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise NetworkError(f"Mapillary answered something that is not JSON for {url.split('?', 1)[0]}") from None
        if not isinstance(page, dict):
            raise NetworkError(f"Mapillary answered JSON that is not an object for {url.split('?', 1)[0]}")
        if isinstance(page.get("error"), Mapping):
            if page["error"].get("code") in _AUTH_CODES:
                raise AuthError("Mapillary rejected the access token (OAuthException); check it (it is not shown here)")
            raise NetworkError(f"Mapillary reported an error for {url.split('?', 1)[0]} "
                               f"(code {page['error'].get('code')!r}, type {page['error'].get('type')!r})")
        return page


def _no_image() -> np.ndarray:  # placeholder, replaced right after construction
    raise RuntimeError("unreachable")
