"""Building a dataset: panoramas -> perspective views -> labels, on disk (docs/dataset-format.md).

For every panorama of a source, camera yaws are sampled relative to the car
heading (deterministically per panorama id), the views are cropped (or
rendered directly, for the synthetic source), written as JPEGs, and labelled
with :func:`afford.label.label_views` (camera heading = car heading + offset,
travel heading = car heading).

Work is done in chunks of panoramas in source order; each finished chunk is a
Parquet part under ``DIR/.build/``, so an interrupted build resumes at the first
unfinished chunk and nothing is labelled or written twice. ``views.parquet`` is
assembled from the parts at the end, in canonical order, so a rerun with the
same arguments reproduces the dataset byte for byte.
"""

from __future__ import annotations

import json
import logging
import shutil
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from afford import __version__
from afford._errors import InputError
from afford._io import (
    atomic_path,
    file_above,
    job_lock,
    remove_stale_temps,
    write_bytes_atomic,
    write_json_atomic,
)
from afford.dataset.reader import read_parquet_file
from afford.geo import grid_bearing_deg, wrap_deg
from afford.imagery.base import Panorama, PanoramaSource, check_pano_id, is_blank_or_partial
from afford.imagery.crop import CropConfig, Cropper, PanoTilt
from afford.label import LabelConfig, RegionalNetworks, label_views
from afford.label.labeller import check_frame_scale
from afford.osm import RoadNetwork

log = logging.getLogger(__name__)

VIEW_COLUMNS = (
    "view_id", "image", "source", "pano_id", "capture_date", "lat", "lon", "heading_deg",
    "travel_heading_deg", "yaw_offset_deg", "pitch_deg", "fov_deg",
)
LABEL_COLUMNS = (
    "status", "way_id", "offset_m", "heading_angle_deg", "drivable_heading", "intersection_ahead",
    "distance_to_intersection_m", "num_lanes", "wrong_way", "bike_lane", "reasons",
)
TRUE_POSE_COLUMNS = ("true_lat", "true_lon", "true_heading_deg")


@dataclass(frozen=True)
class BuildConfig:
    """How views are sampled, cropped and labelled.

    Attributes
    ----------
    views_per_pano
        Views per panorama when ``yaw_offsets_deg`` is not given. The default
        sampler gives slot 0 straight ahead, slot 1 backwards (180 +- ``backward_spread_deg``),
        slot 2 towards the nearest junction within ``junction_search_m`` (if it lies
        within 90 deg of the car heading; else like the rest), and the other slots
        uniform in +- ``forward_spread_deg``. So every affordance gets both classes
        (backward views: wrong way and not drivable; forward views: drivable, and
        intersection ahead near junctions) and heading angles spread over +-60.
    yaw_offsets_deg
        Fixed offsets from the car heading for every panorama (overrides the sampler).
    seed
        Seeds the sampler; offsets depend only on (seed, pano id), not on order.
    chunk_panos
        Panoramas per resumable chunk.
    jpeg_quality
        OpenCV JPEG quality of the view images.
    max_blank_fraction
        Panoramas with more black rows or columns than this are skipped (failed stitches).
    level_panoramas
        Undo a panorama's recorded tilt in the crops (``PanoTilt.from_extra``: Street View's
        ``tilt_yaw_deg`` / ``tilt_pitch_deg``), so that horizons are level and verticals vertical.
    crop, label
        View geometry and label thresholds.
    """

    views_per_pano: int = 6
    yaw_offsets_deg: tuple[float, ...] | None = None
    forward_spread_deg: float = 60.0
    backward_spread_deg: float = 20.0
    junction_search_m: float = 50.0
    seed: int = 0
    chunk_panos: int = 64
    jpeg_quality: int = 95
    max_blank_fraction: float = 0.1
    level_panoramas: bool = True
    crop: CropConfig = field(default_factory=CropConfig)
    label: LabelConfig = field(default_factory=LabelConfig)

    def __post_init__(self) -> None:
        if self.yaw_offsets_deg is None and self.views_per_pano < 1:
            raise InputError(f"views_per_pano must be at least 1, got {self.views_per_pano}")
        if self.yaw_offsets_deg is not None and not self.yaw_offsets_deg:
            raise InputError("yaw_offsets_deg must list at least one offset")
        if self.yaw_offsets_deg is not None and not np.isfinite(self.yaw_offsets_deg).all():
            raise InputError(f"yaw_offsets_deg must be finite, got {list(self.yaw_offsets_deg)}")
        if self.seed < 0:  # numpy seeds are non-negative
            raise InputError(f"seed must be a non-negative integer, got {self.seed}")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["crop"] = self.crop.to_dict()
        d["label"] = self.label.to_dict()
        d["yaw_offsets_deg"] = None if self.yaw_offsets_deg is None else list(self.yaw_offsets_deg)
        return d

    @property
    def n_views(self) -> int:
        return len(self.yaw_offsets_deg) if self.yaw_offsets_deg is not None else self.views_per_pano


