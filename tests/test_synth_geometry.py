"""The rendered camera against the labeller: one east-west road, in a frame whose grid is off true north.

The labeller and the renderer share the network's frame; here it is centred 55 km west of the road
(grid north ~0.87 deg off true north at the road), so a view rendered at a true yaw shows the road
exactly where the label's heading angle says, at the column a 100 deg pinhole predicts, only if
the renderer turns true yaws into grid yaws as the labeller does. Skipped without EGL.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afford.geo import LocalFrame
from afford.label import label_views
from afford.osm import RoadNetwork
from afford.synth import SynthSource
from afford.synth.scene import KERB_M
from osm_fixtures import OsmBuilder

W = 400  # px, square; 100 deg HFOV
F = (W / 2) / math.tan(math.radians(50.0))


@pytest.fixture(scope="module")
def east_road(tmp_path_factory):
    from afford.synth.render import RendererUnavailableError, create_context

    try:
        create_context().release()
    except RendererUnavailableError as exc:
        pytest.skip(f"no EGL OpenGL context on this machine: {exc}")
    b = OsmBuilder()
    b.node("w", -600, 0), b.node("e", 600, 0)  # along the geodesic leaving 60 N, 5.95 E due east
    b.way(1, ["w", "e"], highway="primary", lanes="2")
    path = b.write(tmp_path_factory.mktemp("synth_geometry") / "east.osm")
    net = RoadNetwork.from_file(path, frame=LocalFrame(60.0, 4.95))
    src = SynthSource(net, n_panos=8, seed=0, weather=("clear",), gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0,
                      lateral_jitter_m=0.0, frontage=False, furniture=False, traffic_density=0.0, junction_fraction=0.0,
                      size=(512, 256))  # fmt: skip
    yield net, src
    src.close()


def _road_edges(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lines ``column = a * row + b`` (pixel centres) fitted to the left and right edges of the asphalt below the horizon."""
    c = img.astype(np.int64)
    mask = (c.max(axis=2) < 125) & (c.max(axis=2) - c.min(axis=2) < 25)
    h, w = mask.shape
    rows, left, right = [], [], []
    for y in range(h // 2 + 8, h // 2 + 60):
        cols = np.flatnonzero(mask[y])
        if not len(cols):
            continue
        # runs of asphalt a lane line apart (<= 4 px) are one carriageway; sidewalk joints are dark too but far apart
        run = max(np.split(cols, np.flatnonzero(np.diff(cols) > 5) + 1), key=len)
        if len(run) > 4 and run[0] > 0 and run[-1] < w - 1:
            rows.append(y + 0.5)
            left.append(run[0])
            right.append(run[-1] + 1.0)
    assert len(rows) > 30, "the road edges are not visible"
    return np.polyfit(rows, left, 1), np.polyfit(rows, right, 1)


def test_a_view_shows_the_road_where_its_label_says(east_road):
    net, src = east_road
    p = src.poses
    i = int(np.flatnonzero((np.abs(p.x_m - p.x_m.mean()) < 300.0) & ~p.backward)[0])
    conv = float(net.frame.convergence_deg(p.x_m[i], p.y_m[i]))
    assert abs(conv) > 0.8 and p.true_heading_deg[i] == pytest.approx(90.0, abs=0.01)  # eastbound, grid 89.1
    yaws = [90.0, 120.0, 60.0]  # east, then turned 30 deg right and left of the road
    views = src.render_views(i, yaws, size=(W, W))
    assert views.shape == (3, W, W, 3)
    labels = label_views(net, {"view_id": ["e", "r", "l"], "lat": [p.lat[i]] * 3, "lon": [p.lon[i]] * 3, "heading_deg": yaws})
    np.testing.assert_array_equal(labels["heading_angle_deg"], [0.0, 30.0, -30.0])
    assert (labels["num_lanes"] == 1).all()
    for view, ha in zip(views, labels["heading_angle_deg"], strict=True):
        (a1, b1), (a2, b2) = _road_edges(view)
        row = (b2 - b1) / (a1 - a2)
        col = a1 * row + b1
        # the road runs ha degrees left of the optical axis: its vanishing point, on the horizon
        assert col == pytest.approx(W / 2 - F * math.tan(math.radians(ha)), abs=1.0), ha
        assert row == pytest.approx(W / 2, abs=1.0), ha
    # looking along the road, the camera stands in its lane: the kerbs are outer_l + v left and outer_r - v right of it
    # (an edge is the kerb's foot, or its top where the kerb face is in shade and as dark as asphalt)
    (a1, _), (a2, _) = _road_edges(views[0])
    e, v, cam = int(p.edge[i]), float(p.offset_v_m[i]), src.config.camera_height_m
    assert v == pytest.approx(1.5) and labels["offset_m"][0] == pytest.approx(1.5, abs=0.01)
    for slope, across in ((-a1, src.layout.outer_l[e] + v), (a2, src.layout.outer_r[e] - v)):
        assert across / cam - 0.01 < slope < across / (cam - KERB_M) + 0.01
