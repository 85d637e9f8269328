"""Geographic train/val/test splits, so test areas are places the model has never seen.

Splits are made per panorama (all views of a panorama share a side) and then a
buffer is enforced: whenever two panoramas closer than ``buffer_m`` landed on
different sides, the one on the lower-priority side (train < val < test) is
dropped (``split = "buffer"``) so the test area keeps its size. Random splits
exist only as the explicitly named ``by="random"``, and still keep panoramas whole.
:func:`split_dataset_like` gives a second dataset of the same map (renders) the same partition.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_path, write_json_atomic
from afford.dataset.reader import read_parquet_file
from afford.geo import LocalFrame

SplitBy = Literal["longitude", "latitude", "block", "random"]
_PRIORITY = {"train": 0, "val": 1, "test": 2}


@dataclass(frozen=True)
class SplitConfig:
    """How to split.

    Attributes
    ----------
    by
        ``longitude`` (test = the eastern-most panoramas, like Seff & Xiao's held-out
        eastern block; val next to the west of it), ``latitude`` (test = northern-most),
        ``block`` (square blocks of ``block_m`` dealt in random order, each to the side
        furthest below its share), or ``random`` (per panorama; named explicitly because nearby
        views then leak between sides).
    test_fraction, val_fraction
        Shares of panoramas before the buffer is applied.
    buffer_m
        Minimum distance between panoramas on different sides. It is measured between camera
        positions, while a view sees the road tens of metres ahead: with ``block`` (test blocks
        border train blocks) 30 m lets test views look at places train cameras stood; use 60 m or
        more there.
    block_m
        Block size for ``by="block"``.
    reverse
        Take the test area from the west (south) end instead.
    seed
        For ``block`` and ``random``.
    """

    by: SplitBy = "longitude"
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    buffer_m: float = 30.0
    block_m: float = 250.0
    reverse: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.by not in ("longitude", "latitude", "block", "random"):
            raise InputError(f"unknown split method {self.by!r}; use longitude, latitude, block or random")
        if not (0 <= self.test_fraction < 1 and 0 <= self.val_fraction < 1 and self.test_fraction + self.val_fraction < 1):
            raise InputError(f"fractions must be in [0, 1) and sum below 1, got test {self.test_fraction}, val {self.val_fraction}")
        if not (0 <= self.buffer_m < math.inf and 0 < self.block_m < math.inf):  # NaN fails too
            raise InputError("buffer_m must be >= 0 and block_m > 0 (finite), got "
                             f"{self.buffer_m:g} and {self.block_m:g}")
        if self.seed < 0:  # numpy seeds are non-negative
            raise InputError(f"seed must be a non-negative integer, got {self.seed}")


def assign_splits(lat: np.ndarray, lon: np.ndarray, config: SplitConfig = SplitConfig()) -> np.ndarray:
    """Split labels (``train``, ``val``, ``test`` or ``buffer``) for panoramas at ``lat``, ``lon`` (degrees)."""
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    n = len(lat)
    if n == 0:
        return np.array([], dtype=object)
    frame = LocalFrame.around(lat, lon)
    x, y = frame.to_xy(lat, lon)
    rng = np.random.default_rng(config.seed)
    n_test, n_val = int(round(config.test_fraction * n)), int(round(config.val_fraction * n))
    if config.by in ("longitude", "latitude"):
        key = x if config.by == "longitude" else y
        order = np.argsort(-key if not config.reverse else key, kind="stable")  # test end first
    elif config.by == "block":
        bx, by = np.floor(x / config.block_m).astype(np.int64), np.floor(y / config.block_m).astype(np.int64)
        _, block = np.unique(np.stack([bx, by], axis=1), axis=0, return_inverse=True)
        sides = _whole_blocks(block.ravel(), rng, n_test, n_val, config.block_m)
        return _check_sides(_apply_buffer(sides, x, y, config.buffer_m), sides, config)
    else:
        order = rng.permutation(n)
    split = np.full(n, "train", dtype=object)
    split[order[:n_test]] = "test"
    split[order[n_test : n_test + n_val]] = "val"
    return _check_sides(_apply_buffer(split, x, y, config.buffer_m), split, config)


def _check_sides(out: np.ndarray, before: np.ndarray, config: SplitConfig) -> np.ndarray:
    """``out``, unless a side asked for (a fraction above 0) got no panorama: then one error saying why.

    Too few panoramas round a side's share to 0, and a buffer wider than a side's strip (``val`` lies
    between ``test`` and ``train``) swallows it; either way training or evaluation would fail later.
    """
    wanted = {"test": config.test_fraction, "val": config.val_fraction,
              "train": 1.0 - config.test_fraction - config.val_fraction}
    for side, fraction in wanted.items():
        if fraction > 0 and not (out == side).any():
            had = int((before == side).sum())
            why = (f"{had} panorama(s) before the buffer, all within {config.buffer_m:g} m of another side"
                   if had else f"{fraction:g} of {len(out)} panorama(s) rounds to none")
            fix = "smaller test and val fractions" if side == "train" else f"a larger {side} fraction"
            raise InputError(f"no panorama is left for {side} ({why}); use more panoramas, {fix} or a smaller buffer")
    return out


def _whole_blocks(block: np.ndarray, rng: np.random.Generator, n_test: int, n_val: int, block_m: float) -> np.ndarray:
    """Sides for panoramas in ``block`` (block index per panorama), blocks never cut in two.

    Blocks are dealt in a random order, each to the side that is least full relative to its target
    (ties: test, val, train), so every side gets close to its share however unequal the blocks are
    (giving a block the side of its first panorama in a random panorama order let one straddling
    block take the whole val share). A side with a non-zero target that gets no block is an error.
    """
    n = len(block)
    targets = {"test": n_test, "val": n_val, "train": n - n_test - n_val}
    filled = dict.fromkeys(targets, 0)
    sizes = np.bincount(block)
    side_of = np.empty(len(sizes), dtype=object)
    for b in rng.permutation(len(sizes)):
        side = min((s for s in targets if targets[s] > 0), key=lambda s: filled[s] / targets[s])
        side_of[b] = side
        filled[side] += int(sizes[b])
    empty = [s for s in targets if targets[s] > 0 and filled[s] == 0]
    if empty:
        raise InputError(f"only {len(sizes)} blocks of {block_m:g} m hold panoramas: none is left for "
                         f"{', '.join(empty)}; use a smaller block_m")
    return side_of[block]


def _apply_buffer(split: np.ndarray, x: np.ndarray, y: np.ndarray, buffer_m: float) -> np.ndarray:
    """``split`` with the lower-priority panorama of every pair closer than ``buffer_m`` on two sides
    set to ``"buffer"``; panoramas already in the buffer take part in no pair."""
    if buffer_m <= 0:
        return split
    out = split.copy()
    tree = shapely.STRtree(shapely.points(np.column_stack([x, y])))
    a, b = tree.query(shapely.points(np.column_stack([x, y])), predicate="dwithin", distance=buffer_m)
    prio = np.array([_PRIORITY.get(s, -1) for s in split], dtype=np.int64)
    cross = (a < b) & (split[a] != split[b]) & (prio[a] >= 0) & (prio[b] >= 0)
    lower = np.where(prio[a[cross]] < prio[b[cross]], a[cross], b[cross])
    out[np.unique(lower)] = "buffer"
    return out


def assign_splits_like(lat: np.ndarray, lon: np.ndarray, ref_lat: np.ndarray, ref_lon: np.ndarray,
                       ref_split: np.ndarray, buffer_m: float = 30.0) -> np.ndarray:  # fmt: skip
    """Sides for panoramas at ``lat``, ``lon`` that follow another dataset's geographic split.

    Each panorama takes the side of its nearest reference panorama (``ref_split``: ``train``, ``val``,
    ``test`` or ``buffer``), so the two datasets share one partition of the map. Then the buffer rule
    runs over both sets together: a panorama closer than ``buffer_m`` to a reference or another
    panorama of a higher-priority side (train < val < test) goes to the buffer. Use it to pre-train on
    rendered views of the training area only: renders of the streets a real test split covers would
    teach the model those streets' labels.
    """
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    ref_lat, ref_lon = np.asarray(ref_lat, np.float64), np.asarray(ref_lon, np.float64)
    ref_split = np.asarray(ref_split, dtype=object)
    if len(lat) == 0:
        return np.array([], dtype=object)
    if len(ref_lat) == 0:
        raise InputError("the reference dataset has no panoramas to take sides from")
    frame = LocalFrame.around(np.concatenate([lat, ref_lat]), np.concatenate([lon, ref_lon]))
    x, y = frame.to_xy(lat, lon)
    rx, ry = frame.to_xy(ref_lat, ref_lon)
    tree = shapely.STRtree(shapely.points(np.column_stack([rx, ry])))
    _, nearest = tree.query_nearest(shapely.points(np.column_stack([x, y])), all_matches=False)
    sides = ref_split[nearest]
    both = _apply_buffer(np.concatenate([sides, ref_split]), np.concatenate([x, rx]), np.concatenate([y, ry]), buffer_m)
    out = both[: len(lat)]
    if not (out == "train").any():
        raise InputError(f"no panorama is nearest to a reference train panorama (beyond {buffer_m:g} m of the other sides)")
    return out


def _shared_ways(views: pd.DataFrame) -> dict[str, dict[str, int]]:
    """OSM ways that labelled (``status == "ok"``) views of two sides both stand on, per pair of sides.

    A split by position cannot avoid them (a long street crosses the boundary); reported, not removed:
    ``{"train/test": {"ways": n, "views": test-side views on them}, ...}`` (views of the second side).
    """
    if "way_id" not in views.columns or "status" not in views.columns:
        return {}
    ok = views[(views["status"] == "ok") & views["way_id"].notna()]
    ways = {s: set(ok.loc[ok["split"] == s, "way_id"]) for s in ("train", "val", "test")}
    out = {}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        shared = ways[a] & ways[b]
        out[f"{a}/{b}"] = {"ways": len(shared), "views": int(((ok["split"] == b) & ok["way_id"].isin(shared)).sum())}
    return out


def _read_panoramas(root: Path, *, need_split: bool = False) -> tuple[Path, pd.DataFrame, pd.DataFrame]:
    """``(views.parquet path, views, one row per panorama with lat, lon[, split])``, or one clear error."""
    path = root / "views.parquet"
    if not path.is_file():
        raise DataNotFoundError("no views.parquet here: not a dataset folder (afford build-dataset writes one)", path=root)
    views = read_parquet_file(path)
    missing = [c for c in ("pano_id", "lat", "lon", *(("split",) if need_split else ())) if c not in views.columns]
    if missing:
        hint = "; run `afford split` on it first" if missing == ["split"] else ""
        raise InputError(f"missing column(s) {', '.join(missing)}{hint}", path=path)
    no_id = views["pano_id"].isna()
    if no_id.any():
        raise InputError(f"{int(no_id.sum())} row(s) have no pano_id (first: row {int(np.flatnonzero(no_id)[0])})", path=path)
    panos = views.groupby("pano_id", sort=True)[["lat", "lon", *(("split",) if need_split else ())]].first()
    bad = ~(np.isfinite(panos["lat"].to_numpy(np.float64, na_value=np.nan))
            & np.isfinite(panos["lon"].to_numpy(np.float64, na_value=np.nan)))
    if bad.any():
        raise InputError(f"{int(bad.sum())} panorama(s) have no finite lat/lon (first: {panos.index[bad][0]})", path=path)
    return path, views, panos


def _write_split(root: Path, path: Path, views: pd.DataFrame, sides: pd.Series, config: dict) -> dict[str, dict]:
    views["split"] = views["pano_id"].map(sides).astype("string")
    table = pa.Table.from_pandas(views, preserve_index=False)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    counts = {
        "panoramas": {k: int(v) for k, v in sides.value_counts().sort_index().items()},
        "views": {k: int(v) for k, v in views["split"].value_counts().sort_index().items()},
        "shared_ways": _shared_ways(views),
    }
    write_json_atomic(root / "split.json", {"config": config, "counts": counts})
    return json.loads(json.dumps(counts))


def split_dataset(dataset_dir: str | Path, config: SplitConfig = SplitConfig()) -> dict[str, dict]:
    """Write a ``split`` column into ``DIR/views.parquet`` (atomically) and ``DIR/split.json``.

    Returns counts of panoramas and views per side, and the OSM ways shared between sides
    (:func:`_shared_ways`).

    Raises
    ------
    InputError
        A side with a non-zero fraction gets no panorama (too few panoramas, or a buffer wider than it).
    """
    root = Path(dataset_dir)
    path, views, panos = _read_panoramas(root)
    sides = pd.Series(assign_splits(panos["lat"].to_numpy(), panos["lon"].to_numpy(), config), index=panos.index)
    return _write_split(root, path, views, sides, asdict(config))


def _read_split_config(path: Path) -> dict | None:
    """The ``config`` of a ``split.json``; a corrupt one is an :class:`InputError` naming it."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))["config"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise InputError(f"corrupt split.json ({why}); split that dataset again",
                         path=path) from None


