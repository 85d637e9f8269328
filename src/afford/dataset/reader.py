"""Reading a dataset folder (docs/dataset-format.md) for training: validated views, labels, cached pixels.

* :func:`read_views` loads ``views.parquet`` and checks it is usable (one clear error per problem).
* :func:`label_arrays` turns the label columns into ``(values, known)`` float/bool arrays per task.
* :class:`ImageCache` decodes every usable view's JPEG ONCE (OpenCV) into a uint8 ``(N, 3, H, W)`` RGB
  array stored as a ``.npy`` memmap under ``DIR/.cache/``, so training epochs never decode JPEGs.
* :func:`resize_images` is the one resize used by the cache and at prediction time, so a model sees
  identically resized pixels in training and in use.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from afford._errors import DataNotFoundError, InputError
from afford._io import (
    exclusive_lock,
    remove_stale_temps,
    sha256_file,
    shared_lock,
    write_json_atomic,
)
from afford.label.affordances import BY_NAME, TASK_NAMES

REQUIRED_COLUMNS = ("view_id", "image", "status")
_CHUNK = 512  # images decoded between two progress records of a cache build


def read_views(
    dataset_dir: str | Path, *, tasks: tuple[str, ...] = TASK_NAMES, check_images: bool = True
) -> pd.DataFrame:
    """Load and validate ``dataset_dir/views.parquet``.

    Parameters
    ----------
    dataset_dir
        A dataset folder (``views.parquet`` + ``images/``).
    tasks
        Tasks whose label columns must be present.
    check_images
        Check that the image of every ``status == "ok"`` row exists.

    Returns
    -------
    All rows, in file order. Only ``status == "ok"`` rows carry labels; a null label is unknown.

    Raises
    ------
    DataNotFoundError
        The folder or ``views.parquet`` does not exist, or images are missing (how many and the first).
    InputError
        ``views.parquet`` cannot be read, lacks a required or label column, or a usable row holds a label
        value the format does not allow (-1 or 0 lanes for "unknown": unknown is null).
    """
    root = Path(dataset_dir)
    path = root / "views.parquet"
    if root.is_file():
        raise InputError("is a file; a dataset is a folder (DIR/images, DIR/views.parquet)", path=root)
    if not root.is_dir():
        raise DataNotFoundError("dataset folder does not exist", path=root)
    if not path.is_file():
        raise DataNotFoundError("no views.parquet here: not a dataset folder (afford build-dataset writes one)", path=root)
    views = read_parquet_file(path)
    needed = [*REQUIRED_COLUMNS, *(BY_NAME[t].column for t in tasks)]
    if "distance_to_intersection" in tasks:
        needed.append("intersection_ahead")
    missing = [c for c in dict.fromkeys(needed) if c not in views.columns]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)} (needed by tasks {', '.join(tasks)})", path=path)
    for col in ("view_id", "status"):
        nulls = views[col].isna()
        if nulls.any():
            raise InputError(f"{int(nulls.sum())} row(s) have no {col} (first: row {int(np.flatnonzero(nulls)[0])})", path=path)
    no_image = (views["status"] == "ok") & views["image"].isna()
    if no_image.any():
        first = views.loc[no_image, "view_id"].iloc[0]
        raise InputError(f"{int(no_image.sum())} usable (status ok) row(s) have no image (first: view {first})", path=path)
    dup = views["view_id"].duplicated()
    if dup.any():
        raise InputError(f"view_id is not unique: {int(dup.sum())} repeated (first: {views.loc[dup, 'view_id'].iloc[0]})", path=path)
    bad = [_out_of_range(views, t) for t in tasks]
    bad = [b for b in bad if b]
    if bad:  # an unknown label written as -1 (or 0 lanes) would be learnt as a value
        raise InputError(f"label values outside the format: {'; '.join(bad)}; an unknown label must be null "
                         "(docs/dataset-format.md)", path=path)
    if check_images:
        ok = views.loc[views["status"] == "ok", "image"].astype(str)
        absent = [p for p in ok if not (root / p).is_file()]
        if absent:
            raise DataNotFoundError(f"{len(absent)} of {len(ok)} images missing, first: {absent[0]}", path=root)
    return views


def read_parquet_file(path: str | Path) -> pd.DataFrame:
    """``pd.read_parquet(path)``; a corrupt or cut-short file is one :class:`InputError` naming it.

    Raises
    ------
    InputError
        The file cannot be read as Parquet.
    """
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise InputError(f"cannot read parquet: {exc}", path=path) from exc


_VALID = {  # task kind -> (test on the non-null values, what the format allows)
    "binary": (lambda v: v.isin([0, 1]), "0/1"),
    "ordinal": (lambda v: v.isin([1, 2, 3]), "1, 2 or 3"),
    "angle": (lambda v: (v > -180) & (v <= 180), "(-180, 180]"),
    "regression": (lambda v: np.isfinite(v) & (v >= 0), ">= 0"),
}


def _out_of_range(views: pd.DataFrame, task: str) -> str:
    """How many usable rows hold a value of ``task``'s column the format does not allow, and the first; or ''."""
    col = BY_NAME[task].column
    given = views.loc[views["status"] == "ok", col]
    given = given[given.notna()]
    values = pd.to_numeric(given, errors="coerce").astype("float64")
    test, allowed = _VALID[BY_NAME[task].kind]
    bad = values.isna() | ~test(values)
    if not bad.any():
        return ""
    first = bad.idxmax()
    return f"{int(bad.sum())} {col} not {allowed} (first: view {views.at[first, 'view_id']} = {given[first]})"


