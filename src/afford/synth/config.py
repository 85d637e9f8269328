"""The renderer's one config: what the world looks like, where the camera stands, how noisy the GPS is.

Written next to every output (``dataset.json`` via :meth:`SynthSource.describe`, the contact sheet's
``.json``) and checked on reload with :meth:`SynthConfig.from_dict`, which refuses unknown keys.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from afford._errors import InputError

WEATHERS: tuple[str, ...] = ("clear", "overcast", "fog", "dusk")
MARKINGS: tuple[str, ...] = ("us", "eu", "fi")
RENDERER_VERSION = 6  # bump when the same config would give different pixels (5: headings near bends; 6: roads closed to cars are not drawn as drivable)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that decides a synthetic panorama, its pose and its GPS error.

    Attributes
    ----------
    n_panos
        Number of panoramas (poses) the source yields.
    seed
        Seed of the scene (facades, trees, parked cars) and of the poses; equal seeds give equal pixels.
    markings
        ``"eu"`` (white centre lines), ``"us"`` (double yellow centre lines on two-way roads,
        yellow left edge on one-way roads) or ``"fi"`` (Finland's: EU lines, but the centre line
        between the two directions is yellow, dashed on 1+1 roads; white lane dividers and edges).
    gps_sigma_m
        Standard deviation of the GPS position error **per axis** (east and north independently),
        metres; the radial RMS error is ``sqrt(2)`` times this. Labels are computed at the noisy
        position, the image at the true one.
    gps_sigma_deg
        Standard deviation of the heading error, degrees.
    weather
        Weathers drawn uniformly per pose, from ``clear``, ``overcast``, ``fog``, ``dusk``.
    pano_size
        ``(width, height)`` of equirectangular panoramas, pixels, ``width == 2 * height``.
    camera_height_m
        Camera above the road surface, metres (a Street View car's is about 2.5).
    heading_jitter_deg
        Standard deviation of the car's heading about its lane direction, degrees (true pose).
    lateral_jitter_m
        Standard deviation of the car's position across its lane about the lane centre, metres
        (clipped to +-0.6 m so the car stays in its lane).
    junction_fraction
        Share of poses placed 3 to 35 m before a junction's box, where the road's own surface ends (the rest
        uniformly along the roads).
    lane_width_m, default_width_m
        Lane width, and carriageway width where ``lanes`` is untagged (the labeller's values).
    bike_lane_width_m, parking_width_m
        Width of a painted bike lane and of a parking bay, metres.
    frontage
        Generate plausible buildings along roads where the map has none.
    furniture
        Street trees, lamp posts and parked cars.
    traffic_density
        Probability that a lane slot (one every 12 m) near the camera holds a moving car.
    draw_distance_m
        Geometry farther than this from the camera is not drawn (fog hides the edge).
    detail_distance_m
        Small objects (kerbs, trees, poles, parked cars) farther than this are not drawn.
    tile_size_m
        Side of the square scene tiles, metres.
    """

    n_panos: int = 1500
    seed: int = 0
    markings: str = "eu"
    gps_sigma_m: float = 1.5
    gps_sigma_deg: float = 1.0
    weather: tuple[str, ...] = WEATHERS
    pano_size: tuple[int, int] = (1024, 512)
    camera_height_m: float = 2.5
    heading_jitter_deg: float = 2.0
    lateral_jitter_m: float = 0.25
    junction_fraction: float = 0.35
    bike_lane_fraction: float = 0.0
    lane_width_m: float = 3.0
    default_width_m: float = 6.0
    bike_lane_width_m: float = 1.6
    parking_width_m: float = 2.2
    frontage: bool = True
    furniture: bool = True
    traffic_density: float = 0.3
    draw_distance_m: float = 320.0
    detail_distance_m: float = 110.0
    tile_size_m: float = 100.0

    def __post_init__(self) -> None:
        problems: list[str] = []
        if isinstance(self.weather, str):
            object.__setattr__(self, "weather", tuple(w.strip() for w in self.weather.split(",") if w.strip()))
        if isinstance(self.weather, list | tuple):
            object.__setattr__(self, "weather", tuple(self.weather))
        if isinstance(self.pano_size, list | tuple) and all(_is_int(v) for v in self.pano_size):
            object.__setattr__(self, "pano_size", tuple(int(v) for v in self.pano_size))
        for name in ("n_panos", "seed"):  # numpy seeds must be non-negative integers
            value = getattr(self, name)
            if not _is_int(value) or value < 0:
                problems.append(f"{name} must be a non-negative integer, got {value!r}")
            else:
                object.__setattr__(self, name, int(value))  # plain int: to_dict goes to JSON
        if self.markings not in MARKINGS:
            problems.append(f"markings must be one of {', '.join(MARKINGS)}, got {self.markings!r}")
        if not isinstance(self.weather, tuple) or not self.weather or any(w not in WEATHERS for w in self.weather):
            shown = ",".join(map(str, self.weather)) if isinstance(self.weather, tuple) else self.weather
            problems.append(f"weather must be a non-empty subset of {', '.join(WEATHERS)}, got {shown!r}")
        size = self.pano_size
        if not (isinstance(size, tuple) and len(size) == 2 and all(_is_int(v) for v in size)
                and size[0] == 2 * size[1] and 16 <= size[1] <= 8192):  # fmt: skip
            problems.append(f"pano_size must be (2 h, h) with 16 <= h <= 8192, got {size!r}")
        for name in ("gps_sigma_m", "gps_sigma_deg", "heading_jitter_deg", "lateral_jitter_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                problems.append(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("camera_height_m", "lane_width_m", "default_width_m", "bike_lane_width_m",
                     "parking_width_m", "draw_distance_m", "detail_distance_m", "tile_size_m"):  # fmt: skip
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                problems.append(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("junction_fraction", "bike_lane_fraction", "traffic_density"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                problems.append(f"{name} must be in [0, 1], got {value!r}")
        for name in ("frontage", "furniture"):
            value = getattr(self, name)
            if isinstance(value, bool | np.bool_):
                object.__setattr__(self, name, bool(value))  # plain bool: to_dict goes to JSON
            else:
                problems.append(f"{name} must be true or false, got {value!r}")
        if problems:
            raise InputError("bad synth config: " + "; ".join(problems))
        # float fields as floats: gps_sigma_m=0 and the spec's gps=0 are one config, and one panorama id
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("float", float) and isinstance(value, int | float | np.floating | np.integer):
                object.__setattr__(self, f.name, float(value))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able form, with the renderer version."""
        d = asdict(self)
        d["weather"] = list(self.weather)
        d["pano_size"] = list(self.pano_size)
        d["renderer_version"] = RENDERER_VERSION
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SynthConfig:
        """Inverse of :meth:`to_dict`; unknown keys or another renderer version raise :class:`InputError`."""
        d = dict(d)
        version = d.pop("renderer_version", RENDERER_VERSION)
        if version != RENDERER_VERSION:
            raise InputError(f"synth config is for renderer version {version}, this is version {RENDERER_VERSION}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown synth config keys {unknown}; known: {sorted(known)}")
        if "weather" in d:
            d["weather"] = tuple(d["weather"])
        if "pano_size" in d:
            d["pano_size"] = tuple(d["pano_size"])
        return cls(**d)


def _is_int(value: Any) -> bool:
    """An integer (numpy's too), not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)
