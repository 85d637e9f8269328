"""RoadNetwork's spatial queries against brute force: the grown-envelope trees give supersets that the
exact numpy filters cut down to exactly the pairs within the radius."""

from __future__ import annotations

import numpy as np
import pytest

from afford.osm import RoadNetwork
from osm_fixtures import OsmBuilder


@pytest.fixture(scope="module")
def grid_network(tmp_path_factory) -> RoadNetwork:
    """A 5 x 5 grid of streets 60 m apart, every street bent by a jittered middle node (seeded)."""
    rng = np.random.default_rng(3)
    b = OsmBuilder()
    for i in range(5):
        for j in range(5):
            b.node(f"n{i}_{j}", 60.0 * i, 60.0 * j)
    way = 1
    for i in range(5):
        for j in range(4):
            for a, c, name in (((i, j), (i, j + 1), "v"), ((j, i), (j + 1, i), "h")):
                mid = f"m{name}{i}_{j}"
                b.node(mid, 30.0 * (a[0] + c[0]) + rng.uniform(-8, 8), 30.0 * (a[1] + c[1]) + rng.uniform(-8, 8))
                b.way(way, [f"n{a[0]}_{a[1]}", mid, f"n{c[0]}_{c[1]}"], highway="residential")
                way += 1
    return RoadNetwork.from_file(b.write(tmp_path_factory.mktemp("grid") / "grid.osm"))


def _brute_segments(net: RoadNetwork, x: np.ndarray, y: np.ndarray, r: float) -> set[tuple[int, int]]:
    a, b = net.seg_xy0[None], net.seg_xy1[None]
    p = np.stack([x, y], axis=1)[:, None]
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
    dist = np.linalg.norm(a + t[..., None] * d - p, axis=-1)
    return set(zip(*np.nonzero(dist <= r), strict=True))


@pytest.mark.parametrize("radii", [(10.0,), (3.0, 15.0, 10.0), (25.0, 0.5)])
def test_segments_near_is_every_segment_within_the_radius(grid_network, radii):
    net = grid_network
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-20, 260, 3000), rng.uniform(-20, 260, 3000)
    for r in radii:  # a smaller radius after a larger one reuses the larger tree: still exact
        pi, si, dist, t = net.segments_near(x, y, r)
        assert set(zip(pi.tolist(), si.tolist(), strict=True)) == _brute_segments(net, x, y, r)
        assert (dist <= r).all() and ((t >= 0) & (t <= 1)).all()
        assert (np.diff(pi) >= 0).all()  # grouped by point


def test_junctions_near_is_every_junction_within_the_radius(grid_network):
    net = grid_network
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-20, 260, 2000), rng.uniform(-20, 260, 2000)
    junctions = net.node_xy[net.junction_nodes]
    for r in (4.0, 12.0):
        pi, nodes = net.junctions_near(x, y, r)
        d = np.hypot(junctions[None, :, 0] - x[:, None], junctions[None, :, 1] - y[:, None])
        want = {(int(p), int(net.junction_nodes[j])) for p, j in zip(*np.nonzero(d <= r), strict=True)}
        assert set(zip(pi.tolist(), nodes.tolist(), strict=True)) == want
        assert len(want) > 0
