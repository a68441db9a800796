"""KITTI odometry reader: the real excerpt (sequence 06), a synthetic colour layout, bad inputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from epidiff.data.kitti import load_kitti_sequence, normalize_seq_id, read_kitti_calib, read_kitti_poses
from epidiff.errors import ConfigError, DatasetError

# Calibration lines of the full KITTI odometry sequence 00 (P2/P3 have x and z translations).
CALIB_00 = """P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""


def _sampson(x0: np.ndarray, x1: np.ndarray, Fm: np.ndarray) -> np.ndarray:
    """Independent Sampson distance (H&Z eq. 11.9), px^2."""
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    Fx0, Ftx1 = h0 @ Fm.T, h1 @ Fm
    num = np.sum(h1 * Fx0, axis=1) ** 2
    return num / (Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)


def _random_poses(n: int, seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[1:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=(n - 1, 3))).as_matrix()
    T[1:, :3, 3] = rng.normal(scale=3.0, size=(n - 1, 3))
    return T


def _write_poses(path: Path, T: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T[:, :3, :].reshape(len(T), 12), fmt="%.12e")


def make_kitti(
    root: Path,
    seq: str = "00",
    n: int = 4,
    size: tuple[int, int] = (24, 40),
    calib: str = CALIB_00,
    color: bool = False,
    n_poses: int | None = None,
) -> Path:
    """Write a tiny synthetic KITTI layout; returns the sequence folder."""
    seq_dir = root / "sequences" / seq
    rng = np.random.default_rng(0)
    cams = ("image_2", "image_3") if color else ("image_0", "image_1")
    for cam in cams:
        (seq_dir / cam).mkdir(parents=True)
        for k in range(n):
            shape = size + ((3,) if color else ())
            cv2.imwrite(str(seq_dir / cam / f"{k:06d}.png"), rng.integers(0, 255, shape, dtype=np.uint8))
    (seq_dir / "calib.txt").write_text(calib)
    _write_poses(root / "poses" / f"{seq}.txt", _random_poses(n if n_poses is None else n_poses, seed=1))
    return seq_dir


def copy_real_kitti(kitti_root: Path, dst: Path, n: int = 3) -> Path:
    """Broken-copy base: symlinks to the first n real images, real calib, real poses (06)."""
    src = kitti_root / "sequences" / "06"
    seq_dir = dst / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq_dir / cam).mkdir(parents=True)
        for k in range(n):
            (seq_dir / cam / f"{k:06d}.png").symlink_to(src / cam / f"{k:06d}.png")
    shutil.copy(src / "calib.txt", seq_dir / "calib.txt")
    (dst / "poses").mkdir()
    shutil.copy(kitti_root / "poses" / "06.txt", dst / "poses" / "06.txt")
    return seq_dir


