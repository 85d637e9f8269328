"""Paper-mode heading decoding and the paper augmentation's Keras centre: what a review found (each failed before its fix)."""

from __future__ import annotations

import numpy as np
import torch

from afford.models.heads import Heads


def test_paper_mode_heading_decodes_into_the_half_open_interval():
    """``Heads.decode`` promises ``heading_angle`` in (-180, 180]. A ``paper``-mode head outputs raw
    degrees; one just above 180 (e.g. 180.00002, the next float32 after 180) wraps to about -179.99998,
    but ``180 - remainder(180 - deg, 360)`` computes ``remainder(-1.5e-5, 360)`` in float32, which rounds
    to 360.0, and the decoded angle comes out as -180.0: outside the documented range."""
    heads = Heads(4, ("heading_angle",), "paper")
    above = torch.nextafter(torch.tensor(180.0), torch.tensor(1000.0))  # 180.00002 in float32
    raw = torch.stack([above, above + 360.0, torch.tensor(180.0), torch.tensor(-180.0), torch.tensor(-179.5)])
    deg = heads.decode({"heading_angle": raw[:, None]})["heading_angle"]
    assert bool(((deg > -180.0) & (deg <= 180.0)).all()), deg.tolist()
    expected = (raw.double() + 180.0) % 360.0 - 180.0  # same angle, float64
    expected = torch.where(expected <= -180.0, expected + 360.0, expected)
    diff = (deg.double() - expected + 180.0) % 360.0 - 180.0
    assert bool((diff.abs() < 1e-3).all())


def _keras_preprocessing_released(img: np.ndarray, theta, tx, ty, shear, zx, zy) -> tuple[np.ndarray, np.ndarray]:
    """``apply_affine_transform`` of keras-preprocessing as released (1.0.x-1.1.2, 2018-2020; the same code
    as Keras 2.1-2.4's image.py), which the paper's Keras ImageDataGenerator called, written out here:
    rotation @ shift @ shear @ zoom, then ``transform_matrix_offset_center`` with ``o = size / 2 + 0.5``
    (keras-preprocessing PR #314, Oct 2020, changed it to ``- 0.5`` after the last release), then
    ``scipy.ndimage.affine_transform(order=1, mode="nearest")`` per channel."""
    from scipy import ndimage

    t, s = np.deg2rad(theta), np.deg2rad(shear)
    m = (np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
         @ np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]])
         @ np.array([[1, -np.sin(s), 0], [0, np.cos(s), 0], [0, 0, 1]])
         @ np.array([[zx, 0, 0], [0, zy, 0], [0, 0, 1]]))  # fmt: skip
    h, w = img.shape[1:]
    o_x, o_y = float(h) / 2 + 0.5, float(w) / 2 + 0.5
    offset = np.array([[1, 0, o_x], [0, 1, o_y], [0, 0, 1]])
    reset = np.array([[1, 0, -o_x], [0, 1, -o_y], [0, 0, 1]])
    m = offset @ m @ reset
    out = np.stack([ndimage.affine_transform(c, m[:2, :2], m[:2, 2], order=1, mode="nearest") for c in img])
    return m, out


def test_paper_augmentation_matrix_is_keras_preprocessing_s_about_its_centre():
    """``KerasAffine`` / ``keras_affine_matrix`` claim Keras's own matrix "as keras-preprocessing computes
    it", but centre the rotation, shear and zoom at ``(size - 1) / 2``; every keras-preprocessing release
    (and Keras <= 2.4, the paper's era) centres them at ``size / 2 + 0.5``, one pixel further down and
    right. The difference is a translation of up to ~0.55 px (22 deg rotation) plus ~0.2 px (zoom)."""
    from afford.train.augment import keras_affine_matrix, warp_output_to_input

    params = (17.0, 3.0, -4.0, 0.2, 1.2, 0.85)  # theta deg, tx rows, ty cols, shear deg, zx, zy
    h = w = 24
    img = np.random.default_rng(0).random((3, h, w))
    ref_m, ref_img = _keras_preprocessing_released(img, *params)
    m = keras_affine_matrix(*(torch.tensor([v], dtype=torch.float64) for v in params), h, w)
    got = warp_output_to_input(torch.from_numpy(img)[None], m)[0].numpy()
    assert np.allclose(m[0].numpy(), ref_m), (m[0].numpy()[:2, 2], ref_m[:2, 2])
    assert np.allclose(got, ref_img, atol=1e-10)
