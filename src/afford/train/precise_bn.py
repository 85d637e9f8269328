"""Precise BatchNorm statistics: recompute every BatchNorm's running mean and variance exactly.

A BatchNorm layer normalises with the current batch's statistics while training but with its running
averages in eval mode. Those averages are exponential (Keras momentum 0.99 = PyTorch ``momentum``
0.01 in the ``paper`` model), so after a short run they still hold a large share of their initial
values (0 and 1) and of statistics of weights long gone: after the 88 steps of one epoch on real SF,
``0.99 ** 88 = 41 %`` of each running average is still the initial value. The eval-mode network then
sees activations on a different scale than it was trained on, and its predictions collapse (the
``paper`` network's heading on SF became a near-constant ~102 deg). Recomputing the statistics over
a few hundred training images with the final weights fixes this without touching any weight
(Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021, Sec. 3; detectron2's ``PreciseBN`` hook).

``afford train --precise-bn N`` does it before every validation from ``N`` batches of training images
(un-augmented, in a fixed order), so the validation loss, the best checkpoint and everything
evaluated afterwards use the recomputed statistics. The trained weights, and so the training
trajectory, are the same with and without it: in train mode BatchNorm uses batch statistics only.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import nn


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The model's BatchNorm layers that keep running statistics."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


def calibration_rows(train_rows: np.ndarray, *, seed: int, batch_size: int, n_batches: int) -> list[np.ndarray]:
    """The rows of the (at most) ``n_batches`` batches ``--precise-bn`` recomputes from.

    The first rows of a permutation of ``train_rows`` seeded by ``seed``, cut into batches of
    ``batch_size``: the same images at every validation, so a resumed run recomputes exactly what an
    uninterrupted one does. A last batch of one row joins the one before (as in training).
    """
    order = np.random.default_rng([seed, 0xB7]).permutation(train_rows)
    chunks = [order[k : k + batch_size] for k in range(0, min(len(order), n_batches * batch_size), batch_size)]
    if len(chunks) > 1 and len(chunks[-1]) == 1:  # BatchNorm cannot take one row: it joins the batch before
        chunks[-2:] = [np.concatenate(chunks[-2:])]
    return chunks


@torch.no_grad()
def recompute_bn_stats(model: nn.Module, batches: Iterable[torch.Tensor]) -> int:
    """Set every BatchNorm's running mean and variance to their average over ``batches``.

    Parameters
    ----------
    model
        Any module; it is run forward in train mode (no gradients), then put back in the mode it was in.
        Only BatchNorm buffers change. Dropout, if any, is active during these passes, as in training.
    batches
        Input tensors as the model takes them (e.g. ``(B, 3, S, S)`` float in [0, 1]).

    Returns
    -------
    int
        The number of batches used; 0 (and nothing changed) if the model has no BatchNorm or
        ``batches`` is empty.

    Notes
    -----
    Each layer's new mean is the equal-weight mean of the per-batch means, its variance the mean of
    the per-batch unbiased variances (PyTorch's cumulative average, ``momentum=None``); with equal
    batch sizes the mean is exactly the mean over all images seen.
    """
    layers = batchnorm_layers(model)
    if not layers:
        return 0
    saved = {bn: (bn.momentum, bn.running_mean.clone(), bn.running_var.clone(), bn.num_batches_tracked.clone())
             for bn in layers}  # fmt: skip
    for bn in layers:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over the batches below
    was_training = model.training
    model.train()
    n = 0
    try:
        for x in batches:
            model(x)
            n += 1
    finally:
        model.train(was_training)
        for bn, (momentum, mean, var, tracked) in saved.items():
            bn.momentum = momentum
            if n == 0:  # nothing seen: keep the old statistics
                bn.running_mean.copy_(mean)
                bn.running_var.copy_(var)
                bn.num_batches_tracked.copy_(tracked)
    return n
