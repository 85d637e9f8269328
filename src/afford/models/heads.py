"""Task heads: how many outputs each affordance gets, its masked loss, and decoding to label units.

Two loss modes:

``default`` (ours)
    * ``heading_angle`` (angle): two outputs ``(sin, cos)``; loss = squared error to the unit vector
      ``(sin t, cos t)``, which is wrap-aware (179 deg and -179 deg are 2 deg apart); decoded with ``atan2``.
    * ``distance_to_intersection`` (regression): one output, the distance standardised with the training
      set's mean and standard deviation (buffers saved in the state dict); Huber loss (SmoothL1, beta 1).
    * ``num_lanes`` (ordinal): three logits, cross-entropy, decoded to the median of the predicted
      distribution in 1..3 (the smallest class whose cumulative probability reaches 0.5): the decision
      with the least expected absolute error, which is what the lanes MAE scores. The argmax (best for
      accuracy alone) differs only when no class holds half the mass, e.g. ``(0.45, 0.35, 0.20)``: argmax
      says 1 lane, the median 2, whose expected error is 0.65 lanes against 0.75.
    * binary tasks: one logit, BCE-with-logits, decoded to the probability of class 1.

``paper`` (Sun et al., Sec. IV: one output per task)
    * angle, regression and ordinal tasks: one linear output, MSE on the raw label value (degrees, metres,
      lanes); heading is NOT wrap-aware, as in the paper; lanes decode by rounding and clipping to 1..3.
    * binary tasks: one output, sigmoid + BCE (computed as BCE-with-logits, the same function, stabler).

Label smoothing (``label_smoothing=eps``, a training option, 0 by default): the binary targets become
``eps/2`` and ``1 - eps/2`` and the lanes' cross-entropy spreads ``eps`` over the three classes, so a
head cannot grow arbitrarily confident on a small training set (the validation loss of an
overconfident head grows without bound; a smoothed one's per-sample loss stays below about
``-log(eps/3)``). Regression and ``paper``-mode lanes are unaffected.

Every loss is masked: a target whose ``known`` flag is False contributes nothing, neither to the value
nor to the gradients, whatever garbage (NaN, 1e9) sits in it. Each task's loss is the mean over the known
samples of the batch (0 when none is known).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from afford._errors import InputError
from afford.label.affordances import BY_NAME, NUM_LANES_CLASSES

LossMode = Literal["default", "paper"]
LOSS_MODES: tuple[str, ...] = ("default", "paper")


def check_loss_mode(loss: str) -> LossMode:
    """Return ``loss`` if it is a known mode, else raise :class:`InputError` listing them."""
    if loss not in LOSS_MODES:
        raise InputError(f"unknown loss mode {loss!r}; choose from: {', '.join(LOSS_MODES)}")
    return loss  # type: ignore[return-value]


def head_dims(tasks: tuple[str, ...], loss: str) -> dict[str, int]:
    """Number of raw outputs of each task's head (``paper``: 1 each)."""
    check_loss_mode(loss)
    if loss == "paper":
        return {t: 1 for t in tasks}
    per_kind = {"angle": 2, "regression": 1, "ordinal": len(NUM_LANES_CLASSES), "binary": 1}
    return {t: per_kind[BY_NAME[t].kind] for t in tasks}


