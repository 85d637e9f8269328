"""``paper``: the network of Sun, Uwabeza Vianney & Cao, Section IV, layer for layer.

Trunk (Keras semantics carried over): five 3x3 convolutions, stride 1, ``same`` padding, ReLU, with
96, 256, 384, 384, 256 filters; BatchNorm (Keras momentum 0.99 = PyTorch momentum 0.01, eps 1e-3) after
the first two; 3x3 stride-2 ``valid`` max pooling after each of the first four; flatten; three Dense 4096
+ ReLU, each followed by BatchNorm. No dropout. Heads: one Dense per task (1 output in ``paper`` loss
mode: linear for regressions, sigmoid folded into the BCE-with-logits loss for classes).

L2 1e-4 applies to the five convolution and three Dense kernels (:meth:`kernel_parameters`), not to the
output layers, biases or BatchNorm; training turns it into the equivalent weight decay. Kernels start
as Keras's default ``glorot_uniform``, biases at zero.

With one output at 227x227 this has 214,127,169 trainable parameters (43,264 flattened features,
177 M of them in the first Dense layer) and costs about 7.06 GMAC (14.1 GFLOPs) per image forward.
"""

from __future__ import annotations

from torch import nn

from afford.models._base import AffordanceModel, pooled_size
from afford.models._registry import register_model
from afford.models.heads import Heads

_BN = {"momentum": 0.01, "eps": 1e-3}  # Keras BatchNormalization(momentum=0.99, epsilon=1e-3)


def _conv(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=1, padding=1), nn.ReLU(inplace=True)]


def _pool() -> nn.Module:
    return nn.MaxPool2d(3, stride=2)


@register_model("paper", input_size=227, note="Sun et al. Sec. IV (5 conv, 3 x FC 4096, BN)")
def paper(*, tasks: tuple[str, ...], input_size: int, loss: str) -> AffordanceModel:
    """Sun et al. Section IV network (from scratch): 5 conv 3x3 + 3 x Dense 4096 with BatchNorm."""
    side = input_size
    for _ in range(4):
        side = pooled_size(side, 3, 2)
    flat = 256 * side * side
    trunk = nn.Sequential(
        *_conv(3, 96), nn.BatchNorm2d(96, **_BN), _pool(),
        *_conv(96, 256), nn.BatchNorm2d(256, **_BN), _pool(),
        *_conv(256, 384), _pool(),
        *_conv(384, 384), _pool(),
        *_conv(384, 256),
        nn.Flatten(),
        nn.Linear(flat, 4096), nn.ReLU(inplace=True), nn.BatchNorm1d(4096, **_BN),
        nn.Linear(4096, 4096), nn.ReLU(inplace=True), nn.BatchNorm1d(4096, **_BN),
        nn.Linear(4096, 4096), nn.ReLU(inplace=True), nn.BatchNorm1d(4096, **_BN),
    )  # fmt: skip
    model = AffordanceModel(name="paper", trunk=trunk, heads=Heads(4096, tasks, loss), input_size=input_size)
    for m in model.modules():  # Keras defaults: glorot_uniform kernels, zero biases
        if isinstance(m, nn.Conv2d | nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
    return model