class TestRealExcerpt:
    def test_sequence_06(self, kitti_root: Path) -> None:
        seq = load_kitti_sequence(kitti_root, 6)
        assert len(seq) == 51 and seq.layout == "kitti" and seq.name == "kitti/06"
        assert seq.image_size == (370, 1226)
        assert seq.baseline_m == pytest.approx(0.53715, abs=1e-4)
        assert seq.K[0, 0] == pytest.approx(707.0912) and seq.K[1, 1] == pytest.approx(707.0912)
        assert seq.K.dtype == np.float64 and seq.K.flags["C_CONTIGUOUS"]
        np.testing.assert_allclose(seq.T_w_c[0], np.eye(4), atol=1e-9)
        ref = np.loadtxt(kitti_root / "poses" / "06.txt")[:51].reshape(51, 3, 4)
        np.testing.assert_array_equal(seq.T_w_c[:, :3, :], ref)
        np.testing.assert_array_equal(seq.T_w_c[:, 3], np.tile([0, 0, 0, 1.0], (51, 1)))
        np.testing.assert_allclose(seq.times, 0.1 * np.arange(51), atol=1e-12)
        assert seq.right_paths is not None and seq.depth_paths is None

    def test_images(self, kitti_root: Path) -> None:
        seq = load_kitti_sequence(kitti_root, "06", n_frames=5)
        assert len(seq) == 5
        ref = cv2.imread(str(kitti_root / "sequences/06/image_0/000003.png"), cv2.IMREAD_GRAYSCALE)
        img = seq.load_left(3)
        assert img.dtype == np.uint8 and img.shape == (370, 1226)
        np.testing.assert_array_equal(img, ref)
        right = seq.load_right(3)
        assert right.shape == (370, 1226) and not np.array_equal(right, img)
        rgb = seq.load_left(3, color=True)
        assert rgb.shape == (370, 1226, 3)
        np.testing.assert_array_equal(rgb[..., 0], ref)
        with pytest.raises(IndexError):
            seq.load_left(5)

    def test_relative_pose_and_subset(self, kitti_root: Path) -> None:
        seq = load_kitti_sequence(kitti_root, 6)
        np.testing.assert_allclose(seq.T_i_j(3, 7), np.linalg.inv(seq.T_w_c[3]) @ seq.T_w_c[7], atol=1e-12)
        np.testing.assert_allclose(seq.T_i_j(5, 5), np.eye(4), atol=1e-12)
        sub = seq.subset(10, 5, 2)
        assert len(sub) == 5 and sub.left_paths[1].name == "000012.png"
        np.testing.assert_array_equal(sub.T_w_c, seq.T_w_c[10:20:2])
        np.testing.assert_allclose(sub.T_i_j(0, 1), seq.T_i_j(10, 12), atol=1e-12)
        assert len(seq.subset(45, None)) == 6 and len(seq.subset(0, -1, 10)) == 6
        with pytest.raises(ConfigError, match="n"):
            seq.subset(45, 7)
        with pytest.raises(ConfigError, match="stride"):
            seq.subset(0, 2, 0)

    def test_groundtruth_epipolar_geometry(self, kitti_root: Path) -> None:
        """SIFT matches 0->1 satisfy F = K^-T [t]x R K^-1 from the loaded poses (README: ~0.2 px^2)."""
        seq = load_kitti_sequence(kitti_root, 6, n_frames=2)
        img0, img1 = seq.load_left(0), seq.load_left(1)
        sift = cv2.SIFT_create(nfeatures=1500)
        k0, d0 = sift.detectAndCompute(img0, None)
        k1, d1 = sift.detectAndCompute(img1, None)
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        good = [m for m, m2 in knn if m.distance < 0.7 * m2.distance]
        x0 = np.array([k0[m.queryIdx].pt for m in good])
        x1 = np.array([k1[m.trainIdx].pt for m in good])
        T_inv = np.linalg.inv(seq.T_i_j(0, 1))  # point transform camera 0 -> camera 1
        R, t = T_inv[:3, :3], T_inv[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Kinv = np.linalg.inv(seq.K)
        Fm = Kinv.T @ tx @ R @ Kinv
        med = np.median(_sampson(x0, x1, Fm))
        assert len(good) > 200 and med < 1.0
        # sensitivity: the same pose with 0.3 deg of extra pitch is clearly worse
        a = np.deg2rad(0.3)
        R_bad = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) @ R
        assert np.median(_sampson(x0, x1, Kinv.T @ tx @ R_bad @ Kinv)) > 10 * med


