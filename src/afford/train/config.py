"""The frozen configuration of one training run, written to ``RUN/config.json`` and checked on resume."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from afford import __version__
from afford._errors import InputError
from afford._io import write_json_atomic
from afford.label.affordances import TASK_NAMES, parse_tasks
from afford.models import LOSS_MODES, model_entry

AUGMENT_MODES: tuple[str, ...] = ("label-safe", "paper", "none")
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
# Fields that may change when a run is resumed (they do not change what is being trained; ``init_from``
# only seeds a run's first step, and older runs stored it relative to the folder they were started in).
RESUMABLE_FIELDS = frozenset(
    {"epochs", "max_minutes", "workers", "device", "compile", "checkpoint_minutes", "checkpoint_every", "afford_version",
     "init_from"}
)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run. Defaults are the paper's (Sun et al., Sec. IV).

    Attributes
    ----------
    model
        Registered model name (``afford.models.list_models()``).
    tasks
        Task names, canonical order.
    input_size
        Square input side, pixels; ``None`` = the model's native size (resolved before the run starts).
    loss
        ``default`` (wrap-aware heading, standardised Huber distance, 3-way lanes) or ``paper`` (one output
        per task, MSE on raw values, sigmoid + BCE for classes).
    augment
        ``label-safe`` (photometric + exact camera roll), ``paper`` (Keras ImageDataGenerator: rotation 22,
        shifts 0.2, shear 0.2, zoom 0.2; corrupts heading labels as the paper did) or ``none``.
    single_task
        One model per task (the paper's setup): ``RUN/<task>/`` sub-runs; else one multi-task model.
    epochs, batch_size, lr
        50, 32, 1e-4 (global batch: split across processes under ``torchrun``).
    l2
        Keras ``kernel_regularizer=l2(l2)`` on conv and dense kernels: adds ``l2 * sum(w**2)`` to the loss,
        applied exactly as RMSprop weight decay ``2 * l2`` on those kernels only.
    rmsprop_rho, rmsprop_eps
        Keras RMSprop defaults (0.9, 1e-7), not PyTorch's (0.99, 1e-8); eps is added to ``sqrt(v)``
        as in standalone Keras 2.x (tf.keras and Keras 3 add it inside the root: docs/training.md).
    label_smoothing
        ``eps`` for the binary and lanes classification losses while training (0: none; see
        ``afford.models.heads``). Validation always scores the unsmoothed loss, so best-checkpoint
        selection compares runs with and without it on the same footing.
    precise_bn
        Before every validation, recompute each BatchNorm's running statistics from this many batches
        of (un-augmented) training images with the current weights (0: off, the paper's way).
        Weights are unaffected; see :mod:`afford.train.precise_bn`.
    seed
        Seeds initialisation, the epoch shuffles and every step's augmentation/dropout.
    deterministic
        ``torch.use_deterministic_algorithms`` and no cuDNN autotuning.
    device
        ``auto`` (CUDA if present), ``cpu`` or ``cuda``. Tensors are channels_last on both.
    compile
        ``torch.compile`` the model.
    precision
        ``auto`` (bf16 autocast on CUDA and on CPUs with native bf16, AVX512-BF16 or AMX; else fp32),
        ``fp32`` or ``bf16``; resolved before the run starts and recorded. Weights and losses stay fp32.
    max_minutes
        Wall-time bound of the run (``None``: none); it stops at a step boundary, validates, writes best/last.
    workers
        DataLoader worker processes reading batches from the image cache (0: in the main process).
    checkpoint_minutes, checkpoint_every
        Mid-epoch checkpoint every so many minutes and/or optimizer steps (0: off).
    init_from
        A run folder (its ``best.pt``) or checkpoint file whose model weights start this run:
        fine-tuning, e.g. on real views after pre-training on rendered ones. Same model, tasks,
        input size and loss mode; the optimizer starts fresh and the distance target is
        re-standardised on this dataset. Empty: random initialisation.
    dataset, dataset_hash, afford_version
        Filled in by ``train``: the dataset folder, SHA-256 of its views.parquet, and the afford version.
    """

    model: str = "afford-net"
    tasks: tuple[str, ...] = TASK_NAMES
    input_size: int | None = None
    loss: str = "default"
    augment: str = "label-safe"
    single_task: bool = False
    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-4
    l2: float = 1e-4
    rmsprop_rho: float = 0.9
    rmsprop_eps: float = 1e-7
    label_smoothing: float = 0.0
    precise_bn: int = 0
    seed: int = 0
    deterministic: bool = False
    device: str = "auto"
    compile: bool = False
    precision: str = "auto"
    max_minutes: float | None = None
    workers: int = 0
    checkpoint_minutes: float = 10.0
    checkpoint_every: int = 0
    init_from: str = ""
    dataset: str = ""
    dataset_hash: str = ""
    afford_version: str = field(default=__version__)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", parse_tasks(self.tasks))
        model_entry(self.model)  # unknown model -> InputError listing the available ones
        checks = [
            (self.loss in LOSS_MODES, f"loss must be one of {', '.join(LOSS_MODES)}, got {self.loss!r}"),
            (self.augment in AUGMENT_MODES, f"augment must be one of {', '.join(AUGMENT_MODES)}, got {self.augment!r}"),
            (self.device in DEVICES, f"device must be one of {', '.join(DEVICES)}, got {self.device!r}"),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}"),
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.batch_size >= 1, f"batch size must be >= 1, got {self.batch_size}"),
            (0 < self.lr < math.inf, f"learning rate must be finite and > 0, got {self.lr}"),
            (self.l2 >= 0, f"l2 must be >= 0, got {self.l2}"),
            (0 <= self.label_smoothing < 0.5, f"label smoothing must be in [0, 0.5), got {self.label_smoothing}"),
            (self.precise_bn >= 0, f"precise BN batches must be >= 0, got {self.precise_bn}"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
            (self.max_minutes is None or self.max_minutes > 0, f"max minutes must be > 0, got {self.max_minutes}"),
            (self.checkpoint_minutes >= 0, f"checkpoint minutes must be >= 0 (0: off), got {self.checkpoint_minutes}"),
            (self.checkpoint_every >= 0, f"checkpoint every must be >= 0 steps (0: off), got {self.checkpoint_every}"),
            (0 <= self.seed < 2**64, f"seed must be an integer in 0 .. 2**64 - 1 (torch's range), got {self.seed!r}"),
            (self.input_size is None or self.input_size >= 32, f"input size must be >= 32, got {self.input_size}"),
        ]
        bad = [msg for ok, msg in checks if not ok]
        if bad:
            raise InputError("; ".join(bad))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["tasks"] = list(self.tasks)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str | Path | None = None) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InputError` (a config from another version)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"unknown config key(s) {', '.join(unknown)}", path=where)
        try:
            return cls(**{**d, "tasks": tuple(d.get("tasks", TASK_NAMES))})
        except InputError as exc:  # a bad value (another version's model name...): say which file holds it
            if exc.path is not None or where is None:
                raise
            raise InputError(exc.reason, path=where) from None

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        """Read a ``config.json`` written by :meth:`save`."""
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()), where=path)
        except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as exc:
            raise InputError(f"not a training config: {exc}", path=path) from exc

    def save(self, path: str | Path) -> None:
        """Write as JSON atomically."""
        write_json_atomic(path, self.to_dict())

    def differences(self, other: TrainConfig, *, ignore: frozenset[str] = RESUMABLE_FIELDS) -> list[str]:
        """``"field: mine != other's"`` for every differing field not in ``ignore``."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if k not in ignore and a[k] != b[k]]
