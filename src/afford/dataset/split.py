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
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from afford._errors import DataNotFoundError, InputError
from afford._io import (
    atomic_path,
    check_out_dir,
    job_lock,
    remove_stale_temps,
    sha256_file,
    write_json_atomic,
)
from afford.dataset.reader import read_parquet_file, views_hash
from afford.geo import LocalFrame, pairs_within_m

SplitBy = Literal["longitude", "latitude", "block", "random"]
_PRIORITY = {"train": 0, "val": 1, "test": 2}
SIDES = ("train", "val", "test", "buffer")  # every value of the split column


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
    folds, fold
        Geographic K-fold cross-validation: with ``folds`` = K >= 2 the panoramas are cut into K
        parts by the same method (``longitude``/``latitude``: K strips, fold 0 the eastern-
        (northern-)most, or the western-most with ``reverse``; ``block``: whole blocks dealt into K
        parts of equal size; ``random``: per panorama), and part ``fold`` is the test side;
        ``test_fraction`` is then unused (the test share is 1/K). Val is ``val_fraction`` of the
        panoramas taken from the rest: for strips the panoramas next to the test strip (west, or east
        of the western-most strip), so train keeps the far side; for blocks, whole blocks. Running
        ``fold`` = 0 .. K-1 with one seed puts every panorama on the test side exactly once (the
        buffer never removes a test panorama: test has the highest priority), which
        :func:`afford.evaluate.pool_folds` scores as one test set. With ``longitude`` and K = 5,
        fold 0 is the default split's test strip.
    """

    by: SplitBy = "longitude"
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    buffer_m: float = 30.0
    block_m: float = 250.0
    reverse: bool = False
    seed: int = 0
    folds: int = 0
    fold: int = 0

    def __post_init__(self) -> None:
        if self.by not in ("longitude", "latitude", "block", "random"):
            raise InputError(f"unknown split method {self.by!r}; use longitude, latitude, block or random")
        if not (0 <= self.test_fraction < 1 and 0 <= self.val_fraction < 1 and (self.folds or self.test_fraction + self.val_fraction < 1)):
            raise InputError(f"fractions must be in [0, 1) and sum below 1, got test {self.test_fraction}, val {self.val_fraction}")
        if not (0 <= self.buffer_m < math.inf and 0 < self.block_m < math.inf):  # NaN fails too
            raise InputError("buffer_m must be >= 0 and block_m > 0 (finite), got "
                             f"{self.buffer_m:g} and {self.block_m:g}")
        if self.seed < 0:  # numpy seeds are non-negative
            raise InputError(f"seed must be a non-negative integer, got {self.seed}")
        if self.folds == 1 or self.folds < 0 or not (0 <= self.fold < max(self.folds, 1)):
            raise InputError(f"folds must be 0 (no cross-validation) or >= 2 and fold in 0 .. folds - 1, "
                             f"got folds {self.folds}, fold {self.fold}")
        if self.folds and self.val_fraction + 1.0 / self.folds >= 1:
            raise InputError(f"val_fraction {self.val_fraction:g} and a test fold of 1/{self.folds} leave no train side")

    @property
    def test_share(self) -> float:
        """The test side's share of panoramas before the buffer: ``1 / folds`` or ``test_fraction``."""
        return 1.0 / self.folds if self.folds else self.test_fraction


def assign_splits(lat: np.ndarray, lon: np.ndarray, config: SplitConfig = SplitConfig()) -> np.ndarray:
    """Split labels (``train``, ``val``, ``test`` or ``buffer``) for panoramas at ``lat``, ``lon`` (degrees)."""
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    n = len(lat)
    if n == 0:
        raise InputError("no panorama to split")
    frame = LocalFrame.around(lat, lon)
    x, y = frame.to_xy(lat, lon)
    near = (frame, lat, lon)  # for the buffer, measured in true metres
    rng = np.random.default_rng(config.seed)
    if config.folds:
        return _check_sides(_apply_buffer(sides := _fold_sides(x, y, config, rng), near, config.buffer_m), sides, config)
    n_test, n_val = int(round(config.test_fraction * n)), int(round(config.val_fraction * n))
    if config.by in ("longitude", "latitude"):
        key = x if config.by == "longitude" else y
        order = np.argsort(-key if not config.reverse else key, kind="stable")  # test end first
    elif config.by == "block":
        bx, by = np.floor(x / config.block_m).astype(np.int64), np.floor(y / config.block_m).astype(np.int64)
        _, block = np.unique(np.stack([bx, by], axis=1), axis=0, return_inverse=True)
        sides = _whole_blocks(block.ravel(), rng, n_test, n_val, config.block_m)
        return _check_sides(_apply_buffer(sides, near, config.buffer_m), sides, config)
    else:
        order = rng.permutation(n)
    split = np.full(n, "train", dtype=object)
    split[order[:n_test]] = "test"
    split[order[n_test : n_test + n_val]] = "val"
    return _check_sides(_apply_buffer(split, near, config.buffer_m), split, config)


