"""Rendering of stereo frames: the plan of a sequence (scene, textures, intrinsics, trajectory)
and its frames with the photometric effects (gain, motion blur, sensor noise).

Photometric effects come from their own random stream and never change the geometry.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Iterator

import cv2
import numpy as np

from epidiff.errors import ConfigError
from epidiff.geometry.se3 import invert_T

from .config import RenderConfig
from .raycast import raycast
from .scene import Scene, build_street_scene
from .textures import LUMA, TextureAtlas, build_atlas
from .trajectory import car_trajectory, drone_trajectory, make_road

__all__ = ["SequencePlan", "StereoFrame", "plan_sequence", "render_stereo_frames"]

_LAYOUT_IDS = {"kitti": 1, "tartanair": 2}
_S0_M = 30.0  # arc length of the first frame (scenery also lies behind the start)
_LOOKAHEAD_M = 250.0  # road and scenery beyond the last frame


@dataclasses.dataclass(frozen=True)
class SequencePlan:
    """Everything a rendered sequence is made of: the scene, the textures (RGB when
    ``color``, else grey), intrinsics ``K (3, 3)``, ``baseline_m`` (right camera at ``+b``
    along x), left-camera poses ``T_w_c (N, 4, 4)`` in the scene's world frame (y down) and
    the seed of the photometric stream."""

    layout: str
    key: str
    scene: Scene
    atlas: TextureAtlas
    K: np.ndarray
    baseline_m: float
    T_w_c: np.ndarray
    photo_seed: np.random.SeedSequence


@dataclasses.dataclass(frozen=True)
class StereoFrame:
    """One rendered frame: ``left``, ``right`` uint8 ``(H, W)`` grey or ``(H, W, 3)`` RGB,
    ``depth_left``, ``depth_right`` float32 ``(H, W)`` metres (exact, photometry-free), and
    ``left_grey``/``right_grey`` uint8 ``(H, W)`` when the frame is RGB, else ``None``."""

    index: int
    left: np.ndarray
    right: np.ndarray
    depth_left: np.ndarray
    depth_right: np.ndarray
    left_grey: np.ndarray | None = None
    right_grey: np.ndarray | None = None


def _intrinsics(cfg: RenderConfig, layout: str) -> tuple[np.ndarray, float]:
    H, W = cfg.height, cfg.width
    if layout == "kitti":
        f = cfg.kitti_fx_1241 * W / 1241.0
        K = np.array([[f, 0.0, 601.8873 * W / 1241.0], [0.0, f, 183.1104 * H / 376.0], [0.0, 0.0, 1.0]])
        return K, float(cfg.kitti_baseline_m)
    f = cfg.tartanair_fx_640
    K = np.array([[f * W / 640.0, 0.0, W / 2.0], [0.0, f * H / 480.0, H / 2.0], [0.0, 0.0, 1.0]])
    return K, float(cfg.tartanair_baseline_m)


def plan_sequence(cfg: RenderConfig, layout: str, key: str, color: bool) -> SequencePlan:
    """Build the scene, textures and trajectory of one sequence, deterministically.

    Args:
        cfg: render parameters.
        layout: ``"kitti"`` (car on a road) or ``"tartanair"`` (drone in the street).
        key: sequence id (``"00"``) or trajectory path (``"neighborhood/Easy/P000"``); the
            seed is ``SeedSequence([cfg.seed, layout id, crc32(key)])``.
        color: RGB textures (else grey).
    """
    if layout not in _LAYOUT_IDS:
        raise ConfigError(f"layout: expected one of {sorted(_LAYOUT_IDS)}, got {layout!r}")
    ss = np.random.SeedSequence([int(cfg.seed), _LAYOUT_IDS[layout], zlib.crc32(key.encode())])
    tex_ss, road_ss, traj_ss, scene_ss, photo_ss = ss.spawn(5)
    n = cfg.n_frames
    step_max = 1.3 * cfg.car_step_m if layout == "kitti" else cfg.drone_step_m[1]
    length = _S0_M + n * step_max + _LOOKAHEAD_M
    road = make_road(np.random.default_rng(road_ss), length, cfg.road_kappa_max)
    rng = np.random.default_rng(traj_ss)
    if layout == "kitti":
        T = car_trajectory(rng, road, n, cfg.car_step_m, cfg.camera_height_m, cfg.car_vibration_deg, _S0_M)
    else:
        T = drone_trajectory(rng, road, n, cfg.drone_step_m, cfg.drone_ypr_deg, cfg.drone_period_frames, _S0_M)
    atlas, ids = build_atlas(np.random.default_rng(tex_ss), cfg.texture_size, 3 if color else 1)
    scene = build_street_scene(np.random.default_rng(scene_ss), road, (0.0, length), ids, cfg.texture_size, cfg.texel_m)
    K, b = _intrinsics(cfg, layout)
    return SequencePlan(layout, key, scene, atlas, K, b, T, photo_ss)


def _flow(depth: np.ndarray, K: np.ndarray, T_k_j: np.ndarray) -> np.ndarray:
    """Image motion ``(H, W, 2)`` px of every pixel from frame k to j: lift with ``depth``
    (``X = z K^-1 x``), map with the point transform ``inv(T_k_j)`` (docs/CONVENTIONS.md), project."""
    H, W = depth.shape
    Ti = invert_T(T_k_j)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    X = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    Xj = X @ Ti[:3, :3].T.astype(np.float32) + Ti[:3, 3].astype(np.float32)
    zj = np.maximum(Xj[..., 2], 1e-3)
    flow = np.stack([K[0, 0] * Xj[..., 0] / zj + K[0, 2] - u, K[1, 1] * Xj[..., 1] / zj + K[1, 2] - v], -1)
    return flow.astype(np.float32)


def _motion_blur(img: np.ndarray, flow: np.ndarray, blur_px: float) -> np.ndarray:
    """Average ``img`` along each pixel's streak ``flow * blur_px / median|flow|`` (capped)."""
    mag = np.linalg.norm(flow, axis=-1)
    med = float(np.median(mag))
    if med < 1e-6:
        return img
    streak = (flow * (blur_px / med)).astype(np.float32)
    streak *= np.minimum(1.0, 3.0 * blur_px / np.maximum(mag * (blur_px / med), 1e-6))[..., None]
    taps = int(np.clip(np.ceil(3.0 * blur_px) + 1, 2, 15))
    H, W = img.shape[:2]
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    acc = np.zeros_like(img)
    for tau in np.linspace(-0.5, 0.5, taps, dtype=np.float32):
        acc += cv2.remap(
            img, u + tau * streak[..., 0], v + tau * streak[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        ).reshape(img.shape)
    return acc / taps


def _to_u8(img: np.ndarray, gain: float, noise_sigma: float, rng: np.random.Generator) -> np.ndarray:
    out = img * np.float32(255.0 * gain)
    if noise_sigma > 0:
        out += rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_stereo_frames(plan: SequencePlan, cfg: RenderConfig) -> Iterator[StereoFrame]:
    """Render the frames of ``plan`` in order (left at ``T_w_c[k]``, right at
    ``T_w_c[k] @ [I | (b, 0, 0)]``), then apply gain, motion blur and noise (in that order)."""
    H, W = cfg.height, cfg.width
    T_c0_c1 = np.eye(4)
    T_c0_c1[0, 3] = plan.baseline_m
    rng = np.random.default_rng(plan.photo_seed)
    log_gain = 0.0
    n = len(plan.T_w_c)
    for k in range(n):
        if k > 0 and cfg.exposure_jitter > 0:
            log_gain = cfg.exposure_reversion * log_gain + rng.normal(0.0, cfg.exposure_jitter)
        gain = float(np.exp(log_gain))
        out = []
        for T_c in (np.eye(4), T_c0_c1):
            T_w = plan.T_w_c[k] @ T_c
            img, depth = raycast(plan.scene, plan.atlas, T_w, plan.K, (H, W), cfg.near_m, cfg.far_m, cfg.sky_depth_m)
            if cfg.blur_px > 0 and n > 1:
                j, sign = (k + 1, 1.0) if k + 1 < n else (k - 1, -1.0)
                T_k_j = invert_T(T_w) @ plan.T_w_c[j] @ T_c
                img = _motion_blur(img, sign * _flow(depth, plan.K, T_k_j), cfg.blur_px)
            grey = None
            if img.shape[2] == 3:
                grey = _to_u8(img @ LUMA.astype(np.float32), gain, cfg.noise_sigma, rng)
                img_u8 = _to_u8(img, gain, cfg.noise_sigma, rng)
            else:
                img_u8 = _to_u8(img[..., 0], gain, cfg.noise_sigma, rng)
            out.append((img_u8, depth, grey))
        (left, dl, gl), (right, dr, gr) = out
        yield StereoFrame(k, left, right, dl, dr, gl, gr)
