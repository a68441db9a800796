"""Bad inputs are refused or repaired with a message naming the file or the parameter.

Depth cache keyed by content (a corrupt entry is named and recomputed, changed images give new
depth), unusable dataset depth, blank frames, notebook 05/06 parameters, mistyped rows,
checkpoints of the wrong kind or with non-finite weights, model configurations too large to
build (a checkpoint's, a training task's), a table row without a solved pair, and one-line command-line errors (exit status 2, no
traceback). Unknown and incomplete notebook parameters: ``test_strict_params.py``.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import epidiff.data.depth as depth_mod
from epidiff.data.depth import DepthCacheWarning, depth_cache_dir
from epidiff.data.tartanair import TARTANAIR_BASELINE_M, TARTANAIR_K, load_tartanair_trajectory, tartanair_depth
from epidiff.errors import CheckpointError, ConfigError, DatasetError
from epidiff.eval.datacheck import BlankFrameWarning, blank_frames
from epidiff.eval.params import check_eval_params, check_methods

ROOT = Path(__file__).resolve().parents[1]
H, W = 480, 640


# ----------------------------------------------------------------------------- synthetic data
def _write_trajectory(
    dst: Path, Z: float = 3.7, n: int = 2, right: bool = True, depth_left: np.ndarray | None = None, seed: int = 0
) -> Path:
    """A TartanAir-layout trajectory of a textured fronto-parallel plane at depth ``Z`` m."""
    rng = np.random.default_rng(seed)
    d = TARTANAIR_K[0, 0] * TARTANAIR_BASELINE_M / Z
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H, W + 64)).astype(np.float32), (0, 0), 1.5)  # Z >= 1.3 m
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    left, right_img = tex[:, :W], cv2.remap(tex, u + np.float32(d), v, cv2.INTER_LINEAR)
    for f in ["image_left"] + (["image_right"] if right else []) + (["depth_left"] if depth_left is not None else []):
        (dst / f).mkdir(parents=True, exist_ok=True)
    for k in range(n):
        cv2.imwrite(str(dst / "image_left" / f"{k:06d}_left.png"), left.round().astype(np.uint8))
        if right:
            cv2.imwrite(str(dst / "image_right" / f"{k:06d}_right.png"), right_img.round().astype(np.uint8))
        if depth_left is not None:
            np.save(dst / "depth_left" / f"{k:06d}_left_depth.npy", depth_left.astype(np.float32))
    (dst / "pose_left.txt").write_text("".join(f"{0.1 * k} 0 0 0 0 0 1\n" for k in range(n)))
    return dst


@pytest.fixture(scope="module")
def stereo(tmp_path_factory) -> Path:
    return _write_trajectory(tmp_path_factory.mktemp("stereo") / "P000", Z=3.7, n=2)


def _count_sgbm(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = depth_mod.sgbm_disparity

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(depth_mod, "sgbm_disparity", counted)
    return calls


# ----------------------------------------------------------------------------- depth cache
CORRUPTIONS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:200]),
    "empty": lambda p: p.write_bytes(b""),
    "not npy": lambda p: p.write_text("not a numpy file"),
    "wrong shape": lambda p: np.save(p, np.zeros((4, 4), np.float32)),
    "wrong dtype": lambda p: np.save(p, np.zeros((H, W), np.float64)),
}


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_corrupt_cache_entry_is_named_removed_and_recomputed(tmp_path, stereo, monkeypatch, kind):
    seq = load_tartanair_trajectory(stereo)
    cache = depth_cache_dir(tmp_path / "cache", seq)
    first = tartanair_depth(seq, cache_dir=cache)(0)
    (entry,) = cache.glob("000000_left-*.npy")
    CORRUPTIONS[kind](entry)
    calls = _count_sgbm(monkeypatch)
    with pytest.warns(DepthCacheWarning, match=re.escape(str(entry))):
        again = tartanair_depth(seq, cache_dir=cache)(0)
    assert calls == [1]
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(np.load(entry), first)  # rewritten, readable
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(tartanair_depth(seq, cache_dir=cache)(0), first)
    assert calls == [1]


def test_unchanged_images_reuse_the_cache(tmp_path, stereo, monkeypatch):
    seq = load_tartanair_trajectory(stereo)
    cache = depth_cache_dir(tmp_path / "cache", seq)
    calls = _count_sgbm(monkeypatch)
    first = tartanair_depth(seq, cache_dir=cache)(1)
    np.testing.assert_array_equal(tartanair_depth(seq, cache_dir=cache)(1), first)
    assert calls == [1]


@pytest.mark.parametrize("changed", ["right", "left"])
def test_changed_image_gives_new_depth(tmp_path, monkeypatch, changed):
    """New image content under the same file name: recomputed (the old entry removed)."""
    traj = _write_trajectory(tmp_path / "P000", Z=3.7, n=1)
    other = _write_trajectory(tmp_path / "other", Z=8.0, n=1, seed=int(changed == "left"))  # same left texture
    seq = load_tartanair_trajectory(traj)
    cache = depth_cache_dir(tmp_path / "cache", seq)
    (cache / "000000_left.npy").parent.mkdir(parents=True)
    np.save(cache / "000000_left.npy", np.full((H, W), 99.0, np.float32))  # an unkeyed entry is never read
    z0 = tartanair_depth(seq, cache_dir=cache)(0)
    assert abs(float(np.nanmedian(z0)) / 3.7 - 1) < 0.03
    name = f"000000_{changed}.png"
    folder = f"image_{changed}"
    dst = traj / folder / name
    st = os.stat(dst)
    dst.write_bytes((other / folder / name).read_bytes())
    os.utime(dst, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    calls = _count_sgbm(monkeypatch)
    z1 = tartanair_depth(seq, cache_dir=cache)(0)
    assert calls == [1]
    if changed == "right":  # both images from the 8 m rig: depth 8 m
        assert abs(float(np.nanmedian(z1)) / 8.0 - 1) < 0.03
    assert not np.array_equal(z0, z1, equal_nan=True)
    assert len(list(cache.glob("000000_left*.npy"))) == 1


def test_changed_sgbm_settings_give_new_entries(tmp_path, stereo):
    from epidiff.geometry.stereo import SGBMConfig

    seq = load_tartanair_trajectory(stereo)
    cache = tmp_path / "cache"  # one folder for both settings: the entry key tells them apart
    a = tartanair_depth(seq, cache_dir=cache)(0)
    b = tartanair_depth(seq, cache_dir=cache, sgbm=SGBMConfig(block_size=9))(0)
    assert not np.array_equal(a, b, equal_nan=True)


# ----------------------------------------------------------------------------- dataset depth
BAD_DEPTH = {
    "all NaN": np.full((H, W), np.nan, np.float32),
    "all inf": np.full((H, W), np.inf, np.float32),
    "negative": np.full((H, W), -2.0, np.float32),
    "zero": np.zeros((H, W), np.float32),
    "0.5 % valid": np.where(np.arange(H * W).reshape(H, W) % 200 == 0, 5.0, np.nan).astype(np.float32),
}


@pytest.mark.parametrize("kind", list(BAD_DEPTH))
def test_unusable_depth_map_names_the_file(tmp_path, kind):
    seq = load_tartanair_trajectory(_write_trajectory(tmp_path / "P000", n=2, right=False, depth_left=BAD_DEPTH[kind]))
    path = seq.depth_paths[0]
    with pytest.raises(DatasetError, match=re.escape(str(path)) + r".*finite and positive.*at least 1 %"):
        seq.load_depth(0)
    with pytest.raises(DatasetError, match=re.escape(str(path))):
        tartanair_depth(seq)(0)


def test_sparse_but_usable_depth_is_accepted(tmp_path):
    given = np.where(np.arange(H * W).reshape(H, W) % 20 == 0, 5.0, np.nan).astype(np.float32)  # 5 %
    seq = load_tartanair_trajectory(_write_trajectory(tmp_path / "P000", n=2, right=False, depth_left=given))
    np.testing.assert_array_equal(seq.load_depth(1), given)


def test_real_tartanair_depth_is_accepted(tartanair_root):
    seq = load_tartanair_trajectory(tartanair_root, n_frames=2)
    assert np.isfinite(seq.load_depth(0)).mean() > 0.5


# ----------------------------------------------------------------------------- blank frames
def _blank(kind: str) -> np.ndarray:
    rng = np.random.default_rng(1)
    if kind == "black":
        return np.zeros((H, W), np.uint8)
    if kind == "grey with noise":  # nearly uniform: sensor noise of 1.5 levels on grey 128
        return np.clip(128 + rng.normal(0, 1.5, (H, W)), 0, 255).astype(np.uint8)
    return np.full((H, W), 255, np.uint8)


@pytest.mark.parametrize("kind", ["black", "grey with noise", "white"])
@pytest.mark.parametrize("side", ["left", "right"])
def test_blank_frame_is_named(tmp_path, kind, side):
    traj = _write_trajectory(tmp_path / "P000", n=3)
    bad = traj / f"image_{side}" / f"000001_{side}.png"
    cv2.imwrite(str(bad), _blank(kind))
    seq = load_tartanair_trajectory(traj)
    with pytest.warns(BlankFrameWarning, match=re.escape(str(bad))):
        found = blank_frames(seq)
    assert [p for p, _ in found] == [bad]


def test_textured_frames_are_not_reported(stereo):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert blank_frames(load_tartanair_trajectory(stereo)) == []


def test_real_excerpts_have_no_blank_frames(kitti_root, tartanair_root):
    from epidiff.data.kitti import load_kitti_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert blank_frames(load_kitti_sequence(kitti_root, "06"), max_frames=10) == []
        assert blank_frames(load_tartanair_trajectory(tartanair_root)) == []


# ----------------------------------------------------------------------------- parameters
BAD_PARAMS = [
    ("stride", dict(stride=0)),
    ("stride", dict(stride=-1)),
    ("stride", dict(stride=1.5)),
    ("stride", dict(stride="two")),
    ("n_frames", dict(n_frames=4.5)),
    ("n_frames", dict(n_frames=1)),
    ("n_frames", dict(n_frames=0)),
    ("n_frames", dict(n_frames=-2)),
    ("n_frames", dict(n_frames=True)),
    ("n_frames", dict(n_frames=3, stride=3)),
    ("n_frames", dict(n_frames=20, frames=10)),
    ("n_frames", dict(first_frame=5, n_frames=6, frames=10)),
    ("first_frame", dict(first_frame=-1)),
    ("first_frame", dict(first_frame=2.0)),
    ("first_frame", dict(first_frame=10, frames=10)),
    ("first_frame / n_frames / stride", dict(first_frame=9, frames=10)),
    ("first_frame / n_frames / stride", dict(first_frame=4, n_frames=-1, stride=6, frames=10)),
    ("repeats", dict(repeats=0)),
    ("repeats", dict(repeats=2.5)),
    ("seed", dict(seed=-1)),
    ("seed", dict(seed=0.5)),
    ("scale", dict(scale="metric")),
    ("scale", dict(scale="Stereo")),
    ("sgbm_block_size", dict(sgbm_block_size=4.5)),
    ("matcher_ckpt", dict(matcher_ckpt=3)),
    ("kitti_root", dict(kitti_root=None)),
    ("methods", dict(methods="")),
    ("methods", dict(methods=5)),
    ("methods", dict(methods="SIFT + RANSAC; SIFT + RANSAC")),
]


@pytest.mark.parametrize("name, params", BAD_PARAMS, ids=[f"{n}={p}" for n, p in BAD_PARAMS])
def test_bad_parameter_is_named(name, params):
    with pytest.raises(ConfigError, match="^" + re.escape(name) + ": "):
        check_eval_params(table="I", **params)


def test_unknown_parameter_name_is_refused():
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['strid'\]"):
        check_eval_params(strid=2)


def test_papermill_text_integers_are_accepted():
    out = check_eval_params(table="II", n_frames="4", stride="1", first_frame=np.int64(2), frames=10)
    assert out == {"n_frames": 4, "stride": 1, "first_frame": 2}
    assert all(type(v) is int for v in out.values())
    assert check_eval_params(n_frames=None)["n_frames"] == -1


@pytest.mark.parametrize("nb, table", [("05_eval_kitti", "I"), ("06_eval_tartanair", "II")])
def test_every_profile_passes_unchanged(nb, table):
    """The notebook defaults with each params/<profile>/NN.yaml pass, every value as it was."""
    import papermill as pm

    defaults = {
        k: ast.literal_eval(v["default"])
        for k, v in pm.inspect_notebook(str(ROOT / "notebooks" / f"{nb}.ipynb")).items()
    }
    from epidiff.params import profiles, resolve

    for prof in profiles():
        params = resolve(prof, nb[:2], defaults=True)
        assert set(params) == set(defaults), prof
        out = check_eval_params(params, table=table, frames=1000)
        assert out == {k: params[k] for k in out}, prof


def test_eval_config_and_pipeline_name_stride():
    from epidiff.eval.pipeline import EvalConfig

    for bad in (0, -1, 1.5):
        with pytest.raises(ConfigError, match="^stride: "):
            EvalConfig(stride=bad)


def test_too_few_frames_for_a_pair_name_stride(stereo):
    from epidiff.eval.pipeline import EvalConfig, evaluate_sequence

    seq = load_tartanair_trajectory(stereo)  # 2 frames
    never = lambda name: pytest.fail("no part is built when there is no pair")  # noqa: E731
    with pytest.raises(ConfigError, match="^stride: 2 leaves no pair in the 2 frame"):
        evaluate_sequence(seq, ["SIFT + RANSAC"], never, never, never, None, EvalConfig(stride=2, scale="oracle"))


MISTYPED = [
    ("SIFT + MAGSAK++", "estimator 'MAGSAK++'"),
    ("SIFTT + RANSAC", "matcher 'SIFTT'"),
    ("Sparse Epi Matcher + DDMP + RANSAC", "cannot parse row"),
    ("SIFT+RANSAC", "cannot parse row"),
    ("Deep Fundamental Matrx", "cannot parse row"),
]


@pytest.mark.parametrize("row, what", MISTYPED)
def test_mistyped_row_lists_the_known_names(row, what):
    with pytest.raises(ConfigError) as info:
        check_eval_params(table="II", methods=f"SIFT + RANSAC; {row}")
    msg = str(info.value)
    assert msg.startswith("methods: ") and repr(row) in msg and what in msg
    for known in (
        "'SIFT'",
        "'Sparse Epi Matcher'",
        "'DDPM'",
        "'Consensus'",
        "'MAGSAC++'",
        "'GraphDiffSVD'",
        "'Sparse Epi Matcher + DDPM + GraphDiffSVD'",
        "'SIFT + MAGSAC++'",
    ):
        assert known in msg, known


def test_known_rows_pass():
    rows = "Sparse Epi Matcher + DDPM + MAGSAC++; Deep Fundamental Matrix;XFeat + Consensus + RANSAC"
    assert check_methods(rows, "I") == [
        "Sparse Epi Matcher + DDPM + MAGSAC++",
        "Deep Fundamental Matrix",
        "XFeat + Consensus + RANSAC",
    ]
    assert check_methods(" ALL ", "II") == "all"


def test_opencv_essential_ignores_the_global_seed():
    """What notebook 05's ``seed`` says: cv2.setRNGSeed does not change cv2.findEssentialMat."""
    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = rng.uniform([-5, -5, 5], [5, 5, 20], (300, 3))
    R, _ = cv2.Rodrigues(np.array([0.02, 0.05, 0.01]))
    proj = lambda P: (P @ K.T)[:, :2] / P[:, 2:]  # noqa: E731
    x0, x1 = proj(X), proj(X @ R.T + [0.5, 0.05, 0.1])
    out = rng.random(300) < 0.75
    x1[out] = rng.uniform(0, 640, (int(out.sum()), 2))
    for method in (cv2.RANSAC, cv2.USAC_MAGSAC):
        results = set()
        for seed in range(4):
            cv2.setRNGSeed(seed)
            E, mask = cv2.findEssentialMat(x0, x1, K, method=method, prob=0.99, threshold=1.0, maxIters=50)
            results.add((int(mask.sum()), E.round(10).tobytes()))
        assert len(results) == 1, method


