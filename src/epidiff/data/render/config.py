"""Parameters of one rendered sequence (:class:`RenderConfig`), checked when built."""

from __future__ import annotations

import dataclasses

from epidiff.checks import is_int, require_floats
from epidiff.errors import ConfigError

__all__ = ["RenderConfig"]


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
            if not is_int(v) or v < lo:
                raise ConfigError(f"{name}: expected an int >= {lo}, got {v!r}")
        if self.texture_size & (self.texture_size - 1):
            raise ConfigError(f"texture_size: expected a power of two, got {self.texture_size}")
        if not is_int(self.seed) or self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative int, got {self.seed!r}")
        require_floats(
            self, ("noise_sigma", "blur_px", "exposure_jitter", "road_kappa_max", "car_vibration_deg"), "", strict=False
        )
        require_floats(
            self,
            (
                "fps",
                "texel_m",
                "near_m",
                "kitti_fx_1241",
                "kitti_baseline_m",
                "camera_height_m",
                "car_step_m",
                "tartanair_fx_640",
                "tartanair_baseline_m",
            ),
            "",
        )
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
