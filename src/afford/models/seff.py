"""``seff-alexnet``: the Caffe AlexNet that Seff & Xiao (2016) fine-tuned, trained here FROM SCRATCH.

Krizhevsky / BVLC Caffe layout: conv 11x11 stride 4, 96 + ReLU + LRN(5, 1e-4, 0.75) + max pool 3/2;
conv 5x5 pad 2, 256, groups 2 + ReLU + LRN + pool; conv 3x3 384; conv 3x3 384 groups 2; conv 3x3 256
groups 2 (each + ReLU); pool; fc 4096 + ReLU + dropout 0.5; fc 4096 + ReLU + dropout 0.5; one head per
task. Pooling rounds up like Caffe's (exact at 227: 55 -> 27 -> 13 -> 6, 9,216 features).

Seff & Xiao started from Places-CNN weights; those cannot be obtained here, so this model trains from
scratch (Kaiming-normal initialisation) and its numbers are NOT a reproduction of their fine-tuned
results. L2 applies to the conv and fc kernels.
"""

from __future__ import annotations

from torch import nn

from afford.models._base import AffordanceModel, pooled_size
from afford.models._registry import register_model
from afford.models.heads import Heads


def _lrn() -> nn.Module:
    return nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)  # Caffe: alpha is divided by size, as here


def _pool() -> nn.Module:
    return nn.MaxPool2d(3, stride=2, ceil_mode=True)


@register_model("seff-alexnet", input_size=227, note="Seff & Xiao AlexNet, FROM SCRATCH (no Places weights)",
                min_input_size=39)  # below, its last pooling has no output
def seff_alexnet(*, tasks: tuple[str, ...], input_size: int, loss: str, dropout: float = 0.5) -> AffordanceModel:
    """Caffe AlexNet as fine-tuned by Seff & Xiao, trained from scratch (their Places weights are unavailable)."""
    side = pooled_size(input_size, 11, 4)
    side = pooled_size(side, 3, 2, ceil=True)
    side = pooled_size(side, 3, 2, ceil=True)
    side = pooled_size(side, 3, 2, ceil=True)
    relu = lambda: nn.ReLU(inplace=True)  # noqa: E731
    trunk = nn.Sequential(
        nn.Conv2d(3, 96, 11, stride=4), relu(), _lrn(), _pool(),
        nn.Conv2d(96, 256, 5, padding=2, groups=2), relu(), _lrn(), _pool(),
        nn.Conv2d(256, 384, 3, padding=1), relu(),
        nn.Conv2d(384, 384, 3, padding=1, groups=2), relu(),
        nn.Conv2d(384, 256, 3, padding=1, groups=2), relu(), _pool(),
        nn.Flatten(),
        nn.Linear(256 * side * side, 4096), relu(), nn.Dropout(dropout),
        nn.Linear(4096, 4096), relu(), nn.Dropout(dropout),
    )  # fmt: skip
    model = AffordanceModel(name="seff-alexnet", trunk=trunk, heads=Heads(4096, tasks, loss), input_size=input_size)
    for m in model.trunk.modules():
        if isinstance(m, nn.Conv2d | nn.Linear):
            nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
            nn.init.zeros_(m.bias)
    return model