# ----------------------------------------------------------------------------- checkpoints
TINY = {
    "sparse_epi_matcher": ("matcher", dict(image_hw=(96, 128), feature_dim=32, fine_dim=16, patch_size=6)),
    "ddpm": ("ddpm", dict(d_model=32, n_layers=1, n_heads=4, num_steps=20, ddim_steps=5, descriptor="none")),
    "graph_diff_svd": ("graph_svd", dict(d_model=32, n_layers=1, n_heads=4)),
    "dsac": ("dsac", dict(hypotheses=16, hidden=16, blocks=1)),
    "dfm": ("dfm", dict(hidden=16, blocks=1)),
}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    from epidiff.models import MODELS, describe_model

    folder = tmp_path_factory.mktemp("ckpt")
    out = {}
    for name, (_, fields) in TINY.items():
        spec = MODELS[name]
        torch.manual_seed(0)
        model = spec.model_cls(spec.config_cls(**fields)).eval()
        model_name, cfg = describe_model(model)
        out[name] = folder / f"{name}.pt"
        torch.save({"model_name": model_name, "model_config": cfg, "model": model.state_dict()}, out[name])
    return out


# parameter -> (what the wrong file holds, build the part from a PartsConfig)
WRONG_KIND = {
    "matcher_ckpt": ("graph_diff_svd", lambda p: p.matcher("Sparse Epi Matcher")),
    "ddpm_ckpt": ("graph_diff_svd", lambda p: p.refiner("DDPM")),
    "graph_ckpt": ("ddpm", lambda p: p.estimator("GraphDiffSVD")),
    "dsac_ckpt": ("dfm", lambda p: p.estimator("DSAC")),
    "dfm_ckpt": ("dsac", lambda p: p.estimator("DFM")),
}