@dataclass
class BuildResult:
    """What a build did: counts, and where the outputs are."""

    out_dir: Path
    panoramas: int = 0
    views: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    resumed_chunks: int = 0
    already_complete: bool = False
    source_changed: str = ""  # set when a complete build's source now holds another number of panoramas


def yaw_offsets(pano: Panorama, network: RoadNetwork | None, config: BuildConfig) -> np.ndarray:
    """Camera yaw offsets from the car heading for one panorama, degrees in (-180, 180]."""
    if config.yaw_offsets_deg is not None:
        return wrap_deg(np.asarray(config.yaw_offsets_deg, dtype=np.float64), decimals=6)
    rng = np.random.default_rng([config.seed, zlib.crc32(pano.pano_id.encode())])
    k = config.views_per_pano
    out = rng.uniform(-config.forward_spread_deg, config.forward_spread_deg, size=k)
    out[0] = 0.0
    if k > 1:
        out[1] = 180.0 + rng.uniform(-config.backward_spread_deg, config.backward_spread_deg)
    if k > 2 and network is not None:
        toward = _toward_junction_deg(pano, network, config.junction_search_m)
        if toward is not None:
            out[2] = toward
    return wrap_deg(out, decimals=6)


def _toward_junction_deg(pano: Panorama, network: RoadNetwork, radius_m: float) -> float | None:
    x, y = network.frame.to_xy(pano.lat, pano.lon)
    _, nodes = network.junctions_near(np.atleast_1d(x), np.atleast_1d(y), radius_m)
    if not len(nodes):
        return None
    d = network.node_xy[nodes] - np.array([float(x), float(y)])
    nearest = int(np.argmin(np.hypot(d[:, 0], d[:, 1])))
    grid = grid_bearing_deg(d[nearest, 0], d[nearest, 1])
    true = float(network.frame.grid_to_true_deg(grid, float(x), float(y)))
    offset = float(wrap_deg(true - pano.heading_deg, decimals=6))
    return offset if abs(offset) <= 90.0 else None


# ---------------------------------------------------------------------- the build
def build_dataset(
    source: PanoramaSource,
    network: RoadNetwork | RegionalNetworks,
    out_dir: str | Path,
    config: BuildConfig = BuildConfig(),
    *,
    provenance: dict[str, Any] | None = None,
    progress: Callable[[int, int | None], None] | None = None,
) -> BuildResult:
    """Crop, label and write every panorama of ``source`` into ``out_dir``.

    Parameters
    ----------
    source
        Panoramas (Street View folder, Mapillary folder, local folder, renderer...).
    network
        The road network the views are labelled against, or :class:`~afford.label.RegionalNetworks`
        (one per 1-degree cell) for panoramas spread wider than one frame holds.
    out_dir
        Dataset folder; created. A folder built or half-built with the same
        config and provenance is resumed; with another one it is refused.
    provenance
        Written into ``dataset.json`` and compared on resume (source spec, OSM file...).
    progress
        Called as ``progress(panoramas_done, total_or_None)``.

    Raises
    ------
    InputError
        ``out_dir`` holds a dataset built with other arguments.
    """
    out = Path(out_dir)
    meta = {"afford_version": __version__, "config": config.to_dict(), "provenance": provenance or {}}
    state = _prepare_folder(out, meta)
    with job_lock(out / BUILD_LOCK, "another build-dataset is writing this folder; wait for it or use another --out"):
        remove_stale_temps(out, _OWN_FILES)  # a kill's (afford's own names only); stray images and .build/ go at the end
        return _build(source, network, out, config, meta, state, progress)


