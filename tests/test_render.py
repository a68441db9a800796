"""Tests of the scene renderer (epidiff.data.render): layouts, determinism, exact geometry."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epidiff.config import from_dict
from epidiff.data.render import (
    RenderConfig,
    camera_to_ned_lines,
    plan_sequence,
    render_kitti_layout,
    render_stereo_frames,
    render_tartanair_layout,
)
from epidiff.errors import ConfigError

CLEAN = {"noise_sigma": 0.0, "exposure_jitter": 0.0, "blur_px": 0.0}
TINY = {"n_frames": 3, "height": 96, "width": 128, "texture_size": 128}
NUM = r"-?\d\.\d{12}e[+-]\d{2}"


@pytest.fixture(scope="module")
def kitti_tiny(tmp_path_factory):
    cfg = from_dict(RenderConfig, {**TINY, "write_color": True, "seed": 3})
    root = tmp_path_factory.mktemp("kitti_tiny")
    return root, cfg, render_kitti_layout(root, ["00", 1], cfg, progress=False)


@pytest.fixture(scope="module")
def kitti_vga(tmp_path_factory):
    cfg = from_dict(RenderConfig, {**CLEAN, "n_frames": 2, "height": 480, "width": 640})
    root = tmp_path_factory.mktemp("kitti_vga")
    render_kitti_layout(root, ["05"], cfg, progress=False)
    return root, cfg


@pytest.fixture(scope="module")
def tartan_vga(tmp_path_factory):
    cfg = from_dict(RenderConfig, {**CLEAN, "n_frames": 2, "height": 480, "width": 640})
    root = tmp_path_factory.mktemp("tartan_vga")
    return root, cfg, render_tartanair_layout(root, cfg, progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _sift_pairs(img0: np.ndarray, img1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sift = cv2.SIFT_create()
    k0, d0 = sift.detectAndCompute(img0, None)
    k1, d1 = sift.detectAndCompute(img1, None)
    good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2) if m.distance < 0.8 * n.distance]
    return (
        np.array([k0[m.queryIdx].pt for m in good], np.float64),
        np.array([k1[m.trainIdx].pt for m in good], np.float64),
    )


def _gt_F(T_i_j: np.ndarray, K: np.ndarray) -> np.ndarray:
    """F of SPEC section 1, computed inline: (R, t) = inv(T_i_j), E = [t]x R, F = K^-T E K^-1."""
    Ti = np.linalg.inv(T_i_j)
    R, t = Ti[:3, :3], Ti[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv


def _sampson(x0: np.ndarray, x1: np.ndarray, F: np.ndarray) -> np.ndarray:
    try:
        from epidiff.geometry.epipolar import sampson_distance
    except ImportError:
        h0, h1 = np.c_[x0, np.ones(len(x0))], np.c_[x1, np.ones(len(x1))]
        Fx0, Ftx1 = h0 @ F.T, h1 @ F
        num = np.einsum("ni,ni->n", h1, Fx0) ** 2
        return num / (Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)
    return np.asarray(sampson_distance(x0, x1, F))


class TestConfig:
    def test_from_dict_strict_and_checked(self):
        cfg = from_dict(RenderConfig, {"drone_step_m": [0.2, 0.4]})
        assert cfg.drone_step_m == (0.2, 0.4)
        with pytest.raises(ConfigError, match="unknown"):
            from_dict(RenderConfig, {"heigth": 10})
        with pytest.raises(ConfigError, match="texture_size"):
            RenderConfig(texture_size=100)
        with pytest.raises(ConfigError, match="noise_sigma"):
            RenderConfig(noise_sigma=-1.0)


class TestKittiLayout:
    def test_files_and_formats(self, kitti_tiny):
        root, cfg, seq_dirs = kitti_tiny
        assert seq_dirs == [root / "sequences" / "00", root / "sequences" / "01"]
        for sd in seq_dirs:
            for cam, ndim in (("image_0", 2), ("image_1", 2), ("image_2", 3), ("image_3", 3)):
                files = sorted((sd / cam).glob("*.png"))
                assert [p.name for p in files] == [f"{k:06d}.png" for k in range(cfg.n_frames)]
                img = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
                assert img.dtype == np.uint8 and img.ndim == ndim and img.shape[:2] == (96, 128)
            depth = np.load(sd / "depth_0" / "000000.npy")
            assert depth.dtype == np.float32 and depth.shape == (96, 128) and np.all(depth > 0)
            lines = (sd / "calib.txt").read_text().splitlines()
            assert [ln[:3] for ln in lines] == ["P0:", "P1:", "P2:", "P3:", "Tr:"]
            for ln in lines:
                assert re.fullmatch(r"(P[0-3]|Tr): " + " ".join([NUM] * 12), ln), ln
            P1 = np.array(lines[1].split()[1:], float).reshape(3, 4)
            assert -P1[0, 3] / P1[0, 0] == pytest.approx(cfg.kitti_baseline_m, rel=1e-10)
            assert P1[0, 0] == pytest.approx(cfg.kitti_fx_1241 * 128 / 1241, rel=1e-10)
            times = np.loadtxt(sd / "times.txt")
            np.testing.assert_allclose(times, np.arange(cfg.n_frames) / cfg.fps)
            poses = np.loadtxt(root / "poses" / f"{sd.name}.txt")
            assert poses.shape == (cfg.n_frames, 12)
            np.testing.assert_array_equal(poses[0], np.eye(4)[:3].ravel())
            steps = np.linalg.norm(np.diff(poses[:, [3, 7, 11]], axis=0), axis=1)
            assert np.all((steps > 0.5 * cfg.car_step_m) & (steps < 1.5 * cfg.car_step_m))
        a, b = (cv2.imread(str(sd / "image_0" / "000000.png")) for sd in seq_dirs)
        assert not np.array_equal(a, b), "sequences must have different seeds"

    def test_deterministic_bytes(self, kitti_tiny, tmp_path):
        root, cfg, _ = kitti_tiny
        render_kitti_layout(tmp_path / "again", ["00", "01"], cfg, progress=False)
        assert _files(tmp_path / "again") == _files(root)
        render_kitti_layout(tmp_path / "other", ["00"], from_dict(RenderConfig, {**TINY, "seed": 4}), progress=False)
        other = (tmp_path / "other" / "sequences" / "00" / "image_0" / "000000.png").read_bytes()
        assert other != (root / "sequences" / "00" / "image_0" / "000000.png").read_bytes()

    def test_tartanair_deterministic_bytes(self, tmp_path):
        cfg = from_dict(RenderConfig, TINY)
        a = render_tartanair_layout(tmp_path / "a", cfg, progress=False)
        b = render_tartanair_layout(tmp_path / "b", cfg, progress=False)
        assert _files(a) and _files(a) == _files(b)

    def test_skip_and_rerender(self, tmp_path):
        cfg = from_dict(RenderConfig, TINY)
        (sd,) = render_kitti_layout(tmp_path, ["02"], cfg, progress=False)
        first = sd / "image_0" / "000000.png"
        stamp = first.stat().st_mtime_ns
        render_kitti_layout(tmp_path, ["02"], cfg, progress=False)
        assert first.stat().st_mtime_ns == stamp, "same config must be skipped"
        cfg2 = from_dict(RenderConfig, {**TINY, "n_frames": 2})
        render_kitti_layout(tmp_path, ["02"], cfg2, progress=False)
        assert sorted(p.name for p in (sd / "image_0").iterdir()) == ["000000.png", "000001.png"]
        assert len(np.loadtxt(tmp_path / "poses" / "02.txt")) == 2
        assert '"n_frames": 2' in (sd / "render_config.json").read_text()

    def test_bad_names(self, tmp_path):
        with pytest.raises(ConfigError):
            render_tartanair_layout(tmp_path, from_dict(RenderConfig, TINY), env="../x", progress=False)
        with pytest.raises(ConfigError):
            render_kitti_layout(tmp_path, ["zz"], from_dict(RenderConfig, TINY), progress=False)


class TestTartanAirPoses:
    def test_ned_lines_are_the_inverse_axis_permutation(self):
        rng = np.random.default_rng(0)
        T = np.tile(np.eye(4), (5, 1, 1))
        T[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
        T[:, :3, 3] = rng.normal(size=(5, 3))
        lines = camera_to_ned_lines(T)
        A = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)  # rows: camera axes in NED
        for Tk, ln in zip(T, lines):
            np.testing.assert_allclose(ln[:3], A.T @ Tk[:3, 3], atol=1e-12)
            np.testing.assert_allclose(Rotation.from_quat(ln[3:]).as_matrix(), A.T @ Tk[:3, :3] @ A, atol=1e-12)

    def test_round_trip_through_reader(self, tartan_vga):
        root, cfg, folder = tartan_vga
        from epidiff.data.tartanair import read_tartanair_poses

        plan = plan_sequence(cfg, "tartanair", "neighborhood/Easy/P000", color=True)
        np.testing.assert_allclose(read_tartanair_poses(folder / "pose_left.txt"), plan.T_w_c, atol=1e-6)
        T_right = read_tartanair_poses(folder / "pose_right.txt")
        rel = np.linalg.inv(plan.T_w_c) @ T_right
        np.testing.assert_allclose(rel[:, :3, 3], np.tile([cfg.tartanair_baseline_m, 0, 0], (2, 1)), atol=1e-6)


class TestReaders:
    def test_kitti_reader(self, kitti_tiny):
        from epidiff.data.kitti import load_kitti_sequence

        root, cfg, _ = kitti_tiny
        plan = plan_sequence(cfg, "kitti", "01", color=True)
        for color in (False, True):
            seq = load_kitti_sequence(root, 1, color=color)
            assert len(seq) == cfg.n_frames and seq.image_size == (cfg.height, cfg.width)
            assert seq.baseline_m == pytest.approx(cfg.kitti_baseline_m, rel=1e-9)
            np.testing.assert_allclose(seq.K, plan.K, rtol=1e-11)
            np.testing.assert_allclose(seq.T_w_c, np.linalg.inv(plan.T_w_c[0]) @ plan.T_w_c, atol=1e-9)
            assert seq.load_left(0, color=color).shape[:2] == (cfg.height, cfg.width)

    def test_tartanair_reader(self, tartan_vga):
        from epidiff.data.tartanair import load_tartanair_trajectory

        root, cfg, _ = tartan_vga
        seq = load_tartanair_trajectory(root, "neighborhood", "Easy", "P000")
        assert len(seq) == cfg.n_frames and seq.image_size == (480, 640)
        assert seq.baseline_m == pytest.approx(cfg.tartanair_baseline_m)
        plan = plan_sequence(cfg, "tartanair", "neighborhood/Easy/P000", color=True)
        np.testing.assert_allclose(seq.K, plan.K)
        np.testing.assert_allclose(seq.T_w_c, plan.T_w_c, atol=1e-6)
        depth = seq.load_depth(1)
        assert depth.dtype == np.float32 and np.all(depth > cfg.near_m)
        assert seq.load_left(0, color=True).shape == (480, 640, 3)


def _photometric_error(ref, img, x, y, valid, shift=0.0):
    sampled = cv2.remap(
        img.astype(np.float32),
        (x + shift).astype(np.float32),
        y.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=-1.0,
    )
    ok = valid & (sampled >= 0)
    return float(np.mean(np.abs(sampled[ok] - ref.astype(np.float32)[ok]))), int(ok.sum())


class TestExactGeometry:
    def test_temporal_reprojection(self, tartan_vga):
        """Lift frame 0 with its depth, move by the GT pose to frame 1, compare depth and grey."""
        from epidiff.data.tartanair import load_tartanair_trajectory

        root, cfg, _ = tartan_vga
        seq = load_tartanair_trajectory(root, "neighborhood", "Easy", "P000")
        K, (H, W) = seq.K, seq.image_size
        d0, d1 = seq.load_depth(0), seq.load_depth(1)
        g0, g1 = seq.load_left(0), seq.load_left(1)
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        X0 = np.stack([(u - K[0, 2]) / K[0, 0] * d0, (v - K[1, 2]) / K[1, 1] * d0, d0], -1)
        Ti = np.linalg.inv(seq.T_i_j(0, 1))  # point transform 0 -> 1 (SPEC section 1)
        X1 = X0 @ Ti[:3, :3].T + Ti[:3, 3]
        x1 = K[0, 0] * X1[..., 0] / X1[..., 2] + K[0, 2]
        y1 = K[1, 1] * X1[..., 1] / X1[..., 2] + K[1, 2]
        inside = (d0 < cfg.far_m) & (X1[..., 2] > 0.1) & (x1 >= 0) & (x1 <= W - 1) & (y1 >= 0) & (y1 <= H - 1)
        z1_map = cv2.remap(d1, x1.astype(np.float32), y1.astype(np.float32), cv2.INTER_NEAREST)
        rel = np.abs(z1_map - X1[..., 2]) / X1[..., 2]
        visible = inside & (rel < 0.01)
        assert visible.sum() > 0.5 * inside.sum() > 0.2 * H * W
        assert np.median(rel[visible]) < 1e-3  # depth and poses agree to 0.1 %
        err, n = _photometric_error(g0, g1, x1, y1, visible)
        err_shift, _ = _photometric_error(g0, g1, x1, y1, visible, shift=3.0)
        assert n > 0.2 * H * W
        assert err < 0.3 * err_shift and err < 5.0, (err, err_shift)

    def test_stereo_reprojection(self, kitti_vga):
        """Left pixels with depth z appear in the right image at x - f b / z."""
        root, cfg = kitti_vga
        sd = root / "sequences" / "05"
        P1 = np.array((sd / "calib.txt").read_text().splitlines()[1].split()[1:], float).reshape(3, 4)
        fb = -P1[0, 3]
        left = cv2.imread(str(sd / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(sd / "image_1" / "000000.png"), cv2.IMREAD_GRAYSCALE)
        z = np.load(sd / "depth_0" / "000000.npy")
        H, W = z.shape
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        valid = z < cfg.far_m
        err, n = _photometric_error(left, right, u - fb / z, v, valid)
        err_shift, _ = _photometric_error(left, right, u - fb / z, v, valid, shift=3.0)
        assert n > 0.3 * H * W
        assert err < 0.35 * err_shift and err < 6.0, (err, err_shift)

    @pytest.mark.parametrize("layout", ["kitti", "tartanair"])
    def test_sift_matches_and_gt_sampson(self, layout, kitti_vga, tartan_vga):
        if layout == "kitti":
            root, cfg = kitti_vga
            from epidiff.data.kitti import load_kitti_sequence

            seq = load_kitti_sequence(root, "05")
        else:
            from epidiff.data.tartanair import load_tartanair_trajectory

            seq = load_tartanair_trajectory(tartan_vga[0], "neighborhood", "Easy", "P000")
        x0, x1 = _sift_pairs(seq.load_left(0), seq.load_left(1))
        assert len(x0) >= 300, f"only {len(x0)} SIFT matches on a 480x640 {layout} frame pair"
        d = _sampson(x0, x1, _gt_F(seq.T_i_j(0, 1), seq.K))
        assert np.median(d) < 0.5, np.median(d)
        # a wrong pose (rotated by 1 degree) must be clearly worse: the GT check is meaningful
        T_bad = seq.T_i_j(0, 1).copy()
        T_bad[:3, :3] = T_bad[:3, :3] @ Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
        assert np.median(_sampson(x0, x1, _gt_F(T_bad, seq.K))) > 10 * np.median(d)


class TestPhotometric:
    def test_effects_leave_geometry_unchanged(self):
        base = {**TINY, "height": 120, "width": 160}
        clean = from_dict(RenderConfig, {**base, **CLEAN})
        noisy = from_dict(RenderConfig, {**base, "noise_sigma": 4.0, "blur_px": 0.0, "exposure_jitter": 0.0})
        blurred = from_dict(RenderConfig, {**base, **CLEAN, "blur_px": 3.0})
        gained = from_dict(RenderConfig, {**base, **CLEAN, "exposure_jitter": 0.2, "exposure_reversion": 1.0})
        frames = {}
        for name, cfg in (("clean", clean), ("noisy", noisy), ("blurred", blurred), ("gained", gained)):
            plan = plan_sequence(cfg, "kitti", "00", color=False)
            frames[name] = (plan.T_w_c, list(render_stereo_frames(plan, cfg)))
        T_c, fc = frames["clean"]
        for name in ("noisy", "blurred", "gained"):
            T, fr = frames[name]
            np.testing.assert_array_equal(T, T_c)
            for a, b in zip(fr, fc):
                np.testing.assert_array_equal(a.depth_left, b.depth_left)
                np.testing.assert_array_equal(a.depth_right, b.depth_right)
        diff = frames["noisy"][1][0].left.astype(float) - fc[0].left.astype(float)
        inner = (fc[0].left > 10) & (fc[0].left < 245)
        assert np.std(diff[inner]) == pytest.approx(4.0, rel=0.15)

        def sharpness(img):
            return cv2.Laplacian(img.astype(np.float64), cv2.CV_64F).var()

        assert sharpness(frames["blurred"][1][1].left) < 0.8 * sharpness(fc[1].left)
        ratios = [fg.left.mean() / fcl.left.mean() for fg, fcl in zip(frames["gained"][1], fc)]
        assert ratios[0] == pytest.approx(1.0, abs=1e-3) and max(abs(r - 1.0) for r in ratios[1:]) > 0.02


def test_default_dataset_is_the_same_in_one_process_and_in_several(tmp_path):
    from epidiff.data.prep import render_default_dataset

    cfg = from_dict(RenderConfig, {**TINY, "n_frames": 2})
    trees = []
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        out = render_default_dataset(root, "09", cfg, cfg, cfg, workers=workers)
        assert out == {"kitti": root / "kitti", "tartanair": root / "tartanair" / "neighborhood" / "Easy" / "P000"}
        files = sorted(p for p in root.rglob("*") if p.is_file())
        trees.append({p.relative_to(root): p.read_bytes() for p in files})
    # 11 KITTI sequences and one trajectory, two frames, two cameras each
    assert sum(p.suffix == ".png" for p in trees[0]) == 11 * 2 * 2 + 2 * 2
    assert trees[0] == trees[1]
    with pytest.raises(ConfigError, match="render workers"):
        render_default_dataset(tmp_path / "bad", "09", cfg, cfg, cfg, workers=0)
