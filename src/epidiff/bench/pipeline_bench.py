"""Pipeline benchmark: pairs/s per stage and end to end, against SIFT + MAGSAC++ in
the same run; peak memory; time against the number of correspondences K and the sequence length.

Data: a TartanAir-layout sequence at 480x640 rendered into ``OUT/_bench_data`` (exact depth, so the
stereo scale needs no SGBM). Learned parts use the checkpoints of a profile's outputs
(``--outputs outputs/default``); a part whose checkpoint is missing is reported as missing, never
replaced. Writes ``OUT/bench.json`` and ``OUT/bench.png``. Not a test: it asserts nothing.
"""

from __future__ import annotations

import json
import platform
import resource
import time
from pathlib import Path

import numpy as np

from ..cli import ArgumentParser, reports_errors
from ..matchers.frames import frame_describer

FULL = "Sparse Epi Matcher + DDPM + GraphDiffSVD"
BASELINE = "SIFT + MAGSAC++"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _fit_line(x: np.ndarray, y: np.ndarray) -> dict:
    A = np.c_[np.ones_like(x), x]
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    pred = A @ coef
    ss = np.sum((y - y.mean()) ** 2)
    return {
        "intercept_s": float(coef[0]),
        "slope_s": float(coef[1]),
        "r2": float(1 - np.sum((y - pred) ** 2) / ss) if ss > 0 else 1.0,
    }