def _build(source: PanoramaSource, network: RoadNetwork | RegionalNetworks, out: Path, config: BuildConfig,
           meta: dict[str, Any], state: str, progress: Callable[[int, int | None], None] | None) -> BuildResult:
    """The body of :func:`build_dataset`, run while it holds the folder's lock."""
    result = BuildResult(out_dir=out)
    if state == "complete":
        result.already_complete = True
        shutil.rmtree(out / ".build", ignore_errors=True)  # killed after "complete", before cleanup
        views = read_parquet_file(out / "views.parquet")
        result.views, result.panoramas = len(views), int(views["pano_id"].nunique())
        counts = json.loads((out / "dataset.json").read_text(encoding="utf-8")).get("counts", {})
        built = int(counts.get("panoramas", result.panoramas)) + int(counts.get("skipped_panoramas", 0))
        if hasattr(source, "__len__") and len(source) != built:  # a complete build is never redone in place
            result.source_changed = (f"{out} is complete with {built:,} panoramas, the source now has {len(source):,}: "
                                     "build into a new folder to include the change")
            log.warning("%s", result.source_changed)
        return result
    parts = out / ".build"
    cropper = Cropper(config.crop)
    seen: set[str] = set()
    total = len(source) if hasattr(source, "__len__") else None
    done, n_chunks = 0, 0
    with ThreadPoolExecutor(max_workers=2) as pool:
        for k, chunk in enumerate(_chunks(iter(source), config.chunk_panos)):
            part = parts / f"part-{k:06d}.parquet"
            skipped_file = parts / f"skipped-{k:06d}.json"
            ids_file = parts / f"ids-{k:06d}.json"
            n_chunks = k + 1
            fresh, duplicates = [], []
            for pano in chunk:
                (duplicates if pano.pano_id in seen else fresh).append(pano)
                seen.add(pano.pano_id)
            ids = [p.pano_id for p in chunk]
            # A chunk is done only if it holds the same panoramas: a source that gained or lost
            # panoramas since the interruption shifts every later chunk, which is then rebuilt.
            if part.is_file() and skipped_file.is_file() and ids_file.is_file() and _read_ids(ids_file) == ids:
                result.resumed_chunks += 1
            else:
                rows, skipped = _build_chunk(fresh, network, out, config, cropper, pool, source)
                skipped += [{"pano_id": p.pano_id, "reason": "duplicate panorama id"} for p in duplicates]
                table = _label_rows(rows, network, config)
                with atomic_path(part) as tmp:
                    pq.write_table(pa.Table.from_pandas(table, preserve_index=False), tmp)
                write_json_atomic(skipped_file, skipped)
                write_json_atomic(ids_file, ids)  # last: it marks the chunk complete
            done += len(chunk)
            if progress is not None:
                progress(done, total)
    return _finish(out, meta, result, n_chunks, source)


