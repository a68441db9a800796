"""Textured street scenes: box buildings and clutter along a curved road, as planar quads.

World frame: docs/CONVENTIONS.md's camera convention applied to the world, x right, y DOWN,
z forward at the start of the road; the ground is the plane ``y = 0`` ("up" is ``-y``).
The scene is a ground plane (tiled with textures), box buildings along a curved road and
small clutter boxes, all made of planar rectangles ("quads"), drawn by
:func:`epidiff.data.render.raycast.raycast`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from .trajectory import Road

__all__ = ["UP", "Scene", "build_street_scene"]

UP = np.array([0.0, -1.0, 0.0])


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
        return (
            r.integers(0, 1 << 30, 5),
            r.uniform(0, texture_size, (5, 2)),
            r.uniform(0.85, 1.15, 5),
            r.uniform(0.8, 1.1, 5),
        )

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
        edge = np.concatenate(
            [np.stack([u, np.full_like(u, e)], -1) for e in (-1, 1)]
            + [np.stack([np.full_like(u, e), u], -1) for e in (-1, 1)]
        )
        lx, lz = edge[:, 0] * hx, edge[:, 1] * hz
        if tree.query(np.stack([cx + lx * ca + lz * sa, cz - lx * sa + lz * ca], -1))[0].min() < clear:
            continue
        for i, (p0, e1, e2, _, sz) in enumerate(_box_quads(cx, cz, yaw, hx, hz, h)):
            rows.append(
                (
                    p0,
                    e1,
                    e2,
                    sz,
                    ids[attrs[0][i] % len(ids)],
                    attrs[1][i],
                    (1.0 if building else 0.6) * texel_m * attrs[2][i],
                    attrs[3][i],
                )
            )
    Q = len(rows)
    p0, e1, e2 = (np.array([r[k] for r in rows], dtype=np.float64).reshape(Q, 3) for k in range(3))
    size = np.array([r[3] for r in rows], dtype=np.float64).reshape(Q, 2)
    n = np.cross(e1, e2)
    shade = (0.55 + 0.45 * np.clip(n @ sun, 0, None)) * np.array([r[7] for r in rows])
    centre = p0 + 0.5 * (size[:, :1] * e1 + size[:, 1:] * e2)
    return Scene(
        p0=p0,
        e1=e1,
        e2=e2,
        n=n,
        size=size,
        tex=np.array([r[4] for r in rows], dtype=np.int64),
        off=np.array([r[5] for r in rows], dtype=np.float64).reshape(Q, 2),
        texel_m=np.array([r[6] for r in rows], dtype=np.float64),
        shade=shade,
        centre=centre,
        radius=0.5 * np.linalg.norm(size, axis=1),
        ground_tex=np.asarray(tex_ids["ground"], dtype=np.int64),
        ground_tile_m=12.0,
        ground_texel_m=texel_m,
        ground_salt=int(r_salt.integers(1, 2**31 - 1)),
        ground_shade=0.55 + 0.45 * float(UP @ sun),
        sky_horizon=np.array([0.80, 0.84, 0.88]),
        sky_zenith=np.array([0.45, 0.60, 0.85]),
    )
