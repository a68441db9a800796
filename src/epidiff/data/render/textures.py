"""Procedural periodic textures and their mip-mapped atlas (the street scenes' surfaces).

Each texture is 1/f noise modulated by a crop of a scikit-image sample photograph (its periodic
part, so that tiles have no seams); :class:`TextureAtlas` samples them with trilinear mip-mapping.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np
import scipy.fft as sfft

__all__ = ["LUMA", "PHOTOS", "TextureAtlas", "build_atlas"]

LUMA = np.array([0.299, 0.587, 0.114])  # ITU-R BT.601, as OpenCV's RGB -> grey

# scikit-image's bundled photographs used as texture sources per surface category
# (None: multi-scale noise only). A photo that fails to load falls back to noise.
PHOTOS: dict[str, tuple[str | None, ...]] = {
    "ground": ("gravel", "grass", "moon", None),
    "facade": ("brick", "camera", "astronaut", "coffee", "text", "immunohistochemistry", None),
    "clutter": ("chelsea", "rocket", "coins", "hubble_deep_field", None),
}


@dataclasses.dataclass(frozen=True)
class TextureAtlas:
    """``n_tex`` periodic square textures of ``size`` (a power of two) texels with box-filtered
    mip levels ``size, size/2, .., 4``, all levels flattened into ``flat (M, channels)``
    float32 (level ``l`` starts at row ``offsets[l]``, texture-major, row-major)."""

    flat: np.ndarray
    offsets: np.ndarray
    size: int
    n_tex: int
    channels: int

    def to_channels(self, rgb: np.ndarray) -> np.ndarray:
        """An RGB colour ``(3,)`` in this atlas's channels ``(C,)`` (grey: BT.601 luma)."""
        rgb = np.asarray(rgb, dtype=np.float64)
        return (rgb if self.channels == 3 else np.array([rgb @ LUMA])).astype(np.float32)

    def _bilinear(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, level: np.ndarray) -> np.ndarray:
        Tl = self.size >> level
        scale = np.ldexp(1.0, -level)
        x, y = u * scale - 0.5, v * scale - 0.5
        x0f, y0f = np.floor(x), np.floor(y)
        fx, fy = (x - x0f).astype(np.float32)[:, None], (y - y0f).astype(np.float32)[:, None]
        x0, y0, mask = x0f.astype(np.int64), y0f.astype(np.int64), Tl - 1
        x1, y1 = (x0 + 1) & mask, (y0 + 1) & mask
        x0, y0 = x0 & mask, y0 & mask
        base = self.offsets[level] + tex * Tl * Tl
        r0, r1 = base + y0 * Tl, base + y1 * Tl
        f = self.flat
        top = f[r0 + x0] * (1 - fx) + f[r0 + x1] * fx
        bot = f[r1 + x0] * (1 - fx) + f[r1 + x1] * fx
        return top * (1 - fy) + bot * fy

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """Trilinear lookup: texture ids ``tex (N,)``, level-0 texel coordinates ``u, v (N,)``
        (wrapping, texel centres at +0.5), mip level ``lam (N,)`` (log2 texels per pixel).
        Returns ``(N, channels)`` float32."""
        L = len(self.offsets)
        lam = np.clip(np.nan_to_num(lam, nan=0.0, posinf=L - 1.0), 0.0, L - 1.0)
        l0 = np.minimum(np.floor(lam).astype(np.int64), max(L - 2, 0))
        w = (lam - l0).astype(np.float32)[:, None]
        lo = self._bilinear(tex, u, v, l0)
        if L == 1:
            return lo
        return lo * (1 - w) + self._bilinear(tex, u, v, l0 + 1) * w


def _pink_noise(rng: np.random.Generator, T: int, alpha: float, C: int) -> np.ndarray:
    """Periodic noise ``(T, T, C)`` with amplitude spectrum ``1/f^alpha`` (natural-image-like
    for alpha ~ 1), each channel zero mean and unit std."""
    spec = sfft.rfft2(rng.standard_normal((C, T, T), dtype=np.float32))
    f = np.hypot(np.fft.fftfreq(T)[:, None], np.fft.rfftfreq(T)[None, :])
    f[0, 0] = 1.0
    spec *= (f ** (-alpha)).astype(np.float32)
    spec[:, 0, 0] = 0.0
    x = sfft.irfft2(spec, s=(T, T))
    x /= x.std(axis=(1, 2), keepdims=True)
    return np.moveaxis(x, 0, -1)


