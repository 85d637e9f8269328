"""Panoramas from a local folder: GSV XML metadata, a CSV/JSON sidecar, or XMP GPano tags.

:class:`LocalFolderSource` is a :class:`~afford.imagery.base.PanoramaSource`
over a folder in one of three layouts:

``gsv-xml``
    ``metadata_xml/<pano_id>.xml`` in Google's ``cbk?output=xml`` format (as
    shipped with Seff & Xiao 2016) and ``panos/<pano_id>.jpg``. The heading
    is ``projection_properties/@pano_yaw_deg`` (the car heading = the
    image's centre column); links come from ``annotation_properties/link``.
``sidecar``
    ``panoramas.csv`` or ``panoramas.json`` with ``pano_id, image, lat, lon,
    heading_deg`` and optional ``capture_date, links`` (what
    :mod:`afford.imagery.crawl` writes). ``image`` is relative to the folder
    (or absolute). ``links`` is ``id@yaw_deg@street`` joined by ``;`` (in JSON
    also a list of ``{"pano_id", "yaw_deg", "street"}``). Other columns go to
    ``Panorama.extra``.
``xmp``
    ``**/*.jpg`` carrying XMP GPano tags (``GPano:PoseHeadingDegrees``...) and
    a GPS position in EXIF or XMP, as ``streetlevel`` writes them; the pano id
    is the file stem. streetlevel writes a Street View panorama's heading
    negated (``360 - heading``); such files (EXIF ImageID, Artist equal to
    Copyright: "Google", or an uploader with a Street View id) are read back to
    the car's heading.

``auto`` picks ``sidecar`` if ``panoramas.csv``/``.json`` exists, else
``gsv-xml`` if ``metadata_xml/`` exists, else ``xmp`` if there are JPEGs.

Headings and link directions are degrees clockwise from true north; positions
WGS84 degrees. Metadata is read once, when the source is made; records that
cannot be used are skipped, with the reason, into :attr:`LocalFolderSource.skipped`
(and the log), so iteration never fails half-way. Images are decoded lazily by
``Panorama.load_image`` (:func:`read_panorama_image`), which raises
:class:`~afford._errors.InputError` naming the file for a corrupt, truncated or
non-2:1 image.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import re
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from afford._errors import DataNotFoundError, InputError
from afford.imagery.base import PanoLink, Panorama, check_equirect, check_pano_id, decode_bgr

log = logging.getLogger(__name__)

Format = Literal["auto", "gsv-xml", "sidecar", "xmp"]
FORMATS: tuple[str, ...] = ("auto", "gsv-xml", "sidecar", "xmp")
XML_DIR, PANO_DIR = "metadata_xml", "panos"
SIDECAR_CSV, SIDECAR_JSON = "panoramas.csv", "panoramas.json"
SIDECAR_REQUIRED = ("pano_id", "image", "lat", "lon", "heading_deg")
_MAX_METADATA_BYTES = 32 << 20
_JPEG_SUFFIXES = {".jpg", ".jpeg"}
_NS = {
    "GPano": "http://ns.google.com/photos/1.0/panorama/",
    "exif": "http://ns.adobe.com/exif/1.0/",
    "xmp": "http://ns.adobe.com/xap/1.0/",
    "photoshop": "http://ns.adobe.com/photoshop/1.0/",
}


class _Skip(Exception):
    """A record that cannot be used; the message is the reason."""


# ----------------------------------------------------------------------------- images


_MARKER_IN_SCAN = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")  # a marker; not a stuffed 0xFF, a restart or fill


def jpeg_end(data: bytes) -> int | None:
    """Offset just past the end-of-image marker of the JPEG that ``data`` starts with, or ``None``.

    Walks the file's markers from SOI: length-prefixed segments are skipped by
    their length (so an EXIF thumbnail's own markers are never mistaken for
    the image's) and each scan's entropy-coded data up to the next marker.
    ``None`` means the data ends before EOI (a download cut short) or does not
    start with SOI. Bytes after EOI are not looked at: cameras append
    trailers there (Insta360 ``.insp`` gyro data, a phone's motion clip).
    """
    n = len(data)
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while True:
        pos = data.find(b"\xff", pos)  # as libjpeg does, skip stray bytes before a marker
        if pos < 0:
            return None
        while pos < n and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= n:
            return None
        marker = data[pos]
        pos += 1
        if marker == 0xD9:
            return pos
        if marker in (0x00, 0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # no length field
            continue
        if pos + 2 > n:
            return None
        length = int.from_bytes(data[pos:pos + 2], "big")
        if length < 2 or pos + length > n:
            return None
        pos += length
        if marker == 0xDA:  # start of scan: entropy-coded data runs to the next real marker
            match = _MARKER_IN_SCAN.search(data, pos)
            if match is None:
                return None
            pos = match.start()


def read_panorama_image(path: str | Path) -> np.ndarray:
    """Decode an equirectangular image file: ``(H, W, 3)`` uint8 RGB, ``W == 2 H``.

    Decoded by OpenCV. Raises :class:`~afford._errors.InputError` naming the
    file when it is missing, cannot be decoded, is a JPEG cut short (its
    markers end before the end-of-image marker, see :func:`jpeg_end`: some
    OpenCV builds would return it grey-filled), or is not 2:1. Bytes after a
    complete JPEG (a camera's trailer) are allowed.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read panorama image: {exc.strerror or exc}", path=path) from None
    if data[:2] == b"\xff\xd8" and jpeg_end(data) is None:
        raise InputError("truncated JPEG (the data ends before its end-of-image marker)", path=path)
    bgr = decode_bgr(data)  # None for a 0-byte file and an oversized header too: corrupt like any other
    if bgr is None:
        raise InputError("not a decodable image (corrupt or unsupported format)", path=path)
    return check_equirect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), where=str(path))


# ----------------------------------------------------------------------------- small parsers


def _number(value: Any, what: str, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise _Skip(f"{what} is not a number: {value!r}") from None
    if not math.isfinite(x) or not lo <= x <= hi:
        raise _Skip(f"{what} {value!r} is out of range [{lo:g}, {hi:g}]")
    return x


def _position(lat: Any, lon: Any) -> tuple[float, float]:
    return _number(lat, "lat", lo=-90, hi=90), _number(lon, "lon", lo=-180, hi=180)


def _heading(value: Any, what: str = "heading_deg") -> float:
    return _number(value, what) % 360.0


def _link(pano_id: Any, yaw: Any, street: Any, owner: str) -> PanoLink | None:
    """A link, or ``None`` (logged) when its id is unsafe or its direction unusable."""
    try:
        check_pano_id(str(pano_id))
        return PanoLink(str(pano_id), _heading(yaw, "link yaw_deg"), str(street or ""))
    except (InputError, _Skip) as exc:
        log.warning("%s: dropped link %r: %s", owner, pano_id, exc)
        return None


def parse_links(text: str, *, owner: str = "") -> tuple[PanoLink, ...]:
    """Parse ``id@yaw_deg@street;id@yaw_deg@street`` (the sidecar's ``links``); bad links are dropped and logged."""
    links = []
    for part in filter(None, (p.strip() for p in (text or "").split(";"))):
        pid, _, rest = part.partition("@")
        yaw, _, street = rest.partition("@")
        if (link := _link(pid, yaw, street, owner)) is not None:
            links.append(link)
    return tuple(links)


def _xml_root(data: bytes) -> ET.Element:
    # Refuse DTDs outright: no entity expansion or external entities can then happen
    # (expat never fetches external ones; this also rules out entity blow-up).
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise _Skip("XML with a DTD or entities is refused")
    try:
        return ET.fromstring(data)
    except ET.ParseError as exc:
        raise _Skip(f"malformed XML: {exc}") from None


def _read_small(path: Path) -> bytes:
    size = path.stat().st_size
    if size > _MAX_METADATA_BYTES:
        raise _Skip(f"metadata file is {size} bytes, more than {_MAX_METADATA_BYTES}")
    return path.read_bytes()


# ----------------------------------------------------------------------------- gsv-xml


def _parse_gsv_xml(root: Path, xml_path: Path) -> Panorama:
    doc = _xml_root(_read_small(xml_path))
    data = doc.find("data_properties")
    proj = doc.find("projection_properties")
    if doc.tag != "panorama" or data is None or proj is None:
        raise _Skip(
            "not a GSV panorama XML (needs <panorama> with data_properties and projection_properties)"
        )
    missing = [k for k in ("pano_id", "lat", "lng") if data.get(k) is None]
    missing += ["pano_yaw_deg"] if proj.get("pano_yaw_deg") is None else []
    if missing:
        raise _Skip(f"missing {', '.join(missing)}")
    pano_id = data.get("pano_id", "")
    try:
        check_pano_id(pano_id)
    except InputError as exc:
        raise _Skip(exc.reason) from None
    if pano_id != xml_path.stem:
        raise _Skip(f"file name says {xml_path.stem!r} but pano_id is {pano_id!r}")
    lat, lon = _position(data.get("lat"), data.get("lng"))
    heading = _heading(proj.get("pano_yaw_deg"), "pano_yaw_deg")
    image = root / PANO_DIR / f"{pano_id}.jpg"
    if not image.is_file():
        raise _Skip(f"image missing: {image}")
    links = []
    for el in doc.findall("annotation_properties/link"):
        if (
            link := _link(
                el.get("pano_id"), el.get("yaw_deg"), el.findtext("link_text", ""), pano_id
            )
        ) is not None:
            links.append(link)
    extra: dict[str, Any] = {"metadata": str(xml_path), "image": str(image), "format": "gsv-xml"}
    for key in (
        "elevation_egm96_m",
        "elevation_wgs84_m",
        "original_lat",
        "original_lng",
        "image_width",
        "image_height",
    ):
        if (v := data.get(key)) is not None:
            extra[key] = _float_or_text(v)
    for key in ("tilt_yaw_deg", "tilt_pitch_deg"):
        if (v := proj.get(key)) is not None:
            extra[key] = _float_or_text(v)
    for key, tag in (("address", "text"), ("region", "region"), ("country", "country")):
        if (v := data.findtext(tag)) is not None:
            extra[key] = v
    return Panorama(
        pano_id=pano_id,
        lat=lat,
        lon=lon,
        heading_deg=heading,
        source="gsv",  # this XML is Street View metadata
        load_image=partial(read_panorama_image, image),
        capture_date=data.get("image_date") or None,
        links=tuple(links),
        extra=extra,
    )


def _float_or_text(v: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return v


# ----------------------------------------------------------------------------- sidecar


def _sidecar_rows(path: Path) -> Iterator[tuple[int, Mapping[str, Any]]]:
    """(line or record number, row) of a ``panoramas.csv`` / ``.json``; whole-file problems raise InputError."""
    if path.suffix == ".csv":
        try:
            f = path.open(newline="", encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
        with f:
            reader = csv.DictReader(f)
            try:  # the header read decodes the file's first block: a Latin-1 byte there fails here
                fieldnames = reader.fieldnames or ()
            except (csv.Error, UnicodeDecodeError) as exc:
                raise InputError(f"malformed CSV (a sidecar is UTF-8): {exc}", path=path, line=1) from None
            missing = [c for c in SIDECAR_REQUIRED if c not in fieldnames]
            if missing:
                raise InputError(
                    f"missing column(s) {', '.join(missing)}; a sidecar needs {', '.join(SIDECAR_REQUIRED)}",
                    path=path,
                    line=1,
                )
            try:
                for row in reader:
                    yield reader.line_num, row
            except (csv.Error, UnicodeDecodeError) as exc:
                raise InputError(f"malformed CSV (a sidecar is UTF-8): {exc}", path=path, line=reader.line_num) from None
        return
    try:
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise InputError(f"malformed JSON: {exc}", path=path) from None
    rows = doc.get("panoramas") if isinstance(doc, dict) else doc
    if not isinstance(rows, list):
        raise InputError('expected a list of panorama records (or {"panoramas": [...]})', path=path)
    yield from enumerate(rows, start=1)


def _parse_sidecar_row(root: Path, row: Mapping[str, Any], where: str) -> Panorama:
    if not isinstance(row, Mapping):
        raise _Skip("record is not an object")
    missing = [c for c in SIDECAR_REQUIRED if row.get(c) in (None, "")]
    if missing:
        raise _Skip(f"missing {', '.join(missing)}")
    pano_id = str(row["pano_id"])
    try:
        check_pano_id(pano_id)
    except InputError as exc:
        raise _Skip(exc.reason) from None
    lat, lon = _position(row["lat"], row["lon"])
    heading = _heading(row["heading_deg"])
    image = Path(str(row["image"]))
    image = image if image.is_absolute() else root / image
    if not image.is_file():
        raise _Skip(f"image missing: {image}")
    raw_links = row.get("links") or ""
    if isinstance(raw_links, str):
        links = parse_links(raw_links, owner=where)
    elif isinstance(raw_links, list):
        got = (
            _link(d.get("pano_id"), d.get("yaw_deg"), d.get("street", ""), where)
            if isinstance(d, Mapping)
            else None
            for d in raw_links
        )
        links = tuple(link for link in got if link is not None)
    else:
        raise _Skip(f"links must be a string or a list, got {type(raw_links).__name__}")
    extra = {
        k: v
        for k, v in row.items()
        if k not in (*SIDECAR_REQUIRED, "capture_date", "links", "source") and k is not None
    }
    extra.update(image=str(image), format="sidecar")
    return Panorama(
        pano_id=pano_id,
        lat=lat,
        lon=lon,
        heading_deg=heading,
        source=str(row.get("source") or "local"),  # the crawler records gsv / mapillary
        load_image=partial(read_panorama_image, image),
        capture_date=str(row.get("capture_date") or "") or None,
        links=links,
        extra=extra,
    )


# ----------------------------------------------------------------------------- xmp


def _xmp_props(packet: bytes) -> dict[str, str]:
    """``{"GPano:PoseHeadingDegrees": "261.07", ...}`` from an XMP packet (attribute or element form)."""
    start, end = packet.find(b"<x:xmpmeta"), packet.rfind(b"</x:xmpmeta>")
    body = packet[start : end + len(b"</x:xmpmeta>")] if 0 <= start < end else packet
    doc = _xml_root(body)
    prefix = {uri: p for p, uri in _NS.items()}
    props: dict[str, str] = {}

    def name(qname: str) -> str | None:
        if qname.startswith("{"):
            uri, _, local = qname[1:].partition("}")
            return f"{prefix[uri]}:{local}" if uri in prefix else None
        return None

    for el in doc.iter():
        for k, v in el.attrib.items():
            if (n := name(k)) is not None:
                props.setdefault(n, v.strip())
        if (n := name(el.tag)) is not None and el.text and el.text.strip():
            props.setdefault(n, el.text.strip())
    return props


_XMP_GPS = re.compile(
    r"^\s*(\d+(?:\.\d+)?)\s*,\s*(\d+(?:\.\d+)?)(?:\s*,\s*(\d+(?:\.\d+)?))?\s*([NSEW])\s*$", re.I
)


def _xmp_gps(value: str, what: str) -> float:
    """XMP GPSCoordinate ``DDD,MM,SSk`` or ``DDD,MM.mmk`` -> signed degrees."""
    m = _XMP_GPS.match(value)
    if not m:
        raise _Skip(f"XMP {what} {value!r} is not DDD,MM,SSk or DDD,MM.mmk")
    deg = float(m[1]) + float(m[2]) / 60 + float(m[3] or 0) / 3600
    return -deg if m[4].upper() in "SW" else deg


def _exif_gps(exif: Any) -> tuple[float, float] | None:
    gps = exif.get_ifd(0x8825) if exif else {}
    if not gps or 2 not in gps or 4 not in gps:
        return None

    def dms(v: Any, ref: Any, what: str) -> float:
        try:
            d, m, s = (float(x) for x in v)
        except (TypeError, ValueError, ZeroDivisionError):
            raise _Skip(f"EXIF {what} {v!r} is not degrees/minutes/seconds") from None
        ref = ref.decode() if isinstance(ref, bytes) else str(ref or "")
        deg = d + m / 60 + s / 3600
        return -deg if ref.strip().upper() in ("S", "W") else deg

    return dms(gps[2], gps.get(1), "GPSLatitude"), dms(gps[4], gps.get(3), "GPSLongitude")


def _exif_date(exif: Any) -> str | None:
    raw = (exif.get_ifd(0x8769).get(36867) if exif else None) or (exif.get(306) if exif else None)
    if not raw:
        return None
    m = re.match(r"^\s*(\d{4}):(\d{2}):(\d{2})(?:[ T](\d{2}):(\d{2}):(\d{2}))?", str(raw))
    if not m:  # streetlevel writes str(date): "2015-07" (a CaptureDate), or an ISO date-time for uploads
        month = re.match(r"^\s*(\d{4})-(\d{2})(?:-(\d{2}))?\s*$", str(raw))
        if month:
            return "-".join(x for x in month.groups() if x)
        try:
            stamp = datetime.fromisoformat(str(raw).strip())
        except ValueError:
            return None
        if stamp.tzinfo is not None:
            stamp = stamp.astimezone(UTC)
        return stamp.strftime("%Y-%m-%dT%H:%M:%S") + ("Z" if stamp.tzinfo is not None else "")
    date = f"{m[1]}-{m[2]}-{m[3]}"
    return (
        date
        if m[4] is None or (m[4], m[5], m[6]) == ("00", "00", "00")
        else f"{date}T{m[4]}:{m[5]}:{m[6]}"
    )


_PIL_LIMIT_LOCK = threading.Lock()


@contextmanager
def _no_pixel_limit(image_module: Any):
    """Lift Pillow's decompression-bomb limit (179 Mpx) while only headers are read: a 24000x12000
    panorama is ordinary, and OpenCV, which decodes the pixels later, allows 2^30."""
    with _PIL_LIMIT_LOCK:
        limit, image_module.MAX_IMAGE_PIXELS = image_module.MAX_IMAGE_PIXELS, None
        try:
            yield
        finally:
            image_module.MAX_IMAGE_PIXELS = limit


# Street View pano ids: Google's own are 22 characters; user uploads' start CIHM0og or AF1Qip.
_STREET_VIEW_ID = re.compile(r"[A-Za-z0-9_-]{22}|(?:CIHM0og|AF1Qip)[A-Za-z0-9_-]{10,}")


def _streetlevel_street_view(exif: Any) -> bool:
    """Whether streetlevel's Street View download wrote these EXIF tags: the pano id as ImageID and the
    creator as both Artist and Copyright ("Google", or a user upload's uploader), as its exif.py does."""
    if not exif or not exif.get(32781):
        return False
    artist, copyright_ = str(exif.get(315) or "").strip(), str(exif.get(33432) or "").strip()
    image_id = str(exif.get(32781)).strip()
    return bool(artist) and artist == copyright_ and (artist == "Google" or bool(_STREET_VIEW_ID.fullmatch(image_id)))


def _parse_xmp_jpeg(path: Path) -> Panorama:
    # Pillow reads the JPEG's APP1 segments without decoding pixels: the XMP packet as raw
    # bytes (which we parse with ElementTree, refusing DTDs) and the EXIF GPS IFD.
    from PIL import Image, UnidentifiedImageError

    pano_id = path.stem
    try:
        check_pano_id(pano_id)
    except InputError as exc:
        raise _Skip(exc.reason) from None
    try:
        with _no_pixel_limit(Image), Image.open(path) as im:  # headers only: no pixel is decoded here
            packet = im.info.get("xmp")
            exif = im.getexif()
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise _Skip(f"cannot read JPEG headers: {exc}") from None
    if not packet:
        raise _Skip("no XMP packet (GPano tags) in the JPEG")
    props = _xmp_props(packet if isinstance(packet, bytes) else str(packet).encode())
    projection = props.get("GPano:ProjectionType", "equirectangular")
    if projection.lower() != "equirectangular":
        raise _Skip(f"GPano:ProjectionType is {projection!r}, not equirectangular")
    full_w, crop_w = (
        props.get("GPano:FullPanoWidthPixels"),
        props.get("GPano:CroppedAreaImageWidthPixels"),
    )
    full_h, crop_h = (
        props.get("GPano:FullPanoHeightPixels"),
        props.get("GPano:CroppedAreaImageHeightPixels"),
    )
    if (full_w and crop_w and full_w != crop_w) or (full_h and crop_h and full_h != crop_h):
        raise _Skip(
            f"partial panorama: cropped area {crop_w}x{crop_h} of {full_w}x{full_h} (need a full 360x180)"
        )
    if "GPano:PoseHeadingDegrees" not in props:
        raise _Skip(
            "no GPano:PoseHeadingDegrees (streetlevel omits it when the heading is exactly 0)"
        )
    heading = _heading(props["GPano:PoseHeadingDegrees"], "GPano:PoseHeadingDegrees")
    extra: dict[str, Any] = {"image": str(path), "format": "xmp"}
    if _streetlevel_street_view(exif):
        # streetlevel (0.12) writes a Street View panorama's heading negated: PoseHeadingDegrees =
        # degrees(-heading) % 360 (streetview.py, heading=-pano.heading), though its heading is clockwise
        # from north (its docs; the photometa yaw of the centre column, what StreetViewSource uses).
        heading = (360.0 - heading) % 360.0
        extra["heading_note"] = "streetlevel Street View file: GPano:PoseHeadingDegrees read as 360 - heading"
    position = _exif_gps(exif)
    if position is None and "exif:GPSLatitude" in props and "exif:GPSLongitude" in props:
        position = (
            _xmp_gps(props["exif:GPSLatitude"], "GPSLatitude"),
            _xmp_gps(props["exif:GPSLongitude"], "GPSLongitude"),
        )
    if position is None:
        raise _Skip("no GPS position (EXIF GPSInfo or XMP exif:GPSLatitude/GPSLongitude)")
    lat, lon = _position(*position)
    date = (
        _exif_date(exif)
        or props.get("GPano:FirstPhotoDate")
        or props.get("exif:DateTimeOriginal")
        or props.get("xmp:CreateDate")
    )
    for key, prop in (
        ("pose_pitch_deg", "GPano:PosePitchDegrees"),
        ("pose_roll_deg", "GPano:PoseRollDegrees"),
    ):
        if prop in props:
            extra[key] = _float_or_text(props[prop])
    if exif and exif.get(32781):  # streetlevel stores the service's pano id as EXIF ImageID
        extra["image_id"] = str(exif.get(32781))
    return Panorama(
        pano_id=pano_id,
        lat=lat,
        lon=lon,
        heading_deg=heading,
        source="local",
        load_image=partial(read_panorama_image, path),
        capture_date=date or None,
        links=(),
        extra=extra,
    )


# ----------------------------------------------------------------------------- the source


def detect_format(root: str | Path) -> str:
    """The layout of ``root``: ``sidecar``, ``gsv-xml`` or ``xmp`` (see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise DataNotFoundError("panorama folder does not exist", path=root)
    if (root / SIDECAR_CSV).is_file() or (root / SIDECAR_JSON).is_file():
        return "sidecar"
    if (root / XML_DIR).is_dir():
        return "gsv-xml"
    if any(p.suffix.lower() in _JPEG_SUFFIXES for p in root.rglob("*") if p.is_file()):
        return "xmp"
    raise DataNotFoundError(
        f"no panoramas found: expected {SIDECAR_CSV}, {SIDECAR_JSON}, {XML_DIR}/*.xml (+ {PANO_DIR}/) or JPEGs with XMP GPano tags",
        path=root,
    )


class LocalFolderSource:
    """Panoramas in a local folder, in ``pano_id`` order.

    Parameters
    ----------
    root
        The folder (layouts in the module docstring).
    format
        ``auto`` (detect), ``gsv-xml``, ``sidecar`` or ``xmp``.

    Attributes
    ----------
    name
        ``"local"`` (the ``source`` column of a dataset).
    format
        The layout actually read.
    skipped
        ``(pano id or file, reason)`` of every record that was left out.
    links
        ``{pano_id: links}`` of every panorama found: the local link graph for a
        breadth-first crawl (links may name panoramas that are not here);
        ``afford.imagery.crawl.GraphSource.from_panoramas(source)`` crawls it.

    Raises
    ------
    DataNotFoundError
        ``root`` does not exist or holds no panoramas in the chosen layout.
    InputError
        An unknown ``format``, or a sidecar that cannot be read at all
        (malformed JSON, missing columns).
    """

    name = "local"

    def __init__(self, root: str | Path, *, format: Format = "auto"):
        if format not in FORMATS:
            raise InputError(
                f"unknown local folder format {format!r}; use one of {', '.join(FORMATS)}"
            )
        self.root = Path(root).absolute()
        if not self.root.is_dir():
            raise DataNotFoundError("panorama folder does not exist", path=self.root)
        self.format = detect_format(self.root) if format == "auto" else format
        self.skipped: list[tuple[str, str]] = []
        found = {
            "gsv-xml": self._scan_gsv_xml,
            "sidecar": self._scan_sidecar,
            "xmp": self._scan_xmp,
        }[self.format]()
        self._panos: dict[str, Panorama] = {}
        kept_at: dict[str, str] = {}
        for pano, where in sorted(found, key=lambda pw: pw[0].pano_id):  # stable: the first in the folder wins
            if pano.pano_id in self._panos:  # named by where each was read, so the line to fix is known
                self._skip(f"{pano.pano_id} ({where})", f"duplicate pano_id (also {kept_at[pano.pano_id]})")
            else:
                self._panos[pano.pano_id], kept_at[pano.pano_id] = pano, where
        self.links: dict[str, tuple[PanoLink, ...]] = {
            pid: p.links for pid, p in self._panos.items()
        }
        if self.skipped:
            log.info("%s: %d panoramas, %d skipped", self.root, len(self._panos), len(self.skipped))

    def _skip(self, what: str, reason: str) -> None:
        self.skipped.append((what, reason))
        log.warning("skipped %s: %s", what, reason)

    def _scan_gsv_xml(self) -> list[tuple[Panorama, str]]:
        xml_dir = self.root / XML_DIR
        if not xml_dir.is_dir():
            raise DataNotFoundError(f"no {XML_DIR}/ folder (format gsv-xml)", path=self.root)
        out = []
        for path in sorted(xml_dir.glob("*.xml")):
            try:
                out.append((_parse_gsv_xml(self.root, path), str(path)))
            except (_Skip, OSError) as exc:
                self._skip(str(path), str(exc))
        return out

    def _scan_sidecar(self) -> list[tuple[Panorama, str]]:
        paths = [p for p in (self.root / SIDECAR_CSV, self.root / SIDECAR_JSON) if p.is_file()]
        if not paths:
            raise DataNotFoundError(
                f"no {SIDECAR_CSV} or {SIDECAR_JSON} (format sidecar)", path=self.root
            )
        if len(paths) == 2:
            raise InputError(
                f"both {SIDECAR_CSV} and {SIDECAR_JSON} exist; keep one", path=self.root
            )
        out = []
        for line, row in _sidecar_rows(paths[0]):
            where = f"{paths[0]}:{line}"
            try:
                out.append((_parse_sidecar_row(self.root, row, where), where))
            except (_Skip, OSError) as exc:
                pid = row.get("pano_id") if isinstance(row, Mapping) else None
                self._skip(f"{pid} ({where})" if pid else where, str(exc))
        return out

    def _scan_xmp(self) -> list[tuple[Panorama, str]]:
        out = []
        for path in sorted(
            p for p in self.root.rglob("*") if p.suffix.lower() in _JPEG_SUFFIXES and p.is_file()
        ):
            try:
                out.append((_parse_xmp_jpeg(path), str(path)))
            except (_Skip, OSError) as exc:
                self._skip(str(path), str(exc))
        return out

    # -- access

    def __iter__(self) -> Iterator[Panorama]:
        return iter(list(self._panos.values()))

    def __len__(self) -> int:
        return len(self._panos)

    def __contains__(self, pano_id: object) -> bool:
        return pano_id in self._panos

    def __getitem__(self, pano_id: str) -> Panorama:
        try:
            return self._panos[pano_id]
        except KeyError:
            raise DataNotFoundError(f"no panorama {pano_id!r} here", path=self.root) from None

    def get(self, pano_id: str, default: Panorama | None = None) -> Panorama | None:
        """The panorama with this id, or ``default``."""
        return self._panos.get(pano_id, default)

    @property
    def pano_ids(self) -> list[str]:
        """All panorama ids, sorted."""
        return list(self._panos)

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lat, lon)`` degrees of every panorama, in :attr:`pano_ids` order (no image is read)."""
        return (np.array([p.lat for p in self._panos.values()], dtype=np.float64),
                np.array([p.lon for p in self._panos.values()], dtype=np.float64))

    def __repr__(self) -> str:
        return f"LocalFolderSource({str(self.root)!r}, format={self.format!r}: {len(self)} panoramas, {len(self.skipped)} skipped)"
