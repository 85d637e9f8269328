"""Renders on llvmpipe (or a GPU): shapes, determinism, the pinhole geometry, panorama vs direct views.

Skipped, with the reason, only where no EGL OpenGL context can be created.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afford._errors import InputError
from afford.imagery.crop import CropConfig, crop_view
from afford.osm import RoadNetwork
from afford.synth import SynthSource
from osm_fixtures import OsmBuilder

F128 = 64.0 / math.tan(math.radians(50.0))  # focal length, px, of a 128 px view with 100 deg HFOV


@pytest.fixture(scope="module")
def egl():
    from afford.synth.render import RendererUnavailableError, create_context

    try:
        ctx = create_context()
    except RendererUnavailableError as exc:
        pytest.skip(f"no EGL OpenGL context on this machine: {exc}")
    ctx.release()


@pytest.fixture(scope="module")
def road(tmp_path_factory) -> RoadNetwork:
    """A straight two-way road due true north, 1.2 km, 2 lanes (6 m), at 60 N."""
    b = OsmBuilder()
    b.node("s", 0, -600), b.node("n", 0, 600)
    b.way(1, ["s", "n"], highway="primary", lanes="2")
    return RoadNetwork.from_file(b.write(tmp_path_factory.mktemp("synth_render") / "road.osm"))


@pytest.fixture(scope="module")
def bare(egl, road):
    """Clear weather, no buildings, trees, parked or moving cars; exact poses in mid-block."""
    src = SynthSource(road, n_panos=8, seed=0, weather=("clear",), gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0,
                      lateral_jitter_m=0.0, frontage=False, furniture=False, traffic_density=0.0, junction_fraction=0.0,
                      size=(512, 256))  # fmt: skip
    yield src
    src.close()


def _mid_pose(src: SynthSource) -> int:
    """A pose at least 150 m from either road end."""
    north = src.poses.y_m
    return int(np.flatnonzero(np.abs(north) < 400.0)[0])


def _asphalt(img: np.ndarray) -> np.ndarray:
    c = img.astype(np.int64)
    return (c.max(axis=2) < 125) & (c.max(axis=2) - c.min(axis=2) < 25)


def _vanishing_point(img: np.ndarray) -> tuple[float, float]:
    """Intersection of straight lines fitted to the outer edges of the asphalt below the horizon."""
    h, w = img.shape[:2]
    mask = _asphalt(img)
    ys, left, right = [], [], []
    for y in range(h // 2 + 5, h // 2 + 40):
        cols = np.flatnonzero(mask[y])
        if len(cols) > 4 and cols[0] > 0 and cols[-1] < w - 1:
            ys.append(y)
            left.append(cols[0])
            right.append(cols[-1])
    assert len(ys) > 15, "the road edges are not visible"
    a1, b1 = np.polyfit(ys, left, 1)
    a2, b2 = np.polyfit(ys, right, 1)
    y = (b2 - b1) / (a1 - a2)
    return float(a1 * y + b1 + 0.5), float(y + 0.5)  # pixel centres at i + 0.5


def test_views_shape_dtype_not_blank_deterministic(bare, road):
    i = _mid_pose(bare)
    pano = bare.panorama(i)
    views = bare.render_views(pano, [pano.heading_deg, pano.heading_deg + 90.0, pano.heading_deg + 180.0], size=(96, 64))
    assert views.shape == (3, 64, 96, 3) and views.dtype == np.uint8
    assert views.std() > 10 and (views.reshape(3, -1).std(axis=1) > 10).all()
    np.testing.assert_array_equal(views, bare.render_views(i, [pano.heading_deg, pano.heading_deg + 90.0, pano.heading_deg + 180.0], size=(96, 64)))
    with SynthSource(road, n_panos=8, seed=0, weather=("clear",), gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0,
                     lateral_jitter_m=0.0, frontage=False, furniture=False, traffic_density=0.0, junction_fraction=0.0,
                     size=(512, 256)) as twin:  # fmt: skip
        np.testing.assert_array_equal(views[:1], twin.render_views(twin.panorama(i), [pano.heading_deg], size=(96, 64)))
    with pytest.raises(InputError, match="fov_deg must be in"):
        bare.render_views(i, [0.0], fov_deg=180.0)


def test_bad_view_sizes_and_yaws_are_input_errors(bare):
    # A bare int or a 3-tuple raised TypeError/ValueError from unpacking; a NaN yaw rendered a meaningless image.
    for size in (227, (227, 227, 3), (0, 10), (16.5, 16)):
        with pytest.raises(InputError, match="view size must be two integers in 1..8192"):
            bare.render_views(0, [0.0], size=size)
    with pytest.raises(InputError, match="view yaws must be finite"):
        bare.render_views(0, [0.0, float("nan")], size=(16, 16))
    assert bare.render_views(0, [0.0], size=(np.int64(17), 9)).shape == (1, 9, 17, 3)  # odd sizes, numpy ints


def test_full_scene_is_deterministic_and_seed_dependent(egl, road):
    kw = dict(n_panos=3, weather=("dusk", "fog"), size=(64, 32))
    with SynthSource(road, seed=1, **kw) as a, SynthSource(road, seed=1, **kw) as b, SynthSource(road, seed=2, **kw) as c:
        va, vb = a.render_views(0, [a.poses.heading_deg[0]], size=(80, 80)), b.render_views(0, [b.poses.heading_deg[0]], size=(80, 80))
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(a.panorama(1).load_image(), b.panorama(1).load_image())
        assert not np.array_equal(va, c.render_views(0, [c.poses.heading_deg[0]], size=(80, 80)))


def test_horizon_at_the_centre_row(bare):
    i = _mid_pose(bare)
    img = bare.render_views(i, [bare.poses.heading_deg[i]], size=(128, 128))[0].astype(np.int64)
    centre = img[:, 44:84]
    brightness = centre.mean(axis=(1, 2))
    sky, ground = centre[:61], centre[67:]
    assert (sky[..., 2] > sky[..., 0] + 40).mean() > 0.95 and sky.mean() > 120  # blue sky above
    assert _asphalt(ground.astype(np.uint8)).mean() > 0.8  # the road straight ahead below
    edge = int(np.argmin(np.diff(brightness)))  # steepest fall, between rows edge and edge + 1
    assert abs((edge + 1) - 64) <= 1


def test_vanishing_point_follows_the_heading(bare):
    i = _mid_pose(bare)
    h = bare.poses.heading_deg[i]  # along the road, north or south
    ahead = bare.render_views(i, [h], size=(128, 128))[0]
    x, y = _vanishing_point(ahead)
    assert abs(x - 64.0) < 1.5 and abs(y - 64.0) < 1.5
    # turning the camera 10 deg clockwise moves the road's vanishing point left by f tan(10 deg)
    turned = bare.render_views(i, [h + 10.0], size=(128, 128))[0]
    x2, _ = _vanishing_point(turned)
    assert x2 == pytest.approx(64.0 - F128 * math.tan(math.radians(10.0)), abs=1.5)


def test_panorama_crops_match_direct_views(egl, road):
    """A crop of the panorama at yaw y (in the noisy frame) shows what render_views(y) shows."""
    with SynthSource(road, n_panos=4, seed=3, weather=("clear",), gps_sigma_m=0.0, gps_sigma_deg=6.0,
                     size=(1024, 512)) as src:  # fmt: skip
        pano = src.panorama(0)
        image = pano.load_image()
        assert image.shape == (512, 1024, 3) and image.dtype == np.uint8
        assert abs(pano.extra["true_heading_deg"] - pano.heading_deg) > 1.0  # a real heading error to honour
        cfg = CropConfig(size_px=(96, 96), fov_deg=100.0)
        errors = {}
        for offset in (0.0, 75.0, 180.0, -110.0):
            yaw = pano.heading_deg + offset
            crop = crop_view(image, yaw, heading_deg=pano.heading_deg, config=cfg).astype(float)
            errors[offset] = [np.abs(crop - src.render_views(pano, [yaw + d], size=(96, 96))[0]).mean() for d in (0.0, 6.0)]
        for offset, (same, shifted) in errors.items():
            assert same < 9.0, (offset, same)
            assert shifted > same + 4.0, (offset, same, shifted)  # a 6 deg slip is visible: the test can fail


def test_renders_from_a_worker_thread_match(bare):
    from concurrent.futures import ThreadPoolExecutor

    i = _mid_pose(bare)
    here = bare.render_views(i, [10.0, 200.0], size=(48, 48))
    with ThreadPoolExecutor(2) as pool:
        there = list(pool.map(lambda _: bare.render_views(i, [10.0, 200.0], size=(48, 48)), range(2)))
    for views in there:
        np.testing.assert_array_equal(here, views)


def test_a_renderer_made_in_one_thread_renders_in_another_while_the_first_lives(egl, road):
    # EGL leaves a new context current in the thread that made it; another thread could then not make
    # it current (EGL_BAD_ACCESS, ignored by glcontext) and failed with "cannot create renderbuffer"
    # (the dataset builder's two workers first asking for a source's renderer at once).
    import threading
    from concurrent.futures import ThreadPoolExecutor

    src = SynthSource(road, n_panos=2, seed=0, weather=("clear",), frontage=False, furniture=False, traffic_density=0.0)
    made, done = threading.Event(), threading.Event()

    def make_and_wait():
        src.renderer  # noqa: B018  (created, and its context made current, in this thread)
        made.set()
        done.wait(60)

    keeper = threading.Thread(target=make_and_wait)
    keeper.start()
    try:
        assert made.wait(60)
        with ThreadPoolExecutor(1) as pool:
            views = pool.submit(src.render_views, 0, [0.0], size=(32, 32)).result()
        assert views.shape == (1, 32, 32, 3) and views.std() > 0
        assert src.render_views(0, [0.0], size=(32, 32)).shape == (1, 32, 32, 3)  # and in this thread
    finally:
        done.set()
        keeper.join()
        src.close()


def test_one_renderer_per_source_whichever_threads_ask_first(egl, road):
    from concurrent.futures import ThreadPoolExecutor

    src = SynthSource(road, n_panos=2, seed=0, weather=("clear",), frontage=False, furniture=False, traffic_density=0.0)
    try:
        with ThreadPoolExecutor(4) as pool:
            renderers = list(pool.map(lambda _: src.renderer, range(4)))
        assert all(r is renderers[0] for r in renderers)
    finally:
        src.close()


def test_a_closed_renderer_says_so_and_closing_twice_is_harmless(egl, road):
    # Both were unclear: a second close() and a render after close() raised from freed GL objects.
    src = SynthSource(road, n_panos=1, seed=0, weather=("clear",), frontage=False, furniture=False, traffic_density=0.0)
    renderer = src.renderer
    src.close()
    src.close()
    renderer.close()
    with pytest.raises(RuntimeError, match="this Renderer is closed"):
        renderer.render_views(0.0, 0.0, [0.0], src._lighting(0), src._traffic(0), size=(16, 16), fov_deg=100.0)
    assert src.render_views(0, [0.0], size=(16, 16)).shape == (1, 16, 16, 3)  # the source makes a new one
    src.close()


def _yellow_px(img: np.ndarray) -> int:
    """Pixels of yellow paint (red and green well above blue) in a view's lower half."""
    c = img[img.shape[0] // 2 + 4 :].astype(np.int64)
    return int(((c[..., 0] > 120) & (c[..., 1] > 90) & (c[..., 0] - c[..., 2] > 60)).sum())


def test_finnish_markings_paint_the_centre_line_yellow(egl, tmp_path):
    """fi: the line between the two directions is yellow; a one-way road looks as under eu."""
    b = OsmBuilder()
    b.node("s", 0, -600), b.node("n", 0, 600)
    b.way(1, ["s", "n"], highway="primary", lanes="2")  # 1 + 1
    b.node("s2", 2000, -600), b.node("n2", 2000, 600)
    b.way(2, ["s2", "n2"], highway="primary", lanes="2", oneway="yes")  # two lanes northbound
    net = RoadNetwork.from_file(b.write(tmp_path / "roads.osm"))
    kw = dict(n_panos=40, seed=0, weather=("clear",), gps_sigma_m=0.0, gps_sigma_deg=0.0, heading_jitter_deg=0.0,
              lateral_jitter_m=0.0, frontage=False, furniture=False, traffic_density=0.0, junction_fraction=0.0,
              size=(256, 128))  # fmt: skip
    views = {}
    for markings in ("eu", "fi"):
        with SynthSource(net, markings=markings, **kw) as src:
            mid = np.abs(src.poses.y_m) < 400.0
            for name, on_way in (("two_way", src.poses.x_m < 1000.0), ("one_way", src.poses.x_m > 1000.0)):
                i = int(np.flatnonzero(mid & on_way)[0])
                views[markings, name] = src.render_views(i, [src.poses.heading_deg[i]], size=(160, 160))[0]
    assert _yellow_px(views["eu", "two_way"]) == 0  # a white dashed centre line
    assert _yellow_px(views["fi", "two_way"]) > 10  # the same line, yellow
    np.testing.assert_array_equal(views["eu", "one_way"], views["fi", "one_way"])  # dividers and edges stay white


def test_a_map_150_km_from_its_frame_centre_renders_as_sharp_as_at_the_centre(egl, tmp_path):
    """float32 frame metres step 1.6 cm at 150 km: vertices stored that way wobbled, facades and sidewalks smeared.

    The frame 150 km due south on the map's meridian has the same grid north and scale 1 there, so the
    geometry is the same up to a shift, and so must be the pixels.
    """
    from afford.geo import LocalFrame
    from osm_fixtures import latlon

    b = OsmBuilder()
    b.node("s", 0, -300), b.node("j", 0, 0), b.node("n", 0, 300), b.node("e", 200, 0)
    b.way(1, ["s", "j", "n"], highway="primary", lanes="2")
    b.way(2, ["j", "e"], highway="residential")
    path = b.write(tmp_path / "far.osm")
    lat, lon = latlon(1.5, -40.0)
    views = {}
    for south_m in (0.0, 150_000.0):
        net = RoadNetwork.from_file(path, frame=LocalFrame(*latlon(0.0, -south_m)))
        with SynthSource(net, n_panos=1, seed=0, weather=("clear",), traffic_density=0.5) as src:
            x, y = (float(v) for v in net.frame.to_xy(lat, lon))
            traffic = src.scene.traffic_near(x, y, np.random.default_rng(1), density=0.5)
            yaws = np.array([0.0, 30.0, 180.0]) + float(net.frame.convergence_deg(x, y))
            views[south_m] = src.renderer.render_views(x, y, yaws, src._lighting(0), traffic, size=(160, 160)).astype(np.int64)
    assert len(traffic[0]) > 0 and views[0.0].std() > 10  # moving cars, buildings, sidewalks: all that can wobble
    diff = np.abs(views[150_000.0] - views[0.0])
    assert diff.mean() < 0.1 and (diff.max(axis=-1) > 40).mean() < 1e-4, diff.mean()