def _check_sides(out: np.ndarray, before: np.ndarray, config: SplitConfig) -> np.ndarray:
    """``out``, unless a side asked for (a fraction above 0) got no panorama: then one error saying why.

    Too few panoramas round a side's share to 0, and a buffer wider than a side's strip (``val`` lies
    between ``test`` and ``train``) swallows it; either way training or evaluation would fail later.
    """
    wanted = {"test": config.test_share, "val": config.val_fraction,
              "train": 1.0 - config.test_share - config.val_fraction}
    for side, fraction in wanted.items():
        if fraction > 0 and not (out == side).any():
            had = int((before == side).sum())
            why = (f"{had} panorama(s) before the buffer, all within {config.buffer_m:g} m of another side"
                   if had else f"{fraction:g} of {len(out)} panorama(s) rounds to none")
            fix = "smaller test and val fractions" if side == "train" else f"a larger {side} fraction"
            raise InputError(f"no panorama is left for {side} ({why}); use more panoramas, {fix} or a smaller buffer")
    return out


def _fold_sides(x: np.ndarray, y: np.ndarray, config: SplitConfig, rng: np.random.Generator) -> np.ndarray:
    """Sides (before the buffer) of fold ``config.fold`` of ``config.folds`` (see :class:`SplitConfig`)."""
    n, k = len(x), config.folds
    n_val = int(round(config.val_fraction * n))
    bounds = [int(round(i * n / k)) for i in range(k + 1)]  # fold i = ranks bounds[i]:bounds[i+1]
    lo, hi = bounds[config.fold], bounds[config.fold + 1]
    split = np.full(n, "train", dtype=object)
    if config.by == "block":
        bx, by = np.floor(x / config.block_m).astype(np.int64), np.floor(y / config.block_m).astype(np.int64)
        _, block = np.unique(np.stack([bx, by], axis=1), axis=0, return_inverse=True)
        block = block.ravel()
        targets = [bounds[i + 1] - bounds[i] for i in range(k)]
        part = _deal_blocks(block, rng, targets)
        if _empty_parts(part, targets):
            raise InputError(f"only {len(np.unique(block))} blocks of {config.block_m:g} m hold panoramas, too few "
                             f"for {k} folds; use a smaller block_m")
        test = part == config.fold
        split[test] = "test"
        rest = np.flatnonzero(~test)  # val: whole blocks of the others, dealt as a normal block split does
        _, sub = np.unique(block[rest], return_inverse=True)
        sides = _whole_blocks(sub.ravel(), rng, 0, n_val, config.block_m)
        split[rest] = sides
        return split
    if config.by in ("longitude", "latitude"):
        key = x if config.by == "longitude" else y
        order = np.argsort(-key if not config.reverse else key, kind="stable")
        val = order[hi : hi + n_val] if hi + n_val <= n else order[max(lo - n_val, 0) : lo]
    else:  # random: one permutation for every fold, so the folds partition the panoramas
        order = rng.permutation(n)
        others = np.r_[order[hi:], order[:lo]]
        val = others[:n_val]
    split[order[lo:hi]] = "test"
    split[val] = "val"
    return split


def _deal_blocks(block: np.ndarray, rng: np.random.Generator, targets: list[int]) -> np.ndarray:
    """Part (index into ``targets``, panoramas per part) of each panorama, blocks never cut in two.

    Blocks are dealt in a random order, each to the part that is least full relative to its target
    (ties: the first part; parts with target 0 get none), so every part gets close to its share however
    unequal the blocks are (giving a block the side of its first panorama in a random panorama order
    let one straddling block take the whole val share).
    """
    sizes = np.bincount(block)
    want = np.asarray(targets, np.float64)
    filled = np.zeros(len(want))
    part_of = np.empty(len(sizes), dtype=np.int64)
    for b in rng.permutation(len(sizes)):
        p = int(np.argmin(np.where(want > 0, filled / np.maximum(want, 1), np.inf)))
        part_of[b] = p
        filled[p] += sizes[b]
    return part_of[block]


