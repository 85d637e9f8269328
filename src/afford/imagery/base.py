"""What every imagery source yields: :class:`Panorama` records.

A source is anything iterable over :class:`Panorama` with a ``name``
(:class:`PanoramaSource`). Street View, Mapillary, a local folder and the
synthetic renderer all implement it, so cropping, labelling and dataset
building never care where a panorama came from.

Images are equirectangular, ``(H, W, 3)`` uint8 RGB with ``W == 2 * H``; the
centre column looks along ``heading_deg`` (the capture vehicle's heading, true
north, clockwise), and yaw grows to the right (clockwise seen from above).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from afford._errors import InputError

_SAFE_ID = re.compile(r"[A-Za-z0-9_\-]{1,128}")


@dataclass(frozen=True)
class PanoLink:
    """A neighbour of a panorama: its id and the direction to it (true north, degrees)."""

    pano_id: str
    yaw_deg: float
    street: str = ""


@dataclass(frozen=True)
class Panorama:
    """One street-level capture.

    Attributes
    ----------
    pano_id
        Identifier, unique within ``source``; safe as a file name (see :func:`check_pano_id`).
    lat, lon
        WGS84 degrees of the camera.
    heading_deg
        Capture vehicle heading = direction of the image's centre column, true north, clockwise.
    capture_date
        ``YYYY-MM`` or an ISO date/time, if known.
    source
        ``gsv``, ``mapillary``, ``local``, ``synth``...
    links
        Neighbouring panoramas (the GSV link graph; empty where unknown).
    load_image
        Returns the equirectangular image, ``(H, W, 3)`` uint8 RGB, ``W == 2 H``.
    extra
        Source-specific metadata (elevation, sequence id, true pose of a render...).
    """

    pano_id: str
    lat: float
    lon: float
    heading_deg: float
    source: str
    load_image: Callable[[], np.ndarray] = field(repr=False, compare=False)
    capture_date: str | None = None
    links: tuple[PanoLink, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False)


@runtime_checkable
class PanoramaSource(Protocol):
    """An iterable of :class:`Panorama` with a short ``name`` used in provenance columns."""

    name: str

    def __iter__(self) -> Iterator[Panorama]: ...


def check_pano_id(pano_id: str, *, where: str | None = None) -> str:
    """Return ``pano_id`` if it is safe as a file name, else raise :class:`InputError`.

    Allowed: 1-128 characters of ``A-Z a-z 0-9 _ -`` (GSV and Mapillary ids fit).
    Anything with a path separator, ``..`` or other characters is refused, so no
    id can make a file appear outside the output folder.
    """
    if not isinstance(pano_id, str) or not _SAFE_ID.fullmatch(pano_id):  # not match: "$" passes a final newline
        raise InputError(f"unsafe panorama id {pano_id!r}: only letters, digits, '_' and '-' are allowed", path=where)
    return pano_id


def check_equirect(image: np.ndarray, *, where: str) -> np.ndarray:
    """Check an equirectangular image's type and shape; return it unchanged.

    Raises :class:`InputError` naming ``where`` for a non-uint8 array, a wrong
    number of channels, or an aspect ratio other than 2:1 (1 px tolerance).
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise InputError("panorama is not a uint8 image", path=where)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"panorama has shape {image.shape}, expected (H, W, 3)", path=where)
    h, w = image.shape[:2]
    if abs(w - 2 * h) > 1:
        raise InputError(f"panorama is {w}x{h}: an equirectangular panorama is twice as wide as high", path=where)
    return image


def blank_fraction(image: np.ndarray, *, threshold: int = 8) -> float:
    """Share of the image's rows (top to bottom) that are (almost) entirely black.

    Street View stitching sometimes returns all-black or bottom-missing panoramas;
    a high value means the capture is unusable.
    """
    dark_rows = (image.max(axis=(1, 2)) <= threshold) if image.ndim == 3 else (image.max(axis=1) <= threshold)
    cols = image.max(axis=(0, 2)) <= threshold if image.ndim == 3 else image.max(axis=0) <= threshold
    return float(max(dark_rows.mean(), cols.mean()))


def is_blank_or_partial(image: np.ndarray, *, max_blank_fraction: float = 0.1) -> bool:
    """True if more than ``max_blank_fraction`` of rows or columns are black (a failed stitch)."""
    return blank_fraction(image) > max_blank_fraction


def decode_bgr(data: bytes) -> np.ndarray | None:
    """OpenCV's BGR decoding of image bytes, or ``None`` where they do not decode.

    ``None`` also for no bytes and for a header that claims more pixels than OpenCV decodes (over
    2^30, say a corrupt 64000x32000 header), where ``cv2.imdecode`` raises instead of returning
    ``None``: every caller then rejects the file as it rejects any corrupt one.
    """
    import cv2

    if not data:
        return None
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
