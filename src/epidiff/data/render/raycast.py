"""An exact ray caster of the street scenes: one ray per pixel centre, depth and shaded radiance.

A pixel ``(u, v)`` (integer coordinates at pixel centres) looks along ``d = K^-1 (u, v, 1)``,
whose z component is 1, so the ray parameter of a hit with the plane ``n . X = n . p0`` is the
hit's depth exactly: ``z = (n . p0) / (n . d)`` (camera coordinates). Texture coordinates follow
analytically from the hit point; textures are sampled with trilinear mip-mapping.
"""

from __future__ import annotations

import numpy as np

from .scene import UP, Scene
from .textures import TextureAtlas

__all__ = ["raycast"]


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
        out[q] = (
            max(0, int(np.floor(v.min()))),
            min(H, int(np.ceil(v.max())) + 1),
            max(0, int(np.floor(u.min()))),
            min(W, int(np.ceil(u.max())) + 1),
        )
    return out


def _hash_tiles(ix: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic 32-bit integer hash of ground tile indices (int64 arrays)."""
    h = (ix * 73856093) ^ (iz * 19349663) ^ salt
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)) & 0x7FFFFFFF


def raycast(
    scene: Scene,
    atlas: TextureAtlas,
    T_w_c: np.ndarray,
    K: np.ndarray,
    hw: tuple[int, int],
    near_m: float,
    far_m: float,
    sky_depth_m: float,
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
        hit(
            R.T @ UP,
            R.T @ (np.zeros(3) - c),
            slice(None),
            slice(None),
            e1_c=R.T[:, 0],
            e2_c=R.T[:, 2],
            origin=(o_ix * tile, o_iz * tile),
        )
    # quads: cull by distance and facing, then test the pixels of each screen box
    rel = scene.centre - c
    cand = np.flatnonzero(
        (np.einsum("qi,qi->q", scene.n, c - scene.p0) > 1e-9)
        & (np.linalg.norm(rel, axis=1) < far_m + scene.radius)
        & (rel @ R[:, 2] > near_m - scene.radius)
    )
    p0_c = (scene.p0[cand] - c) @ R
    e1_c, e2_c, n_c = scene.e1[cand] @ R, scene.e2[cand] @ R, scene.n[cand] @ R
    sz = scene.size[cand]
    corners = np.stack(
        [p0_c, p0_c + sz[:, :1] * e1_c, p0_c + sz[:, :1] * e1_c + sz[:, 1:] * e2_c, p0_c + sz[:, 1:] * e2_c], 1
    )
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