@pytest.mark.parametrize("param", list(WRONG_KIND))
def test_wrong_kind_checkpoint_names_parameter_path_and_content(checkpoints, param):
    from epidiff.eval.parts import Parts, PartsConfig

    holds, build = WRONG_KIND[param]
    path = checkpoints[holds]
    with pytest.raises(CheckpointError) as info:
        build(Parts(PartsConfig(checkpoints={param: str(path)})))
    msg = str(info.value)
    assert msg.startswith(f"{param}: {path}: holds a '{holds}' model, expected "), msg


def test_right_kind_checkpoint_loads(checkpoints):
    from epidiff.eval.parts import Parts, PartsConfig

    ckpt = {"ddpm_ckpt": str(checkpoints["ddpm"])}
    ref = Parts(PartsConfig(checkpoints=ckpt)).refiner("DDPM")
    assert ref.steps is None and ref.n_samples == ref.model.cfg.refine_samples  # the checkpoint's
    # the sampling of notebooks 05 / 06 (part_options) reaches the refiner; None: the checkpoint's
    opts = {"DDPM": {"ddim_steps": 3, "refine_samples": 1}}
    ref = Parts(PartsConfig(checkpoints=ckpt, options=opts)).refiner("DDPM")
    assert ref.steps == 3 and ref.n_samples == 1
    ref = Parts(PartsConfig(checkpoints=ckpt, options={"DDPM": {"refine_samples": None}})).refiner("DDPM")
    assert ref.n_samples == ref.model.cfg.refine_samples


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "3"])
@pytest.mark.parametrize("name", ["ddim_steps", "refine_samples"])
def test_ddpm_sampling_parameters_are_checked(checkpoints, name, bad):
    from epidiff.eval.parts import Parts, PartsConfig

    parts = Parts(PartsConfig(checkpoints={"ddpm_ckpt": str(checkpoints["ddpm"])}, options={"DDPM": {name: bad}}))
    with pytest.raises(ConfigError, match=f"^DDPM refiner {name}: expected None"):
        parts.refiner("DDPM")


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"DDPM": {"steps": 3}}, r"^part_options\['DDPM'\]: unknown option\(s\) \['steps'\] of refiner 'DDPM'"),
        ({"RANSACK": {}}, r"^part_options: unknown part 'RANSACK'; known parts"),
        ({"RANSAC": 3}, r"^part_options\['RANSAC'\]: expected a mapping of options"),
        ([], r"^part_options: expected a mapping"),
    ],
)
def test_part_options_name_the_part_and_the_option(options, needle):
    from epidiff.eval.parts import PartsConfig

    with pytest.raises(ConfigError, match=needle):
        PartsConfig(options=options)


