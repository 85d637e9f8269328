"""Reading road attributes from OSM tags: one-way, vertical level, lanes, bike lanes.

Each function takes one way's tag dict and returns a plain value, so the rules
can be read (and tested) one by one. ``RoadNetwork`` applies them per way.
"""

from __future__ import annotations

from collections.abc import Mapping

#: oneway values that mean "legal only along the way's node order" / "only against it".
ONEWAY_FORWARD = frozenset({"yes", "true", "1"})
ONEWAY_REVERSE = frozenset({"-1", "reverse"})
ONEWAY_NO = frozenset({"no", "false", "0"})
#: time-dependent oneway values: legal both ways over a day, so two-way (also on motorways).
ONEWAY_TIMED = frozenset({"reversible", "alternating"})
#: junction values that imply one-way traffic (OSM: roundabouts and circular junctions).
ONEWAY_JUNCTIONS = frozenset({"roundabout", "circular"})
#: highway classes that imply one-way traffic.
ONEWAY_HIGHWAYS = frozenset({"motorway"})
#: cycleway values that count as a bike lane on the road.
BIKE_LANE_VALUES = frozenset({
    "lane", "opposite_lane", "track", "opposite_track", "share_busway", "opposite_share_busway",
    "shared_busway",  # a common misspelling of share_busway, kept
})
BIKE_LANE_KEYS = ("cycleway", "cycleway:both", "cycleway:left", "cycleway:right")

#: Lane-count codes for "unknown", with the reason each stands for.
LANES_UNTAGGED = -1
LANES_UNPARSABLE = -2
LANES_ZERO = -3
LANES_REASON = {LANES_UNTAGGED: "untagged", LANES_UNPARSABLE: "unparsable", LANES_ZERO: "zero"}


#: oneway keys for cars, most specific first: the first one with a known value decides (OSM wiki
#: "Key:oneway": ``oneway:motor_vehicle`` and ``oneway:vehicle`` refine ``oneway`` by transport mode).
ONEWAY_KEYS = ("oneway:motor_vehicle", "oneway:vehicle", "oneway")


def oneway(tags: Mapping[str, str]) -> int:
    """Legal direction for a car: +1 along the node order only, -1 against it only, 0 both ways.

    The most specific of ``oneway:motor_vehicle``, ``oneway:vehicle`` and ``oneway`` with a known value
    decides (a road tagged ``oneway:motor_vehicle=yes`` is one-way for cars however ``oneway`` reads;
    ``oneway:bicycle`` and ``oneway:psv`` are other vehicles' and ignored). ``yes|true|1`` is +1 and
    ``-1`` (or ``reverse``) is -1; ``junction=roundabout`` and ``highway=motorway`` imply +1 unless an
    explicit ``no`` overrides them. Time-dependent values (``reversible``, ``alternating``) count as
    two-way, also where the road would imply one-way (reversible express lanes are mostly motorways).
    """
    for key in ONEWAY_KEYS:
        value = tags.get(key, "").strip().lower()
        if value in ONEWAY_FORWARD:
            return 1
        if value in ONEWAY_REVERSE:
            return -1
        if value in ONEWAY_NO or value in ONEWAY_TIMED:
            return 0
    if tags.get("junction", "") in ONEWAY_JUNCTIONS or tags.get("highway", "") in ONEWAY_HIGHWAYS:
        return 1
    return 0


def level(tags: Mapping[str, str]) -> int:
    """Vertical level: ``layer`` when tagged (unparsable: 0), else bridge 1, tunnel -1, else 0.

    Any ``bridge`` value but ``no`` counts as a bridge; any ``tunnel`` value but
    ``no`` and ``building_passage`` (a road at ground level under a building)
    counts as a tunnel.
    """
    if "layer" in tags:
        try:
            return int(tags["layer"].strip())
        except ValueError:
            return 0
    if tags.get("bridge", "no") != "no":
        return 1
    if tags.get("tunnel", "no") not in ("no", "building_passage"):
        return -1
    return 0


def parse_lanes(value: str | None) -> int:
    """A lane count as an int, or a negative code: untagged, unparsable (``2;3``, ``two``), zero."""
    if value is None:
        return LANES_UNTAGGED
    text = value.strip()
    if not (text.isascii() and text.isdigit()):  # str.isdigit() also takes '²', which int() refuses
        return LANES_UNPARSABLE
    n = int(text)
    return n if n > 0 else LANES_ZERO


def lanes_by_direction(tags: Mapping[str, str], oneway_dir: int) -> tuple[int, int]:
    """Lanes ``(forward, backward)`` along / against the node order (uncapped, or a negative code).

    One-way roads: ``lanes:forward`` (``oneway=-1``: ``lanes:backward``) in the
    legal direction where tagged, else ``lanes`` minus the other direction's
    tagged lanes (a contraflow bus lane, counted in ``lanes``) and minus
    ``lanes:both_ways``; the other direction has no lanes (code ``LANES_ZERO``,
    never used because travel there is illegal). Two-way roads: ``lanes:forward`` / ``lanes:backward``;
    with only one of them, the other is ``lanes`` minus it and minus
    ``lanes:both_ways`` (a centre turn lane, OSM's ``lanes = forward + backward
    + both_ways``); with neither, half of ``lanes - lanes:both_ways``, at least 1.
    """
    total = parse_lanes(tags.get("lanes"))
    if oneway_dir != 0:
        legal = parse_lanes(tags.get("lanes:forward" if oneway_dir > 0 else "lanes:backward"))
        if legal <= 0 and total > 0:  # lanes = forward + backward + both_ways on one-way roads too
            other = parse_lanes(tags.get("lanes:backward" if oneway_dir > 0 else "lanes:forward"))
            left = total - max(other, 0) - max(parse_lanes(tags.get("lanes:both_ways")), 0)
            legal = left if left > 0 else LANES_ZERO
        elif legal <= 0:
            legal = total
        return (legal, LANES_ZERO) if oneway_dir > 0 else (LANES_ZERO, legal)
    both_ways = parse_lanes(tags.get("lanes:both_ways"))
    if total > 0 and both_ways > 0:
        total = max(total - both_ways, 1)
    fwd_tag, bwd_tag = tags.get("lanes:forward"), tags.get("lanes:backward")
    if fwd_tag is None and bwd_tag is None:
        if total < 0:
            return total, total
        half = max(total // 2, 1)
        return half, half
    fwd, bwd = parse_lanes(fwd_tag), parse_lanes(bwd_tag)

    def rest(known: int) -> int:
        if known == LANES_ZERO:  # a tagged 0: unknown for its direction, the rest is the other's
            known = 0
        elif known < 0:
            return known if known != LANES_UNTAGGED else total
        if total < 0:
            return total
        remaining = total - known
        return remaining if remaining > 0 else LANES_ZERO

    if fwd_tag is None:
        fwd = rest(bwd)
    if bwd_tag is None:
        bwd = rest(fwd)
    return fwd, bwd


def width_m(tags: Mapping[str, str], *, lane_width_m: float, default_width_m: float) -> float:
    """Carriageway width: total ``lanes`` (uncapped) times ``lane_width_m``, else ``default_width_m``."""
    total = parse_lanes(tags.get("lanes"))
    return total * lane_width_m if total > 0 else default_width_m


def bike_lane(tags: Mapping[str, str]) -> bool:
    """True if any of ``cycleway``, ``cycleway:both|left|right`` is a lane, track or shared busway."""
    return any(tags.get(k, "").strip().lower() in BIKE_LANE_VALUES for k in BIKE_LANE_KEYS)
