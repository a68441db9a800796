"""TartanAir v1 reader: the real excerpt, the NED conversion (closed form and photometric), bad inputs."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from epidiff.data.depth import depth_cache_dir
from epidiff.data.tartanair import (
    TARTANAIR_BASELINE_M,
    TARTANAIR_K,
    load_tartanair_trajectory,
    read_tartanair_poses,
    tartanair_depth,
)
from epidiff.data.types import StereoSequence
from epidiff.errors import ConfigError, DatasetError

# Camera axes in NED coordinates: x_cam = y_ned (right), y_cam = z_ned (down), z_cam = x_ned (forward).
A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _hamilton_R(q: np.ndarray) -> np.ndarray:
    """Closed-form rotation of a unit quaternion (x, y, z, w), Hamilton convention."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ned_to_cam(line: np.ndarray) -> np.ndarray:
    """Independent reference: T_cam = A4 T_ned A4^T."""
    T_ned = np.eye(4)
    T_ned[:3, :3] = _hamilton_R(line[3:])
    T_ned[:3, 3] = line[:3]
    A4 = np.eye(4)
    A4[:3, :3] = A
    return A4 @ T_ned @ A4.T


def _photometric_error(
    seq: StereoSequence, i: int, j: int, T_i_j: np.ndarray, shift=(0.0, 0.0), min_inside: float = 0.5
) -> float:
    """Lift a pixel grid of frame i with its depth, move it by inv(T_i_j), project into j,
    return the mean absolute grey difference (SPEC 1: X_j = R X_i + t, (R, t) = inv(T_i_j))."""
    g0 = seq.load_left(i).astype(np.float32)
    g1 = seq.load_left(j).astype(np.float32)
    depth = seq.load_depth(i)
    H, W = seq.image_size
    v, u = np.mgrid[16 : H - 16 : 8, 16 : W - 16 : 8].reshape(2, -1).astype(np.float64)
    z = depth[v.astype(int), u.astype(int)].astype(np.float64)
    X = np.linalg.inv(seq.K) @ np.stack([u, v, np.ones_like(u)]) * z
    T = np.linalg.inv(T_i_j)
    X1 = T[:3, :3] @ X + T[:3, 3:]
    x1 = seq.K @ (X1 / X1[2])
    u1, v1 = x1[0] + shift[0], x1[1] + shift[1]
    ok = (X1[2] > 0.1) & (u1 >= 0) & (u1 <= W - 1) & (v1 >= 0) & (v1 <= H - 1)
    assert ok.mean() > min_inside, f"only {ok.mean():.0%} of the points project into frame {j}"
    warped = cv2.remap(g1, u1[ok].astype(np.float32)[None], v1[ok].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
    return float(np.abs(warped - g0[v[ok].astype(int), u[ok].astype(int)]).mean())


def link_trajectory(src: Path, dst: Path, folders=("image_left", "depth_left"), n: int | None = None) -> Path:
    """A copy of a trajectory folder made of symlinks (pose file copied so it can be edited)."""
    dst.mkdir(parents=True)
    for name in folders:
        (dst / name).mkdir()
        files = sorted((src / name).iterdir())[:n]
        for f in files:
            (dst / name / f.name).symlink_to(f)
    lines = (src / "pose_left.txt").read_text().splitlines()[:n]
    (dst / "pose_left.txt").write_text("\n".join(lines) + "\n")
    return dst


class TestRealExcerpt:
    def test_trajectory(self, tartanair_root: Path) -> None:
        seq = load_tartanair_trajectory(tartanair_root)
        assert len(seq) == 10 and seq.layout == "tartanair" and seq.name == "tartanair/P000"
        assert seq.image_size == (480, 640)
        np.testing.assert_array_equal(seq.K, [[320, 0, 320], [0, 320, 240], [0, 0, 1]])
        assert seq.baseline_m == 0.25
        assert seq.right_paths is None and seq.depth_paths is not None
        depth = seq.load_depth(0)
        assert depth.dtype == np.float32 and depth.shape == (480, 640) and np.all(depth > 0)
        np.testing.assert_array_equal(depth, np.load(tartanair_root / "depth_left" / "000000_left_depth.npy"))
        rgb = seq.load_left(4, color=True)
        ref = cv2.imread(str(tartanair_root / "image_left" / "000004_left.png"), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(rgb, ref[..., ::-1])
        assert seq.load_left(4).shape == (480, 640)
        with pytest.raises(DatasetError, match="no right images"):
            seq.load_right(0)
        assert seq.T_w_c.shape == (10, 4, 4) and np.diff(seq.times).min() > 0
        assert len(load_tartanair_trajectory(tartanair_root, n_frames=3)) == 3

    def test_ned_conversion_closed_form(self, tartanair_root: Path) -> None:
        """Column reorder [1,2,0,4,5,3,6] == A T_ned A^T with the NED->camera axis permutation."""
        raw = np.loadtxt(tartanair_root / "pose_left.txt")
        T = read_tartanair_poses(tartanair_root / "pose_left.txt")
        for k in range(len(raw)):
            np.testing.assert_allclose(T[k], _ned_to_cam(raw[k]), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(A), 1.0)

    def test_ned_semantics(self, tmp_path: Path) -> None:
        """Moving forward in NED (+x) is +z of the camera; a yaw (about z down) is about camera y."""
        a = np.deg2rad(10.0)
        lines = ["0 0 0 0 0 0 1", "1 0 0 0 0 0 1", f"0 0 0 0 0 {float(np.sin(a / 2))!r} {float(np.cos(a / 2))!r}"]
        (tmp_path / "pose_left.txt").write_text("\n".join(lines) + "\n")
        T = read_tartanair_poses(tmp_path / "pose_left.txt")
        np.testing.assert_allclose(T[1][:3, 3], [0, 0, 1], atol=1e-15)
        R_y = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        np.testing.assert_allclose(T[2][:3, :3], R_y, atol=1e-12)  # yaw right = turn towards +x_cam

    @pytest.mark.parametrize("j", [1, 3])
    def test_photometric_consistency(self, tartanair_root: Path, j: int) -> None:
        """Depth + ground-truth relative pose warp frame j onto frame 0 (validates the NED conversion)."""
        seq = load_tartanair_trajectory(tartanair_root)
        T_0_j = seq.T_i_j(0, j)
        good = _photometric_error(seq, 0, j, T_0_j)
        rng = np.random.default_rng(0)
        shifted = np.mean([_photometric_error(seq, 0, j, T_0_j, rng.uniform(-15, 15, 2)) for _ in range(4)])
        assert good < 0.6 * shifted
        # one pixel off in any direction is worse: the alignment is sharp, not just "close"
        for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            assert good < _photometric_error(seq, 0, j, T_0_j, d)
        # the inverse relative pose (a swapped convention) is clearly worse
        assert good < 0.7 * _photometric_error(seq, 0, j, np.linalg.inv(T_0_j), min_inside=0.1)


class TestLayout:
    def test_env_difficulty_traj(self, tartanair_root: Path, tmp_path: Path) -> None:
        link_trajectory(tartanair_root, tmp_path / "neighborhood" / "Easy" / "P000", n=4)
        for diff, traj in (("Easy", "P000"), ("easy", 0), ("EASY", "p000")):
            seq = load_tartanair_trajectory(tmp_path, "neighborhood", diff, traj)
            assert len(seq) == 4 and seq.name == "tartanair/neighborhood/Easy/P000"
        with pytest.raises(DatasetError, match=str(tmp_path / "neighborhood" / "Hard" / "P000")):
            load_tartanair_trajectory(tmp_path, "neighborhood", "hard", 0)
        with pytest.raises(ConfigError, match="difficulty"):
            load_tartanair_trajectory(tmp_path, "neighborhood", "medium", 0)
        with pytest.raises(ConfigError, match="give all three"):
            load_tartanair_trajectory(tmp_path, "neighborhood")
        with pytest.raises(ConfigError, match="traj"):
            load_tartanair_trajectory(tmp_path, "neighborhood", "Easy", "Q1")
        with pytest.raises(DatasetError, match="no image_left/"):
            load_tartanair_trajectory(tmp_path)

    def test_official_zip_nesting(self, tartanair_root: Path, tmp_path: Path) -> None:
        link_trajectory(tartanair_root, tmp_path / "office" / "office" / "Hard" / "P003", n=2)
        assert len(load_tartanair_trajectory(tmp_path, "office", "Hard", 3)) == 2

    def test_right_images_without_depth(self, tartanair_root: Path, tmp_path: Path) -> None:
        traj = link_trajectory(tartanair_root, tmp_path / "P000", folders=("image_left",), n=3)
        with pytest.raises(DatasetError, match=str(traj) + r": neither image_right/ nor depth_left/"):
            load_tartanair_trajectory(traj)
        (traj / "image_right").mkdir()
        for k in range(3):  # use the left images as stand-in right images
            (traj / "image_right" / f"{k:06d}_right.png").symlink_to(
                tartanair_root / "image_left" / f"{k:06d}_left.png"
            )
        seq = load_tartanair_trajectory(traj)
        assert seq.depth_paths is None and seq.load_right(2, color=True).shape == (480, 640, 3)
        (traj / "image_right" / "000001_right.png").unlink()
        with pytest.raises(DatasetError, match=str(traj / "image_right" / "000001_right.png")):
            load_tartanair_trajectory(traj)


class TestBadInputs:
    def test_depth_files(self, tartanair_root: Path, tmp_path: Path) -> None:
        traj = link_trajectory(tartanair_root, tmp_path / "P000", n=3)
        d1 = traj / "depth_left" / "000001_left_depth.npy"
        d1.unlink()
        with pytest.raises(DatasetError, match=str(d1) + ": depth map not found"):
            load_tartanair_trajectory(traj)
        np.save(d1, np.ones((480, 640), np.float64))
        seq = load_tartanair_trajectory(traj)
        with pytest.raises(DatasetError, match=str(d1) + r": depth map is float64 \(480, 640\), expected float32"):
            seq.load_depth(1)
        np.save(d1, np.ones((240, 320), np.float32))
        with pytest.raises(DatasetError, match=str(d1) + r".*\(240, 320\), expected float32 \(480, 640\)"):
            seq.load_depth(1)
        d1.write_text("not a numpy file")
        with pytest.raises(DatasetError, match=str(d1) + ": could not be read"):
            seq.load_depth(1)

    def test_pose_file(self, tartanair_root: Path, tmp_path: Path) -> None:
        traj = link_trajectory(tartanair_root, tmp_path / "P000", n=3)
        pose = traj / "pose_left.txt"
        lines = pose.read_text().splitlines()
        pose.write_text("\n".join(lines[:2]) + "\n")
        with pytest.raises(DatasetError, match=str(pose) + r": 2 poses, expected at least 3"):
            load_tartanair_trajectory(traj)
        pose.write_text("\n".join(lines[:2] + [" ".join(lines[2].split()[:6])]) + "\n")
        with pytest.raises(DatasetError, match=str(pose) + r": line 3 has 6 numbers, expected 7"):
            load_tartanair_trajectory(traj)
        pose.write_text("\n".join(lines[:2] + ["0 0 0 0 0 0 2"]) + "\n")
        with pytest.raises(DatasetError, match=str(pose) + r": pose 2 has quaternion norm 2"):
            load_tartanair_trajectory(traj)
        pose.unlink()
        with pytest.raises(DatasetError, match=str(pose) + ": pose file not found"):
            load_tartanair_trajectory(traj)

    def test_images(self, tartanair_root: Path, tmp_path: Path) -> None:
        traj = link_trajectory(tartanair_root, tmp_path / "P000", n=3)
        img0 = traj / "image_left" / "000000_left.png"
        img0.unlink()
        cv2.imwrite(str(img0), np.zeros((240, 320, 3), np.uint8))
        with pytest.raises(DatasetError, match=str(img0) + r".*\(240, 320\), expected \(480, 640\)"):
            load_tartanair_trajectory(traj)
        img0.unlink()
        img0.symlink_to(tartanair_root / "image_left" / "000000_left.png")
        img2 = traj / "image_left" / "000002_left.png"
        img2.unlink()
        img2.write_bytes(b"\x89PNG broken")
        seq = load_tartanair_trajectory(traj)
        with pytest.raises(DatasetError, match=str(img2) + ": could not be read as an image"):
            seq.load_left(2, color=True)
        shutil.rmtree(traj / "image_left")
        with pytest.raises(DatasetError, match="no image_left/"):
            load_tartanair_trajectory(traj)
        with pytest.raises(ConfigError, match="n_frames"):
            load_tartanair_trajectory(tartanair_root, n_frames=11)


def stereo_trajectory(
    dst: Path, Z: float, n: int = 2, depth_left: np.ndarray | None = None, right: bool = True, seed: int = 0
) -> Path:
    """A TartanAir-layout trajectory of a textured fronto-parallel plane at depth ``Z`` (metres).

    The rig is TartanAir's (fx = 320 px, b = 0.25 m, rectified): a plane point at left column
    ``u`` is seen in the right image at ``u - d`` with ``d = fx b / Z``, so the right image is the
    left one sampled at ``u + d`` (bilinear, sub-pixel). ``depth_left``: also write this (480, 640)
    float32 map as every frame's ``depth_left/`` file.
    """
    rng = np.random.default_rng(seed)
    d = TARTANAIR_K[0, 0] * TARTANAIR_BASELINE_M / Z
    margin = int(np.ceil(d)) + 8
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640 + margin)).astype(np.float32), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    u, v = np.meshgrid(np.arange(640, dtype=np.float32), np.arange(480, dtype=np.float32))
    left = tex[:, :640]
    right_img = cv2.remap(tex, u + np.float32(d), v, cv2.INTER_LINEAR)
    folders = ["image_left"] + (["image_right"] if right else []) + (["depth_left"] if depth_left is not None else [])
    for f in folders:
        (dst / f).mkdir(parents=True)
    for k in range(n):
        cv2.imwrite(
            str(dst / "image_left" / f"{k:06d}_left.png"), np.repeat(left[..., None], 3, 2).round().astype(np.uint8)
        )
        if right:
            cv2.imwrite(
                str(dst / "image_right" / f"{k:06d}_right.png"),
                np.repeat(right_img[..., None], 3, 2).round().astype(np.uint8),
            )
        if depth_left is not None:
            np.save(dst / "depth_left" / f"{k:06d}_left_depth.npy", depth_left.astype(np.float32))
    (dst / "pose_left.txt").write_text("".join(f"{0.1 * k} 0 0 0 0 0 1\n" for k in range(n)))  # NED: forward
    return dst


