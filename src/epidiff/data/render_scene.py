"""Textured street scenes, camera trajectories and an exact ray caster (for :mod:`render`).

World frame: docs/CONVENTIONS.md's camera convention applied to the world, x right, y DOWN,
z forward at the start of the road; the ground is the plane ``y = 0`` ("up" is ``-y``).
The scene is a ground plane (tiled with textures), box buildings along a curved road and
small clutter boxes, all made of planar rectangles ("quads"). A pixel ``(u, v)`` (integer
coordinates at pixel centres) looks along ``d = K^-1 (u, v, 1)``, whose z component is 1, so
the ray parameter of a hit with the plane ``n . X = n . p0`` is the hit's depth exactly:
``z = (n . p0) / (n . d)`` (camera coordinates). Texture coordinates follow analytically
from the hit point; textures are sampled with trilinear mip-mapping.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np
import scipy.fft as sfft
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

__all__ = [
    "TextureAtlas", "build_atlas", "Road", "Scene", "make_road", "build_street_scene",
    "car_trajectory", "drone_trajectory", "raycast",
]

UP = np.array([0.0, -1.0, 0.0])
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
    den = (2 * np.cos(2 * np.pi * np.arange(M) / M)[:, None]
           + 2 * np.cos(2 * np.pi * np.arange(N // 2 + 1) / N)[None] - 4)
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


@dataclasses.dataclass(frozen=True)
class Road:
    """Road centreline sampled every ``ds`` metres: arc length ``s (M,)``, ground position
    ``xz (M, 2)`` (world x, z in metres) and heading ``psi (M,)`` (rad, 0 = world +z)."""

    s: np.ndarray
    xz: np.ndarray
    psi: np.ndarray

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline ``(N, 2)`` and heading ``(N,)`` at arc lengths ``s (N,)`` (linear interp.)."""
        s = np.asarray(s, dtype=np.float64)
        xz = np.stack([np.interp(s, self.s, self.xz[:, 0]), np.interp(s, self.s, self.xz[:, 1])], -1)
        return xz, np.interp(s, self.s, self.psi)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Planar quads ``p0 + a e1 + b e2``, ``0 <= a < size[0]``, ``0 <= b < size[1]`` (metres),
    outward normal ``n = e1 x e2``, plus the textured ground plane ``y = 0`` and a sky.

    Arrays (Q quads): ``p0, e1, e2, n (Q, 3)``, ``size (Q, 2)``, ``tex (Q,)`` atlas ids,
    ``off (Q, 2)`` texel offsets, ``texel_m (Q,)`` metres per texel, ``shade (Q,)`` gains,
    ``centre (Q, 3)``, ``radius (Q,)``. Ground: square tiles of ``ground_tile_m`` whose atlas
    id, offset and gain come from a hash of the tile index salted with ``ground_salt``.
    """

    p0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    n: np.ndarray
    size: np.ndarray
    tex: np.ndarray
    off: np.ndarray
    texel_m: np.ndarray
    shade: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    ground_tex: np.ndarray
    ground_tile_m: float
    ground_texel_m: float
    ground_salt: int
    ground_shade: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray


def smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """Gaussian-filtered white noise ``(n,)``, correlation length ``sigma`` samples, scaled by
    the filter's own gain so that its std is 1 in expectation (independent of ``n``)."""
    pad = int(4 * sigma) + 1
    impulse = np.zeros(2 * pad + 1)
    impulse[pad] = 1.0
    gain = float(np.sqrt(np.sum(gaussian_filter1d(impulse, sigma) ** 2)))
    return gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad : pad + n] / gain


def _sinusoids(rng: np.random.Generator, x: np.ndarray, periods: tuple[float, float], k: int = 3) -> np.ndarray:
    """Sum of ``k`` sinusoids of random period in ``periods``, phase and weight, divided by
    the sum of the weights: values in [-1, 1] (independent of the samples ``x``)."""
    p = rng.uniform(*periods, size=k)
    ph = rng.uniform(0, 2 * np.pi, size=k)
    w = rng.uniform(0.5, 1.0, size=k)
    return (w[:, None] * np.sin(2 * np.pi * x[None] / p[:, None] + ph[:, None])).sum(0) / w.sum()


def make_road(rng: np.random.Generator, length_m: float, kappa_max: float, ds: float = 0.5) -> Road:
    """Smoothly curving road: curvature a sum of sinusoids (wavelengths 120-450 m) with peak
    ``kappa_max`` (1/m), heading its integral, starting at the origin heading +z."""
    s = np.arange(0.0, length_m + ds, ds)
    kappa = kappa_max * _sinusoids(rng, s, (120.0, 450.0))
    psi = np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
    xz = np.zeros((len(s), 2))
    xz[1:, 0] = np.cumsum(np.sin(psi[:-1]) * ds)
    xz[1:, 1] = np.cumsum(np.cos(psi[:-1]) * ds)
    return Road(s=s, xz=xz, psi=psi)


