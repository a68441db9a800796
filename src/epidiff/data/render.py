"""Seeded renderer of textured street scenes seen by a stereo rig, written in the exact
KITTI odometry and TartanAir v1 layouts (docs/CONVENTIONS.md) so that the readers load it.

The scene, trajectories and ray caster are in :mod:`epidiff.data.render_scene`. Ground
truth is exact: every depth value is the camera-frame z of the first surface hit by the
pixel-centre ray, and the poses are those the images were rendered from. Photometric
effects (gain, motion blur, sensor noise) come from their own random stream and never change
the geometry.

Camera models (documented choices, all parameters of :class:`RenderConfig`):

- KITTI layout: ``fx = fy = kitti_fx_1241 * W / 1241`` (KITTI's 707.0912 at its 1241 px
  width), ``cx = 601.8873 W / 1241``, ``cy = 183.1104 H / 376`` (KITTI's principal point,
  scaled); baseline ``kitti_baseline_m``; ``P0 = K [I | 0]``, ``P1 = K [I | (-b, 0, 0)]``;
  ``P2 = P0`` and ``P3 = P1`` (the colour images are rendered from the grey cameras' centres);
  ``Tr`` is a nominal velodyne-to-camera transform (no lidar is rendered).
- TartanAir layout: K of the dataset scaled per axis, ``fx = tartanair_fx_640 W / 640``,
  ``fy = tartanair_fx_640 H / 480``, ``cx = W / 2``, ``cy = H / 2`` (exactly the dataset's
  320/320/320/240 at 640x480, the size the reader requires); baseline ``tartanair_baseline_m``.
- Sky pixels (no surface within ``far_m``) get depth ``sky_depth_m``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from epidiff.config import to_dict
from epidiff.data import render_scene as rs
from epidiff.data.kitti import normalize_seq_id
from epidiff.errors import ConfigError
from epidiff.geometry.se3 import R_to_quat_xyzw, invert_T
from epidiff.io.atomic import atomic_write

__all__ = [
    "RenderConfig", "StereoFrame", "SequencePlan", "plan_sequence", "render_stereo_frames",
    "render_kitti_layout", "render_tartanair_layout", "camera_to_ned_lines", "CAM_TO_NED_COLUMNS",
    "DEFAULT_KITTI_SEQS",
]

DEFAULT_KITTI_SEQS = tuple(f"{i:02d}" for i in range(11))
# inverse of the reader's NED -> camera reorder [1, 2, 0, 4, 5, 3, 6] (docs/CONVENTIONS.md)
CAM_TO_NED_COLUMNS = (2, 0, 1, 5, 3, 4, 6)
RENDERER_VERSION = 1
_LAYOUT_IDS = {"kitti": 1, "tartanair": 2}
_S0_M = 30.0  # arc length of the first frame (scenery also lies behind the start)
_LOOKAHEAD_M = 250.0  # road and scenery beyond the last frame


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Parameters of one rendered sequence (build with ``epidiff.config.from_dict``).

    Attributes:
        height, width: image size in pixels.
        n_frames: frames per sequence.
        seed: base seed; each KITTI sequence / TartanAir trajectory derives its own from it.
        noise_sigma: std of additive Gaussian sensor noise, grey levels (0-255); 0 = off.
        blur_px: motion blur; streaks along each pixel's true image motion to the next frame,
            scaled so that the median streak is ``blur_px`` pixels (capped at 3x); 0 = off.
        exposure_jitter: std of the per-frame step of the log exposure gain, an AR(1) walk
            ``log g_k = exposure_reversion * log g_{k-1} + N(0, exposure_jitter^2)``; 0 = off.
        exposure_reversion: AR(1) coefficient in [0, 1] (1 = pure random walk).
        write_color: KITTI layout: also write colour ``image_2/``, ``image_3/``.
        write_depth: KITTI layout: also write ``depth_0/NNNNNN.npy`` (float32 metres, left
            camera; not part of the real dataset, ignored by its readers).
        fps: frame rate of ``times.txt`` (Hz).
        texture_size: texture side in texels (power of two); texel_m: metres per texel.
        near_m, far_m: ray-cast depth range (metres); sky_depth_m: depth of sky pixels.
        kitti_fx_1241: KITTI focal length at 1241 px width (scaled by ``width / 1241``).
        kitti_baseline_m, camera_height_m: KITTI rig baseline and camera height (metres).
        car_step_m: mean forward motion per frame (metres); car_vibration_deg: std of the
            pitch and roll vibration (degrees); road_kappa_max: peak road curvature (1/m).
        tartanair_fx_640: TartanAir focal length at 640 px width; tartanair_baseline_m.
        drone_step_m: (min, max) forward motion per frame (metres); drone_ypr_deg: peak yaw
            (about the road heading), pitch and roll (degrees); drone_period_frames: range of
            the periods of their sinusoids (frames).
    """

    height: int = 480
    width: int = 640
    n_frames: int = 100
    seed: int = 0
    noise_sigma: float = 1.0
    blur_px: float = 0.0
    exposure_jitter: float = 0.01
    exposure_reversion: float = 0.9
    write_color: bool = False
    write_depth: bool = True
    fps: float = 10.0
    texture_size: int = 512
    texel_m: float = 0.02
    near_m: float = 0.05
    far_m: float = 300.0
    sky_depth_m: float = 1000.0
    kitti_fx_1241: float = 707.0912
    kitti_baseline_m: float = 0.54
    camera_height_m: float = 1.65
    car_step_m: float = 1.0
    car_vibration_deg: float = 0.15
    road_kappa_max: float = 0.02
    tartanair_fx_640: float = 320.0
    tartanair_baseline_m: float = 0.25
    drone_step_m: tuple[float, float] = (0.1, 0.5)
    drone_ypr_deg: tuple[float, float, float] = (40.0, 15.0, 12.0)
    drone_period_frames: tuple[float, float] = (30.0, 80.0)

    def __post_init__(self) -> None:
        for name in ("drone_step_m", "drone_ypr_deg", "drone_period_frames"):
            value = getattr(self, name)
            want = 3 if name == "drone_ypr_deg" else 2
            if not isinstance(value, (tuple, list)) or len(value) != want:
                raise ConfigError(f"{name}: expected {want} numbers, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        for name, lo in (("height", 16), ("width", 16), ("n_frames", 1), ("texture_size", 8)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigError(f"{name}: expected an int >= {lo}, got {v!r}")
        if self.texture_size & (self.texture_size - 1):
            raise ConfigError(f"texture_size: expected a power of two, got {self.texture_size}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative int, got {self.seed!r}")
        for name in ("noise_sigma", "blur_px", "exposure_jitter", "road_kappa_max", "car_vibration_deg"):
            if not float(getattr(self, name)) >= 0:
                raise ConfigError(f"{name}: expected a number >= 0, got {getattr(self, name)!r}")
        for name in ("fps", "texel_m", "near_m", "kitti_fx_1241", "kitti_baseline_m", "camera_height_m",
                     "car_step_m", "tartanair_fx_640", "tartanair_baseline_m"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"{name}: expected a number > 0, got {getattr(self, name)!r}")
        if not 0 <= self.exposure_reversion <= 1:
            raise ConfigError(f"exposure_reversion: expected a number in [0, 1], got {self.exposure_reversion!r}")
        if not self.near_m < self.far_m <= self.sky_depth_m:
            raise ConfigError(
                f"near_m, far_m, sky_depth_m: expected near_m < far_m <= sky_depth_m, got "
                f"{self.near_m}, {self.far_m}, {self.sky_depth_m}"
            )
        if not 0 < self.drone_step_m[0] <= self.drone_step_m[1]:
            raise ConfigError(f"drone_step_m: expected 0 < min <= max, got {self.drone_step_m}")
        if not 0 < self.drone_period_frames[0] <= self.drone_period_frames[1]:
            raise ConfigError(f"drone_period_frames: expected 0 < min <= max, got {self.drone_period_frames}")
        if self.camera_height_m <= self.near_m:
            raise ConfigError(f"camera_height_m: expected > near_m = {self.near_m}, got {self.camera_height_m}")


@dataclasses.dataclass(frozen=True)
class SequencePlan:
    """Everything a rendered sequence is made of: the scene, the textures (RGB when
    ``color``, else grey), intrinsics ``K (3, 3)``, ``baseline_m`` (right camera at ``+b``
    along x), left-camera poses ``T_w_c (N, 4, 4)`` in the scene's world frame (y down) and
    the seed of the photometric stream."""

    layout: str
    key: str
    scene: rs.Scene
    atlas: rs.TextureAtlas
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
    road = rs.make_road(np.random.default_rng(road_ss), length, cfg.road_kappa_max)
    rng = np.random.default_rng(traj_ss)
    if layout == "kitti":
        T = rs.car_trajectory(rng, road, n, cfg.car_step_m, cfg.camera_height_m, cfg.car_vibration_deg, _S0_M)
    else:
        T = rs.drone_trajectory(rng, road, n, cfg.drone_step_m, cfg.drone_ypr_deg, cfg.drone_period_frames, _S0_M)
    atlas, ids = rs.build_atlas(np.random.default_rng(tex_ss), cfg.texture_size, 3 if color else 1)
    scene = rs.build_street_scene(np.random.default_rng(scene_ss), road, (0.0, length), ids,
                                  cfg.texture_size, cfg.texel_m)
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
        acc += cv2.remap(img, u + tau * streak[..., 0], v + tau * streak[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT).reshape(img.shape)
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
            img, depth = rs.raycast(plan.scene, plan.atlas, T_w, plan.K, (H, W), cfg.near_m, cfg.far_m, cfg.sky_depth_m)
            if cfg.blur_px > 0 and n > 1:
                j, sign = (k + 1, 1.0) if k + 1 < n else (k - 1, -1.0)
                T_k_j = invert_T(T_w) @ plan.T_w_c[j] @ T_c
                img = _motion_blur(img, sign * _flow(depth, plan.K, T_k_j), cfg.blur_px)
            grey = None
            if img.shape[2] == 3:
                grey = _to_u8(img @ rs.LUMA.astype(np.float32), gain, cfg.noise_sigma, rng)
                img_u8 = _to_u8(img, gain, cfg.noise_sigma, rng)
            else:
                img_u8 = _to_u8(img[..., 0], gain, cfg.noise_sigma, rng)
            out.append((img_u8, depth, grey))
        (left, dl, gl), (right, dr, gr) = out
        yield StereoFrame(k, left, right, dl, dr, gl, gr)


# ----------------------------------------------------------------------------- writers


def _write_bytes(path: Path, data: bytes) -> None:
    """Write bulk data (images, depth) atomically: temporary file in the same folder, then
    ``os.replace``; no fsync per file (7 ms each here): the fsync-ed ``render_config.json``,
    written last, marks a finished sequence."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_png(path: Path, img: np.ndarray) -> None:
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _write_bytes(path, buf.tobytes())


def _write_npy(path: Path, arr: np.ndarray) -> None:
    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(arr), allow_pickle=False)
    _write_bytes(path, bio.getvalue())


def _write_text(path: Path, text: str) -> None:
    """Metadata files: :func:`epidiff.io.atomic.atomic_write` (fsync-ed, then renamed)."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


def _fmt(values: np.ndarray, spec: str) -> str:
    return " ".join(spec % v for v in np.asarray(values, dtype=np.float64).ravel())


def camera_to_ned_lines(T_w_c: np.ndarray) -> np.ndarray:
    """Camera-frame poses ``(N, 4, 4)`` -> TartanAir pose rows ``(N, 7)`` ``tx ty tz qx qy qz qw``
    in NED: ``T_ned = A^T T_cam A`` with camera axes ``(y_ned, z_ned, x_ned)``, i.e. the
    columns of ``(t, quat_xyzw)`` reordered by :data:`CAM_TO_NED_COLUMNS`, the exact inverse
    of docs/CONVENTIONS.md's ``[1, 2, 0, 4, 5, 3, 6]``."""
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ConfigError(f"T_w_c: expected shape (N, 4, 4), got {T.shape}")
    cam = np.concatenate([T[:, :3, 3], R_to_quat_xyzw(T[:, :3, :3])], axis=1)
    return cam[:, list(CAM_TO_NED_COLUMNS)]


def _meta(cfg: RenderConfig, layout: str, key: str) -> dict[str, Any]:
    return json.loads(json.dumps({"renderer": "epidiff.data.render", "version": RENDERER_VERSION,
                                  "layout": layout, "key": key, "config": to_dict(cfg)}))


def _is_complete(folder: Path, meta: dict[str, Any], files: Sequence[Path]) -> bool:
    path = folder / "render_config.json"
    try:
        same = json.loads(path.read_text()) == meta
    except (OSError, ValueError):
        return False
    return same and all(p.is_file() for p in files)


def _clear(dirs: Sequence[Path], files: Sequence[Path]) -> None:
    """Remove outputs of an earlier render (only the renderer's own file names)."""
    for d in dirs:
        if d.is_dir():
            for p in d.iterdir():
                stem = p.name.split("_")[0].split(".")[0]
                if p.is_file() and len(stem) == 6 and stem.isdigit() and p.suffix in (".png", ".npy"):
                    p.unlink()
    for p in files:
        p.unlink(missing_ok=True)


def render_kitti_layout(
    out_root: str | Path, seqs: Sequence[str | int] = DEFAULT_KITTI_SEQS, cfg: RenderConfig | None = None,
    progress: bool = True,
) -> list[Path]:
    """Render KITTI-odometry-layout sequences (car-like motion, grey stereo pair).

    Writes ``out_root/sequences/SS/image_0|image_1/NNNNNN.png`` (grey), optionally
    ``image_2|image_3`` (colour) and ``depth_0/NNNNNN.npy``, ``calib.txt`` (``P0..P3``, ``Tr``,
    ``%.12e``), ``times.txt``, ``render_config.json``, and ``out_root/poses/SS.txt`` (row-major
    3x4 ``T_w_c`` of the left camera relative to frame 0; the first line is the identity).
    Every file is written atomically; a sequence whose ``render_config.json`` matches ``cfg``
    and whose files all exist is skipped, any other is re-rendered.

    Args:
        out_root: dataset root (created if needed).
        seqs: sequence ids (``"00"`` or ``0``); each gets its own seed from ``cfg.seed``.
        cfg: render parameters (defaults: :class:`RenderConfig`).
        progress: show a tqdm progress bar per sequence.

    Returns:
        The sequence folders ``out_root/sequences/SS``, in the order of ``seqs``.
    """
    cfg = RenderConfig() if cfg is None else cfg
    root = Path(out_root)
    out = []
    for seq in seqs:
        sid = normalize_seq_id(seq)
        seq_dir = root / "sequences" / sid
        pose_path = root / "poses" / f"{sid}.txt"
        cams = ["image_0", "image_1"] + (["image_2", "image_3"] if cfg.write_color else [])
        dirs = [seq_dir / c for c in cams] + ([seq_dir / "depth_0"] if cfg.write_depth else [])
        names = [f"{k:06d}" for k in range(cfg.n_frames)]
        files = [d / f"{nm}{'.npy' if d.name == 'depth_0' else '.png'}" for d in dirs for nm in names]
        fixed = [seq_dir / "calib.txt", seq_dir / "times.txt", pose_path]
        meta = _meta(cfg, "kitti", sid)
        out.append(seq_dir)
        if _is_complete(seq_dir, meta, files + fixed):
            continue
        _clear([seq_dir / c for c in ("image_0", "image_1", "image_2", "image_3", "depth_0")],
               fixed + [seq_dir / "render_config.json"])
        for d in dirs + [pose_path.parent]:
            d.mkdir(parents=True, exist_ok=True)
        plan = plan_sequence(cfg, "kitti", sid, color=cfg.write_color)
        for fr in tqdm(render_stereo_frames(plan, cfg), total=cfg.n_frames, desc=f"render kitti {sid}",
                       disable=not progress, leave=False):
            nm = names[fr.index]
            _write_png(seq_dir / "image_0" / f"{nm}.png", fr.left if fr.left_grey is None else fr.left_grey)
            _write_png(seq_dir / "image_1" / f"{nm}.png", fr.right if fr.right_grey is None else fr.right_grey)
            if cfg.write_color:
                _write_png(seq_dir / "image_2" / f"{nm}.png", fr.left)
                _write_png(seq_dir / "image_3" / f"{nm}.png", fr.right)
            if cfg.write_depth:
                _write_npy(seq_dir / "depth_0" / f"{nm}.npy", fr.depth_left)
        K, b = plan.K, plan.baseline_m
        P0 = np.hstack([K, np.zeros((3, 1))])
        P1 = K @ np.hstack([np.eye(3), [[-b], [0.0], [0.0]]])
        Tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
        mats = (("P0", P0), ("P1", P1), ("P2", P0), ("P3", P1), ("Tr", Tr))
        calib = "".join(f"{k}: {_fmt(P, '%.12e')}\n" for k, P in mats)
        _write_text(seq_dir / "calib.txt", calib)
        times = np.arange(cfg.n_frames) / cfg.fps
        _write_text(seq_dir / "times.txt", "".join(f"{t:.6e}\n" for t in times))
        T_rel = invert_T(plan.T_w_c[0]) @ plan.T_w_c
        T_rel[0] = np.eye(4)
        _write_text(pose_path, "".join(_fmt(T[:3], "%.12e") + "\n" for T in T_rel))
        _write_text(seq_dir / "render_config.json", json.dumps(meta, indent=2) + "\n")
    return out


def render_tartanair_layout(
    out_root: str | Path, cfg: RenderConfig | None = None, env: str = "neighborhood",
    difficulty: str = "Easy", traj: str = "P000", progress: bool = True,
) -> Path:
    """Render one TartanAir-v1-layout trajectory (6-DoF drone-like motion, RGB stereo).

    Writes ``out_root/env/difficulty/traj/image_left/NNNNNN_left.png``,
    ``image_right/NNNNNN_right.png`` (RGB PNG), ``depth_left/NNNNNN_left_depth.npy`` (float32
    metres), ``pose_left.txt`` and ``pose_right.txt`` (``tx ty tz qx qy qz qw`` in NED, see
    :func:`camera_to_ned_lines`, ``%.18e`` like the dataset) and ``render_config.json``;
    atomic per file, skipped when already rendered with the same ``cfg``. The written poses
    are the renderer's world-frame poses (the first is not the identity, as in TartanAir).

    Returns:
        The trajectory folder.
    """
    cfg = RenderConfig() if cfg is None else cfg
    for name, value in (("env", env), ("difficulty", difficulty), ("traj", traj)):
        if not isinstance(value, str) or not value or "/" in value or value in (".", ".."):
            raise ConfigError(f"{name}: expected a folder name, got {value!r}")
    folder = Path(out_root) / env / difficulty / traj
    key = f"{env}/{difficulty}/{traj}"
    names = [f"{k:06d}" for k in range(cfg.n_frames)]
    files = ([folder / "image_left" / f"{n}_left.png" for n in names]
             + [folder / "image_right" / f"{n}_right.png" for n in names]
             + [folder / "depth_left" / f"{n}_left_depth.npy" for n in names])
    fixed = [folder / "pose_left.txt", folder / "pose_right.txt"]
    meta = _meta(cfg, "tartanair", key)
    if _is_complete(folder, meta, files + fixed):
        return folder
    dirs = [folder / d for d in ("image_left", "image_right", "depth_left")]
    _clear(dirs, fixed + [folder / "render_config.json"])
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    plan = plan_sequence(cfg, "tartanair", key, color=True)
    for fr in tqdm(render_stereo_frames(plan, cfg), total=cfg.n_frames, desc=f"render tartanair {key}",
                   disable=not progress, leave=False):
        n = names[fr.index]
        _write_png(folder / "image_left" / f"{n}_left.png", fr.left)
        _write_png(folder / "image_right" / f"{n}_right.png", fr.right)
        _write_npy(folder / "depth_left" / f"{n}_left_depth.npy", fr.depth_left)
    T_c0_c1 = np.eye(4)
    T_c0_c1[0, 3] = plan.baseline_m
    for path, T in ((fixed[0], plan.T_w_c), (fixed[1], plan.T_w_c @ T_c0_c1)):
        _write_text(path, "".join(_fmt(r, "%.18e") + "\n" for r in camera_to_ned_lines(T)))
    _write_text(folder / "render_config.json", json.dumps(meta, indent=2) + "\n")
    return folder