def _read_ids(path: Path) -> list[str] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def _prepare_folder(out: Path, meta: dict[str, Any]) -> str:
    """Check ``out`` against ``meta``; return ``new``, ``resume`` or ``complete``."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder; a dataset is a folder, choose another --out", path=out)
    if (blocker := file_above(out)) is not None:
        raise InputError(f"cannot be created below {blocker}: it is a file, not a folder; choose another --out", path=out)
    info = out / "dataset.json"
    if info.is_file():
        try:
            old = json.loads(info.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise InputError(f"corrupt dataset.json ({exc.msg}); remove the folder to rebuild", path=info) from None
        differ = _differences({k: old.get(k) for k in ("config", "provenance")},
                              {k: _jsonable(meta[k]) for k in ("config", "provenance")})
        if differ:
            raise InputError(
                f"this folder holds a dataset built with other arguments ({', '.join(differ[:4])} differ); "
                "use a new --out folder or delete it", path=out,
            )
        if old.get("state") == "complete" and (out / "views.parquet").is_file():
            return "complete"  # its temporary files went with the resume that completed it
        if old.get("afford_version") != meta["afford_version"]:  # its chunks were cropped and labelled by another
            raise InputError(f"this unfinished build was started by afford {old.get('afford_version')}, not "
                             f"{meta['afford_version']}: its labels would mix two versions; use a new --out folder "
                             "or delete it", path=out)
    if info.is_file():
        return "resume"
    if out.exists() and not all(_left_by_a_start(p) for p in out.iterdir()):
        raise InputError("output folder exists and is not an afford dataset; choose an empty or new folder", path=out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / ".build").mkdir(exist_ok=True)
    write_json_atomic(info, {**meta, "state": "building"})
    return "new"


def _differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Dotted names of the entries where two JSON-like values differ (``config.crop.fov_deg``)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str)
                for d in _differences(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))]
    return [] if a == b else [where or "the whole record"]


_OWN_FILES = ("dataset.json", "views.parquet", "skipped.csv")  # what a build writes at the top of its folder
BUILD_LOCK = ".build.lock"  # held by the build writing the folder


def _left_by_a_start(path: Path) -> bool:
    """Whether ``path`` (in a folder without dataset.json) is what a build killed as it started leaves:
    ``.build``, an empty ``images`` (both made before dataset.json), its lock, or a temporary file of its own."""
    own_temp = path.name.endswith(".tmp") and any(path.name.startswith(f".{name}.") for name in _OWN_FILES)
    return path.name in (".build", BUILD_LOCK) or own_temp or (path.name == "images" and path.is_dir() and not any(path.iterdir()))


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def _chunks(it: Iterator[Panorama], size: int) -> Iterator[list[Panorama]]:
    chunk: list[Panorama] = []
    for pano in it:
        chunk.append(pano)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _build_chunk(fresh, network, out, config, cropper, pool, source):
    """Crop/render and write the views of one chunk; return (view rows, skipped records)."""
    skipped: list[dict[str, str]] = []
    if isinstance(network, RegionalNetworks):  # each panorama's cell network (its frame holds the cell)
        jobs = [(p, yaw_offsets(p, network.network_at(p.lat, p.lon), config)) for p in fresh]
    else:
        # before any crop is written: a map whose frame stretches distances here is refused (label_views would, later)
        check_frame_scale(network, np.array([p.lat for p in fresh]), np.array([p.lon for p in fresh]),
                          np.array([p.pano_id for p in fresh], dtype=object))
        jobs = [(p, yaw_offsets(p, network, config)) for p in fresh]
    render = getattr(source, "render_views", None)
    results = list(pool.map(lambda job: _one_pano(job[0], job[1], out, config, cropper, render), jobs))
    rows: list[dict[str, Any]] = []
    for (pano, _), (pano_rows, reason) in zip(jobs, results, strict=True):
        if reason is not None:
            log.warning("skipping panorama %s: %s", pano.pano_id, reason)
            skipped.append({"pano_id": pano.pano_id, "reason": reason})
        rows.extend(pano_rows)
    return rows, skipped


_RIG_WARNED: set[str] = set()


def _warn_rig_orientation(pano: Panorama) -> None:
    """Say once per source that a panorama's photometa pitch / roll leave its crops unlevelled."""
    try:
        lean = max(abs(float(pano.extra.get(k) or 0.0)) for k in ("pitch_deg", "roll_deg"))
    except (TypeError, ValueError):
        return
    if lean > 0.5 and pano.source not in _RIG_WARNED:
        _RIG_WARNED.add(pano.source)
        log.warning(
            "panorama %s (and maybe others of source %s) records the rig's pitch / roll (%s / %s deg) but no "
            "tilt_yaw_deg / tilt_pitch_deg: its crops are not levelled (the photometa convention is not measured "
            "yet; docs/gsv-tilt.md)", pano.pano_id, pano.source, pano.extra.get("pitch_deg"), pano.extra.get("roll_deg"),
        )