def _loglog_slope(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def run(out: Path, pairs: int, threads: int, outputs: Path, device: str, ks: list[int], lengths: list[int]) -> dict:
    import cv2
    import torch

    from ..config import from_dict
    from ..data.depth import DepthProvider
    from ..data.render import RenderConfig, render_tartanair_layout
    from ..data.tartanair import load_tartanair_trajectory
    from ..errors import ConfigError
    from ..eval.parts import Parts, PartsConfig
    from ..eval.pipeline import EvalConfig, evaluate_sequence
    from ..matchers.base import Correspondences

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    n_frames = max(pairs, max(lengths)) + 1
    root = render_tartanair_layout(
        out / "_bench_data",
        from_dict(RenderConfig, height=480, width=640, n_frames=n_frames, noise_sigma=2.0, blur_px=1.0),
        progress=False,
    )
    seq = load_tartanair_trajectory(root)
    depth = DepthProvider(seq, "dataset")
    ck = {
        name: str(outputs / sub)
        for name, sub in (
            ("matcher_ckpt", "02_train_matcher/matcher.pt"),
            ("ddpm_ckpt", "03_train_ddpm/ddpm.pt"),
            ("graph_ckpt", "04_train_graph_svd/graph.pt"),
            ("dsac_ckpt", "04_train_graph_svd/dsac.pt"),
            ("dfm_ckpt", "04_train_graph_svd/dfm.pt"),
        )
    }
    parts = Parts(PartsConfig(device=device, checkpoints=ck))
    res: dict = {
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "threads": threads,
            "torch": torch.__version__,
            "device": device,
        },
        "image_hw": [480, 640],
        "pairs": pairs,
        "stages": {},
        "missing": {},
    }

    def build(kind: str, name: str):
        try:
            return getattr(parts, kind)(name)
        except ConfigError as exc:  # a learned part without checkpoint: reported, not replaced
            res["missing"][name] = str(exc)
            return None

    imgs = [seq.load_left(i) for i in range(pairs + 1)]
    K = seq.K
    corr_of: dict[str, list[Correspondences]] = {}
    for name in ("SIFT", "Sparse Epi Matcher", "XFeat"):
        m = build("matcher", name)
        if m is None:
            continue
        describe = frame_describer(m, batched=False)
        t0 = time.perf_counter()
        if describe is not None:  # features of a frame reused
            feats = describe(imgs)
            cs = [m.match_features(feats[i], feats[i + 1]) for i in range(pairs)]
        else:
            cs = [m.match(imgs[i], imgs[i + 1]) for i in range(pairs)]
        dt = time.perf_counter() - t0
        corr_of[name] = cs
        res["stages"][f"matcher: {name}"] = {
            "pairs_per_s": pairs / dt,
            "mean_corr": float(np.mean([len(c) for c in cs])),
            "peak_rss_mb": _peak_rss_mb(),
        }
    ddpm = build("refiner", "DDPM")
    base_corr = corr_of.get("Sparse Epi Matcher") or corr_of["SIFT"]
    if ddpm is not None:
        t0 = time.perf_counter()
        for i in range(pairs):
            ddpm.refine(imgs[i], imgs[i + 1], base_corr[i], K)
        res["stages"]["refiner: DDPM"] = {
            "pairs_per_s": pairs / (time.perf_counter() - t0),
            "peak_rss_mb": _peak_rss_mb(),
        }
    if ddpm is not None:  # DDIM with few steps against full ancestral DDPM sampling
        from ..eval.datacheck import gt_fundamental
        from ..geometry.epipolar import sampson_distance
        from ..refiners.ddpm_refiner import DDPMRefiner

        def mean_gt_sampson(cs: list[Correspondences]) -> float:
            """Mean over the pairs with matches of each pair's mean ground-truth-F Sampson distance."""
            per = [
                np.mean(sampson_distance(c.x0, c.x1, gt_fundamental(seq, i, i + 1))) for i, c in enumerate(cs) if len(c)
            ]
            return float(np.mean(per)) if per else float("nan")

        cmp = {
            "input": {
                "mean_gt_sampson_px2": mean_gt_sampson(base_corr),
                "pairs_with_matches": sum(1 for c in base_corr if len(c)),
            }
        }
        variants = []
        for label, kw in (
            ("DDIM 10 steps", dict(sampler="ddim", ddim_steps=10)),
            ("DDPM all steps", dict(sampler="ddpm")),
        ):
            variants += [
                (f"{label}, mean of {ddpm.n_samples} draws", kw),
                (f"{label}, 1 draw", dict(kw, refine_samples=1)),
            ]
        for label, kw in variants:
            r = DDPMRefiner(ck["ddpm_ckpt"], device=device, **kw)
            t0 = time.perf_counter()
            out_c = [r.refine(imgs[i], imgs[i + 1], base_corr[i], K) for i in range(pairs)]
            dt = time.perf_counter() - t0
            cmp[label] = {"pairs_per_s": pairs / dt, "mean_gt_sampson_px2": mean_gt_sampson(out_c)}
        cons = build("refiner", "Consensus")  # the DDPM's non-learned prior alone, same matches
        t0 = time.perf_counter()
        out_c = [cons.refine(imgs[i], imgs[i + 1], base_corr[i], K) for i in range(pairs)]
        dt = time.perf_counter() - t0
        cmp["Consensus (the prior alone)"] = {"pairs_per_s": pairs / dt, "mean_gt_sampson_px2": mean_gt_sampson(out_c)}
        res["ddim_vs_ddpm"] = cmp
    # SIFT nearest neighbours: the library's vectorised numpy search against cv2.BFMatcher (the
    # same ratio test and mutual check) on the same frame features
    from ..matchers.sift import SiftMatcher, ratio_mutual_match

    sm = SiftMatcher()
    sf = [sm.detect(im) for im in imgs]
    t0 = time.perf_counter()
    n_np = [len(ratio_mutual_match(sf[i].desc, sf[i + 1].desc, 0.8, True)[0]) for i in range(pairs)]
    t_np = time.perf_counter() - t0
    bf = cv2.BFMatcher(cv2.NORM_L2)
    t0 = time.perf_counter()
    n_bf = []
    for i in range(pairs):
        knn = bf.knnMatch(sf[i].desc, sf[i + 1].desc, k=2)
        back = {m.queryIdx: m.trainIdx for m in bf.match(sf[i + 1].desc, sf[i].desc)}
        n_bf.append(sum(1 for a, b in knn if a.distance < 0.8 * b.distance and back.get(a.trainIdx) == a.queryIdx))
    t_bf = time.perf_counter() - t0
    res["sift_nn"] = {
        "numpy_pairs_per_s": pairs / t_np,
        "cv2_bfmatcher_pairs_per_s": pairs / t_bf,
        "numpy_matches": float(np.mean(n_np)),
        "cv2_bfmatcher_matches": float(np.mean(n_bf)),
        "keypoints_per_frame": float(np.mean([len(f) for f in sf])),
    }
    for name in ("8-point", "RANSAC", "MAGSAC", "MAGSAC++", "DSAC", "DFM", "GraphDiffSVD"):
        est = build("estimator", name)
        if est is None:
            continue
        t0 = time.perf_counter()
        for i in range(pairs):
            c = corr_of["SIFT"][i]
            est.estimate(c.x0, c.x1, K)
        res["stages"][f"estimator: {name}"] = {
            "pairs_per_s": pairs / (time.perf_counter() - t0),
            "peak_rss_mb": _peak_rss_mb(),
        }

    sub = seq.subset(0, pairs + 1)
    e2e = {}
    for row in (BASELINE, FULL):
        try:
            t0 = time.perf_counter()
            evaluate_sequence(
                sub, [row], parts.matcher, parts.refiner, parts.estimator, depth, EvalConfig(progress=False)
            )
            e2e[row] = pairs / (time.perf_counter() - t0)
        except ConfigError as exc:
            res["missing"][row] = str(exc)
    res["end_to_end_pairs_per_s"] = e2e
    if len(e2e) == 2:
        res["ratio_full_over_baseline"] = e2e[FULL] / e2e[BASELINE]

    # time against K: SIFT correspondences of pair 0, tiled with sub-pixel jitter up to K
    rng = np.random.default_rng(0)
    c0 = corr_of["SIFT"][0]
    scaling: dict[str, dict] = {}
    est_names = [n for n in ("MAGSAC++", "GraphDiffSVD") if f"estimator: {n}" in res["stages"]]
    for k in ks:
        idx = rng.integers(0, len(c0), k) if k > len(c0) else rng.permutation(len(c0))[:k]
        x0 = c0.x0[idx] + rng.normal(0, 0.3, (k, 2)) * (k > len(c0))
        x1 = c0.x1[idx] + rng.normal(0, 0.3, (k, 2)) * (k > len(c0))
        ck_ = Correspondences(x0=x0, x1=x1, scores=np.ones(k))
        for name in est_names:
            est = build("estimator", name)
            t0 = time.perf_counter()
            est.estimate(x0, x1, K)
            scaling.setdefault(name, {})[k] = time.perf_counter() - t0
        if ddpm is not None:
            t0 = time.perf_counter()
            ddpm.refine(imgs[0], imgs[1], ck_, K)
            scaling.setdefault("DDPM", {})[k] = time.perf_counter() - t0
    res["time_vs_K_s"] = {n: {str(k): v for k, v in d.items()} for n, d in scaling.items()}
    res["time_vs_K_loglog_slope"] = {
        n: _loglog_slope(np.array(list(d)), np.array(list(d.values()))) for n, d in scaling.items()
    }

    # time against sequence length (the baseline row, end to end)
    lens = np.array(lengths, float)
    times = []
    for n in lengths:
        t0 = time.perf_counter()
        evaluate_sequence(
            seq.subset(0, n + 1),
            [BASELINE],
            parts.matcher,
            parts.refiner,
            parts.estimator,
            depth,
            EvalConfig(progress=False),
        )
        times.append(time.perf_counter() - t0)
    res["time_vs_length_s"] = dict(zip(map(str, lengths), times))
    res["time_vs_length_fit"] = _fit_line(lens, np.array(times))
    res["peak_rss_mb"] = _peak_rss_mb()
    return res


