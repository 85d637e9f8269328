"""Reading images for inference and running a trained run over them, in label units.

Images are read with OpenCV and returned ``(3, H, W)`` uint8 RGB, then resized
to the run's input size with the training cache's resize. Predictions follow the
training contract: ``heading_angle`` degrees in (-180, 180],
``distance_to_intersection`` metres, ``num_lanes`` 1..3, binary tasks the
probability of class 1, plus ``num_lanes_proba`` ``(N, 3)``.

``afford predict RUN IMAGE...`` prints one JSON object per image, in the order given
(:func:`iter_predictions`)::

    {"path": "view.jpg",                       # the path as given on the command line
     "heading_angle": -12.3,                   # degrees, (-180, 180]
     "drivable_heading": 0.91,                 # binary tasks: probability of class 1
     "intersection_ahead": 0.22,
     "distance_to_intersection": 23.5,         # metres
     "num_lanes": 2,                           # int, 1..3 (3 = three or more)
     "wrong_way": 0.03, "bike_lane": 0.16,
     "num_lanes_proba": [0.1, 0.6, 0.3]}       # P(1), P(2), P(3 or more); only with num_lanes

Only the run's tasks appear (a run trained on some tasks has only their keys). A value the model
gives as NaN or infinite (a diverged run) is ``null``, so every line is valid JSON; so is
``num_lanes`` when its probabilities are.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from afford._errors import DataNotFoundError, InputError

PREDICT_CHUNK_IMAGES = 256  # images decoded and predicted at a time by iter_predictions (bounds the memory)


def read_image_chw(path: str | Path) -> np.ndarray:
    """One image file as ``(3, H, W)`` uint8 RGB (OpenCV, via the dataset reader's decoder).

    Raises :class:`DataNotFoundError` when the file is missing and
    :class:`InputError` when it is a folder or cannot be decoded.
    """
    from afford.dataset.reader import decode_image

    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not an image file; name the images in it (e.g. folder/*.jpg)", path=path)
    if not path.is_file():
        raise DataNotFoundError("image not found", path=path)
    return decode_image(path)


def _pool_map(fn, items: Sequence[Any], workers: int | None) -> list[Any]:
    import os
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers or os.cpu_count() or 1) as pool:
        return list(pool.map(fn, items))


def read_images(paths: Sequence[str | Path], *, workers: int | None = None) -> list[np.ndarray]:
    """:func:`read_image_chw` over many files in threads (OpenCV releases the GIL while decoding)."""
    return _pool_map(read_image_chw, paths, workers)


def check_images(paths: Sequence[str | Path], *, workers: int | None = None) -> None:
    """Decode every file once (in threads) and keep nothing: raises as :func:`read_image_chw` does."""
    _pool_map(lambda p: read_image_chw(p).shape, paths, workers)


def stack_for_run(run: Any, images: Sequence[np.ndarray]) -> np.ndarray:
    """Stack ``(3, H, W)`` uint8 images of any sizes into ``(N, 3, S, S)`` uint8 at the run's input size.

    Uses the training cache's resize (:func:`afford.dataset.reader.resize_images`), so pixels match
    what the model saw in training; ``Run.predict`` then finds them at its size already.
    """
    from afford.dataset.reader import resize_images

    return np.stack([resize_images(im, int(run.input_size)) for im in images])


def _check_batch_size(batch_size: int) -> None:
    if int(batch_size) < 1:
        raise InputError(f"batch size must be >= 1, got {batch_size}")


def predict_arrays(run: Any, images_nchw: np.ndarray, *, batch_size: int = 64) -> dict[str, np.ndarray]:
    """``run.predict`` on a ``(N, 3, H, W)`` uint8 batch; a missing task key is a bug of the run."""
    _check_batch_size(batch_size)
    out = run.predict(images_nchw, batch_size=batch_size)
    missing = [t for t in run.tasks if t not in out]
    if missing:
        raise RuntimeError(f"Run.predict returned no {missing}")
    return {k: np.asarray(v) for k, v in out.items()}


def iter_predictions(
    run: Any, paths: Sequence[str | Path], *, batch_size: int = 64, chunk_images: int = PREDICT_CHUNK_IMAGES,
    workers: int | None = None,
) -> Iterator[dict[str, Any]]:
    """Every task's prediction for each image file, as JSON-ready dicts in label units (schema: module docstring).

    Works through ``chunk_images`` files at a time, each resized to the run's input size as soon as
    it is decoded, so memory stays bounded however many files are given and rows come out as their
    chunk is done. A bad file raises when its chunk is reached (:func:`check_images` first to fail
    before any work).
    """
    from afford.dataset.reader import resize_images

    _check_batch_size(batch_size)
    size = int(run.input_size)
    paths = list(paths)
    step = max(int(chunk_images), 1)
    for start in range(0, len(paths), step):
        chunk = paths[start : start + step]
        images = np.stack(_pool_map(lambda p: resize_images(read_image_chw(p), size), chunk, workers))
        preds = predict_arrays(run, images, batch_size=batch_size)
        for i, p in enumerate(chunk):
            row: dict[str, Any] = {"path": str(p)}
            for task in run.tasks:
                v = float(preds[task][i])
                row[task] = None if not np.isfinite(v) else int(v) if task == "num_lanes" else v
            if "num_lanes_proba" in preds:
                proba = preds["num_lanes_proba"][i]
                row["num_lanes_proba"] = [float(x) if np.isfinite(x) else None for x in proba]
                if not np.isfinite(proba).all():  # the int64 class of NaN logits is a made-up 1
                    row["num_lanes"] = None
            yield row


def predict_images(run: Any, paths: Sequence[str | Path], *, batch_size: int = 64) -> list[dict[str, Any]]:
    """Every task's prediction for each image file, as JSON-ready dicts in label units.

    All files are checked first, so a bad one fails before any prediction is made; then
    :func:`iter_predictions`.
    """
    check_images(paths)
    return list(iter_predictions(run, paths, batch_size=batch_size))
