"""Coordinates, bearings and a local metric frame.

Conventions used everywhere in afford:

* positions are WGS84 ``(lat, lon)`` in degrees, in that order;
* distances are metres;
* bearings and headings are degrees clockwise from **true** north;
* angle differences are wrapped to (-180, 180].

Geometry is done in a :class:`LocalFrame`: a transverse Mercator projection
centred on the data. It is conformal, so angles between nearby directions are
exact, and its grid north differs from true north by the meridian convergence,
which the frame computes per point (``convergence_deg``) so that bearings can
be converted exactly. A UTM zone would put grid north up to ~3 degrees off
true north at 60 N; a frame centred on the data keeps the correction small and
this module applies it anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray

_GEOD = pyproj.Geod(ellps="WGS84")

FloatArray = NDArray[np.float64]


def wrap_deg(angle_deg: ArrayLike, *, decimals: int | None = 2) -> FloatArray:
    """Round to ``decimals`` (0.01 deg by default), then wrap to (-180, 180].

    Rounding first means a view looking straight back reads 180, never -180.
    """
    a = np.asarray(angle_deg, dtype=np.float64)
    if decimals is None:
        w = 180.0 - np.mod(180.0 - a, 360.0)
        return w + 360.0 * (w <= -180.0)  # the mod rounds up to 360 for a a hair above 180
    # Round, wrap, and round again to drop the float noise of the wrap (-133.39999999999998).
    return np.round(180.0 - np.mod(180.0 - np.round(a, decimals), 360.0), decimals)


def angle_between_deg(a_deg: ArrayLike, b_deg: ArrayLike, *, decimals: int | None = 2) -> FloatArray:
    """Absolute smallest difference between two bearings, in [0, 180]."""
    return np.abs(wrap_deg(np.asarray(a_deg, np.float64) - np.asarray(b_deg, np.float64), decimals=decimals))


def axis_between_deg(a_deg: ArrayLike, b_deg: ArrayLike) -> FloatArray:
    """Smallest difference between bearing ``a`` and the undirected axis ``b``, in [0, 90]."""
    d = angle_between_deg(a_deg, b_deg, decimals=None)
    return np.minimum(d, 180.0 - d)


def _mod360(a: FloatArray) -> FloatArray:
    """``a`` modulo 360 in [0, 360): ``np.mod`` rounds a tiny negative angle up to 360.0."""
    m = np.mod(a, 360.0)
    return m - 360.0 * (m >= 360.0)


def grid_bearing_deg(dx: ArrayLike, dy: ArrayLike) -> FloatArray:
    """Bearing of the grid vector ``(dx east, dy north)`` in [0, 360), clockwise from grid north."""
    return _mod360(np.degrees(np.arctan2(dx, dy)))


def geodesic_bearing_deg(lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike) -> FloatArray:
    """True-north bearing in [0, 360) of the geodesic from point 1 towards point 2 (WGS84)."""
    az, _, _ = _GEOD.inv(lon1, lat1, lon2, lat2)
    return _mod360(np.asarray(az, dtype=np.float64))


def geodesic_distance_m(lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike) -> FloatArray:
    """Geodesic distance in metres between two points (WGS84)."""
    _, _, dist = _GEOD.inv(lon1, lat1, lon2, lat2)
    return np.asarray(dist, dtype=np.float64)


def bbox_around(lat_deg: ArrayLike, lon_deg: ArrayLike, margin_m: float) -> tuple[float, float, float, float]:
    """``(lat_min, lon_min, lat_max, lon_max)`` holding the points and every place within ``margin_m`` of the box.

    The margin in longitude is taken at the box's latitude farthest from the equator, where a degree
    is shortest, so it is at least ``margin_m`` everywhere in the box. Points on both sides of the
    antimeridian get the narrower box across it, and a box that crosses it has ``lon_min > lon_max``
    (as in GeoJSON). A box that reaches a pole, or would be 360 degrees wide, spans every longitude.
    """
    lat = np.asarray(lat_deg, np.float64).reshape(-1)
    lon = np.asarray(lon_deg, np.float64).reshape(-1)
    if lat.size == 0:
        raise ValueError("cannot bound no points")
    dlat = margin_m / 110_574.0  # metres per degree of latitude at the equator, the fewest anywhere
    lat_min, lat_max = float(lat.min()) - dlat, float(lat.max()) + dlat
    if lat_min <= -90.0 or lat_max >= 90.0:  # around a pole every longitude is near
        return max(lat_min, -90.0), -180.0, min(lat_max, 90.0), 180.0
    # 111,319.49 m: a degree of the WGS84 equator (a * pi / 180), the longest degree of longitude anywhere
    dlon = margin_m / (111_319.49 * math.cos(math.radians(max(abs(lat_min), abs(lat_max)))))
    west, east = float(lon.min()), float(lon.max())
    shifted = np.mod(lon, 360.0)  # the same longitudes in [0, 360): narrower where they straddle 180
    if shifted.max() - shifted.min() < east - west:
        west, east = float(shifted.min()), float(shifted.max())
    west, east = west - dlon, east + dlon
    if east - west >= 360.0:
        return lat_min, -180.0, lat_max, 180.0
    if -180.0 <= west and east <= 180.0:
        return lat_min, west, lat_max, east
    return lat_min, (west + 180.0) % 360.0 - 180.0, lat_max, (east + 180.0) % 360.0 - 180.0  # crosses 180


#: A box with ``W > E`` wider than this is refused by :func:`check_bbox` as W and E given the wrong way
#: round, not read as a box across the antimeridian: ``37.7,-122.4,37.8,-122.5`` (San Francisco with W
#: and E swapped) would otherwise be the whole Earth except San Francisco.
MAX_WRAPPED_WIDTH_DEG = 180.0


def lon_width_deg(west_deg: float, east_deg: float) -> float:
    """Degrees of longitude from ``west`` eastward to ``east`` (across the antimeridian when ``west > east``)."""
    return east_deg - west_deg if west_deg <= east_deg else east_deg - west_deg + 360.0


def split_at_antimeridian(west_deg: float, east_deg: float) -> list[tuple[float, float]]:
    """``[(west, east)]`` for an arc not across 180; else its parts east of 180 E and west of 180 W.

    A part of no width (a box ending on the antimeridian, ``east = -180`` or ``west = 180``) is left out,
    so every part has ``west < east`` (what Overpass and Mapillary take).
    """
    if west_deg <= east_deg:
        return [(west_deg, east_deg)]
    return [(w, e) for w, e in ((west_deg, 180.0), (-180.0, east_deg)) if w < e]


def bbox_centre(bbox: tuple[float, float, float, float]) -> tuple[float, float]:
    """``(lat, lon)`` of the centre of a ``(south, west, north, east)`` box, along the arc for one across the
    antimeridian, and off the poles (a frame's origin cannot lie on one)."""
    south, west, north, east = bbox
    lon = west + lon_width_deg(west, east) / 2
    return float(np.clip((south + north) / 2, -89.9999, 89.9999)), (lon + 180.0) % 360.0 - 180.0


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    """``"S,W,N,E"`` degrees (``"37.79,-122.41,37.80,-122.40"``) -> the box :func:`check_bbox` returns.

    ``W > E`` is a box across the antimeridian: ``"-17,178,-16,-179"``.
    """
    from afford._errors import InputError

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"bbox {text!r} is not four numbers S,W,N,E") from None
    if len(values) != 4:
        raise InputError(f"bbox {text!r} has {len(values)} numbers, expected four: S,W,N,E")
    return check_bbox((values[0], values[1], values[2], values[3]))


