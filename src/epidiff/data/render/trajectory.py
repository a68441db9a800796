"""Curved roads and the camera trajectories along them: car-like (KITTI) and drone-like (TartanAir).

World frame: docs/CONVENTIONS.md's camera convention applied to the world, x right, y DOWN,
z forward at the start of the road; the ground is the plane ``y = 0``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.ndimage import gaussian_filter1d

__all__ = ["Road", "make_road", "smooth_noise", "car_trajectory", "drone_trajectory"]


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