def test_checkpoint_parameters_are_the_declared_ones():
    from epidiff.eval.parts import PartsConfig

    with pytest.raises(ConfigError, match=r"^checkpoints: unknown checkpoint parameter\(s\) \['sift_ckpt'\]"):
        PartsConfig(checkpoints={"sift_ckpt": "x.pt"})
    with pytest.raises(ConfigError, match="^ddpm_ckpt: expected a checkpoint path"):
        PartsConfig(checkpoints={"ddpm_ckpt": 3})


# ----------------------------------------------------------------------------- command lines
def _one_line_error(rc: int, err: str, prog: str, *needles: str) -> None:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


TRAIN_BAD = [
    (["ddpm", "--set", "lr=[1,"], ["--set lr=[1,", "not valid YAML"]),
    (["ddpm", "--set", "task.data={a: 1"], ["--set task.data={a: 1", "not valid YAML"]),
    (["ddpm", "--set", "lr"], ["--set 'lr'", "key=value"]),
    (["ddpm", "--bogus"], ["--bogus"]),
    (["nosuchtask"], ["'nosuchtask'", "ddpm"]),
]


@pytest.mark.parametrize("argv, needles", TRAIN_BAD, ids=[" ".join(a) for a, _ in TRAIN_BAD])
def test_train_cli_bad_input_is_one_line(capsys, argv, needles):
    from epidiff.train.__main__ import main

    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    _one_line_error(rc, capsys.readouterr().err, "python -m epidiff.train", *needles)