def plot(res: dict, path: Path) -> None:
    """Bar chart of stage throughput, log-log time vs K, time vs sequence length."""
    from ..plotting import save_figure
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(16, 4.5))
    names = list(res["stages"]) + [f"end to end: {k}" for k in res["end_to_end_pairs_per_s"]]
    vals = [v["pairs_per_s"] for v in res["stages"].values()] + list(res["end_to_end_pairs_per_s"].values())
    ax[0].barh(names, vals, color="tab:blue")
    ax[0].set_xscale("log")
    ax[0].set_xlabel("pairs / s (480x640, CPU)")
    ax[0].set_title(f"throughput, {res['machine']['threads']} threads")
    for n, d in res["time_vs_K_s"].items():
        k = np.array(list(map(int, d)))
        ax[1].loglog(k, list(d.values()), "o-", label=f"{n} (slope {res['time_vs_K_loglog_slope'][n]:.2f})")
    ax[1].set_xlabel("correspondences K")
    ax[1].set_ylabel("s per pair")
    ax[1].legend(fontsize=8)
    ax[1].set_title("time vs K")
    ln = np.array(list(map(int, res["time_vs_length_s"])))
    ax[2].plot(ln, list(res["time_vs_length_s"].values()), "o", label="measured")
    f = res["time_vs_length_fit"]
    ax[2].plot(ln, f["intercept_s"] + f["slope_s"] * ln, "-", label=f"linear fit, R2 {f['r2']:.4f}")
    ax[2].set_xlabel("pairs in the sequence")
    ax[2].set_ylabel("s")
    ax[2].set_title(f"{BASELINE}: time vs sequence length")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


@reports_errors("python -m epidiff.bench.pipeline_bench")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m epidiff.bench.pipeline_bench", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="folder for bench.json and bench.png")
    ap.add_argument("--pairs", type=int, default=20, help="pairs per stage measurement")
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV threads")
    ap.add_argument("--outputs", type=Path, default=Path("outputs/default"), help="profile outputs with checkpoints")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--ks", type=int, nargs="+", default=[100, 250, 500, 1000, 2000])
    ap.add_argument("--lengths", type=int, nargs="+", default=[5, 10, 20, 40])
    args = ap.parse_args(argv)
    from ..io.atomic_files import atomic_save_json
    from ..paths import resolve

    out = resolve(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run(out, args.pairs, args.threads, resolve(args.outputs), args.device, args.ks, args.lengths)
    atomic_save_json(out / "bench.json", res)
    plot(res, out / "bench")
    keys = (
        "stages",
        "end_to_end_pairs_per_s",
        "ddim_vs_ddpm",
        "sift_nn",
        "time_vs_K_loglog_slope",
        "time_vs_length_fit",
        "peak_rss_mb",
        "missing",
    )
    print(json.dumps({k: res.get(k) for k in keys}, indent=1, default=str))
    if "ratio_full_over_baseline" in res:
        print(f"full pipeline / {BASELINE} throughput ratio: {res['ratio_full_over_baseline']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