class TestCalibAndColour:
    def test_full_calib(self, tmp_path: Path) -> None:
        (tmp_path / "calib.txt").write_text(CALIB_00)
        calib = read_kitti_calib(tmp_path / "calib.txt")
        assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
        assert all(v.shape == (3, 4) and v.dtype == np.float64 for v in calib.values())
        assert calib["P3"][1, 3] == pytest.approx(2.369057)

    def test_grey_pair_of_full_calib(self, tmp_path: Path) -> None:
        make_kitti(tmp_path, "00")
        seq = load_kitti_sequence(tmp_path, "0")
        assert seq.baseline_m == pytest.approx(386.1448 / 718.856, rel=1e-12)
        np.testing.assert_array_equal(seq.T_w_c, read_kitti_poses(tmp_path / "poses/00.txt"))

    def test_colour_pair(self, tmp_path: Path) -> None:
        make_kitti(tmp_path, "00", color=True)
        seq = load_kitti_sequence(tmp_path, 0, color=True)
        calib = read_kitti_calib(tmp_path / "sequences/00/calib.txt")
        P2, P3 = calib["P2"], calib["P3"]
        np.testing.assert_array_equal(seq.K, P2[:, :3])
        assert seq.K.flags["C_CONTIGUOUS"] and seq.name == "kitti/00/color"
        # independent reference: camera centres from OpenCV's decomposition of P2, P3
        C2 = cv2.decomposeProjectionMatrix(P2)[2].ravel()
        C3 = cv2.decomposeProjectionMatrix(P3)[2].ravel()
        C2, C3 = C2[:3] / C2[3], C3[:3] / C3[3]
        assert seq.baseline_m == pytest.approx(C3[0] - C2[0], rel=1e-9)
        assert seq.load_left(0, color=True).shape == (24, 40, 3)
        assert seq.load_left(0).shape == (24, 40)
        # poses moved to camera 2: projecting world points through P2 and the original
        # camera-0 poses equals projecting them with K and the loaded camera-2 poses
        T0 = read_kitti_poses(tmp_path / "poses/00.txt")
        rng = np.random.default_rng(3)
        X_w = np.c_[rng.uniform(-5, 5, (20, 2)), rng.uniform(20, 40, 20), np.ones(20)]  # world = cam0 of frame 0
        T_c0_c2 = np.eye(4)
        T_c0_c2[:3, 3] = C2
        X_w2 = (np.linalg.inv(T_c0_c2) @ X_w.T).T  # the same points in the camera-2 world frame
        for k in range(len(seq)):
            ref = P2 @ np.linalg.inv(T0[k]) @ X_w.T
            got = seq.K @ (np.linalg.inv(seq.T_w_c[k]) @ X_w2.T)[:3]
            np.testing.assert_allclose(got[:2] / got[2], ref[:2] / ref[2], atol=1e-8)
        np.testing.assert_allclose(seq.T_w_c[0], np.eye(4), atol=1e-12)

    def test_times_file(self, tmp_path: Path) -> None:
        seq_dir = make_kitti(tmp_path, "00", n=4)
        (seq_dir / "times.txt").write_text("0.0\n1.036e-01\n2.072e-01\n3.108e-01\n4.1e-01\n")
        np.testing.assert_allclose(load_kitti_sequence(tmp_path, 0).times, [0, 0.1036, 0.2072, 0.3108])
        (seq_dir / "times.txt").write_text("0.0\n0.1\n")
        with pytest.raises(DatasetError, match="times.txt.*2 times, expected at least 4"):
            load_kitti_sequence(tmp_path, 0)

    def test_rendered_depth_opt_in(self, tmp_path: Path) -> None:
        seq_dir = make_kitti(tmp_path, "00", n=3)
        assert load_kitti_sequence(tmp_path, 0).depth_paths is None
        with pytest.raises(DatasetError, match=str(seq_dir / "depth_0")):
            load_kitti_sequence(tmp_path, 0, depth=True)
        (seq_dir / "depth_0").mkdir()
        for k in range(3):
            np.save(seq_dir / "depth_0" / f"{k:06d}.npy", np.full((24, 40), 5.0 + k, np.float32))
        seq = load_kitti_sequence(tmp_path, 0, depth=True, n_frames=2)
        assert len(seq.depth_paths) == 2 and seq.load_depth(1)[0, 0] == 6.0
        (seq_dir / "depth_0" / "000002.npy").unlink()
        with pytest.raises(DatasetError, match=str(seq_dir / "depth_0" / "000002.npy")):
            load_kitti_sequence(tmp_path, 0, depth=True)
        with pytest.raises(ConfigError, match="depth"):
            load_kitti_sequence(tmp_path, 0, color=True, depth=True)

    def test_test_sequence_without_poses(self, tmp_path: Path) -> None:
        make_kitti(tmp_path, "11")
        (tmp_path / "poses" / "11.txt").unlink()
        seq = load_kitti_sequence(tmp_path, 11)
        assert seq.T_w_c is None and len(seq) == 4
        with pytest.raises(DatasetError, match="no ground-truth poses"):
            seq.T_i_j(0, 1)

    def test_seq_ids(self) -> None:
        assert normalize_seq_id(9) == "09" and normalize_seq_id("09") == "09" and normalize_seq_id("9") == "09"
        assert normalize_seq_id(np.int64(10)) == "10"
        for bad in ("abc", -1, True, 9.0):
            with pytest.raises(ConfigError, match="seq"):
                normalize_seq_id(bad)