def _eval_script():
    from helpers import load_script

    return load_script("eval_kitti_sequences", "eval_kitti_sequences")


SCRIPT_BAD = [
    (["-p", "n_frames", "[1,"], ["-p n_frames [1,", "not valid YAML"]),
    (["-p", "strid", "2"], ["-p strid", "not a parameter", "'stride'"]),
    (["-p", "stride", "0"], ["stride: expected an integer >= 1, got 0"]),
    (["-p", "n_frames", "4.5"], ["n_frames: ", "4.5"]),
    (["-p", "methods", "SIFT + MAGSAK++"], ["methods: ", "'MAGSAK++'", "'MAGSAC++'"]),
    (["--profile", "nope"], ["--profile 'nope'", "known profiles"]),
    (["--seqs", "x9"], ["--seqs", "'x9'"]),
    (["-p", "stride"], ["-p"]),
]


@pytest.mark.parametrize("argv, needles", SCRIPT_BAD, ids=[" ".join(a) for a, _ in SCRIPT_BAD])
def test_eval_script_bad_input_is_one_line(capsys, tmp_path, argv, needles):
    mod = _eval_script()
    if "--seqs" not in argv:
        argv = ["--seqs", "09"] + argv
    try:
        rc = mod.main(argv + ["--out", str(tmp_path / "out")])
    except SystemExit as exc:
        rc = exc.code
    _one_line_error(rc, capsys.readouterr().err, "scripts/eval_kitti_sequences.py", *needles)
    assert not (tmp_path / "out").exists()  # nothing started