def _one_pano(pano: Panorama, offsets: np.ndarray, out: Path, config: BuildConfig, cropper: Cropper, render):
    """Views of one panorama: ``(rows, None)``, or ``([], reason)`` when it must be skipped."""
    try:
        check_pano_id(pano.pano_id)
        yaws = np.mod(pano.heading_deg + offsets, 360.0)
        if render is not None:
            w, h = config.crop.size_px
            images = render(pano, yaws, size=(w, h), fov_deg=config.crop.fov_deg)
        else:
            image = pano.load_image()
            if is_blank_or_partial(image, max_blank_fraction=config.max_blank_fraction):
                return [], "black or partial panorama (failed stitch)"
            tilt = PanoTilt.from_extra(pano.extra) if config.level_panoramas else None
            if tilt is None and config.level_panoramas:
                _warn_rig_orientation(pano)
            images = cropper.crop_many(image, yaws, heading_deg=pano.heading_deg, tilt=tilt)
    except InputError as exc:
        return [], str(exc)
    rows = []
    for k, (offset, yaw) in enumerate(zip(offsets, yaws, strict=True)):
        view_id = f"{pano.pano_id}_{k:02d}"
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(images[k], cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
        if not ok:
            return [], f"cannot encode view {k} as JPEG"
        write_bytes_atomic(out / "images" / f"{view_id}.jpg", jpg.tobytes(), durable=False)
        row = {
            "view_id": view_id, "image": f"images/{view_id}.jpg", "source": pano.source, "pano_id": pano.pano_id,
            "capture_date": pano.capture_date or "", "lat": float(pano.lat), "lon": float(pano.lon),
            "heading_deg": float(round(yaw, 6)) % 360.0,  # 359.9999996 rounds to 360: wrap again
            "travel_heading_deg": float(pano.heading_deg),
            "yaw_offset_deg": float(offset), "pitch_deg": config.crop.pitch_deg, "fov_deg": config.crop.fov_deg,
        }
        for col in TRUE_POSE_COLUMNS:
            if col in pano.extra:
                row[col] = float(pano.extra[col])
        if "true_heading_deg" in row:  # the camera looks at the same offset from the true car heading
            row["true_heading_deg"] = float(np.mod(row["true_heading_deg"] + offset, 360.0))
        rows.append(row)
    return rows, None


def _label_rows(rows: list[dict[str, Any]], network: RoadNetwork | RegionalNetworks, config: BuildConfig) -> pd.DataFrame:
    columns = list(VIEW_COLUMNS) + [c for c in TRUE_POSE_COLUMNS if rows and c in rows[0]]
    views = pd.DataFrame(rows, columns=columns)
    if views.empty:
        return pd.DataFrame(columns=[*columns, *LABEL_COLUMNS])
    if isinstance(network, RegionalNetworks):
        labels = network.label(views, config.label)
    else:
        labels = label_views(network, views, config.label)
    table = pd.concat([views.reset_index(drop=True), labels.drop(columns="view_id").reset_index(drop=True)], axis=1)
    return table


def _finish(out: Path, meta: dict[str, Any], result: BuildResult, n_chunks: int, source: PanoramaSource) -> BuildResult:
    build = out / ".build"
    parts = [build / f"part-{k:06d}.parquet" for k in range(n_chunks)]  # not parts of a larger, older source
    tables = [pq.read_table(p) for p in parts]
    tables = [t for t in tables if t.num_rows] or tables[:1]
    views = pa.concat_tables(tables, promote_options="default").to_pandas() if tables else pd.DataFrame()
    views = _typed(views)
    if len(views) and views["view_id"].duplicated().any():  # a guard: the format promises unique ids
        first = views.loc[views["view_id"].duplicated(), "view_id"].iloc[0]
        raise InputError(f"the build produced view_id {first} twice; delete {build} and build again", path=out)
    skipped: list[tuple[str, str]] = []
    for p in (build / f"skipped-{k:06d}.json" for k in range(n_chunks)):
        skipped += [(s["pano_id"], s["reason"]) for s in json.loads(p.read_text(encoding="utf-8"))]
    if views.empty:  # not a dataset: say why, and keep no chunk, so a rerun after a fix builds afresh
        shutil.rmtree(build, ignore_errors=True)
        # nor this build's record: the corrected command (another --source, other options) would be
        # refused as "a dataset built with other arguments"; images/ holds only this build's files
        shutil.rmtree(out / "images", ignore_errors=True)
        (out / "dataset.json").unlink(missing_ok=True)
        unread = len(getattr(source, "skipped", ()))
        why = (f"all {len(skipped)} panoramas were skipped (first: {skipped[0][0]}: {skipped[0][1]})" if skipped
               else "the source gave no panoramas" + (f" ({unread} skipped while reading it: see the warnings)" if unread else ""))
        raise InputError(f"no views built: {why}", path=out)
    _remove_stray_images(out / "images", set(views["image"].astype(str)))
    with atomic_path(out / "views.parquet") as tmp:
        pq.write_table(pa.Table.from_pandas(views, preserve_index=False), tmp)
    with atomic_path(out / "skipped.csv") as tmp:
        pd.DataFrame(skipped, columns=["pano_id", "reason"]).to_csv(tmp, index=False)
    counts = {
        "panoramas": int(views["pano_id"].nunique()) if len(views) else 0,
        "views": int(len(views)),
        "skipped_panoramas": len(skipped),
        "status": {str(k): int(v) for k, v in views["status"].value_counts().sort_index().items()} if len(views) else {},
    }
    write_json_atomic(out / "dataset.json", {**meta, "state": "complete", "counts": counts})
    shutil.rmtree(out / ".build", ignore_errors=True)
    result.views, result.panoramas, result.skipped = counts["views"], counts["panoramas"], skipped
    return result


def _remove_stray_images(images: Path, keep: set[str]) -> None:
    """Delete every file under ``images`` no view names (``keep``: paths relative to the dataset).

    They are views of panoramas the source lost while a build was interrupted, of a panorama skipped
    after some of its views were written, and temporary files of image writes a kill cut short: the
    format holds one image per view, and a resumed build the same files as an uninterrupted one.
    """
    for path in sorted(images.rglob("*")):
        if path.is_file() and path.relative_to(images.parent).as_posix() not in keep:
            path.unlink(missing_ok=True)


_INT8 = ("drivable_heading", "intersection_ahead", "num_lanes", "wrong_way", "bike_lane")


def _typed(views: pd.DataFrame) -> pd.DataFrame:
    """Column types of docs/dataset-format.md, whatever the parts came back as."""
    if views.empty:
        return views
    out = views.copy()
    for col in ("view_id", "image", "source", "pano_id", "capture_date", "status", "reasons"):
        out[col] = out[col].astype("string")
    out["way_id"] = out["way_id"].astype("Int64")
    for col in _INT8:
        out[col] = out[col].astype("Int8")
    return out


def build_config_from_options(**overrides: Any) -> BuildConfig:
    """A :class:`BuildConfig` from keyword options, ``None`` meaning "default"."""
    base = BuildConfig()
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


def open_source(spec: str) -> PanoramaSource:
    """A panorama source from a command-line spec.

    ``DIR`` or ``local:DIR``: a folder of panoramas (GSV XML metadata, a
    ``panoramas.csv``/``.json`` sidecar as ``afford fetch`` writes, or XMP-tagged
    JPEGs); ``synth:MAP[?n=...&seed=...]``: the renderer over an OSM map.
    """
    from afford.imagery.local import LocalFolderSource

    if spec.startswith("synth:"):
        from afford.synth import source_from_spec

        return source_from_spec(spec)
    path = Path(spec.split(":", 1)[1] if spec.startswith("local:") else spec)
    if not path.is_dir():
        what = "is a file, not a panorama folder" if path.is_file() else "no such panorama folder"
        raise InputError(f"{what} (use a folder, local:DIR or synth:MAP): {spec}")
    return LocalFolderSource(path)