def _empty_parts(part: np.ndarray, targets: list[int]) -> list[int]:
    """Parts with a non-zero target that got no panorama."""
    got = np.bincount(part, minlength=len(targets))
    return [i for i, t in enumerate(targets) if t > 0 and got[i] == 0]


def _whole_blocks(block: np.ndarray, rng: np.random.Generator, n_test: int, n_val: int, block_m: float) -> np.ndarray:
    """Sides (test, val, train) for panoramas in ``block`` (block index per panorama): :func:`_deal_blocks`.

    A side with a non-zero target that gets no block is an error.
    """
    names = np.array(["test", "val", "train"], dtype=object)
    targets = [n_test, n_val, len(block) - n_test - n_val]
    part = _deal_blocks(block, rng, targets)
    empty = _empty_parts(part, targets)
    if empty:
        raise InputError(f"only {len(np.unique(block))} blocks of {block_m:g} m hold panoramas: none is left for "
                         f"{', '.join(names[empty])}; use a smaller block_m")
    return names[part]


def _apply_buffer(split: np.ndarray, near: tuple[LocalFrame, np.ndarray, np.ndarray], buffer_m: float) -> np.ndarray:
    """``split`` with the lower-priority panorama of every pair closer than ``buffer_m`` (true metres) on
    two sides set to ``"buffer"``; ``near`` is ``(frame, lat, lon)`` of the panoramas. Panoramas already
    in the buffer take part in no pair."""
    if buffer_m <= 0:
        return split
    out = split.copy()
    a, b = pairs_within_m(*near, buffer_m)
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
    all_lat, all_lon = np.concatenate([lat, ref_lat]), np.concatenate([lon, ref_lon])
    frame = LocalFrame.around(all_lat, all_lon)
    x, y = frame.to_xy(lat, lon)
    rx, ry = frame.to_xy(ref_lat, ref_lon)
    tree = shapely.STRtree(shapely.points(np.column_stack([rx, ry])))
    _, nearest = tree.query_nearest(shapely.points(np.column_stack([x, y])), all_matches=False)
    sides = ref_split[nearest]
    both = _apply_buffer(np.concatenate([sides, ref_split]), (frame, all_lat, all_lon), buffer_m)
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
    for col in ("lat", "lon"):  # text that is no number reads as missing, and is reported so
        panos[col] = pd.to_numeric(panos[col], errors="coerce")
    bad = ~(np.isfinite(panos["lat"].to_numpy(np.float64, na_value=np.nan))
            & np.isfinite(panos["lon"].to_numpy(np.float64, na_value=np.nan)))
    if bad.any():
        raise InputError(f"{int(bad.sum())} panorama(s) have no finite lat/lon (first: {panos.index[bad][0]})", path=path)
    if panos.empty:
        raise InputError("no panorama to split (views.parquet has no rows)", path=path)
    return path, views, panos


def _write_split(root: Path, path: Path, views: pd.DataFrame, sides: pd.Series, config: dict,
                 own: tuple[str, ...] = ()) -> dict[str, dict]:
    """Write the split column and ``split.json`` into ``root``; ``own``: more files of ``root`` whose
    temporaries a kill may have left (a light copy's ``dataset.json``)."""
    views["split"] = views["pano_id"].map(sides).astype("string")
    table = pa.Table.from_pandas(views, preserve_index=False)
    counts = {
        "panoramas": {k: int(v) for k, v in sides.value_counts().sort_index().items()},
        "views": {k: int(v) for k, v in views["split"].value_counts().sort_index().items()},
        "shared_ways": _shared_ways(views),
    }
    remove_stale_temps(root, (path.name, "split.json", *own))  # of writes a kill cut short (a views table's is its size)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
        views_sha256 = sha256_file(tmp)  # this table's, whatever another job renames into place later
    # the views it describes: a kill between the two writes leaves an old split.json that no longer
    # matches, which read_split_config then ignores
    write_json_atomic(root / "split.json", {"config": config, "counts": counts, "views_sha256": views_sha256})
    return json.loads(json.dumps(counts))