@pytest.mark.parametrize(
    "cmd, prog, needle",
    [
        (
            [sys.executable, "-m", "epidiff.train", "ddpm", "--set", "lr=[1,"],
            "python -m epidiff.train",
            "not valid YAML",
        ),
        (
            [sys.executable, str(ROOT / "scripts" / "eval_kitti_sequences.py"), "--seqs", "09", "-p", "stride", "0"],
            "scripts/eval_kitti_sequences.py",
            "stride: ",
        ),
        ([sys.executable, "-m", "epidiff.bench", "--pairs", "x"], "python -m epidiff.bench", "--pairs"),
    ],
    ids=["train", "eval_kitti_sequences", "bench"],
)
def test_commands_print_one_line_and_exit_2(tmp_path, cmd, prog, needle):
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    _one_line_error(proc.returncode, proc.stderr, prog, needle)


# ----------------------------------------------------------------------------- non-finite weights
def _poisoned(src: Path, dst: Path, value: float) -> Path:
    ckpt = torch.load(src, weights_only=True)
    state = dict(ckpt["model"])
    name = next(k for k, v in state.items() if v.is_floating_point())
    state[name] = state[name].clone()
    state[name].view(-1)[0] = value
    torch.save({**ckpt, "model": state}, dst)
    return dst