def views_hash(dataset_dir: str | Path) -> str:
    """SHA-256 (hex) of ``views.parquet``'s bytes: identifies the dataset version in configs and caches."""
    return sha256_file(Path(dataset_dir) / "views.parquet")


def images_fingerprint(dataset_dir: str | Path, views: pd.DataFrame) -> str:
    """SHA-256 (hex) of the build config (``dataset.json``) and every usable image's path, size and
    modification time: changes when images are rebuilt or edited in place although ``views.parquet``
    stays byte-identical (other crop settings, JPEG quality, faces blurred). One ``stat`` per image."""
    root = Path(dataset_dir)
    h = hashlib.sha256()
    meta = root / "dataset.json"
    h.update(meta.read_bytes() if meta.is_file() else b"-")
    for rel in views.loc[views["status"] == "ok", "image"].astype(str):
        try:
            st = (root / rel).stat()
            h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except FileNotFoundError:
            h.update(f"{rel}\0missing\n".encode())
    return h.hexdigest()


def label_arrays(views: pd.DataFrame, tasks: tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{task: (values float32 (N,), known bool (N,))}`` in label units.

    A label is known where it is not null and the row's ``status`` is ``ok``; the distance is known
    only where ``intersection_ahead == 1`` as well. Unknown values are 0 (but never rely on that).
    """
    ok = views["status"].eq("ok").fillna(False).to_numpy(dtype=bool)
    out = {}
    for t in tasks:
        col = pd.to_numeric(views[BY_NAME[t].column], errors="coerce").astype("float64")
        known = ok & col.notna().to_numpy()
        if t == "distance_to_intersection":
            ia = pd.to_numeric(views["intersection_ahead"], errors="coerce")
            known &= (ia == 1).fillna(False).to_numpy(dtype=bool)
        values = np.where(known, col.fillna(0.0).to_numpy(), 0.0).astype(np.float32)
        out[t] = (values, known)
    return out


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """Resize uint8 ``(N, 3, H, W)`` (or one ``(3, H, W)``) to ``size x size``: area when shrinking, linear when enlarging."""
    single = images.ndim == 3
    batch = images[None] if single else images
    if batch.shape[-2:] == (size, size):
        return images
    interp = cv2.INTER_AREA if min(batch.shape[-2:]) > size else cv2.INTER_LINEAR
    out = np.empty((batch.shape[0], batch.shape[1], size, size), np.uint8)
    for i, img in enumerate(batch):
        out[i] = cv2.resize(np.ascontiguousarray(img.transpose(1, 2, 0)), (size, size), interpolation=interp).transpose(2, 0, 1)
    return out[0] if single else out


def decode_image(path: Path, size: int | None = None) -> np.ndarray:
    """One JPEG/PNG -> uint8 ``(3, H, W)`` RGB, optionally resized.

    An unreadable, undecodable or truncated (JPEG without its end-of-image marker) file raises
    :class:`InputError` naming it.
    """
    from afford.imagery.base import decode_bgr
    from afford.imagery.local import jpeg_end

    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise InputError(f"cannot read image: {e.strerror or e}", path=path) from None
    if data[:2] == b"\xff\xd8" and jpeg_end(data) is None:  # OpenCV fills a cut-short JPEG with grey, silently
        raise InputError("truncated or not a JPEG: no end-of-image marker", path=path)
    bgr = decode_bgr(data)
    if bgr is None:
        raise InputError("cannot decode image", path=path)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)
    return rgb if size is None else resize_images(rgb, size)


class ImageCache:
    """Every ``status == "ok"`` view's image, decoded once into a uint8 ``(N, 3, S, S)`` RGB memmap.

    Row ``i`` of :attr:`array` is row ``i`` of :attr:`views` (the ok rows of ``views.parquet`` in file
    order). The file is ``<cache_dir>/images_<S>px_<hash>.npy``, keyed by the size and
    :func:`images_fingerprint` (dataset.json, and the ok rows' image paths in order with each file's
    size and mtime): other ok rows or a changed image build a new file (and delete the stale ones of
    that size that no other job is using or building), while a re-split, which changes only the split
    column, reuses it; concurrent jobs on one dataset take turns through a lock file, the later one
    reusing the earlier's, and a cache stays on disk while any :class:`ImageCache` holds it. The
    build writes a ``.partial`` file and records its progress every 512 images, so an interrupted build
    resumes where it stopped; the final name appears only when complete (rename).

    Parameters
    ----------
    dataset_dir
        The dataset folder.
    size
        Square side to resize to (the model's input size); ``None`` keeps the stored size, which must
        then be the same for all images.
    cache_dir
        Where the memmap lives; default ``dataset_dir/.cache``, or ``~/.cache/afford`` when the dataset
        folder is read-only; for a split copy (``afford split --into``), its dataset's.
    workers
        Decoding threads (OpenCV releases the GIL); default: the CPU count.
    progress
        Show a rich progress bar while building.
    """

    def __init__(
        self,
        dataset_dir: str | Path,
        *,
        size: int | None = None,
        views: pd.DataFrame | None = None,
        cache_dir: str | Path | None = None,
        workers: int | None = None,
        progress: bool = True,
    ):
        self.root = Path(dataset_dir)
        all_views = read_views(self.root, tasks=()) if views is None else views
        self.views = all_views[all_views["status"] == "ok"].reset_index(drop=True)
        # Keyed by what the pixels depend on: the ok rows' images in order and those files (edited or
        # rebuilt images are re-read), not the whole views.parquet, so a re-split (only the split column
        # changes) keeps the cache instead of decoding every image again.
        self.digest = images_fingerprint(self.root, all_views)
        if size is None:
            size = self._stored_size()
        self.size = int(size)
        self.path = _cache_dir(self.root, cache_dir) / f"images_{self.size}px_{self.digest[:16]}.npy"
        # Held shared for as long as this object lives (its DataLoader workers open the file by name):
        # a job that builds another version of this size deletes only versions nobody holds. Builders
        # take turns on a lock of their own, so one never waits for another's whole training.
        self._hold = shared_lock(self.path.with_name(self.path.name + ".lock"))
        try:
            if not self.path.is_file():
                with exclusive_lock(self.path.with_name(self.path.name + ".build.lock")):
                    if not self.path.is_file():  # the other job may have built it while we waited
                        self._build(workers or os.cpu_count() or 1, progress)
            self.array: np.ndarray = np.load(self.path, mmap_mode="r")
        except BaseException:  # an interrupted build (Ctrl-C in a notebook keeps this object alive): let go
            if self._hold is not None:
                self._hold.close()
            raise
        if self.array.shape != (len(self.views), 3, self.size, self.size):
            raise InputError(f"cache has shape {self.array.shape}, expected {(len(self.views), 3, self.size, self.size)}; delete it", path=self.path)

    def __len__(self) -> int:
        return len(self.views)

    def _stored_size(self) -> int:
        first = decode_image(self.root / self.views["image"].iloc[0]) if len(self.views) else np.zeros((3, 1, 1))
        if first.shape[1] != first.shape[2]:
            raise InputError(f"images are {first.shape[2]}x{first.shape[1]}, not square: pass a size", path=self.root)
        return int(first.shape[1])

    def _build(self, workers: int, progress: bool) -> None:
        partial = self.path.with_name(self.path.name + ".partial")
        record = self.path.with_name(self.path.name + ".progress.json")
        n, shape = len(self.views), (len(self.views), 3, self.size, self.size)
        done = 0
        remove_stale_temps(self.path.parent, (record.name,))  # a kill's, cut short while recording progress
        if partial.is_file() and record.is_file():
            state = json.loads(record.read_text())
            if state.get("shape") == list(shape):
                done = int(state["done"])
        arr = np.lib.format.open_memmap(partial, mode="r+" if done else "w+", dtype=np.uint8, shape=shape)
        paths = [self.root / p for p in self.views["image"].astype(str)]
        with _progress_bar(progress) as bar, ThreadPoolExecutor(workers) as pool:
            task = bar.add_task(f"caching {n} images at {self.size}px", total=n, completed=done)
            for start in range(done, n, _CHUNK):
                stop = min(start + _CHUNK, n)
                for j, img in enumerate(pool.map(lambda p: decode_image(p, self.size), paths[start:stop])):
                    arr[start + j] = img
                arr.flush()  # pixels on disk before the record says so
                write_json_atomic(record, {"shape": list(shape), "done": stop})
                bar.update(task, completed=stop)
        del arr
        os.replace(partial, self.path)
        record.unlink(missing_ok=True)
        self._remove_stale()

    def _remove_stale(self) -> None:
        """Delete other versions' caches of this size, and partial builds a kill left unfinished (a changed
        image or other ok rows never resume them: each holds the whole array's size), except those
        another job holds: a training still reading one, or a build still writing it."""
        versions: dict[str, list[Path]] = {}
        for suffix in (".npy", ".npy.partial", ".npy.progress.json"):
            for stale in self.path.parent.glob(f"images_{self.size}px_*{suffix}"):
                versions.setdefault(stale.name[: len(stale.name) - len(suffix)] + ".npy", []).append(stale)
        for name, files in versions.items():
            if name != self.path.name:
                # not where no lock can be had: nobody could then say the version is unused
                with exclusive_lock(self.path.with_name(name + ".lock"), wait=False, unlocked=False) as free:
                    for stale in files if free else ():
                        stale.unlink(missing_ok=True)


def _cache_dir(root: Path, cache_dir: str | Path | None) -> Path:
    images = root / "images"
    if cache_dir is None and images.is_symlink() and images.resolve().parent != root.resolve():
        # a split copy (afford split --into) links the dataset's images: its cache key is the dataset's
        # (same dataset.json, images and ok rows), so K folds share one cache instead of decoding K times
        return _cache_dir(images.resolve().parent, None)
    if cache_dir is not None:
        path = Path(cache_dir)
    elif os.access(root, os.W_OK):
        path = root / ".cache"
    else:
        tag = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:8]
        path = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "afford" / f"{root.resolve().name}-{tag}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _progress_bar(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        disable=not enabled, transient=True,
    )  # fmt: skip
