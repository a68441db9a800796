"""Atomic writes and trajectory files, checked against evo's readers."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epidiff.data.kitti import read_kitti_poses
from epidiff.errors import ConfigError, DatasetError
from epidiff.data.poses import read_tum_poses, write_kitti_poses, write_tum_poses
from epidiff.io import atomic_save_json, atomic_save_npy, atomic_write

file_interface = pytest.importorskip("evo.tools.file_interface")


def _poses(n: int, seed: int = 0, scale: float = 150.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(scale=scale, size=(n, 3))
    return T


class TestAtomicWrite:
    def test_writes_and_replaces(self, tmp_path: Path) -> None:
        target = tmp_path / "out.txt"
        target.write_text("old")
        with atomic_write(target) as fh:
            fh.write("new\n")
            assert target.read_text() == "old"  # not visible before the block ends
        assert target.read_text() == "new\n"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
        with atomic_write(tmp_path / "b.bin", "wb") as fh:
            fh.write(b"\x00\x01")
        assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"

    def test_exception_leaves_target_untouched(self, tmp_path: Path) -> None:
        target = tmp_path / "metrics.json"
        target.write_text('{"a": 1}')
        with pytest.raises(RuntimeError, match="boom"):
            with atomic_write(target) as fh:
                fh.write('{"a": 2, "trunc')
                raise RuntimeError("boom")
        assert target.read_text() == '{"a": 1}'
        assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
        with pytest.raises(RuntimeError):
            with atomic_write(tmp_path / "new.txt") as fh:
                raise RuntimeError
        assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]

    def test_permissions_like_open(self, tmp_path: Path) -> None:
        (tmp_path / "plain.txt").write_text("x")
        with atomic_write(tmp_path / "atomic.txt") as fh:
            fh.write("x")
        mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
        assert mode(tmp_path / "atomic.txt") == mode(tmp_path / "plain.txt")

    def test_bad_mode_and_folder(self, tmp_path: Path) -> None:
        with pytest.raises(ConfigError, match="mode"):
            with atomic_write(tmp_path / "x", "a"):
                pass
        with pytest.raises(FileNotFoundError, match="missing"):
            with atomic_write(tmp_path / "missing" / "x"):
                pass

    def test_npy_and_json(self, tmp_path: Path) -> None:
        arr = np.arange(12, dtype=np.float32).reshape(3, 4)
        atomic_save_npy(tmp_path / "a.npy", arr)
        loaded = np.load(tmp_path / "a.npy")
        assert loaded.dtype == np.float32 and np.array_equal(loaded, arr)
        obj = {
            "n": np.int64(3),
            "x": np.float32(0.5),
            "ok": np.bool_(True),
            "v": np.arange(3),
            "p": tmp_path,
            "nan": float("nan"),
        }
        atomic_save_json(tmp_path / "m.json", obj)
        back = json.loads((tmp_path / "m.json").read_text())
        assert back["n"] == 3 and back["x"] == 0.5 and back["ok"] is True and back["v"] == [0, 1, 2]
        assert back["p"] == str(tmp_path) and np.isnan(back["nan"])
        with pytest.raises(ValueError):
            atomic_save_json(tmp_path / "strict.json", {"nan": float("nan")}, allow_nan=False)
        assert not (tmp_path / "strict.json").exists()


class TestPoseFiles:
    def test_kitti_roundtrip_with_evo(self, tmp_path: Path) -> None:
        T = _poses(40)
        write_kitti_poses(tmp_path / "est.kitti.txt", T)
        lines = (tmp_path / "est.kitti.txt").read_text().splitlines()
        assert len(lines) == 40 and all(len(line.split()) == 12 for line in lines)
        evo_traj = file_interface.read_kitti_poses_file(tmp_path / "est.kitti.txt")
        np.testing.assert_allclose(np.stack(evo_traj.poses_se3), T, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(read_kitti_poses(tmp_path / "est.kitti.txt"), T)  # exact (repr)

    def test_tum_roundtrip_with_evo(self, tmp_path: Path) -> None:
        T = _poses(40, seed=1)
        times = 1.3e9 + 0.1 * np.arange(40)  # large Unix-like timestamps keep full precision
        write_tum_poses(tmp_path / "est.tum.txt", times, T)
        evo_traj = file_interface.read_tum_trajectory_file(tmp_path / "est.tum.txt")
        np.testing.assert_allclose(evo_traj.timestamps, times, atol=1e-9, rtol=0)
        np.testing.assert_allclose(np.stack(evo_traj.poses_se3), T, atol=1e-9, rtol=0)
        t_back, T_back = read_tum_poses(tmp_path / "est.tum.txt")
        np.testing.assert_array_equal(t_back, times)
        np.testing.assert_allclose(T_back, T, atol=1e-12)
        # the quaternion is x y z w (TUM), not w x y z
        first = np.array((tmp_path / "est.tum.txt").read_text().split()[:8], dtype=float)
        np.testing.assert_allclose(Rotation.from_quat(first[4:]).as_matrix(), T[0, :3, :3], atol=1e-12)

    def test_real_kitti_poses_roundtrip(self, kitti_root: Path, tmp_path: Path) -> None:
        T = read_kitti_poses(kitti_root / "poses" / "06.txt")[:51]
        write_kitti_poses(tmp_path / "gt.kitti.txt", T)
        evo_traj = file_interface.read_kitti_poses_file(tmp_path / "gt.kitti.txt")
        np.testing.assert_allclose(np.stack(evo_traj.poses_se3), T, atol=1e-9, rtol=0)
        ref = file_interface.read_kitti_poses_file(kitti_root / "poses" / "06.txt")
        np.testing.assert_allclose(np.stack(ref.poses_se3)[:51], T, atol=1e-12)
        # the TUM writer accepts the printed (orthonormal to ~1e-7) rotations
        write_tum_poses(tmp_path / "gt.tum.txt", 0.1 * np.arange(51), T)
        tum = file_interface.read_tum_trajectory_file(tmp_path / "gt.tum.txt")
        np.testing.assert_allclose(np.stack(tum.poses_se3), T, atol=1e-6, rtol=0)

    def test_bad_inputs(self, tmp_path: Path) -> None:
        with pytest.raises(ConfigError, match=r"T_w_c: expected \(N, 4, 4\)"):
            write_kitti_poses(tmp_path / "x.txt", np.zeros((3, 3, 4)))
        bad = _poses(3)
        bad[1, 3, 0] = 1.0
        with pytest.raises(ConfigError, match="bottom row"):
            write_kitti_poses(tmp_path / "x.txt", bad)
        bad = _poses(3)
        bad[2, 0, 0] = np.nan
        with pytest.raises(ConfigError, match="pose 2 has non-finite"):
            write_kitti_poses(tmp_path / "x.txt", bad)
        scaled = _poses(2)
        scaled[:, :3, :3] *= 2.0
        with pytest.raises(ConfigError, match="proper rotations.*pose 0"):
            write_tum_poses(tmp_path / "x.txt", np.arange(2.0), scaled)
        mirrored = _poses(2)
        mirrored[1, :3, 0] *= -1.0
        with pytest.raises(ConfigError, match="proper rotations.*pose 1"):
            write_tum_poses(tmp_path / "x.txt", np.arange(2.0), mirrored)
        with pytest.raises(ConfigError, match="times"):
            write_tum_poses(tmp_path / "x.txt", np.arange(3.0), _poses(2))
        assert not (tmp_path / "x.txt").exists()
        (tmp_path / "short.tum").write_text("# comment\n0 1 2 3 0 0 0\n")
        with pytest.raises(DatasetError, match=r"short.tum: line 2 has 7 numbers, expected 8"):
            read_tum_poses(tmp_path / "short.tum")
