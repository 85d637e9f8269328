"""Perspective (pinhole) views cropped from equirectangular panoramas.

Frames and conventions
----------------------
* A panorama is ``(H, W, 3)`` uint8 RGB, ``W == 2 H``. Its centre column looks
  along ``heading_deg`` (the capture vehicle's heading, degrees clockwise from
  true north). Column ``x`` (0-based, pixel centre at ``x + 0.5``) looks along
  ``heading_deg + (x + 0.5 - W/2) * 360/W``: clockwise = to the right. Row
  ``y`` looks at elevation ``90 - (y + 0.5) * 180/H`` degrees.
* A view is a pinhole camera with square pixels, ``size_px = (width, height)``,
  horizontal field of view ``fov_deg`` and focal length
  ``f = (width/2) / tan(fov/2)`` pixels. Its optical axis points along
  ``yaw_deg`` (true north, clockwise) and ``pitch_deg`` above the horizon (no
  roll). A ray at bearing ``yaw + a`` on the horizon lands at column
  ``width/2 + f tan(a)`` (continuous coordinates, pixel ``i`` spans
  ``[i, i+1)``).
* The remap tables depend only on the panorama shape, the view config and the
  *relative* yaw ``yaw - heading``; :class:`Cropper` caches them, so repeated
  crops at the same relative yaws cost one ``cv2.remap`` each.

Levelling tilted panoramas
--------------------------
Street View panoramas are not levelled: the camera rig leans with the car, up
to 20 deg on San Francisco's hills. :class:`PanoTilt` describes that lean and
every crop function takes ``tilt=``: the view rays, built in the levelled
frame (yaw and pitch against the true horizon), are rotated into the
panorama's own frame before the equirectangular lookup, so the crop's horizon
is level and true verticals are vertical. A tilted panorama cannot reuse the
yaw-shift trick (its tables depend on the yaw through the rotation), so its
tables are computed per ``(shape, relative yaw, relative tilt)`` and cached
under that key; ``tilt=None`` or a zero pitch takes the untilted path.
:meth:`PanoTilt.from_extra` reads a Street View panorama's tilt with the
convention measured on real panoramas (see :meth:`PanoTilt.from_gsv`).

Relation to ``py360convert.e2p(e, fov_deg, u_deg, v_deg, out_hw)``: its
``u_deg`` is our relative yaw (positive = right), its ``v_deg`` our pitch
(positive = up), and its panorama uses the same column/row convention. It
places the *centres* of the edge pixels at ``+-tan(fov/2)``, so its focal length
is ``((width - 1)/2) / tan(fov/2)``: 0.44 % longer than ours at 227 px.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

from afford._errors import InputError
from afford.imagery.base import check_equirect

_INTERPOLATION = {
    "nearest": cv2.INTER_NEAREST,
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "lanczos4": cv2.INTER_LANCZOS4,
}
# Kernel taps above/below a sample; source rows are clamped so that no tap with weight wraps across
# a pole (BORDER_WRAP is only right horizontally). At row H-1-lo the tap below the kernel has weight 0.
_TAPS = {"nearest": (0, 0), "linear": (0, 0), "cubic": (1, 1), "lanczos4": (3, 3)}
_YAW_DECIMALS = 3  # relative yaws are rounded to 1e-3 deg for caching (and for the crop itself)
_TILT_DECIMALS = (
    2  # tilts are rounded to 1e-2 deg (Street View's own precision) for caching and cropping
)


@dataclass(frozen=True)
class CropConfig:
    """How views are cropped from a panorama.

    Attributes
    ----------
    size_px
        ``(width, height)`` of the view in pixels.
    fov_deg
        Horizontal field of view, degrees, in (0, 180). The vertical one follows
        from the aspect ratio (square pixels): see :attr:`vfov_deg`.
    pitch_deg
        Elevation of the optical axis, degrees, positive = up, in [-90, 90].
    interpolation
        ``nearest``, ``linear``, ``cubic`` or ``lanczos4`` (OpenCV kernels).
    antialias
        If the panorama samples the sphere at least twice as densely as the
        view's centre does, first shrink it by the largest power of two that
        keeps it at least as dense (``cv2.INTER_AREA``, once per call, shared
        by all yaws of :meth:`Cropper.crop_many`), so that large panoramas do
        not alias. At the default size and FOV (1.66 px/deg at the centre) a
        832 px panorama is used as is and a 2048 px one is halved.
    """

    size_px: tuple[int, int] = (227, 227)
    fov_deg: float = 100.0
    pitch_deg: float = 0.0
    interpolation: str = "linear"
    antialias: bool = True

    def __post_init__(self) -> None:
        try:
            w, h = (int(v) for v in self.size_px)
        except (TypeError, ValueError):
            raise InputError(
                f"crop size_px must be (width, height), got {self.size_px!r}"
            ) from None
        if not (1 <= w <= 16384 and 1 <= h <= 16384) or (w, h) != tuple(self.size_px):
            raise InputError(f"crop size_px must be two integers in 1..16384, got {self.size_px!r}")
        object.__setattr__(self, "size_px", (w, h))
        if not (math.isfinite(self.fov_deg) and 0.0 < self.fov_deg < 180.0):
            raise InputError(f"crop fov_deg must be in (0, 180), got {self.fov_deg!r}")
        if not (math.isfinite(self.pitch_deg) and -90.0 <= self.pitch_deg <= 90.0):
            raise InputError(f"crop pitch_deg must be in [-90, 90], got {self.pitch_deg!r}")
        if self.interpolation not in _INTERPOLATION:
            raise InputError(
                f"crop interpolation {self.interpolation!r} is unknown; use one of {', '.join(_INTERPOLATION)}"
            )
        object.__setattr__(self, "fov_deg", float(self.fov_deg))
        object.__setattr__(self, "pitch_deg", float(self.pitch_deg))

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, ``(width / 2) / tan(fov_deg / 2)``."""
        return (self.size_px[0] / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view in degrees, ``2 atan((height / 2) / focal_px)``."""
        return math.degrees(2.0 * math.atan((self.size_px[1] / 2.0) / self.focal_px))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able form (written next to outputs)."""
        d = asdict(self)
        d["size_px"] = list(self.size_px)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CropConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InputError`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown crop config keys {unknown}; known: {sorted(known)}")
        kw = dict(d)
        if "size_px" in kw:
            kw["size_px"] = tuple(kw["size_px"])
        return cls(**kw)


@dataclass(frozen=True)
class PanoTilt:
    """How a panorama's image sphere leans against the true horizon.

    The camera rig was pitched up by ``pitch_deg`` towards the true bearing
    ``yaw_deg``: a rotation about the horizontal axis at right angles to
    ``yaw_deg``, as for a car standing on a slope that rises towards
    ``yaw_deg``. Looking along ``yaw_deg``, the panorama's middle row then
    points ``pitch_deg`` above the true horizon (so the horizon appears that
    far below it), looking the opposite way as far below it, and at right
    angles the horizon is rolled by ``pitch_deg``. A crop given this tilt undoes it.

    Attributes
    ----------
    yaw_deg
        Bearing the rig leans up towards, degrees clockwise from true north.
    pitch_deg
        How far it leans, degrees, in [-90, 90] (a negative pitch leans it
        down, the same as ``yaw_deg + 180`` with ``-pitch_deg``).
    """

    yaw_deg: float
    pitch_deg: float

    def __post_init__(self) -> None:
        try:
            yaw, pitch = float(self.yaw_deg), float(self.pitch_deg)
        except (TypeError, ValueError):
            raise InputError(
                f"tilt yaw_deg and pitch_deg must be numbers, got {self.yaw_deg!r} / {self.pitch_deg!r}"
            ) from None
        if not (math.isfinite(yaw) and math.isfinite(pitch) and -90.0 <= pitch <= 90.0):
            raise InputError(
                f"tilt must have a finite yaw_deg and a pitch_deg in [-90, 90], got {self.yaw_deg!r} / {self.pitch_deg!r}"
            )
        object.__setattr__(self, "yaw_deg", yaw)
        object.__setattr__(self, "pitch_deg", pitch)

    @classmethod
    def from_gsv(cls, tilt_yaw_deg: float, tilt_pitch_deg: float) -> PanoTilt:
        """The tilt of a Street View panorama from its XML ``projection_properties``.

        ``tilt_yaw_deg`` is a bearing from true north (not from the panorama's
        centre column), and ``tilt_pitch_deg`` says how far the rig is pitched up
        towards it. The car stands on a slope rising towards ``tilt_yaw_deg``.
        So this is ``PanoTilt(tilt_yaw_deg, tilt_pitch_deg)``, which the crop undoes.
        Measured on the 76 San Francisco panoramas of Seff & Xiao (2016) tilted
        more than 10 deg (``bench/study_gsv_tilt.py``, docs/gsv-tilt.md): the
        median lean of near-vertical edges in crops fell from 10.96 deg to
        1.78 deg, against 13.60 deg with the rotation applied instead and
        10.59 deg with the yaw read from the centre column. A zenith fitted
        to the images alone leans a median 3.3 deg from ``tilt_yaw_deg`` read as
        a bearing, and the terrain slopes between linked panoramas agree (97 % same sign).
        """
        return cls(tilt_yaw_deg, tilt_pitch_deg)

    @classmethod
    def from_extra(cls, extra: Mapping[str, Any]) -> PanoTilt | None:
        """The tilt recorded in a :class:`~afford.imagery.base.Panorama`'s ``extra``, or None.

        Reads Street View's ``tilt_yaw_deg`` / ``tilt_pitch_deg`` (as
        :class:`~afford.imagery.local.LocalFolderSource` keeps them, from GSV XML
        or a crawl's sidecar). Missing or empty values (a sidecar cell left
        blank) give ``None``; other values that are not numbers raise :class:`InputError`.
        """
        if any(extra.get(k) is None or extra.get(k) == "" for k in ("tilt_yaw_deg", "tilt_pitch_deg")):
            return None
        try:
            yaw, pitch = float(extra["tilt_yaw_deg"]), float(extra["tilt_pitch_deg"])
        except (TypeError, ValueError):
            raise InputError(
                f"panorama tilt_yaw_deg / tilt_pitch_deg are not numbers: "
                f"{extra['tilt_yaw_deg']!r} / {extra['tilt_pitch_deg']!r}"
            ) from None
        return cls.from_gsv(yaw, pitch)

    def relative_to(self, heading_deg: float) -> PanoTilt:
        """This tilt with its yaw relative to a panorama centre column at ``heading_deg``, both rounded for caching."""
        yaw = round((self.yaw_deg - float(heading_deg)) % 360.0, _TILT_DECIMALS)
        return PanoTilt(0.0 if yaw >= 360.0 else yaw, round(self.pitch_deg, _TILT_DECIMALS) + 0.0)

    def matrix(self, heading_deg: float = 0.0) -> np.ndarray:
        """``(3, 3)`` rotation taking a levelled direction to the panorama's frame.

        Both frames are the panorama's heading frame, axes ``(right, up,
        forward)`` with forward = the centre column at ``heading_deg``: a
        direction at relative bearing ``b`` (clockwise) and elevation ``e`` is
        ``(cos e sin b, sin e, cos e cos b)``.
        """
        t = math.radians(self.yaw_deg - float(heading_deg))
        return _yaw_matrix(t) @ _pitch_down_matrix(math.radians(self.pitch_deg)) @ _yaw_matrix(-t)


def _yaw_matrix(a_rad: float) -> np.ndarray:
    """Adds ``a`` to the bearing (clockwise seen from above), about the up axis."""
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _pitch_down_matrix(p_rad: float) -> np.ndarray:
    """Subtracts ``p`` from the elevation of a forward direction, about the right axis."""
    c, s = math.cos(p_rad), math.sin(p_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def relative_yaw_deg(yaw_deg: float, heading_deg: float) -> float:
    """``yaw - heading`` in [0, 360), rounded to the cache resolution (1e-3 deg)."""
    rel = round((float(yaw_deg) - float(heading_deg)) % 360.0, _YAW_DECIMALS)
    return 0.0 if rel >= 360.0 else rel


def compute_maps(
    pano_hw: tuple[int, int],
    rel_yaw_deg: float,
    config: CropConfig,
    *,
    rel_tilt: PanoTilt | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Float32 source coordinates ``(map_x, map_y)``, each ``(height, width)``, for ``cv2.remap``.

    ``map_x`` is in [0, W) (wrapped; sample with ``BORDER_WRAP``), ``map_y`` is
    clamped so that no kernel tap crosses a pole. Coordinates follow OpenCV:
    pixel ``i`` has its centre at ``i``. ``rel_tilt`` is the panorama's tilt
    with its yaw relative to the centre column (:meth:`PanoTilt.relative_to`);
    None or a zero pitch gives the untilted maps.
    """
    if rel_tilt is not None and rel_tilt.pitch_deg != 0.0:
        rotation = rel_tilt.matrix(0.0) @ _yaw_matrix(math.radians(rel_yaw_deg))
        return _rotated_maps(pano_hw, rotation, config)
    base_x, map_y = _base_maps(pano_hw, config)
    return _shift_x(base_x, rel_yaw_deg, pano_hw[1]), map_y


def _rotated_maps(
    pano_hw: tuple[int, int], rotation: np.ndarray, config: CropConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Maps for view rays (at relative yaw 0 and the config's pitch) rotated by ``rotation`` into the panorama frame.

    In float32 (direction errors near 1e-7 rad, 1e-4 px on a 16384 px panorama):
    five times faster than float64 here, and ``np.hypot`` is avoided for being slower still.
    """
    pano_h, pano_w = pano_hw
    w, h = config.size_px
    f = config.focal_px
    x = ((np.arange(w) + 0.5 - w / 2.0) / f)[None, :]
    y = ((h / 2.0 - (np.arange(h) + 0.5)) / f)[:, None]
    p = math.radians(config.pitch_deg)
    # The pitched camera's rays (as in _base_maps), then rotated: right, up, forward components.
    xc, yc, zc = x, y * math.cos(p) + math.sin(p), -y * math.sin(p) + math.cos(p)
    xr, yr, zr = ((r[0] * xc + r[1] * yc + r[2] * zc).astype(np.float32) for r in rotation.tolist())
    map_x = np.arctan2(xr, zr)
    map_x *= np.float32(pano_w / (2.0 * math.pi))
    map_x += np.float32(pano_w / 2.0 - 0.5)  # in [-0.5, W - 0.5]
    map_x[map_x < 0.0] += np.float32(pano_w)
    map_x[map_x >= pano_w] = 0.0
    elev = np.arctan2(yr, np.sqrt(xr * xr + zr * zr))
    map_y = np.float32(pano_h / 2.0 - 0.5) - elev * np.float32(pano_h / math.pi)
    lo, hi = _TAPS[config.interpolation]
    np.clip(map_y, min(lo, pano_h - 1), max(pano_h - 1 - hi, 0), out=map_y)
    return map_x, map_y


def _base_maps(pano_hw: tuple[int, int], config: CropConfig) -> tuple[np.ndarray, np.ndarray]:
    """Maps at relative yaw 0, unwrapped in x (a yaw only adds ``yaw * W / 360`` to x)."""
    pano_h, pano_w = pano_hw
    w, h = config.size_px
    f = config.focal_px
    x = ((np.arange(w) + 0.5 - w / 2.0) / f)[None, :]  # right
    y = ((h / 2.0 - (np.arange(h) + 0.5)) / f)[:, None]  # up
    p = math.radians(config.pitch_deg)
    # Tilt the camera up by the pitch: forward -> (0, sin p, cos p), up -> (0, cos p, -sin p).
    yw = y * math.cos(p) + math.sin(p)
    zw = -y * math.sin(p) + math.cos(p)
    xw = np.broadcast_to(x, (h, w))
    bearing = np.degrees(np.arctan2(xw, zw))
    elev = np.degrees(np.arctan2(yw, np.hypot(xw, zw)))
    map_x = bearing * (pano_w / 360.0) + (pano_w / 2.0 - 0.5)
    lo, hi = _TAPS[config.interpolation]
    map_y = np.clip(
        (90.0 - elev) * (pano_h / 180.0) - 0.5, min(lo, pano_h - 1), max(pano_h - 1 - hi, 0)
    )
    return map_x.astype(np.float64), map_y.astype(np.float32)


def _shift_x(base_x: np.ndarray, rel_yaw_deg: float, pano_w: int) -> np.ndarray:
    # base_x is in [-0.5, W) and the shift in [0, W): two masked subtractions wrap it
    # (np.mod is ten times slower here).
    mx = base_x + (rel_yaw_deg % 360.0) * (pano_w / 360.0)
    mx[mx >= pano_w] -= pano_w
    mx[mx < 0.0] += pano_w
    mx = mx.astype(np.float32)
    mx[mx >= pano_w] = 0.0  # float32 rounding of values just below W
    return mx


def _antialias(pano: np.ndarray, config: CropConfig) -> np.ndarray:
    """Shrink ``pano`` by the largest power of two that keeps it at least as dense as the view's centre.

    Box filter (``cv2.INTER_AREA``); an integer factor takes OpenCV's fast path
    (0.5 ms for 2048x1024 -> 1024x512 on one core).
    """
    view_px_per_deg = config.focal_px * math.pi / 180.0
    ratio = (pano.shape[1] / 360.0) / view_px_per_deg
    k = int(math.floor(math.log2(ratio))) if ratio >= 2.0 else 0
    if k < 1:
        return pano
    new_h = pano.shape[0] >> k
    return cv2.resize(pano, (2 * new_h, new_h), interpolation=cv2.INTER_AREA)


class Cropper:
    """Crops views with one configuration, caching the remap tables.

    Parameters
    ----------
    config
        The view geometry (size, FOV, pitch, interpolation).
    cache_size
        How many ``(pano shape, relative yaw, relative tilt)`` remap tables to
        keep (LRU). A 227x227 table in fixed point takes 0.3 MB. ``0`` disables
        the cache: every crop then computes its tables (the slow path, for
        benchmarks).
    fixed_point
        Convert tables to OpenCV's fixed-point ``CV_16SC2`` form (1/32 px
        sub-pixel steps; faster to sample than float32 tables).

    Examples
    --------
    >>> cropper = Cropper(CropConfig())
    >>> views = cropper.crop_many(pano, [h - 30, h, h + 30], heading_deg=h)  # doctest: +SKIP
    >>> level = cropper.crop_many(pano, [h], heading_deg=h, tilt=PanoTilt.from_extra(p.extra))  # doctest: +SKIP
    """

    def __init__(
        self, config: CropConfig = CropConfig(), *, cache_size: int = 64, fixed_point: bool = True
    ):
        if not isinstance(config, CropConfig):
            raise InputError(f"config must be a CropConfig, got {type(config).__name__}")
        self.config = config
        self.cache_size = int(cache_size)
        self.fixed_point = bool(fixed_point)
        self._interp = _INTERPOLATION[config.interpolation]
        self._tables: OrderedDict[tuple, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()
        self._base: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def tables(
        self, pano_hw: tuple[int, int], rel_yaw_deg: float, *, rel_tilt: PanoTilt | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The ``(map1, map2)`` pair ``cv2.remap`` takes for this panorama shape and relative yaw.

        ``rel_tilt``: the panorama's tilt with its yaw relative to the centre
        column (see :meth:`PanoTilt.relative_to`); None or a zero pitch is untilted.
        """
        key: tuple = (int(pano_hw[0]), int(pano_hw[1]), relative_yaw_deg(rel_yaw_deg, 0.0))
        if rel_tilt is not None:
            rel_tilt = rel_tilt.relative_to(0.0)  # rounded, so that the key and the crop agree
            if rel_tilt.pitch_deg != 0.0:
                key += (rel_tilt.yaw_deg, rel_tilt.pitch_deg)
        if self.cache_size > 0:
            with self._lock:
                found = self._tables.get(key)
                if found is not None:
                    self._tables.move_to_end(key)
                    self.hits += 1
                    return found
        if len(key) == 5:  # tilted: no yaw-shift trick, the rotation mixes yaw into every ray
            map_x, map_y = compute_maps(key[:2], key[2], self.config, rel_tilt=rel_tilt)
        elif self.cache_size > 0:
            with self._lock:
                base = self._base.get(key[:2])
            if base is None:
                base = _base_maps(key[:2], self.config)
                with self._lock:
                    if len(self._base) >= 16:  # a few panorama sizes at most in practice
                        self._base.clear()
                    self._base[key[:2]] = base
            map_x, map_y = _shift_x(base[0], key[2], key[1]), base[1]
        else:
            map_x, map_y = compute_maps(key[:2], key[2], self.config)
        if self.fixed_point:
            nn = self.config.interpolation == "nearest"
            m1, m2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2, nninterpolation=nn)
            found = (m1, None if nn else m2)
        else:
            found = (map_x, map_y)
        with self._lock:
            self.misses += 1
            if self.cache_size > 0:
                self._tables[key] = found
                while len(self._tables) > self.cache_size:
                    self._tables.popitem(last=False)
        return found

    def _prepare(self, pano: np.ndarray) -> np.ndarray:
        # check_equirect allows 1 px slack: an odd width still spans 360 deg, and the tables are made for its shape
        check_equirect(pano, where="panorama")
        return _antialias(pano, self.config) if self.config.antialias else pano

    def crop(
        self,
        pano: np.ndarray,
        yaw_deg: float,
        *,
        heading_deg: float = 0.0,
        tilt: PanoTilt | None = None,
    ) -> np.ndarray:
        """One view, ``(height, width, 3)`` uint8 RGB, looking along ``yaw_deg`` (true north).

        Parameters
        ----------
        pano
            Equirectangular ``(H, W, 3)`` uint8 panorama whose centre column looks along ``heading_deg``.
        yaw_deg
            View direction, degrees clockwise from true north.
        heading_deg
            Direction of the panorama's centre column (the car heading), true north.
        tilt
            The panorama's lean (:class:`PanoTilt`, yaw from true north), undone by the crop; None = level.
        """
        return self.crop_many(pano, [yaw_deg], heading_deg=heading_deg, tilt=tilt)[0]

    def crop_many(
        self,
        pano: np.ndarray,
        yaws_deg: Sequence[float],
        *,
        heading_deg: float = 0.0,
        tilt: PanoTilt | None = None,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Views at each of ``yaws_deg`` (true north): ``(N, height, width, 3)`` uint8 RGB.

        ``tilt`` (see :meth:`crop`) levels a tilted panorama. ``out``, if
        given, must be a C-contiguous ``(N, height, width, 3)`` uint8 array; it
        is filled and returned.
        """
        src = self._prepare(pano)
        yaws = [float(y) for y in yaws_deg]
        if not all(math.isfinite(y) for y in yaws) or not math.isfinite(float(heading_deg)):
            raise InputError(
                f"crop yaws and heading must be finite, got {yaws_deg!r} / {heading_deg!r}"
            )
        w, h = self.config.size_px
        shape = (len(yaws), h, w, 3)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise InputError(
                f"out must be a C-contiguous uint8 array of shape {shape}, got {out.shape} {out.dtype}"
            )
        if tilt is not None and not isinstance(tilt, PanoTilt):
            raise InputError(f"tilt must be a PanoTilt or None, got {type(tilt).__name__}")
        rel_tilt = None if tilt is None else tilt.relative_to(heading_deg)
        for i, yaw in enumerate(yaws):
            m1, m2 = self.tables(
                src.shape[:2], relative_yaw_deg(yaw, heading_deg), rel_tilt=rel_tilt
            )
            cv2.remap(src, m1, m2, self._interp, dst=out[i], borderMode=cv2.BORDER_WRAP)
        return out

    def clear(self) -> None:
        """Drop every cached table."""
        with self._lock:
            self._tables.clear()
            self._base.clear()


_CROPPERS: OrderedDict[CropConfig, Cropper] = OrderedDict()
_CROPPERS_LOCK = threading.Lock()


def get_cropper(config: CropConfig = CropConfig()) -> Cropper:
    """The shared :class:`Cropper` for ``config`` (one per config, the 8 most recent kept)."""
    with _CROPPERS_LOCK:
        cropper = _CROPPERS.get(config)
        if cropper is None:
            cropper = _CROPPERS[config] = Cropper(config)
            while len(_CROPPERS) > 8:
                _CROPPERS.popitem(last=False)
        _CROPPERS.move_to_end(config)
        return cropper


def crop_view(
    pano: np.ndarray,
    yaw_deg: float,
    *,
    heading_deg: float = 0.0,
    tilt: PanoTilt | None = None,
    config: CropConfig = CropConfig(),
) -> np.ndarray:
    """Crop one perspective view from an equirectangular panorama.

    Parameters
    ----------
    pano
        ``(H, W, 3)`` uint8 RGB, ``W == 2 H``; the centre column looks along ``heading_deg``.
    yaw_deg
        View direction, degrees clockwise from true north.
    heading_deg
        Direction of the panorama's centre column (capture vehicle heading), true north.
    tilt
        The panorama's lean (:class:`PanoTilt`, e.g. ``PanoTilt.from_extra(pano.extra)``),
        undone by the crop so that its horizon is level; None = the panorama is level.
    config
        View size, horizontal FOV, pitch and interpolation.

    Returns
    -------
    numpy.ndarray
        ``(height, width, 3)`` uint8 RGB. Uses the shared cached :class:`Cropper`.
    """
    return get_cropper(config).crop(pano, yaw_deg, heading_deg=heading_deg, tilt=tilt)


def crop_views(
    pano: np.ndarray,
    yaws_deg: Sequence[float],
    *,
    heading_deg: float = 0.0,
    tilt: PanoTilt | None = None,
    config: CropConfig = CropConfig(),
) -> np.ndarray:
    """Crop several views of one panorama: ``(N, height, width, 3)`` uint8 RGB (see :func:`crop_view`)."""
    return get_cropper(config).crop_many(pano, yaws_deg, heading_deg=heading_deg, tilt=tilt)


def vertical_edge_error_deg(
    views: np.ndarray, *, window_deg: float = 20.0, min_length_px: int = 40
) -> tuple[float, int]:
    """How far the near-vertical straight edges of views lean: a check that crops are level.

    In a level pinhole view at pitch 0, true verticals (building corners, poles,
    window frames) are vertical image lines; a tilted panorama makes them lean
    and converge. Edges are found with OpenCV (``Canny(60, 160)``, then
    ``HoughLinesP`` with 1 px / 1 deg bins, 40 votes, ``min_length_px`` and a
    3 px gap); those within ``window_deg`` of vertical count. Road markings and
    kerbs that happen to point at the image bottom count too, so the value does
    not reach 0 on real street scenes; compare it between crops of one panorama.

    Parameters
    ----------
    views
        ``(N, H, W, 3)`` or ``(H, W, 3)`` uint8 RGB views.

    Returns
    -------
    tuple
        (mean |angle from vertical| in degrees, number of edges); ``(nan, 0)`` without edges.
    """
    views = np.asarray(views)
    if views.ndim == 3:
        views = views[None]
    if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8:
        raise InputError(f"views must be (N, H, W, 3) uint8 RGB, got {views.shape} {views.dtype}")
    angles = []
    for view in views:
        edges = cv2.Canny(cv2.cvtColor(view, cv2.COLOR_RGB2GRAY), 60, 160)
        lines = cv2.HoughLinesP(
            edges, 1, np.pi / 180, 40, minLineLength=int(min_length_px), maxLineGap=3
        )
        if lines is None:
            continue
        x0, y0, x1, y1 = lines.reshape(-1, 4).astype(np.float64).T
        a = (np.degrees(np.arctan2(x1 - x0, y1 - y0)) + 90.0) % 180.0 - 90.0  # 0 = vertical
        angles.append(np.abs(a[np.abs(a) < window_deg]))
    found = np.concatenate(angles) if angles else np.zeros(0)
    return (float(found.mean()), int(found.size)) if found.size else (float("nan"), 0)