def _train_checkpoint(dst: Path, model: torch.nn.Module) -> Path:
    from epidiff.train.checkpoint import FORMAT, FORMAT_VERSION, REQUIRED_KEYS

    ckpt = {k: {} for k in REQUIRED_KEYS}
    ckpt.update(format=FORMAT, format_version=FORMAT_VERSION, task="toy", model=model.state_dict(), best_val=0.0)
    torch.save(ckpt, dst)
    return dst


NONFINITE = {"NaN": float("nan"), "inf": float("inf"), "-inf": float("-inf")}
LOADERS = {
    "load_model": lambda p: __import__("epidiff.models", fromlist=["load_model"]).load_model(p),
    "PartsConfig.checkpoints": lambda p: (
        __import__("epidiff.eval.parts", fromlist=["Parts"])
        .Parts(
            __import__("epidiff.eval.parts", fromlist=["PartsConfig"]).PartsConfig(checkpoints={"ddpm_ckpt": str(p)})
        )
        .refiner("DDPM")
    ),
}


@pytest.mark.parametrize("value", list(NONFINITE))
@pytest.mark.parametrize("loader", [*LOADERS, "load_checkpoint"])
def test_checkpoint_with_non_finite_weights_is_named_at_load(checkpoints, tmp_path, loader, value):
    """Before: 'x0 and x1 must be finite' at the first estimate, no file named."""
    if loader == "load_checkpoint":
        from epidiff.models import MODELS
        from epidiff.train.checkpoint import load_checkpoint

        spec = MODELS["ddpm"]
        good = _train_checkpoint(tmp_path / "good.pt", spec.model_cls(spec.config_cls(**TINY["ddpm"][1])))
        load_checkpoint(good)
        load = load_checkpoint
    else:
        good, load = checkpoints["ddpm"], LOADERS[loader]
        load(good)
    bad = _poisoned(good, tmp_path / "diverged.pt", NONFINITE[value])
    with pytest.raises(CheckpointError) as info:
        load(bad)
    msg = str(info.value)
    assert f"{bad}: the weights hold NaN or inf (1 of " in msg and "retrain" in msg and "\n" not in msg, msg


# ----------------------------------------------------------------------------- model too large
TOO_LARGE = [
    ("dsac", "hidden", 2**20),
    ("dfm", "hidden", 2**20),
    ("graph_diff_svd", "d_model", 2**20),
    ("sparse_epi_matcher", "feature_dim", 2**20),
    ("ddpm", "num_steps", 10**11),  # the allocator's error (the estimate cannot count it)
]


@pytest.mark.parametrize("model, field, value", TOO_LARGE)
def test_model_config_too_large_names_the_field(model, field, value):
    """Before: RuntimeError 'DefaultCPUAllocator: can't allocate memory: you tried to allocate ...'."""
    import dataclasses

    from epidiff.models import MODELS
    from epidiff.models.registry import build_network

    spec = MODELS[model]
    cfg = dataclasses.replace(spec.config_cls(**TINY[model][1]), **{field: value})
    with pytest.raises(ConfigError) as info:
        build_network(spec.model_cls, cfg)
    msg = str(info.value)
    assert msg.startswith(f"{spec.config_cls.__name__}.{field}: {value} (default ") and "\n" not in msg, msg
    assert "too large for this machine's memory" in msg and f"give a smaller {field}" in msg
    assert build_network(spec.model_cls, spec.config_cls(**TINY[model][1])) is not None


#: (task, task parameters, configuration, field): a ``task.model`` too large for the memory
TASK_TOO_LARGE = [
    ("graph", {"data": "synthetic"}, "GraphSVDConfig", "d_model"),
    ("ddpm", {"data": "synthetic"}, "DDPMConfig", "d_model"),
    ("dsac", {"data": "synthetic"}, "DSACConfig", "hidden"),
    ("dfm", {"data": "synthetic"}, "DFMConfig", "hidden"),
    ("matcher", {}, "SparseEpiMatcherConfig", "feature_dim"),
]