class TestStereoDepth:
    @pytest.mark.parametrize("Z", [1.9, 3.7, 8.0])
    def test_sgbm_depth_without_depth_left(self, tmp_path: Path, Z: float) -> None:
        traj = stereo_trajectory(tmp_path / "P000", Z)
        seq = load_tartanair_trajectory(traj)
        assert seq.depth_paths is None and seq.has_right and seq.baseline_m == 0.25
        depth = tartanair_depth(seq)
        assert depth.source == "sgbm"
        z = depth(1)
        assert z.dtype == np.float32 and z.shape == (480, 640)
        assert np.isfinite(z).mean() > 0.9
        assert abs(float(np.nanmedian(z)) / Z - 1) < 0.03

    def test_sgbm_depth_is_cached(self, tmp_path: Path) -> None:
        seq = load_tartanair_trajectory(stereo_trajectory(tmp_path / "P000", 3.7))
        cache = depth_cache_dir(tmp_path / "cache", seq)
        first = tartanair_depth(seq, cache_dir=cache)(0)
        assert len(list(cache.glob("000000_left-*.npy"))) == 1
        np.testing.assert_array_equal(tartanair_depth(seq, cache_dir=cache)(0), first)

    def test_dataset_depth_is_used_when_present(self, tmp_path: Path) -> None:
        """With depth_left/ the dataset's maps are returned (here 5 m, the stereo plane is at 3.7 m)."""
        given = np.full((480, 640), 5.0, np.float32)
        seq = load_tartanair_trajectory(stereo_trajectory(tmp_path / "P000", 3.7, depth_left=given))
        depth = tartanair_depth(seq)
        assert depth.source == "dataset"
        np.testing.assert_array_equal(depth(1), given)
        stereo = tartanair_depth(seq, "sgbm")
        assert stereo.source == "sgbm" and abs(float(np.nanmedian(stereo(1))) / 3.7 - 1) < 0.03

    def test_missing_folders_are_named(self, tmp_path: Path) -> None:
        traj = stereo_trajectory(tmp_path / "P000", 3.7, right=False)
        with pytest.raises(DatasetError, match=str(traj) + r": neither image_right/ nor depth_left/"):
            load_tartanair_trajectory(traj)
        # a sequence object without either source (built by hand): the provider names both folders
        bare = StereoSequence(
            name="tartanair/P000",
            root=traj,
            left_paths=sorted((traj / "image_left").iterdir()),
            right_paths=None,
            depth_paths=None,
            K=TARTANAIR_K,
            baseline_m=0.25,
            T_w_c=None,
            times=np.arange(2) / 10.0,
            image_size=(480, 640),
            layout="tartanair",
        )
        with pytest.raises(DatasetError, match=str(traj) + r": no depth .*depth_left/.*image_right/"):
            tartanair_depth(bare)
        seq = load_tartanair_trajectory(stereo_trajectory(tmp_path / "P001", 3.7))
        with pytest.raises(DatasetError, match=str(tmp_path / "P001") + r".*depth_left/ not found"):
            tartanair_depth(seq, "dataset")
        with pytest.raises(ConfigError, match="TartanAir"):
            tartanair_depth(dataclasses.replace(seq, layout="kitti"))

    def test_real_excerpt_uses_its_depth(self, tartanair_root: Path) -> None:
        """The excerpt has depth_left/ and no image_right/: dataset depth; SGBM is refused."""
        seq = load_tartanair_trajectory(tartanair_root, n_frames=2)
        depth = tartanair_depth(seq)
        assert depth.source == "dataset"
        np.testing.assert_array_equal(depth(0), seq.load_depth(0))
        with pytest.raises(DatasetError, match=str(tartanair_root) + r".*image_right/ not found"):
            tartanair_depth(seq, "sgbm")
