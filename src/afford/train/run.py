"""Run folders and checkpoints: what ``afford train`` writes and what evaluation loads.

A run folder ``RUN/`` holds::

    config.json    the frozen TrainConfig (model, tasks, input_size, loss, dataset + views.parquet hash...)
    best.pt        checkpoint with the lowest validation loss at an epoch's end or a --max-minutes stop (a Ctrl-C: first epoch only)
    last.pt        the latest state (epoch end, mid-epoch checkpoint, or where --max-minutes stopped)
    metrics.csv    one row per (epoch, split): per-task losses and their total
    tb/            TensorBoard events

A checkpoint is a dict: ``model`` (state_dict), ``optimizer``, ``epoch`` (epochs completed),
``batch_in_epoch`` (batches of the next epoch already done), ``step`` (optimizer steps), ``rng``,
``config``, ``history`` (the metrics rows), ``best_val``, ``epoch_sums``. It loads with
``torch.load(weights_only=True)``.

A single-task run (``--single-task``, the paper's one-model-per-affordance setup) is ``RUN/config.json``
with ``single_task: true`` plus one complete sub-run per task in ``RUN/<task>/``; :func:`load_run`
on ``RUN`` combines them into one :class:`Run` whose model is a :class:`TaskEnsemble`.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_open
from afford.dataset.reader import resize_images
from afford.models import AffordanceModel, create_model
from afford.train.config import TrainConfig

log = logging.getLogger(__name__)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file, fsync, then rename: a kill (or an OS crash) at any moment leaves the old or the new file."""
    with atomic_open(path, "wb") as f:
        torch.save(state, f)


def load_checkpoint(path: str | Path, *, config: TrainConfig | None = None) -> dict[str, Any]:
    """Load a checkpoint on the CPU; with ``config``, check it was made for the same model and tasks.

    Raises
    ------
    DataNotFoundError
        No such file.
    InputError
        Not a checkpoint, or one from another model / other tasks (naming both).
    """
    path = Path(path)
    if not path.is_file():
        raise DataNotFoundError("no such checkpoint", path=path)
    try:
        with warnings.catch_warnings():  # torch warns (two lines) about foreign pickles before it fails
            warnings.simplefilter("ignore", UserWarning)
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt or foreign pickle
        raise InputError(f"not an afford checkpoint ({_load_failure(exc)})", path=path) from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise InputError("not an afford checkpoint (no 'model'/'config' entries)", path=path)
    missing = [k for k in ("epoch", "step") if k not in ckpt]
    if missing:
        raise InputError(f"not an afford checkpoint (no {', '.join(map(repr, missing))})", path=path)
    if not isinstance(ckpt["model"], dict):
        raise InputError("not an afford checkpoint (its 'model' is not a state dict)", path=path)
    if config is not None:
        check_compatible(TrainConfig.from_dict(ckpt["config"], where=path), config, where=path)
    return ckpt


def load_weights(model: nn.Module, ckpt: dict[str, Any], *, where: str | Path) -> None:
    """``model.load_state_dict(ckpt["model"])``, with weights that do not fit (missing, extra or
    mis-shaped tensors: another afford version's model) one :class:`InputError` naming ``where``."""
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError, ValueError) as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        raise InputError(f"the checkpoint's weights do not fit this afford's model ({first[:300]})", path=where) from None


def _load_failure(exc: Exception) -> str:
    """One line for why ``torch.load`` failed: its message spans paragraphs, and its weights-only
    preamble advises loading with ``weights_only=False`` (arbitrary code) as the likely fix."""
    text = str(exc)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    return line.split(". ")[0].rstrip(".") if line else type(exc).__name__


def check_compatible(found: TrainConfig, expected: TrainConfig, *, where: str | Path) -> None:
    """Raise :class:`InputError` naming both sides when model, tasks, input size or loss mode differ."""
    for name in ("model", "tasks", "input_size", "loss"):
        a, b = getattr(found, name), getattr(expected, name)
        if a != b:
            show = (lambda v: ",".join(v)) if name == "tasks" else repr
            raise InputError(f"checkpoint is for {name} {show(a)} but the run expects {name} {show(b)}", path=where)


def build_model(config: TrainConfig) -> AffordanceModel:
    """The model a config describes (untrained)."""
    return create_model(config.model, tasks=config.tasks, input_size=config.input_size, loss=config.loss)