@pytest.mark.parametrize("task, params, config, field", TASK_TOO_LARGE, ids=[c[0] for c in TASK_TOO_LARGE])
def test_training_task_with_a_model_too_large_names_the_field(task, params, config, field):
    """Before: the allocator's RuntimeError ('you tried to allocate 400000000000000 bytes') from
    ``build_model``, where training starts."""
    from epidiff.train import make_task

    value = 10**7
    with pytest.raises(ConfigError) as info:
        make_task(task, {**params, "model": {field: value}}).build_model()
    msg = str(info.value)
    assert msg.startswith(f"{config}.{field}: {value} (default ") and "\n" not in msg, msg
    assert "too large for this machine's memory" in msg and f"give a smaller {field}" in msg


def test_train_cli_with_a_model_too_large_is_one_line(capsys, tmp_path):
    from epidiff.train.__main__ import main

    ckpt = tmp_path / "graph.pt"
    argv = ["graph", "--set", "task.data=synthetic", "--set", "task.model.d_model=10000000"]
    rc = main([*argv, "--set", f"train.ckpt_out={ckpt}"])
    err = capsys.readouterr().err
    _one_line_error(
        rc, err, "python -m epidiff.train", "GraphSVDConfig.d_model: 10000000 (default 64)", "give a smaller d_model"
    )
    assert not list(tmp_path.iterdir()), "nothing written"


def test_checkpoint_with_a_config_too_large_names_file_and_field(checkpoints, tmp_path):
    ckpt = torch.load(checkpoints["dsac"], weights_only=True)
    bad = tmp_path / "huge.pt"
    torch.save({**ckpt, "model_config": {**ckpt["model_config"], "hidden": 2**20}}, bad)
    from epidiff.models import load_model

    with pytest.raises(CheckpointError, match=re.escape(f"{bad}: DSACConfig.hidden: {2**20} (default 64) builds")):
        load_model(bad)


# ----------------------------------------------------------------------------- a row with no solved pair
def _row(failures: int) -> dict:
    return {
        "method": "SIFT + RANSAC",
        "RRE_deg": 0.5,
        "RTE_m": 0.1,
        "Sampson_px2": 0.3,
        "Sampson_inliers_px2": 0.35,
        "Sampson_gt_px2": 0.4,
        "ATE_m": 1.5,
        "APE_m": 2.5,
        "APE_R_deg": 3.5,
        "t_rel_pct": 4.5,
        "r_rel_deg_per_100m": 5.5,
        "pairs": 9,
        "failures": failures,
    }


@pytest.mark.parametrize("failures, blank", [(9, True), (8, False), (0, False)])
def test_row_without_a_solved_pair_shows_dash_in_every_column(tmp_path, failures, blank):
    """Before: a row whose 9 pairs all failed printed APE 2.5000 and APE-R 3.5000."""
    import csv

    from epidiff.eval.results import METRICS, ResultRow
    from epidiff.eval.tables import write_table

    paper = {
        "SIFT + RANSAC": {"RRE_deg": 1.0, "RTE_m": 1.0, "Sampson": 1.0, "ATE_m": 1.0, "APE_m": 1.0, "APE_R_deg": 1}
    }
    paths = write_table([_row(failures)], paper, tmp_path / "t", "caption")
    rec = ResultRow.from_json(_row(failures)).blanked()
    assert all((rec[m.key] is None) == blank for m in METRICS)
    assert (rec.pairs, rec.failures) == (9, failures)
    md_row = paths[".md"].read_text().splitlines()[-1].split("|")[2:-1]
    ours = [cell.split(" / ")[0].strip() for cell in md_row[:-2]]
    assert (ours == ["-"] * len(ours)) == blank, md_row
    assert md_row[-2:] == [" 9 ", f" {failures} "]
    (line,) = csv.DictReader(paths[".csv"].open())
    assert (line["APE_m"] == "" and line["APE_R_deg"] == "" and line["diff_APE_m"] == "") == blank
    tex_row = paths[".tex"].read_text().splitlines()[-4]
    assert ("2.5000" not in tex_row and "3.5000" not in tex_row) == blank, tex_row