def split_dataset(dataset_dir: str | Path, config: SplitConfig = SplitConfig(), *,
                  into: str | Path | None = None) -> dict[str, dict]:
    """Write a ``split`` column into ``DIR/views.parquet`` (atomically) and ``DIR/split.json``.

    With ``into``, ``DIR`` is left as it is and the split goes into a light copy instead: ``into/``
    gets its own ``views.parquet`` and ``split.json``, a copy of ``dataset.json`` and an ``images``
    link to ``DIR/images`` (no pixels are copied), so several splits of one build (the folds of a
    cross-validation) can be trained and evaluated side by side. Splitting into the same copy again
    replaces its split; a folder that is not such a copy of ``DIR`` is refused.

    Returns counts of panoramas and views per side, and the OSM ways shared between sides
    (:func:`_shared_ways`).

    Raises
    ------
    InputError
        A side with a non-zero fraction gets no panorama (too few panoramas, or a buffer wider than it),
        or ``into`` is in the way.
    """
    root = Path(dataset_dir)
    path, views, panos = _read_panoramas(root)
    sides = pd.Series(assign_splits(panos["lat"].to_numpy(), panos["lon"].to_numpy(), config), index=panos.index)
    return _write_split_to(root, path, views, sides, asdict(config), into)


def _write_split_to(root: Path, path: Path, views: pd.DataFrame, sides: pd.Series, config: dict,
                    into: str | Path | None) -> dict[str, dict]:
    """:func:`_write_split` into ``root`` itself, or into a light copy of it at ``into`` (recording ``copy_of``)."""
    busy = "another split is writing this {}; wait for it"
    if into is None:
        with job_lock(root / ".split.lock", busy.format("dataset")):
            return _write_split(root, path, views, sides, config)
    into = Path(into)
    check_out_dir(into, option="--into")
    into.parent.mkdir(parents=True, exist_ok=True)
    # beside the copy, not in it: taken before the copy is made or checked (a folder of the user's is left as it is)
    with job_lock(into.parent / f".{into.name}.split.lock", busy.format("split copy")):
        target = _light_copy(root, into)
        return _write_split(target, target / "views.parquet", views, sides, {**config, "copy_of": str(root.resolve())},
                            own=("dataset.json",))


def _light_copy(root: Path, into: Path) -> Path:
    """``into`` (checked by the caller) made or found as a split copy of dataset ``root``: ``images`` linked,
    ``dataset.json`` copied."""
    images = (root / "images").resolve()
    link = into / "images"
    if into.resolve() == root.resolve():
        raise InputError("--into names the dataset itself; leave it out to split the dataset in place", path=into)
    link_tmp = into / ".images.link.tmp"
    if into.exists() and any(p != link_tmp for p in into.iterdir()):  # the link's temporary alone: a crash made it
        if not (link.is_symlink() and link.resolve() == images):
            raise InputError(f"exists and is not a split copy of {root} (its images/ would be a link to "
                             f"{images}); choose an empty or new folder", path=into)
    else:
        into.mkdir(parents=True, exist_ok=True)
        link_tmp.unlink(missing_ok=True)
        link_tmp.symlink_to(images, target_is_directory=True)
        link_tmp.rename(link)  # atomic: a copy has its images link or nothing
    if (root / "dataset.json").is_file():
        with atomic_path(into / "dataset.json") as tmp:
            shutil.copyfile(root / "dataset.json", tmp)
    return into


def read_split_config(path: Path) -> dict | None:
    """The ``config`` of a ``split.json``; a corrupt one is an :class:`InputError` naming it.

    ``None`` when it records another ``views.parquet`` than the one beside it (a re-split cut short
    between its two writes, or a views table replaced since): it describes another split.
    """
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        config = record["config"]
        sha = record.get("views_sha256")
        if sha is not None and (path.parent / "views.parquet").is_file() and sha != views_hash(path.parent):
            return None
        return config
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise InputError(f"corrupt split.json ({why}); split that dataset again",
                         path=path) from None


def split_dataset_like(dataset_dir: str | Path, reference_dir: str | Path, buffer_m: float = 30.0, *,
                       into: str | Path | None = None) -> dict[str, dict]:
    """Split ``DIR`` as the already split dataset ``reference_dir`` is (:func:`assign_splits_like`).

    Writes and returns what :func:`split_dataset` does (``into``: a light copy, as there);
    ``split.json`` names the reference and copies its split config.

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
    unknown = sorted({str(s) for s in ref_sides} - set(SIDES))
    if unknown:
        raise InputError(f"split values {unknown} are not train, val, test or buffer", path=ref_root / "views.parquet")
    sides = pd.Series(assign_splits_like(panos["lat"].to_numpy(), panos["lon"].to_numpy(), ref["lat"].to_numpy(),
                                         ref["lon"].to_numpy(), ref_sides, buffer_m), index=panos.index)  # fmt: skip
    ref_json = ref_root / "split.json"
    ref_config = read_split_config(ref_json) if ref_json.is_file() else None
    config = {"by": "like", "like": str(ref_root.resolve()), "buffer_m": buffer_m, "reference_config": ref_config}
    return _write_split_to(root, path, views, sides, config, into)