def _rot_y(a: np.ndarray) -> np.ndarray:
    """Yaw about world y (down): maps camera z to ``(sin a, 0, cos a)``. ``(N,) -> (N, 3, 3)``."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _road_poses(road: Road, s, lateral, height, yaw, pitch, roll) -> np.ndarray:
    """``T_w_c (N, 4, 4)``: camera at ``lateral`` m right of the centreline at arc length ``s``,
    ``height`` m above ground, orientation ``R_y(psi + yaw) R_x(pitch) R_z(roll)`` (rad)."""
    xz, psi = road.at(s)
    right = np.stack([np.cos(psi), np.zeros_like(psi), -np.sin(psi)], -1)
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, 3] = np.stack([xz[:, 0], -height, xz[:, 1]], -1) + lateral[:, None] * right
    T[:, :3, :3] = _rot_y(psi + yaw) @ _rot_x(pitch) @ _rot_z(roll)
    return T


def car_trajectory(
    rng: np.random.Generator, road: Road, n: int, step_m: float, height_m: float, vib_deg: float, s0: float
) -> np.ndarray:
    """Car-like forward motion along the road (KITTI): ``step_m`` m/frame +-15 % (smooth),
    lateral wander 0.3 m, heading along the path tangent, pitch/roll vibration of std
    ``vib_deg`` degrees, camera ``height_m`` above ground. Returns ``T_w_c (n, 4, 4)``."""
    r_step, r_lat, r_pitch, r_roll, r_h = rng.spawn(5)  # one stream each: a prefix of a longer run
    pad = 2
    steps = step_m * (1.0 + 0.15 * smooth_noise(r_step, n + pad, 8.0).clip(-2, 2))
    s = s0 + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    lateral = 0.3 * smooth_noise(r_lat, n + pad, 25.0)
    yaw = np.arctan2(np.gradient(lateral, s), 1.0)[:n]  # heading along the path tangent
    vib = np.deg2rad(vib_deg)
    pitch = vib * smooth_noise(r_pitch, n, 2.0)
    roll = vib * smooth_noise(r_roll, n, 2.0)
    height = height_m + 0.01 * smooth_noise(r_h, n, 2.0)
    s, lateral = s[:n], lateral[:n]
    return _road_poses(road, s, lateral, height, yaw, pitch, roll)


def drone_trajectory(
    rng: np.random.Generator,
    road: Road,
    n: int,
    step_range_m: tuple[float, float],
    yaw_pitch_roll_deg: tuple[float, float, float],
    period_frames: tuple[float, float],
    s0: float,
) -> np.ndarray:
    """6-DoF drone-like motion in the road corridor (TartanAir): forward steps in
    ``step_range_m`` (m/frame), lateral +-2.5 m and height 1.8-5.5 m, yaw (about the road
    heading), pitch and roll sums of sinusoids with peaks ``yaw_pitch_roll_deg`` and periods
    ``period_frames``. Returns ``T_w_c (n, 4, 4)``."""
    k = np.arange(n, dtype=np.float64)
    lo, hi = step_range_m
    steps = lo + (hi - lo) * 0.5 * (1.0 + _sinusoids(rng, k, (40.0, 120.0)))
    s = s0 + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    lateral = 2.5 * _sinusoids(rng, k, (60.0, 160.0))
    height = 3.6 + 1.8 * _sinusoids(rng, k, (50.0, 150.0))
    ay, ap, ar = np.deg2rad(yaw_pitch_roll_deg)
    yaw = ay * _sinusoids(rng, k, period_frames)
    pitch = ap * _sinusoids(rng, k, period_frames)
    roll = ar * _sinusoids(rng, k, period_frames)
    return _road_poses(road, s, lateral, height, yaw, pitch, roll)


def _box_quads(cx: float, cz: float, yaw: float, hx: float, hz: float, h: float) -> list[tuple]:
    """The 4 sides and top of a box standing on the ground: ``(p0, e1, e2, n, (A, B))`` each."""
    ax = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
    az = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    base = np.array([cx, 0.0, cz])
    quads = []
    for n, half_n, half_w in ((az, hz, hx), (-az, hz, hx), (ax, hx, hz), (-ax, hx, hz)):
        e2 = UP
        e1 = np.cross(e2, n)
        p0 = base + half_n * n - half_w * e1
        quads.append((p0, e1, e2, n, (2 * half_w, h)))
    e1 = ax
    e2 = np.cross(UP, e1)
    quads.append((base + h * UP - hx * e1 - hz * e2, e1, e2, UP, (2 * hx, 2 * hz)))
    return quads


def build_street_scene(
    rng: np.random.Generator,
    road: Road,
    s_range: tuple[float, float],
    tex_ids: dict[str, np.ndarray],
    texture_size: int,
    texel_m: float,
) -> Scene:
    """Buildings on both sides of ``road`` over arc lengths ``s_range`` (6-22 m long, 6-15 m
    deep, 5-25 m high, front faces 7.5-10 m from the centreline, gaps 0-8 m), clutter boxes
    (0.4-4 m) 4.5-7 m from the centreline, every box dropped if its footprint comes closer to
    the centreline than its clearance (6 m buildings, 4 m clutter) at any other arc length.

    Args:
        tex_ids: atlas ids per category ``"ground"``, ``"facade"``, ``"clutter"``.
        texture_size: atlas tile size in texels (offsets are drawn in ``[0, size)``).
        texel_m: metres per texel of facades (clutter uses 0.6x, the ground 1x).
    """
    # one stream per (side, kind) and per-box draws: a longer road only appends boxes
    r_salt, *streams = rng.spawn(5)
    boxes = []  # (cx, cz, yaw, hx, hz, h, clearance, face attributes)

    def faces(r: np.random.Generator) -> tuple[np.ndarray, ...]:
        """Texture choice, texel offset, texel-size and shade jitter of a box's 5 faces."""
        return (r.integers(0, 1 << 30, 5), r.uniform(0, texture_size, (5, 2)), r.uniform(0.85, 1.15, 5),
                r.uniform(0.8, 1.1, 5))

    s_lo, s_hi = s_range
    for side, r_b, r_c in ((-1.0, streams[0], streams[1]), (1.0, streams[2], streams[3])):
        s = s_lo + r_b.uniform(0, 10)
        while s < s_hi:
            length, depth, height = r_b.uniform(6, 22), r_b.uniform(6, 15), r_b.uniform(5, 25)
            setback = r_b.uniform(7.5, 10.0)
            (xz,), (psi,) = road.at(np.array([s + length / 2]))
            c = xz + side * (setback + depth / 2) * np.array([np.cos(psi), -np.sin(psi)])
            boxes.append((c[0], c[1], psi, length / 2, depth / 2, height, 6.0, faces(r_b)))
            s += length + (r_b.uniform(0, 8) if r_b.random() < 0.7 else r_b.uniform(8, 20))
        s = s_lo + r_c.uniform(0, 5)
        while s < s_hi:
            size = r_c.uniform(0.4, 4.0, size=3) * np.array([1.0, 1.0, 0.7])
            (xz,), (psi,) = road.at(np.array([s]))
            lat = r_c.uniform(4.5, 7.0) + size[:2].max() / 2
            c = xz + side * lat * np.array([np.cos(psi), -np.sin(psi)])
            yaw = psi + r_c.uniform(-0.6, 0.6)
            boxes.append((c[0], c[1], yaw, size[0] / 2, size[1] / 2, size[2] + 0.3, 4.0, faces(r_c)))
            s += r_c.uniform(4, 14)
    tree = cKDTree(road.xz)
    sun = np.array([0.4, -0.8, 0.45]) / np.linalg.norm([0.4, -0.8, 0.45])
    rows = []  # p0, e1, e2, size, tex, off (2), texel, shade jitter
    for cx, cz, yaw, hx, hz, h, clear, attrs in boxes:
        building = clear > 5
        ids = tex_ids["facade"] if building else tex_ids["clutter"]
        u = np.linspace(-1, 1, max(3, int(4 * max(hx, hz)) + 1))
        ca, sa = np.cos(yaw), np.sin(yaw)
        edge = np.concatenate([np.stack([u, np.full_like(u, e)], -1) for e in (-1, 1)]
                              + [np.stack([np.full_like(u, e), u], -1) for e in (-1, 1)])
        lx, lz = edge[:, 0] * hx, edge[:, 1] * hz
        if tree.query(np.stack([cx + lx * ca + lz * sa, cz - lx * sa + lz * ca], -1))[0].min() < clear:
            continue
        for i, (p0, e1, e2, _, sz) in enumerate(_box_quads(cx, cz, yaw, hx, hz, h)):
            rows.append((p0, e1, e2, sz, ids[attrs[0][i] % len(ids)], attrs[1][i],
                         (1.0 if building else 0.6) * texel_m * attrs[2][i], attrs[3][i]))
    Q = len(rows)
    p0, e1, e2 = (np.array([r[k] for r in rows], dtype=np.float64).reshape(Q, 3) for k in range(3))
    size = np.array([r[3] for r in rows], dtype=np.float64).reshape(Q, 2)
    n = np.cross(e1, e2)
    shade = (0.55 + 0.45 * np.clip(n @ sun, 0, None)) * np.array([r[7] for r in rows])
    centre = p0 + 0.5 * (size[:, :1] * e1 + size[:, 1:] * e2)
    return Scene(
        p0=p0, e1=e1, e2=e2, n=n, size=size, tex=np.array([r[4] for r in rows], dtype=np.int64),
        off=np.array([r[5] for r in rows], dtype=np.float64).reshape(Q, 2),
        texel_m=np.array([r[6] for r in rows], dtype=np.float64), shade=shade, centre=centre,
        radius=0.5 * np.linalg.norm(size, axis=1),
        ground_tex=np.asarray(tex_ids["ground"], dtype=np.int64), ground_tile_m=12.0,
        ground_texel_m=texel_m, ground_salt=int(r_salt.integers(1, 2**31 - 1)),
        ground_shade=0.55 + 0.45 * float(UP @ sun),
        sky_horizon=np.array([0.80, 0.84, 0.88]), sky_zenith=np.array([0.45, 0.60, 0.85]),
    )


