"""Training-time augmentation with kornia, applied to whole batches on the training device.

``label-safe`` (default) only applies transforms that keep EVERY label true:

* photometric: brightness/contrast/saturation (+-0.2) and hue (+-0.03) jitter, Gaussian blur
  (sigma 0.1-1 px, p 0.2), Gaussian noise (std 0.02, p 0.3): labels are pose facts, not colours;
* a small roll (+-3 deg about the image centre, border pixels replicated, p 0.5): rotating a pinhole
  image about its principal point IS a rotation of the camera about its optical axis, which changes
  neither the position nor the yaw the labels are computed from.

Deliberately left out:

* horizontal shift / yaw: shifting by ``dx`` pixels turns the camera by ``atan(dx / f)``
  (``f = W / 2 / tan(50 deg)`` for the 100 deg HFOV), which could be corrected in ``heading_angle``,
  but ``drivable_heading``, ``intersection_ahead`` and ``wrong_way`` depend on the yaw through
  thresholds the image cannot tell us, so they could silently become false;
* mirror: flips the heading sign AND swaps the side of the road (wrong-way semantics, bike-lane side,
  driving side), which cannot be corrected;
* zoom: changes the apparent distance (``distance_to_intersection``);
* vertical shift: moves the horizon, a cue to distance, and is only approximately a pitch change.

``paper`` reproduces the paper's Keras ``ImageDataGenerator(rotation_range=22, width_shift_range=0.2,
height_shift_range=0.2, shear_range=0.2, zoom_range=0.2)`` with Keras's own matrix (:class:`KerasAffine`):
rotation +-22 deg, shifts +-20 % of the side, shear +-0.2 deg (degrees since the end of 2017, keras PR #8868;
earlier versions read radians, 0.2 rad = 11.5 deg, and the paper does not say which it used), independent x/y
zoom factors in [0.8, 1.2] that, as in Keras, scale OUTPUT to input coordinates (1.2 shrinks the
content to 1/1.2 = 0.83, 0.8 enlarges it 1.25x), bilinear, nearest-edge fill; labels are left
unchanged, as in the paper, although the horizontal shift makes ``heading_angle`` wrong (20 % of the width
turns the view by ``atan(0.4 tan 50 deg)`` = 25.5 deg) and zoom and vertical shift change the distance cues;
the rotation alone is a camera roll, which keeps the labels (as in ``label-safe``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def build_augmentation(mode: str) -> nn.Module | None:
    """The augmentation of ``mode`` (``label-safe``, ``paper``, ``none`` -> None).

    The module maps float ``(N, 3, H, W)`` in [0, 1] to the same shape and range; its randomness
    comes from torch's global generator (seeded per step by the training loop).
    """
    import kornia.augmentation as K

    if mode == "none":
        return None
    if mode == "paper":
        return _Clamp(KerasAffine(rotation_deg=22.0, shift=0.2, shear_deg=0.2, zoom=0.2))
    if mode == "label-safe":
        return _Clamp(
            K.ColorJiggle(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.03, p=0.8),
            K.RandomGaussianBlur((3, 3), sigma=(0.1, 1.0), p=0.2),
            K.RandomGaussianNoise(std=0.02, p=0.3),
            K.RandomAffine(degrees=3.0, padding_mode="border", p=0.5),
        )
    raise ValueError(f"unknown augmentation {mode!r}")


class _Clamp(nn.Sequential):
    """Apply the transforms in turn, then clamp to [0, 1] (noise and jitter can leave the range)."""

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x).clamp_(0.0, 1.0)


class KerasAffine(nn.Module):
    """Keras ``ImageDataGenerator``'s random affine transform, as its ``random_transform`` and
    ``apply_affine_transform`` compute it (keras-preprocessing).

    Per image: ``theta ~ U(-rotation_deg, rotation_deg)``, row and column shifts ``U(-shift, shift)``
    times the height and width, ``shear ~ U(-shear_deg, shear_deg)``, and zoom factors ``zx, zy ~ U(1 -
    zoom, 1 + zoom)`` independently. :func:`keras_affine_matrix` composes them as Keras does; the matrix
    maps OUTPUT pixels to input pixels (scipy's ``affine_transform``), so a zoom factor above 1 zooms
    out. Bilinear (Keras ``order=1``), edge pixels repeated outside (``fill_mode="nearest"``).
    Randomness from torch's global generator on the input's device.
    """

    def __init__(self, *, rotation_deg: float, shift: float, shear_deg: float, zoom: float):
        super().__init__()
        self.rotation_deg, self.shift, self.shear_deg, self.zoom = rotation_deg, shift, shear_deg, zoom

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        u = torch.rand(n, 6, device=x.device, dtype=torch.float64) * 2.0 - 1.0  # U(-1, 1)
        matrix = keras_affine_matrix(
            u[:, 0] * self.rotation_deg, u[:, 1] * self.shift * h, u[:, 2] * self.shift * w,
            u[:, 3] * self.shear_deg, 1.0 + u[:, 4] * self.zoom, 1.0 + u[:, 5] * self.zoom, h, w,
        )  # fmt: skip
        return warp_output_to_input(x, matrix)


def keras_affine_matrix(theta_deg, tx, ty, shear_deg, zx, zy, h: int, w: int) -> torch.Tensor:
    """Keras's ``(N, 3, 3)`` matrix mapping output ``(row, col, 1)`` pixels to input pixels.

    ``rotation(theta) @ shift(tx rows, ty cols) @ shear @ zoom(zx rows, zy cols)``, about the point
    ``(h / 2 + 0.5, w / 2 + 0.5)``, where keras-preprocessing (every release, 1.0 to 1.1.2) and Keras up
    to 2.4, the paper's, put it (``transform_matrix_offset_center``; half a pixel past the true centre
    ``(h - 1) / 2``, which only unreleased code of late 2020 uses); angles in degrees, shifts in pixels;
    every argument but ``h``, ``w`` a ``(N,)`` tensor.
    """
    t, s = theta_deg * (math.pi / 180.0), shear_deg * (math.pi / 180.0)
    one, zero = torch.ones_like(t), torch.zeros_like(t)

    def mat(*rows):  # 3x3 per image from 9 (N,) entries
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    rotation = mat((t.cos(), -t.sin(), zero), (t.sin(), t.cos(), zero), (zero, zero, one))
    shift = mat((one, zero, tx), (zero, one, ty), (zero, zero, one))
    shear = mat((one, -s.sin(), zero), (zero, s.cos(), zero), (zero, zero, one))
    zoom = mat((zx, zero, zero), (zero, zy, zero), (zero, zero, one))
    oy, ox = h / 2.0 + 0.5, w / 2.0 + 0.5  # Keras's (not the true centre): the paper trained with it
    to_centre = torch.tensor([[1.0, 0.0, oy], [0.0, 1.0, ox], [0.0, 0.0, 1.0]], dtype=t.dtype, device=t.device)
    back = torch.tensor([[1.0, 0.0, -oy], [0.0, 1.0, -ox], [0.0, 0.0, 1.0]], dtype=t.dtype, device=t.device)
    return to_centre @ rotation @ shift @ shear @ zoom @ back


def warp_output_to_input(x: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Sample ``x`` ``(N, C, H, W)`` at ``matrix @ (row, col, 1)`` of every output pixel: bilinear, border
    pixels repeated (scipy ``affine_transform(order=1, mode="nearest")``)."""
    n, _, h, w = x.shape
    rows, cols = torch.meshgrid(torch.arange(h, dtype=matrix.dtype, device=x.device),
                                torch.arange(w, dtype=matrix.dtype, device=x.device), indexing="ij")  # fmt: skip
    points = torch.stack([rows, cols, torch.ones_like(rows)], dim=-1).reshape(1, -1, 3)
    src = points @ matrix.transpose(1, 2)  # (N, H*W, 3): input (row, col, 1)
    gx = src[..., 1] * (2.0 / max(w - 1, 1)) - 1.0
    gy = src[..., 0] * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], dim=-1).reshape(n, h, w, 2).to(x.dtype)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)
