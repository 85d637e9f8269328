"""CNNs that predict the affordances from one image, behind a timm-like registry.

Entry point: :func:`create_model`. Every model takes float images ``(N, 3, H, W)`` in [0, 1] (RGB,
``H == W == input_size``) and returns ``{task: raw head output}``; ``model.decode`` turns those into
label units and ``model.loss`` gives the masked per-task losses (:mod:`afford.models.heads`).

Registered: ``paper`` (Sun et al. Sec. IV), ``seff-alexnet`` (Seff & Xiao's AlexNet, from scratch),
``afford-net`` (ours, far cheaper).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from afford.models import affordnet as _affordnet  # noqa: F401  (registers afford-net)
from afford.models import paper as _paper  # noqa: F401  (registers paper)
from afford.models import seff as _seff  # noqa: F401  (registers seff-alexnet)
from afford.models._base import AffordanceModel
from afford.models._registry import (
    ModelEntry,
    create_model,
    list_models,
    model_entry,
    register_model,
)
from afford.models.heads import LOSS_MODES, Heads, head_dims

__all__ = [
    "LOSS_MODES",
    "AffordanceModel",
    "Heads",
    "ModelEntry",
    "ModelStats",
    "count_parameters",
    "create_model",
    "forward_gflops",
    "head_dims",
    "list_models",
    "model_entry",
    "model_stats",
    "register_model",
]


def count_parameters(model: torch.nn.Module) -> int:
    """Number of trainable parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def forward_gflops(model: AffordanceModel, input_size: int | None = None) -> float:
    """Forward GFLOPs of ONE image (multiply and add counted separately: 2 per MAC).

    Counted by ``torch.utils.flop_counter`` (convolutions and matrix products, the bulk of the work)
    on a batch of 2 in eval mode, divided by 2. ``input_size`` (square side in pixels, at least the
    model's ``min_input_size``; default the model's own) other than the model's is counted on a copy
    of the same architecture built at that size on the meta device, since the dense layers after a
    flatten fit one input size only.
    """
    from torch.utils.flop_counter import FlopCounterMode

    size = model.input_size if input_size is None else int(input_size)
    if size != model.input_size:
        with torch.device("meta"):
            model = create_model(model.registry_name, tasks=model.tasks, input_size=size, loss=model.loss_mode,
                                 **model.factory_kwargs)  # fmt: skip
    device = next(model.parameters()).device  # a model built on the meta device is counted without computing
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(torch.zeros(2, 3, size, size, device=device))
    finally:
        model.train(was_training)
    return counter.get_total_flops() / 2 / 1e9


@dataclass(frozen=True)
class ModelStats:
    """Size of a model at an input size: trainable parameters and forward GFLOPs per image."""

    name: str
    input_size: int
    parameters: int
    gflops: float
    note: str


def model_stats(name: str, *, tasks=("heading_angle",), input_size: int | None = None, loss: str = "default") -> ModelStats:
    """Parameters and forward GFLOPs of registered model ``name`` (default: one task, native input size)."""
    entry = model_entry(name)
    with torch.device("meta"):  # shapes only: no memory, no initialisation cost
        model = create_model(name, tasks=tasks, input_size=input_size, loss=loss)
    return ModelStats(name, model.input_size, count_parameters(model), forward_gflops(model), entry.note)