def _screen_boxes(corners: np.ndarray, K: np.ndarray, H: int, W: int, near: float) -> np.ndarray:
    """Pixel bounding boxes ``(Q, 4)`` ``[r0, r1, c0, c1)`` of quads with camera-frame corners
    ``(Q, 4, 3)`` after clipping at ``z = near``; empty boxes have ``r0 >= r1``."""
    Q = len(corners)
    out = np.zeros((Q, 4), dtype=np.int64)
    z = corners[..., 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for q in range(Q):
        pts = corners[q]
        if (z[q] < near).any():
            clipped = []
            for i in range(4):
                a, b = pts[i], pts[(i + 1) % 4]
                if a[2] >= near:
                    clipped.append(a)
                if (a[2] >= near) != (b[2] >= near):
                    clipped.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
            if not clipped:
                continue
            pts = np.array(clipped)
        u = fx * pts[:, 0] / pts[:, 2] + cx
        v = fy * pts[:, 1] / pts[:, 2] + cy
        out[q] = (max(0, int(np.floor(v.min()))), min(H, int(np.ceil(v.max())) + 1),
                  max(0, int(np.floor(u.min()))), min(W, int(np.ceil(u.max())) + 1))
    return out


def _hash_tiles(ix: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic 32-bit integer hash of ground tile indices (int64 arrays)."""
    h = (ix * 73856093) ^ (iz * 19349663) ^ salt
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)) & 0x7FFFFFFF


def raycast(
    scene: Scene, atlas: TextureAtlas, T_w_c: np.ndarray, K: np.ndarray, hw: tuple[int, int],
    near_m: float, far_m: float, sky_depth_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one pinhole view of ``scene`` by casting one ray per pixel centre.

    Args:
        T_w_c: ``(4, 4)`` camera-to-world pose (docs/CONVENTIONS.md).
        K: ``(3, 3)`` intrinsics (zero skew); pixel ``(u, v)`` integer at pixel centres.
        hw: image size ``(H, W)``.
        near_m, far_m: hits with depth outside ``(near_m, far_m)`` are ignored (sky).
        sky_depth_m: depth written for sky pixels.

    Returns:
        ``radiance (H, W, C)`` float32 in [0, 1] (C = atlas channels) and ``depth (H, W)``
        float32 metres: the exact z (camera frame) of the first surface hit by each pixel's ray.
    """
    H, W = hw
    R, c = T_w_c[:3, :3], T_w_c[:3, 3]
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    zbuf = np.full((H, W), np.inf, np.float32)
    qid = np.full((H, W), -2, np.int32)  # -2 sky, -1 ground, >= 0 quad
    A = np.zeros((H, W), np.float32)
    B = np.zeros((H, W), np.float32)
    cos_t = np.zeros((H, W), np.float32)
    inv_norm = 1.0 / np.sqrt(xn**2 + yn**2 + 1.0)

    def hit(n_c, p0_c, rows, cols, e1_c=None, e2_c=None, origin=(0.0, 0.0), size=None, qi=-1):
        """Intersect the rays of the sub-image ``rows, cols`` with one plane, keep nearer hits."""
        x, y = xn[:, cols], yn[rows, :]
        dn = np.float32(n_c[0]) * x + np.float32(n_c[1]) * y + np.float32(n_c[2])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            z = np.float32(n_c @ p0_c) / dn
            m = (z > near_m) & (z < np.minimum(zbuf[rows, cols], far_m))
            e1, e2 = e1_c.astype(np.float32), e2_c.astype(np.float32)
            a = z * (e1[0] * x + e1[1] * y + e1[2]) - np.float32(e1_c @ p0_c - origin[0])
            b = z * (e2[0] * x + e2[1] * y + e2[2]) - np.float32(e2_c @ p0_c - origin[1])
            if size is not None:
                m &= (a >= 0) & (a < size[0]) & (b >= 0) & (b < size[1])
        for dst, src in ((zbuf, z), (A, a), (B, b), (cos_t, np.abs(dn) * inv_norm[rows, cols])):
            np.copyto(dst[rows, cols], src, where=m)
        np.copyto(qid[rows, cols], np.int32(qi), where=m)

    # ground y = 0 (world), coordinates along world x and z relative to a nearby tile corner
    tile = scene.ground_tile_m
    o_ix, o_iz = int(np.floor(c[0] / tile)), int(np.floor(c[2] / tile))
    if c[1] < -near_m:
        hit(R.T @ UP, R.T @ (np.zeros(3) - c), slice(None), slice(None),
            e1_c=R.T[:, 0], e2_c=R.T[:, 2], origin=(o_ix * tile, o_iz * tile))
    # quads: cull by distance and facing, then test the pixels of each screen box
    rel = scene.centre - c
    cand = np.flatnonzero((np.einsum("qi,qi->q", scene.n, c - scene.p0) > 1e-9)
                          & (np.linalg.norm(rel, axis=1) < far_m + scene.radius)
                          & (rel @ R[:, 2] > near_m - scene.radius))
    p0_c = (scene.p0[cand] - c) @ R
    e1_c, e2_c, n_c = scene.e1[cand] @ R, scene.e2[cand] @ R, scene.n[cand] @ R
    sz = scene.size[cand]
    corners = np.stack([p0_c, p0_c + sz[:, :1] * e1_c, p0_c + sz[:, :1] * e1_c + sz[:, 1:] * e2_c,
                        p0_c + sz[:, 1:] * e2_c], 1)
    boxes = _screen_boxes(corners, K, H, W, near_m)
    for j in np.flatnonzero((boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])):
        r0, r1, c0, c1 = boxes[j]
        hit(n_c[j], p0_c[j], slice(r0, r1), slice(c0, c1), e1_c[j], e2_c[j], size=sz[j], qi=int(cand[j]))

    # shading: texture lookup per hit, sky colour from the world elevation of the ray
    img = np.empty((H, W, atlas.channels), np.float32)
    sky = qid == -2
    elev = np.clip(-(R[1, 0] * xn + R[1, 1] * yn + R[1, 2]) * inv_norm, 0.0, 1.0)[sky][:, None]
    img[sky] = (1 - elev) * atlas.to_channels(scene.sky_horizon) + elev * atlas.to_channels(scene.sky_zenith)
    gnd = qid == -1
    if gnd.any():
        a, b = A[gnd], B[gnd]
        ti, tk = np.floor(a / tile), np.floor(b / tile)
        h = _hash_tiles(ti.astype(np.int64) + o_ix, tk.astype(np.int64) + o_iz, scene.ground_salt)
        tex = scene.ground_tex[h % len(scene.ground_tex)]
        s = scene.ground_texel_m
        u = (a - ti * tile) / s + ((h >> 8) % atlas.size)
        v = (b - tk * tile) / s + ((h >> 18) % atlas.size)
        lam = np.log2(zbuf[gnd] / (K[0, 0] * s * np.sqrt(np.maximum(cos_t[gnd], 0.02))))
        gain = scene.ground_shade * (0.85 + 0.15 * ((h >> 4) % 16) / 15.0)
        img[gnd] = atlas.sample(tex, u, v, lam) * gain[:, None].astype(np.float32)
    obj = qid >= 0
    if obj.any():
        q = qid[obj]
        s = scene.texel_m[q]
        u = A[obj] / s + scene.off[q, 0]
        v = (scene.size[q, 1] - B[obj]) / s + scene.off[q, 1]
        lam = np.log2(zbuf[obj] / (K[0, 0] * s * np.sqrt(np.maximum(cos_t[obj], 0.02))))
        img[obj] = atlas.sample(scene.tex[q], u, v, lam) * scene.shade[q][:, None].astype(np.float32)
    depth = np.where(sky, np.float32(sky_depth_m), zbuf).astype(np.float32)
    return np.clip(img, 0.0, 1.0), depth
