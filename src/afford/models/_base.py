"""The common shape of every afford model: a shared trunk, then :class:`~afford.models.heads.Heads`."""

from __future__ import annotations

import torch
from torch import nn

from afford._errors import InputError
from afford.models.heads import Heads


class AffordanceModel(nn.Module):
    """A trunk producing a feature vector and one head per task.

    Input: float images ``(N, 3, H, W)`` in [0, 1], RGB, ``H == W == input_size``.
    ``forward`` returns ``{task: raw head output}``; :meth:`decode` turns them into label units and
    :meth:`loss` gives the masked loss of each task (both delegate to :class:`Heads`).

    Attributes
    ----------
    name
        Registry name (``paper``, ``seff-alexnet``, ``afford-net``...).
    tasks, loss_mode, input_size
        What the model was built for; checkpoints are checked against them on reload.
    l2_heads
        Whether :meth:`kernel_parameters` includes the heads' weights.
    registry_name, factory_kwargs
        The name and extra factory arguments :func:`~afford.models.create_model` built it with (a
        variant registered under its own name keeps ``name``), so the same architecture can be
        rebuilt at another input size.
    """

    def __init__(
        self,
        *,
        name: str,
        trunk: nn.Module,
        heads: Heads,
        input_size: int,
        l2_heads: bool = False,
    ):
        super().__init__()
        self.name = name
        self.trunk = trunk
        self.heads = heads
        self.tasks = heads.tasks
        self.loss_mode = heads.loss_mode
        self.input_size = int(input_size)
        self.l2_heads = l2_heads
        self.registry_name: str = name
        self.factory_kwargs: dict = {}

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """``(N, 3, H, W)`` float in [0, 1] -> ``{task: (N, head_dim)}`` raw outputs.

        The heads run in fp32 even under bf16 autocast: their outputs are label-scale numbers (the
        ``paper`` loss regresses degrees and metres directly), which bf16 would round to 3 digits.
        """
        size = self.input_size
        # Else a cryptic matmul shape error in the trunk. Not while tracing (ONNX export): the check
        # would be a TracerWarning, and its input is the model's own probe.
        if not torch.jit.is_tracing() and (x.ndim != 4 or tuple(x.shape[1:]) != (3, size, size)):
            raise InputError(f"model {self.name!r} takes images (N, 3, {size}, {size}), got {tuple(x.shape)}; resize "
                             "them (afford.dataset.reader.resize_images) or build the model at their size")
        features = self.trunk(x)
        dev = features.device.type
        if dev in ("cpu", "cuda") and torch.is_autocast_enabled(dev):
            with torch.autocast(dev, enabled=False):
                return self.heads(features.float())
        return self.heads(features)

    def loss(self, outputs, targets, known, *, label_smoothing: float = 0.0) -> dict[str, torch.Tensor]:
        """Masked per-task losses (see :meth:`afford.models.heads.Heads.loss`)."""
        return self.heads.loss(outputs, targets, known, label_smoothing=label_smoothing)

    def decode(self, outputs) -> dict[str, torch.Tensor]:
        """Raw outputs -> label units (see :meth:`afford.models.heads.Heads.decode`)."""
        return self.heads.decode(outputs)

    def kernel_parameters(self) -> list[nn.Parameter]:
        """The convolution and dense kernels that L2 regularisation applies to (no biases, no BatchNorm)."""
        modules = [self.trunk, self.heads] if self.l2_heads else [self.trunk]
        return [
            m.weight
            for root in modules
            for m in root.modules()
            if isinstance(m, nn.Conv2d | nn.Linear) and m.weight.requires_grad
        ]


def pooled_size(size: int, kernel: int, stride: int, padding: int = 0, *, ceil: bool = False) -> int:
    """Output length of a convolution / pooling window along one axis (PyTorch's formula)."""
    span = size + 2 * padding - kernel
    out = (-(-span // stride) if ceil else span // stride) + 1
    if ceil and (out - 1) * stride >= size + padding:  # the last window must start inside the input
        out -= 1
    return out