class TestBadInputs:
    def test_missing_folders_and_files(self, kitti_root: Path, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match=str(tmp_path / "sequences" / "06")):
            load_kitti_sequence(tmp_path, 6)
        seq_dir = copy_real_kitti(kitti_root, tmp_path)
        shutil.rmtree(seq_dir / "image_1")
        with pytest.raises(DatasetError, match=str(seq_dir / "image_1")):
            load_kitti_sequence(tmp_path, 6)
        with pytest.raises(DatasetError, match=str(seq_dir / "image_2")):
            load_kitti_sequence(tmp_path, 6, color=True)

    def test_missing_calib_and_poses(self, kitti_root: Path, tmp_path: Path) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path)
        (tmp_path / "poses" / "06.txt").unlink()
        with pytest.raises(DatasetError, match=str(tmp_path / "poses" / "06.txt")):
            load_kitti_sequence(tmp_path, 6)
        (seq_dir / "calib.txt").unlink()
        with pytest.raises(DatasetError, match=str(seq_dir / "calib.txt")):
            load_kitti_sequence(tmp_path, 6)

    @pytest.mark.parametrize(
        ("line", "message"),
        [
            ("P1: 1 2 3 4 5 6 7 8 9 10 11", r"line 2 'P1:' has 11 numbers, expected 12"),
            ("P1: 1 2 3 4 5 6 7 8 9 10 11 x", r"line 2 'P1:' has a non-numeric value 'x'"),
            ("P1 1 2 3", r"line 2 .* is not 'KEY: numbers'"),
        ],
    )
    def test_malformed_calib(self, kitti_root: Path, tmp_path: Path, line: str, message: str) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path)
        first = (seq_dir / "calib.txt").read_text().splitlines()[0]
        (seq_dir / "calib.txt").write_text(first + "\n" + line + "\n")
        with pytest.raises(DatasetError, match=str(seq_dir / "calib.txt") + ": " + message):
            load_kitti_sequence(tmp_path, 6)

    def test_colour_keys_missing_in_excerpt_calib(self, kitti_root: Path, tmp_path: Path) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path)
        for cam in ("image_2", "image_3"):
            shutil.copytree(seq_dir / "image_0", seq_dir / cam, symlinks=True)
        with pytest.raises(DatasetError, match=r"calib.txt: no 'P2:' line"):
            load_kitti_sequence(tmp_path, 6, color=True)

    def test_truncated_and_malformed_poses(self, kitti_root: Path, tmp_path: Path) -> None:
        copy_real_kitti(kitti_root, tmp_path, n=3)
        pose_path = tmp_path / "poses" / "06.txt"
        lines = pose_path.read_text().splitlines()
        pose_path.write_text("\n".join(lines[:2]) + "\n")
        with pytest.raises(DatasetError, match=str(pose_path) + r": 2 poses, expected at least 3"):
            load_kitti_sequence(tmp_path, 6)
        pose_path.write_text("\n".join(lines[:2] + [" ".join(lines[2].split()[:11])]) + "\n")
        with pytest.raises(DatasetError, match=str(pose_path) + r": line 3 has 11 numbers, expected 12"):
            load_kitti_sequence(tmp_path, 6)
        pose_path.write_text("\n".join(lines[:2] + ["2 0 0 0 0 1 0 0 0 0 1 0"]) + "\n")
        with pytest.raises(DatasetError, match=str(pose_path) + r": pose 2 has a non-orthonormal rotation"):
            load_kitti_sequence(tmp_path, 6)

    def test_no_images_and_count_mismatch(self, kitti_root: Path, tmp_path: Path) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path, n=3)
        (seq_dir / "image_1" / "000002.png").unlink()
        with pytest.raises(DatasetError, match=str(seq_dir / "image_1") + r": 2 images, expected 3"):
            load_kitti_sequence(tmp_path, 6)
        for p in (seq_dir / "image_0").iterdir():
            p.unlink()
        with pytest.raises(DatasetError, match=str(seq_dir / "image_0") + r": no .png images"):
            load_kitti_sequence(tmp_path, 6)

    def test_not_an_image(self, kitti_root: Path, tmp_path: Path) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path, n=3)
        bad = seq_dir / "image_0" / "000002.png"
        bad.unlink()
        bad.write_text("this is not a PNG\n")
        seq = load_kitti_sequence(tmp_path, 6)  # only the first images are decoded at load
        with pytest.raises(DatasetError, match=str(bad) + r": could not be read as an image"):
            seq.load_left(2)
        first = seq_dir / "image_1" / "000000.png"
        first.unlink()
        first.write_bytes(b"")
        with pytest.raises(DatasetError, match=str(first)):
            load_kitti_sequence(tmp_path, 6)

    def test_mismatched_sizes(self, kitti_root: Path, tmp_path: Path) -> None:
        seq_dir = copy_real_kitti(kitti_root, tmp_path, n=3)
        small = seq_dir / "image_0" / "000001.png"
        small.unlink()
        cv2.imwrite(str(small), np.zeros((376, 1241), np.uint8))
        seq = load_kitti_sequence(tmp_path, 6)
        with pytest.raises(DatasetError, match=str(small) + r".*\(376, 1241\), expected \(370, 1226\)"):
            seq.load_left(1)
        right0 = seq_dir / "image_1" / "000000.png"
        right0.unlink()
        cv2.imwrite(str(right0), np.zeros((375, 1242), np.uint8))
        with pytest.raises(DatasetError, match=str(right0) + r".*\(375, 1242\), expected \(370, 1226\)"):
            load_kitti_sequence(tmp_path, 6)

    def test_n_frames(self, kitti_root: Path, tmp_path: Path) -> None:
        copy_real_kitti(kitti_root, tmp_path, n=3)
        assert len(load_kitti_sequence(tmp_path, 6, n_frames=2)) == 2
        for bad in (0, 4, 2.5):
            with pytest.raises(ConfigError, match="n_frames"):
                load_kitti_sequence(tmp_path, 6, n_frames=bad)