class Heads(nn.Module):
    """One small head per task on a shared feature vector, plus the losses and decoding of those heads.

    Parameters
    ----------
    in_features
        Length of the trunk's feature vector ``(N, in_features)``.
    tasks
        Task names (``afford.label.affordances.TASK_NAMES`` order).
    loss
        ``default`` or ``paper`` (see the module docstring).
    hidden
        Width of one hidden layer (Linear + ReLU) in each head; 0 for a single Linear layer.
    """

    def __init__(self, in_features: int, tasks: tuple[str, ...], loss: str, *, hidden: int = 0):
        super().__init__()
        self.tasks = tuple(tasks)
        self.loss_mode = check_loss_mode(loss)
        self.dims = head_dims(self.tasks, loss)
        layers = {}
        for t, d in self.dims.items():
            if hidden:
                layers[t] = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, d))
            else:
                layers[t] = nn.Linear(in_features, d)
        self.layers = nn.ModuleDict(layers)
        # Standardisation of the distance target (default mode); set from the training set before training.
        self.register_buffer("dist_mean_m", torch.tensor(15.0))
        self.register_buffer("dist_std_m", torch.tensor(10.0))

    def forward(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """``(N, F)`` features -> ``{task: (N, dims[task])}`` raw outputs (logits, unnormalised values)."""
        return {t: head(features) for t, head in self.layers.items()}

    def set_target_stats(self, *, dist_mean_m: float, dist_std_m: float) -> None:
        """Store the training set's distance mean and standard deviation (metres) used to standardise it."""
        self.dist_mean_m.fill_(float(dist_mean_m))
        self.dist_std_m.fill_(max(float(dist_std_m), 1e-3))

    def loss(
        self,
        outputs: dict[str, torch.Tensor],
        targets: dict[str, torch.Tensor],
        known: dict[str, torch.Tensor],
        *,
        label_smoothing: float = 0.0,
    ) -> dict[str, torch.Tensor]:
        """Masked loss of each task, a scalar each.

        Parameters
        ----------
        outputs
            ``forward``'s raw outputs.
        targets
            ``{task: (N,) float}`` in label units (degrees, metres, lanes 1..3, 0/1); unknown entries may hold anything.
        known
            ``{task: (N,) bool}``, True where the label is known.
        label_smoothing
            ``eps`` in [0, 0.5) for the binary and lanes classification losses (module docstring).
        """
        eps = float(label_smoothing)
        return {t: self._task_loss(t, outputs[t].float(), targets[t], known[t], eps) for t in self.tasks}

    def _task_loss(self, task: str, out: torch.Tensor, target: torch.Tensor, known: torch.Tensor, eps: float) -> torch.Tensor:
        # Zero the unknown targets BEFORE any arithmetic: where() alone would still let a NaN target
        # poison the gradient (0 * NaN), so garbage must never reach the loss function.
        target = torch.where(known, target.to(out.dtype), torch.zeros_like(target, dtype=out.dtype))
        per_sample = self._per_sample(BY_NAME[task].kind, out, target, eps)
        per_sample = torch.where(known, per_sample, torch.zeros_like(per_sample))
        return per_sample.sum() / known.sum().clamp(min=1)

    def _per_sample(self, kind: str, out: torch.Tensor, target: torch.Tensor, eps: float) -> torch.Tensor:
        if kind == "binary":
            smoothed = target * (1.0 - eps) + 0.5 * eps
            return F.binary_cross_entropy_with_logits(out[:, 0], smoothed, reduction="none")
        if self.loss_mode == "paper":
            return (out[:, 0] - target) ** 2
        if kind == "angle":
            rad = target * (math.pi / 180.0)
            unit = torch.stack([torch.sin(rad), torch.cos(rad)], dim=1)
            return ((out - unit) ** 2).sum(dim=1)
        if kind == "regression":
            z = (target - self.dist_mean_m) / self.dist_std_m
            return F.smooth_l1_loss(out[:, 0], z, reduction="none", beta=1.0)
        classes = (target.round().long() - 1).clamp(0, len(NUM_LANES_CLASSES) - 1)
        return F.cross_entropy(out, classes, reduction="none", label_smoothing=eps)

    @torch.no_grad()
    def decode(self, outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw outputs -> predictions in label units.

        ``heading_angle`` degrees in (-180, 180]; ``distance_to_intersection`` metres (>= 0); ``num_lanes`` int64
        in 1..3 plus ``num_lanes_proba`` ``(N, 3)`` (one-hot of the rounded value in ``paper`` mode;
        NaN where the output is not finite, a diverged model); binary tasks the probability of class 1.
        """
        pred: dict[str, torch.Tensor] = {}
        for t in self.tasks:
            out, kind = outputs[t].float(), BY_NAME[t].kind
            if kind == "binary":
                pred[t] = torch.sigmoid(out[:, 0])
            elif kind == "angle":
                deg = out[:, 0] if self.loss_mode == "paper" else torch.rad2deg(torch.atan2(out[:, 0], out[:, 1]))
                wrapped = 180.0 - torch.remainder(180.0 - deg, 360.0)  # float32 can round 180 + eps to -180
                pred[t] = torch.where(wrapped <= -180.0, wrapped + 360.0, wrapped)
            elif kind == "regression":
                metres = out[:, 0] if self.loss_mode == "paper" else out[:, 0] * self.dist_std_m + self.dist_mean_m
                pred[t] = metres.clamp(min=0.0)  # a distance ahead is never negative
            else:
                n = len(NUM_LANES_CLASSES)
                if self.loss_mode == "paper":
                    # A NaN cast to int64 is no class at all (one_hot raises): such a row gets NaN
                    # probabilities, as a diverged default-mode head's softmax gives.
                    finite = torch.isfinite(out[:, 0])
                    cls = torch.where(finite, out[:, 0], 1.0).round().clamp(1, n).long() - 1
                    proba = torch.where(finite[:, None], F.one_hot(cls, n).float(), float("nan"))
                else:
                    proba = torch.softmax(out, dim=1)
                    cls = (proba.cumsum(dim=1) < 0.5).sum(dim=1).clamp(max=n - 1)
                pred[t] = cls + 1
                pred[f"{t}_proba"] = proba
        return pred