class TaskEnsemble(nn.Module):
    """Several single-task models behind the one-model interface: ``forward``/``decode`` merge their dicts."""

    def __init__(self, models: dict[str, AffordanceModel]):
        super().__init__()
        self.members = nn.ModuleDict(models)
        first = next(iter(models.values()))
        self.name, self.loss_mode, self.input_size = first.name, first.loss_mode, first.input_size
        self.tasks = tuple(models)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {t: m(x)[t] for t, m in self.members.items()}

    def decode(self, outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        pred: dict[str, torch.Tensor] = {}
        for t, m in self.members.items():
            pred.update(m.decode({t: outputs[t]}))
        return pred


@dataclass
class Run:
    """A trained run loaded for inference (CPU, eval mode).

    Attributes
    ----------
    model
        An :class:`AffordanceModel` (or :class:`TaskEnsemble` for a single-task run).
    config
        The run's :class:`TrainConfig`.
    tasks
        Task names the model predicts.
    path
        The run folder.
    epoch, step
        Of the loaded checkpoint (the smallest over the members of a single-task run).
    """

    model: nn.Module
    config: TrainConfig
    tasks: tuple[str, ...]
    path: Path
    epoch: int = 0
    step: int = 0

    @property
    def input_size(self) -> int:
        return int(self.model.input_size)

    def preprocess(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 ``(N, 3, H, W)`` RGB at any size -> float ``(N, 3, S, S)`` in [0, 1] at the model's size.

        Resizes exactly as the training cache did (:func:`afford.dataset.reader.resize_images`).
        """
        arr = images.numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
        if arr.ndim != 4 or arr.shape[1] != 3 or arr.dtype != np.uint8:
            raise InputError(f"expected uint8 images (N, 3, H, W), got {arr.dtype} {tuple(arr.shape)}")
        return torch.from_numpy(resize_images(arr, self.input_size)).float().div_(255.0)

    @torch.no_grad()
    def predict(self, images: np.ndarray | torch.Tensor, batch_size: int = 64) -> dict[str, np.ndarray]:
        """Predict every task for uint8 ``(N, 3, H, W)`` RGB images, IN LABEL UNITS.

        Returns
        -------
        ``heading_angle`` degrees in (-180, 180]; ``distance_to_intersection`` metres; ``num_lanes`` int
        1..3 and ``num_lanes_proba`` ``(N, 3)``; binary tasks the probability of class 1 in [0, 1].
        """
        if int(batch_size) < 1:
            raise InputError(f"batch size must be >= 1, got {batch_size}")
        parts: list[dict[str, torch.Tensor]] = []
        for start in range(0, len(images), batch_size):
            x = self.preprocess(images[start : start + batch_size])
            parts.append(self.model.decode(self.model(x)))
        if not parts:
            parts.append(self.model.decode(self.model(torch.zeros(0, 3, self.input_size, self.input_size))))
        return {k: torch.cat([p[k] for p in parts]).numpy() for k in parts[0]}


def check_run_dir(run_dir: str | Path) -> Path:
    """``run_dir`` as a :class:`~pathlib.Path` if it is a folder; else one clear error (before slow work)."""
    root = Path(run_dir)
    if root.is_file():
        raise InputError("is a file, not a training run folder (name the folder `afford train --out` wrote)", path=root)
    if not root.is_dir():
        raise DataNotFoundError("no such run folder (train one with `afford train`)", path=root)
    return root


def load_run(run_dir: str | Path, which: str = "best") -> Run:
    """Load ``RUN/<which>.pt`` (``best`` or ``last``) for inference: CPU, eval mode.

    A single-task parent folder loads every ``RUN/<task>/`` sub-run into one :class:`Run`.

    Raises
    ------
    DataNotFoundError
        No ``config.json`` or no such checkpoint.
    InputError
        The checkpoint was made for another model or other tasks than ``config.json`` says.
    """
    root = Path(run_dir)
    if which not in ("best", "last"):
        raise InputError(f"which must be 'best' or 'last', got {which!r}")
    if not (root / "config.json").is_file():
        raise DataNotFoundError("no config.json here: not a training run folder", path=root)
    config = TrainConfig.load(root / "config.json")
    if config.single_task and len(config.tasks) > 1:
        # A run's deadline (--max-minutes) can end before the later tasks start: load those that did.
        # A sub-run killed before its first checkpoint has a config.json and no checkpoint: skip it too.
        started = [t for t in config.tasks if (root / t / f"{which}.pt").is_file()]
        if not started:
            raise DataNotFoundError(f"no sub-run of {', '.join(config.tasks)} has a {which}.pt here", path=root)
        missing = [t for t in config.tasks if t not in started]
        if missing:
            log.warning("%s: %s has no %s.pt (never started: the run's time limit ended first, or "
                        "stopped before its first checkpoint); loading %s", root, ", ".join(missing),
                        which, ", ".join(started))
        members = {t: load_run(root / t, which) for t in started}
        ensemble = TaskEnsemble({t: r.model for t, r in members.items()}).eval()
        return Run(ensemble, config, tuple(started), root, min(r.epoch for r in members.values()),
                   min(r.step for r in members.values()))
    ckpt = load_checkpoint(root / f"{which}.pt", config=config)
    model = build_model(config)
    load_weights(model, ckpt, where=root / f"{which}.pt")
    return Run(model.eval(), config, config.tasks, root, int(ckpt["epoch"]), int(ckpt["step"]))
