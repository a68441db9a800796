"""Resize an image to the network resolution and keep K and keypoints consistent with it.

Pixel-centre convention (OpenCV's ``cv2.resize``): integer pixel coordinates are pixel
centres, and the resized image's pixel ``u_r`` samples the original at
``u = (u_r + 0.5) / s_x - 0.5`` with ``s_x = W_r / W`` (``s_y = H_r / H`` likewise). Hence a
point at original position ``u`` is at ``u_r = (u + 0.5) s_x - 0.5`` in the resized image,
and the intrinsics that project a 3-D point straight to that position are

    fx_r = s_x fx,   skew_r = s_x skew,   cx_r = (cx + 0.5) s_x - 0.5,
    fy_r = s_y fy,                        cy_r = (cy + 0.5) s_y - 0.5.

:func:`keypoints_to_network` and :func:`keypoints_to_original` apply the same affine map and
its inverse, so Sampson distances can be reported in ORIGINAL pixels (docs/CONVENTIONS.md).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from epidiff.errors import ConfigError

__all__ = ["resize_image_and_K", "scale_K", "keypoints_to_network", "keypoints_to_original"]


def _check_size(size_hw: Any) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size_hw)
    except (TypeError, ValueError):
        raise ConfigError(f"size_hw: expected (H, W) positive ints, got {size_hw!r}") from None
    if h < 1 or w < 1 or tuple(size_hw) != (h, w):
        raise ConfigError(f"size_hw: expected (H, W) positive ints, got {size_hw!r}")
    return h, w


def _check_scale(scale_xy: Any) -> np.ndarray:
    s = np.asarray(scale_xy, dtype=np.float64)
    if s.shape != (2,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ConfigError(f"scale_xy: expected 2 positive finite numbers (s_x, s_y), got {scale_xy!r}")
    return s


def scale_K(K: np.ndarray, scale_xy: Any) -> np.ndarray:
    """Intrinsics of an image resized by ``(s_x, s_y)`` (pixel-centre convention above).

    Args:
        K: ``(3, 3)`` intrinsics in original pixels.
        scale_xy: ``(2,)`` ``(W_r / W, H_r / H)``.

    Returns:
        ``(3, 3)`` float64 contiguous ``K_r = S K`` with
        ``S = [[s_x, 0, 0.5 s_x - 0.5], [0, s_y, 0.5 s_y - 0.5], [0, 0, 1]]``.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ConfigError(f"K: expected a (3, 3) matrix, got shape {K.shape}")
    sx, sy = _check_scale(scale_xy)
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return np.ascontiguousarray(S @ K)


def resize_image_and_K(
    img: np.ndarray, K: np.ndarray, size_hw: tuple[int, int], interpolation: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize ``img`` to ``size_hw`` and scale ``K`` to match.

    Args:
        img: ``(H, W)`` or ``(H, W, C)`` image (any dtype cv2.resize accepts).
        K: ``(3, 3)`` intrinsics in the image's pixels.
        size_hw: target ``(H_r, W_r)``.
        interpolation: cv2 flag; default ``INTER_AREA`` when shrinking both axes, else
            ``INTER_LINEAR``. Use ``INTER_NEAREST`` for depth or masks.

    Returns:
        ``(img_r (H_r, W_r[, C]), K_r (3, 3) float64, scale_xy (2,) = (W_r / W, H_r / H))``.
    """
    img = np.asarray(img)
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ConfigError(f"img: expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    h_r, w_r = _check_size(size_hw)
    h, w = img.shape[:2]
    scale = np.array([w_r / w, h_r / h], dtype=np.float64)
    K_r = scale_K(K, scale)
    if (h_r, w_r) == (h, w):
        return img.copy(), K_r, scale
    if interpolation is None:
        interpolation = cv2.INTER_AREA if (w_r <= w and h_r <= h) else cv2.INTER_LINEAR
    img_r = cv2.resize(img, (w_r, h_r), interpolation=interpolation)
    if img.ndim == 3 and img_r.ndim == 2:  # cv2 drops a single channel axis
        img_r = img_r[..., None]
    return img_r, K_r, scale


def _affine(x: Any, scale_xy: Any, forward: bool) -> Any:
    s = _check_scale(scale_xy)
    if getattr(x, "shape", (None,))[-1] != 2:
        raise ConfigError(f"x: expected keypoints of shape (*, N, 2), got shape {getattr(x, 'shape', None)}")
    if hasattr(x, "new_tensor"):  # torch.Tensor: keep device and dtype
        s = x.new_tensor(s)
    else:
        x = np.asarray(x, dtype=np.float64)
    return (x + 0.5) * s - 0.5 if forward else (x + 0.5) / s - 0.5


def keypoints_to_network(x: Any, scale_xy: Any) -> Any:
    """Original pixels -> resized pixels: ``u_r = (u + 0.5) s - 0.5`` per axis.

    Args:
        x: ``(*, N, 2)`` keypoints ``(u, v)`` (numpy array or torch tensor).
        scale_xy: ``(2,)`` from :func:`resize_image_and_K`.

    Returns:
        Same shape and kind (numpy float64, or a tensor of x's dtype and device).
    """
    return _affine(x, scale_xy, forward=True)


def keypoints_to_original(x: Any, scale_xy: Any) -> Any:
    """Resized pixels -> original pixels: ``u = (u_r + 0.5) / s - 0.5`` (inverse of the above)."""
    return _affine(x, scale_xy, forward=False)
