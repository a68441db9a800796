"""epidiff.geometry.se3 against scipy's Rotation, closed forms and the real KITTI poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epidiff.errors import ConfigError
from epidiff.geometry.se3 import (
    R_to_quat_xyzw,
    invert_T,
    make_T,
    orthonormalize,
    point_transform,
    quat_xyzw_to_R,
    relative_pose,
    rotation_angle_deg,
    so3_exp,
)

RNG = np.random.default_rng(7)


def _random_T(n: int) -> np.ndarray:
    return make_T(Rotation.random(n, random_state=3).as_matrix(), RNG.normal(size=(n, 3)) * 5)


def _read_kitti_poses(path) -> np.ndarray:
    rows = np.loadtxt(path)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return T


class TestTransforms:
    def test_invert_matches_linalg_inv_batched(self):
        T = _random_T(6).reshape(2, 3, 4, 4)
        np.testing.assert_allclose(invert_T(T), np.linalg.inv(T), atol=1e-12)
        np.testing.assert_allclose(invert_T(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)

    def test_relative_pose_and_point_transform(self):
        T_w_ci, T_w_cj = _random_T(2)
        T_i_j = relative_pose(T_w_ci, T_w_cj)
        np.testing.assert_allclose(T_w_ci @ T_i_j, T_w_cj, atol=1e-12)
        R, t = point_transform(T_i_j)
        X_w = RNG.normal(size=(10, 3))
        X_i = (invert_T(T_w_ci) @ np.c_[X_w, np.ones(10)].T).T[:, :3]
        X_j = (invert_T(T_w_cj) @ np.c_[X_w, np.ones(10)].T).T[:, :3]
        np.testing.assert_allclose(X_i @ R.T + t, X_j, atol=1e-10)  # X_j = R X_i + t

    def test_shape_errors_are_readable(self):
        with pytest.raises(ConfigError, match=r"invert_T: T must have shape \(\*, 4, 4\), got \(3, 3\)"):
            invert_T(np.eye(3))
        with pytest.raises(ConfigError, match="make_T: t"):
            make_T(np.eye(3), np.zeros(4))

    def test_kitti_poses_relative_motion(self, kitti_root):
        T = _read_kitti_poses(kitti_root / "poses" / "06.txt")
        np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)  # frame 0 defines the world
        R, t = point_transform(relative_pose(T[0], T[1]))
        # The car drives forward (+z of camera 0), so scene points come closer: t_z < 0, |t| ~ 1.2 m.
        assert t[2] < -1.0 and 1.0 < np.linalg.norm(t) < 1.5
        assert rotation_angle_deg(R) < 1.0


class TestRotations:
    def test_quaternion_round_trip_vs_scipy(self):
        rot = Rotation.random(50, random_state=1)
        q = rot.as_quat()  # scipy: (x, y, z, w)
        np.testing.assert_allclose(quat_xyzw_to_R(q), rot.as_matrix(), atol=1e-12)
        q_back = R_to_quat_xyzw(rot.as_matrix())
        q_ref = np.where(q[:, 3:4] < 0, -q, q)
        np.testing.assert_allclose(q_back, q_ref, atol=1e-12)

    def test_quaternion_near_180_degrees(self):
        rot = Rotation.from_rotvec(np.array([[np.pi - 1e-9, 0, 0], [0, 0, np.pi], [1.0, 1.0, 1.0]]))
        R = rot.as_matrix()
        np.testing.assert_allclose(quat_xyzw_to_R(R_to_quat_xyzw(R)), R, atol=1e-12)

    def test_so3_exp_vs_scipy_including_tiny_angles(self):
        w = np.concatenate([RNG.normal(size=(20, 3)), RNG.normal(size=(5, 3)) * 1e-7, np.zeros((1, 3))])
        np.testing.assert_allclose(so3_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)

    def test_rotation_angle_precise_for_small_and_large_angles(self):
        angles = np.array([1e-9, 1e-6, 1e-3, 0.5, 2.0, np.pi - 1e-6])
        axes = RNG.normal(size=(len(angles), 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
        np.testing.assert_allclose(rotation_angle_deg(R), np.degrees(angles), rtol=1e-6, atol=1e-12)

    def test_rotation_angle_orthonormalises(self):
        R = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
        noisy = R + 1e-7 * RNG.normal(size=(3, 3))
        assert abs(rotation_angle_deg(noisy) - np.degrees(0.3)) < 1e-4
        np.testing.assert_allclose(np.linalg.det(orthonormalize(noisy)), 1.0, atol=1e-12)