def split_dataset_like(dataset_dir: str | Path, reference_dir: str | Path, buffer_m: float = 30.0) -> dict[str, dict]:
    """Split ``DIR`` as the already split dataset ``reference_dir`` is (:func:`assign_splits_like`).

    Writes and returns what :func:`split_dataset` does; ``split.json`` names the reference and
    copies its split config.

    Raises
    ------
    InputError
        The reference has no ``split`` column, or no panorama of ``DIR`` ends up on the train side.
    """
    root, ref_root = Path(dataset_dir), Path(reference_dir)
    if not 0 <= buffer_m < math.inf:  # NaN fails too
        raise InputError(f"buffer_m must be >= 0 (finite), got {buffer_m:g}")
    _, _, ref = _read_panoramas(ref_root, need_split=True)
    path, views, panos = _read_panoramas(root)
    ref_sides = ref["split"].astype(object).to_numpy()
    unknown = sorted({str(s) for s in ref_sides} - {"train", "val", "test", "buffer"})
    if unknown:
        raise InputError(f"split values {unknown} are not train, val, test or buffer", path=ref_root / "views.parquet")
    sides = pd.Series(assign_splits_like(panos["lat"].to_numpy(), panos["lon"].to_numpy(), ref["lat"].to_numpy(),
                                         ref["lon"].to_numpy(), ref_sides, buffer_m), index=panos.index)  # fmt: skip
    ref_json = ref_root / "split.json"
    ref_config = _read_split_config(ref_json) if ref_json.is_file() else None
    config = {"by": "like", "like": str(ref_root.resolve()), "buffer_m": buffer_m, "reference_config": ref_config}
    return _write_split(root, path, views, sides, config)