def check_bbox(bbox: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Check a box given as ``(south, west, north, east)`` degrees and return it as floats.

    ``west > east`` is a box across the antimeridian, as in GeoJSON (RFC 7946, 5.2): ``(-17, 178, -16, -179)``
    holds 178 E to 179 W. Such a box wider than :data:`MAX_WRAPPED_WIDTH_DEG` is refused, as W and E
    most likely swapped.

    Raises
    ------
    InputError
        A value not finite or out of range, ``south >= north``, ``west == east``, or a swapped-looking box.
    """
    from afford._errors import InputError

    south, west, north, east = (float(v) for v in bbox)
    if not all(math.isfinite(v) for v in (south, west, north, east)):
        raise InputError(f"bbox {tuple(bbox)} has a non-finite value (order is S,W,N,E)")
    if not -90 <= south < north <= 90:
        raise InputError(f"bbox south {south} must be below north {north}, both in [-90, 90] (order is S,W,N,E)")
    if not (-180 <= west <= 180 and -180 <= east <= 180) or lon_width_deg(west, east) == 0:  # 180 to -180 too
        raise InputError(f"bbox west {west} and east {east} must be different meridians, both in [-180, 180] "
                         "(order is S,W,N,E)")
    if west > east and lon_width_deg(west, east) > MAX_WRAPPED_WIDTH_DEG:
        raise InputError(f"bbox west {west} lies east of east {east}: that is a box across the antimeridian "
                         f"{lon_width_deg(west, east):.1f} degrees wide; were W and E swapped? (order is S,W,N,E)")
    return south, west, north, east


def in_bbox(lat_deg: ArrayLike, lon_deg: ArrayLike, bbox: tuple[float, float, float, float]) -> NDArray[np.bool_]:
    """Whether points lie in a box of :func:`bbox_around` (one with ``lon_min > lon_max`` crosses 180)."""
    lat = np.asarray(lat_deg, np.float64)
    lat0, lon0, lat1, lon1 = bbox
    return (lat >= lat0) & (lat <= lat1) & lon_within(lon_deg, lon0, lon1)


def lon_within(lon_deg: ArrayLike, west_deg: ArrayLike, east_deg: ArrayLike) -> NDArray[np.bool_]:
    """Whether longitudes lie on the arc from ``west`` eastward to ``east`` (``west > east``: across 180)."""
    x, w, e = np.asarray(lon_deg, np.float64), np.asarray(west_deg, np.float64), np.asarray(east_deg, np.float64)
    return np.where(w <= e, (x >= w) & (x <= e), (x >= w) | (x <= e))


def destination(lat: ArrayLike, lon: ArrayLike, bearing_deg: ArrayLike, distance_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Point reached from ``(lat, lon)`` along the geodesic at ``bearing_deg`` (true) for ``distance_m``.

    Returns ``(lat, lon)`` in degrees.
    """
    lon2, lat2, _ = _GEOD.fwd(lon, lat, bearing_deg, distance_m)
    return np.asarray(lat2, dtype=np.float64), np.asarray(lon2, dtype=np.float64)


def pairs_within_m(frame: LocalFrame, lat: ArrayLike, lon: ArrayLike, distance_m: float, *,
                   query_lat: ArrayLike | None = None, query_lon: ArrayLike | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs ``(q, t)`` of places at most ``distance_m`` apart on the ellipsoid.

    ``t`` indexes ``lat``/``lon``; ``q`` indexes ``query_lat``/``query_lon`` (default: ``lat``/``lon``
    again, giving both orders of every pair and each place with itself). Candidates are found in
    ``frame`` (any :class:`LocalFrame` holding both sets), within ``distance_m`` times its largest
    stretch over them (5 % across a continent), then measured geodesically, so a frame centred far
    away never loses a pair.
    """
    import shapely

    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    q_lat = lat if query_lat is None else np.asarray(query_lat, np.float64)
    q_lon = lon if query_lon is None else np.asarray(query_lon, np.float64)
    all_lat, all_lon = np.concatenate([lat, q_lat]), np.concatenate([lon, q_lon])
    x, y = frame.to_xy(all_lat, all_lon)
    _, stretch = frame.worst_scale_error(all_lat, all_lon, x)
    n = len(lat)
    tree = shapely.STRtree(shapely.points(np.column_stack([x[:n], y[:n]])))
    q, t = tree.query(shapely.points(np.column_stack([x[n:], y[n:]])), predicate="dwithin",
                      distance=distance_m * (1.0 + stretch) * (1 + 1e-9))
    if stretch > 1e-6:  # beyond rounding: keep the pairs truly within distance_m
        keep = geodesic_distance_m(q_lat[q], q_lon[q], lat[t], lon[t]) <= distance_m
        q, t = q[keep], t[keep]
    return q.astype(np.int64), t.astype(np.int64)


@dataclass(frozen=True)
class LocalFrame:
    """A transverse Mercator frame centred on ``(lat0_deg, lon0_deg)``; ``x`` east, ``y`` north, metres.

    Parameters
    ----------
    lat0_deg, lon0_deg
        Origin of the frame, normally the centre of the data.
    """

    lat0_deg: float
    lon0_deg: float
    _fwd: pyproj.Transformer = field(init=False, repr=False, compare=False)
    _inv: pyproj.Transformer = field(init=False, repr=False, compare=False)
    _proj: pyproj.Proj | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat0_deg < 90.0 and -180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"frame origin out of range: lat {self.lat0_deg}, lon {self.lon0_deg}")
        crs = pyproj.CRS.from_proj4(
            f"+proj=tmerc +lat_0={self.lat0_deg:.9f} +lon_0={self.lon0_deg:.9f} "
            "+k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        )
        object.__setattr__(self, "_fwd", pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True))
        object.__setattr__(self, "_inv", pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True))

    @classmethod
    def around(cls, lat_deg: ArrayLike, lon_deg: ArrayLike) -> LocalFrame:
        """A frame centred on the middle of the bounding box of the given points.

        The box is the narrower one in longitude: points on both sides of the antimeridian
        (179.9 E and 179.9 W) are centred on 180, not on 0 (half the globe away, where the
        projection would mirror them).
        """
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        if lat.size == 0:
            raise ValueError("cannot centre a frame on no points")
        lon0 = (lon.min() + lon.max()) / 2
        east = np.mod(lon, 360.0)  # the same longitudes in [0, 360)
        if east.max() - east.min() < lon.max() - lon.min():
            lon0 = float(wrap_deg((east.min() + east.max()) / 2, decimals=None))
        # a frame's origin must lie off the poles: points around one (or at it) centre just beside it
        return cls(float(np.clip((lat.min() + lat.max()) / 2, -89.9999, 89.9999)), float(lon0))

    def to_xy(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Project WGS84 degrees to frame metres; returns ``(x, y)``."""
        x, y = self._fwd.transform(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
        return np.asarray(x, np.float64), np.asarray(y, np.float64)

    def to_latlon(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Unproject frame metres to WGS84 degrees; returns ``(lat, lon)``."""
        lon, lat = self._inv.transform(np.asarray(x_m, np.float64), np.asarray(y_m, np.float64))
        return np.asarray(lat, np.float64), np.asarray(lon, np.float64)

    def scale_factor(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> FloatArray:
        """Point scale of the frame: frame metres per true metre at each point (1 at the origin's meridian).

        The projection is conformal, so one number holds for every direction; it grows with the
        distance ``x`` from the central meridian, about ``1 + x**2 / (2 R**2)``: 1.0005 at 200 km,
        1.06 at 2,170 km. Distances read in the frame are that much too long there (from pyproj's
        ``Proj.get_factors``).
        """
        if self._proj is None:
            object.__setattr__(self, "_proj", pyproj.Proj(self._fwd.target_crs))
        factors = self._proj.get_factors(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
        return np.asarray(factors.meridional_scale, np.float64)

    def worst_scale_error(self, lat_deg: ArrayLike, lon_deg: ArrayLike, x_m: ArrayLike | None = None) -> tuple[int, float]:
        """``(index, scale factor - 1)`` of the position where the frame stretches distances most.

        The stretch grows with the distance from the central meridian, so only the 8 positions with
        the largest ``|x|`` are asked (pyproj's factors cost about as much as labelling); ``x_m``
        saves projecting positions whose ``x`` is known. ``(-1, 0.0)`` for no positions.
        """
        lat, lon = np.asarray(lat_deg, np.float64).reshape(-1), np.asarray(lon_deg, np.float64).reshape(-1)
        if len(lat) == 0:
            return -1, 0.0
        x = self.to_xy(lat, lon)[0] if x_m is None else np.asarray(x_m, np.float64).reshape(-1)
        far = np.argpartition(-np.abs(x), min(8, len(x)) - 1)[:8]
        err = np.abs(self.scale_factor(lat[far], lon[far]) - 1)
        worst = int(np.argmax(err))
        return int(far[worst]), float(err[worst])

    def convergence_deg(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Grid bearing of true north at frame points (the meridian convergence), degrees.

        A true bearing ``b`` points along grid bearing ``b + convergence_deg``.
        Computed from the projection itself (a 1e-5 deg step north), so it is
        exact for this frame and needs no series formula.
        """
        lat, lon = self.to_latlon(x_m, y_m)
        return self.convergence_at_deg(lat, lon, x_m, y_m)

    def convergence_at_deg(self, lat_deg: ArrayLike, lon_deg: ArrayLike, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """:meth:`convergence_deg` for points whose ``(lat, lon)`` and ``(x, y)`` are both known (one transform less)."""
        lat = np.asarray(lat_deg, np.float64)
        step = np.where(lat > 89.0, -1e-5, 1e-5)  # south near the North Pole: a step north would pass 90
        x1, y1 = self.to_xy(lat + step, lon_deg)
        sign = np.sign(step)
        return np.degrees(np.arctan2(sign * (x1 - np.asarray(x_m, np.float64)), sign * (y1 - np.asarray(y_m, np.float64))))

    def true_to_grid_deg(self, bearing_deg: ArrayLike, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Convert true bearings at frame points to grid bearings."""
        return np.asarray(bearing_deg, np.float64) + self.convergence_deg(x_m, y_m)

    def grid_to_true_deg(self, bearing_deg: ArrayLike, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Convert grid bearings at frame points to true bearings."""
        return np.asarray(bearing_deg, np.float64) - self.convergence_deg(x_m, y_m)
