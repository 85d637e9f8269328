"""Angles wrap the way the label definitions say, and the local frame keeps true north."""

from __future__ import annotations

import numpy as np
import pytest

from afford.geo import (
    LocalFrame,
    angle_between_deg,
    axis_between_deg,
    destination,
    geodesic_bearing_deg,
    grid_bearing_deg,
    wrap_deg,
)


def test_wrap_rounds_then_wraps_to_half_open_interval():
    np.testing.assert_array_equal(wrap_deg([180, -180, 540, -0.001, 179.996, -179.996, 360.004]),
                                  [180, 180, 180, 0, 180, 180, 0])
    assert wrap_deg(-179.99) == -179.99


def test_angle_and_axis_differences():
    assert angle_between_deg(350, 10) == 20
    assert angle_between_deg(0, 180) == 180
    assert axis_between_deg(10, 190) == 0
    assert axis_between_deg(0, 100) == 80


def test_frame_converts_true_bearings_far_from_the_centre():
    frame = LocalFrame(60.0, 5.95)
    # 150 km east of the frame centre at 60 N the grid is ~2.3 deg off true north.
    lat, lon = destination(60.0, 5.95, 90.0, 150_000.0)
    lat2, lon2 = destination(lat, lon, 30.0, 50.0)  # 50 m at true bearing 30
    x, y = frame.to_xy([lat, lat2], [lon, lon2])
    grid = grid_bearing_deg(x[1] - x[0], y[1] - y[0])
    conv = frame.convergence_deg(x[0], y[0])
    assert abs(conv) > 2.0
    assert frame.grid_to_true_deg(grid, x[0], y[0]) == pytest.approx(30.0, abs=0.01)
    assert geodesic_bearing_deg(lat, lon, lat2, lon2) == pytest.approx(30.0, abs=1e-6)


def test_frame_round_trip():
    frame = LocalFrame.around([37.79, 37.80], [-122.41, -122.40])
    x, y = frame.to_xy(37.795, -122.405)
    assert abs(x) < 1 and abs(y) < 1
    lat, lon = frame.to_latlon(x + 100.0, y)
    assert lat == pytest.approx(37.795, abs=1e-4) and lon > -122.405


def test_frame_rejects_bad_origin():
    with pytest.raises(ValueError):
        LocalFrame(95.0, 0.0)


def test_wrap_without_rounding_stays_in_half_open_interval():
    # 180 - mod(180 - a, 360) is -180 when the mod rounds up to 360 (a a hair above 180)
    above = np.nextafter(180.0, 360.0)
    assert wrap_deg(above, decimals=None) == 180.0
    assert wrap_deg(-180.0, decimals=None) == 180.0 and wrap_deg(180.0, decimals=None) == 180.0
    out = wrap_deg(np.array([above, 540.0 + 1e-13, -180.0 - 1e-13, 90.5]), decimals=None)
    assert ((out > -180.0) & (out <= 180.0)).all() and out[3] == 90.5


def test_bearings_stay_below_360():
    # a grid vector a hair west of grid north: mod(-tiny, 360) rounds to 360.0
    x = np.array([300.0])
    dx = np.nextafter(x, 0.0) - x  # one ulp west, as the x of two nodes on one meridian can differ
    b = grid_bearing_deg(np.r_[dx, -1e-17, 0.0, -1.0], np.r_[100.0, 1.0, 1.0, 0.0])
    assert ((b >= 0.0) & (b < 360.0)).all()
    np.testing.assert_array_equal(b[1:], [0.0, 0.0, 270.0])  # b[0] is the largest float below 360
    g = geodesic_bearing_deg(60.0, 5.95, 60.001, np.nextafter(5.95, 0.0))
    assert 0.0 <= g < 360.0


def test_frame_around_points_across_the_antimeridian():
    # Taveuni, Fiji: the bounding box in plain longitudes would centre the frame on 0 E, half the globe away
    frame = LocalFrame.around([-16.80, -16.70], [179.95, -179.95])
    assert abs(frame.lon0_deg) == pytest.approx(180.0)
    x, y = frame.to_xy([-16.75, -16.75], [179.95, -179.95])
    assert x[0] < 0 < x[1]  # west stays west
    np.testing.assert_allclose(np.abs(x), 5331.3, atol=1.0)
    np.testing.assert_allclose(y, 0.0, atol=1.0)
    assert LocalFrame.around([10.0, 11.0], [-170.0, 170.0]).lon0_deg == pytest.approx(180.0)
    assert LocalFrame.around([10.0, 11.0], [-10.0, 20.0]).lon0_deg == pytest.approx(5.0)  # ordinary data unchanged
