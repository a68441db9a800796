"""The token grid of the matcher: 2-D positional encoding, token centres and bilinear samples at pixel points."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ...geometry.precision import exact_float

__all__ = ["sinusoidal_pe_2d", "token_centers", "sample_points"]


def sinusoidal_pe_2d(grid_hw: tuple[int, int], dim: int, like: torch.Tensor) -> torch.Tensor:
    """2-D sinusoidal positional encoding of a token grid (Vaswani 2017; DETR / LoFTR 2-D form).

    Channel ``4k..4k+3`` hold ``sin(w_k x), cos(w_k x), sin(w_k y), cos(w_k y)`` with
    ``w_k = 10000^(-4k / dim)`` and ``(x, y)`` the token column/row index.

    Args:
        grid_hw: ``(h, w)`` token grid.
        dim: channels, a multiple of 4.
        like: tensor giving dtype and device (the angles are computed in float32 at least,
            also for a float16 / bfloat16 ``like``).

    Returns:
        ``(h * w, dim)``, row-major over the grid (token ``r * w + c``).
    """
    if dim % 4:
        raise ValueError(f"sinusoidal_pe_2d: dim must be a multiple of 4, got {dim}")
    h, w = grid_hw
    dt = exact_float(like.new_zeros(())).dtype  # angles in float32 at least, cast at the end
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=dt, device=like.device), torch.arange(w, dtype=dt, device=like.device), indexing="ij"
    )
    k = torch.arange(dim // 4, dtype=dt, device=like.device)
    freq = torch.exp(-math.log(10000.0) * 4.0 * k / dim)  # (dim/4,)
    ax = xs.reshape(-1, 1) * freq
    ay = ys.reshape(-1, 1) * freq
    pe = torch.stack([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1)  # (hw, dim/4, 4)
    return pe.reshape(h * w, dim).to(like.dtype)


def token_centers(grid_hw: tuple[int, int], cell_hw: tuple[int, int], like: torch.Tensor) -> torch.Tensor:
    """Pixel centres of the coarse tokens, ``((c + 0.5) cell_w - 0.5, (r + 0.5) cell_h - 0.5)``.

    Returns:
        ``(h * w, 2)`` ``(x, y)`` in network pixels (integer = pixel centre), row-major.
    """
    h, w = grid_hw
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=like.dtype, device=like.device),
        torch.arange(w, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([(xs + 0.5) * cell_hw[1] - 0.5, (ys + 0.5) * cell_hw[0] - 0.5], -1).reshape(-1, 2)


def sample_points(fmap: torch.Tensor, xy: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples of a feature map that covers an ``image_hw`` image, at pixel points.

    Args:
        fmap: ``(B, C, h, w)`` features of an ``H x W`` image (any stride).
        xy: ``(B, *S, 2)`` points in image pixels (OpenCV centre convention); zeros outside.
        image_hw: ``(H, W)``.

    Returns:
        ``(B, *S, C)``.
    """
    B = fmap.shape[0]
    if xy.shape[0] != B or xy.shape[-1] != 2:
        raise ValueError(f"sample_points: expected xy (B={B}, *, 2), got {tuple(xy.shape)}")
    H, W = image_hw
    size = xy.new_tensor([W, H])
    grid = (2.0 * xy + 1.0) / size - 1.0  # align_corners=False: -1/+1 are the image borders
    lead = xy.shape[1:-1]
    out = F.grid_sample(fmap, grid.reshape(B, -1, 1, 2), mode="bilinear", align_corners=False)
    return out[..., 0].transpose(1, 2).reshape(B, *lead, fmap.shape[1])