def _periodic_component(u: np.ndarray) -> np.ndarray:
    """Periodic part of an image ``(M, N, C)`` (Moisan, "Periodic plus smooth image
    decomposition", JMIV 2011): subtracting the smooth part removes the tiling seams."""
    uc = np.ascontiguousarray(np.moveaxis(u, -1, 0))
    M, N = uc.shape[1:]
    v = np.zeros_like(uc)
    v[:, 0] += uc[:, -1] - uc[:, 0]
    v[:, -1] += uc[:, 0] - uc[:, -1]
    v[:, :, 0] += uc[:, :, -1] - uc[:, :, 0]
    v[:, :, -1] += uc[:, :, 0] - uc[:, :, -1]
    den = (
        2 * np.cos(2 * np.pi * np.arange(M) / M)[:, None] + 2 * np.cos(2 * np.pi * np.arange(N // 2 + 1) / N)[None] - 4
    )
    den[0, 0] = 1.0
    s_hat = sfft.rfft2(v) / den
    s_hat[:, 0, 0] = 0.0
    return np.moveaxis(uc - sfft.irfft2(s_hat, s=(M, N)), 0, -1)


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray | None:
    """A scikit-image sample photograph as float64 ``(H, W, 3)`` in [0, 1], or None."""
    try:
        import skimage.data

        img = np.asarray(getattr(skimage.data, name)())
    except Exception:  # missing optional data: the texture falls back to noise
        return None
    img = img.astype(np.float64) / (1.0 if img.dtype == bool else 255.0)
    img = img[..., None] if img.ndim == 2 else img[..., :3]
    return np.repeat(img, 3, axis=2) if img.shape[2] == 1 else img


def _make_texture(rng: np.random.Generator, photo: np.ndarray | None, T: int) -> np.ndarray:
    """One periodic RGB texture ``(T, T, 3)`` in [0, 1]: a random albedo modulated by 1/f
    noise (two octave bands), a random crop of ``photo`` (periodic part) and colour noise."""
    signal = _pink_noise(rng, T, rng.uniform(0.9, 1.3), 1) + 0.5 * _pink_noise(rng, T, 0.5, 1)
    if photo is not None:
        side = int(min(photo.shape[:2]) * rng.uniform(0.5, 1.0))
        r0 = int(rng.integers(0, photo.shape[0] - side + 1))
        c0 = int(rng.integers(0, photo.shape[1] - side + 1))
        crop = cv2.resize(photo[r0 : r0 + side, c0 : c0 + side], (T, T), interpolation=cv2.INTER_LINEAR)
        p = _periodic_component(crop.astype(np.float32))
        p = (p - p.mean()) / max(float(p.std()), 1e-6)
        signal = 0.55 * signal + 1.2 * p
    signal = signal / signal.std() + 0.12 * _pink_noise(rng, T, 1.2, 3)
    albedo = rng.uniform(0.35, 0.65) * rng.uniform(0.85, 1.15, 3)
    return np.clip(albedo * (1.0 + 0.42 * signal), 0.0, 1.0)


def build_atlas(rng: np.random.Generator, size: int, channels: int) -> tuple[TextureAtlas, dict[str, np.ndarray]]:
    """Textures of every category in :data:`PHOTOS` (one per entry) and their mip levels.

    Args:
        size: texture side in texels, a power of two >= 8.
        channels: 3 (RGB) or 1 (grey, BT.601 luma of the RGB texture).

    Returns:
        The atlas and the atlas ids of each category (``"ground"``, ``"facade"``, ``"clutter"``).
    """
    textures, ids = [], {}
    for cat, names in PHOTOS.items():
        ids[cat] = np.arange(len(textures), len(textures) + len(names))
        textures += [_make_texture(rng, None if n is None else _photo(n), size) for n in names]
    lev = np.stack(textures).astype(np.float32)
    if channels == 1:
        lev = (lev @ LUMA.astype(np.float32))[..., None]
    levels = [lev]
    while levels[-1].shape[1] > 4:
        a = levels[-1]
        levels.append(0.25 * (a[:, 0::2, 0::2] + a[:, 1::2, 0::2] + a[:, 0::2, 1::2] + a[:, 1::2, 1::2]))
    offsets = np.cumsum([0] + [a.shape[0] * a.shape[1] * a.shape[2] for a in levels[:-1]]).astype(np.int64)
    flat = np.concatenate([a.reshape(-1, channels) for a in levels])
    return TextureAtlas(flat=flat, offsets=offsets, size=size, n_tex=len(textures), channels=channels), ids
